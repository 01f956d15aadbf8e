#!/usr/bin/env bash
# Installs the Debian packages planetcal needs (open3d needs libusb-1.0, HLS frames need ffmpeg).
set -euo pipefail
missing=()
for pkg in "$@"; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
  echo "Installing system packages: ${missing[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends "${missing[@]}"
else
  echo "planetcal needs these system packages: ${missing[*]}" >&2
  echo "Install them as root, e.g.: sudo apt-get install ${missing[*]}" >&2
  exit 1
fi
