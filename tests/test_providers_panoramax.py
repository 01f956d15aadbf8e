"""Panoramax (STAC API) adapter against a local server speaking its protocol."""

from __future__ import annotations

import json
import math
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
from planetcal.tasks.imagery.providers.panoramax import PanoramaxProvider

LAT, LON = 48.8566, 2.3522


def _item(
    i: int, east: float, north: float, href: str, fov: float = 360, **props: Any
) -> dict[str, Any]:
    lat, lon = offset(LAT, LON, east, north)
    p: dict[str, Any] = {
        "datetime": f"2024-0{1 + i % 9}-15T10:00:00+00:00",
        "view:azimuth": 45.0 + i,
        "pers:interior_orientation": {
            "camera_manufacturer": "GoPro",
            "camera_model": "Max",
            "field_of_view": fov,
            "sensor_array_dimensions": [128, 64] if fov == 360 else [400, 300],
        },
        "license": "CC-BY-SA-4.0",
        "providers": [{"name": "bob", "roles": ["producer"]}],
    }
    p.update(props)
    return {
        "type": "Feature",
        "stac_version": "1.0.0",
        "id": f"pic-{i}",
        "collection": f"seq-{i % 2}",
        "geometry": {"type": "Point", "coordinates": [lon, lat]},
        "bbox": [lon, lat, lon, lat],
        "properties": p,
        "assets": {
            "hd": {"href": href, "type": "image/jpeg", "roles": ["data"]},
            "sd": {"href": href + "?sd", "type": "image/jpeg", "roles": ["visual"]},
            "thumb": {"href": href + "?thumb", "type": "image/jpeg", "roles": ["thumbnail"]},
        },
        "links": [],
    }


def _fc(features: list[dict[str, Any]], next_href: str | None = None) -> dict[str, Any]:
    links: list[dict[str, Any]] = [{"rel": "self", "href": "http://x/api/search"}]
    if next_href:
        links.append({"rel": "next", "href": next_href, "type": "application/geo+json"})
    return {"type": "FeatureCollection", "features": features, "links": links}


def _provider(server: HTTPServer, **kw: Any) -> PanoramaxProvider:
    return PanoramaxProvider(base_url=server.url_for("/px"), http=FAST, **kw)


@pytest.fixture(autouse=True)
def _no_token(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("PANORAMAX_TOKEN", raising=False)


def test_search_pages_and_fetch(httpserver: HTTPServer, tmp_path: Path) -> None:
    href = httpserver.url_for("/px/api/pictures/p/hd.jpg")
    page1 = [_item(0, 25, 0, href), _item(1, 3, 0, href)]
    page2 = [
        _item(2, 0, 10, href, fov=70, **{"pers:pitch": 2.5, "pers:roll": -1.0}),
        _item(3, 500, 0, href),
    ]
    httpserver.expect_request("/px/api/search", query_string={"page": "2"}).respond_with_json(
        _fc(page2)
    )
    httpserver.expect_request("/px/api/search").respond_with_json(
        _fc(page1, next_href=httpserver.url_for("/px/api/search") + "?page=2")
    )
    httpserver.expect_request("/px/api/pictures/p/hd.jpg").respond_with_data(
        jpeg_bytes(128, 64), content_type="image/jpeg"
    )
    p = _provider(httpserver)
    recs = p.search(LAT, LON, 40.0)
    assert [r.image_id for r in recs] == ["pic-1", "pic-2", "pic-0"]
    first = httpserver.log[0][0]
    assert first.args["limit"] == "100" and len(first.args["bbox"].split(",")) == 4
    sphere, photo = recs[0], recs[1]
    assert sphere.camera_type == "spherical" and sphere.heading_deg == 46.0
    assert (
        sphere.licence == "CC-BY-SA-4.0"
        and sphere.attribution == "bob"
        and sphere.sequence_id == "seq-1"
    )
    assert sphere.uri == href  # the HD asset
    assert photo.camera_type == "perspective" and (photo.pitch_deg, photo.roll_deg) == (2.5, -1.0)
    assert photo.fx == pytest.approx(200.0 / math.tan(math.radians(35.0)))
    out = p.fetch(sphere, tmp_path)
    assert out.read_bytes() == jpeg_bytes(128, 64)


def test_empty_area(httpserver: HTTPServer) -> None:
    httpserver.expect_request("/px/api/search").respond_with_json(_fc([]))
    assert _provider(httpserver).search(LAT, LON, 40.0) == []


def test_split_when_a_full_page_has_no_next_link(httpserver: HTTPServer) -> None:
    href = httpserver.url_for("/px/img.jpg")
    everything = [_item(i, (i % 4) * 7 - 10, (i // 4) * 7 - 7, href) for i in range(12)]

    def handler(request: Request) -> Response:
        w, s, e, n = map(float, request.args["bbox"].split(","))
        inside = [
            f
            for f in everything
            if w <= f["geometry"]["coordinates"][0] < e and s <= f["geometry"]["coordinates"][1] < n
        ]
        return Response(
            json.dumps(_fc(inside[: int(request.args["limit"])])),
            content_type="application/geo+json",
        )

    httpserver.expect_request("/px/api/search").respond_with_handler(handler)
    recs = _provider(httpserver, page_limit=5).search(LAT, LON, 40.0)
    assert sorted(r.image_id for r in recs) == sorted(f["id"] for f in everything)


def test_429_then_success_and_persistent_500(httpserver: HTTPServer) -> None:
    httpserver.expect_oneshot_request("/px/api/search").respond_with_response(
        Response("Too Many Requests", status=429, headers={"Retry-After": "0.05"})
    )
    httpserver.expect_request("/px/api/search").respond_with_json(
        _fc([_item(1, 1, 1, "http://x/y.jpg")])
    )
    assert [r.image_id for r in _provider(httpserver).search(LAT, LON, 40.0)] == ["pic-1"]
    httpserver.clear_all_handlers()
    httpserver.expect_request("/px/api/search").respond_with_response(Response("boom", status=502))
    with pytest.raises(ProviderUnavailable, match="panoramax:.*HTTP 502.*3 attempts"):
        _provider(httpserver).search(LAT + 1, LON, 40.0)


def test_truncated_wrong_type_and_cropped_sphere(httpserver: HTTPServer, tmp_path: Path) -> None:
    good = jpeg_bytes(128, 64)
    feats = [
        _item(1, 1, 0, httpserver.url_for("/px/t.jpg")),
        _item(2, 2, 0, httpserver.url_for("/px/h.jpg")),
        _item(3, 3, 0, httpserver.url_for("/px/c.jpg")),
    ]
    httpserver.expect_request("/px/api/search").respond_with_json(_fc(feats))
    httpserver.expect_request("/px/t.jpg").respond_with_data(good[:300], content_type="image/jpeg")
    httpserver.expect_request("/px/h.jpg").respond_with_data(
        '{"error": "x"}', content_type="application/json"
    )
    httpserver.expect_request("/px/c.jpg").respond_with_data(
        jpeg_bytes(128, 40), content_type="image/jpeg"
    )
    p = _provider(httpserver)
    r = {x.image_id: x for x in p.search(LAT, LON, 40.0)}
    with pytest.raises(InvalidImageError, match="pic-1"):
        p.fetch(r["pic-1"], tmp_path)
    with pytest.raises(InvalidImageError, match="content type"):
        p.fetch(r["pic-2"], tmp_path)
    with pytest.raises(ProviderError, match="not 2:1"):
        p.fetch(r["pic-3"], tmp_path)


def test_bad_credentials_on_a_private_instance(
    httpserver: HTTPServer,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
    tmp_path: Path,
) -> None:
    token = "pnx-private-instance-token-987"
    monkeypatch.setenv("PANORAMAX_TOKEN", token)
    capture_all_logs(caplog)
    httpserver.expect_request(
        "/px/api/search", headers={"Authorization": f"Bearer {token}"}
    ).respond_with_json({"message": "Invalid token", "status_code": 401}, status=401)
    with pytest.raises(ProviderAuthError, match="PANORAMAX_TOKEN") as info:
        _provider(httpserver, cache_dir=tmp_path).search(LAT, LON, 40.0)
    assert_secret_absent(token, caplog, tmp_path, extra=str(info.value))
