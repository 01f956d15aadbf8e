"""Importing public camera lists: OpenTrafficCamMap's USA.json, direction words, bad rows."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from planetcal.catalog.cameras import read_cameras, write_cameras
from planetcal.catalog.importers import (
    IMPORTERS,
    Importer,
    ImportFileError,
    ImportReport,
    get_importer,
    heading_from_direction,
    import_list,
    list_importers,
)
from planetcal.catalog.importers.opentrafficcammap import camera_id_for


@pytest.fixture(scope="module")
def usa_report(shared_data: Path) -> ImportReport:
    return import_list("opentrafficcammap", shared_data / "opentrafficcammap" / "USA.json")


def test_usa_import_counts_balance(usa_report: ImportReport) -> None:
    counts = usa_report.counts
    assert counts["total"] == 7029
    assert usa_report.balanced
    rejected = sum(v for k, v in counts.items() if k.startswith("rejected."))
    assert counts["imported"] + rejected == 7029 == counts["imported"] + counts["rejected"]
    # The list's known defects: cameras repeated (Kentucky/Ohio border), rtsp:// URLs with
    # credentials into a private network, one URL that is only a folder.
    assert counts["rejected.duplicate"] >= 30
    assert counts["rejected.unsupported_url"] == 5
    assert counts.get("rejected.bad_url", 0) >= 1
    assert counts["imported"] > 6900
    assert all(r.source_ref and ":" in r.reason for r in usa_report.rejected)
    # Credentials never leak into reasons.
    assert not any("d6supportIT" in r.reason for r in usa_report.rejected)
    details = usa_report.details
    assert details["stream.hls"] + details["stream.still"] == counts["imported"]
    assert sum(v for k, v in details.items() if k.startswith("direction.")) == counts["imported"]
    # N/S/E/W and friends give a hint; "Median", "Both Directions", "NS", ... give none.
    assert details["direction.mapped"] > 3400 and details["direction.none"] > 100
    assert 90 <= details["marked_for_review"] <= 100


def test_usa_rows_are_valid_catalog_rows(usa_report: ImportReport, tmp_path: Path) -> None:
    rows = usa_report.rows
    ids = [r.camera_id for r in rows]
    assert len(set(ids)) == len(ids)
    assert all(re.fullmatch(r"otcm-[a-z0-9-]+-[0-9a-f]{12}", i) for i in ids)
    first = rows[0]  # Alabama/Mobile[0]: "I-10 McDonald Rd", direction "E", M3U8
    assert first.tags["state"] == "Alabama" and first.tags["county"] == "Mobile"
    assert first.name == "I-10 McDonald Rd" == first.tags["description"]
    assert first.heading_deg == 90.0 and first.tags["direction"] == "E"
    assert first.tags["format"] == "M3U8" and first.tags["stream"] == "hls"
    assert first.image_uri.endswith("playlist.m3u8")
    assert first.lat == pytest.approx(30.53555) and first.lon == pytest.approx(-88.23918)
    marked = [r for r in rows if r.tags.get("marked_for_review") == "true"]
    assert marked and all(r.enabled for r in marked)
    assert all(r.image_uri.startswith(("http://", "https://")) for r in rows)
    assert not any(" " in r.image_uri for r in rows)
    # A's writer accepts every row and A's reader reads them back unchanged.
    out = tmp_path / "cameras.parquet"
    write_cameras(rows, out)
    back = read_cameras(out)
    assert back.ok and back.n_rows == len(rows)
    assert [r.camera_id for r in back.rows] == ids
    assert back.rows[0].tags == first.tags


def test_ids_stable_across_imports_and_order(
    usa_report: ImportReport, shared_data: Path, tmp_path: Path
) -> None:
    again = import_list("opentrafficcammap", shared_data / "opentrafficcammap" / "USA.json")
    assert [r.camera_id for r in again.rows] == [r.camera_id for r in usa_report.rows]
    # Reverse every county's list and the order of states: the same cameras, the same ids.
    raw = json.loads((shared_data / "opentrafficcammap" / "USA.json").read_text())
    shuffled = {
        s: {c: list(reversed(cams)) for c, cams in counties.items()}
        for s, counties in reversed(list(raw.items()))
    }
    p = tmp_path / "shuffled.json"
    p.write_text(json.dumps(shuffled))
    rep = import_list("opentrafficcammap", p)
    assert rep.counts["total"] == 7029 and rep.balanced
    # Which duplicate is kept depends on content, not position: exactly the same ids.
    assert sorted(r.camera_id for r in rep.rows) == sorted(r.camera_id for r in usa_report.rows)
    assert rep.counts == usa_report.counts


@pytest.mark.parametrize(
    ("text", "heading", "status"),
    [
        ("N", 0.0, "mapped"),
        ("NE", 45.0, "mapped"),
        ("E", 90.0, "mapped"),
        ("SE", 135.0, "mapped"),
        ("S", 180.0, "mapped"),
        ("SW", 225.0, "mapped"),
        ("W", 270.0, "mapped"),
        ("NW", 315.0, "mapped"),
        ("NNE", 22.5, "mapped"),
        ("Eastbound", 90.0, "mapped"),
        ("Northbound", 0.0, "mapped"),
        ("Southbound", 180.0, "mapped"),
        ("Westbound", 270.0, "mapped"),
        ("NB", 0.0, "mapped"),
        ("s/b", 180.0, "mapped"),
        ("E.B.", 90.0, "mapped"),
        ("north bound", 0.0, "mapped"),
        ("North-East", 45.0, "mapped"),
        ("southwestbound", 225.0, "mapped"),
        ("looking north", 0.0, "mapped"),
        ("  w  ", 270.0, "mapped"),
        ("45", 45.0, "mapped"),
        ("-90°", 270.0, "mapped"),
        (135, 135.0, "mapped"),
        ("Both Directions", None, "none"),
        ("Median", None, "none"),
        ("Unknown", None, "none"),
        ("NS", None, "none"),
        ("WE", None, "none"),
        ("NA", None, "none"),
        ("Any", None, "none"),
        ("U", None, "none"),
        ("Outbound", None, "none"),
        ("360", None, "none"),
        (None, None, "missing"),
        ("", None, "missing"),
        ("over the bridge", None, "unrecognized"),
        ("999", None, "unrecognized"),
        (True, None, "unrecognized"),
    ],
)
def test_direction_mapping(text: object, heading: float | None, status: str) -> None:
    assert heading_from_direction(text) == (heading, status)


def _write(tmp_path: Path, data: object) -> Path:
    p = tmp_path / "list.json"
    p.write_text(json.dumps(data))
    return p


def _cam(**kw: object) -> dict[str, object]:
    base: dict[str, object] = {
        "description": "Main St",
        "latitude": "40.1",
        "longitude": "-80.2",
        "url": "https://example.org/cam/1.jpg",
        "encoding": "JPEG",
        "format": "IMAGE_STREAM",
    }
    base.update(kw)
    return base


def test_bad_rows_are_reported_with_reasons(tmp_path: Path) -> None:
    data = {
        "Ohio": {
            "Franklin": [
                _cam(),  # ok, string coordinates
                _cam(latitude="forty", url="https://example.org/2.jpg"),
                _cam(latitude=91.0, url="https://example.org/3.jpg"),
                _cam(latitude=0, longitude=0, url="https://example.org/4.jpg"),
                _cam(url=""),
                _cam(url=None),
                _cam(),  # exact duplicate of the first
                _cam(latitude="40.2", longitude="-80.2"),  # same URL, 11 km away
                _cam(url="rtsp://admin:secret@10.0.0.5:554/", format="M3U8"),
                _cam(url="http://192.168.1.20/snap.jpg"),
                "not an object",
                _cam(url=" https://example.org/a b.jpg ", markedForReview=True, direction="SW"),
                _cam(
                    url="https://example.org/live/playlist.m3u8", format="M3U8", updateRate=300000
                ),
            ],
            "Broken": {"not": "a list"},
        },
        "Nowhere": ["not", "an", "object"],
    }
    rep = import_list("opentrafficcammap", _write(tmp_path, data))
    assert rep.balanced and rep.counts["total"] == 15
    codes = [(r.source_ref, r.code) for r in rep.rejected]
    assert codes == [
        ("Ohio/Franklin[1]", "bad_coordinates"),
        ("Ohio/Franklin[2]", "bad_coordinates"),
        ("Ohio/Franklin[3]", "bad_coordinates"),
        ("Ohio/Franklin[4]", "missing_url"),
        ("Ohio/Franklin[5]", "missing_url"),
        ("Ohio/Franklin[6]", "duplicate"),
        ("Ohio/Franklin[7]", "duplicate_url"),
        ("Ohio/Franklin[8]", "unsupported_url"),
        ("Ohio/Franklin[9]", "unsupported_url"),
        ("Ohio/Franklin[10]", "malformed"),
        ("Ohio/Broken", "malformed"),
        ("Nowhere", "malformed"),
    ]
    assert "secret" not in " ".join(r.reason for r in rep.rejected)
    assert re.search(r"listed 11\d{3} m away", rep.rejected[6].reason)
    ok, spaced, hls = rep.rows
    assert ok.lat == 40.1 and ok.heading_deg is None and "direction" not in ok.tags
    assert spaced.image_uri == "https://example.org/a%20b.jpg"
    assert spaced.tags["marked_for_review"] == "true" and spaced.heading_deg == 225.0
    assert hls.tags["stream"] == "hls" and hls.tags["update_rate_ms"] == "300000"
    assert ok.camera_id == camera_id_for("Ohio", "https://example.org/cam/1.jpg", 40.1, -80.2)


def test_file_errors_and_registry(tmp_path: Path) -> None:
    with pytest.raises(ImportFileError, match="does not exist"):
        import_list("opentrafficcammap", tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ImportFileError, match="not readable JSON"):
        import_list("opentrafficcammap", bad)
    with pytest.raises(ImportFileError, match="expected an object of states"):
        import_list("opentrafficcammap", _write(tmp_path, [1, 2]))
    with pytest.raises(ValueError, match="unknown camera list format 'nope'.*opentrafficcammap"):
        get_importer("nope")
    assert "opentrafficcammap" in list_importers()
    assert all(isinstance(cls(), Importer) for cls in IMPORTERS.values())


# --- CLI: planetcal catalog import-list / sites / plan ----------------------------------------


def test_cli_import_list_sites_and_plan(shared_data: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from planetcal.flows.cli import app

    runner = CliRunner()
    usa = shared_data / "opentrafficcammap" / "USA.json"
    out = tmp_path / "cameras.parquet"
    rej = tmp_path / "rejected.csv"
    res = runner.invoke(
        app,
        [
            "catalog",
            "import-list",
            "opentrafficcammap",
            str(usa),
            "--out",
            str(out),
            "--rejected",
            str(rej),
        ],
    )
    assert res.exit_code == 1, res.output  # entries were rejected: "ran, found problems"
    assert "7,029" in res.output and "duplicate" in res.output
    cat = read_cameras(out)
    assert cat.ok and cat.n_rows > 6900
    lines = rej.read_text().splitlines()
    assert lines[0] == "source_ref,code,reason" and len(lines) - 1 + cat.n_rows == 7029

    res = runner.invoke(app, ["catalog", "sites", str(out), "--out", str(tmp_path / "sites.json")])
    assert res.exit_code == 0, res.output
    assert "cameras per site" in res.output and "grouped in" in res.output
    sites = json.loads((tmp_path / "sites.json").read_text())
    assert sum(len(s["camera_ids"]) for s in sites) == cat.n_rows

    res = runner.invoke(
        app, ["catalog", "plan", str(out), "--format", "markdown", "--workers", "2,100,1000"]
    )
    assert res.exit_code == 0, res.output
    assert "| 1,000 |" in res.output and "imagery searches" in res.output

    res = runner.invoke(app, ["catalog", "import-list", "nope", str(usa), "--out", str(out)])
    assert res.exit_code == 2 and "unknown camera list format" in res.output


def test_cli_import_list_clean_list_exits_0(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from planetcal.flows.cli import app

    src = _write(tmp_path, {"Ohio": {"Franklin": [_cam()]}})
    res = CliRunner().invoke(
        app,
        [
            "catalog",
            "import-list",
            "opentrafficcammap",
            str(src),
            "--out",
            str(tmp_path / "c.parquet"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert read_cameras(tmp_path / "c.parquet").n_rows == 1
