"""The DuckDB results catalog (DESIGN.md, "DuckDB catalog").

Tables ``cameras``, ``runs``, ``calibrations`` (columns = :data:`tasks.record.RECORD_FIELDS`),
``metrics`` (long format) and ``imagery``; view ``latest_calibrations``. The schema comes
from the numbered SQL files in ``catalog/migrations/``; ``schema_version`` records which
were applied. Opening a database for writing migrates it; opening a newer one refuses.

DuckDB allows one writer process, so Dask workers never open the database: they call
:func:`planetcal.catalog.parts.write_part` (a Parquet file under ``RUN_DIR/parts/<table>/``)
and one flow step calls :func:`ingest_run`, which lands all of a run's parts in one transaction or none.
People read with :func:`query`, which opens the file read-only and runs only SELECTs.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path
from typing import Any

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq

from planetcal.catalog.cameras import CameraCatalog, CameraRow, cameras_table
from planetcal.catalog.parts import (
    NAME_RE,
    PART_SCHEMAS,
    PART_TABLES,
    read_manifest,
    utc_timestamp,
)
from planetcal.catalog.sql_check import one_line, read_only_problem
from planetcal.tasks.config import file_sha256
from planetcal.tasks.log import get_logger

log = get_logger(__name__)

_MIGRATION_RE = re.compile(r"(\d{4})_([a-z0-9_]+)\.sql")

RUN_FIELDS: tuple[str, ...] = (
    "run_id",
    "status",
    "started_at",
    "finished_at",
    "catalog_uri",
    "run_dir",
    "config_hash",
    "software_version",
    "config_json",
)
"""Keys a run row may carry (``run_id`` required); counts are computed at ingest."""


class CatalogDBError(RuntimeError):
    """The catalog database cannot be used as asked; the message says what to do."""


class SchemaTooNewError(CatalogDBError):
    """The database was written by a newer planetcal."""


class SchemaOutdatedError(CatalogDBError):
    """A read-only open found an older schema (it cannot migrate without writing)."""


class IngestError(CatalogDBError):
    """A run's parts cannot be ingested; nothing of the run was written."""


class QueryRefused(CatalogDBError):
    """The SQL is not a single read-only statement."""


# --- migrations --------------------------------------------------------------------------


@dataclass(frozen=True)
class Migration:
    version: int
    name: str
    sql: str


def load_migrations() -> list[Migration]:
    """The migrations shipped in ``catalog/migrations``, by version (1, 2, ... no gaps)."""
    out = []
    for entry in resources.files("planetcal.catalog.migrations").iterdir():
        m = _MIGRATION_RE.fullmatch(entry.name)
        if m:
            out.append(Migration(int(m.group(1)), m.group(2), entry.read_text("utf-8")))
    out.sort(key=lambda m: m.version)
    if [m.version for m in out] != list(range(1, len(out) + 1)):
        raise CatalogDBError(f"migrations must be numbered 1..N without gaps: {out!r}")
    return out


MIGRATIONS: list[Migration] = load_migrations()
SCHEMA_VERSION: int = MIGRATIONS[-1].version
"""The schema version this code writes and reads."""


def schema_version(con: duckdb.DuckDBPyConnection) -> int:
    """The database's schema version (0 for an empty database)."""
    has = con.execute(
        "SELECT count(*) FROM duckdb_tables() WHERE table_name = 'schema_version' "
        "AND schema_name = 'main'"
    ).fetchall()
    if not has[0][0]:
        others = con.execute("SELECT count(*) FROM duckdb_tables()").fetchall()
        if others[0][0]:
            raise CatalogDBError(
                "the database has tables but no schema_version table: it is not a planetcal "
                "catalog (use a new file for --db)"
            )
        return 0
    row = con.execute("SELECT coalesce(max(version), 0) FROM schema_version").fetchall()
    return int(row[0][0])


def _too_new(path: str, found: int, known: int) -> SchemaTooNewError:
    return SchemaTooNewError(
        f"catalog database {path} has schema version {found}, newer than this planetcal "
        f"understands ({known}); upgrade planetcal to open it (it was not changed)"
    )


def migrate(
    con: duckdb.DuckDBPyConnection,
    target: int | None = None,
    migrations: list[Migration] | None = None,
    path: str = "<connection>",
) -> int:
    """Apply the migrations above the database's version up to ``target`` (default: all),
    each in its own transaction together with its ``schema_version`` row. Returns the
    version reached."""
    migs = MIGRATIONS if migrations is None else migrations
    latest = migs[-1].version if migs else 0
    goal = latest if target is None else target
    current = schema_version(con)
    if current > latest:
        raise _too_new(path, current, latest)
    for m in migs:
        if not current < m.version <= goal:
            continue
        con.execute("BEGIN TRANSACTION")
        try:
            con.execute(
                "CREATE TABLE IF NOT EXISTS schema_version ("
                "version INTEGER PRIMARY KEY, name VARCHAR NOT NULL, "
                "applied_at TIMESTAMPTZ NOT NULL)"
            )
            con.execute(m.sql)
            con.execute(
                "INSERT INTO schema_version VALUES (?, ?, ?)",
                [m.version, m.name, datetime.now(UTC)],
            )
            con.execute("COMMIT")
        except Exception as exc:
            con.execute("ROLLBACK")
            raise CatalogDBError(
                f"migration {m.version:04d}_{m.name} failed on {path}: {exc}"
            ) from exc
        log.info("catalog %s: migrated to schema version %d (%s)", path, m.version, m.name)
        current = m.version
    return current


_DUCKDB_MAGIC = b"DUCK"
_MAGIC_OFFSET = 8  # a DuckDB file starts with an 8-byte checksum, then "DUCK"

# The sandbox of the read-only query path: no file, network or extension access beyond the
# database file itself (locked after setup so that SQL cannot turn it back on).
_SANDBOX_CONFIG: dict[str, Any] = {
    "enable_external_access": False,
    "autoload_known_extensions": False,
    "autoinstall_known_extensions": False,
    "allow_community_extensions": False,
}


def _check_is_duckdb(p: str) -> None:
    """Refuse a path that is a folder or a file that is not a DuckDB database, in one line
    naming it (DuckDB's own errors about such files are misleading)."""
    path = Path(p)
    if path.is_dir():
        raise CatalogDBError(f"catalog database {p} is a folder; give the database file")
    if not path.is_file():
        return
    try:
        with path.open("rb") as f:
            head = f.read(_MAGIC_OFFSET + len(_DUCKDB_MAGIC))
    except OSError as exc:
        raise CatalogDBError(f"cannot read catalog database {p}: {exc}") from exc
    if head[_MAGIC_OFFSET:] != _DUCKDB_MAGIC:
        raise CatalogDBError(
            f"{p} is not a DuckDB database file; give the catalog database "
            "(created by `planetcal catalog import` or `planetcal run`)"
        )


def open_catalog(
    path: str | os.PathLike[str], read_only: bool = False, *, sandbox: bool = False
) -> duckdb.DuckDBPyConnection:
    """Open the catalog database. Writable opens create the file and migrate it; read-only
    opens require the file to exist at this code's schema version. ``sandbox`` (read-only
    only) turns off every access to files, the network and extensions other than the
    database itself and locks the configuration: what :func:`query` runs people's SQL on."""
    p = os.fspath(path)
    if sandbox and not read_only:
        raise ValueError("a sandboxed catalog connection is read-only")
    if read_only and not Path(p).exists():
        raise CatalogDBError(
            f"catalog database {p} does not exist (create it with `planetcal catalog import`)"
        )
    _check_is_duckdb(p)
    if not read_only:
        Path(p).parent.mkdir(parents=True, exist_ok=True)
    try:
        con = duckdb.connect(p, read_only=read_only, config=_SANDBOX_CONFIG if sandbox else {})
    except duckdb.IOException as exc:
        raise CatalogDBError(
            f"cannot open catalog database {p}: {exc} (DuckDB allows one writing process: "
            "wait for the running ingest or import to finish)"
        ) from exc
    except duckdb.Error as exc:
        raise CatalogDBError(f"cannot open catalog database {p}: {exc}") from exc
    try:
        # Times print and export in UTC whatever the machine's zone.
        con.execute("SET TimeZone = 'UTC'")
        if read_only:
            found = schema_version(con)
            if found > SCHEMA_VERSION:
                raise _too_new(p, found, SCHEMA_VERSION)
            if found < SCHEMA_VERSION:
                raise SchemaOutdatedError(
                    f"catalog database {p} has schema version {found}, this planetcal needs "
                    f"{SCHEMA_VERSION}: migrate it once with `planetcal catalog migrate --db {p}`"
                )
        else:
            migrate(con, path=p)
        if sandbox:
            con.execute("SET lock_configuration = true")
    except BaseException:
        con.close()
        raise
    return con


# --- cameras -----------------------------------------------------------------------------


@dataclass(frozen=True)
class ImportResult:
    inserted: int
    updated: int


def import_cameras(
    db: str | os.PathLike[str] | duckdb.DuckDBPyConnection,
    catalog_rows: CameraCatalog | Iterable[CameraRow],
    catalog_uri: str | None = None,
) -> ImportResult:
    """Upsert camera rows (by ``camera_id``) in one transaction. A :class:`CameraCatalog`
    brings its own source; ``catalog_uri`` names it otherwise (relative ``image_uri``
    values are relative to its folder)."""
    source: str | None
    if isinstance(catalog_rows, CameraCatalog):
        rows, source = catalog_rows.rows, catalog_uri or catalog_rows.source
    else:
        rows, source = list(catalog_rows), catalog_uri
    if source is not None and "://" not in source:
        source = str(Path(source).resolve())
    con = db if isinstance(db, duckdb.DuckDBPyConnection) else open_catalog(db)
    try:
        new = cameras_table(rows)
        con.register("_new_cameras", new)
        con.execute("BEGIN TRANSACTION")
        try:
            hit = con.execute(
                "SELECT count(*) FROM cameras WHERE camera_id IN "
                "(SELECT camera_id FROM _new_cameras)"
            ).fetchall()
            updated = int(hit[0][0])
            con.execute(
                "DELETE FROM cameras WHERE camera_id IN (SELECT camera_id FROM _new_cameras)"
            )
            con.execute(
                "INSERT INTO cameras BY NAME SELECT *, ? AS catalog_uri, ? AS imported_at "
                "FROM _new_cameras",
                [source, datetime.now(UTC)],
            )
            con.execute("COMMIT")
        except BaseException:
            con.execute("ROLLBACK")
            raise
        finally:
            con.unregister("_new_cameras")
    finally:
        if con is not db:
            con.close()
    result = ImportResult(inserted=len(rows) - updated, updated=updated)
    log.info("imported cameras: %d new, %d updated", result.inserted, result.updated)
    return result


# --- parts and ingest --------------------------------------------------------------------


def list_parts(run_dir: str | os.PathLike[str]) -> dict[str, list[Path]]:
    """The finished parts of a run by table (temp files of writers still busy are skipped)."""
    root = Path(run_dir) / "parts"
    out: dict[str, list[Path]] = {t: [] for t in PART_TABLES}
    if not root.is_dir():
        return out
    for sub in sorted(root.iterdir()):
        if sub.name.startswith("."):
            continue
        if not sub.is_dir() or sub.name not in PART_SCHEMAS:
            raise IngestError(
                f"{sub} is not a part table folder (expected {', '.join(PART_TABLES)})"
            )
        out[sub.name] = sorted(
            p for p in sub.iterdir() if p.suffix == ".parquet" and not p.name.startswith(".")
        )
    return out


@dataclass(frozen=True)
class IngestResult:
    run_id: str
    skipped: bool
    """True when the run was already ingested with identical parts (nothing changed)."""
    rows: dict[str, int] = field(default_factory=dict)
    fingerprint: str = ""


def _check_manifest(
    run_dir: Path, run_id: str, hashes: Mapping[tuple[str, str], str]
) -> dict[tuple[str, str], dict[str, Any]]:
    """Refuse a run whose folder lost or changed a part its writer recorded in the manifest
    (see :mod:`planetcal.catalog.parts`); returns the manifest. Parts without an entry
    (written before manifests existed, or by hand) are accepted."""
    try:
        manifest = read_manifest(run_dir)
    except ValueError as exc:
        raise IngestError(f"run {run_id!r}: {exc} (nothing was ingested)") from exc
    missing = sorted(f"{t}/{name}" for (t, name) in manifest if (t, name) not in hashes)
    if missing:
        shown = ", ".join(missing[:5]) + (
            f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        )
        raise IngestError(
            f"run {run_id!r} is incomplete: {len(missing)} part(s) listed in its manifest are "
            f"missing from {run_dir / 'parts'} ({shown}); restore them or re-run the run's "
            "sites (nothing was ingested)"
        )
    changed = sorted(
        f"{t}/{name}"
        for (t, name), entry in manifest.items()
        if hashes[(t, name)] != entry["sha256"]
    )
    if changed:
        raise IngestError(
            f"run {run_id!r}: part(s) {', '.join(changed[:5])} differ from what their writer "
            "recorded in the manifest (changed by hand, or a writer died mid-way); re-run "
            "those sites (nothing was ingested)"
        )
    return manifest


def _run_row(run_dir: Path, run_row: Mapping[str, Any] | None) -> dict[str, Any]:
    if run_row is None:
        meta = run_dir / "run.json"
        if not meta.is_file():
            raise IngestError(f"no run row given and {meta} does not exist")
        try:
            run_row = json.loads(meta.read_text("utf-8"))
        except json.JSONDecodeError as exc:
            raise IngestError(f"{meta} is not valid JSON: {exc}") from exc
        if not isinstance(run_row, dict):
            raise IngestError(f"{meta} must hold a JSON object")
    row = dict(run_row)
    unknown = sorted(set(row) - set(RUN_FIELDS))
    if unknown:
        raise IngestError(
            f"run row has unknown key(s) {', '.join(unknown)} (allowed: {', '.join(RUN_FIELDS)})"
        )
    rid = row.get("run_id")
    if not isinstance(rid, str) or not NAME_RE.fullmatch(rid):
        raise IngestError(f"run row needs a run_id matching [A-Za-z0-9_.-]{{1,200}}, got {rid!r}")
    if isinstance(row.get("config_json"), dict | list):
        row["config_json"] = json.dumps(row["config_json"], sort_keys=True)
    for c in ("started_at", "finished_at"):
        try:
            row[c] = utc_timestamp(row.get(c), f"run row {c}")
        except ValueError as exc:
            raise IngestError(str(exc)) from exc
    row.setdefault("run_dir", str(run_dir.resolve()))
    return row


def _load_parts(run_id: str, parts: dict[str, list[Path]]) -> dict[str, pa.Table]:
    """Read and check every part before the database is touched."""
    tables: dict[str, pa.Table] = {}
    for table, paths in parts.items():
        schema = PART_SCHEMAS[table]
        pieces = []
        for p in paths:
            try:
                t = pq.read_table(p)
            except (pa.ArrowException, OSError) as exc:
                raise IngestError(f"part {p} cannot be read: {exc}") from exc
            unknown = sorted(set(t.column_names) - set(schema.names))
            if unknown:
                raise IngestError(f"part {p} has unknown column(s) {', '.join(unknown)}")
            try:
                t = pa.table(
                    {
                        f.name: (
                            t.column(f.name).cast(f.type)
                            if f.name in t.column_names
                            else pa.nulls(t.num_rows, f.type)
                        )
                        for f in schema
                    },
                    schema=schema,
                )
            except (pa.ArrowException, ValueError) as exc:
                raise IngestError(f"part {p} does not fit the {table} schema: {exc}") from exc
            others = {v for v in t.column("run_id").to_pylist() if v != run_id}
            if others:
                raise IngestError(
                    f"part {p} has rows of other run(s) {sorted(map(str, others))} "
                    f"(ingesting run {run_id!r})"
                )
            pieces.append(t)
        tables[table] = pa.concat_tables(pieces) if pieces else schema.empty_table()
    cams = tables["calibrations"].column("camera_id").to_pylist()
    if None in cams:
        raise IngestError(f"run {run_id!r}: a calibration row has no camera_id")
    dups = sorted(c for c, n in Counter(cams).items() if n > 1)
    if dups:
        raise IngestError(
            f"run {run_id!r}: camera(s) calibrated twice across parts: {', '.join(dups[:10])}"
        )
    return tables


def ingest_run(
    db_path: str | os.PathLike[str],
    run_dir: str | os.PathLike[str],
    run_row: Mapping[str, Any] | None = None,
    *,
    before_commit: Callable[[], None] | None = None,
) -> IngestResult:
    """Ingest all parts of one run in ONE transaction and upsert its ``runs`` row.

    A run whose folder lost (or changed) a part listed in its manifest is refused with the
    reason, the database untouched; so is a folder with no parts at all for a run whose
    calibrations the catalog already holds.

    ``run_row`` (keys :data:`RUN_FIELDS`) defaults to ``RUN_DIR/run.json``. Idempotent: an
    ingest whose parts and run row match the last ingest of that run_id changes nothing;
    otherwise the run's previous rows are replaced. Either all of the run lands or none of
    it (a crash before COMMIT leaves the database as it was). ``before_commit`` is called
    inside the transaction, after all writes (tests use it to die there)."""
    rdir = Path(run_dir)
    row = _run_row(rdir, run_row)
    run_id: str = row["run_id"]
    parts = list_parts(rdir)
    hashes = {(table, p.name): file_sha256(p) for table in PART_TABLES for p in parts[table]}
    manifest = _check_manifest(rdir, run_id, hashes)
    h = hashlib.sha256()
    for table in PART_TABLES:
        for p in parts[table]:
            h.update(f"{table}/{p.name}:{hashes[(table, p.name)]}\n".encode())
    h.update(json.dumps(row, sort_keys=True, default=str).encode())
    fingerprint = h.hexdigest()
    tables = _load_parts(run_id, parts)
    counts = {t: tables[t].num_rows for t in PART_TABLES}

    con = open_catalog(db_path)
    try:
        prev = con.execute("SELECT parts_sha256 FROM runs WHERE run_id = ?", [run_id]).fetchall()
        if prev and prev[0][0] == fingerprint:
            log.info("run %s already ingested with the same parts: nothing to do", run_id)
            return IngestResult(run_id, True, counts, fingerprint)
        if not hashes and not manifest:
            held = con.execute(
                "SELECT count(*) FROM calibrations WHERE run_id = ?", [run_id]
            ).fetchall()[0][0]
            if held:
                raise IngestError(
                    f"run {run_id!r} is incomplete: {rdir / 'parts'} holds no parts, but the "
                    f"catalog holds {held} calibration(s) of this run; restore the run "
                    "folder (nothing was ingested)"
                )
        status = tables["calibrations"].column("status").to_pylist()
        row.update(
            n_cameras=len(status),
            n_accepted=status.count("accepted"),
            n_rejected=status.count("rejected"),
            n_failed=status.count("failed"),
            parts_sha256=fingerprint,
            ingested_at=datetime.now(UTC),
        )
        runs_arrow = pa.Table.from_pylist([row])
        con.execute("BEGIN TRANSACTION")
        try:
            for table in PART_TABLES:
                con.execute(f"DELETE FROM {table} WHERE run_id = ?", [run_id])
                if tables[table].num_rows:
                    con.register("_part", tables[table])
                    con.execute(f"INSERT INTO {table} BY NAME SELECT * FROM _part")
                    con.unregister("_part")
            con.execute("DELETE FROM runs WHERE run_id = ?", [run_id])
            con.register("_run", runs_arrow)
            con.execute("INSERT INTO runs BY NAME SELECT * FROM _run")
            con.unregister("_run")
            if before_commit is not None:
                before_commit()
            con.execute("COMMIT")
        except BaseException as exc:
            # DuckDB ends the transaction itself when a write fails (a full disk): then
            # ROLLBACK has nothing to undo, and its error must not hide the cause.
            with contextlib.suppress(duckdb.Error):
                con.execute("ROLLBACK")
            if isinstance(exc, duckdb.Error | OSError):
                raise IngestError(
                    f"ingest of run {run_id!r} failed, nothing written: {one_line(exc)}"
                ) from exc
            raise
    finally:
        con.close()
    log.info("ingested run %s: %s", run_id, ", ".join(f"{k}={v}" for k, v in counts.items()))
    return IngestResult(run_id, False, counts, fingerprint)


# --- read-only queries -------------------------------------------------------------------


def query(db_path: str | os.PathLike[str], sql: str) -> pa.Table:
    """Run ONE read-only statement (SELECT, including WITH/FROM/DESCRIBE/SHOW forms, or
    EXPLAIN of one) on a sandboxed read-only connection and return its result.

    The statement is judged by DuckDB's parser, not by keywords: exactly one statement of
    type SELECT whose query tree holds no writing node. The connection reads only the
    catalog file: no other file, no network, no extensions, and its configuration is
    locked. Anything else raises :class:`QueryRefused` (one line) before it runs."""
    con = open_catalog(db_path, read_only=True, sandbox=True)
    try:
        why = read_only_problem(con, sql)
        if why:
            raise QueryRefused(why)
        try:
            return con.sql(sql).to_arrow_table()
        except duckdb.PermissionException as exc:
            raise QueryRefused(
                f"{one_line(exc)}: the query command reads the catalog's tables only"
            ) from None
        except duckdb.Error as exc:
            raise CatalogDBError(f"query failed: {one_line(exc)}") from None
    finally:
        con.close()
