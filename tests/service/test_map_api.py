"""The API dashboards build on: GET /submaps (paged, bbox, run, GeoJSON, columns), entry clouds,
ETags, CORS, the live metrics summary, the page's routes and the OpenAPI examples."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fastapi.testclient import TestClient

from model.errors import ConfigError
from service.app import create_app
from tests.service.conftest import N_PLACES, oxford_bytes, place_cloud
from tests.service.synthetic_map import synthetic_index

OCTET = {"content-type": "application/octet-stream"}
N_STREET = 2500


@pytest.fixture(scope="module")
def street_dir(tmp_path_factory, encoder):
    return synthetic_index(tmp_path_factory.mktemp("street") / "idx", encoder, N_STREET, runs=3, seed=1)


@pytest.fixture(scope="module")
def street(street_dir, make_settings, encoder):
    """A client over a 2,500-entry synthetic street map (three runs, no stored clouds)."""
    with TestClient(create_app(make_settings(index_dir=street_dir), encoder=encoder)) as c:
        yield c


@pytest.fixture(scope="module")
def street_records(street_dir):
    from index.store import MapIndex

    with MapIndex.open(street_dir, expected_spec=None, verify=False) as index:
        return index.records()


def pages(client, **params):
    out, cursor, n = [], None, 0
    while True:
        r = client.get("/submaps", params={**params, **({"cursor": cursor} if cursor else {})})
        assert r.status_code == 200, r.text
        body = r.json()
        out.append(body)
        cursor = body["next_cursor"]
        n += 1
        assert n < 1000, "paging does not end"
        if cursor is None:
            return out


# ---------------------------------------------------------------- listing and paging

def test_listing_gives_every_entry_in_id_order_as_get_submap_does(client):
    r = client.get("/submaps")
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/json")
    body = r.json()
    assert [s["id"] for s in body["items"]] == list(range(N_PLACES)) and body["next_cursor"] is None
    assert body["items"][3] == client.get("/submaps/3").json()
    # sources are named inside the map, never as the server's paths
    assert all(not s["source"].startswith("/") for s in body["items"])
    geo = client.get("/submaps", params={"format": "geojson"}).json()
    assert [f["properties"]["source"] for f in geo["features"]] == [s["source"] for s in body["items"]]
    assert body["index_id"] == client.get("/index").json()["index_id"]


def test_pages_cover_the_map_once_in_order(street):
    got = [s["id"] for p in pages(street, limit=1000) for s in p["items"]]
    assert got == list(range(N_STREET))
    assert [len(p["items"]) for p in pages(street, limit=1000)] == [1000, 1000, 500]
    exact = pages(street, limit=N_STREET)  # a page that ends exactly at the last entry is the last
    assert len(exact) == 1 and len(exact[0]["items"]) == N_STREET


def test_bbox_and_run_filter_like_a_scan_of_every_record(street, street_records):
    box = (400.0, 300.0, 1250.5, 900.0)
    inside = [r.id for r in street_records if box[0] <= r.x <= box[2] and box[1] <= r.y <= box[3]]
    assert 0 < len(inside) < N_STREET
    got = [s["id"] for p in pages(street, bbox=",".join(map(str, box)), limit=97) for s in p["items"]]
    assert got == inside
    of_run = [r.id for r in street_records if r.run == "run01" and r.id in set(inside)]
    got = [s["id"] for p in pages(street, bbox=",".join(map(str, box)), run="run01", limit=50)
           for s in p["items"]]
    assert got == of_run and all(r.run == "run01" for r in street_records if r.id in set(got))
    one = street_records[17]  # bounds are included: a box that is one point holds that entry
    r = street.get("/submaps", params={"bbox": f"{one.x},{one.y},{one.x},{one.y}"})
    assert [s["id"] for s in r.json()["items"]] == [one.id]
    assert street.get("/submaps", params={"run": "no-such-run"}).json()["items"] == []


@pytest.mark.parametrize("params, expected", [
    ({"bbox": "1,2,3"}, "expected four numbers"),
    ({"bbox": "a,b,c,d"}, "expected four numbers"),
    ({"bbox": "0,0,nan,5"}, "finite"),
    ({"bbox": "10,0,5,5"}, "minx <= maxx"),
    ({"cursor": "not-a-cursor"}, "next_cursor of an earlier page"),
    ({"limit": 10_001}, "at most 10000 for format=json"),
    ({"limit": 10_001, "format": "geojson"}, "at most 10000 for format=geojson"),
    ({"limit": 0}, "limit"),
    ({"format": "xml"}, "format"),
])
def test_bad_listing_parameters_get_422_naming_what_was_expected(street, params, expected):
    r = street.get("/submaps", params=params)
    assert r.status_code == 422, r.text
    assert expected in r.text


def test_columns_carry_the_same_entries_compactly(street, street_records):
    body = street.get("/submaps", params={"format": "columns", "limit": 100_000}).json()
    assert body["next_cursor"] is None and body["runs"] == ["run00", "run01", "run02"]
    assert {k: len(body[k]) for k in ("id", "x", "y", "yaw", "run")} == dict.fromkeys(
        ("id", "x", "y", "yaw", "run"), N_STREET)
    r = street_records[1234]
    i = body["id"].index(r.id)
    assert (body["x"][i], body["y"][i], body["runs"][body["run"][i]]) == (round(r.x, 3), round(r.y, 3), r.run)
    assert math.isclose(body["yaw"][i], r.yaw, abs_tol=1e-4)
    paged = [i for p in pages(street, format="columns", limit=999) for i in p["id"]]
    assert paged == body["id"]


# ---------------------------------------------------------------- GeoJSON

def check_geojson_feature_collection(doc: dict) -> None:
    """The parts of RFC 7946 a FeatureCollection of points must meet."""
    assert doc["type"] == "FeatureCollection" and isinstance(doc["features"], list)
    for f in doc["features"]:
        assert f["type"] == "Feature"
        assert isinstance(f["id"], (int, str))  # 3.2: a string or a number
        assert isinstance(f["properties"], dict)
        g = f["geometry"]
        assert g["type"] == "Point" and len(g["coordinates"]) in (2, 3)
        assert all(isinstance(v, (int, float)) and math.isfinite(v) for v in g["coordinates"])
    for reserved in ("geometry", "properties"):  # 7.1: not members of a FeatureCollection
        assert reserved not in doc


def test_geojson_is_a_valid_feature_collection_of_the_entries(street, street_records):
    r = street.get("/submaps", params={"format": "geojson", "limit": 300, "bbox": "0,0,800,600"})
    assert r.status_code == 200 and r.headers["content-type"] == "application/geo+json"
    doc = r.json()
    check_geojson_feature_collection(doc)
    by_id = {rec.id: rec for rec in street_records}
    for f in doc["features"]:
        rec = by_id[f["id"]]
        assert f["geometry"]["coordinates"] == [rec.x, rec.y] and f["properties"]["run"] == rec.run
        assert 0 <= rec.x <= 800 and 0 <= rec.y <= 600
    assert len(doc["features"]) == 300 and doc["next_cursor"]
    rest = pages(street, format="geojson", limit=10_000, bbox="0,0,800,600", cursor=doc["next_cursor"])
    seen = [f["id"] for f in doc["features"]] + [f["id"] for p in rest for f in p["features"]]
    assert seen == sorted(i for i, rec in by_id.items() if 0 <= rec.x <= 800 and 0 <= rec.y <= 600)


# ---------------------------------------------------------------- ETags

def test_map_data_carries_an_etag_that_answers_304(street, client):
    r = street.get("/submaps", params={"limit": 10})
    tag = r.headers["etag"]
    assert tag.startswith('"') and r.headers["cache-control"] == "no-cache"
    again = street.get("/submaps", params={"limit": 10}, headers={"if-none-match": tag})
    assert again.status_code == 304 and again.content == b"" and again.headers["etag"] == tag
    for header in (f'W/{tag}', f'"other", {tag}', "*"):
        assert street.get("/submaps", params={"limit": 10}, headers={"if-none-match": header}).status_code == 304
    assert street.get("/submaps", params={"limit": 10}, headers={"if-none-match": '"stale"'}).status_code == 200
    others = {street.get("/submaps", params=p).headers["etag"]
              for p in ({"limit": 11}, {"limit": 10, "run": "run01"}, {"limit": 10, "format": "geojson"})}
    assert tag not in others and len(others) == 3
    # the same query on another index is another body, so another tag
    assert client.get("/submaps", params={"limit": 10}).headers["etag"] != tag


# ---------------------------------------------------------------- clouds

def test_entry_cloud_is_decimated_and_placed_in_the_map_frame(client):
    r = client.get("/submaps/3/cloud", params={"max_points": 500})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["frame"] == "entry" and body["metric"] is False  # a benchmark-form submap
    assert len(body["points"]) == 500 < body["stored_points"]
    pts = np.array(body["points"])
    assert pts.shape == (500, 3) and np.isfinite(pts).all()
    # a unit-ball submap scaled to its nominal radius: inside it, and filling most of it
    assert 0.5 * body["unit"] < np.linalg.norm(pts, axis=1).max() <= body["unit"] * 1.01
    placed = np.array(client.get("/submaps/3/cloud", params={"max_points": 500, "frame": "map"}).json()["points"])
    entry = client.get("/submaps/3").json()["position"]  # no orientation stored: moved, not turned
    assert np.allclose(placed - pts, [entry["x"], entry["y"], entry["z"]], atol=0.02)
    small = client.get("/submaps/3/cloud", params={"max_points": 100000})
    assert small.status_code == 422
    etag = r.headers["etag"]
    assert client.get("/submaps/3/cloud", params={"max_points": 500},
                      headers={"if-none-match": etag}).status_code == 304


def test_cloud_404s_say_what_is_missing(client, street):
    for bad in ("-1", "123456789012345678901", "x"):  # past SQLite's 64-bit ids: refused, not a 500
        assert client.get(f"/submaps/{bad}/cloud").status_code == 422
    r = client.get("/submaps/999/cloud")
    assert r.status_code == 404 and "no submap with id 999" in r.json()["error"]["message"]
    r = street.get("/submaps/3/cloud")
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"
    assert "stores no registration clouds" in r.json()["error"]["message"]


# ---------------------------------------------------------------- CORS

def test_no_cross_origin_access_by_default(client):
    r = client.get("/submaps", headers={"origin": "http://dash.example"})
    assert r.status_code == 200 and "access-control-allow-origin" not in r.headers
    pre = client.options("/submaps", headers={"origin": "http://dash.example",
                                              "access-control-request-method": "GET"})
    assert "access-control-allow-origin" not in pre.headers


def test_cors_allows_the_configured_origins_only(make_settings, encoder):
    ok, other = "http://dash.example:8080", "http://evil.example"
    with TestClient(create_app(make_settings(cors_origins=[ok]), encoder=encoder)) as c:
        r = c.get("/submaps", headers={"origin": ok})
        assert r.headers["access-control-allow-origin"] == ok
        assert "etag" in r.headers["access-control-expose-headers"].lower()
        pre = c.options("/localize", headers={"origin": ok, "access-control-request-method": "POST",
                                              "access-control-request-headers": "content-type"})
        assert pre.status_code == 200 and pre.headers["access-control-allow-origin"] == ok
        assert "POST" in pre.headers["access-control-allow-methods"]
        assert "access-control-allow-origin" not in c.get("/submaps", headers={"origin": other}).headers
        assert c.options("/submaps", headers={"origin": other, "access-control-request-method": "GET"}
                         ).status_code == 400
        # errors carry the header too, so a dashboard can read them
        assert c.get("/submaps/999", headers={"origin": ok}).headers["access-control-allow-origin"] == ok


def test_cors_origins_come_from_the_environment_and_are_checked(monkeypatch):
    from service.settings import load_settings

    monkeypatch.setenv("RPR_CORS_ORIGINS", "http://a.example, https://b.example:8443/")
    assert load_settings().cors_origins == ["http://a.example", "https://b.example:8443"]
    monkeypatch.setenv("RPR_CORS_ORIGINS", "*")
    assert load_settings().cors_origins == ["*"]
    monkeypatch.delenv("RPR_CORS_ORIGINS")
    assert load_settings().cors_origins == []
    for bad in ("http://a.example/app", "a.example", "ftp://a.example"):
        monkeypatch.setenv("RPR_CORS_ORIGINS", bad)
        with pytest.raises(ConfigError, match="cors_origins: .*expected origins like"):
            load_settings()


# ---------------------------------------------------------------- live metrics

def test_metrics_summary_counts_localize_requests_and_their_latency(make_settings, encoder):
    with TestClient(create_app(make_settings(), encoder=encoder)) as c:
        for i in range(4):
            r = c.post("/localize", params={"format": "oxford"}, content=oxford_bytes(place_cloud(i)), headers=OCTET)
            assert r.status_code == 200
        c.post("/localize", params={"format": "oxford"}, content=b"xx", headers=OCTET)  # a 422
        for _ in range(3):
            c.get("/ui")
            c.get("/metrics/summary")
        s = c.get("/metrics/summary", params={"window_s": 60}).json()
    assert s["localize"]["count"] == 5 and s["localize"]["errors_per_s"] > 0
    assert s["requests"]["count"] == 5  # the page and its polling are not the traffic it shows
    lat = s["localize"]["latency_ms"]
    assert 0 < lat["p50"] <= lat["p90"] <= lat["p99"] <= 10_000
    assert s["encode_ms"]["p50"] > 0 and s["batch_size_mean"] == 1.0
    assert [r["route"] for r in s["routes"]] == ["/localize"]


def test_live_window_forgets_requests_older_than_the_window():
    from service.live import LiveMetrics
    from service.metrics import Metrics

    now = [0.0]
    m = Metrics()
    live = LiveMetrics(m, clock=lambda: now[0])
    for _ in range(30):  # 30 slow requests in the first 10 s
        m.requests.labels("/localize", "POST", "200").inc()
        m.latency.labels("/localize").observe(0.9)
    now[0] = 10.0
    first = live.summary(window_s=10)
    assert first["localize"]["per_s"] == 3.0 and first["window_s"] == 10.0
    assert 0.5 <= first["localize"]["latency_ms"]["p50"] / 1e3 <= 1.0  # in the (0.5, 1] bucket
    for _ in range(20):  # then 20 fast ones in the next 10 s
        m.requests.labels("/localize", "POST", "200").inc()
        m.latency.labels("/localize").observe(0.004)
    now[0] = 20.0
    second = live.summary(window_s=10)
    assert second["localize"]["per_s"] == 2.0 and second["localize"]["count"] == 20
    assert second["localize"]["latency_ms"]["p99"] <= 5.0
    assert live.summary(window_s=600)["localize"]["count"] == 50  # the whole history when asked


# ---------------------------------------------------------------- the page and the schema

def test_the_page_and_its_assets_are_served_from_the_package(client):
    r = client.get("/", follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == "/ui"
    page = client.get("/ui")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert '<canvas id="map"' in page.text and "http" not in page.text.replace("http-equiv", "")
    js = client.get("/ui/app.js")
    assert js.headers["content-type"].startswith("text/javascript") and "/submaps?" in js.text
    assert client.get("/ui/style.css").headers["content-type"].startswith("text/css")
    for bad in ("/ui/nope.js", "/ui/..%2Fapp.py", "/ui/%2e%2e%2fsettings.py"):
        assert client.get(bad).status_code == 404


def test_openapi_documents_the_map_routes_with_examples(client):
    schema = client.get("/openapi.json").json()
    paths = schema["paths"]
    listing = paths["/submaps"]["get"]
    assert {p["name"] for p in listing["parameters"]} == {"bbox", "run", "limit", "cursor", "format"}
    content = listing["responses"]["200"]["content"]
    assert "example" in content["application/geo+json"]
    assert {"json", "columns"} <= set(content["application/json"]["examples"])
    assert "/submaps/{submap_id}/cloud" in paths and "/metrics/summary" in paths
    assert "example" in paths["/metrics/summary"]["get"]["responses"]["200"]["content"]["application/json"]
    assert "/ui" not in paths and "/" not in paths
    cloud = paths["/submaps/{submap_id}/cloud"]["get"]["responses"]["200"]["content"]["application/json"]["schema"]
    assert schema["components"]["schemas"][cloud["$ref"].rsplit("/", 1)[1]]["examples"]


def test_the_page_is_package_data_of_the_service():
    import fnmatch
    import tomllib
    from pathlib import Path

    import service

    config = tomllib.loads((Path(service.__file__).parents[1] / "pyproject.toml").read_text())
    setuptools = config["tool"]["setuptools"]
    assert "service.routers" in setuptools["packages"]
    globs = setuptools["package-data"]["service"]
    ui = Path(service.__file__).parent / "ui"
    files = sorted(p.relative_to(ui.parent).as_posix() for p in ui.iterdir())
    assert files and all(any(fnmatch.fnmatch(f, g) for g in globs) for f in files), (files, globs)
