"""The Parquet camera catalog: schema, reading (local and fsspec), per-row validation."""

from __future__ import annotations

import math
import os
import uuid
from pathlib import Path
from typing import Any

import fsspec
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planetcal.catalog.cameras import (
    CAMERA_ID_PATTERN,
    CAMERA_SCHEMA,
    COLUMN_DOCS,
    REQUIRED_COLUMNS,
    CameraRow,
    CatalogFileError,
    CatalogValidationError,
    known_providers,
    read_cameras,
    uri_problem,
    validate_rows,
    write_cameras,
)
from planetcal.catalog.example import (
    example_cameras,
    example_rows_with_errors,
    write_example_catalog,
    write_example_with_errors,
)

# Every column nullable, so tests can write the bad files people will hand us.
LOOSE_SCHEMA = pa.schema([f.with_nullable(True) for f in CAMERA_SCHEMA])
BUILTIN_PROVIDERS = {"synthetic", "local", "mapillary", "gsv", "bing", "panoramax"}


def good_row(i: int) -> dict[str, Any]:
    return {
        "camera_id": f"cam-{i:05d}",
        "lat": 40.0 + (i % 1000) * 1e-4,
        "lon": -79.9 - (i % 997) * 1e-4,
        "image_uri": f"cameras/cam-{i:05d}.jpg",
        "name": f"camera {i}",
        "heading_deg": float(i % 360),
        "radius_m": 40.0,
        "providers": ["mapillary", "panoramax"],
        "enabled": True,
        "tags": {"k": str(i)},
        "imagery_uri": None,
        "frame_sha256": None,
    }


def write_raw(rows: list[dict[str, Any]], uri: str) -> str:
    table = pa.Table.from_pylist(rows, schema=LOOSE_SCHEMA)
    with fsspec.open(uri, "wb") as f:
        pq.write_table(table, f)
    return uri


def test_schema_has_design_columns_and_docs() -> None:
    assert CAMERA_SCHEMA.names == [
        "camera_id",
        "lat",
        "lon",
        "image_uri",
        "name",
        "heading_deg",
        "radius_m",
        "providers",
        "enabled",
        "tags",
        "imagery_uri",
        "frame_sha256",
    ]
    assert CAMERA_SCHEMA.field("providers").type == pa.list_(pa.string())
    assert CAMERA_SCHEMA.field("tags").type == pa.map_(pa.string(), pa.string())
    for name in REQUIRED_COLUMNS:
        assert not CAMERA_SCHEMA.field(name).nullable
    assert set(COLUMN_DOCS) == set(CAMERA_SCHEMA.names)


def test_known_providers_come_from_entry_points() -> None:
    assert known_providers() >= BUILTIN_PROVIDERS


def test_round_trip_local_and_memory(tmp_path: Path) -> None:
    rows = [CameraRow(**{**good_row(i), "providers": ("local",)}) for i in range(5)]
    for dest in (str(tmp_path / "sub" / "cams.parquet"), f"memory://{uuid.uuid4().hex}/c.parquet"):
        write_cameras(rows, dest)
        cat = read_cameras(dest)
        assert cat.ok and cat.n_rows == 5
        assert cat.rows == rows
    assert not list((tmp_path / "sub").glob(".*")), "temp file left behind"
    mask = os.umask(0o022)
    os.umask(mask)
    assert (tmp_path / "sub" / "cams.parquet").stat().st_mode & 0o777 == 0o666 & ~mask
    assert pq.read_schema(tmp_path / "sub" / "cams.parquet").names == CAMERA_SCHEMA.names


def test_defaults_for_missing_optional_columns() -> None:
    uri = f"memory://{uuid.uuid4().hex}/min.parquet"
    table = pa.table({"camera_id": ["a"], "lat": [1.0], "lon": [2.0], "image_uri": ["a.jpg"]})
    with fsspec.open(uri, "wb") as f:
        pq.write_table(table, f)
    cat = read_cameras(uri)
    assert cat.rows == [CameraRow("a", 1.0, 2.0, "a.jpg")]
    row = cat.rows[0]
    assert row.radius_m == 40.0 and row.enabled and row.providers == () and row.tags == {}


def test_missing_required_columns_is_a_file_error() -> None:
    uri = f"memory://{uuid.uuid4().hex}/bad.parquet"
    with fsspec.open(uri, "wb") as f:
        pq.write_table(pa.table({"camera_id": ["a"], "latitude": [1.0]}), f)
    with pytest.raises(CatalogFileError) as exc:
        read_cameras(uri)
    msg = str(exc.value)
    assert "lat, lon, image_uri" in msg and "latitude" in msg and uri in msg


def test_wrongly_typed_required_column_is_a_file_error() -> None:
    for bad in ({"camera_id": [1, 2]}, {"lat": [[1.0], [2.0]]}):
        cols = {"camera_id": ["a", "b"], "lat": [1.0, 2.0], "lon": [1, 2], "image_uri": ["x", "y"]}
        uri = f"memory://{uuid.uuid4().hex}/typed.parquet"
        with fsspec.open(uri, "wb") as f:
            pq.write_table(pa.table({**cols, **bad}), f)
        with pytest.raises(CatalogFileError, match=f"column {next(iter(bad))} has type"):
            read_cameras(uri)


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(CatalogFileError, match="does not exist"):
        read_cameras(tmp_path / "nope.parquet")
    junk = tmp_path / "junk.parquet"
    junk.write_text("camera_id,lat\n")
    with pytest.raises(CatalogFileError, match="cannot be read as Parquet"):
        read_cameras(junk)


def test_resolve_relative_uris(tmp_path: Path) -> None:
    path = write_example_catalog(tmp_path / "ex.parquet")
    cat = read_cameras(path)
    assert cat.resolve("cameras/x.jpg") == str(tmp_path.resolve() / "cameras" / "x.jpg")
    assert cat.resolve("https://h/x.jpg") == "https://h/x.jpg"
    assert cat.resolve("/abs/x.jpg") == "/abs/x.jpg"
    mem = read_cameras(write_raw([good_row(1)], "memory://bucket/dir/c.parquet"))
    assert mem.resolve("cameras/x.jpg") == "memory://bucket/dir/cameras/x.jpg"


def test_bundled_examples_match_the_generators(tmp_path: Path) -> None:
    examples = Path(__file__).resolve().parents[1] / "examples"
    assert read_cameras(examples / "cameras.parquet").rows == example_cameras()
    bundled = pq.read_table(examples / "cameras_with_errors.parquet").to_pylist()
    for row in bundled:
        row["tags"] = dict(row["tags"]) if row["tags"] is not None else None
    assert bundled == [
        {**dict.fromkeys(CAMERA_SCHEMA.names), **r} for r in example_rows_with_errors()
    ]
    cat = read_cameras(write_example_with_errors(tmp_path / "bad.parquet"))
    assert [e.row for e in cat.errors] == [8, 9, 10, 11, 12]
    assert len(cat.rows) == 8


def test_example_catalog_is_valid(tmp_path: Path) -> None:
    rows = example_cameras()
    assert len(rows) == 8 and len({r.camera_id for r in rows}) == 8
    cat = read_cameras(write_example_catalog(tmp_path / "ex.parquet"))
    assert cat.ok and cat.rows == rows
    assert sum(not r.enabled for r in rows) == 1


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"camera_id": None}, "camera_id is missing"),
        ({"camera_id": ""}, "camera_id is empty"),
        ({"camera_id": "a b"}, "characters outside"),
        ({"camera_id": "x/../y"}, "characters outside"),
        ({"camera_id": "a" * 129}, "at most 128"),
        ({"camera_id": "ok\n"}, "characters outside"),
        ({"lat": None}, "lat is missing"),
        ({"lat": 90.0001}, "outside [-90, 90]"),
        ({"lat": -91.0}, "outside [-90, 90]"),
        ({"lat": math.nan}, "lat is not finite"),
        ({"lon": 180.5}, "outside [-180, 180]"),
        ({"lon": -math.inf}, "lon is not finite"),
        ({"heading_deg": math.inf}, "heading_deg is not finite"),
        ({"radius_m": math.nan}, "radius_m is not finite"),
        ({"radius_m": 0.0}, "radius_m 0.0 is not positive"),
        ({"image_uri": None}, "image_uri is missing"),
        ({"image_uri": ""}, "image_uri is empty"),
        ({"image_uri": "ftp://host/a.jpg"}, "unsupported scheme"),
        ({"image_uri": "http://"}, "without a host"),
        ({"image_uri": "https://host"}, "without a file path"),
        ({"image_uri": "https://h/a b.jpg"}, "spaces"),
        ({"image_uri": "http:/host/a.jpg"}, "without '//'"),
        ({"image_uri": "http://h:port/a.jpg"}, "malformed URL"),
        ({"image_uri": " a.jpg"}, "whitespace"),
        ({"image_uri": "dir/"}, "a folder"),
        ({"image_uri": "a\x00.jpg"}, "control characters"),
        ({"providers": ["mapillary", "streetview"]}, "unknown provider name(s) 'streetview'"),
        ({"frame_sha256": "abc"}, "frame_sha256"),
        ({"imagery_uri": "gopher://x"}, "imagery_uri has unsupported scheme"),
    ],
)
def test_each_bad_kind_is_reported(change: dict[str, Any], reason: str) -> None:
    rows = [good_row(0), {**good_row(1), **change}, good_row(2)]
    cat = read_cameras(write_raw(rows, f"memory://{uuid.uuid4().hex}/c.parquet"))
    assert [r.camera_id for r in cat.rows] == ["cam-00000", "cam-00002"]
    assert len(cat.errors) == 1
    err = cat.errors[0]
    assert err.row == 1
    assert err.camera_id == change.get("camera_id", "cam-00001")
    assert reason in err.reason


def test_good_uris_are_accepted() -> None:
    for uri in (
        "cameras/a.jpg",
        "/data/frames/a.jpg",
        "https://example.org/cams/a.jpg?t=1",
        "http://127.0.0.1:8080/a.jpg",
        "s3://bucket/frames/a.jpg",
        "memory://x/a.jpg",
        "C:/frames/a.jpg",
    ):
        assert uri_problem(uri, "image_uri") is None, uri
    assert uri_problem("imagery/", "imagery_uri", folder=True) is None


def test_all_problems_of_a_row_and_duplicates() -> None:
    rows = [
        good_row(0),
        {**good_row(1), "lat": 100.0, "lon": math.nan, "image_uri": None},
        {**good_row(2), "camera_id": "cam-00000"},
        {**good_row(3), "camera_id": "cam-00000"},
    ]
    good, errors = validate_rows(rows, frozenset(BUILTIN_PROVIDERS))
    assert [g.camera_id for g in good] == ["cam-00000"]
    assert [e.row for e in errors] == [1, 2, 3]
    assert all(k in errors[0].reason for k in ("lat 100.0", "lon is not finite", "image_uri"))
    assert errors[1].reason == "duplicate camera_id (first at row 0)"
    assert errors[2].reason == "duplicate camera_id (first at row 0)"


def test_lenient_encodings_of_optional_columns() -> None:
    rows = [
        {
            "camera_id": "a",
            "lat": "40.5",
            "lon": 3,
            "image_uri": "a.jpg",
            "providers": "mapillary, local",
            "enabled": "false",
            "tags": '{"site": "s1"}',
        }
    ]
    good, errors = validate_rows(rows, frozenset(BUILTIN_PROVIDERS))
    assert not errors
    assert good[0] == CameraRow(
        "a",
        40.5,
        3.0,
        "a.jpg",
        providers=("mapillary", "local"),
        enabled=False,
        tags={"site": "s1"},
    )
    bad, errors = validate_rows([{**rows[0], "lat": True, "enabled": "maybe"}], None)
    assert not bad and "lat is not a number" in errors[0].reason and "enabled" in errors[0].reason


def test_write_cameras_refuses_bad_rows(tmp_path: Path) -> None:
    dest = tmp_path / "c.parquet"
    with pytest.raises(CatalogValidationError) as exc:
        write_cameras([good_row(0), {**good_row(1), "lat": 95.0}, good_row(0)], dest)
    assert len(exc.value.errors) == 2 and "row 1" in str(exc.value)
    assert not dest.exists()


# --- hypothesis: random bad rows among good ones ------------------------------------------

_VALID_ID_CHARS = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.-"


def _bad_id() -> st.SearchStrategy[tuple[dict[str, Any], str]]:
    bad_chars = st.text(min_size=1, max_size=12).filter(
        lambda s: CAMERA_ID_PATTERN.fullmatch(s) is None
    )
    too_long = st.text(alphabet=_VALID_ID_CHARS, min_size=129, max_size=160)
    return st.one_of(bad_chars, too_long).map(lambda s: ({"camera_id": s}, "camera_id"))


def _out_of_range(col: str, limit: float) -> st.SearchStrategy[tuple[dict[str, Any], str]]:
    above = st.floats(
        min_value=limit, exclude_min=True, allow_infinity=False, allow_subnormal=False
    )
    below = st.floats(
        max_value=-limit, exclude_max=True, allow_infinity=False, allow_subnormal=False
    )
    return st.one_of(above, below).map(lambda x: ({col: x}, f"{col} {x!r} is outside"))


def _non_finite() -> st.SearchStrategy[tuple[dict[str, Any], str]]:
    return st.tuples(
        st.sampled_from(["lat", "lon", "heading_deg", "radius_m"]),
        st.sampled_from([math.nan, math.inf, -math.inf]),
    ).map(lambda t: ({t[0]: t[1]}, f"{t[0]} is not finite"))


_BAD_URIS = st.one_of(
    st.sampled_from(
        [None, "", "   ", "http://", "https:///a.jpg", "ftp://h/a.jpg", "http:/h/a.jpg", "d/"]
    ),
    st.text(alphabet="abcdefghijklmnopqrstuvwxyz", min_size=2, max_size=8).map(
        lambda s: f"{s}x://host/a.jpg"
    ),
    st.text(min_size=1, max_size=5).map(lambda s: f"a{s}\x07.jpg"),
)


def _bad_kind() -> st.SearchStrategy[tuple[dict[str, Any], str]]:
    unknown_provider = st.text(alphabet="abcdefghijklmnopqrstuvwxyz", min_size=1, max_size=10)
    return st.one_of(
        _bad_id(),
        _out_of_range("lat", 90.0),
        _out_of_range("lon", 180.0),
        _non_finite(),
        _BAD_URIS.map(lambda u: ({"image_uri": u}, "image_uri")),
        unknown_provider.filter(lambda p: p not in BUILTIN_PROVIDERS).map(
            lambda p: ({"providers": ["local", p]}, f"unknown provider name(s) {p!r}")
        ),
        st.just(({"camera_id": "__dup__"}, "duplicate camera_id (first at row 0)")),
    )


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n_good=st.integers(min_value=1, max_value=20),
    bad=st.lists(st.tuples(st.integers(min_value=0, max_value=30), _bad_kind()), max_size=8),
)
def test_hypothesis_bad_rows_are_all_reported(
    n_good: int, bad: list[tuple[int, tuple[dict[str, Any], str]]]
) -> None:
    rows: list[dict[str, Any]] = [good_row(i) for i in range(n_good)]
    dup_of = rows[0]["camera_id"]
    expected: dict[int, tuple[str | None, str]] = {}
    for k, (pos, (change, reason)) in enumerate(bad):
        if change.get("camera_id") == "__dup__":
            change = {"camera_id": dup_of}
        row = {**good_row(1000 + k), **change}
        at = 1 + pos % len(rows)  # never before row 0, which the duplicates copy
        rows.insert(at, row)
        expected = {(i + 1 if i >= at else i): v for i, v in expected.items()}
        cid = row["camera_id"]
        expected[at] = (cid if isinstance(cid, str) else None, reason)
    cat = read_cameras(write_raw(rows, f"memory://{uuid.uuid4().hex}/c.parquet"))
    assert {e.row for e in cat.errors} == set(expected)
    for e in cat.errors:
        cid, reason = expected[e.row]
        assert e.camera_id == cid
        assert reason in e.reason, (e, reason)
    assert [r.camera_id for r in cat.rows] == [f"cam-{i:05d}" for i in range(n_good)]
    assert cat.n_rows == len(rows)
