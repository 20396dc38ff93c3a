"""The routes take the runtime through dependencies: a test can swap them; a reload closes the old index."""

from __future__ import annotations

import asyncio
import sqlite3
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from fastapi.testclient import TestClient

from index.records import SubmapRecord
from model.preprocess import PrepareConfig
from service.app import create_app
from service.batcher import BatchResult
from service.runtime import Runtime, get_batcher, get_encoder, get_index
from tests.service.conftest import oxford_bytes, place_cloud

OCTET = {"content-type": "application/octet-stream"}
KEY = "s3cret-key"


def _record(i: int, x: float) -> SubmapRecord:
    return SubmapRecord(id=i, source="fake", run="fake_run", timestamp=1000 + i, x=x, y=-2.0, z=0.5,
                        qw=1.0, qx=0.0, qy=0.0, qz=0.0, yaw=0.0)


class FakeIndex:
    """Two submaps; every search ranks id 42 first."""

    index_id = "fake-index"
    has_clouds = False  # descriptor ranking only: no verification
    prepare_config = PrepareConfig()

    def __init__(self):
        self.records = {42: _record(42, 123.0), 7: _record(7, -5.0)}
        self.searched: list[tuple[int, int]] = []

    def __len__(self):
        return len(self.records)

    def search(self, descriptors, k):
        self.searched.append((len(descriptors), k))
        ids = np.array([[42, 7][:k]] * len(descriptors), dtype=np.int64)
        scores = np.array([[0.9, 0.5][:k]] * len(descriptors), dtype=np.float32)
        return scores, ids

    def metadata(self, ids):
        return [self.records.get(int(i)) for i in ids]

    def get(self, submap_id):
        return self.records.get(int(submap_id))

    def info(self):
        return {"index_id": self.index_id, "count": 2, "kind": "flat", "spec": {"dim": 256},
                "weights_digest": "fake-digest", "built_at": None, "bbox": None, "runs": {"fake_run": 2}}


class FakeEncoder:
    weights_digest = "fake-digest"


class FakeBatcher:
    def __init__(self):
        self.submitted: list[tuple[int, ...]] = []

    async def submit(self, clouds):
        self.submitted.append(clouds.shape)
        return BatchResult(np.zeros((len(clouds), 256), np.float32), encode_ms=1.5, wait_ms=0.25,
                           batch_size=len(clouds))


def test_routes_answer_from_overridden_dependencies_without_loading_anything(make_settings):
    """No lifespan: no encoder, no index, no batcher; the overrides stand in for all three."""
    app = create_app(make_settings())
    fake_index, fake_batcher = FakeIndex(), FakeBatcher()
    client = TestClient(app)  # not entered: the lifespan does not run

    # Without overrides the service says it is not ready, from the dependency.
    r = client.get("/submaps/42")
    assert r.status_code == 503 and r.json()["error"]["code"] == "not_ready"
    assert r.headers["retry-after"] == "1"
    assert client.get("/ready").status_code == 503

    app.dependency_overrides[get_index] = lambda: fake_index
    app.dependency_overrides[get_batcher] = lambda: fake_batcher
    app.dependency_overrides[get_encoder] = FakeEncoder
    sub = client.get("/submaps/42")
    assert sub.status_code == 200, sub.text
    assert sub.json()["position"] == {"x": 123.0, "y": -2.0, "z": 0.5}
    missing = client.get("/submaps/3")
    assert missing.status_code == 404 and "fake-index" in missing.json()["error"]["message"]
    assert client.get("/index").json()["index_id"] == "fake-index"

    r = client.post("/localize", params={"format": "oxford", "preprocessed": "true", "top_k": 2},
                    content=oxford_bytes(place_cloud(1)), headers=OCTET)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["answer"]["submap_id"] == 42 and body["answer"]["position"]["x"] == 123.0
    assert [m["id"] for m in body["matches"]] == [42, 7]
    assert body["index_id"] == "fake-index" and body["weights_digest"] == "fake-digest"
    assert body["batch_size"] == 1 and body["timings_ms"]["encode"] == 1.5
    assert fake_batcher.submitted == [(1, 4096, 3)] and fake_index.searched == [(1, 2)]

    app.dependency_overrides.clear()
    assert client.get("/submaps/42").status_code == 503  # back to the real, unloaded runtime


def test_override_on_a_running_app_replaces_only_that_dependency(make_settings, encoder):
    app = create_app(make_settings(), encoder=encoder)
    with TestClient(app) as client:
        real_id = client.get("/index").json()["index_id"]
        app.dependency_overrides[get_index] = FakeIndex
        assert client.get("/index").json()["index_id"] == "fake-index"
        r = client.post("/localize", params={"format": "oxford"}, content=oxford_bytes(place_cloud(2)),
                        headers=OCTET)  # the real encoder and batcher, the fake index
        assert r.status_code == 200 and r.json()["answer"]["submap_id"] == 42
        assert r.json()["weights_digest"] == encoder.weights_digest
        del app.dependency_overrides[get_index]
        assert client.get("/index").json()["index_id"] == real_id


class _GatedEncoder:
    """The real encoder; once armed, each call waits for the gate (a request held in flight)."""

    def __init__(self, encoder):
        self._encoder = encoder
        self.armed = False
        self.entered = threading.Event()
        self.gate = threading.Event()

    def __getattr__(self, name):
        return getattr(self._encoder, name)

    def encode(self, clouds):
        if self.armed:
            self.entered.set()
            assert self.gate.wait(60), "the test never opened the gate"
        return self._encoder.encode(clouds)


@pytest.fixture
def closed(monkeypatch):
    """Every MapIndex closed during the test, in order."""
    from index.store import MapIndex

    seen: list[MapIndex] = []
    original = MapIndex.close

    def close(self):
        seen.append(self)
        original(self)

    monkeypatch.setattr(MapIndex, "close", close)
    return seen


def _wait_for(condition, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline
        time.sleep(0.01)


def test_reload_closes_the_old_index_after_the_request_in_flight_finishes(
        make_settings, encoder, index_dirs, closed):
    main, second, _ = index_dirs
    gated = _GatedEncoder(encoder)
    app = create_app(make_settings(admin_key=KEY), encoder=gated)
    with TestClient(app) as client, ThreadPoolExecutor(1) as pool:
        rt: Runtime = app.state.runtime
        first = rt.index
        gated.armed = True
        in_flight = pool.submit(client.post, "/localize", params={"format": "oxford"},
                                content=oxford_bytes(place_cloud(3)), headers=OCTET)
        assert gated.entered.wait(30), "the request never reached the encoder"
        gated.armed = False

        r = client.post("/admin/reload", params={"index_dir": str(second)}, headers={"x-api-key": KEY})
        assert r.status_code == 200, r.text
        assert r.json()["previous_index_id"] == first.index_id
        assert rt.index is not first
        assert closed == []  # the request in flight still holds the old index

        gated.gate.set()
        answer = in_flight.result(timeout=60)
        assert answer.status_code == 200, answer.text
        assert answer.json()["index_id"] == first.index_id  # finished on the index it started with
        assert answer.json()["answer"]["position"]["x"] == 60.0
        _wait_for(lambda: closed == [first])
        with pytest.raises(sqlite3.ProgrammingError):  # really closed: its metadata is gone
            first.get(0)
        assert client.get("/index").json()["count"] == 4  # the new one serves

        # With nothing in flight the replaced index is closed at once, and only once.
        replaced = rt.index
        r = client.post("/admin/reload", headers={"x-api-key": KEY})
        assert r.status_code == 200 and r.json()["index_id"] == first.index_id
        assert closed == [first, replaced]
        # A refused reload closes nothing it did not open.
        r = client.post("/admin/reload", params={"index_dir": str(index_dirs[2])},
                        headers={"x-api-key": KEY})
        assert r.status_code == 409 and closed == [first, replaced]
        last = rt.index
    assert closed == [first, replaced, last]  # shutting down closes the current one
    assert rt.index is None


def test_a_cancelled_caller_waits_for_its_thread_before_letting_go():
    """Runtime.run: a thread cannot be stopped, so a cancelled request waits for it to finish
    (its lease on the index must outlive every thread that searches it)."""
    from service.metrics import Metrics

    finished = threading.Event()
    started = threading.Event()

    def work():
        started.set()
        time.sleep(0.3)
        finished.set()
        return 1

    async def go():
        rt = Runtime(settings=None, metrics=Metrics())  # type: ignore[arg-type]
        with ThreadPoolExecutor(1) as pool:
            rt.pool = pool
            task = asyncio.create_task(rt.run(work))
            while not started.is_set():
                await asyncio.sleep(0.005)
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
            return finished.is_set()

    assert asyncio.run(go()) is True
