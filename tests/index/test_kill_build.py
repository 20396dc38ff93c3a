"""Durability: ``rpr-index build`` killed with SIGKILL at random moments never costs the index.

A real ``rpr-index build`` process rebuilds an index folder that already holds a good index
and is killed (``kill -9``: no handler, no cleanup) at a random moment of its work, ten times.
After every kill the folder opens and passes ``rpr-index verify``, and holds either the
previous index or, when the kill came after the atomic swap, the complete new one: never a
mix, never nothing. Later runs resume from what the killed ones saved, and a last run, left
to finish, gives the new index.

In the default suite (issue 13 asks for it in ``make test``): about 30 s on an idle 2-core
machine, most of it ten Python + torch start-ups.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

from index.cli import main as rpr_index
from index.lock import lock_path_for
from index.store import MapIndex
from tests.service.conftest import write_map

KILLS = 10
RPR_INDEX = [sys.executable, "-m", "index.cli"]
REPO = Path(__file__).resolve().parents[2]


def _start(map_dir: Path, out: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([*RPR_INDEX, "build", str(map_dir), "--out", str(out), "--no-progress",
                             "--workers", "1", "--batch-size", "4"],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _wait_started(proc: subprocess.Popen, out: Path, timeout: float = 120) -> float:
    """The moment the build took the writer lock (its work begins), or raise if it never did."""
    lock = lock_path_for(out)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if f"pid {proc.pid}" in lock.read_text():
                return time.monotonic()
        except FileNotFoundError:
            pass
        if proc.poll() is not None:
            raise AssertionError(f"the build exited ({proc.returncode}) before it began: "
                                 f"{proc.stderr.read().decode()[-2000:]}")
        time.sleep(0.005)
    raise AssertionError("the build did not take its lock in time")


def _verified(index_dir: Path, capsys) -> dict:
    """``rpr-index verify INDEX --json`` (in this process: the same code, without a start-up)."""
    capsys.readouterr()
    code = rpr_index(["verify", str(index_dir), "--json"])
    out = capsys.readouterr().out
    assert code == 0, out
    with MapIndex.open(index_dir) as idx:
        return {"count": len(idx), "index_id": idx.index_id}


def _map(root: Path, seeds: list[int]) -> Path:
    return write_map(root, seeds)


def test_builds_killed_at_random_moments_leave_the_previous_index(tmp_path, capsys):
    old_map = _map(tmp_path / "old_map", [0, 1, 2])
    new_map = _map(tmp_path / "new_map", list(range(10, 26)))
    out = tmp_path / "idx"
    assert rpr_index(["build", str(old_map), "--out", str(out), "--no-progress"]) == 0
    previous = _verified(out, capsys)
    assert previous["count"] == 3

    # How long the new build works once started: kill moments are drawn over that span.
    probe = tmp_path / "probe"
    proc = _start(new_map, probe)
    began = _wait_started(proc, probe)
    assert proc.wait(timeout=600) == 0, proc.stderr.read().decode()[-2000:]
    span = time.monotonic() - began
    complete = _verified(probe, capsys)

    rng = random.Random(13)
    killed, finished = [], 0
    for _ in range(KILLS):
        proc = _start(new_map, out)
        began = _wait_started(proc, out)
        delay = rng.uniform(0.0, span)
        while time.monotonic() < began + delay and proc.poll() is None:
            time.sleep(0.002)
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            killed.append(round(delay, 3))
        else:
            finished += 1
        proc.wait(timeout=60)
        proc.stdout.close()
        proc.stderr.close()
        now = _verified(out, capsys)
        assert now in (previous, complete), (now, previous, complete)
    with capsys.disabled():
        print(f"\nbuild span {span:.2f} s; killed after {killed} s; {finished} ran to the end")
    assert len(killed) >= KILLS // 2, "too few kills landed while the build was running"

    # Left alone, a build resumes what the killed ones saved and gives the complete index.
    assert rpr_index(["build", str(new_map), "--out", str(out), "--no-progress"]) == 0
    assert _verified(out, capsys) == complete
    info = json.loads((out / "manifest.json").read_text())
    assert info["count"] == complete["count"] == 16
