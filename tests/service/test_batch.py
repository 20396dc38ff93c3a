"""POST /localize/batch: one encoder call for several scans, the same answers as one by one."""

from __future__ import annotations

import pytest

from tests.service.conftest import oxford_bytes, place_cloud, rotate_z


def test_batch_answers_equal_single_answers(client):
    queries = [rotate_z(place_cloud(p), a) for p, a in [(1, 0.3), (4, 2.0), (7, -1.2)]]
    files = [("scans", (f"q{i}.bin", oxford_bytes(q), "application/octet-stream"))
             for i, q in enumerate(queries)]
    batch = client.post("/localize/batch", params={"format": "oxford", "top_k": 4}, files=files)
    assert batch.status_code == 200, batch.text
    results = batch.json()["results"]
    assert len(results) == 3
    assert all(r["batch_size"] == 3 for r in results)  # one encoder call held all three
    for q, res in zip(queries, results, strict=True):
        single = client.post("/localize", params={"format": "oxford", "top_k": 4},
                             content=oxford_bytes(q), headers={"content-type": "application/octet-stream"})
        s = single.json()
        assert [m["id"] for m in s["matches"]] == [m["id"] for m in res["matches"]]
        for a, b in zip(s["matches"], res["matches"], strict=True):
            assert a["score"] == pytest.approx(b["score"], abs=1e-4)
    assert [r["answer"]["position"]["x"] for r in results] == [20.0, 80.0, 140.0]


def test_batch_names_the_bad_scan(client):
    files = [("scans", ("good.bin", oxford_bytes(place_cloud(1)), "application/octet-stream")),
             ("scans", ("short.bin", b"\x00" * 20, "application/octet-stream"))]
    r = client.post("/localize/batch", params={"format": "oxford"}, files=files)
    assert r.status_code == 422
    assert r.json()["error"]["code"] == "scan_format"
    assert "scan 1 (short.bin)" in r.json()["error"]["message"]


def test_batch_needs_a_multipart_form(client):
    r = client.post("/localize/batch", content=oxford_bytes(place_cloud(1)),
                    headers={"content-type": "application/octet-stream"})
    assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_request"
