"""Shared fixtures of the data tests: one small simulated dataset per session (~10 s)."""

from __future__ import annotations

from pathlib import Path

import pytest

from model.data.synth import synthesize

KITTI = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "kitti-mini"


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory) -> tuple[Path, dict]:
    """The ``small`` simulated dataset with seed 0, and its summary."""
    out = tmp_path_factory.mktemp("synth") / "small"
    summary = synthesize(out, size="small", seed=0)
    return out, summary


@pytest.fixture(scope="session")
def kitti_root() -> Path:
    if not KITTI.is_dir():
        pytest.skip(f"real KITTI scans not found at {KITTI} (../shared/data/kitti-mini from the repo root)")
    return KITTI
