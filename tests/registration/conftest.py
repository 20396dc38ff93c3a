"""Real scans for the registration tests (KITTI mini and the Livox keyframes of ../shared/data)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.conftest import SHARED_DATA

LIVOX = SHARED_DATA / "real" / "livox-hku1"


def kitti_scan(root: Path, seq: str, frame: int) -> np.ndarray:
    """(N, 3) float64 points of one KITTI scan; skips the test where the file is absent."""
    path = root / "sequences" / seq / "velodyne" / f"{frame:06d}.bin"
    if not path.is_file():
        pytest.skip(f"KITTI scan {path} not found")
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)


def kitti_relative(root: Path, seq: str, a: int, b: int) -> np.ndarray:
    """Ground-truth 4x4 transform taking Velodyne frame ``a``'s points into frame ``b``'s."""
    poses = np.loadtxt(root / "poses" / f"{seq}.txt").reshape(-1, 3, 4)
    tr = np.eye(4)
    for line in (root / "sequences" / seq / "calib.txt").read_text().splitlines():
        if line.startswith("Tr"):
            tr[:3] = np.array(line.split()[1:], dtype=float).reshape(3, 4)
    world = []
    for i in (a, b):
        p = np.eye(4)
        p[:3] = poses[i]
        world.append(p @ tr)  # Velodyne -> world (camera 0 at frame 0)
    return np.linalg.inv(world[1]) @ world[0]


def pose_errors(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in metres) between two 4x4 transforms."""
    d = estimate[:3, :3] @ truth[:3, :3].T
    angle = float(np.degrees(np.arccos(np.clip((np.trace(d) - 1.0) / 2.0, -1.0, 1.0))))
    return angle, float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3]))


def rigid(rotation: np.ndarray, translation=(0.0, 0.0, 0.0)) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = translation
    return m


def apply(t: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return xyz @ t[:3, :3].T + t[:3, 3]


@pytest.fixture(scope="session")
def livox() -> Path:
    if not (LIVOX / "poses.txt").is_file():
        pytest.skip(f"Livox keyframes not found at {LIVOX} (the project's ../shared/data)")
    return LIVOX
