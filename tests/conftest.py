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
    from datasets.sets import write_sets
    from sim.synth import synthesize

    root = tmp_path_factory.mktemp("town") / "small"
    synthesize(root, size="small", seed=0)
    write_sets(root)
    return root


@pytest.fixture(scope="session")
def kitti_root(kitti_mini) -> Path:
    """The KITTI-mini root (name used by the dataset tests)."""
    return kitti_mini


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory) -> tuple[Path, dict]:
    """The ``small`` simulated dataset with seed 0 (no sets), and its summary."""
    from sim.synth import synthesize

    out = tmp_path_factory.mktemp("synth") / "small"
    summary = synthesize(out, size="small", seed=0)
    return out, summary
