"""The container image, built and run with podman: health, answers, user, SIGTERM, compose.

``make image-test`` (and CI). The image is built from the project's Dockerfile on a
debootstrapped Debian base (see podman_env); a Dockerfile that does not build, or builds an
image that does not serve, fails here.
"""

from __future__ import annotations

import csv
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
import yaml

from tests.image import podman_env
from tests.image.podman_env import podman

pytestmark = [pytest.mark.image, pytest.mark.slow]

COMPOSE = podman_env.REPO / "docker" / "compose.yaml"
DOCKERFILE = (podman_env.REPO / "Dockerfile").read_text()
INDEX_DIR = re.search(r"RPR_INDEX_DIR=(\S+)", DOCKERFILE).group(1)  # the documented path
# Requests posted before SIGTERM: raw scans, ~1.3 s each in the container on this loaded 2-core
# machine, so that they end well within the server's 10 s graceful-shutdown window.
IN_FLIGHT = 6
CHUNK = 1 << 18
TRUE_MATCH_M = 25.0  # the benchmark's radius of a correct place


def _scan(path: Path, fmt: str, url: str, client: httpx.Client | None = None) -> httpx.Response:
    c = client or httpx
    return c.post(f"{url}/localize", params={"format": fmt, "top_k": 3}, content=path.read_bytes(),
                  headers={"content-type": "application/octet-stream"}, timeout=120)


def _submaps(run: Path) -> list[tuple[Path, float, float]]:
    """(file, easting, northing) of a run's submaps."""
    with open(run / "pointcloud_locations_20m.csv") as f:
        return [(run / "pointcloud_20m" / f"{r['timestamp']}.bin", float(r["easting"]),
                 float(r["northing"])) for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def served(image, host_indexes):
    """The image serving the host's index, mounted (read-only) at the folder above INDEX_DIR."""
    name, port = "rpr-image-test-serve", podman_env.free_port()
    podman_env.remove(name)
    podman("run", "-d", "--name", name, "-p", f"127.0.0.1:{port}:8000",
           "-v", f"{host_indexes}:{Path(INDEX_DIR).parent}:ro", image["tag"])
    try:
        seconds = podman_env.wait_healthy(name)
        yield {"name": name, "url": f"http://127.0.0.1:{port}", "ready_s": seconds}
    finally:
        podman_env.remove(name)


def test_image_is_healthy_and_localises_a_scan(served, host_indexes, town):
    assert podman_env.health(served["name"]) == "healthy"
    ready = httpx.get(f"{served['url']}/ready", timeout=10)
    assert ready.status_code == 200 and ready.json()["ready"] is True, ready.text
    manifest = (host_indexes / "map" / "manifest.json").read_text()
    assert ready.json()["index_id"] in manifest, "the container serves another index than the mounted one"

    # a submap the index holds comes back as its own best match; a raw scan gets an answer
    path, _, _ = _submaps(town / "run00")[3]
    t0 = time.monotonic()
    r = _scan(path, "oxford", served["url"])
    first_s = time.monotonic() - t0
    assert r.status_code == 200, r.text
    # ~1 s here; ~30 s when the image's numba kernels were not compiled at build time
    assert first_s < 10, f"the first request after /ready took {first_s:.1f} s"
    best = r.json()["matches"][0]
    assert best["source"] == f"run00/pointcloud_20m/{path.name}" and best["score"] > 0.99, best
    raw = sorted((town / "run02" / "velodyne").glob("*.bin"))[0]
    r = _scan(raw, "kitti", served["url"])
    assert r.status_code == 200 and len(r.json()["matches"]) == 3, r.text


def test_image_runs_as_a_user_other_than_root(served, image):
    user = podman("image", "inspect", image["tag"], "--format", "{{.Config.User}}").stdout.strip()
    assert user and user not in ("0", "root"), f"the image's USER is {user!r}"
    status = podman("exec", served["name"], "cat", "/proc/1/status").stdout  # the server itself
    uids = re.search(r"^Uid:\s+(.*)$", status, re.M).group(1).split()
    assert uids and all(u != "0" for u in uids), f"the server runs with uids {uids}"


def test_sigterm_answers_every_request_in_flight(served, town):
    """Requests fully sent before SIGTERM all get their answers; then the server exits 0."""
    url, name = served["url"], served["name"]
    raw = sorted(town.glob("run*/velodyne/*.bin"))
    assert raw, f"no raw scans in {town}/run*/velodyne"
    scans = [raw[i % len(raw)] for i in range(IN_FLIGHT)]
    sent = [threading.Event() for _ in scans]
    results: list = [None] * len(scans)
    answered_at = [0.0] * len(scans)

    def body(i: int):  # a streamed upload, so that "sent" means its last byte went out
        data = scans[i].read_bytes()
        for k in range(0, len(data), CHUNK):
            yield data[k:k + CHUNK]
        sent[i].set()

    def post(i: int) -> None:
        try:
            with httpx.Client(timeout=120) as c:
                r = c.post(f"{url}/localize", params={"format": "kitti", "top_k": 3}, content=body(i),
                           headers={"content-type": "application/octet-stream"})
                results[i] = (r.status_code, r.text)
        except Exception as exc:  # noqa: BLE001 - reported below, per request
            results[i] = exc
            sent[i].set()
        answered_at[i] = time.monotonic()

    threads = [threading.Thread(target=post, args=(i,), daemon=True) for i in range(len(scans))]
    for t in threads:
        t.start()
    for e in sent:
        assert e.wait(60), "a request was not sent within 60 s"
    time.sleep(0.2)  # the server's event loop reads what the kernel already holds
    sigterm_at = time.monotonic()
    podman("kill", "--signal", "TERM", name)
    for t in threads:
        t.join(60)
    code = podman("wait", name, timeout=60).stdout.strip()
    exited_s = time.monotonic() - sigterm_at

    lost = [(scans[i].name, res) for i, res in enumerate(results)
            if not (isinstance(res, tuple) and res[0] == 200)]
    assert not lost, f"{len(lost)} of {len(scans)} requests in flight at SIGTERM got no answer: {lost[:3]}"
    after = sum(t > sigterm_at for t in answered_at)
    assert after > 0, ("every answer came before SIGTERM, so none was in flight: the test proved "
                       f"nothing; raise IN_FLIGHT ({IN_FLIGHT})")
    assert code == "0", f"the server exited {code} on SIGTERM"
    logs = podman("logs", name).stdout + podman("logs", name).stderr
    assert "Application shutdown complete" in logs and "Traceback" not in logs, logs[-3000:]
    assert exited_s < 30, f"the server took {exited_s:.1f} s to stop"


@pytest.fixture(scope="module")
def podman_compose(tmp_path_factory) -> Path:
    """podman-compose from PyPI, in a virtualenv of its own."""
    venv = tmp_path_factory.mktemp("compose-venv")
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    r = subprocess.run([str(venv / "bin" / "pip"), "install", "-q", "podman-compose>=1.2,<2"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"pip install podman-compose failed:\n{r.stderr[-3000:]}"
    return venv / "bin" / "podman-compose"


def test_compose_builds_the_index_then_serves_the_demo_map(image, town, podman_compose, tmp_path):
    """docker/compose.yaml: `index` builds the map's index into the volume, then `serve` serves it.

    The map is the demo's town (small, seed 0): every run but the last, in the submap layout,
    with the last run's submaps as queries (``service.demo`` until it mapped dense raw scans,
    whose thousand-odd scans would add minutes here). The image is the one just built, under
    the name compose uses.
    """
    compose = yaml.safe_load(COMPOSE.read_text())
    assert compose["services"]["index"]["image"].split("/")[-1] == image["tag"].split("/")[-1]
    runs = sorted(p.parent.name for p in town.glob("*/pointcloud_locations_20m.csv"))
    map_dir = tmp_path / "map"
    for run in runs[:-1]:  # the submaps only, as the demo maps them
        (map_dir / run).mkdir(parents=True)
        shutil.copy2(town / run / "pointcloud_locations_20m.csv", map_dir / run)
        shutil.copytree(town / run / "pointcloud_20m", map_dir / run / "pointcloud_20m")
    for d in (tmp_path, map_dir):
        d.chmod(0o755)
    project, port = "rprimagetest", podman_env.free_port()
    env = {**podman_env.env(), "RPR_MAP": str(map_dir), "RPR_PORT": str(port)}
    cmd = [str(podman_compose), "-p", project, "-f", str(COMPOSE)]

    def compose_run(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
        return subprocess.run([*cmd, *args], env=env, capture_output=True, text=True, timeout=timeout)

    compose_run("down", "-v", timeout=120)
    index_c, serve_c = f"{project}_index_1", f"{project}_serve_1"
    try:
        # Two steps where `docker compose up` takes one: podman-compose 1.6 creates `serve` with
        # podman's --requires=index, and podman 4.3 then starts the finished `index` again.
        up = compose_run("up", "-d", "--no-build", "index")
        assert up.returncode == 0, f"podman-compose up index failed:\n{up.stdout[-3000:]}\n{up.stderr[-3000:]}"
        code = podman("wait", index_c, timeout=900).stdout.strip()
        built = podman("logs", index_c).stdout + podman("logs", index_c).stderr
        assert code == "0", f"the index service exited {code}:\n{built[-3000:]}"
        up = compose_run("up", "-d", "--no-build", "--no-deps", "serve")
        assert up.returncode == 0, f"podman-compose up serve failed:\n{up.stdout[-3000:]}\n{up.stderr[-3000:]}"
        podman_env.wait_healthy(serve_c)
        assert re.search(r"built \S+: \d+ submaps", built), built[-2000:]

        url = f"http://127.0.0.1:{port}"
        info = httpx.get(f"{url}/index", timeout=10).json()
        assert sorted(info.get("runs") or []) == runs[:-1], info
        queries = _submaps(town / runs[-1])[::6][:6]
        near = 0
        for path, east, north in queries:
            r = _scan(path, "oxford", url)
            assert r.status_code == 200, r.text
            pos = r.json()["answer"]["position"]
            near += ((pos["x"] - east) ** 2 + (pos["y"] - north) ** 2) ** 0.5 <= TRUE_MATCH_M
        assert near >= len(queries) // 2, f"only {near} of {len(queries)} query submaps placed within {TRUE_MATCH_M} m"
    finally:
        down = compose_run("down", "-v", timeout=300)
        if down.returncode != 0:
            print(f"podman-compose down failed: {down.stderr[-2000:]}", file=sys.stderr)
