"""Replicated serving (``service.replicas``): N servers on one port, rolling reload of a rebuilt index.

The in-process tests watch an index folder that is swapped as ``rpr-index build`` swaps it
(``datasets.files.replace_dir``); the last one runs ``rpr-serve --replicas 2`` for real.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest

from datasets.files import replace_dir, staging_dir
from service.replicas import manifest_index_id, reload_turn
from tests.service.conftest import oxford_bytes, place_cloud

REPO = Path(__file__).resolve().parents[2]


def _swap_in(source: Path, target: Path) -> str:
    """Put a copy of the index ``source`` at ``target`` the way a rebuild does; its index_id."""
    staged = staging_dir(target)
    shutil.rmtree(staged)
    shutil.copytree(source, staged)
    replace_dir(staged, target)
    return manifest_index_id(target)


def _wait(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_a_watched_index_folder_is_reloaded_and_ready_says_which(tmp_path, index_dirs, make_settings, encoder):
    from fastapi.testclient import TestClient

    from service.app import create_app

    main, second, foreign = index_dirs
    served = tmp_path / "index"
    first_id = _swap_in(main, served)
    app = create_app(make_settings(index_dir=served, watch_index_s=0.1), encoder=encoder)
    with TestClient(app) as client:
        body = client.get("/ready").json()
        assert body["index_id"] == body["index_on_disk"] == first_id and body["replica"] is None
        second_id = _swap_in(second, served)
        _wait(lambda: client.get("/ready").json()["index_id"] == second_id, 15, "the reload")
        assert client.get("/ready").json()["index_on_disk"] == second_id
        assert client.get("/index").json()["count"] == 4
        # a generation that does not fit the encoder: the replica keeps serving the one it has
        _swap_in(foreign, served)
        _wait(lambda: client.get("/ready").json()["index_on_disk"] != second_id, 15, "the new generation")
        time.sleep(0.5)
        r = client.get("/ready")
        assert r.status_code == 200 and r.json()["index_id"] == second_id
        scan = oxford_bytes(place_cloud(101))
        assert client.post("/localize?format=oxford&preprocessed=true&verify=false", content=scan,
                           headers={"content-type": "application/octet-stream"}).status_code == 200


def test_without_watching_nothing_polls_the_folder(tmp_path, index_dirs, make_settings, encoder):
    from fastapi.testclient import TestClient

    from service.app import create_app

    served = tmp_path / "index"
    first_id = _swap_in(index_dirs[0], served)
    with TestClient(create_app(make_settings(index_dir=served), encoder=encoder)) as client:
        _swap_in(index_dirs[1], served)
        time.sleep(0.5)
        body = client.get("/ready").json()
        assert body["index_id"] == first_id and body["index_on_disk"] is None


def test_reload_turns_never_overlap(tmp_path):
    lock = tmp_path / "reload.lock"
    spans: list[tuple[float, float]] = []

    async def replica():
        async with reload_turn(lock, poll_s=0.01):
            start = time.monotonic()
            await asyncio.sleep(0.1)
            spans.append((start, time.monotonic()))

    async def main():
        await asyncio.gather(*(replica() for _ in range(3)))

    asyncio.run(main())
    spans.sort()
    assert len(spans) == 3 and all(a[1] <= b[0] for a, b in zip(spans, spans[1:], strict=False))


def test_replica_settings_split_the_cores_unless_set(make_settings, tmp_path):
    from model.encoder import default_workers
    from service.replicas import DEFAULT_WATCH_S, replica_settings

    s = replica_settings(make_settings(), 2, tmp_path / "lock")
    assert s.watch_index_s == DEFAULT_WATCH_S and s.reload_lock == tmp_path / "lock"
    assert s.encode_workers == max(1, default_workers() // 2) and s.verify_threads == 1
    s = replica_settings(make_settings(encode_workers=3, verify_threads=2, watch_index_s=0.5), 2, tmp_path / "lock")
    assert (s.encode_workers, s.verify_threads, s.watch_index_s) == (3, 2, 0.5)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ready_burst(url: str, n: int = 12) -> list[dict]:
    """``n`` GET /ready at once, each on its own connection (so the kernel spreads them)."""
    def one(_):
        try:
            with httpx.Client(timeout=10) as c:
                r = c.get(f"{url}/ready")
                return r.json() if r.status_code == 200 else None
        except httpx.HTTPError:
            return None

    with ThreadPoolExecutor(n) as pool:
        return [b for b in pool.map(one, range(n)) if b]


def test_two_replicas_share_one_port_and_roll_a_rebuilt_index(tmp_path, index_dirs):
    main, second, _ = index_dirs
    served = tmp_path / "index"
    first_id = _swap_in(main, served)
    port = _free_port()
    log = tmp_path / "serve.log"
    env = {**os.environ, "PYTHONPATH": str(REPO), "RPR_LOG_JSON": "true", "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "service.cli", "--index", str(served), "--port", str(port),
           "--replicas", "2", "--watch-index", "0.2"]
    with open(log, "wb") as err:
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=err)
    url = f"http://127.0.0.1:{port}"
    try:
        seen: dict[str, str] = {}

        def both(expected: str):
            for body in _ready_burst(url):
                seen[body["replica"]] = body["index_id"]
            assert proc.poll() is None, log.read_text()[-3000:]
            return set(seen) == {"1/2", "2/2"} and set(seen.values()) == {expected}

        _wait(lambda: both(first_id), 240, "both replicas to answer /ready")
        scan = oxford_bytes(place_cloud(3))
        r = httpx.post(f"{url}/localize?format=oxford&preprocessed=true&verify=false", content=scan,
                       headers={"content-type": "application/octet-stream"}, timeout=60)
        assert r.status_code == 200 and r.json()["matches"][0]["id"] == 3

        second_id = _swap_in(second, served)  # the rebuild: every replica moves to it, in turn
        seen.clear()
        _wait(lambda: both(second_id), 120, "both replicas to serve the rebuilt index")
        turns = [json.loads(line) for line in log.read_text().splitlines()
                 if line.startswith("{") and '"reload turn"' in line]
        assert sorted(t["replica"] for t in turns) == ["1/2", "2/2"], turns
        (a, b) = sorted((t["turn_start"], t["turn_end"]) for t in turns)
        assert a[1] <= b[0], "two replicas reloaded at the same time"
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(timeout=90)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
    assert code == 0, log.read_text()[-3000:]
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"{url}/health", timeout=2)
