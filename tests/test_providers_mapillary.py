"""Mapillary Graph API v4 adapter against a local server speaking its protocol."""

from __future__ import annotations

import json
import pickle
from pathlib import Path
from typing import Any

import pytest
from pytest_httpserver import HTTPServer
from test_providers_support import FAST, assert_secret_absent, capture_all_logs, jpeg_bytes, offset
from werkzeug import Request, Response

from planetcal.tasks.imagery.providers.base import (
    ProviderAuthError,
    ProviderError,
    ProviderUnavailable,
)
from planetcal.tasks.imagery.providers.images import InvalidImageError
from planetcal.tasks.imagery.providers.mapillary import FIELDS, MapillaryProvider

TOKEN = "MLY|4242424242|0123456789abcdefSECRET"
LAT, LON = 40.4433, -79.9436


def _image(i: int, east: float, north: float, url: str, **kw: Any) -> dict[str, Any]:
    lat, lon = offset(LAT, LON, east, north)
    d: dict[str, Any] = {
        "id": str(1000 + i),
        "computed_geometry": {"type": "Point", "coordinates": [lon, lat]},
        "geometry": {"type": "Point", "coordinates": [lon + 1e-5, lat]},
        "computed_compass_angle": 10.0 * i,
        "computed_altitude": 270.0 + i,
        "camera_type": "spherical",
        "captured_at": 1_620_000_000_000 + i * 86_400_000,
        "width": 128,
        "height": 64,
        "thumb_2048_url": url,
        "thumb_original_url": url,
        "sequence": f"seq{i % 2}",
        "creator": {"username": "alice", "id": "7"},
    }
    d.update(kw)
    return d


@pytest.fixture()
def env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MAPILLARY_TOKEN", TOKEN)


def _provider(server: HTTPServer, **kw: Any) -> MapillaryProvider:
    return MapillaryProvider(base_url=server.url_for("/v4"), http=FAST, **kw)


def test_search_and_fetch(env: None, httpserver: HTTPServer, tmp_path: Path) -> None:
    url = httpserver.url_for("/cdn/pano.jpg")
    items = [
        _image(0, 30, 0, url),
        _image(1, 5, 0, url),
        _image(
            2,
            0,
            15,
            url,
            camera_type="perspective",
            camera_parameters=[0.8, -0.1, 0.02],
            width=400,
            height=300,
        ),
        _image(3, 300, 0, url),  # in the bbox corner region? no: far outside the radius
        _image(4, 2, 2, url, camera_type="fisheye"),  # not an OpenCV camera: skipped
    ]
    httpserver.expect_request(
        "/v4/images",
        headers={"Authorization": f"OAuth {TOKEN}"},
        query_string=None,
    ).respond_with_json({"data": items})
    httpserver.expect_request("/cdn/pano.jpg").respond_with_data(
        jpeg_bytes(128, 64), content_type="image/jpeg"
    )
    p = _provider(httpserver)
    recs = p.search(LAT, LON, 40.0)
    assert [r.image_id for r in recs] == ["1001", "1002", "1000"]
    req = httpserver.log[0][0]
    assert req.args["fields"] == FIELDS and req.args["limit"] == "2000"
    west, south, east, north = map(float, req.args["bbox"].split(","))
    assert west < LON < east and south < LAT < north
    assert "access_token" not in req.args  # the token travels in the header only
    pano, photo = recs[0], recs[1]
    assert pano.camera_type == "spherical" and pano.heading_deg == 10.0 and pano.alt == 271.0
    assert pano.captured_at is not None and pano.captured_at.year == 2021
    assert (
        pano.sequence_id == "seq1"
        and pano.licence == "CC-BY-SA-4.0"
        and "alice" in (pano.attribution or "")
    )
    assert (pano.lat, pano.lon) == pytest.approx(offset(LAT, LON, 5, 0))  # computed, not raw
    assert photo.camera_type == "perspective"
    assert photo.fx == pytest.approx(0.8 * 400) and (photo.cx, photo.cy) == (200.0, 150.0)
    assert photo.extra["k1"] == -0.1
    out = p.fetch(pano, tmp_path / "dest")
    assert out.is_file() and out.read_bytes() == jpeg_bytes(128, 64)
    # The CDN got no token.
    cdn = [r for r, _ in httpserver.log if r.path == "/cdn/pano.jpg"]
    assert cdn and "Authorization" not in cdn[0].headers


def test_empty_area(env: None, httpserver: HTTPServer) -> None:
    httpserver.expect_request("/v4/images").respond_with_json({"data": []})
    assert _provider(httpserver).search(LAT, LON, 40.0) == []


def test_bbox_split_when_the_limit_is_hit(env: None, httpserver: HTTPServer) -> None:
    url = httpserver.url_for("/cdn/x.jpg")
    everything = [_image(i, (i % 5) * 6 - 12, (i // 5) * 6 - 6, url) for i in range(15)]
    limit = 4

    def handler(request: Request) -> Response:
        w, s, e, n = map(float, request.args["bbox"].split(","))
        inside = [
            it
            for it in everything
            if w <= it["computed_geometry"]["coordinates"][0] < e
            and s <= it["computed_geometry"]["coordinates"][1] < n
        ]
        # Like the real endpoint: at most `limit` results, no paging.
        return Response(
            json.dumps({"data": inside[: int(request.args["limit"])]}),
            content_type="application/json",
        )

    httpserver.expect_request("/v4/images").respond_with_handler(handler)
    p = _provider(httpserver, result_limit=limit)
    recs = p.search(LAT, LON, 40.0)
    assert sorted(r.image_id for r in recs) == sorted(it["id"] for it in everything)
    assert len(httpserver.log) > 5  # the first box and at least one level of quarters


def test_429_with_retry_after_then_success(
    env: None, httpserver: HTTPServer, caplog: pytest.LogCaptureFixture
) -> None:
    httpserver.expect_oneshot_request("/v4/images").respond_with_response(
        Response('{"error": "rate"}', status=429, headers={"Retry-After": "0.05"})
    )
    httpserver.expect_request("/v4/images").respond_with_json(
        {"data": [_image(1, 3, 0, "http://x")]}
    )
    capture_all_logs(caplog)
    recs = _provider(httpserver).search(LAT, LON, 40.0)
    assert [r.image_id for r in recs] == ["1001"]
    assert len(httpserver.log) == 2 and "retrying" in caplog.text and "HTTP 429" in caplog.text


def test_persistent_500(env: None, httpserver: HTTPServer) -> None:
    httpserver.expect_request("/v4/images").respond_with_response(
        Response("Service Unavailable", status=500)
    )
    p = _provider(httpserver)
    with pytest.raises(
        ProviderUnavailable, match="mapillary: image search.*HTTP 500.*gave up after 3 attempts"
    ):
        p.search(LAT, LON, 40.0)
    # The provider still works for the next camera once the service is back.
    httpserver.clear_all_handlers()
    httpserver.expect_request("/v4/images").respond_with_json({"data": []})
    assert p.search(LAT + 0.01, LON, 40.0) == []


def test_truncated_and_wrong_type_and_expired_url(
    env: None, httpserver: HTTPServer, tmp_path: Path
) -> None:
    good = jpeg_bytes(128, 64, seed=3)
    items = [
        _image(1, 3, 0, httpserver.url_for("/cdn/trunc.jpg")),
        _image(2, 4, 0, httpserver.url_for("/cdn/html.jpg")),
        _image(3, 5, 0, httpserver.url_for("/cdn/expired.jpg")),
    ]
    httpserver.expect_request("/v4/images").respond_with_json({"data": items})
    httpserver.expect_request("/cdn/trunc.jpg").respond_with_data(
        good[:400], content_type="image/jpeg"
    )
    httpserver.expect_request("/cdn/html.jpg").respond_with_data(
        "<html>login</html>", content_type="text/html"
    )
    httpserver.expect_request("/cdn/expired.jpg").respond_with_response(
        Response("URL signature expired", status=403)
    )
    httpserver.expect_request("/v4/1003").respond_with_json(
        {"id": "1003", "thumb_2048_url": httpserver.url_for("/cdn/fresh.jpg")}
    )
    httpserver.expect_request("/cdn/fresh.jpg").respond_with_data(good, content_type="image/jpeg")
    p = _provider(httpserver)
    recs = {r.image_id: r for r in p.search(LAT, LON, 40.0)}
    dest = tmp_path / "d"
    with pytest.raises(InvalidImageError, match="1001.*not a decodable image"):
        p.fetch(recs["1001"], dest)
    with pytest.raises(InvalidImageError, match="content type"):
        p.fetch(recs["1002"], dest)
    assert not dest.exists() or not any(dest.iterdir())
    out = p.fetch(recs["1003"], dest)
    assert out.read_bytes() == good


def test_bad_and_missing_credentials(
    httpserver: HTTPServer, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("MAPILLARY_TOKEN", raising=False)
    monkeypatch.delenv("MAPILLARY_ACCESS_TOKEN", raising=False)
    with pytest.raises(ProviderAuthError, match="MAPILLARY_TOKEN"):
        MapillaryProvider(base_url=httpserver.url_for("/v4"))
    monkeypatch.setenv("MAPILLARY_TOKEN", "MLY|bad|token-value-xyz")
    httpserver.expect_request("/v4/images").respond_with_json(
        {
            "error": {
                "message": "Invalid OAuth access token - Cannot parse access token",
                "type": "OAuthException",
                "code": 190,
            }
        },
        status=401,
    )
    with pytest.raises(ProviderAuthError, match="MAPILLARY_TOKEN") as info:
        _provider(httpserver).search(LAT, LON, 40.0)
    assert "token-value-xyz" not in str(info.value)
    assert len(httpserver.log) == 1  # credentials errors are not retried


def test_cache_offline_and_no_token_leak(
    env: None, httpserver: HTTPServer, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    capture_all_logs(caplog)
    img = jpeg_bytes(128, 64, seed=5)
    httpserver.expect_request("/v4/images").respond_with_json(
        {
            "data": [
                _image(1, 3, 0, httpserver.url_for("/cdn/a.jpg")),
                _image(2, 20, 5, httpserver.url_for("/cdn/b.jpg")),
            ]
        }
    )
    httpserver.expect_request("/cdn/a.jpg").respond_with_data(img, content_type="image/jpeg")
    httpserver.expect_request("/cdn/b.jpg").respond_with_data(img, content_type="image/jpeg")
    cache = tmp_path / "cache"
    online = _provider(httpserver, cache_dir=cache)
    recs = online.search(LAT, LON, 40.0)
    paths = [online.fetch(r, tmp_path / "run1") for r in recs]
    n_requests = len(httpserver.log)
    assert n_requests == 3
    # A re-run does not download again, and offline mode needs no server at all.
    again = _provider(httpserver, cache_dir=cache)
    assert again.search(LAT, LON, 40.0) == recs
    offline = MapillaryProvider(
        base_url="http://127.0.0.1:9", cache_dir=cache, offline=True, http=FAST
    )
    assert offline.search(LAT, LON, 40.0) == recs
    assert [r.image_id for r in offline.search(LAT, LON, 10.0)] == [
        "1001"
    ]  # inside the cached circle
    for r, p in zip(recs, paths, strict=True):
        assert offline.fetch(r, tmp_path / "run2").read_bytes() == p.read_bytes()
    assert len(httpserver.log) == n_requests
    with pytest.raises(ProviderError, match="offline"):
        offline.search(LAT + 0.01, LON, 40.0)
    assert_secret_absent(TOKEN, caplog, tmp_path)
    # A used provider still pickles (Dask ships providers to workers).
    clone = pickle.loads(pickle.dumps(online))
    assert clone.search(LAT, LON, 40.0) == recs
