"""The LiDARs ``prepare`` knows by name, and the preprocessing that suits each.

A name is one of :data:`SENSORS` (``hdl64e``, the default of every command, ``vlp16``,
``hdl32e``, ``os1-128``, ``os0-64``, ``livox``), optionally followed by a mount:
``os0-64:handheld``. The simulator (:mod:`sim.sensors`) casts rays with the same names.

What changes between sensors is what ``prepare`` must drop or may keep: the nearest returns
(the vehicle or the person carrying it), how far the crop reaches (a short-range OS0-64, a
narrow forward-looking Livox that sees few points nearby) and whether "up" is known (a vehicle:
``gravity="known"``; a handheld sensor: ``gravity="unknown"``, any orientation).
``hdl64e`` on a vehicle is exactly ``PrepareConfig()``, what the shipped weights were trained on.

Each profile also names the range of its *registration* clouds (:func:`registration_range`):
verification crops both the query and the map's stored entries there; and the radius of their
FPFH features (:func:`registration_feature_radius`; None: registration's default of 3 voxels). ``rpr-index build
--sensor`` records it in the index manifest, and the service prepares a query's registration
cloud with the manifest's settings. The manifest also gets the number of candidates a query of
that map verifies (:func:`verify_depth`: a narrow cone needs more). It is a plain number here: ``model`` sits below
``registration`` in the import graph, and ``index.registration_settings`` turns it into a
``registration.RegistrationConfig``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from model.errors import ConfigError
from model.preprocess import PrepareConfig

DEFAULT_SENSOR = "hdl64e"
MOUNTS = ("vehicle", "handheld")
# metres: registration's crop for a profile that names no other, and for scans of no known
# sensor; the default of ``registration.RegistrationConfig.max_range`` (a test keeps them equal)
DEFAULT_REGISTRATION_RANGE = 60.0
# candidates verification registers for a profile that names no other depth (the service's and
# ``rpr-index query``'s default for a map built without ``--sensor``)
DEFAULT_VERIFY_K = 10


@dataclass(frozen=True)
class SensorPrep:
    """What ``prepare`` should assume about a sensor's scans.

    Attributes:
        description: the sensor in words.
        min_range: metres; nearer returns are the platform itself.
        crop_radius: metres of 3D range kept.
        handheld_min_range: metres; a person holds the sensor closer than a car carries it.
        registration_range: metres of 3D range kept in the registration clouds of the sensor's
            scans (query and map entries alike): verification's crop, independent of
            ``crop_radius`` (the network's input).
        registration_feature_radius: metres, the FPFH radius of those clouds; None keeps
            registration's default (3 voxels, chosen on KITTI's 360-degree scans).
        view_deg: horizontal field of view, degrees (360: a spinning sensor). Two scans facing
            farther apart than this share no direction (the revisit protocol's in-view subset).
        verify_k: the search's candidates verification registers by default for a map of the
            sensor's scans (``rpr-index build --sensor`` records it in the manifest).
    """

    description: str
    min_range: float
    crop_radius: float
    handheld_min_range: float = 0.8
    registration_range: float = DEFAULT_REGISTRATION_RANGE
    registration_feature_radius: float | None = None
    view_deg: float = 360.0
    verify_k: int = DEFAULT_VERIFY_K

    def __post_init__(self) -> None:
        # registration drops the nearest metre itself (registration.prepare_for_registration)
        if not (_is_number(self.registration_range) and self.registration_range > 1.0):
            raise ConfigError(f"{self.description}: registration_range must be a finite number of metres above 1, "
                              f"got {self.registration_range!r}")
        r = self.registration_feature_radius
        if r is not None and not (_is_number(r) and r > 0):
            raise ConfigError(f"{self.description}: registration_feature_radius must be None or a finite number of "
                              f"metres above 0, got {r!r}")
        if not (_is_number(self.view_deg) and 0 < self.view_deg <= 360):
            raise ConfigError(f"{self.description}: view_deg must be a number of degrees in (0, 360], "
                              f"got {self.view_deg!r}")
        if not (isinstance(self.verify_k, int) and not isinstance(self.verify_k, bool) and 1 <= self.verify_k <= 50):
            raise ConfigError(f"{self.description}: verify_k must be a whole number of candidates in 1..50, "
                              f"got {self.verify_k!r}")


def _is_number(value) -> bool:
    """A finite int or float (not a bool, which Python counts as an int)."""
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


SENSORS: dict[str, SensorPrep] = {
    # the defaults of PrepareConfig: the shipped weights' preprocessing, unchanged
    "hdl64e": SensorPrep("Velodyne HDL-64E: 64 beams, +2 to -24.8 deg, 360 deg", min_range=0.0, crop_radius=40.0),
    "vlp16": SensorPrep("Velodyne VLP-16: 16 beams, +-15 deg, 360 deg", min_range=1.0, crop_radius=40.0),
    "hdl32e": SensorPrep("Velodyne HDL-32E: 32 beams, +10.7 to -30.7 deg, 360 deg", min_range=1.0,
                         crop_radius=40.0),
    "os1-128": SensorPrep("Ouster OS1-128: 128 beams, +-22.5 deg, 360 deg", min_range=1.0, crop_radius=40.0),
    # 50 m of range at best: a 40 m crop would keep a thin rim of far returns only on one side
    "os0-64": SensorPrep("Ouster OS0-64: 64 beams, +-45 deg, 360 deg, short range", min_range=0.5,
                         crop_radius=30.0, handheld_min_range=0.5),
    # 70 deg forward cone: within 40 m it sees a wedge of street; the structure that tells places
    # apart is far (simulated returns reach 190 m, 99th percentile 123 m). Chosen on the
    # calibration town (seed 21), confirmed on the held-out seed 11 (issue 11, revisit protocol,
    # --max-scans 50 --rerank 10): crop 100 m with registration 100 m gave Livox +pose R@1
    # 79.7/79.7 (none/SO(3)) against 75.0/68.8 at 60/60 m. The two go together: the wider crop
    # alone lost queries, because a registration cropped at 60 m slides along the straight
    # streets a forward cone barely constrains, and picks wrong candidates.
    # FPFH radius 5 m (default 3): a narrow cone holds few voxels, and a descriptor needs more
    # of them around it. The descriptor's same candidates registered with 3 and with 5 m: the
    # query's pose right (1 m, 5 deg) for 43 -> 49 of 63 seed-11 Livox revisits (4 m: 49), 32 ->
    # 32 of 53 on seed 12 (its misses see nothing in common), 155 -> 164 of 211 real Livox Avia
    # keyframes (../shared/data/real; see the CHANGELOG, issue 11).
    # Verify 25 candidates, not 10: a narrow cone's right scan often ranks 11-25 in the search
    # while a wrong top-10 candidate cleared the uncalibrated inlier bar of the time, so the
    # deeper pass of verify_more_k never ran. Measured (eval/revisit-verify25, --rerank 25 against 10): real
    # Livox Avia + pose R@1 98.1 -> 99.5 unrotated, localised 87.2 -> 89.6; seed-11 Livox 84.4 ->
    # 85.9; 1.9x the verification time of a Livox query.
    "livox": SensorPrep("Livox-like: non-repetitive rosette, 70 deg cone looking forward", min_range=1.0,
                        crop_radius=100.0, registration_range=100.0, registration_feature_radius=5.0,
                        view_deg=70.4,  # the simulator's rosette cone (sim.sensors; a test keeps them equal)
                        verify_k=25),
}


def parse_sensor(name: str) -> tuple[str, str]:
    """``"os0-64:handheld"`` -> ``("os0-64", "handheld")``; a bare name is on a vehicle.

    Raises:
        ConfigError: an unknown sensor or mount, naming the known ones.
    """
    sensor, _, mount = name.strip().lower().partition(":")
    mount = mount or "vehicle"
    if sensor not in SENSORS:
        raise ConfigError(f"unknown sensor {sensor!r}; expected one of {', '.join(SENSORS)} "
                          f"(optionally :{'|'.join(MOUNTS)})")
    if mount not in MOUNTS:
        raise ConfigError(f"unknown mount {mount!r} in sensor {name!r}; expected one of {', '.join(MOUNTS)}")
    return sensor, mount


def names_a_sensor(label: str | None) -> bool:
    """Whether a profile label names one of :data:`SENSORS` (with any mount text after ``:``):
    ``"livox:handheld"`` does, a recording's own label (``"kitti"``, ``"livox-hku1"``) or None
    does not. Callers give such labels the default settings instead of refusing them."""
    return label is not None and str(label).partition(":")[0].strip().lower() in SENSORS


def registration_range(name: str | None = DEFAULT_SENSOR) -> float:
    """Metres of range the registration clouds of a sensor's scans keep (``"livox"`` -> 100).

    ``None`` (no sensor named) is the default profile's. The mount does not change it.

    Raises:
        ConfigError: an unknown sensor or mount, naming the known ones.
    """
    return float(_spec(name).registration_range)


def registration_feature_radius(name: str | None = DEFAULT_SENSOR) -> float | None:
    """Metres of FPFH radius for the registration clouds of a sensor's scans (``"livox"`` -> 5),
    or None for registration's default. ``None`` (no sensor named) is the default profile's.

    Raises:
        ConfigError: an unknown sensor or mount, naming the known ones.
    """
    r = _spec(name).registration_feature_radius
    return None if r is None else float(r)


def verify_depth(name: str | None = DEFAULT_SENSOR) -> int:
    """Candidates verification registers by default for a map of a sensor's scans (``"livox"``
    -> 25, the others 10). ``None`` (no sensor named) is the default profile's.

    Raises:
        ConfigError: an unknown sensor or mount, naming the known ones.
    """
    return int(_spec(name).verify_k)


def _spec(name: str | None) -> SensorPrep:
    """The profile of a sensor name (None: the default profile's); ConfigError when unknown."""
    return SENSORS[parse_sensor(DEFAULT_SENSOR if name is None else name)[0]]


def prepare_config(name: str = DEFAULT_SENSOR, mount: str | None = None, **overrides) -> PrepareConfig:
    """The :class:`PrepareConfig` for a sensor by name (``"vlp16"``, ``"livox:handheld"``).

    ``mount`` overrides the one in the name; a handheld sensor gets ``gravity="unknown"``.
    ``overrides`` set any other field (``prepare_config("vlp16", crop_radius=30)``).
    """
    sensor, named_mount = parse_sensor(name)
    mount = mount or named_mount
    if mount not in MOUNTS:
        raise ConfigError(f"unknown mount {mount!r}; expected one of {', '.join(MOUNTS)}")
    spec = SENSORS[sensor]
    if mount == "vehicle":
        config = PrepareConfig(min_range=spec.min_range, crop_radius=spec.crop_radius)
    else:
        config = PrepareConfig(min_range=spec.handheld_min_range, crop_radius=spec.crop_radius, gravity="unknown")
    unknown = sorted(set(overrides) - {f.name for f in fields(PrepareConfig)})
    if unknown:
        raise ConfigError(f"unknown preprocessing keys {unknown}; expected fields of PrepareConfig")
    return replace(config, **overrides) if overrides else config
