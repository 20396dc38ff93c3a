"""Whether a map's confidence calibration was fit on the map as it is now.

``rpr-index calibrate`` writes the manifest's ``calibration`` and stamps it with the index id
and size it was fit on. ``rpr-index add`` and ``remove`` keep it (same sensor, same kind of
place: a better guess than the uncalibrated default), so the stamp then names an earlier
version of the map; ``rpr-index info`` says so, and a refit is one command.
"""

from __future__ import annotations

CALIBRATION_KEY = "calibration"


def stamped(calibration: dict, manifest: dict) -> dict:
    """``calibration`` with the id and size of the map it was fit on (the manifest's)."""
    return {**calibration, "fit_index_id": manifest["index_id"], "fit_count": int(manifest["count"])}


def calibration_state(manifest: dict) -> dict:
    """``calibrated`` (a fit is stored), ``current`` (fit on this very map; None where the fit
    predates the stamp), and ``fit_count`` (the entries it was fit on, where stamped)."""
    cal = manifest.get(CALIBRATION_KEY)
    if not cal or cal.get("calibrated", True) is False:
        return {"calibrated": False, "current": None, "fit_count": None}
    if "fit_index_id" not in cal:
        return {"calibrated": True, "current": None, "fit_count": None}
    return {"calibrated": True, "current": cal["fit_index_id"] == manifest["index_id"],
            "fit_count": cal.get("fit_count")}


def describe(state: dict, count: int) -> str:
    """One line for ``rpr-index info``."""
    if not state["calibrated"]:
        return "none (uncalibrated default; rpr-index calibrate fits it)"
    if state["current"] is None:
        return "fit (on which version of the map is not recorded)"
    if state["current"]:
        return "fit on this map"
    return (f"fit on an earlier version of this map ({state['fit_count']} entries, now {count}); "
            "rpr-index calibrate refits it")
