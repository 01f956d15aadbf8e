"""One run at a time per catalog database, and the ``runs`` row of a run that stopped early.

:func:`run_lock` holds ``<db>.run-lock`` (a ``filelock`` lock file beside the database)
for the whole of a run; a second run into the same database waits ``wait_s`` and then
refuses with :class:`RunLockBusy`, naming the holder from ``<db>.run-lock.json``. The lock
is the kernel's (``flock``), so a run killed with SIGKILL releases it at once.

:func:`record_run_status` writes the ``runs`` row of a run that did not reach its ingest
(``interrupted``), without touching a row that an ingest already wrote.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
from collections.abc import Iterator, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pyarrow as pa
from filelock import FileLock, Timeout

from planetcal.catalog.db import CatalogDBError, open_catalog
from planetcal.catalog.parts import utc_timestamp
from planetcal.tasks.log import get_logger

log = get_logger(__name__)


class RunLockBusy(CatalogDBError):
    """Another run holds the catalog database."""


def lock_paths(db_path: str | os.PathLike[str]) -> tuple[Path, Path]:
    """The lock file and the holder's note beside the database ``db_path``."""
    db = Path(db_path).expanduser().resolve()
    return db.with_name(db.name + ".run-lock"), db.with_name(db.name + ".run-lock.json")


# Locks this process holds, by lock file: the CLI takes the lock before the flow starts
# (so that a refusal is one line, not a failed flow run), and the flow takes it again.
_held: dict[Path, int] = {}


@contextlib.contextmanager
def run_lock(
    db_path: str | os.PathLike[str], run_id: str | None = None, wait_s: float = 0.0
) -> Iterator[None]:
    """Hold the run lock of ``db_path`` for the block (re-entrant within one process);
    raises :class:`RunLockBusy` when another process still holds it after ``wait_s`` s."""
    lock_file, note = lock_paths(db_path)
    if _held.get(lock_file):
        _held[lock_file] += 1
        try:
            if run_id:
                _write_note(note, run_id)
            yield
        finally:
            _held[lock_file] -= 1
        return
    lock_file.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(str(lock_file), timeout=wait_s)
    try:
        lock.acquire()
    except Timeout:
        raise RunLockBusy(_busy_message(db_path, note)) from None
    _held[lock_file] = 1
    try:
        _write_note(note, run_id)
        yield
    finally:
        _held.pop(lock_file, None)
        note.unlink(missing_ok=True)
        lock.release()


def _write_note(note: Path, run_id: str | None) -> None:
    doc = {
        "run_id": run_id,
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "since": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    note.write_text(json.dumps(doc), "utf-8")


def _busy_message(db_path: str | os.PathLike[str], note: Path) -> str:
    try:
        holder = json.loads(note.read_text("utf-8"))
    except (OSError, ValueError):
        holder = {}
    since = holder.get("since", "an unknown time")
    who = f" (pid {holder['pid']} on {holder.get('host')})" if holder.get("pid") else ""
    if holder.get("run_id"):
        who = f" (run {holder['run_id']}, pid {holder.get('pid')} on {holder.get('host')})"
    return (
        f"another run holds {Path(db_path)} since {since}{who}; wait for it to finish or "
        "give another --db"
    )


def record_run_status(db_path: str | os.PathLike[str], run_row: Mapping[str, Any]) -> bool:
    """Upsert the ``runs`` row of a run that stopped before its ingest (``run_row`` with
    ``run_id``, ``status`` and the other :data:`~planetcal.catalog.db.RUN_FIELDS` it
    knows). A row written by an ingest (it has ``parts_sha256``) is left as it is.
    Returns whether the row was written."""
    from planetcal.catalog.db import RUN_FIELDS

    row = {k: v for k, v in run_row.items() if k in RUN_FIELDS}
    for c in ("started_at", "finished_at"):
        row[c] = utc_timestamp(row.get(c), f"run row {c}")
    con = open_catalog(db_path)
    try:
        ingested = con.execute(
            "SELECT count(*) FROM runs WHERE run_id = ? AND parts_sha256 IS NOT NULL",
            [row["run_id"]],
        ).fetchall()[0][0]
        if ingested:
            return False
        con.execute("BEGIN TRANSACTION")
        try:
            con.execute("DELETE FROM runs WHERE run_id = ?", [row["run_id"]])
            con.register("_run", pa.Table.from_pylist([row]))
            con.execute("INSERT INTO runs BY NAME SELECT * FROM _run")
            con.unregister("_run")
            con.execute("COMMIT")
        except BaseException:
            with contextlib.suppress(Exception):
                con.execute("ROLLBACK")
            raise
    finally:
        con.close()
    log.info("run %s recorded as %s", row["run_id"], row.get("status"))
    return True
