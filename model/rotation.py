"""Seeded random rotations for the rotated evaluation settings.

The benchmark's rotated settings rotate every database and query cloud independently about
its centroid, by a rotation drawn from a seed fixed per file, so a run is repeatable across
processes and machines. The seed comes from a SHA-256 of a key naming the file (for example
``"run_03/1400000123"``), never from Python's ``hash()``, which is salted per process.

Settings are written as strings: ``"none"``, ``"yaw:DEG"`` (a uniform angle in
``[-DEG, DEG]`` about the z (gravity) axis) and ``"so3"`` (uniform over all rotations).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from model.errors import ConfigError


def key_seed(key: str, salt: str = "", seed: int = 0) -> int:
    """A 64-bit seed derived from a string key, stable across processes and platforms.

    Args:
        key: names the file, e.g. ``"<run>/<timestamp>"``.
        salt: separates independent streams for the same key (e.g. ``"yaw"`` and ``"so3"``).
        seed: a global seed, to draw a different but still repeatable set of rotations.
    """
    digest = hashlib.sha256(f"{seed}|{salt}|{key}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


def yaw_matrix(angle: float) -> np.ndarray:
    """Rotation by ``angle`` radians about the z axis, as a (3, 3) float64 matrix."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a (not necessarily unit) quaternion ``(w, x, y, z)``."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def random_yaw(rng: np.random.Generator, max_deg: float = 180.0) -> np.ndarray:
    """A rotation about z by an angle uniform in ``[-max_deg, max_deg]`` degrees."""
    return yaw_matrix(np.deg2rad(max_deg) * rng.uniform(-1.0, 1.0))


def random_so3(rng: np.random.Generator) -> np.ndarray:
    """A rotation uniform over SO(3) (Haar measure).

    A 4-D standard normal vector, normalised, is uniform on the unit 3-sphere, and unit
    quaternions uniform on the sphere give rotations uniform over SO(3).
    """
    q = rng.standard_normal(4)
    while np.linalg.norm(q) < 1e-9:  # measure zero, but never divide by zero
        q = rng.standard_normal(4)
    return quaternion_matrix(q)


def rotate_about_centroid(points: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Rotate an (N, 3) cloud about its own centroid (the centroid stays where it was)."""
    points = np.asarray(points, dtype=np.float64)
    centroid = points.mean(axis=0)
    return (points - centroid) @ rotation.T + centroid


@dataclass(frozen=True)
class RotationSetting:
    """One evaluation setting: ``kind`` is ``none``, ``yaw`` or ``so3``; ``max_deg`` for yaw."""

    kind: str = "none"
    max_deg: float = 0.0

    @classmethod
    def parse(cls, text: str) -> RotationSetting:
        """Read ``"none"``, ``"yaw:DEG"`` (0 <= DEG <= 180) or ``"so3"``.

        Raises:
            ConfigError: for any other text.
        """
        t = text.strip().lower()
        if t == "none":
            return cls("none", 0.0)
        if t == "so3":
            return cls("so3", 0.0)
        if t.startswith("yaw:"):
            try:
                deg = float(t[4:])
            except ValueError:
                deg = float("nan")
            if not 0.0 <= deg <= 180.0:
                raise ConfigError(f"rotation 'yaw:DEG' needs 0 <= DEG <= 180, found {text!r}")
            return cls("yaw", deg)
        raise ConfigError(f"rotation must be 'none', 'yaw:DEG' or 'so3', found {text!r}")

    @property
    def label(self) -> str:
        """The setting as it parses back: ``none``, ``yaw:30``, ``so3``."""
        if self.kind == "yaw":
            return f"yaw:{self.max_deg:g}"
        return self.kind

    def matrix(self, key: str, seed: int = 0) -> np.ndarray:
        """The rotation this setting gives the file named ``key`` (identity for ``none``).

        For yaw the file's uniform draw ``u`` in [-1, 1] is the same at every ``max_deg``, so
        in a sweep each cloud turns further, in the same direction, as the limit grows.
        """
        if self.kind == "none":
            return np.eye(3)
        rng = np.random.default_rng(key_seed(key, self.kind, seed))
        if self.kind == "yaw":
            return random_yaw(rng, self.max_deg)
        if self.kind == "so3":
            return random_so3(rng)
        raise ConfigError(f"rotation kind must be none, yaw or so3, found {self.kind!r}")

    def apply(self, points: np.ndarray, key: str, seed: int = 0) -> np.ndarray:
        """``points`` rotated about their centroid by this setting's rotation for ``key``."""
        if self.kind == "none":
            return np.asarray(points, dtype=np.float64)
        return rotate_about_centroid(points, self.matrix(key, seed))


SWEEP_DEGREES = (0, 30, 60, 90, 120, 150, 180)
"""Maximum yaw angles of the sweep, as in the paper's figure (0 to 180 degrees)."""
