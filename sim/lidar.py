"""A LiDAR that casts rays against a triangle mesh, for any profile of :mod:`sim.sensors`.

Ray casting goes through Embree (``trimesh.ray.ray_pyembree`` on the ``embreex`` bindings):
about 25 ms for a 65k-ray scan of the small town, where a numpy ray-triangle test would take
minutes. A scan: the profile's ray pattern, turned by the sensor's attitude (a yaw, or any
rotation for a tilted vehicle or a handheld sensor), a range limit and blind zone, Gaussian
range noise and random drop-outs. :class:`LidarConfig` is the HDL-64E-like model the submap
recipe has used from the start; a :class:`~sim.sensors.SensorProfile` is any other sensor.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from sim.sensors import SensorProfile
from sim.town import ALBEDO


@dataclass(frozen=True)
class LidarConfig:
    """Sensor parameters; ``azimuth_steps`` 2048 is close to a real HDL-64E at 10 Hz."""

    beams: int = 64
    elevation_top: float = 2.0  # degrees
    elevation_bottom: float = -24.8
    azimuth_steps: int = 1024
    max_range: float = 100.0  # metres
    min_range: float = 2.5  # returns off the own car are dropped
    range_noise: float = 0.02  # metres, standard deviation
    dropout: float = 0.05  # fraction of returns lost at random
    height: float = 1.73  # sensor above the ground (as in KITTI)

    def profile(self) -> SensorProfile:
        """The same sensor as a profile (what :class:`Lidar` casts with)."""
        return SensorProfile("hdl64e", elevations=tuple(float(e) for e in np.linspace(
            self.elevation_top, self.elevation_bottom, self.beams)), azimuth_steps=self.azimuth_steps,
            max_range=self.max_range, min_range=self.min_range, range_noise=self.range_noise,
            dropout=self.dropout, height=self.height)


class Lidar:
    """A LiDAR looking at one fixed scene.

    Args:
        mesh: the scene.
        labels: a class label per face (see :mod:`sim.town`), for reflectance.
        config: the sensor: a profile of :mod:`sim.sensors` or a :class:`LidarConfig`
            (the default, an HDL-64E-like model at 1024 columns).
    """

    def __init__(self, mesh: trimesh.Trimesh, labels: np.ndarray,
                 config: LidarConfig | SensorProfile | None = None):
        config = config or LidarConfig()
        self.config = config
        self.profile = config.profile() if isinstance(config, LidarConfig) else config
        self.mesh = mesh
        self.labels = labels
        self._normals = np.asarray(mesh.face_normals)
        self._corner = np.asarray(mesh.vertices)[np.asarray(mesh.faces)[:, 0]]
        self._caster = RayMeshIntersector(mesh)

    def with_profile(self, profile: SensorProfile) -> Lidar:
        """The same scene seen by another sensor (sharing the ray-casting structure)."""
        other = copy.copy(self)
        other.config = other.profile = profile
        return other

    def scan(self, position: np.ndarray, yaw: float, rng: np.random.Generator,
             azimuth_steps: int | None = None, rotation: np.ndarray | None = None,
             time: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """One scan from the sensor at ``position`` (x, y, z) facing ``yaw``.

        ``azimuth_steps`` overrides a spinning profile's resolution (fine raw scans, coarse
        submap scans) without building the scene's ray-casting structure again. ``rotation``
        (3 x 3, sensor to world) replaces ``yaw`` with any attitude; ``time`` (seconds) is
        where a rosette pattern starts.

        Returns:
            points in the sensor frame (x forward, y left, z up), (N, 3) float64, and a
            reflectance in [0, 1] per point.
        """
        c = self.profile
        local = c.directions(rng, time, azimuth_steps)
        world = _turn(local, yaw) if rotation is None else _rotate(local, np.asarray(rotation, dtype=float))
        origin = np.asarray(position, dtype=float)
        # first hits only: trimesh's fast path, rays come back in order; the range is the
        # ray-plane distance of the hit triangle (all rays share one origin)
        tri, ray = self._caster.intersects_id(np.broadcast_to(origin, world.shape), world,
                                              multiple_hits=False, return_locations=False)
        normal = self._normals[tri]
        facing = np.einsum("ij,ij->i", normal, world[ray])
        dist = np.einsum("ij,ij->i", normal, self._corner[tri] - origin) / np.where(facing == 0, 1e-12, facing)
        keep = (dist > c.min_range) & (dist < c.max_range) & (rng.random(len(ray)) >= c.dropout)
        tri, ray, dist, facing = tri[keep], ray[keep], dist[keep], facing[keep]
        dist = dist + rng.normal(0.0, c.range_noise, len(dist))
        points = local[ray] * dist[:, None]
        refl = ALBEDO[self.labels[tri]] * (0.4 + 0.6 * np.abs(facing)) + rng.normal(0, 0.02, len(tri))
        return points, np.clip(refl, 0.0, 1.0)


def _rotate(points: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """``points @ rotation.T``, element-wise like :func:`_turn` (faster than BLAS on (N, 3))."""
    r = rotation
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    out = np.empty_like(points)
    out[:, 0] = r[0, 0] * x + r[0, 1] * y + r[0, 2] * z
    out[:, 1] = r[1, 0] * x + r[1, 1] * y + r[1, 2] * z
    out[:, 2] = r[2, 0] * x + r[2, 1] * y + r[2, 2] * z
    return out


def _turn(points: np.ndarray, yaw: float) -> np.ndarray:
    """Rotate about z by ``yaw`` (element-wise: a BLAS matmul of (N, 3) by (3, 3) is slower)."""
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.empty_like(points)
    out[:, 0] = c * points[:, 0] - s * points[:, 1]
    out[:, 1] = s * points[:, 0] + c * points[:, 1]
    out[:, 2] = points[:, 2]
    return out


def to_world(points: np.ndarray, position: np.ndarray, yaw: float) -> np.ndarray:
    """Sensor-frame points into the world frame of a sensor at ``position`` facing ``yaw``."""
    out = _turn(points, yaw)
    out += np.asarray(position, dtype=float)
    return out


def to_frame(points: np.ndarray, origin: np.ndarray, yaw: float) -> np.ndarray:
    """World points into a frame at ``origin`` turned by ``yaw`` (the inverse of :func:`to_world`)."""
    return _turn(points - np.asarray(origin, dtype=float), -yaw)
