"""The real server: uvicorn on a free loopback port, talked to with httpx over TCP."""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import httpx
import numpy as np
import pytest
import uvicorn

from service.app import create_app
from tests.service.conftest import oxford_bytes, place_cloud, rotate_z

OCTET = {"content-type": "application/octet-stream"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def serve(make_settings, encoder):
    """Start uvicorn in a thread with the given settings; yields the base URL."""
    servers = []

    def start(**overrides):
        port = free_port()
        app = create_app(make_settings(port=port, **overrides), encoder=encoder)
        server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_config=None,
                                               access_log=False))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        servers.append((server, thread))
        deadline = time.monotonic() + 60
        while not server.started:
            assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
            time.sleep(0.05)
        return f"http://127.0.0.1:{port}"

    yield start
    for server, thread in servers:
        server.should_exit = True
        thread.join(timeout=30)


def test_real_server_answers_over_tcp(serve):
    url = serve()
    with httpx.Client(base_url=url, timeout=30) as c:
        assert c.get("/health").json() == {"status": "ok"}
        assert c.get("/ready").json()["ready"] is True
        r = c.post("/localize", params={"format": "oxford", "top_k": 2},
                   content=oxford_bytes(rotate_z(place_cloud(4), 3.0)), headers=OCTET)
        assert r.status_code == 200, r.text
        assert r.json()["answer"]["position"]["x"] == 80.0
        assert "rpr_request_seconds_bucket" in c.get("/metrics").text


def test_concurrent_requests_share_encoder_batches(serve):
    url = serve(max_wait_ms=20)
    queries = [oxford_bytes(rotate_z(place_cloud(i % 8), 0.1 * i)) for i in range(8)]

    async def go():
        async with httpx.AsyncClient(base_url=url, timeout=60) as c:
            return await asyncio.gather(*(c.post("/localize", params={"format": "oxford"},
                                                 content=q, headers=OCTET) for q in queries))

    responses = asyncio.run(go())
    assert all(r.status_code == 200 for r in responses)
    assert max(r.json()["batch_size"] for r in responses) > 1
    assert [r.json()["answer"]["position"]["x"] for r in responses] == [20.0 * (i % 8) for i in range(8)]


def test_full_queue_answers_503_with_retry_after(serve):
    url = serve(max_batch=1, queue_size=1, max_wait_ms=0)
    query = oxford_bytes(place_cloud(1))

    async def go():
        async with httpx.AsyncClient(base_url=url, timeout=60) as c:
            return await asyncio.gather(*(c.post("/localize", params={"format": "oxford"},
                                                 content=query, headers=OCTET) for _ in range(16)))

    responses = asyncio.run(go())
    statuses = [r.status_code for r in responses]
    assert set(statuses) <= {200, 503} and 200 in statuses
    refused = [r for r in responses if r.status_code == 503]
    assert refused, "16 concurrent requests against a queue of 1 should overflow it"
    assert all(r.headers["retry-after"] == "1" and r.json()["error"]["code"] == "overloaded"
               for r in refused)


def test_content_length_over_the_limit_is_refused_before_the_body_is_sent(serve):
    url = serve(max_body_bytes=100_000)
    port = int(url.rsplit(":", 1)[1])
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(b"POST /localize HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n"
                  b"Content-Length: 1000000000\r\n\r\n")  # announce 1 GB, send none of it
        reply = ""
        while '"request_id"' not in reply:  # headers and body may come in separate packets
            chunk = s.recv(65536).decode("latin-1")
            if not chunk:
                break
            reply += chunk
    assert reply.startswith("HTTP/1.1 413"), reply[:200]
    assert '"payload_too_large"' in reply


def test_demo_queries_find_rotated_places_and_rank_them(serve, index_dirs, tmp_path):
    from service.demo import Query, run_queries, spread

    assert spread(list(range(10)), 4) == [0, 3, 6, 9] and spread([1, 2], 5) == [1, 2]
    queries = []
    for i in (1, 5):
        path = tmp_path / f"{i}.bin"
        path.write_bytes(oxford_bytes(rotate_z(place_cloud(i), 1.0 + i)))
        pose = np.eye(4)
        pose[:2, 3] = (20.0 * i, 5.0)
        queries.append(Query(str(i), path, pose, fmt="oxford", preprocessed=True))
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\0" * 10)
    queries.append(Query("bad", bad, np.eye(4), "oxford", True))
    rows = run_queries(serve(), queries, index_dirs[0])
    assert [r["rank"] for r in rows[:2]] == [1, 1]
    assert [r["desc_rank"] for r in rows[:2]] == [1, 1]  # first by descriptor too
    assert all(r["error_m"] == 0.0 and r["nearest_m"] == 0.0 for r in rows[:2])
    assert all(r["status"] in ("matched", "ambiguous", "unknown") for r in rows[:2])
    assert rows[2] == {"scan": "bad", "error": "scan_format"}


def test_demo_queries_that_pass_a_mapped_place_come_first(small_town):
    from datasets.layout import read_scan_poses
    from service.demo import TRUE_MATCH_M, raw_scan_queries

    run = sorted(p.name for p in small_town.iterdir() if (p / "scan_poses.csv").is_file())[-1]
    poses = read_scan_poses(small_town / run)
    mapped = np.array([[poses[-1].x, poses[-1].y]])  # a map that holds only the run's last place
    queries = raw_scan_queries(small_town, run, 3, mapped)
    assert len(queries) == 3 and len({q.label for q in queries}) == 3
    assert queries[0].label == str(poses[-1].timestamp)  # the one near a mapped place first
    near = [q for q in queries if np.hypot(q.east - mapped[0, 0], q.north - mapped[0, 1]) <= TRUE_MATCH_M]
    assert near and queries[:len(near)] == near


def test_demo_queries_are_raw_scans_spread_along_a_simulated_run(small_town):
    from datasets.layout import read_scan_poses
    from service.demo import raw_scan_queries

    run = sorted(p.name for p in small_town.iterdir() if (p / "scan_poses.csv").is_file())[-1]
    raw = raw_scan_queries(small_town, run, 3)
    assert len(raw) == 3 and all(q.fmt == "kitti" and not q.preprocessed and q.path.is_file() for q in raw)
    assert len({q.label for q in raw}) == 3  # spread over the run, not one scan thrice
    truth = {str(p.timestamp): p for p in read_scan_poses(small_town / run)}
    for q in raw:  # the ground truth travels with the query
        assert (q.east, q.north) == pytest.approx((truth[q.label].x, truth[q.label].y))
        turn = q.yaw - truth[q.label].yaw
        assert np.cos(turn) == pytest.approx(1.0)  # the same heading (+-pi are one)
