"""Google Street View (Map Tiles API) adapter against a local server speaking its protocol."""

from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from pytest_httpserver import HTTPServer
from test_providers_support import (
    FAST,
    assert_secret_absent,
    capture_all_logs,
    encode,
    jpeg_bytes,
    offset,
)
from werkzeug import Request, Response

from planetcal.tasks.imagery.providers.base import (
    ProviderAuthError,
    ProviderError,
    ProviderUnavailable,
)
from planetcal.tasks.imagery.providers.gsv import OPT_IN_ENV, GoogleStreetViewProvider
from planetcal.tasks.imagery.providers.images import InvalidImageError

KEY = "AIzaSyTEST-google-key-0123456789"
LAT, LON = 37.7793, -122.4193
TILE = 64  # small tiles keep the test fast; the protocol is the same at 512


@pytest.fixture()
def env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GOOGLE_MAPS_API_KEY", KEY)
    monkeypatch.setenv(OPT_IN_ENV, "1")


def _meta(pano_id: str, east: float, north: float, **kw: Any) -> dict[str, Any]:
    lat, lon = offset(LAT, LON, east, north)
    d = {
        "panoId": pano_id,
        "lat": lat,
        "lng": lon,
        "originalLat": lat,
        "originalLng": lon,
        "originalElevationAboveEgm96": 12.5,
        "heading": 80.0,
        "tilt": 90.0,
        "roll": 0.0,
        "imageHeight": 2 * TILE * 2,  # zmax = 2: 4 x 2 tiles at the top zoom
        "imageWidth": 4 * TILE * 2,
        "tileHeight": TILE,
        "tileWidth": TILE,
        "date": "2023-05",
        "copyright": "From the Owner, Google",
    }
    d.update(kw)
    return d


def _tile(z: int, x: int, y: int) -> np.ndarray:
    # A flat colour per tile position, so the stitched layout can be checked.
    return np.full((TILE, TILE, 3), (40 * x + 20, 60 * y + 30, 10 * z + 50), np.uint8)


def _serve(
    server: HTTPServer, metas: dict[str, dict[str, Any]], ids: list[str], status: str = "OK"
) -> None:
    server.expect_request("/maps/api/streetview/metadata").respond_with_json(
        {
            "status": status,
            "copyright": "© Google",
            "date": "2023-05",
            "pano_id": ids[0] if ids else None,
            "location": {"lat": LAT, "lng": LON},
        }
    )
    server.expect_request("/v1/createSession", method="POST").respond_with_json(
        {
            "session": "sess-123",
            "expiry": str(int(time.time()) + 3600),
            "tileWidth": TILE,
            "tileHeight": TILE,
            "imageFormat": "jpeg",
        }
    )
    server.expect_request("/v1/streetview/panoIds", method="POST").respond_with_json(
        {"panoIds": ids}
    )

    def metadata(request: Request) -> Response:
        m = metas.get(request.args.get("panoId", ""))
        if m is None:
            return Response('{"error": {"code": 404, "message": "not found"}}', status=404)
        import json

        return Response(json.dumps(m), content_type="application/json")

    server.expect_request("/v1/streetview/metadata").respond_with_handler(metadata)

    def tiles(request: Request) -> Response:
        z, x, y = (int(v) for v in request.path.rsplit("/", 3)[1:])
        assert request.args["session"] == "sess-123" and request.args["panoId"] in metas
        return Response(encode(_tile(z, x, y)), content_type="image/jpeg")

    server.expect_request(re.compile(r"/v1/streetview/tiles/\d+/\d+/\d+")).respond_with_handler(
        tiles
    )


def _provider(server: HTTPServer, **kw: Any) -> GoogleStreetViewProvider:
    return GoogleStreetViewProvider(
        base_url=server.url_for(""), static_base_url=server.url_for(""), http=FAST, **kw
    )


def test_opt_in_is_required(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GOOGLE_MAPS_API_KEY", KEY)
    monkeypatch.delenv(OPT_IN_ENV, raising=False)
    with pytest.raises(ProviderError, match=f"opt-in.*no caching.*{OPT_IN_ENV}=1"):
        GoogleStreetViewProvider()
    monkeypatch.setenv(OPT_IN_ENV, "1")
    with pytest.raises(ProviderError, match="cannot run offline"):
        GoogleStreetViewProvider(offline=True, cache_dir="/tmp")
    assert (
        GoogleStreetViewProvider.cache_pixels is False
        and GoogleStreetViewProvider.cache_metadata is False
    )


def test_search_and_stitched_fetch(
    env: None, httpserver: HTTPServer, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    capture_all_logs(caplog)
    metas = {
        "P1": _meta("P1", 5, 0),
        "P2": _meta("P2", 0, 25, heading=200.0),
        "P3": _meta("P3", 400, 0),
    }
    _serve(httpserver, metas, ["P1", "", "P2", "P1", "P3"])
    p = _provider(httpserver, zoom=1, cache_dir=tmp_path / "cache")
    recs = p.search(LAT, LON, 40.0)
    assert [r.image_id for r in recs] == ["P1", "P2"]  # deduplicated, P3 beyond the radius
    r = recs[0]
    assert (
        r.camera_type == "spherical"
        and r.heading_deg == 80.0
        and (r.pitch_deg, r.roll_deg) == (0.0, 0.0)
    )
    assert (r.width, r.height) == (2 * TILE, TILE) and r.alt == 12.5
    assert r.captured_at is not None and (r.captured_at.year, r.captured_at.month) == (2023, 5)
    assert r.attribution == "From the Owner, Google" and r.uri is None
    static = httpserver.log[0][0]
    assert (
        static.args["key"] == KEY
        and static.args["source"] == "outdoor"
        and static.args["radius"] == "40"
    )
    body = httpserver.log[2][0].get_json()  # the panoIds POST
    assert body["locations"] and all({"lat", "lng"} <= set(loc) for loc in body["locations"])
    assert len(body["locations"]) <= 100 and body["radius"] > 0
    out = p.fetch(r, tmp_path / "run")
    img = cv2.imread(str(out))
    assert img.shape == (TILE, 2 * TILE, 3)
    # zoom 1: 2 x 1 tiles of TILE px; each half is its tile's colour.
    for x in range(2):
        patch = img[
            TILE // 4 : 3 * TILE // 4, x * TILE + TILE // 4 : x * TILE + 3 * TILE // 4
        ].reshape(-1, 3)
        assert np.abs(np.median(patch, axis=0) - _tile(1, x, 0)[0, 0]).max() <= 3
    # Terms: nothing of Google's lands in the cache folder.
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").rglob("*"))
    assert_secret_absent(KEY, caplog, tmp_path)


def test_tilt_and_roll_are_levelled_or_reported(
    env: None, httpserver: HTTPServer, tmp_path: Path
) -> None:
    metas = {"P1": _meta("P1", 5, 0, tilt=93.0, roll=-1.5)}
    _serve(httpserver, metas, ["P1"])
    raw = _provider(httpserver, zoom=0, level=False).search(LAT, LON, 40.0)[0]
    assert raw.pitch_deg == pytest.approx(3.0) and raw.roll_deg == pytest.approx(-1.5)
    lev = _provider(httpserver, zoom=0).search(LAT, LON, 40.0)[0]
    assert (lev.pitch_deg, lev.roll_deg) == (0.0, 0.0) and lev.extra[
        "published_pitch_deg"
    ] == pytest.approx(3.0)
    assert cv2.imread(str(_provider(httpserver, zoom=0).fetch(lev, tmp_path))).shape == (
        TILE // 2,
        TILE,
        3,
    )


@pytest.mark.parametrize(
    ("status", "error", "match"),
    [
        ("OVER_QUERY_LIMIT", ProviderUnavailable, "OVER_QUERY_LIMIT"),
        ("REQUEST_DENIED", ProviderAuthError, "REQUEST_DENIED.*GOOGLE_MAPS_API_KEY"),
        ("INVALID_REQUEST", ProviderError, "INVALID_REQUEST"),
    ],
)
def test_static_metadata_status_codes(
    env: None, httpserver: HTTPServer, status: str, error: type, match: str
) -> None:
    _serve(httpserver, {}, [], status=status)
    with pytest.raises(error, match=match):
        _provider(httpserver).search(LAT, LON, 40.0)


def test_empty_area(env: None, httpserver: HTTPServer) -> None:
    _serve(httpserver, {}, [], status="ZERO_RESULTS")
    assert _provider(httpserver).search(LAT, LON, 40.0) == []
    assert len(httpserver.log) == 1  # the free metadata call answered it


def test_429_then_success_and_persistent_500_on_tiles(
    env: None, httpserver: HTTPServer, tmp_path: Path
) -> None:
    httpserver.expect_oneshot_request("/v1/streetview/panoIds").respond_with_response(
        Response(
            '{"error": {"code": 429, "status": "RESOURCE_EXHAUSTED"}}',
            status=429,
            headers={"Retry-After": "0.05"},
        )
    )
    metas = {"P1": _meta("P1", 5, 0)}
    _serve(httpserver, metas, ["P1"])
    p = _provider(httpserver, zoom=0)
    [rec] = p.search(LAT, LON, 40.0)
    httpserver.clear_all_handlers()
    httpserver.expect_request("/v1/streetview/metadata").respond_with_json(metas["P1"])
    httpserver.expect_request(re.compile(r"/v1/streetview/tiles/.*")).respond_with_response(
        Response("x", status=500)
    )
    with pytest.raises(ProviderUnavailable, match="gsv: tile 0/0/0 of panorama P1: HTTP 500"):
        p.fetch(rec, tmp_path)


def test_truncated_tile_and_wrong_type(env: None, httpserver: HTTPServer, tmp_path: Path) -> None:
    metas = {"P1": _meta("P1", 5, 0)}
    _serve(httpserver, metas, ["P1"])
    p = _provider(httpserver, zoom=0)
    [rec] = p.search(LAT, LON, 40.0)
    httpserver.clear_all_handlers()
    httpserver.expect_request("/v1/streetview/metadata").respond_with_json(metas["P1"])
    httpserver.expect_oneshot_request(re.compile(r"/v1/streetview/tiles/.*")).respond_with_data(
        jpeg_bytes(TILE, TILE)[:200], content_type="image/jpeg"
    )
    httpserver.expect_request(re.compile(r"/v1/streetview/tiles/.*")).respond_with_data(
        "<html>quota</html>", content_type="text/html"
    )
    with pytest.raises(InvalidImageError, match="not a decodable image"):
        p.fetch(rec, tmp_path)
    with pytest.raises(InvalidImageError, match="content type"):
        p.fetch(rec, tmp_path)
    assert not any(tmp_path.glob("*.jpg"))


def test_bad_key(env: None, httpserver: HTTPServer, caplog: pytest.LogCaptureFixture) -> None:
    capture_all_logs(caplog)
    httpserver.expect_request("/maps/api/streetview/metadata").respond_with_json({"status": "OK"})
    httpserver.expect_request("/v1/createSession").respond_with_json(
        {
            "error": {
                "code": 403,
                "message": f"API key not valid. key={KEY}",
                "status": "PERMISSION_DENIED",
            }
        },
        status=403,
    )
    with pytest.raises(ProviderAuthError, match="GOOGLE_MAPS_API_KEY") as info:
        _provider(httpserver).search(LAT, LON, 40.0)
    assert_secret_absent(KEY, caplog, extra=str(info.value))
