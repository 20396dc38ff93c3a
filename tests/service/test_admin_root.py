"""POST /admin/reload opens only indexes under the reload root, and checks its key in constant time."""

from __future__ import annotations

import os

from fastapi.testclient import TestClient

from service.app import create_app

KEY = "root-test-key"
H = {"x-api-key": KEY}


def _client(make_settings, encoder, **kw):
    return TestClient(create_app(make_settings(admin_key=KEY, **kw), encoder=encoder))


def test_reload_opens_folders_under_the_root_by_name_or_path(make_settings, encoder, index_dirs):
    main, second, _ = index_dirs
    with _client(make_settings, encoder) as c:  # default root: the folder holding index_dir
        r = c.post("/admin/reload", params={"index_dir": second.name}, headers=H)
        assert r.status_code == 200 and r.json()["count"] == 4, r.text
        r = c.post("/admin/reload", params={"index_dir": str(main)}, headers=H)
        assert r.status_code == 200 and r.json()["count"] == 8, r.text


def test_reload_outside_the_root_is_forbidden_and_changes_nothing(make_settings, encoder, index_dirs,
                                                                 tmp_path):
    main, second, _ = index_dirs
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    link = main.parent / f"link-out-{os.getpid()}"
    link.symlink_to(outside)
    try:
        with _client(make_settings, encoder) as c:
            before = c.get("/index").json()
            for target in [str(outside), "../..", "/", "/etc", f"{main.name}/../..", link.name]:
                r = c.post("/admin/reload", params={"index_dir": target}, headers=H)
                assert r.status_code == 403, (target, r.text)
                assert r.json()["error"]["code"] == "forbidden"
                assert "reload_root" in r.json()["error"]["message"]
                assert str(main.parent) not in r.text  # the answer does not show where the root is
            r = c.post("/admin/reload", params={"index_dir": "a\0b"}, headers=H)
            assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_request"
            r = c.post("/admin/reload", params={"index_dir": "no-such-index"}, headers=H)
            assert r.status_code == 404 and "'no-such-index' does not exist" in r.json()["error"]["message"]
            assert c.get("/index").json() == before
    finally:
        link.unlink()


def test_a_configured_reload_root_is_the_only_place_reloads_open(make_settings, encoder, index_dirs,
                                                               tmp_path):
    main, second, foreign = index_dirs
    with _client(make_settings, encoder, reload_root=tmp_path) as c:
        r = c.post("/admin/reload", params={"index_dir": str(second)}, headers=H)
        assert r.status_code == 403, r.text
        r = c.post("/admin/reload", headers=H)  # the configured folder itself stays reloadable
        assert r.status_code == 200, r.text
        # a mismatch names the folder as the client did, not by the server's path
    with _client(make_settings, encoder) as c:
        r = c.post("/admin/reload", params={"index_dir": foreign.name}, headers=H)
        assert r.status_code == 409 and str(foreign.parent) not in r.text, r.text


def test_the_key_is_compared_in_constant_time(make_settings, encoder, monkeypatch):
    """Every wrong key, short, long or of the right length, goes through hmac.compare_digest."""
    import hmac

    calls = []
    real = hmac.compare_digest

    def counted(a, b):
        calls.append((len(a), len(b)))
        return real(a, b)

    monkeypatch.setattr(hmac, "compare_digest", counted)
    with _client(make_settings, encoder) as c:
        for key in ["", "x", KEY[:-1] + "X", KEY + "-longer", KEY]:
            r = c.post("/admin/reload", headers={"x-api-key": key})
            assert r.status_code == (200 if key == KEY else 401), r.text
    assert len(calls) == 5 and {a for a, _ in calls} == {32}  # digests: the length does not show
