"""Issue 12's decision targets in one command: a held-out simulated town, raw scans, both calibrations.

    rpr-data synth --size small --seed 21 --kind classic --sensor hdl64e --scan-spacing 1.5 --runs 6 \
        --out data/calib-small21
    python -m training.calibration_eval --out eval/calibration-small21
    python -m training.calibration_eval --pool eval/calibration-small21 eval/calibration-small31 --out eval/pooled

What it does:

1. the town (made by the ``rpr-data synth`` above, or ``--data``): a seed the submap weights
   never saw, six runs, half of them driving their routes backwards;
2. the map: raw HDL-64E scans of the first half of the runs (``--map-runs``) without the ones
   inside the dataset's test regions, built by ``rpr-index build`` (every scan, 1.5 m apart);
3. the queries: the other runs' scans, up to ``--queries`` with a map scan within 5 m
   (*mapped*) and as many with none within 25 m (*unmapped*: the held-out regions and the
   streets no map run drove), each kind evenly spread along the runs;
4. ``rpr-index calibrate`` twice on the map's own revisits: ``--method inliers`` (the fit
   before issue 12's model) and ``--method logistic`` (the feature model, what the map keeps);
5. every query under every rotation (``none``, ``yaw:180``, ``so3``): descriptor top-25,
   registration of the top 10, and each calibration's status on the same registrations.

Writes ``OUT/calibration.json`` (figures, per-query records with each candidate's features)
and ``OUT/calibration.md``. About 20 minutes on a quiet 2-core machine (the map build and the
three rotations dominate); ``--queries 40 --settings none`` is a quick look.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

log = logging.getLogger(__name__)

DEFAULT_DATA = Path("data/calib-small21")
SYNTH_SEED, SYNTH_RUNS, SYNTH_SPACING_M = 21, 6, 1.5  # small town, classic kind, HDL-64E


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m training.calibration_eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, default=DEFAULT_DATA,
                   help=f"a simulated dataset of raw scans (made by rpr-data synth --seed {SYNTH_SEED}; the error "
                        f"names the command when it is missing; default {DEFAULT_DATA})")
    p.add_argument("--out", type=Path, required=True, help="folder for calibration.json and calibration.md")
    p.add_argument("--map-runs", default=None,
                   help="comma-separated runs the map holds (default: the first half of the runs)")
    p.add_argument("--queries", type=int, default=150, help="mapped queries, and as many unmapped (default 150)")
    p.add_argument("--settings", default="none,yaw:180,so3", help="query rotations (default none,yaw:180,so3)")
    p.add_argument("--calibration-queries", type=int, default=200,
                   help="map entries rpr-index calibrate tries, twice each (default 200)")
    p.add_argument("-k", type=int, default=10, help="candidates verified per query (default 10)")
    p.add_argument("--work", type=Path, default=None, help="where temporary files go (default: the system's)")
    p.add_argument("--index", type=Path, default=None,
                   help="build the map's index here and keep it; an index already there (of the same data and "
                        "map runs) is reused and recalibrated (default: built in a temporary folder)")
    p.add_argument("--more-k", type=int, default=0,
                   help="where the top k leave a query unknown, also verify the search's candidates up to this rank "
                        "(at most 25; default 0: off; the service's verify_more_k)")
    p.add_argument("--sensor", default="hdl64e",
                   help="the sensor profile whose scans make the map and the queries (default hdl64e)")
    p.add_argument("--uncalibrated", action="store_true",
                   help="do not run rpr-index calibrate: the map answers as one nobody calibrated does")
    p.add_argument("--judge", action="append", default=[], metavar="NAME=FILE",
                   help="also judge every query's registrations under the calibration in FILE (a manifest's "
                        "'calibration' or index/default_calibration.json); 'legacy' alone is the uncalibrated "
                        "default before the shipped model (15 inliers). Repeatable")
    p.add_argument("--fits", default="inliers,logistic:place,logistic",
                   help="rpr-index calibrate fits compared, METHOD[:LABEL] comma-separated; the last is the map's "
                        "(default inliers,logistic:place,logistic: the earlier two and today's, by pose)")
    p.add_argument("--progress", action="store_true", help="progress bars")
    p.add_argument("--pool", type=Path, nargs="+", default=None, metavar="FOLDER",
                   help="instead of running: pool the calibration.json of earlier runs' --out folders (towns of "
                        "other seeds) into one precision claim with its lower bound (training/calibration_pool.py)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the evaluation; returns the exit status."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.pool:
        return _pool(args.pool, args.out, args.settings.split(",")[0])
    if args.more_k and not args.k < args.more_k <= 25:
        print(f"calibration_eval: error: --more-k must be 0 or in {args.k + 1}-25, got {args.more_k}", file=sys.stderr)
        return 2
    from datasets.layout import read_dataset_json
    from model.encoder import Encoder, default_workers
    from model.errors import RprError, exit_code
    from training import revisit, verified_eval

    try:
        if not (args.data / "dataset.json").is_file():  # training sits below sim: say how to make it
            from datasets.errors import DatasetError

            raise DatasetError(
                f"{args.data}: no simulated dataset there; make it with `rpr-data synth --size small --seed "
                f"{SYNTH_SEED} --kind classic --sensor hdl64e --scan-spacing {SYNTH_SPACING_M} --runs {SYNTH_RUNS} "
                f"--out {args.data}`")
        judge = _judged(args.judge)
        scans = [s for s in revisit.load_scans(args.data) if s.profile == args.sensor]
        if not scans:
            from datasets.errors import DatasetError

            raise DatasetError(f"{args.data}: no scans of sensor profile {args.sensor!r}")
        runs = sorted({s.run for s in scans})
        map_runs = args.map_runs.split(",") if args.map_runs else runs[: max(1, len(runs) // 2)]
        t0 = time.perf_counter()
        res = verified_eval.evaluate_verified(
            scans, Encoder.from_pretrained(workers=default_workers()), settings=args.settings.split(","),
            regions=(read_dataset_json(args.data) or {}).get("test_regions", []), map_runs=map_runs, k=args.k, radius=5.0,
            balanced_queries=args.queries, calibration_queries=args.calibration_queries,
            calibration_methods=args.fits.split(","), work_dir=args.work, progress=args.progress,
            index_dir=args.index, more_k=args.more_k, calibrate_map=not args.uncalibrated, judge_under=judge)
    except RprError as exc:
        print(f"calibration_eval: error [{exc.code}]: {exc}", file=sys.stderr)
        return exit_code(exc)
    res.update(source=str(args.data), profile=args.sensor, seconds=round(time.perf_counter() - t0, 1),
               command=" ".join(["python -m training.calibration_eval", *(argv if argv is not None else sys.argv[1:])]))
    out = {"datasets": {f"{args.data.name} (map {','.join(map_runs)})": res}}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "calibration.json").write_text(json.dumps(out, indent=1, sort_keys=True, default=float) + "\n")
    text = verified_eval.markdown(out)
    (args.out / "calibration.md").write_text(text)
    print(text)
    return 0


def _judged(specs: list[str]) -> dict[str, dict]:
    """``--judge`` values as named calibrations (ConfigError where a file is missing or not one)."""
    from index.verification import LEGACY_DEFAULT_CALIBRATION
    from model.errors import ConfigError

    out: dict[str, dict] = {}
    for spec in specs:
        if spec == "legacy":
            out["legacy"] = dict(LEGACY_DEFAULT_CALIBRATION)
            continue
        name, sep, file = spec.partition("=")
        if not sep or not name or not file:
            raise ConfigError(f"--judge takes NAME=FILE or 'legacy', got {spec!r}")
        try:
            cal = json.loads(Path(file).read_text())
        except (OSError, ValueError) as e:
            raise ConfigError(f"--judge {name}: cannot read a calibration from {file}: {e}") from None
        cal = cal.get("calibration", cal) if isinstance(cal, dict) else cal
        if not isinstance(cal, dict) or "threshold" not in cal:
            raise ConfigError(f"--judge {name}: {file} holds no calibration (no 'threshold')")
        out[name] = cal
    return out


def _pool(folders: list[Path], out: Path, setting: str) -> int:
    from training import calibration_pool

    try:
        pooled = calibration_pool.pool(folders, setting)
    except (FileNotFoundError, ValueError, KeyError) as exc:
        print(f"calibration_eval: error: {exc}", file=sys.stderr)
        return 4
    out.mkdir(parents=True, exist_ok=True)
    (out / "pooled.json").write_text(json.dumps(pooled, indent=1, sort_keys=True) + "\n")
    text = calibration_pool.markdown(pooled)
    (out / "pooled.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
