"""Bing Streetside adapter against a local server speaking its protocol."""

from __future__ import annotations

import json
import re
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
    render_equirect,
    render_face,
)
from werkzeug import Request, Response

from planetcal.tasks.imagery.providers.base import ProviderAuthError, ProviderUnavailable
from planetcal.tasks.imagery.providers.bing import (
    FACE_IDS,
    RETIREMENT,
    BingStreetsideProvider,
    bubble_key,
    quadkey,
)
from planetcal.tasks.imagery.providers.images import InvalidImageError

KEY = "BingKey-TEST-AbCdEf0123456789xyz"
LAT, LON = 47.668687, -122.384795
FACE_BY_ID = {v: k for k, v in FACE_IDS.items()}


@pytest.fixture()
def env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("BING_MAPS_KEY", KEY)


def _bubble(bid: int, east: float, north: float, **kw: Any) -> dict[str, Any]:
    lat, lon = offset(LAT, LON, east, north)
    d = {
        "id": bid,
        "la": lat,
        "lo": lon,
        "al": 45.0,
        "he": 52.286,
        "pi": 0.0,
        "ro": 0.0,
        "cd": "7/17/2014 10:12:00 AM",
        "ml": 3,
        "ne": bid + 1,
        "pr": bid - 1,
    }
    d.update(kw)
    return d


def _metadata_doc(server: HTTPServer) -> dict[str, Any]:
    # Shaped as Microsoft's documented Streetside metadata response.
    return {
        "authenticationResultCode": "ValidCredentials",
        "brandLogoUri": "http://dev.virtualearth.net/Branding/logo_powered_by.png",
        "copyright": "Copyright © 2018 Microsoft and its suppliers.",
        "resourceSets": [
            {
                "estimatedTotal": 1,
                "resources": [
                    {
                        "__type": "StreetsideMetadata:http://schemas.microsoft.com/search/local/ws/rest/v1",
                        "imageHeight": 256,
                        "imageWidth": 256,
                        "imageUrl": server.url_for("/")
                        + "{subdomain}/tiles/hs0203232101212100{faceId}{tileId}?g=6617&key={BingMapsKey}",
                        "imageUrlSubdomains": ["t0", "t1", "t2", "t3"],
                        "vintageEnd": "17 Jul 2014 GMT",
                        "vintageStart": "17 Jul 2014 GMT",
                        "zoomMax": 4,
                        "zoomMin": 1,
                        "he": 52.286,
                        "lat": LAT,
                        "lon": LON,
                        "pi": 0.638,
                        "ro": -0.326,
                    }
                ],
            }
        ],
        "statusCode": 200,
        "statusDescription": "OK",
        "traceId": "x",
    }


def _serve(
    server: HTTPServer, bubbles: list[dict[str, Any]], face_level: int, limit_cap: int | None = None
) -> list[str]:
    served: list[str] = []
    server.expect_request(re.compile(r"/REST/v1/Imagery/Metadata/Streetside/.*")).respond_with_json(
        _metadata_doc(server)
    )

    def bubbles_handler(request: Request) -> Response:
        n, s, e, w = (float(request.args[k]) for k in ("north", "south", "east", "west"))
        inside = [b for b in bubbles if s <= b["la"] < n and w <= b["lo"] < e]
        inside = inside[: int(request.args["count"])]
        # The endpoint answers text/plain with a leading status object.
        return Response(json.dumps([{"elapsed": 0.01}, *inside]), content_type="text/plain")

    server.expect_request("/tiles/cmd/StreetSideBubbleMetaData").respond_with_handler(
        bubbles_handler
    )
    faces = {f: render_face(f, 256 * 2**face_level) for f in FACE_IDS}

    def tile_handler(request: Request) -> Response:
        m = re.fullmatch(r"/(t[0-3])/tiles/hs([0-3]{16})(\d\d)([0-3]*)", request.path)
        assert m is not None, request.path
        assert request.args["key"] == KEY and request.args["g"] == "6617"
        face, q = FACE_BY_ID[m.group(3)], m.group(4)
        assert len(q) == face_level
        x = sum((int(d) & 1) << (len(q) - 1 - i) for i, d in enumerate(q))
        y = sum(((int(d) >> 1) & 1) << (len(q) - 1 - i) for i, d in enumerate(q))
        served.append(m.group(2))
        tile = faces[face][y * 256 : (y + 1) * 256, x * 256 : (x + 1) * 256]
        return Response(encode(tile, 97), content_type="image/jpeg")

    server.expect_request(re.compile(r"/t[0-3]/tiles/hs.*")).respond_with_handler(tile_handler)
    return served


def _provider(server: HTTPServer, **kw: Any) -> BingStreetsideProvider:
    return BingStreetsideProvider(
        base_url=server.url_for(""), tiles_base_url=server.url_for(""), http=FAST, **kw
    )


def test_keys() -> None:
    assert bubble_key(0) == "0" * 16 and bubble_key(5) == "0" * 14 + "11"
    assert quadkey(0, 0, 0) == "" and quadkey(1, 0, 1) == "1" and quadkey(0, 1, 1) == "2"
    assert quadkey(2, 0, 2) == "10" and quadkey(3, 3, 2) == "33"
    assert "2028" in BingStreetsideProvider.terms and "2025" in RETIREMENT


def test_search_and_cube_to_equirect_fetch(
    env: None, httpserver: HTTPServer, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    capture_all_logs(caplog)
    bubbles = [_bubble(1234567, 4, 0), _bubble(1234600, 0, 30, he=140.0), _bubble(1234700, 300, 0)]
    served = _serve(httpserver, bubbles, face_level=0)
    p = _provider(httpserver, face_level=0, cache_dir=tmp_path / "cache")
    recs = p.search(LAT, LON, 40.0)
    assert [r.image_id for r in recs] == ["1234567", "1234600"]
    r = recs[0]
    assert r.camera_type == "spherical" and r.heading_deg == pytest.approx(52.286)
    assert (r.width, r.height) == (1024, 512) and r.alt == 45.0
    assert r.captured_at is not None and (
        r.captured_at.year,
        r.captured_at.month,
        r.captured_at.day,
    ) == (2014, 7, 17)
    out = p.fetch(r, tmp_path / "run")
    assert set(served) == {bubble_key(1234567)} and len(served) == 6
    pano = cv2.imread(str(out))
    assert pano.shape == (512, 1024, 3)
    err = np.abs(pano.astype(int) - render_equirect(1024).astype(int))
    assert np.median(err) <= 2 and np.percentile(err, 99) <= 12  # faces placed and oriented right
    # Pixels are not cached (Microsoft's terms); metadata is.
    cache = tmp_path / "cache" / "bing"
    assert (cache / "records").is_dir() and not (cache / "pixels").exists()
    assert_secret_absent(KEY, caplog, tmp_path)


def test_cube_output_and_quadkeys(env: None, httpserver: HTTPServer, tmp_path: Path) -> None:
    _serve(httpserver, [_bubble(99, 2, 2)], face_level=1)
    p = _provider(httpserver, face_level=1, as_cube=True)
    [r] = p.search(LAT, LON, 40.0)
    assert r.camera_type == "cubemap" and (r.width, r.height) == (6 * 512, 512)
    cube = cv2.imread(str(p.fetch(r, tmp_path)))
    truth = np.concatenate([render_face(f, 512) for f in r.extra["face_order"]], axis=1)
    assert np.median(np.abs(cube.astype(int) - truth.astype(int))) <= 2


def test_empty_area_and_split(env: None, httpserver: HTTPServer) -> None:
    bubbles = [_bubble(1000 + i, (i % 4) * 8 - 12, (i // 4) * 8 - 8) for i in range(12)]
    _serve(httpserver, bubbles, face_level=0)
    p = _provider(httpserver, bubble_count=5)
    recs = p.search(LAT, LON, 40.0)
    assert sorted(r.image_id for r in recs) == sorted(str(b["id"]) for b in bubbles)
    assert sum(1 for req, _ in httpserver.log if "BubbleMetaData" in req.path) > 1
    assert p.search(LAT + 0.5, LON, 40.0) == []


def test_429_then_success_and_persistent_500(
    env: None, httpserver: HTTPServer, tmp_path: Path
) -> None:
    httpserver.expect_oneshot_request("/tiles/cmd/StreetSideBubbleMetaData").respond_with_response(
        Response("busy", status=429, headers={"Retry-After": "0.05"})
    )
    _serve(httpserver, [_bubble(7, 1, 1)], face_level=0)
    p = _provider(httpserver, face_level=0)
    [r] = p.search(LAT, LON, 40.0)
    httpserver.clear_all_handlers()
    httpserver.expect_request(re.compile(r"/t[0-3]/tiles/.*")).respond_with_response(
        Response("down", status=503)
    )
    with pytest.raises(ProviderUnavailable, match="bing: front tile - of bubble 7: HTTP 503"):
        p.fetch(r, tmp_path)


def test_truncated_tile_and_wrong_type(env: None, httpserver: HTTPServer, tmp_path: Path) -> None:
    _serve(httpserver, [_bubble(7, 1, 1)], face_level=0)
    p = _provider(httpserver, face_level=0)
    [r] = p.search(LAT, LON, 40.0)
    httpserver.clear_all_handlers()
    httpserver.expect_oneshot_request(re.compile(r"/t[0-3]/tiles/.*")).respond_with_data(
        jpeg_bytes(256, 256)[:500], content_type="image/jpeg"
    )
    httpserver.expect_request(re.compile(r"/t[0-3]/tiles/.*")).respond_with_data(
        "<xml/>", content_type="text/xml"
    )
    with pytest.raises(InvalidImageError, match="bubble 7.*not a decodable"):
        p.fetch(r, tmp_path)
    with pytest.raises(InvalidImageError, match="content type"):
        p.fetch(r, tmp_path)


def test_bad_key(env: None, httpserver: HTTPServer, caplog: pytest.LogCaptureFixture) -> None:
    capture_all_logs(caplog)
    httpserver.expect_request(
        re.compile(r"/REST/v1/Imagery/Metadata/Streetside/.*")
    ).respond_with_json(
        {
            "authenticationResultCode": "InvalidCredentials",
            "statusCode": 401,
            "statusDescription": "Unauthorized",
            "errorDetails": [
                "Access was denied. You may have entered your credentials incorrectly."
            ],
        },
        status=401,
    )
    with pytest.raises(ProviderAuthError, match="BING_MAPS_KEY") as info:
        _provider(httpserver).search(LAT, LON, 40.0)
    assert_secret_absent(KEY, caplog, extra=str(info.value))
