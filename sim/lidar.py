"""A Velodyne HDL-64E-like LiDAR that casts rays against a triangle mesh.

Ray casting goes through Embree (``trimesh.ray.ray_pyembree`` on the ``embreex`` bindings):
about 40 ms for a 65k-ray scan of a town, where a numpy ray-triangle test would take
minutes. The model: 64 beams evenly spread from +2 to -24.8 degrees, a full turn of
azimuth starting at a random angle, a range limit, Gaussian range noise and random drop-outs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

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


class Lidar:
    """A LiDAR looking at one fixed scene.

    Args:
        mesh: the scene.
        labels: a class label per face (see :mod:`sim.town`), for reflectance.
        config: sensor parameters.
    """

    def __init__(self, mesh: trimesh.Trimesh, labels: np.ndarray, config: LidarConfig | None = None):
        self.config = config or LidarConfig()
        self.mesh = mesh
        self.labels = labels
        self._normals = np.asarray(mesh.face_normals)
        self._corner = np.asarray(mesh.vertices)[np.asarray(mesh.faces)[:, 0]]
        self._caster = RayMeshIntersector(mesh)
        c = self.config
        elevation = np.deg2rad(np.linspace(c.elevation_top, c.elevation_bottom, c.beams))
        self._elevation = elevation

    def scan(self, position: np.ndarray, yaw: float, rng: np.random.Generator,
             azimuth_steps: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One revolution from the sensor at ``position`` (x, y, z) facing ``yaw``.

        ``azimuth_steps`` overrides the configured resolution (fine raw scans, coarse submap
        scans) without building the scene's ray-casting structure again.

        Returns:
            points in the sensor frame (x forward, y left, z up), (N, 3) float64, and a
            reflectance in [0, 1] per point.
        """
        c = self.config
        steps = azimuth_steps or c.azimuth_steps
        az = np.linspace(0, 2 * np.pi, steps, endpoint=False) + rng.uniform(0, 2 * np.pi / steps)
        el, az = np.meshgrid(self._elevation, az, indexing="ij")
        local = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
        world = _turn(local, yaw)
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
