"""The site model's cache key: the imagery (ids, capture times, file bytes), the config,
the origin, the features actually used and the build's version, hashed; a build whose key
matches the stored model's reuses it."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from planetcal.tasks.config import config_hash, content_hash, file_sha256
from planetcal.tasks.geo import EnuFrame
from planetcal.tasks.imagery.providers.base import ImageryRecord
from planetcal.tasks.sfm.config import ReconstructionConfig

# The version of what the build makes of given imagery and config: it moves whenever the
# build would make a different model of them, so that models an older build cached miss.
SITE_VERSION = 7


def _file_digest(path: Path) -> str:
    """sha256 of a file's bytes, "missing" when it cannot be read. The key is computed by
    the caller and again by :func:`reconstruct_site`, for every camera of a site: the
    digest is remembered per (path, size, mtime) so each image is read once."""
    try:
        st = Path(path).stat()
    except OSError:
        return "missing"
    return _digest_of(str(path), st.st_size, st.st_mtime_ns)


@lru_cache(maxsize=4096)
def _digest_of(path: str, size: int, mtime_ns: int) -> str:
    try:
        return file_sha256(path)
    except OSError:
        return "missing"


def site_cache_key(
    images: list[tuple[ImageryRecord, Path]], cfg: ReconstructionConfig, origin: EnuFrame | None
) -> str:
    """Content hash of the imagery (provider, id, capture time and the file's bytes) +
    config + origin + the features actually used (SIFT stands in when learned models are
    missing) and, for learned ones, the models' manifest digest, so a rebuilt or newly
    built model misses. ``SITE_VERSION`` moves when the algorithm changes what it builds.
    An unreadable file hashes as missing; the build then skips it with its reason."""
    from planetcal.tasks.sfm.features import resolve_feature_config
    from planetcal.tasks.sfm.features.models import feature_models_digest

    used = resolve_feature_config(cfg.features).name
    fv = used if used == "sift" else f"{used}:{feature_models_digest()}"
    ids = sorted(
        f"{r.provider}:{r.image_id}:{r.captured_at.isoformat() if r.captured_at else ''}"
        f":{_file_digest(p)}"
        for r, p in images
    )
    o = "" if origin is None else f"{origin.lat_deg!r},{origin.lon_deg!r},{origin.alt_m!r}"
    return content_hash(f"v{SITE_VERSION}", "\n".join(ids), config_hash(cfg), o, fv)
