"""``rpr-index build --ray``: a local Ray cluster on loopback, builds equal to the local build.

One cluster (a head and a worker node, one CPU each, 80 MB object stores, on this machine:
Ray binds its node address, and ``node_ip_address=127.0.0.1`` leaves ``Cluster`` waiting for a
GCS it never reaches in Ray 2.60) is started for the module and torn down at its end, also when a test fails. Builds are
compared by ``index_id``: a hash of the index files' checksums (FAISS vectors, metadata,
registration clouds), so equal ids mean byte-equal folders.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from index.build import build_index, work_dir_for
from index.distributed import (
    RayClusterError,
    RayEncoder,
    build_index_on_ray,
    forward_sizes,
    short_passes,
)
from index.store import MapIndex
from model.errors import RprError
from tests.index.helpers import HistogramEncoder, write_scan_folder, write_submap_map

REPO = Path(__file__).resolve().parents[2]


def _index_id(path: Path) -> str:
    with MapIndex.open(path, verify=False) as idx:
        return idx.index_id


def test_forward_sizes_follow_the_local_batches():
    assert forward_sizes(5, 16, 2) == [2, 2, 2, 2, 1]
    assert forward_sizes(7, 3, 2) == [2, 2, 1, 2, 2, 1, 1]
    assert short_passes(7, 3, 2) == [[2], [5], [6]]
    assert short_passes(8, 16, 2) == [] and short_passes(3, 16, 1) == []


def test_missing_ray_says_how_to_install(tmp_path, monkeypatch, capsys):
    from index.cli import main

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    write_submap_map(tmp_path / "map", runs=1, per_run=2)
    assert main(["build", str(tmp_path / "map"), "--out", str(tmp_path / "idx"), "--ray", "auto"]) == 8
    assert "pip install 'rpr[ray]'" in capsys.readouterr().err


def test_ray_flags_without_ray_are_refused(tmp_path, capsys):
    from index.cli import main

    assert main(["build", str(tmp_path), "--out", str(tmp_path / "idx"), "--ray-workers", "2"]) == 8
    assert "need --ray" in capsys.readouterr().err


def test_local_build_does_not_import_ray(tmp_path):
    write_submap_map(tmp_path / "map", runs=1, per_run=3)
    code = ("import sys, index.cli as c\n"
            "from tests.index.helpers import HistogramEncoder\n"
            "c.load_encoder = lambda w: HistogramEncoder()\n"
            f"rc = c.main(['build', {str(tmp_path / 'map')!r}, '--out', {str(tmp_path / 'idx')!r}, '--no-progress'])\n"
            "assert rc == 0, rc\n"
            "print('RAY' if 'ray' in sys.modules else 'NO-RAY')\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "NO-RAY"


def test_unreachable_address_fails_fast_with_a_clear_error(tmp_path, capsys):
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'rpr[ray]')")
    from index.cli import main

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    write_submap_map(tmp_path / "map", runs=1, per_run=2)
    t0 = time.monotonic()
    code = main(["build", str(tmp_path / "map"), "--out", str(tmp_path / "idx"), "--ray", f"127.0.0.1:{port}",
                 "--weights", str(REPO / "model" / "weights" / "rprnet.pt")])
    err = capsys.readouterr().err
    assert code == 3 and f"cannot reach the Ray cluster at 127.0.0.1:{port}" in err, err
    assert time.monotonic() - t0 < 30


# ------------------------------------------------------------------ on a cluster

@pytest.fixture(scope="module")
def cluster():
    """A head and one worker node on loopback, one CPU each; torn down whatever happens."""
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'rpr[ray]')")
    from ray.cluster_utils import Cluster

    saved = {k: os.environ.get(k) for k in ("PYTHONPATH", "OMP_NUM_THREADS", "RAY_ADDRESS")}
    # the workers import tests.index.helpers (the test encoder) and use one thread each
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), saved["PYTHONPATH"]]))
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ.pop("RAY_ADDRESS", None)
    node = {"num_cpus": 1, "object_store_memory": 80 * 2**20}
    c = Cluster(initialize_head=True, head_node_args={**node, "include_dashboard": False})
    try:
        c.add_node(**node)
        c.wait_for_nodes()
        ray.init(address=c.address, log_to_driver=False, logging_level="WARNING")
        yield c
    finally:
        ray.shutdown()
        c.shutdown()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture
def histogram_map(tmp_path) -> Path:
    write_submap_map(tmp_path / "map", runs=2, per_run=9)  # 18 submaps
    return tmp_path / "map"


def test_ray_build_equals_the_local_build(cluster, histogram_map, tmp_path):
    local = build_index(histogram_map, tmp_path / "local", HistogramEncoder(), batch_size=5, progress=False)
    remote = RayEncoder(HistogramEncoder, workers=2)
    s = build_index_on_ray(histogram_map, tmp_path / "ray", HistogramEncoder(), ray_encoder=remote,
                           batch_size=5, progress=False)
    # ray_workers counts the workers that did work: a worker ready first may take every chunk
    assert s["count"] == local["count"] == 18 and 1 <= s["ray_workers"] <= 2 and s["ray_worker_deaths"] == 0
    assert s["index_id"] == local["index_id"] == _index_id(tmp_path / "ray")
    assert not work_dir_for(tmp_path / "ray").exists()


def test_a_bad_scan_fails_the_ray_build_as_it_fails_a_local_one(cluster, tmp_path):
    """A scan that lists fine but does not parse fails on the worker: the same error type as a
    local build, naming the file, and nothing is written."""
    scans = write_scan_folder(tmp_path / "scans", [5000] * 6)
    (scans / "000003.bin").write_bytes(b"\0" * 10)  # not a whole number of KITTI points
    with pytest.raises(RprError, match="000003.bin") as local:
        build_index(scans, tmp_path / "local", HistogramEncoder(), batch_size=2, progress=False)
    with pytest.raises(type(local.value), match="000003.bin") as remote:
        build_index_on_ray(scans, tmp_path / "ray", HistogramEncoder(),
                           ray_encoder=RayEncoder(HistogramEncoder, workers=2), batch_size=2, progress=False)
    assert "scan bytes" not in str(remote.value)
    assert not (tmp_path / "ray").exists()


def test_a_worker_killed_mid_build_costs_nothing(cluster, histogram_map, tmp_path):
    local = build_index(histogram_map, tmp_path / "local", HistogramEncoder(), batch_size=2, progress=False)
    remote = RayEncoder(HistogramEncoder, workers=2, retries=2)
    killed: list[int] = []

    def kill_first(result):  # SIGKILL the worker that sent the first chunk: its queued one is lost
        if not killed:
            killed.append(result["pid"])
            os.kill(result["pid"], signal.SIGKILL)

    remote.on_result = kill_first
    s = build_index_on_ray(histogram_map, tmp_path / "ray", HistogramEncoder(), ray_encoder=remote,
                           batch_size=2, progress=False)
    assert killed and s["ray_worker_deaths"] == 1, remote.deaths
    assert s["index_id"] == local["index_id"]


def test_workers_dying_beyond_the_retries_stop_the_build_and_keep_its_chunks(cluster, histogram_map, tmp_path):
    out = tmp_path / "ray"
    remote = RayEncoder(HistogramEncoder, workers=1, retries=0)
    remote.on_result = lambda result: os.kill(result["pid"], signal.SIGKILL)
    with pytest.raises(RayClusterError, match=r"died 1 times, more than the 0 tolerated.*run the same command"):
        build_index_on_ray(histogram_map, out, HistogramEncoder(), ray_encoder=remote, batch_size=2, progress=False)
    assert not out.exists() and list(work_dir_for(out).glob("chunk-*.npz"))
    # resuming (here without deaths) reuses the saved chunk and gives the local build
    s = build_index_on_ray(histogram_map, out, HistogramEncoder(), ray_encoder=RayEncoder(HistogramEncoder),
                           batch_size=2, progress=False)
    assert s["resumed"] >= 2
    assert s["index_id"] == build_index(histogram_map, tmp_path / "local", HistogramEncoder(), batch_size=2,
                                        progress=False)["index_id"]


@pytest.mark.slow  # ~2-3 min (a real RPR-Net build killed and resumed); run with -m slow
def test_driver_killed_mid_build_resumes_to_the_local_build_bit_for_bit(cluster, tmp_path):
    """``rpr-index build --ray ADDRESS`` with RPR-Net on raw scans (one too sparse to encode, odd
    batches, so a local build makes passes shorter than the encoder's chunk), killed with SIGKILL
    after its first saved chunk and run again: the same index files as a local build."""
    from index.kinds import stored_vectors
    from model.encoder import Encoder

    scans = write_scan_folder(tmp_path / "scans", [6000] * 5 + [40] + [6000] * 8)
    out = tmp_path / "ray"
    cmd = [sys.executable, "-m", "index.cli", "build", str(scans), "--out", str(out), "--no-progress",
           "--ray", cluster.address, "--batch-size", "3"]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not list(work_dir_for(out).glob("chunk-??????.npz")):  # renamed into place: complete
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "no chunk was saved in time"
            time.sleep(0.005)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
        proc.stdout.close()
        proc.stderr.close()
    assert not out.exists()
    done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    resumed = int(done.stdout.split("(resumed ")[1].split(")")[0])
    assert 0 < resumed < 13, done.stdout
    assert "left out 1 scans with too few points" in done.stdout and "000005.bin" in done.stdout
    local = build_index(scans, tmp_path / "local", Encoder.from_pretrained(), batch_size=3, progress=False)
    assert local["count"] == 13 and local["too_sparse"] == ["000005.bin"]
    with MapIndex.open(tmp_path / "local") as a, MapIndex.open(out) as b:
        assert stored_vectors(a.faiss_index).tobytes() == stored_vectors(b.faiss_index).tobytes()
    assert _index_id(out) == local["index_id"]
