"""POST /admin/reload: an atomic index swap behind an API key, absent without a key."""

from __future__ import annotations

from fastapi.testclient import TestClient

from service.app import create_app
from tests.service.conftest import oxford_bytes, place_cloud

KEY = "s3cret-key"


def _client(make_settings, encoder, **kw):
    return TestClient(create_app(make_settings(**kw), encoder=encoder))


def test_reload_route_is_off_without_a_configured_key(make_settings, encoder, index_dirs):
    with _client(make_settings, encoder) as c:
        r = c.post("/admin/reload", headers={"x-api-key": ""})
        assert r.status_code == 404
        assert "/admin/reload" not in c.get("/openapi.json").json()["paths"]


def test_reload_refused_without_or_with_a_wrong_key_changes_nothing(make_settings, encoder, index_dirs):
    with _client(make_settings, encoder, admin_key=KEY) as c:
        before = c.get("/index").json()
        for headers in ({}, {"x-api-key": "wrong"}, {"x-api-key": KEY + "x"}):
            r = c.post("/admin/reload", params={"index_dir": str(index_dirs[1])}, headers=headers)
            assert r.status_code == 401, r.text
            assert r.json()["error"]["code"] == "unauthorized"
        assert c.get("/index").json() == before


def test_reload_with_the_key_swaps_the_index(make_settings, encoder, index_dirs):
    main, second, foreign = index_dirs
    with _client(make_settings, encoder, admin_key=KEY) as c:
        old = c.get("/index").json()
        r = c.post("/admin/reload", params={"index_dir": str(second)}, headers={"x-api-key": KEY})
        assert r.status_code == 200, r.text
        assert r.json()["previous_index_id"] == old["index_id"]
        new = c.get("/index").json()
        assert new["index_id"] == r.json()["index_id"] != old["index_id"]
        assert new["count"] == 4
        q = c.post("/localize", params={"format": "oxford"}, content=oxford_bytes(place_cloud(102)),
                   headers={"content-type": "application/octet-stream"}).json()
        assert q["index_id"] == new["index_id"] and q["answer"]["position"]["x"] == 40.0

        # An index built with other weights is refused, and the current one stays.
        r = c.post("/admin/reload", params={"index_dir": str(foreign)}, headers={"x-api-key": KEY})
        assert r.status_code == 409 and r.json()["error"]["code"] == "index_mismatch"
        assert c.get("/index").json()["index_id"] == new["index_id"]

        # Without index_dir the configured folder is read again.
        r = c.post("/admin/reload", headers={"x-api-key": KEY})
        assert r.status_code == 200 and r.json()["index_id"] == old["index_id"]
