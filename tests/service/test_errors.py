"""Every bad input gets its status and stable code, and changes nothing for the next request."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from tests.service.conftest import kitti_bytes, npy_bytes, oxford_bytes, place_cloud, rotate_z

OCTET = {"content-type": "application/octet-stream"}
GOOD = oxford_bytes(rotate_z(place_cloud(2), 0.7))

_nan = place_cloud(3).copy()
_nan[10, 1] = np.nan
_far = place_cloud(3) * 3.0  # right count, zero mean, but outside [-1, 1]

BAD = [
    # (name, params, body, status, code)
    ("empty body", {}, b"", 422, "empty_scan"),
    ("kitti bytes not a multiple of 16", {}, b"\x00" * 100, 422, "scan_format"),
    ("oxford bytes not a multiple of 24", {"format": "oxford"}, GOOD[:-5], 422, "scan_format"),
    ("NaN coordinate", {"format": "oxford"}, oxford_bytes(_nan), 422, "scan_values"),
    ("too few points after ground removal", {}, kitti_bytes(np.random.default_rng(0).normal(size=(200, 3))),
     422, "point_count"),
    ("unknown format", {"format": "las"}, GOOD, 415, "unknown_format"),
    ("not an npy file", {"format": "npy"}, b"\x93NUMPY garbage", 422, "scan_format"),
    ("npy of the wrong shape", {"format": "npy"}, npy_bytes(np.zeros((10, 2))), 422, "scan_format"),
    ("preprocessed but not benchmark form", {"format": "oxford", "preprocessed": "true"},
     oxford_bytes(_far), 422, "not_benchmark_form"),
    ("preprocessed but too few points", {"format": "oxford", "preprocessed": "true"},
     oxford_bytes(place_cloud(1)[:4000]), 422, "not_benchmark_form"),
    ("top_k zero", {"format": "oxford", "top_k": 0}, GOOD, 422, "invalid_parameters"),
    ("top_k over 100", {"format": "oxford", "top_k": 101}, GOOD, 422, "invalid_parameters"),
    ("top_k not a number", {"format": "oxford", "top_k": "five"}, GOOD, 422, "invalid_parameters"),
    ("preprocessed not a boolean", {"format": "oxford", "preprocessed": "maybe"}, GOOD, 422,
     "invalid_parameters"),
]


@pytest.mark.parametrize("name,params,body,status,code", BAD, ids=[b[0] for b in BAD])
def test_bad_input_gets_its_status_and_code(client, name, params, body, status, code):
    r = client.post("/localize", params=params, content=body, headers=OCTET)
    assert r.status_code == status, r.text
    err = r.json()
    assert err["error"]["code"] == code
    assert err["error"]["message"]
    assert err["request_id"] == r.headers["x-request-id"]


def test_bad_inputs_do_not_change_the_next_answer(client):
    before = client.post("/localize", params={"format": "oxford"}, content=GOOD, headers=OCTET).json()
    for _, params, body, _, _ in BAD:
        client.post("/localize", params=params, content=body, headers=OCTET)
    after = client.post("/localize", params={"format": "oxford"}, content=GOOD, headers=OCTET).json()
    assert [m["id"] for m in before["matches"]] == [m["id"] for m in after["matches"]]
    assert before["matches"][0]["score"] == pytest.approx(after["matches"][0]["score"], abs=1e-6)


def test_multipart_without_a_file_is_refused(client):
    body = (b'--XyZ\r\nContent-Disposition: form-data; name="note"\r\n\r\nno scan here\r\n'
            b"--XyZ--\r\n")
    r = client.post("/localize", content=body, headers={"content-type": "multipart/form-data; boundary=XyZ"})
    assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_request"


def test_broken_multipart_is_refused(client):
    r = client.post("/localize", content=b"--nope", headers={"content-type": "multipart/form-data"})
    assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_request"


def test_unknown_route_and_method_have_the_error_body(client):
    r = client.get("/nowhere")
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"
    r = client.get("/localize")
    assert r.status_code == 405 and r.json()["error"]["code"] == "method_not_allowed"


@pytest.fixture
def strict_client(make_settings, encoder):
    settings = make_settings(max_body_bytes=100_000, max_points=5000)
    with TestClient(create_app(settings, encoder=encoder)) as c:
        yield c


def test_body_over_the_size_limit_is_413(strict_client):
    r = strict_client.post("/localize", content=b"\x00" * 100_016, headers=OCTET)
    assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large"


def test_streamed_body_over_the_size_limit_is_413(strict_client):
    def chunks():  # no Content-Length: the limit is enforced while reading
        for _ in range(20):
            yield b"\x00" * 16_000

    r = strict_client.post("/localize", content=chunks(), headers=OCTET)
    assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large"


def test_too_many_points_is_422(strict_client):
    r = strict_client.post("/localize", content=kitti_bytes(np.ones((6000, 3))), headers=OCTET)
    assert r.status_code == 422 and r.json()["error"]["code"] == "point_count"
    assert "5000" in r.json()["error"]["message"]
