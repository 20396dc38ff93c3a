"""How many candidates a map's queries verify by default, as its manifest keeps it.

A narrow-view sensor needs a deeper verification than a spinning one: the right scan of a
70-degree Livox cone often ranks 11-25 in the descriptor search. ``rpr-index build --sensor NAME``
records the profile's depth (:func:`model.sensors.verify_depth`: ``livox`` 25, the others 10), or
the one ``--verify-k`` names, under :data:`MANIFEST_KEY`::

    "verification": {"verify_k": 25}

``POST /localize`` and ``rpr-index query`` register that many candidates where the request names
no ``verify_k``. A map without the key (built before it existed, or without ``--sensor``)
verifies :data:`model.sensors.DEFAULT_VERIFY_K`. The depth is a query-time setting, not part of
how the entries were made: it is not in the index id, ``rpr-index add`` and ``remove`` keep it,
and an operator may edit it in the manifest.
"""

from __future__ import annotations

from typing import Any

from index.errors import IndexCorruptError
from model.sensors import DEFAULT_VERIFY_K, verify_depth

MANIFEST_KEY = "verification"
# the most a request may ask for (the service's verify_k bound), so a map's default is one too
MAX_VERIFY_K = 50


def verification_for(sensor: str | None, verify_k: int | None = None) -> dict[str, int] | None:
    """The manifest entry of a map built for ``sensor`` (its profile's depth) or with an explicit
    ``verify_k`` (which wins); None where neither is given (the map keeps the default).

    Raises:
        model.errors.ConfigError: an unknown sensor, or a ``verify_k`` outside 1..50.
    """
    from model.errors import ConfigError

    if verify_k is not None:
        if not _is_depth(verify_k):
            raise ConfigError(f"verify_k must be a whole number of candidates in 1..{MAX_VERIFY_K}, got {verify_k!r}")
        return {"verify_k": int(verify_k)}
    return None if sensor is None else {"verify_k": verify_depth(sensor)}


def manifest_verify_k(manifest: dict, where: str = "index") -> int:
    """The default verification depth a manifest records (:data:`DEFAULT_VERIFY_K` without one).

    Raises:
        IndexCorruptError: an entry that is not ``{"verify_k": N}`` with N in 1..50.
    """
    entry = manifest.get(MANIFEST_KEY)
    if entry is None:
        return DEFAULT_VERIFY_K
    if not _is_entry(entry):
        raise IndexCorruptError(f"{where}: manifest {MANIFEST_KEY!r} must be {{\"verify_k\": N}} with N a whole "
                                f"number in 1..{MAX_VERIFY_K}, found {entry!r}; fix it or rebuild the index")
    return int(entry["verify_k"])


def map_verify_k(map_index: Any) -> int:
    """The depth ``map_index``'s queries verify by default: its ``verify_k``
    (``MapIndex.verify_k``), or :data:`DEFAULT_VERIFY_K` for a map object without one (a stand-in
    plugged into the service's dependencies, as :func:`index.verification.map_registration_config`
    allows for the registration settings)."""
    k: Any = getattr(map_index, "verify_k", None)
    return int(k) if _is_depth(k) else DEFAULT_VERIFY_K


def check_verification(entry: Any) -> None:
    """Refuse a ``verification`` entry to write that :func:`manifest_verify_k` would not read back.

    Raises:
        model.errors.ConfigError: naming what was found.
    """
    from model.errors import ConfigError

    if not _is_entry(entry):
        raise ConfigError(f"verification must be {{\"verify_k\": N}} with N a whole number in 1..{MAX_VERIFY_K}, "
                          f"got {entry!r}")


def _is_entry(entry: Any) -> bool:
    return isinstance(entry, dict) and set(entry) == {"verify_k"} and _is_depth(entry["verify_k"])


def _is_depth(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= MAX_VERIFY_K
