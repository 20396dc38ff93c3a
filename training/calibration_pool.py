"""Pool several runs of :mod:`training.calibration_eval` into one precision claim.

One town holds too few mapped queries to prove a 99% precision: with no wrong ``matched``
answer among n, the one-sided 95% Clopper-Pearson lower bound on precision is 0.05 ** (1 / n),
which passes 0.99 only from n = 299. Towns of different seeds are independent samples of the
same system, so their answers add up.

    python -m training.calibration_eval --pool eval/calibration-a eval/calibration-b --out eval/pooled
"""

from __future__ import annotations

import json
from pathlib import Path

CONFIDENCE = 0.95


def precision_lower_bound(right: int, answered: int, confidence: float = CONFIDENCE) -> float | None:
    """One-sided Clopper-Pearson lower bound on a proportion (None: nothing answered)."""
    if answered <= 0:
        return None
    if not 0 <= right <= answered:
        raise ValueError(f"right must lie in 0..{answered}, got {right}")
    if right == 0:
        return 0.0
    if right == answered:  # the beta quantile's closed form: (1 - confidence) ** (1 / n)
        return float((1.0 - confidence) ** (1.0 / answered))
    from scipy.stats import beta

    return float(beta.ppf(1.0 - confidence, right, answered - right + 1))


def _counts(records: list[dict]) -> dict:
    mapped = [q for q in records if q["mapped"]]
    unmapped = [q for q in records if q["unmapped"]]
    matched = [q for q in records if q["status"] == "matched"]
    return {
        "mapped": len(mapped), "unmapped": len(unmapped), "matched": len(matched),
        "matched_right": sum(bool(q["matched_right"]) for q in matched),
        "unmapped_unknown": sum(q["status"] == "unknown" for q in unmapped),
        "right_after_1": sum(bool(q["right_after"]) for q in mapped),
        "right_before_25": sum(bool(q["right_before_25"]) for q in mapped),
    }


def pool(folders: list[Path], setting: str = "none") -> dict:
    """Per-town and pooled counts of one rotation ``setting`` from each folder's calibration.json.

    Raises:
        FileNotFoundError: a folder without calibration.json.
        ValueError: a file without that setting's per-query records.
    """
    towns = {}
    for folder in folders:
        path = Path(folder) / "calibration.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: missing; run python -m training.calibration_eval --out {folder} first")
        data = json.loads(path.read_text())
        for name, res in data.get("datasets", {}).items():
            records = res.get("queries", {}).get(setting)
            if records is None:
                raise ValueError(f"{path}: no per-query records for setting {setting!r} in {name!r}")
            towns[f"{Path(folder).name}: {name}"] = _counts(records)
    if not towns:
        raise ValueError(f"no datasets in {', '.join(str(f) for f in folders)}")
    total = {k: sum(t[k] for t in towns.values()) for k in next(iter(towns.values()))}
    out = {"setting": setting, "confidence": CONFIDENCE, "towns": towns, "pooled": total}
    for counts in [*towns.values(), total]:
        counts["precision"] = counts["matched_right"] / counts["matched"] if counts["matched"] else None
        counts["precision_lower_bound"] = precision_lower_bound(counts["matched_right"], counts["matched"])
        counts["unknown_rate"] = counts["unmapped_unknown"] / counts["unmapped"] if counts["unmapped"] else None
    return out


def markdown(pooled: dict) -> str:
    """The pooled table: one row per town and the total."""
    def pct(v):
        return "-" if v is None else f"{100 * v:.1f}"

    lines = [f"# Pooled calibration evaluation ({pooled['setting']})", "",
             f"Precision lower bound: one-sided {100 * pooled['confidence']:.0f}% Clopper-Pearson.", "",
             "| town | mapped | unmapped | matched | right | precision | lower bound | unmapped unknown "
             "| R@1 after | R@25 before |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, c in [*pooled["towns"].items(), ("**pooled**", pooled["pooled"])]:
        r1 = c["right_after_1"] / c["mapped"] if c["mapped"] else None
        r25 = c["right_before_25"] / c["mapped"] if c["mapped"] else None
        lines.append(f"| {name} | {c['mapped']} | {c['unmapped']} | {c['matched']} | {c['matched_right']} | "
                     f"{pct(c['precision'])} | {pct(c['precision_lower_bound'])} | {pct(c['unknown_rate'])} | "
                     f"{pct(r1)} | {pct(r25)} |")
    return "\n".join(lines) + "\n"
