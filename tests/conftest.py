"""Fixtures shared by every test package."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"
KITTI_MINI = SHARED_DATA / "kitti-mini"


@pytest.fixture(scope="session")
def kitti_mini() -> Path:
    """The real KITTI scans of ../shared/data/kitti-mini; skips where that folder is absent."""
    if not (KITTI_MINI / "sequences").is_dir():
        pytest.skip(f"real KITTI scans not found at {KITTI_MINI} (the project's ../shared/data)")
    return KITTI_MINI


@pytest.fixture(scope="session")
def small_town(tmp_path_factory) -> Path:
    """The small simulated town (3 runs, ~150 submaps) with its sets, made once per session."""
    from model.data.sets import write_sets
    from model.data.synth import synthesize

    root = tmp_path_factory.mktemp("town") / "small"
    synthesize(root, size="small", seed=0)
    write_sets(root)
    return root
