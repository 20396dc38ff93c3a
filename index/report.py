"""``rpr-index report``: how well a map will localise, judged on its own revisits.

Every sampled entry is a query against the rest of the map (its own run left out, or with one
run its neighbours along the drive: :func:`index.calibrate.revisit_trials`, the same trials
``rpr-index calibrate`` fits on). A query whose place the map holds elsewhere (an entry
within ``radius_m``) is a revisit; recall@1 is the share of revisits whose best answer is
within ``radius_m``, by descriptor alone and after verification. The precision-recall curve
sweeps a threshold over the answer's score (descriptor similarity; verified inlier count):
answers at or above it are accepted, precision is the share of accepted answers that are
right, recall the share of revisits answered right and accepted. F1max is that curve's best
F1, and the recommended threshold is the lowest that keeps ``target_precision``, given as the
calibrated confidence the service compares with. Written as Markdown, JSON and (with
matplotlib) a PNG with the map, its revisits and the curves.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np

from index.calibrate import revisit_trials
from index.store import MapIndex
from index.verification import confidence_of, fit_logistic, threshold_for_precision

log = logging.getLogger(__name__)

MIN_REVISITS = 5  # fewer than this: no recall or curve worth printing


def precision_recall(scores, correct, revisits: int) -> dict:
    """The precision-recall curve of top-1 answers thresholded on ``scores``, its F1max and where.

    Args:
        scores: each query's answer score (higher: more confident).
        correct: whether each answer is right.
        revisits: the queries that have a right answer to find (recall's denominator).
    """
    s = np.asarray(scores, np.float64)
    c = np.asarray(correct, bool)
    order = np.argsort(-s, kind="stable")
    s, c = s[order], c[order]
    # one point per distinct score: accept everything at or above it
    last = np.r_[s[1:] != s[:-1], True] if len(s) else np.zeros(0, bool)
    tp = np.cumsum(c)[last]
    accepted = np.arange(1, len(s) + 1)[last]
    precision = tp / accepted if len(s) else np.zeros(0)
    recall = tp / max(revisits, 1) if len(s) else np.zeros(0)
    f1 = np.where(precision + recall > 0, 2 * precision * recall / np.maximum(precision + recall, 1e-12), 0.0)
    best = int(np.argmax(f1)) if len(f1) else None
    return {"thresholds": s[last].round(6).tolist(), "precision": precision.round(4).tolist(),
            "recall": recall.round(4).tolist(),
            "f1max": round(float(f1[best]), 4) if best is not None else None,
            "threshold_at_f1max": float(s[last][best]) if best is not None else None}


def _path_length(records) -> float:
    total = 0.0
    runs: dict[str, list] = {}
    for r in sorted(records, key=lambda r: (r.run, r.timestamp, r.id)):
        runs.setdefault(r.run, []).append((r.x, r.y, r.z))
    for pts in runs.values():
        p = np.asarray(pts)
        total += float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0
    return total


def evaluate(index_dir: str | Path, *, radius_m: float = 5.0, k: int = 10, max_queries: int = 200, gap: int = 50,
             target_precision: float = 0.99, seed: int = 0, progress: bool = True) -> tuple[dict, dict]:
    """The report's figures (a JSON-able dict) and what the plot needs (positions, trials)."""
    with MapIndex.open(index_dir, expected_spec=None, mmap=False) as mi:
        records = mi.records()
        manifest = mi.manifest
        trials = revisit_trials(mi, radius_m=radius_m, k=k, max_queries=max_queries, gap=gap, seed=seed,
                                progress=progress, desc="self-evaluating")
    mapped = np.asarray(trials["mapped"], bool)
    correct = np.asarray(trials["correct"], bool)
    top1 = np.asarray(trials["top1_correct"], bool)
    revisits = int(mapped.sum())
    report: dict = {
        "index": str(index_dir), "index_id": manifest.get("index_id"), "entries": len(records),
        "runs": sorted({r.run for r in records}), "path_length_m": round(_path_length(records), 1),
        "bbox": manifest.get("bbox"), "drives": manifest.get("drives"),
        "settings": {"radius_m": radius_m, "k": k, "max_queries": max_queries, "gap": gap,
                     "target_precision": target_precision, "seed": seed},
        "queries": len(mapped), "revisits": revisits,
    }
    if revisits < MIN_REVISITS:
        report.update(recall_at_1=None, pr=None, recommended=None,
                      note=f"only {revisits} of {len(mapped)} queries revisit a place the map holds elsewhere "
                           f"(within {radius_m} m, outside the query's own stretch of drive); need "
                           f"{MIN_REVISITS}: drive a loop or add a second run to self-evaluate")
        return report, {"records": records, "trials": trials}
    report["recall_at_1"] = {"descriptor": round(100 * float(top1[mapped].mean()), 1),
                             "verified": round(100 * float(correct[mapped].mean()), 1)}
    report["pr"] = {"descriptor": precision_recall(trials["top1_score"], top1, revisits),
                    "verified": precision_recall(trials["inliers"], correct, revisits)}
    inliers = np.asarray(trials["inliers"], float)
    recommended = {"target_precision": target_precision, "feature": "inliers"}
    if correct.any() and not correct.all():
        a, b = fit_logistic(inliers, correct)
        found = threshold_for_precision(inliers, correct, target_precision)
        reachable = found is not None
        cut = found if found is not None else float(inliers.max()) + 1
        passed = inliers >= cut
        recommended.update({
            "inlier_threshold": cut, "reachable": reachable,
            "confidence_threshold": round(confidence_of(int(math.ceil(cut)), 0.0, {"a": a, "b": b}), 4),
            "logistic": {"a": a, "b": b},
            "precision": round(float(correct[passed].mean()), 4) if passed.any() else None,
            "recall": round(float((passed & correct).sum() / revisits), 4),
        })
    else:
        recommended["note"] = "every answer was right (or every one wrong): no threshold separates them"
    recommended["calibrated_in_manifest"] = manifest.get("calibration")
    report["recommended"] = recommended
    return report, {"records": records, "trials": trials}


def markdown(report: dict) -> str:
    """The report as Markdown."""
    lines = [f"# How well `{report['index']}` will localise", "",
             f"{report['entries']} entries in {len(report['runs'])} run(s), {report['path_length_m']} m of drive; "
             f"{report['queries']} of them tried as queries against the rest, {report['revisits']} of those "
             f"revisit a place the map holds (within {report['settings']['radius_m']} m).", ""]
    for drive in report.get("drives") or []:
        sensor = drive.get("sensor") or {}
        line = (f"- drive `{drive.get('path')}` ({drive.get('format')}): {drive.get('scans')} scans, "
                f"{drive.get('keyframes')} keyframes every {drive.get('keyframe_m')} m, poses from "
                f"{drive.get('poses', {}).get('source')}")
        if sensor.get("beams") is not None:
            line += (f"; sensor {sensor['beams']} beams, {sensor['vertical_fov_deg'][0]} to "
                     f"{sensor['vertical_fov_deg'][1]} deg, range {sensor['range_m']} m")
        lines.append(line)
    if report.get("drives"):
        lines.append("")
    if report.get("recall_at_1") is None:
        lines += [f"**No self-evaluation:** {report['note']}", ""]
        return "\n".join(lines + _plot_lines(report)) + "\n"
    r1, pr, rec = report["recall_at_1"], report["pr"], report["recommended"]
    lines += ["| answer | recall@1 | F1max | threshold at F1max |", "|---|---|---|---|",
              f"| descriptor only | {r1['descriptor']} | {pr['descriptor']['f1max']} | "
              f"score {pr['descriptor']['threshold_at_f1max']:.4f} |",
              f"| verified (re-ranked by registration) | {r1['verified']} | {pr['verified']['f1max']} | "
              f"{pr['verified']['threshold_at_f1max']:.0f} inliers |", ""]
    if "confidence_threshold" in rec:
        text = (f"**Recommended threshold** for precision {rec['target_precision']}: confidence "
                f"{rec['confidence_threshold']} (>= {rec['inlier_threshold']:.0f} inliers)")
        if rec["reachable"]:
            text += (f"; on these revisits the answers it accepts are {rec['precision']} precise and find "
                     f"{rec['recall']} of the places")
        else:
            text += ("; no threshold reached that precision on these revisits, so this one accepts only answers "
                     "stronger than any seen here")
        lines.append(text + ". `rpr-index calibrate` fits the same threshold and stores it in the map.")
    else:
        lines.append(f"No recommended threshold: {rec['note']}.")
    return "\n".join(lines + _plot_lines(report)) + "\n"


def _plot_lines(report: dict) -> list[str]:
    if report.get("plot"):
        return ["", f"![map, revisits and precision-recall]({Path(report['plot']).name})"]
    if report.get("plot_note"):
        return ["", f"({report['plot_note']})"]
    return []


def plot(report: dict, data: dict, path: Path) -> bool:
    """The map with its revisits marked, and the precision-recall curves; False without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    records = data["records"]
    trials = data["trials"]
    by_id = {r.id: r for r in records}
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 6))
    for run in report["runs"]:
        pts = np.array([(r.x, r.y) for r in sorted(records, key=lambda r: (r.timestamp, r.id)) if r.run == run])
        ax.plot(pts[:, 0], pts[:, 1], "-", lw=0.8, color="0.6")
        ax.scatter(pts[:, 0], pts[:, 1], s=4, label=f"{run} ({len(pts)} entries)")
    drawn = set()
    for q, a, ok, m in zip(trials["query"], trials["answer"], trials["correct"], trials["mapped"], strict=True):
        if not m:
            continue
        qa, an = by_id[q], by_id[a]
        label = "revisit answered right" if ok else "revisit answered wrong"
        colour = "tab:green" if ok else "tab:red"
        ax.plot([qa.x, an.x], [qa.y, an.y], "-", color=colour, lw=1.0, alpha=0.8,
                label=None if label in drawn else label)
        ax.scatter([qa.x], [qa.y], s=16, color=colour, zorder=3)
        drawn.add(label)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("the map and its revisits (query to its verified answer)")
    ax.legend(fontsize=8, loc="best")
    if report.get("pr"):
        for name, curve in report["pr"].items():
            bx.plot(curve["recall"], curve["precision"], ".-", label=f"{name} (F1max {curve['f1max']})")
        bx.set_xlim(0, 1.02)
        bx.set_ylim(0, 1.02)
        bx.legend()
    else:
        bx.text(0.5, 0.5, "no revisits to evaluate", ha="center", va="center")
    bx.set_xlabel("recall")
    bx.set_ylabel("precision")
    bx.set_title("precision-recall of top-1 answers")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def write_report(index_dir: str | Path, out_dir: str | Path | None = None, **kwargs) -> dict:
    """Evaluate ``index_dir`` and write ``report.md``, ``report.json`` and ``report.png`` to ``out_dir``
    (default: ``<index_dir>.report`` beside the index). Returns the report with the file paths."""
    index_dir = Path(index_dir)
    out = Path(out_dir) if out_dir is not None else index_dir.parent / f"{index_dir.name}.report"
    report, data = evaluate(index_dir, **kwargs)
    out.mkdir(parents=True, exist_ok=True)
    png = out / "report.png"
    if plot(report, data, png):
        report["plot"] = str(png)
    else:
        report["plot"] = None
        report["plot_note"] = "no plot: matplotlib is not installed (pip install 'rpr[train]' or matplotlib)"
    report["markdown"] = str(out / "report.md")
    report["json"] = str(out / "report.json")
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "report.md").write_text(markdown(report))
    return report
