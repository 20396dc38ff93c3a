"""One stored submap's metadata (where it came from and where it was) and pose helpers."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import PurePath

import numpy as np


@dataclass(frozen=True)
class SubmapRecord:
    """The pose metadata of one submap in the map index.

    Positions are metres in the map's frame (``x`` = easting, ``y`` = northing for the
    PointNetVLAD submap layout). The orientation is a unit quaternion (w, x, y, z) and its yaw
    about ``z`` in radians; all four are ``None`` where the source gives no orientation.
    """

    id: int
    source: str
    run: str
    timestamp: int
    x: float
    y: float
    z: float
    qw: float | None
    qx: float | None
    qy: float | None
    qz: float | None
    yaw: float | None

    def to_dict(self) -> dict:
        return asdict(self)


FIELDS = tuple(SubmapRecord.__dataclass_fields__)


def map_relative(source: str, run: str, roots: Iterable[str] = ()) -> str:
    """The name of a submap's scan file relative to its map folder, for clients to see.

    Records keep the absolute path (``add`` recognises files already indexed by it, and
    verification reads them); answers give this name instead, so they never show the server's
    file system. ``roots`` are the map folders of the index's manifest (``sources``); without a
    matching one (an index whose map has moved) the name starts at the run's folder, and
    failing that it is the file name alone. Works for every index ever written.
    """
    path = PurePath(source)
    inside = [path.relative_to(root) for root in roots if path.is_relative_to(root)]
    if inside:
        return min(inside, key=lambda rel: len(rel.parts)).as_posix()
    parts = path.parts
    if run in parts[:-1]:
        at = len(parts) - 1 - parts[::-1].index(run)
        return PurePath(*parts[at:]).as_posix()
    return path.name


def quaternion_from_yaw(yaw: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation by ``yaw`` radians about the z axis."""
    return (math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0))


def quaternion_from_matrix(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a 3x3 rotation matrix, with w >= 0 (Shepperd's method, stable near 180 deg)."""
    r = np.asarray(rotation, dtype=np.float64)
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = (0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s)
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = ((r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s)
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = ((r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = ((r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s)
    unit = np.array(q) / np.linalg.norm(q)
    if unit[0] < 0:
        unit = -unit
    qw, qx, qy, qz = (float(v) for v in unit)
    return qw, qx, qy, qz


def yaw_from_quaternion(qw: float, qx: float, qy: float, qz: float) -> float:
    """The heading (rotation about z, radians in (-pi, pi]) of a unit quaternion."""
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def bounding_box(records: list[SubmapRecord]) -> dict | None:
    """{"min": [x, y, z], "max": [x, y, z]} over the records' positions, or None when empty."""
    if not records:
        return None
    xyz = np.array([[r.x, r.y, r.z] for r in records], dtype=np.float64)
    return {"min": xyz.min(axis=0).round(3).tolist(), "max": xyz.max(axis=0).round(3).tolist()}
