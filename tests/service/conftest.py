"""Shared fixtures: one encoder, two tiny seeded maps and their indexes, app factories."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from model.preprocess import normalize

N_PLACES = 8


def place_cloud(seed: int, n: int = 4096) -> np.ndarray:
    """A benchmark-form cloud of a seeded street scene: ground-free boxes and poles."""
    rng = np.random.default_rng(seed)
    parts = []
    for _ in range(int(rng.integers(5, 9))):
        centre = rng.uniform(-18, 18, 2)
        size = rng.uniform([1, 1, 2], [8, 8, 12])
        pts = rng.uniform(-0.5, 0.5, (700, 3)) * size
        face = rng.integers(0, 3, 700)  # put points on the box's faces
        pts[np.arange(700), face] = np.sign(pts[np.arange(700), face]) * size[face] / 2
        pts[:, :2] += centre
        pts[:, 2] += size[2] / 2
        parts.append(pts)
    cloud = np.concatenate(parts)
    cloud = cloud[rng.choice(len(cloud), n, replace=len(cloud) < n)]
    return normalize(cloud)


def rotate_z(cloud: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return cloud @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T


def raw_scan(seed: int, n: int = 30000) -> np.ndarray:
    """A raw sensor-frame scan in metres: a ground plane plus seeded boxes (needs preprocessing)."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-30, 30, (n // 2, 2)), rng.normal(-1.7, 0.02, n // 2)]
    boxes = place_cloud(seed, n - n // 2) * 25.0
    return np.concatenate([ground, boxes + [0, 0, 1.0]])


def kitti_bytes(points: np.ndarray) -> bytes:
    pts = np.c_[points, np.zeros(len(points))].astype("<f4")
    return pts.tobytes()


def oxford_bytes(points: np.ndarray) -> bytes:
    return np.ascontiguousarray(points, dtype="<f8").tobytes()


def npy_bytes(points: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, points)
    return buf.getvalue()


def write_map(root: Path, seeds: list[int], run: str = "map_run") -> Path:
    """A PointNetVLAD-layout map: one run, a submap per seed, 20 m apart eastwards (the x axis)."""
    folder = root / run / "pointcloud_20m"
    folder.mkdir(parents=True)
    rows = ["timestamp,northing,easting"]
    for i, seed in enumerate(seeds):
        ts = 1_000_000 + i
        oxford = place_cloud(seed).astype("<f8")
        (folder / f"{ts}.bin").write_bytes(oxford.tobytes())
        rows.append(f"{ts},{5.0},{20.0 * i}")  # timestamp, northing, easting
    (root / run / "pointcloud_locations_20m.csv").write_text("\n".join(rows) + "\n")
    return root


@pytest.fixture(scope="session")
def encoder():
    from model.encoder import Encoder

    return Encoder.from_pretrained(weights=None)


@pytest.fixture(scope="session")
def index_dirs(tmp_path_factory, encoder):
    """(main index of N_PLACES places, a second smaller index, an index claiming other weights)."""
    from index.build import build_index

    root = tmp_path_factory.mktemp("service_maps")
    main = root / "index_main"
    build_index(write_map(root / "map_main", list(range(N_PLACES))), main, encoder, progress=False)
    second = root / "index_second"
    build_index(write_map(root / "map_second", list(range(100, 104))), second, encoder, progress=False)
    foreign = root / "index_foreign"
    shutil.copytree(main, foreign)
    manifest = json.loads((foreign / "manifest.json").read_text())
    manifest["encoder"]["weights_digest"] = "0" * 64
    (foreign / "manifest.json").write_text(json.dumps(manifest))
    return main, second, foreign


@pytest.fixture(scope="session")
def make_settings(index_dirs):
    from service.settings import load_settings

    def make(**overrides):
        overrides.setdefault("index_dir", index_dirs[0])
        return load_settings(None, **overrides)

    return make


@pytest.fixture
def client(make_settings, encoder):
    from fastapi.testclient import TestClient

    from service.app import create_app

    with TestClient(create_app(make_settings(), encoder=encoder)) as c:
        yield c
