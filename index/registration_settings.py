"""The registration settings of a map's stored clouds, as its manifest keeps them.

A map entry's registration cloud is made once, at build time (:func:`index.build.registration_cloud`),
and cropped, voxelised and described with the settings of that build. A query registered
against it must be prepared the same way: a query cropped at 60 m against entries cropped at
100 m sees less of the far structure the entries hold, and its features differ. So
``rpr-index build`` writes the settings that shape a prepared cloud into the manifest under
:data:`MANIFEST_KEY`::

    "registration": {"voxel": 1.0, "max_range": 100.0, "max_keypoints": 1000,
                     "feature_radius": null, "level_min_tilt": null}

and everything that prepares a query for a map (``index.verification``, the service,
``rpr-index query``, ``index.calibrate``) reads them back with :func:`manifest_registration`.
The other fields of :class:`registration.RegistrationConfig` (RANSAC, the fine step, scoring)
act on prepared clouds only and keep their defaults.

An index built before the manifest kept them has no such key: its clouds were made with the
defaults of the time, :data:`LEGACY_SETTINGS` (60 m), and such an index keeps working as it
did. To give a Livox map's entries their 100 m clouds and 5 m features, rebuild it with
``--sensor livox``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from index.errors import IndexCorruptError, IndexMismatchError

if TYPE_CHECKING:  # registration is imported where a config is made (it pulls in numba)
    from registration import RegistrationConfig

MANIFEST_KEY = "registration"
# The fields of RegistrationConfig that registration.prepare reads: they shape a stored cloud.
CLOUD_FIELDS = ("voxel", "max_range", "max_keypoints", "feature_radius", "level_min_tilt")
# What every index built before MANIFEST_KEY existed was made with: RegistrationConfig's
# defaults of that time. Pinned here, not read from RegistrationConfig, so that a later change
# of a default cannot silently re-read an old index's clouds under other settings.
LEGACY_SETTINGS: dict[str, Any] = {"voxel": 1.0, "max_range": 60.0, "max_keypoints": 1000,
                                   "feature_radius": None, "level_min_tilt": None}
# registration.prepare_for_registration drops the nearest metre of every cloud
_MIN_RANGE_M = 1.0


def settings_of(config: RegistrationConfig) -> dict[str, Any]:
    """The manifest form of ``config``: its :data:`CLOUD_FIELDS`, as plain JSON values."""
    out: dict[str, Any] = {}
    for name in CLOUD_FIELDS:
        value = getattr(config, name)
        out[name] = value if value is None else (int(value) if name == "max_keypoints" else float(value))
    return out


def config_from_settings(settings: Any, where: str = "registration settings") -> RegistrationConfig:
    """The :class:`registration.RegistrationConfig` of a manifest's ``registration`` entry.

    Every one of :data:`CLOUD_FIELDS` must be present, and nothing else: a key this version
    does not know may change how the entries were made, so it is refused rather than ignored.

    Raises:
        IndexCorruptError: not a mapping, a missing or unknown key, or an impossible value
            (naming the key, the value found and what was expected).
    """
    from registration import RegistrationConfig, RegistrationInputError

    if not isinstance(settings, dict):
        raise IndexCorruptError(f"{where}: expected an object of {', '.join(CLOUD_FIELDS)}, "
                                f"found {type(settings).__name__} {settings!r}; rebuild the index")
    missing = [k for k in CLOUD_FIELDS if k not in settings]
    unknown = sorted(set(settings) - set(CLOUD_FIELDS))
    if missing or unknown:
        parts = ([f"lacks {', '.join(missing)}"] if missing else []) + \
                ([f"has unknown keys {', '.join(map(str, unknown))}"] if unknown else [])
        raise IndexCorruptError(f"{where}: {' and '.join(parts)}; expected exactly {', '.join(CLOUD_FIELDS)} "
                                "(an index written by a newer rpr, or edited by hand?); rebuild the index")
    _check_number(settings, "voxel", where, low=0.0)
    _check_number(settings, "max_range", where, low=_MIN_RANGE_M, optional=True,
                  why=f"registration drops the nearest {_MIN_RANGE_M:g} m, so a range at or below it keeps nothing")
    _check_number(settings, "feature_radius", where, low=0.0, optional=True)
    _check_number(settings, "level_min_tilt", where, low=0.0, high=180.0, optional=True, closed=True)
    keypoints = settings["max_keypoints"]
    if isinstance(keypoints, bool) or not isinstance(keypoints, int) or keypoints < 3:
        raise IndexCorruptError(f"{where}: max_keypoints must be an integer of at least 3, found {keypoints!r}; "
                                "rebuild the index")
    try:
        return RegistrationConfig(**{k: settings[k] for k in CLOUD_FIELDS})
    except (RegistrationInputError, TypeError, ValueError) as e:
        raise IndexCorruptError(f"{where}: {e}; rebuild the index") from None


def manifest_registration(manifest: dict, where: str = "index") -> RegistrationConfig:
    """The registration settings an index's entries were prepared with (its queries must be too).

    A manifest without :data:`MANIFEST_KEY` (built before it existed) gives
    :data:`LEGACY_SETTINGS`, what its clouds were made with.

    Raises:
        IndexCorruptError: a present but malformed entry (see :func:`config_from_settings`).
    """
    settings = manifest.get(MANIFEST_KEY, LEGACY_SETTINGS)
    return config_from_settings(settings, f"{where}: manifest {MANIFEST_KEY!r}")


def registration_config_for_sensor(name: str | None = None) -> RegistrationConfig:
    """The registration settings for scans of a sensor by name (``model.sensors``): the
    defaults of :class:`registration.RegistrationConfig` with the profile's
    ``registration_range`` as ``max_range`` and its ``registration_feature_radius`` as
    ``feature_radius`` (``None``: the default profile's).

    Raises:
        model.errors.ConfigError: an unknown sensor or mount.
    """
    from dataclasses import replace

    from model.sensors import registration_feature_radius, registration_range
    from registration import RegistrationConfig

    return replace(RegistrationConfig(), max_range=registration_range(name),
                   feature_radius=registration_feature_radius(name))


def same_clouds(a: RegistrationConfig, b: RegistrationConfig) -> bool:
    """Whether two configs prepare a cloud the same way (their :data:`CLOUD_FIELDS` agree)."""
    return settings_of(a) == settings_of(b)


def check_same_clouds(query: RegistrationConfig, entries: RegistrationConfig, where: str) -> None:
    """Refuse a query prepared otherwise than the map's entries.

    Raises:
        IndexMismatchError: naming the settings that differ, the query's and the map's.
    """
    q, m = settings_of(query), settings_of(entries)
    if q != m:
        diff = ", ".join(f"{k} {q[k]!r} (the map's: {m[k]!r})" for k in CLOUD_FIELDS if q[k] != m[k])
        raise IndexMismatchError(f"{where}: the query's registration cloud was prepared with {diff}; "
                                 "prepare it with the map's settings (MapIndex.registration_config)")


def _check_number(settings: dict, key: str, where: str, *, low: float, high: float = math.inf,
                  optional: bool = False, closed: bool = False, why: str = "") -> None:
    """``settings[key]`` a finite number above ``low`` (at least ``low`` where ``closed``) and
    at most ``high``, or None where ``optional``; IndexCorruptError naming it otherwise."""
    value = settings[key]
    if value is None and optional:
        return
    number = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    inside = number and (value >= low if closed else value > low) and value <= high
    if not inside:
        bound = f"{'at least' if closed else 'above'} {low:g}"
        if math.isfinite(high):
            bound += f" and at most {high:g}"
        raise IndexCorruptError(f"{where}: {key} must be a finite number {bound}{' or null' if optional else ''}, "
                                f"found {value!r}{' (' + why + ')' if why and number else ''}; rebuild the index")
