"""POST /localize and the read-only routes, through TestClient with the lifespan running."""

from __future__ import annotations

import numpy as np
import pytest

from tests.service.conftest import (
    N_PLACES,
    kitti_bytes,
    npy_bytes,
    oxford_bytes,
    place_cloud,
    raw_scan,
    rotate_z,
)

OCTET = {"content-type": "application/octet-stream"}


@pytest.mark.parametrize("place,angle", [(3, np.pi / 2), (6, 2.4)])
def test_rotated_query_of_a_mapped_place_is_found_first(client, place, angle):
    query = rotate_z(place_cloud(place), angle)
    r = client.post("/localize", params={"format": "oxford", "top_k": 3}, content=oxford_bytes(query),
                    headers=OCTET)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["answer"]["position"]["x"] == pytest.approx(20.0 * place)
    assert body["matches"][0]["rank"] == 1 and len(body["matches"]) == 3
    assert body["matches"][0]["score"] > body["matches"][1]["score"]
    assert body["matches"][0]["score"] > 0.99  # rotation-invariant: nearly the stored descriptor
    # a score may round a hair above 1 for a perfect match: the distance clamps at 0
    assert body["matches"][0]["distance"] == pytest.approx(
        np.sqrt(max(2 - 2 * body["matches"][0]["score"], 0.0)), abs=1e-5)
    assert body["points"] == 4096
    assert set(body["timings_ms"]) == {"parse", "preprocess", "queue", "encode", "search", "verify_features", "verify", "total"}
    assert body["weights_digest"] == client.get("/ready").json()["weights_digest"]
    assert body["index_id"] == client.get("/index").json()["index_id"]
    assert r.headers["x-request-id"] == body["request_id"]


def test_multipart_npy_preprocessed_gives_the_same_answer_as_raw_body(client):
    query = rotate_z(place_cloud(5), 1.0)
    raw = client.post("/localize", params={"format": "oxford"}, content=oxford_bytes(query), headers=OCTET)
    multi = client.post("/localize", params={"format": "npy", "preprocessed": "true"},
                        files={"scan": ("q.npy", npy_bytes(query), "application/octet-stream")})
    assert raw.status_code == multi.status_code == 200, multi.text
    assert [m["id"] for m in raw.json()["matches"]] == [m["id"] for m in multi.json()["matches"]]
    assert raw.json()["matches"][0]["score"] == pytest.approx(multi.json()["matches"][0]["score"], abs=1e-5)


def test_raw_kitti_scan_is_preprocessed_and_answered(client):
    r = client.post("/localize", content=kitti_bytes(raw_scan(2)), headers=OCTET)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["points"] == 30000 and len(body["matches"]) == 5
    assert body["timings_ms"]["preprocess"] > 0
    ids = [m["id"] for m in body["matches"]]
    assert len(set(ids)) == 5


def test_top_k_larger_than_the_map_returns_every_submap(client):
    r = client.post("/localize", params={"format": "oxford", "top_k": 100},
                    content=oxford_bytes(place_cloud(1)), headers=OCTET)
    assert r.status_code == 200
    assert len(r.json()["matches"]) == N_PLACES


def test_index_submaps_health_ready(client):
    info = client.get("/index").json()
    assert info["count"] == N_PLACES and info["spec"]["dim"] == 256
    assert info["bbox"]["min"][0] == 0.0 and info["bbox"]["max"][0] == 20.0 * (N_PLACES - 1)
    some_id = client.post("/localize", params={"format": "oxford"}, content=oxford_bytes(place_cloud(0)),
                          headers=OCTET).json()["answer"]["submap_id"]
    sub = client.get(f"/submaps/{some_id}")
    assert sub.status_code == 200 and sub.json()["position"]["x"] == 0.0
    missing = client.get("/submaps/999999")
    assert missing.status_code == 404 and missing.json()["error"]["code"] == "not_found"
    assert client.get("/health").json() == {"status": "ok"}
    ready = client.get("/ready")
    assert ready.status_code == 200 and ready.json()["ready"] is True
    assert "/localize" in client.get("/openapi.json").json()["paths"]


def test_metrics_count_requests_by_route_and_status(client):
    client.post("/localize", params={"format": "oxford"}, content=oxford_bytes(place_cloud(0)), headers=OCTET)
    client.post("/localize", content=b"", headers=OCTET)
    text = client.get("/metrics").text
    assert 'rpr_requests_total{method="POST",route="/localize",status="200"} 1.0' in text
    assert 'rpr_requests_total{method="POST",route="/localize",status="422"} 1.0' in text
    assert "rpr_encode_seconds_count 1.0" in text
    assert "rpr_queue_depth 0.0" in text
    assert "rpr_search_seconds_count 1.0" in text
