"""LiDAR profiles as data: where each sensor's rays point, how far they reach, how they fail.

Two kinds of pattern:

- ``spinning`` (Velodyne, Ouster): a column of beams at fixed elevations turns about the
  sensor's z axis; one scan is one turn of ``azimuth_steps`` columns, its start jittered by
  less than a step.
- ``rosette`` (Livox-like): two Risley prisms turning at different, incommensurate rates sweep
  one beam over a cone of ``fov`` degrees around the sensor's x axis (it looks forward). The
  curve never closes, so the pattern of a scan depends on when it starts: successive scans
  fall between each other's rays and the cone fills in over time. The deflection is
  ``a (exp(i w1 t) + exp(i w2 t))`` with ``a = fov / 4``: petals through the centre, about
  ``f1 - f2`` of them a second, each turned by an irrational share of a turn from the last.

The sensor frame is x forward, y left, z up. Ranges are metres, angles degrees. Figures follow
the makers' data sheets at 10 Hz (rounded); the HDL-64E keeps the simulator's earlier model
(64 evenly spread beams) so that datasets made before sensor profiles are made again bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from model.errors import ConfigError

PATTERNS = ("spinning", "rosette")


@dataclass(frozen=True)
class SensorProfile:
    """One LiDAR model.

    Attributes:
        name: as in :data:`model.sensors.SENSORS`.
        pattern: ``"spinning"`` or ``"rosette"``.
        elevations: spinning: each beam's elevation, degrees, top first.
        azimuth_steps: spinning: columns per turn.
        fov: rosette: full cone angle, degrees.
        rate: rosette: rays per second; a scan lasts ``period`` seconds.
        prism_hz: rosette: the two prisms' turns per second (opposite signs).
        max_range, min_range: metres; nearer returns are lost in the sensor's blind zone.
        range_noise: metres, standard deviation of the range.
        dropout: share of returns lost at random.
        height: metres above the ground on a vehicle.
    """

    name: str
    pattern: str = "spinning"
    elevations: tuple[float, ...] = ()
    azimuth_steps: int = 1024
    fov: float = 0.0
    rate: float = 0.0
    period: float = 0.1
    prism_hz: tuple[float, float] = (0.0, 0.0)
    max_range: float = 100.0
    min_range: float = 2.5
    range_noise: float = 0.02
    dropout: float = 0.05
    height: float = 1.73
    _elevation_rad: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.pattern not in PATTERNS:
            raise ConfigError(f"pattern must be one of {', '.join(PATTERNS)}; found {self.pattern!r}")
        if self.pattern == "spinning" and (not self.elevations or self.azimuth_steps < 1):
            raise ConfigError(f"sensor {self.name}: a spinning pattern needs elevations and azimuth_steps >= 1")
        if self.pattern == "rosette" and not (0 < self.fov < 180 and self.rate * self.period >= 1):
            raise ConfigError(f"sensor {self.name}: a rosette needs 0 < fov < 180 and at least one ray a scan; "
                              f"found fov {self.fov}, {self.rate * self.period} rays")
        if not 0 <= self.min_range < self.max_range:
            raise ConfigError(f"sensor {self.name}: expected 0 <= min_range < max_range; found "
                              f"{self.min_range}, {self.max_range}")
        # the radians of the spinning pattern, computed once (np.linspace then deg2rad, as before profiles)
        object.__setattr__(self, "_elevation_rad", np.deg2rad(np.asarray(self.elevations, dtype=float)))

    @property
    def beams(self) -> int:
        """Beams of a spinning sensor; 1 for a rosette (one beam swept)."""
        return len(self.elevations) if self.pattern == "spinning" else 1

    @property
    def vertical_fov(self) -> tuple[float, float]:
        """(lowest, highest) elevation of any ray, degrees."""
        if self.pattern == "spinning":
            return float(min(self.elevations)), float(max(self.elevations))
        return -self.fov / 2, self.fov / 2

    @property
    def rays_per_scan(self) -> int:
        if self.pattern == "spinning":
            return self.beams * self.azimuth_steps
        return int(round(self.rate * self.period))

    def directions(self, rng: np.random.Generator, time: float = 0.0, azimuth_steps: int | None = None
                   ) -> np.ndarray:
        """Unit ray directions of one scan in the sensor frame, (N, 3).

        Args:
            rng: a spinning sensor draws its sweep's start from it (one uniform draw).
            time: seconds; where a rosette's curve starts (ignored by spinning sensors).
            azimuth_steps: a spinning sensor's columns this scan, instead of ``azimuth_steps``.
        """
        if self.pattern == "spinning":
            steps = azimuth_steps or self.azimuth_steps
            az = np.linspace(0, 2 * np.pi, steps, endpoint=False) + rng.uniform(0, 2 * np.pi / steps)
            el, az = np.meshgrid(self._elevation_rad, az, indexing="ij")
            return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
        t = time + np.arange(self.rays_per_scan) / self.rate
        a = np.deg2rad(self.fov) / 4
        w1, w2 = 2 * np.pi * self.prism_hz[0], 2 * np.pi * self.prism_hz[1]
        dy = a * (np.cos(w1 * t) + np.cos(w2 * t))
        dz = a * (np.sin(w1 * t) + np.sin(w2 * t))
        off = np.hypot(dy, dz)  # angle off the x axis
        s = np.sin(off) / np.where(off > 0, off, 1.0)
        return np.stack([np.cos(off), dy * s, dz * s], -1)


def _spread(top: float, bottom: float, beams: int) -> tuple[float, ...]:
    return tuple(float(e) for e in np.linspace(top, bottom, beams))


# prism rates: f1 - f2 ~ 1100 petals a second (about a degree between petals at the rim after
# 0.1 s); (f1 + f2) / (f1 - f2) ~ 0.387 turns each petal by an irrational share of a half turn, and
# neither rate is a multiple of 10 Hz, so a scan's rosette is a new shape, not the last one turned
_PRISM_HZ = (765.43, -338.27)

PROFILES: dict[str, SensorProfile] = {
    # the simulator's model before profiles: keep as is, its datasets repeat bit for bit
    "hdl64e": SensorProfile("hdl64e", elevations=_spread(2.0, -24.8, 64), azimuth_steps=2048),
    "vlp16": SensorProfile("vlp16", elevations=_spread(15.0, -15.0, 16), azimuth_steps=1800, max_range=100.0,
                           min_range=1.0, range_noise=0.03, dropout=0.03),
    "hdl32e": SensorProfile("hdl32e", elevations=_spread(10.67, -30.67, 32), azimuth_steps=2170,
                            max_range=100.0, min_range=1.0, range_noise=0.02, dropout=0.04),
    "os1-128": SensorProfile("os1-128", elevations=_spread(22.5, -22.5, 128), azimuth_steps=1024,
                             max_range=120.0, min_range=0.8, range_noise=0.03, dropout=0.03),
    "os0-64": SensorProfile("os0-64", elevations=_spread(45.0, -45.0, 64), azimuth_steps=1024, max_range=50.0,
                            min_range=0.5, range_noise=0.03, dropout=0.03),
    # an Avia-like unit: 240k rays a second, 70.4 degree cone, 190 m
    "livox": SensorProfile("livox", pattern="rosette", fov=70.4, rate=240_000.0, period=0.1,
                           prism_hz=_PRISM_HZ, max_range=190.0, min_range=1.0,
                           range_noise=0.02, dropout=0.02),
}


def profile(name: str) -> SensorProfile:
    """A profile by name (``"os1-128"``; a ``:mount`` suffix is ignored here)."""
    key = name.strip().lower().partition(":")[0]
    if key not in PROFILES:
        raise ConfigError(f"unknown sensor {key!r}; expected one of {', '.join(PROFILES)}")
    return PROFILES[key]


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Sensor-to-world rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` (radians; ROS REP-103 order)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def matrix_rpy(rotation: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of a rotation, the inverse of :func:`rpy_matrix` (pitch in [-pi/2, pi/2])."""
    r = np.asarray(rotation, dtype=float)
    pitch = float(np.arcsin(np.clip(-r[2, 0], -1.0, 1.0)))
    if abs(r[2, 0]) < 1 - 1e-9:
        return float(np.arctan2(r[2, 1], r[2, 2])), pitch, float(np.arctan2(r[1, 0], r[0, 0]))
    # gimbal lock: only roll - yaw (or roll + yaw) is defined; put it all in yaw
    return 0.0, pitch, float(np.arctan2(-r[0, 1], r[1, 1]))
