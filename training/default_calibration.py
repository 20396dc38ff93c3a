"""Fit the confidence model an uncalibrated map answers with (``index/default_calibration.json``).

A map nobody ran ``rpr-index calibrate`` on used to judge its answer on the first candidate's
inlier count alone (15 or more: ``matched``), and on held-out towns that bar called 18-43% of
the places such a map lacks ``matched`` or ``ambiguous`` (``eval/unmapped-status/``). This fits
the calibrated model (:mod:`index.confidence`: inliers, inlier ratio, fitness, RMSE, runner-up,
pose agreement, offset) the way ``rpr-index calibrate`` does, but pooled over maps of every
sensor profile built from a simulated town of a *training* seed, so the held-out towns that
measure it (seeds 11 and 12) never see it:

1. per sensor profile: a map of every scan of that profile (``rpr-index build --sensor``'s
   preprocessing and registration settings);
2. :func:`index.calibrate.place_trials` on it: each sampled entry as a revisit (its own run
   left out) and as an unmapped place (everything within 25 m left out), its top
   ``CALIBRATION_K`` registered; once with the entry's stored cloud and once with its raw scan
   under a random 3D rotation, since registration finds fewer inliers under SO(3) (an
   axis-aligned voxel grid) and a model fitted upright only would call turned scans unknown;
3. one logistic model over the pooled trials (:func:`index.calibrate.fit_calibration`), a
   candidate right where the query's pose through it lies within 1 m and 5 deg of the truth
   (``--label pose``, see :func:`index.calibrate.labelled`), its threshold the lowest out-of-fold confidence whose
   answers were ``--target`` precise.

The file keeps ``"calibrated": false``: the map still orders its candidates by agreeing support
and refines that one (:func:`index.verification.verify`); only the status is judged by the
model. ``rpr-index calibrate`` replaces it by the map's own fit.

    rpr-data synth --size small --seed 21 --sensor hdl64e,vlp16,os1-128,livox --scan-spacing 2 \\
        --out /tmp/revisit/small21
    python -m training.default_calibration --data /tmp/revisit/small21 --out index/default_calibration.json
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

DEFAULT_SENSORS = ("hdl64e", "vlp16", "os1-128", "livox")
DEFAULT_ROTATIONS = ("none", "so3")  # registration's inliers fall under SO(3) (an axis-aligned voxel grid)
QUERY_ID_STRIDE = 1_000_000  # trials of different maps get distinct query ids (their folds stay apart)


def sensor_trials(scans, profile: str, work: Path, encoder, *, queries: int, seed: int, progress: bool,
                  rotations: tuple[str, ...] = DEFAULT_ROTATIONS) -> list[dict]:
    """:func:`index.calibrate.place_trials` on a map of ``scans`` (one profile), built in ``work``
    with ``encoder``,
    once per rotation of the queries: ``none`` registers each sampled entry's stored cloud, any
    other its raw scan turned by that rotation (seeded by the scan's key, as the revisit
    protocol turns it). Each trial says its ``rotation``."""
    from index.build import build_index
    from index.calibrate import CALIBRATION_K, place_trials
    from index.store import MapIndex
    from model.rotation import RotationSetting
    from registration import RegistrationInputError, prepare
    from training.revisit import prepare_config_for, rotated_scan, rotation_of
    from training.revisit_rerank import registration_config_for
    from training.verified_eval import write_map_folder

    where = work / f"index-{profile}"
    build_index(write_map_folder(scans, work / f"map-{profile}"), where, encoder, progress=progress, prepare_config=prepare_config_for(RotationSetting.parse("none"), profile),
                registration_config=registration_config_for(profile))
    by_path = {str(Path(s.path).resolve()): s for s in scans}
    out = []
    with MapIndex.open(where, expected_spec=None) as mi:
        cfg = mi.registration_config
        for text in rotations:
            setting = RotationSetting.parse(text)

            def turned(record, setting=setting):
                scan = by_path[record.source]
                turn = np.eye(4)
                turn[:3, :3] = rotation_of(setting, scan.key, seed)
                try:
                    return prepare(rotated_scan(scan.read(), turn[:3, :3]), cfg), turn
                except RegistrationInputError:
                    return None

            trials = place_trials(mi, k=CALIBRATION_K, max_queries=queries, seed=seed, progress=progress,
                                  desc=f"trials ({profile}, {setting.label})",
                                  query_cloud=None if setting.kind == "none" else turned)
            out += [{**t, "rotation": setting.label} for t in trials]
    return out


def summarise_answers(trials: list[dict], calibration: dict) -> dict:
    """Figures of ``calibration`` on ``trials`` it was fitted on (optimistic; the out-of-fold ones
    are ``fit_calibration``'s): revisits with a place in the map answered above the threshold and
    right, unmapped trials answered above it."""
    from index.calibrate import best_of
    from index.confidence import confidence

    rows = []
    for t in trials:
        c = confidence(t["features"], calibration)
        b = best_of(c, t["inliers"])
        rows.append((t["kind"], t["mapped"], bool(c[b] >= calibration["threshold"]), bool(t["right"][b])))
    revisit = [r for r in rows if r[0] == "revisit" and r[1]]
    held = [r for r in rows if r[0] == "held_out"]
    return {"revisits": len(revisit), "revisits_passed_right": sum(p and ok for _, _, p, ok in revisit),
            "unmapped": len(held), "unmapped_passed": sum(p for _, _, p, _ in held)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.default_calibration", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="a simulated town of a training seed (rpr-data synth)")
    p.add_argument("--out", type=Path, required=True, help="the calibration file to write")
    p.add_argument("--sensors", default=",".join(DEFAULT_SENSORS), help="profiles, comma-separated")
    p.add_argument("--queries", type=int, default=300,
                   help="map entries tried per profile, each as a revisit and as an unmapped place, per rotation "
                        "(default 300, what the shipped file was fitted with)")
    p.add_argument("--target", type=float, default=0.97, help="precision of the answers above the threshold")
    p.add_argument("--rotations", default=",".join(DEFAULT_ROTATIONS),
                   help="query rotations tried, comma-separated (none: the stored clouds; so3, yaw:DEG: the raw "
                        "scans turned; default none,so3)")
    p.add_argument("--label", choices=("pose", "place"), default="pose",
                   help="what makes a candidate right: 'pose', the query's registered pose within 1 m and 5 deg "
                        "of the truth (default); 'place', its entry within 5 m of the query (rpr-index calibrate's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--work", type=Path, default=None, help="where the maps are built (default: a temporary folder)")
    p.add_argument("--trials", type=Path, default=None,
                   help="keep the trials here (.npz) and reuse them where present: refitting skips the maps")
    p.add_argument("--progress", action="store_true", help="progress bars")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if not 0.5 <= args.target < 1.0:
        print(f"default_calibration: error: --target must be in [0.5, 1), got {args.target}", file=sys.stderr)
        return 2

    from datasets.layout import read_dataset_json
    from index.calibrate import fit_calibration, labelled
    from training import revisit

    t0 = time.perf_counter()
    profiles = [s for s in args.sensors.split(",") if s]
    if args.trials is not None and args.trials.is_file():
        trials = load_trials(args.trials)
    else:
        from model.encoder import Encoder, default_workers

        scans = revisit.load_scans(args.data)
        encoder = Encoder.from_pretrained(workers=default_workers())  # once for every profile's map
        trials = []
        with tempfile.TemporaryDirectory(dir=args.work) as tmp:
            for n, profile in enumerate(profiles):
                mine = [s for s in scans if s.profile == profile]
                if not mine:
                    print(f"default_calibration: error: {args.data} has no scans of {profile!r}", file=sys.stderr)
                    return 2
                for t in sensor_trials(mine, profile, Path(tmp), encoder, queries=args.queries, seed=args.seed,
                                       progress=args.progress, rotations=tuple(args.rotations.split(","))):
                    trials.append({**t, "query": n * QUERY_ID_STRIDE + int(t["query"]), "profile": profile})
        if args.trials is not None:
            save_trials(args.trials, trials)
    trials = labelled(trials, args.label)
    calibration, summary = fit_calibration(trials, args.target, seed=args.seed)
    meta = read_dataset_json(args.data) or {}
    calibration.update(
        calibrated=False, default=True,
        fitted_on={"data": args.data.name, "seed": (meta.get("config") or {}).get("seed", meta.get("seed")),
                   "profiles": profiles, "queries_per_profile": args.queries, "label": args.label,
                   "rotations": sorted({t.get("rotation", "none") for t in trials})},
        out_of_fold=summary,
        per_profile={pr: {rot: summarise_answers([t for t in trials if t["profile"] == pr and t["rotation"] == rot],
                                                 calibration) for rot in sorted({t["rotation"] for t in trials})}
                     for pr in profiles},
        command="python -m training.default_calibration " + " ".join(argv if argv is not None else sys.argv[1:]),
        seconds=round(time.perf_counter() - t0, 1))
    args.out.write_text(json.dumps(calibration, indent=1, sort_keys=True) + "\n")
    print(json.dumps({k: calibration[k] for k in ("threshold", "out_of_fold", "per_profile")}, indent=1))
    return 0


def save_trials(path: Path, trials: list[dict]) -> None:
    """The trials as one .npz (candidates stacked, with each trial's length)."""
    np.savez_compressed(
        path, features=np.vstack([t["features"] for t in trials]), right=np.concatenate([t["right"] for t in trials]),
        pose_right=np.concatenate([t["pose_right"] for t in trials]),
        inliers=np.concatenate([t["inliers"] for t in trials]), fitness=np.concatenate([t["fitness"] for t in trials]),
        lengths=np.array([len(t["right"]) for t in trials]), query=np.array([t["query"] for t in trials]),
        kind=np.array([t["kind"] for t in trials]), mapped=np.array([t["mapped"] for t in trials]),
        profile=np.array([t["profile"] for t in trials]), rotation=np.array([t.get("rotation", "none") for t in trials]))


def load_trials(path: Path) -> list[dict]:
    """What :func:`save_trials` wrote."""
    z = np.load(path)
    ends = np.cumsum(z["lengths"])
    out = []
    for n, stop in enumerate(ends):
        s = slice(int(stop - z["lengths"][n]), int(stop))
        out.append({"features": z["features"][s], "right": z["right"][s], "pose_right": z["pose_right"][s],
                    "inliers": z["inliers"][s],
                    "fitness": z["fitness"][s], "query": int(z["query"][n]), "kind": str(z["kind"][n]),
                    "mapped": bool(z["mapped"][n]), "profile": str(z["profile"][n]),
                    "rotation": str(z["rotation"][n]) if "rotation" in z else "none"})
    return out


if __name__ == "__main__":
    sys.exit(main())
