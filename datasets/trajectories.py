"""Trajectories: timed 6-DoF poses, read from TUM or KITTI files, interpolated to scan times.

A :class:`Trajectory` is strictly increasing times (nanoseconds) with positions and unit
quaternions. :meth:`Trajectory.at` interpolates positions linearly and rotations by slerp
(scipy's ``Slerp``, vectorised), so a scan stamped between two odometry messages gets the pose
between them. File formats:

- TUM: ``timestamp tx ty tz qx qy qz qw`` per line (seconds; ``#`` comments).
- KITTI: 12 numbers per line, the row-major 3 x 4 pose; times from a ``times.txt`` beside it
  (seconds, one a line) when present, else line numbers at 10 Hz.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from datasets.errors import DatasetError


@dataclass(frozen=True)
class Trajectory:
    """Poses of one frame in another: ``t_ns`` (N,) int64, ``xyz`` (N, 3), ``quat`` (N, 4) x, y, z, w."""

    t_ns: np.ndarray
    xyz: np.ndarray
    quat: np.ndarray

    def __post_init__(self):
        if len(self.t_ns) and np.any(np.diff(self.t_ns) <= 0):
            raise DatasetError("trajectory times must strictly increase (sort and de-duplicate them first)")

    def __len__(self) -> int:
        return len(self.t_ns)

    @classmethod
    def from_samples(cls, t_ns, xyz, quat) -> Trajectory:
        """Sorted by time; of samples with the same time the last is kept."""
        t = np.asarray(t_ns, np.int64)
        order = np.argsort(t, kind="stable")
        t, xyz, quat = t[order], np.asarray(xyz, float)[order], np.asarray(quat, float)[order]
        last = np.r_[t[1:] != t[:-1], True] if len(t) else np.zeros(0, bool)
        quat = quat[last] / np.linalg.norm(quat[last], axis=1, keepdims=True)
        return cls(t[last], xyz[last], quat)

    @classmethod
    def from_matrices(cls, t_ns, poses: np.ndarray) -> Trajectory:
        poses = np.asarray(poses, float)
        return cls.from_samples(t_ns, poses[:, :3, 3], Rotation.from_matrix(poses[:, :3, :3]).as_quat())

    def matrices(self) -> np.ndarray:
        out = np.tile(np.eye(4), (len(self), 1, 1))
        out[:, :3, :3] = Rotation.from_quat(self.quat).as_matrix()
        out[:, :3, 3] = self.xyz
        return out

    def at(self, t_ns, max_gap_ns: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """4 x 4 poses at the times ``t_ns`` and a mask of the times the trajectory covers.

        A time is covered when it lies within the trajectory's span and, with ``max_gap_ns``,
        its two neighbouring samples are at most that far apart. Uncovered times get the
        nearest end's pose (mask False).
        """
        t = np.asarray(t_ns, np.int64)
        if len(self) == 0:
            return np.tile(np.eye(4), (len(t), 1, 1)), np.zeros(len(t), bool)
        if len(self) == 1:
            return np.repeat(self.matrices(), len(t), axis=0), t == self.t_ns[0]
        inside = (t >= self.t_ns[0]) & (t <= self.t_ns[-1])
        tc = np.clip(t, self.t_ns[0], self.t_ns[-1])
        hi = np.clip(np.searchsorted(self.t_ns, tc, side="left"), 1, len(self) - 1)
        lo = hi - 1
        if max_gap_ns is not None:
            inside &= (self.t_ns[hi] - self.t_ns[lo]) <= max_gap_ns
        # in int64 first: float seconds since the epoch lose nanoseconds
        w = ((tc - self.t_ns[lo]) / (self.t_ns[hi] - self.t_ns[lo]).astype(np.float64))[:, None]
        out = np.tile(np.eye(4), (len(t), 1, 1))
        out[:, :3, :3] = Rotation.from_quat(_slerp(self.quat[lo], self.quat[hi], w)).as_matrix()
        out[:, :3, 3] = (1 - w) * self.xyz[lo] + w * self.xyz[hi]
        return out, inside

    def path_length(self) -> float:
        return float(np.linalg.norm(np.diff(self.xyz, axis=0), axis=1).sum()) if len(self) > 1 else 0.0


def _slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation between rows of unit quaternions, by weights ``w`` (N, 1)."""
    dot = np.sum(q0 * q1, axis=1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)  # the short way round
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-6
    sin = np.where(small, 1.0, np.sin(theta))
    a = np.where(small, 1 - w, np.sin((1 - w) * theta) / sin)
    b = np.where(small, w, np.sin(w * theta) / sin)
    q = a * q0 + b * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def read_trajectory(path: str | Path, fmt: str | None = None) -> Trajectory:
    """A TUM or KITTI trajectory file (``fmt`` "tum" or "kitti"; default: from the columns)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such trajectory file, expected a TUM or KITTI pose file")
    rows, stamps = [], []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            tokens = line.replace(",", " ").split()
            rows.append((n, [float(v) for v in tokens]))
            stamps.append(tokens[0])
        except ValueError:
            raise DatasetError(f"{path}:{n}: expected numbers, found {line[:60]!r}") from None
    if not rows:
        raise DatasetError(f"{path}: no poses found")
    width = len(rows[0][1])
    fmt = fmt or {8: "tum", 12: "kitti"}.get(width)
    expected = {"tum": 8, "kitti": 12}.get(fmt or "")
    if expected is None:
        raise DatasetError(f"{path}: {width} numbers a line; expected 8 (TUM: t x y z qx qy qz qw) or "
                           "12 (KITTI: a 3 x 4 pose)")
    for n, values in rows:
        if len(values) != expected:
            raise DatasetError(f"{path}:{n}: {len(values)} numbers, expected {expected} ({fmt.upper()})")
    table = np.array([v for _, v in rows])
    if fmt == "tum":
        return Trajectory.from_samples([seconds_to_ns(t) for t in stamps], table[:, 1:4], table[:, 4:8])
    poses = np.tile(np.eye(4), (len(table), 1, 1))
    poses[:, :3, :] = table.reshape(-1, 3, 4)
    times_file = path.parent / "times.txt"
    if times_file.is_file():
        times = np.loadtxt(times_file, ndmin=1)
        if len(times) != len(poses):
            raise DatasetError(f"{times_file}: {len(times)} times for the {len(poses)} poses of {path.name}")
    else:
        times = np.arange(len(poses)) * 0.1
    return Trajectory.from_matrices(np.round(times * 1e9).astype(np.int64), poses)


def seconds_to_ns(text: str) -> int:
    """Seconds as written (``1700000000.120389``) to integer nanoseconds, without float rounding."""
    if "e" in text.lower():
        return int(round(float(text) * 1e9))
    whole, _, frac = text.partition(".")
    sign = -1 if whole.startswith("-") else 1
    return sign * (abs(int(whole or "0")) * 1_000_000_000 + int((frac + "000000000")[:9]))


def write_tum(path: str | Path, traj: Trajectory) -> None:
    """Write ``traj`` as a TUM file (seconds with nanosecond digits)."""
    lines = [f"{t // 1_000_000_000}.{t % 1_000_000_000:09d} " + " ".join(f"{v:.9f}" for v in (*p, *q))
             for t, p, q in zip(traj.t_ns.tolist(), traj.xyz, traj.quat, strict=True)]
    Path(path).write_text("\n".join(lines) + "\n")


def write_kitti_poses(path: str | Path, traj: Trajectory) -> None:
    """Write ``traj`` as KITTI poses and its times as ``times.txt`` in the same folder."""
    m = traj.matrices()[:, :3, :].reshape(-1, 12)
    Path(path).write_text("\n".join(" ".join(f"{v:.9e}" for v in row) for row in m) + "\n")
    (Path(path).parent / "times.txt").write_text(
        "\n".join(f"{(t - traj.t_ns[0]) / 1e9:.9f}" for t in traj.t_ns.tolist()) + "\n")


def align_rigid(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The 4 x 4 rigid transform (no scale) that best maps ``source`` points onto ``target`` (Kabsch)."""
    ms, mt = source.mean(0), target.mean(0)
    u, _, vt = np.linalg.svd((source - ms).T @ (target - mt))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1, 1, d]) @ u.T
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, mt - rot @ ms
    return out


def absolute_trajectory_error(estimate: np.ndarray, truth: np.ndarray) -> float:
    """RMSE in metres between two (N, 3) position tracks after the best rigid alignment (ATE)."""
    t = align_rigid(estimate, truth)
    moved = estimate @ t[:3, :3].T + t[:3, 3]
    return float(np.sqrt(np.mean(np.sum((moved - truth) ** 2, axis=1))))
