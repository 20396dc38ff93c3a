"""The real app, in process (TestClient), under fuzzed requests: bodies, content types,
multipart forms, every scan format, the query and path parameters of every route, headers.

Properties, for every case: no 5xx except 503 with Retry-After; an error carries the one error
body with the answer's request id; no answer shows a server path; and a good request
afterwards gets the same answer as before the case (checked after every case on two cheap
routes, and on a full verified /localize at the end of each test).

A TestClient re-raises any exception that escapes the app, so "every request gets a
response" holds here by construction; ``test_fuzz_server.py`` checks it over TCP.
"""

from __future__ import annotations

import string

import pytest
from fastapi.testclient import TestClient
from hypothesis import given
from hypothesis import strategies as st

from service.app import create_app
from tests.conftest import REPO_ROOT
from tests.service.conftest import kitti_bytes, oxford_bytes, place_cloud, raw_scan
from tests.service.fuzzing import (
    CONTENT_TYPES,
    FORMATS,
    any_scan,
    bool_value,
    check_answer,
    fuzz_settings,
    int_token,
    localize_query,
    multipart,
    path_value,
    scan_bytes,
    text_value,
)

KEY = "fuzz-admin-key"
OCTET = {"content-type": "application/octet-stream"}
# Routes outside the OpenAPI document, fuzzed too.
EXTRA_ROUTES = [("GET", "/metrics"), ("GET", "/"), ("GET", "/ui"), ("GET", "/ui/{name}"),
                ("GET", "/openapi.json"), ("GET", "/docs"), ("GET", "/nope/{name}")]


def normalised(answer):
    """An answer without what may differ between two identical requests (timings, ids, batching)."""
    if isinstance(answer, dict):
        return {k: normalised(v) for k, v in answer.items()
                if k not in ("timings_ms", "request_id", "batch_size")}
    if isinstance(answer, list):
        return [normalised(v) for v in answer]
    if isinstance(answer, float):
        return round(answer, 4)
    return answer


class Fuzzed:
    """One app for the whole module, what its good answers were, and the checks after a case."""

    def __init__(self, client: TestClient, forbidden: list[str]):
        self.c = client
        self.forbidden = forbidden
        self.cases = 0
        self.reference = self._reference_localize()
        self.cheap = self._cheap()

    def _reference_localize(self):
        r = self.c.post("/localize", params={"format": "kitti", "top_k": 3},
                        content=kitti_bytes(raw_scan(3)), headers=OCTET)
        assert r.status_code == 200, r.text
        return normalised(r.json())

    def _cheap(self):
        return [self.c.get("/submaps/1").json(), self.c.get("/index").json(),
                self.c.get("/ready").json()]

    def check(self, r) -> None:
        """The properties of one fuzzed answer, then a good request answered as before."""
        self.cases += 1
        check_answer(r.status_code, dict(r.headers), r.content, self.forbidden)
        assert self._cheap() == self.cheap

    def check_localize(self) -> None:
        assert self._reference_localize() == self.reference


@pytest.fixture(scope="module")
def fuzzed(make_settings, encoder, index_dirs):
    app = create_app(make_settings(admin_key=KEY), encoder=encoder)
    forbidden = [str(index_dirs[0].parent), str(REPO_ROOT)]
    with TestClient(app) as client:
        f = Fuzzed(client, forbidden)
        yield f
        f.check_localize()  # and once more after every test of the module


@fuzz_settings(100)
@given(case=any_scan, query=st.fixed_dictionaries({}, optional={"top_k": st.integers(1, 3).map(str),
                                                               "preprocessed": bool_value}))
def test_scan_bodies_of_every_format(fuzzed, case, query):
    fmt, data = case
    fuzzed.check(fuzzed.c.post("/localize", params={"format": fmt, "verify": "false", **query},
                               content=data, headers=OCTET))


@fuzz_settings(40)
@given(ctype=CONTENT_TYPES, body=st.binary(max_size=300), route=st.sampled_from(["/localize", "/localize/batch"]))
def test_content_types(fuzzed, ctype, body, route):
    fuzzed.check(fuzzed.c.post(route, params={"format": "oxford", "verify": "false"}, content=body,
                               headers={"content-type": ctype}))


@fuzz_settings(60)
@given(form=st.sampled_from(FORMATS).flatmap(lambda f: st.tuples(st.just(f), multipart(scan_bytes(f)))),
       route=st.sampled_from(["/localize", "/localize/batch"]))
def test_multipart_forms(fuzzed, form, route):
    fmt, (ctype, body) = form
    fuzzed.check(fuzzed.c.post(route, params={"format": fmt, "verify": "false"}, content=body,
                               headers={"content-type": ctype}))


@fuzz_settings(60)
@given(query=localize_query, good_scan=st.booleans(), route=st.sampled_from(["/localize", "/localize/batch"]))
def test_localize_query_parameters(fuzzed, query, good_scan, route):
    scan = oxford_bytes(place_cloud(2)) if good_scan else b"\0" * 24
    if route == "/localize":
        r = fuzzed.c.post(route, params=query, content=scan, headers=OCTET)
    else:
        r = fuzzed.c.post(route, params=query, files=[("scans", ("a.bin", scan)), ("scans", ("b.bin", scan))])
    fuzzed.check(r)


def _routes(app) -> list[tuple[str, str, list[str]]]:
    """(method, path template, query parameter names) of every documented route, and a few more."""
    out = []
    for path, ops in app.openapi()["paths"].items():
        for method, op in ops.items():
            names = [p["name"] for p in op.get("parameters", []) if p["in"] == "query"]
            out.append((method.upper(), path, names))
    return out + [(m, p, []) for m, p in EXTRA_ROUTES]


@fuzz_settings(120)
@given(data=st.data())
def test_path_and_query_parameters_of_every_route(fuzzed, data):
    method, template, names = data.draw(st.sampled_from(_routes(fuzzed.c.app)), label="route")
    path = template
    while "{" in path:
        name = path[path.index("{") + 1:path.index("}")]
        path = path.replace("{" + name + "}", data.draw(path_value(), label=name), 1)
    query = data.draw(st.dictionaries(st.sampled_from(names + ["junk"]),
                                      st.one_of(int_token, text_value, bool_value), max_size=4),
                      label="query")
    method = data.draw(st.sampled_from([method, method, method, "PUT", "DELETE", "HEAD", "PATCH"]),
                       label="method")
    headers = {"x-api-key": KEY} if data.draw(st.booleans(), label="key") else {}
    if method == "POST" and template == "/admin/reload":
        query.setdefault("index_dir", data.draw(st.sampled_from([".", "..", "/", "/etc", "index_foreign",
                                                                 "../../..", "nope", "", "a\0b"])))
    fuzzed.check(fuzzed.c.request(method, path, params=query, headers=headers,
                                  content=data.draw(st.binary(max_size=64), label="body") if method == "POST" else None))


@fuzz_settings(40)
@given(rid=st.one_of(st.text(alphabet=string.ascii_letters + string.digits + "._:-", min_size=1, max_size=70),
                     st.text(alphabet=string.printable, max_size=80)),
       route=st.sampled_from(["/health", "/submaps/1", "/submaps/99999999999999999999999", "/nope"]))
def test_client_request_ids_are_kept_only_when_well_formed(fuzzed, rid, route):
    from service.middleware import REQUEST_ID

    r = fuzzed.c.get(route, headers={"x-request-id": rid})
    fuzzed.check(r)
    if REQUEST_ID.fullmatch(rid):
        assert r.headers["x-request-id"] == rid
    else:
        assert r.headers["x-request-id"] != rid and REQUEST_ID.fullmatch(r.headers["x-request-id"])


def test_the_cases_of_the_report(fuzzed):
    """Issue 13's 500s: a 21-digit id, PLY/PCD headers with a non-numeric count or a short SIZE."""
    r = fuzzed.c.get("/submaps/123456789012345678901")
    assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_parameters"
    fuzzed.check(r)
    for fmt, data in [
        ("ply", b"ply\nformat ascii 1.0\nelement vertex many\nproperty float x\nend_header\n"),
        ("pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 a 1\nPOINTS 1\nDATA ascii\n1 2 3\n"),
        ("pcd", b"FIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 1\nDATA binary\n" + b"\0" * 12),
    ]:
        r = fuzzed.c.post("/localize", params={"format": fmt}, content=data, headers=OCTET)
        assert r.status_code == 422 and r.json()["error"]["code"] == "scan_format", r.text
        fuzzed.check(r)
    fuzzed.check_localize()


def test_an_unexpected_error_is_answered_with_the_request_id(make_settings, encoder):
    """An exception no handler knows: 500 with the one error body, its id in body and header."""
    from service.runtime import get_index

    app = create_app(make_settings(), encoder=encoder)

    def broken():
        raise RuntimeError("boom")

    app.dependency_overrides[get_index] = broken
    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.get("/submaps/1", headers={"x-request-id": "trace-42"})
    assert r.status_code == 500
    assert r.json() == {"error": {"code": "internal", "message": "internal error (RuntimeError); see "
                                  "the server log"}, "request_id": "trace-42"}
    assert r.headers["x-request-id"] == "trace-42"


def test_answers_name_sources_relative_to_the_map_and_weights_by_digest(fuzzed, index_dirs):
    sub = fuzzed.c.get("/submaps/1").json()
    assert sub["source"] == "map_run/pointcloud_20m/1000001.bin"
    info = fuzzed.c.get("/index").json()
    assert set(info) == {"index_id", "count", "kind", "spec", "weights_digest", "built_at", "bbox", "runs",
                         "calibrated", "calibration_current"}
    assert info["runs"] == {"map_run": 8}
    ready = fuzzed.c.get("/ready").json()
    assert ready["weights_source"].startswith(("seeded-init", "sha256:"))
    r = fuzzed.c.post("/localize", params={"format": "oxford", "verify": "false"},
                      content=oxford_bytes(place_cloud(5)), headers=OCTET)
    assert [m["source"] for m in r.json()["matches"]][0] == "map_run/pointcloud_20m/1000005.bin"
    fuzzed.check(r)


def test_the_request_id_is_in_the_access_log_of_each_request(fuzzed, caplog):
    import logging

    with caplog.at_level(logging.INFO, logger="rpr.access"):
        answers = [fuzzed.c.get(p) for p in ("/health", "/submaps/99999", "/submaps/1")]
    logged = [r.request_id for r in caplog.records if r.name == "rpr.access"]
    sent = [r.headers["x-request-id"] for r in answers]
    assert logged == sent and len(set(sent)) == 3
    assert answers[1].json()["request_id"] == sent[1]
