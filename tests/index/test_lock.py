"""One writer per index folder: a second build, add or remove is refused and loses nothing."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from index.build import add_to_index, build_index, remove_from_index
from index.errors import IndexBusyError
from index.lock import lock_path_for, writer_lock
from index.store import MapIndex

REPO = Path(__file__).resolve().parents[2]


def test_a_second_writer_is_refused_and_the_index_is_untouched(tmp_path, small_map, encoder):
    map_dir, _ = small_map
    build_index(map_dir, tmp_path / "idx", encoder, progress=False)
    before = MapIndex.open(tmp_path / "idx").index_id
    with writer_lock(tmp_path / "idx", "build"):
        for attempt in (lambda: build_index(map_dir, tmp_path / "idx", encoder, progress=False),
                        lambda: add_to_index(tmp_path / "idx", map_dir, encoder, progress=False),
                        lambda: remove_from_index(tmp_path / "idx", [0])):
            with pytest.raises(IndexBusyError, match=r"being written by build \(pid \d+"):
                attempt()
        assert MapIndex.open(tmp_path / "idx").index_id == before  # readers are never blocked
    assert remove_from_index(tmp_path / "idx", [0])["count"] == 15  # free again afterwards


def test_the_lock_dies_with_its_process(tmp_path):
    target = tmp_path / "idx"
    code = ("import sys, time; sys.path.insert(0, sys.argv[2]); from index.lock import writer_lock\n"
            "with writer_lock(sys.argv[1], 'build'):\n    print('held', flush=True); time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(target), str(REPO)], stdout=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        with pytest.raises(IndexBusyError, match=f"pid {proc.pid}"), writer_lock(target, "add"):
            pass
    finally:
        proc.kill()  # no clean-up code runs: the kernel releases the flock
        proc.wait()
    deadline = time.monotonic() + 10
    while True:
        try:
            with writer_lock(target, "add"):
                break
        except IndexBusyError:
            assert time.monotonic() < deadline, "the lock outlived its process"
            time.sleep(0.05)
    assert not lock_path_for(target).exists()  # the last holder removed it


def test_the_lock_file_is_removed_after_use(tmp_path):
    with writer_lock(tmp_path / "idx", "build"):
        assert "build (pid" in lock_path_for(tmp_path / "idx").read_text()
    assert list(tmp_path.iterdir()) == []


def test_add_or_remove_on_a_mistyped_path_creates_nothing(tmp_path, encoder):
    from index.errors import IndexError_

    with pytest.raises(IndexError_, match="no such folder"):
        remove_from_index(tmp_path / "typo" / "idx", [1])
    assert list(tmp_path.iterdir()) == []


def test_a_symlink_and_its_folder_share_one_lock(tmp_path):
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real")
    with writer_lock(tmp_path / "real", "build"), pytest.raises(IndexBusyError):
        with writer_lock(tmp_path / "link", "add"):
            pass


def test_a_lock_file_replaced_under_a_holder_is_not_deleted_by_it(tmp_path):
    target = tmp_path / "idx"
    with writer_lock(target, "build"):
        lock_path_for(target).unlink()  # someone removes the file by hand mid-build ...
        with writer_lock(target, "add"):  # ... so a second writer can lock a new one
            with writer_lock(tmp_path / "other", "build"):
                pass
        lock_path_for(target).write_text("someone else's")
    assert lock_path_for(target).read_text() == "someone else's"  # the first holder left it alone
