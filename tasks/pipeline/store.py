"""The artifact store: where pixels, site models and run parts live between stages.

One interface over fsspec: a local folder by default, any fsspec URL (``s3://bucket/x``,
``gs://...``, ``memory://...``) at scale, so that Dask workers on other hosts share one
store. Keys are ``/``-separated relative paths (``sites/<hash>``, ``runs/<run_id>``);
content-addressed keys come from :func:`planetcal.tasks.config.content_hash` of the inputs, so a
re-run whose inputs have not changed finds its outputs already there.

Writes are atomic: a file is written to a temporary sibling and renamed (local) or
uploaded in one put (object stores, where a put is atomic); a folder is complete only
when its ``_COMPLETE`` marker exists, and the marker is written last. A reader never
sees a half-written artifact as valid.

Stages work on local paths (COLMAP, OpenCV, DuckDB need them): :meth:`ArtifactStore.
local_dir` gives the folder itself for a local store, or a local copy from the cache
folder for a remote one; :meth:`ArtifactStore.put_dir` publishes a local folder.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import fsspec

from planetcal.tasks.config import file_sha256
from planetcal.tasks.log import get_logger
from planetcal.tasks.settings import cache_root
from planetcal.tasks.settings import default_store_url as default_store_url

log = get_logger(__name__)

COMPLETE_MARKER = "_COMPLETE"


class StoreError(RuntimeError):
    """The store could not be opened or an artifact is missing; the message says which."""


def _check_key(key: str) -> str:
    key = key.strip("/")
    if not key or any(part in ("", ".", "..") for part in key.split("/")):
        raise StoreError(f"bad artifact key {key!r}: use a relative path like 'sites/ab12'")
    return key


# Files in a site-model folder that are not part of its content: the completion marker,
# and SQLite's side files, which a reader opening database.db may create and remove.
_NOT_CONTENT_SUFFIXES: tuple[str, ...] = ("-journal", "-wal", "-shm")


def dir_content_hash(local_dir: Path) -> str:
    """Hex sha256 (64 digits) of a local folder's content: every file's path relative to
    ``local_dir`` and its bytes' sha256, in sorted path order.

    Left out: the ``_COMPLETE`` marker, hidden files and SQLite side files, so that two
    copies of one published artifact (a local store and a remote store's local copy) and
    a folder before and after a reader opened it hash the same. Raises StoreError when
    ``local_dir`` is not a folder. Streams the files (a site model of ~100 MB: ~0.2 s).
    """
    root = Path(local_dir)
    if not root.is_dir():
        raise StoreError(f"cannot hash {root}: not a folder")
    h = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = f.relative_to(root).as_posix()
        if (
            rel == COMPLETE_MARKER
            or any(part.startswith(".") for part in rel.split("/"))
            or rel.endswith(_NOT_CONTENT_SUFFIXES)
        ):
            continue
        h.update(rel.encode() + b"\0" + file_sha256(f).encode() + b"\n")
    return h.hexdigest()


class ArtifactStore:
    """A store rooted at ``url`` (a folder path or any fsspec URL).

    ``cache_dir`` is where remote artifacts are copied to when a stage needs local files
    (default :func:`~planetcal.tasks.settings.cache_root`: ``$PLANETCAL_CACHE`` or the
    user cache folder, under ``store-<hash>``).
    """

    def __init__(self, url: str | Path, cache_dir: Path | None = None) -> None:
        self.url = str(url)
        protocol, _, rest = self.url.partition("://")
        if not rest:  # a plain path
            protocol, rest = "file", self.url
        self.protocol = protocol
        self.is_local = protocol in ("file", "local")
        if self.is_local:
            self.root = str(Path(rest).expanduser().resolve())
            try:
                Path(self.root).mkdir(parents=True, exist_ok=True)
            except OSError as e:
                what = "is a file" if Path(self.root).is_file() else f"cannot be made ({e})"
                raise StoreError(
                    f"artifact store {self.root} {what}; give a folder (or an fsspec URL)"
                ) from None
            self.url = self.root
        else:
            self.root = rest.rstrip("/")
        try:
            self.fs = fsspec.filesystem(protocol)
        except (ImportError, ValueError) as e:
            raise StoreError(
                f"cannot open artifact store {self.url!r}: {e}. Install the fsspec backend "
                f"for '{protocol}://' (e.g. s3fs, gcsfs) or use a local folder."
            ) from e
        if not self.is_local:
            # The backend's own spelling of paths (memory:// adds a leading "/"), so that
            # paths it returns from find/ls compare with ours.
            self.root = str(self.fs._strip_protocol(self.url)).rstrip("/")
        base = cache_dir or cache_root()
        self.cache_dir = base / f"store-{hashlib.sha256(self.url.encode()).hexdigest()[:12]}"

    def __repr__(self) -> str:
        return f"ArtifactStore({self.url!r})"

    def __reduce__(self) -> tuple[Any, ...]:
        # Stores cross process boundaries (Dask): rebuild from the URL on the other side.
        return (ArtifactStore, (self.url, self.cache_dir.parent))

    # -- paths -------------------------------------------------------------------------
    def path(self, key: str) -> str:
        """The backend path of ``key`` (a local path for a local store)."""
        return f"{self.root}/{_check_key(key)}"

    def uri(self, key: str) -> str:
        """A URL for ``key`` that fsspec (or, for local stores, the OS) can open."""
        p = self.path(key)
        return p if self.is_local else f"{self.protocol}://{p}"

    def local_path(self, key: str) -> Path | None:
        """The local path of ``key`` in a local store; None for a remote store."""
        return Path(self.path(key)) if self.is_local else None

    # -- files -------------------------------------------------------------------------
    def exists(self, key: str) -> bool:
        return bool(self.fs.exists(self.path(key)))

    def read_bytes(self, key: str) -> bytes:
        try:
            data: bytes = self.fs.cat_file(self.path(key))
        except FileNotFoundError as e:
            raise StoreError(f"artifact {key!r} not found in store {self.url}") from e
        return data

    def write_bytes(self, key: str, data: bytes) -> str:
        """Write ``data`` under ``key`` atomically; return the key."""
        key = _check_key(key)
        if self.is_local:
            dest = Path(self.path(key))
            dest.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", dir=dest.parent)
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(data)
                os.replace(tmp, dest)
            except BaseException:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(tmp)
                raise
        else:
            # Object stores make a single put visible all at once.
            self.fs.pipe_file(self.path(key), data)
        return key

    def read_json(self, key: str) -> Any:
        return json.loads(self.read_bytes(key))

    def write_json(self, key: str, obj: Any) -> str:
        return self.write_bytes(
            key, json.dumps(obj, indent=2, sort_keys=True, default=str).encode()
        )

    def put_file(self, local: Path, key: str) -> str:
        """Copy a local file under ``key`` atomically."""
        key = _check_key(key)
        if self.is_local:
            dest = Path(self.path(key))
            dest.parent.mkdir(parents=True, exist_ok=True)
            tmp = dest.with_name(f".{dest.name}.{uuid.uuid4().hex[:8]}")
            shutil.copyfile(local, tmp)
            os.replace(tmp, dest)
        else:
            self.fs.put_file(str(local), self.path(key))
        return key

    def put_blob(self, data: bytes, prefix: str = "blobs") -> str:
        """Store bytes under their content address ``prefix/sha256/ab/<sha>``; return the key."""
        digest = hashlib.sha256(data).hexdigest()
        key = f"{prefix}/sha256/{digest[:2]}/{digest}"
        if not self.exists(key):
            self.write_bytes(key, data)
        return key

    def list(self, prefix: str) -> list[str]:
        """Keys directly under ``prefix`` (names only), sorted; [] when it does not exist."""
        p = self.path(prefix)
        if not self.fs.exists(p):
            return []
        names = [str(e).rstrip("/").rsplit("/", 1)[-1] for e in self.fs.ls(p, detail=False)]
        return sorted(n for n in names if not n.startswith("."))

    def delete(self, key: str) -> None:
        p = self.path(key)
        if self.fs.exists(p):
            self.fs.rm(p, recursive=True)

    # -- folders -----------------------------------------------------------------------
    def dir_complete(self, key: str) -> bool:
        """True when folder ``key`` was published completely (its marker exists)."""
        return self.exists(f"{_check_key(key)}/{COMPLETE_MARKER}")

    def put_dir(self, local_dir: Path, key: str, overwrite: bool = False) -> str:
        """Publish a local folder under ``key``; the marker goes last. Returns the key.

        Local store: the folder is copied to a temporary sibling and renamed into place,
        so a concurrent reader sees either nothing or the whole folder. If another
        writer won the race, its copy is kept (same content key, same content).
        """
        key = _check_key(key)
        if not local_dir.is_dir():
            raise StoreError(f"cannot publish {local_dir}: not a folder")
        if self.dir_complete(key) and not overwrite:
            return key
        if self.is_local:
            dest = Path(self.path(key))
            if Path(local_dir).resolve() == dest.resolve():
                (dest / COMPLETE_MARKER).write_text("")
                return key
            dest.parent.mkdir(parents=True, exist_ok=True)
            tmp = dest.with_name(f".{dest.name}.tmp-{uuid.uuid4().hex[:8]}")
            shutil.copytree(local_dir, tmp)
            self._publish_local(tmp, dest, overwrite)
        else:
            if self.fs.exists(self.path(key)):
                self.fs.rm(self.path(key), recursive=True)
            for f in sorted(p for p in local_dir.rglob("*") if p.is_file()):
                rel = f.relative_to(local_dir).as_posix()
                if rel == COMPLETE_MARKER:
                    continue
                self.fs.put_file(str(f), self.path(f"{key}/{rel}"))
            self.fs.pipe_file(self.path(f"{key}/{COMPLETE_MARKER}"), b"")
        return key

    @staticmethod
    def _publish_local(tmp: Path, dest: Path, overwrite: bool) -> None:
        """Rename the finished folder ``tmp`` (same file system) to ``dest``, marker first."""
        (tmp / COMPLETE_MARKER).write_text("")
        if dest.exists():
            if not overwrite and (dest / COMPLETE_MARKER).exists():
                shutil.rmtree(tmp, ignore_errors=True)  # same content key, same content
                return
            # An incomplete leftover (a killed writer) or an overwrite: move it aside.
            old = dest.with_name(f".{dest.name}.old-{uuid.uuid4().hex[:8]}")
            with contextlib.suppress(FileNotFoundError):
                os.replace(dest, old)
            shutil.rmtree(old, ignore_errors=True)
        try:
            os.replace(tmp, dest)
        except OSError:
            # Lost a race to another writer of the same content key.
            shutil.rmtree(tmp, ignore_errors=True)
            if not (dest / COMPLETE_MARKER).exists():
                raise

    def local_dir(self, key: str) -> Path:
        """A local folder with ``key``'s contents (the folder itself for a local store).

        Raises StoreError when the folder is missing or was never completed.
        """
        key = _check_key(key)
        if not self.dir_complete(key):
            raise StoreError(f"artifact folder {key!r} is missing or incomplete in {self.url}")
        if self.is_local:
            return Path(self.path(key))
        dest = self.cache_dir / key
        if (dest / COMPLETE_MARKER).exists():
            return dest
        tmp = dest.with_name(f".{dest.name}.tmp-{uuid.uuid4().hex[:8]}")
        tmp.mkdir(parents=True)
        base = self.path(key)
        for remote in self.fs.find(base):
            rel = str(remote)[len(base) :].lstrip("/")
            target = tmp / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            self.fs.get_file(remote, str(target))
        if dest.exists():
            shutil.rmtree(dest, ignore_errors=True)
        os.replace(tmp, dest)
        return dest

    @contextlib.contextmanager
    def staging_dir(self, key: str) -> Iterator[Path]:
        """A local scratch folder to build ``key`` in; published with :meth:`put_dir` on
        success, discarded on error."""
        key = _check_key(key)
        base = Path(self.path(key)).parent if self.is_local else self.cache_dir / "staging"
        base.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{key.rsplit('/', 1)[-1]}.build-", dir=base))
        try:
            yield tmp
            if self.is_local:
                self._publish_local(tmp, Path(self.path(key)), overwrite=False)
            else:
                self.put_dir(tmp, key)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)


def open_store(url: str | Path | None, default: Path | None = None) -> ArtifactStore:
    """The store at ``url``; when ``url`` is None or empty, the folder ``default``, else the
    store every command shares (:func:`~planetcal.tasks.settings.default_store_url`:
    ``$PLANETCAL_STORE``, else ``store/`` in planetcal's cache folder)."""
    return ArtifactStore(url if url else (default if default is not None else default_store_url()))
