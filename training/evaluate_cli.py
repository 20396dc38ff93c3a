"""``rpr-eval``: the benchmark protocol for RPR-Net and its peers, under rotation.

    rpr-eval --data DIR --out DIR [--model rprnet,pointnetvlad,scancontext]
             [--weights W] [--baseline-weights W] [--rotation none,yaw:180,so3|sweep]
             [--kitti ROOT] [--seed S] [--tag T]
    rpr-eval --protocol revisit --data DIR [--kitti ROOT] --out DIR [--gap S] [--radius 5,10]
             [--revisit-modes within,across] [--max-scans N] [--rerank K]
             [--verify [--verify-k 10] ...]

Results accumulate in ``OUT/results.json`` (one model per call is fine); ``results.md`` and
``recall.png`` are rewritten from all of them each time. On the real benchmark's folder (one
holding ``oxford/``) each test set gets its own report in ``OUT/<set>/`` (``test_oxford``,
``test_business``, ...).

``--protocol revisit`` (training/revisit.py) takes raw scans with poses (a dataset folder of
runs with velodyne/ and scan_poses.csv, a KITTI sequence or root, keyframe folders with
scans/ and poses.txt): query i searches the scans of its run at least --gap seconds older
and the other runs in the same frame; a hit lies within --radius metres. It writes
``OUT/revisit.json``, ``revisit.md`` and ``revisit-pr-<source>.png`` (R@1/5/25, F1max and its
precision-recall curve, opposite-direction revisits, per sensor profile). ``--rerank K`` adds
rows ``<model>+reg``: each query's top K re-ordered by registration onto the query, as the
service's ``verify=true`` does, with the share of queries whose answered pose is right
(training/revisit_rerank.py). ``--verify`` adds
the verified evaluation (training/verified_eval.py): a map built by rpr-index from part of
the scans (held-out regions and other runs, or the first --map-fraction of a sequence),
the top --verify-k of each query re-ranked by registration; ``OUT/verified.json``,
``verified.md``, ``verified-pr.png`` (R@1 before/after, pose error, matched precision and
recall, unknown rate on unmapped queries, verification time).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from model.errors import EXIT_HELP, exit_code

MODELS = ("rprnet", "pointnetvlad", "scancontext")


def _split(values: list[str]) -> list[str]:
    return [v.strip() for text in values for v in text.split(",") if v.strip()]


def expand_rotations(values: list[str]) -> list[str]:
    """``sweep`` becomes none and yaw:30 .. yaw:180 (yaw:0 is no rotation); others stay."""
    from model.rotation import SWEEP_DEGREES

    out: list[str] = []
    for v in _split(values):
        items = ["none"] + [f"yaw:{d}" for d in SWEEP_DEGREES if d] if v == "sweep" else [v]
        out += [i for i in items if i not in out]
    return out


def build_method(name: str, weights: str | None, tag: str | None = None):
    """The evaluator's :class:`~training.evaluate.Method` for one model name."""
    from model.errors import ConfigError
    from training.evaluate import Method

    key = f"{name}-{tag}" if tag else name
    if name == "rprnet":
        from model.encoder import Encoder, default_workers

        # "seeded" names the untrained network, the reference a trained one must beat; the
        # evaluation's batches are spread over one-thread workers (same descriptors, faster)
        workers = default_workers()
        enc = (Encoder.from_config(seed=0, workers=workers) if weights == "seeded"
               else Encoder.from_pretrained(weights=weights, workers=workers))
        return Method(key, enc.encode, info={"weights": getattr(enc, "source", weights),
                                             "weights_digest": enc.weights_digest})
    if name == "pointnetvlad":
        from training.baselines.pointnetvlad import (
            PointNetVLADEmbedder,
            load_pointnetvlad,
            weights_digest,
        )

        model = load_pointnetvlad(weights)
        return Method(key, PointNetVLADEmbedder(model),
                      info={"weights": weights, "weights_digest": weights_digest(model),
                            "config": model.config.to_dict()})
    if name == "scancontext":
        from training.baselines.scan_context import ScanContext, column_shift_distances

        sc = ScanContext()
        return Method(key, sc.embed, sc.retrieve, info={"config": sc.config.to_dict()},
                      distance=lambda cands, q: column_shift_distances(q, cands)[0])
    raise ConfigError(f"--model must be one of {', '.join(MODELS)}, found {name!r}")


def run(args: argparse.Namespace) -> dict:
    """Evaluate as the parsed arguments say and write the report; returns the merged results."""
    from model.errors import ConfigError
    from model.rotation import RotationSetting
    from training.evaluate import (
        evaluate_settings,
        kitti_mini_check,
        load_eval_runs,
        load_kitti_mini,
        write_report,
    )

    models = _split(args.model)
    for m in models:
        if m not in MODELS:
            raise ConfigError(f"--model must be one of {', '.join(MODELS)}, found {m!r}")
    rotations = expand_rotations(args.rotation)
    for r in rotations + _split(args.kitti_rotation):
        RotationSetting.parse(r)  # refuse a bad setting before any work starts
    if args.data is None and args.kitti is None:
        raise ConfigError("expected --data DIR or --kitti ROOT (or both), found neither")

    methods = [build_method(m, _weights_for(args, m, models), args.tag) for m in models]
    methods += [build_method("rprnet", w, Path(w).stem) for w in args.extra_weights]
    results: dict = {"seed": args.seed, "protocol": {"top_k": 25, "match_radius_m": 25.0}}
    if args.data is not None:
        test_sets = load_eval_runs(args.data)
        for set_name, runs in test_sets.items():
            if set_name == "test":  # one of our datasets: the report goes into --out itself
                continue
            sub = {**results, "dataset": f"{args.data} ({set_name})",
                   "models": evaluate_settings(methods, runs, rotations, seed=args.seed)}
            write_report(sub, args.out / set_name)
        if "test" in test_sets:
            results["dataset"] = str(args.data)
            results["models"] = evaluate_settings(methods, test_sets["test"], rotations,
                                                  seed=args.seed)
    if args.kitti is not None:
        clouds = load_kitti_mini(args.kitti)
        results["kitti_mini"] = {
            m.name: {
                RotationSetting.parse(r).label: kitti_mini_check(m.embed, clouds, m.retrieve,
                                                                 rotation=r, seed=args.seed)
                for r in _split(args.kitti_rotation)
            }
            for m in methods
        }
    return write_report(results, args.out)




def run_revisit(args: argparse.Namespace) -> dict:
    """The revisit protocol (and with ``--verify`` the verified evaluation) on every source."""
    import json

    from datasets.layout import read_dataset_json
    from model.errors import ConfigError
    from model.rotation import RotationSetting
    from training import revisit, verified_eval

    models = _split(args.model)
    for m in models:
        if m not in MODELS:
            raise ConfigError(f"--model must be one of {', '.join(MODELS)}, found {m!r}")
    rotations = expand_rotations(args.rotation)
    for r in rotations:
        RotationSetting.parse(r)
    try:
        radii = [float(r) for r in _split(args.radius)]
    except ValueError:
        raise ConfigError(f"--radius takes metres, comma-separated; found {args.radius}") from None
    modes = _split(args.revisit_modes)
    if not radii or any(r <= 0 for r in radii) or args.gap < 0:
        raise ConfigError(f"expected positive --radius and --gap >= 0, found {radii} and {args.gap}")
    if args.rerank < 0:
        raise ConfigError(f"--rerank takes the number of candidates to re-order (0: off), found {args.rerank}")
    if args.rerank_per_sensor and not args.rerank:
        raise ConfigError("--rerank-per-sensor needs --rerank K (the depth of queries of no known sensor)")
    if args.rerank_more and (not args.rerank or args.rerank_more <= args.rerank):
        raise ConfigError(f"--rerank-more takes 0 or a rank above --rerank ({args.rerank}), found {args.rerank_more}")
    if any(m not in revisit.MODES for m in modes) or not modes:
        raise ConfigError(f"--revisit-modes takes {', '.join(revisit.MODES)}, found {args.revisit_modes}")
    sensors = revisit.parse_sensor_labels(args.sensor)
    sources = [p for p in (args.data, args.kitti) if p is not None]
    if not sources:
        raise ConfigError("expected --data DIR or --kitti ROOT (scans with poses), found neither")
    progress = args.verbose or sys.stderr.isatty()
    methods = [build_method(m, _weights_for(args, m, models), args.tag) for m in models]
    methods += [build_method("rprnet", w, Path(w).stem) for w in args.extra_weights]
    families = models + ["rprnet"] * len(args.extra_weights)
    out: dict = {"protocol": {"name": "revisit", "gap_s": args.gap, "radii_m": radii, "modes": modes,
                              "rotations": rotations, "seed": args.seed, "max_scans_per_run": args.max_scans,
                              "rerank_k": args.rerank, "rerank_more_k": args.rerank_more,
                              "rerank_per_sensor": args.rerank_per_sensor},
                 "models": {m.name: m.info for m in methods}, "datasets": {}}
    verified: dict = {"datasets": {}}
    args.out.mkdir(parents=True, exist_ok=True)
    for source in sources:
        name = source.resolve().name
        every = revisit.relabel(revisit.load_scans(source), sensors)
        scans = revisit.thin(every, args.max_scans)
        data = revisit.revisit_data(name, scans, args.gap, modes, radii, cross_sensor=args.cross_sensor)

        def keep(partial: dict, name: str = name, data=data, where: str = str(source)) -> None:
            # after each rotation setting: a long run that is stopped leaves what it measured
            out["datasets"][name] = {"source": where, "summary": revisit.summary(data), **partial}
            _write_revisit(out, args.out, radii)

        result = revisit.evaluate_revisits(methods, data, rotations, seed=args.seed, progress=progress,
                                           on_setting=keep, rerank=args.rerank, rerank_more=args.rerank_more,
                                           rerank_per_sensor=args.rerank_per_sensor,
                                           rerank_methods=[m.name for m, family in zip(methods, families, strict=True)
                                                           if args.rerank_baselines or family == "rprnet"])
        keep(result)
        if args.verify:
            from model.encoder import Encoder, default_workers

            weights = _weights_for(args, "rprnet", models)
            enc = (Encoder.from_config(seed=0, workers=default_workers()) if weights == "seeded"
                   else Encoder.from_pretrained(weights=weights, workers=default_workers()))
            meta = read_dataset_json(source) or {}
            map_runs = _split(args.map_runs) if args.map_runs else None
            # one map per frame (places of different sequences never mix), of one sensor: the
            # one named, else each frame's first
            every_profile = args.verify_profile == "all"
            if args.verify_profile and not every_profile and args.verify_profile not in data.profiles:
                raise ConfigError(f"--verify-profile {args.verify_profile!r} is not among "
                                  f"{', '.join(data.profiles)} (or 'all')")
            frames = sorted({s.frame for s in every})
            for frame, profile in _verify_groups(every, frames, args.verify_profile):
                # the map keeps every scan (--max-scans thins the revisit protocol only); the
                # queries are thinned by --verify-queries
                group = [s for s in every if s.frame == frame and s.profile == profile]
                label = name if len(frames) == 1 else f"{name}/{group[0].run if len({s.run for s in group}) == 1 else frame}"
                if every_profile:
                    label = f"{label}/{profile}"
                verified["datasets"][label] = verified_eval.evaluate_verified(
                    group, enc, settings=rotations, regions=meta.get("test_regions") or [], map_runs=map_runs,
                    map_fraction=args.map_fraction, k=args.verify_k, radius=radii[0],
                    max_queries=args.verify_queries, calibrate_map=not args.no_calibrate,
                    unmapped_radius=args.unmapped_radius,
                    calibration_queries=args.calibration_queries, seed=args.seed, progress=progress)
                verified["datasets"][label].update(source=str(source), profile=profile)
            verified["weights"] = getattr(enc, "source", weights)
    if args.verify:
        (args.out / "verified.json").write_text(json.dumps(verified, indent=1, sort_keys=True) + "\n")
        (args.out / "verified.md").write_text(verified_eval.markdown(verified))
        verified_eval.plot_pr(verified, args.out / "verified-pr.png")
        out["verified"] = verified
    return out


def _verify_groups(scans: list, frames: list, wanted: str | None) -> list[tuple]:
    """(frame, profile) pairs the verified evaluation maps: per frame, the profile named, every
    profile (``"all"``: one map per sensor, never mixed), or the frame's first profile."""
    groups = []
    for frame in frames:
        profiles = sorted({s.profile for s in scans if s.frame == frame})
        chosen = profiles if wanted == "all" else [wanted or profiles[0]]
        groups += [(frame, p) for p in chosen if p in profiles]
    return groups


def _write_revisit(out: dict, folder: Path, radii: list[float]) -> None:
    import json

    from training import revisit

    (folder / "revisit.json").write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")
    (folder / "revisit.md").write_text(revisit.markdown(out))
    for name, ds in out["datasets"].items():
        revisit.plot_pr(ds, folder / f"revisit-pr-{name}.png", radius=f"{radii[0]:g}")


def _weights_for(args: argparse.Namespace, m: str, models: list[str]) -> str | None:
    if m == "pointnetvlad":
        from training.baselines import DEFAULT_BASELINE_WEIGHTS

        given = args.baseline_weights or (args.weights if "rprnet" not in models else None)
        # the packaged baseline (trained on the simulated town) unless told otherwise
        return given or (str(DEFAULT_BASELINE_WEIGHTS) if DEFAULT_BASELINE_WEIGHTS.is_file() else None)
    return args.weights if m == "rprnet" else None


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rpr-eval", description=__doc__.split("\n")[0], epilog=EXIT_HELP,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="store_true", help="print the version and exit")
    p.add_argument("--data", type=Path, help="PointNetVLAD-layout dataset folder")
    p.add_argument("--out", type=Path, default=Path("eval-results"), help="report folder")
    p.add_argument("--model", action="append", default=None,
                   help="rprnet, pointnetvlad, scancontext; repeat or comma-separate "
                        "(default rprnet)")
    p.add_argument("--weights", default=None,
                   help="RPR-Net checkpoint, or 'seeded' for the untrained network (default: packaged weights, else seeded init); "
                        "PointNetVLAD's when it is the only learned model")
    p.add_argument("--extra-weights", action="append", default=[], metavar="CHECKPOINT",
                   help="also evaluate RPR-Net with these weights in the same run, as rprnet-<file stem> "
                        "(repeatable, either protocol), e.g. new weights beside the packaged ones")
    p.add_argument("--baseline-weights", default=None, help="PointNetVLAD checkpoint (default: the packaged one trained on the simulated town)")
    p.add_argument("--rotation", action="append", default=None,
                   help="none, yaw:DEG, so3 or sweep; repeat or comma-separate "
                        "(default none,yaw:180,so3)")
    p.add_argument("--kitti", type=Path, default=None,
                   help="kitti-mini folder: also run the real-data check")
    p.add_argument("--kitti-rotation", action="append", default=None,
                   help="rotations of the KITTI queries (default none,so3)")
    p.add_argument("--seed", type=int, default=0, help="global seed of the per-file rotations")
    p.add_argument("--tag", default=None, help="suffix of the model names in the report")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress")
    r = p.add_argument_group("revisit protocol (--protocol revisit): raw scans with poses")
    p.add_argument("--protocol", choices=("pointnetvlad", "revisit"), default="pointnetvlad",
                   help="pointnetvlad: submaps of runs against each other (default); revisit: each raw "
                        "scan searched among earlier scans and other runs (--data/--kitti are scan sources)")
    r.add_argument("--gap", type=float, default=30.0,
                   help="seconds a same-run candidate must precede its query (default 30)")
    r.add_argument("--radius", action="append", default=None,
                   help="metres within which a candidate is a true match (default 5,10; the first is "
                        "the one plotted and used by --verify)")
    r.add_argument("--revisit-modes", action="append", default=None,
                   help="within (same run, --gap earlier), across (other runs of the same frame), or both "
                        "(default within,across)")
    r.add_argument("--max-scans", type=int, default=None,
                   help="at most this many scans per run, evenly spread in time (default all)")
    r.add_argument("--rerank", type=int, default=0, metavar="K",
                   help="also rows '<model>+reg': each query's top K re-ordered by registration onto the "
                        "query, as the service's verify=true does (default 0: off; 10 is the service's k)")
    r.add_argument("--rerank-more", type=int, default=0, metavar="K2",
                   help="with --rerank K, where a query's top K leave it unknown (under the uncalibrated "
                        "default, index/default_calibration.json), also register its candidates up to rank K2, as the service's "
                        "verify_more_k (default 0: off)")
    r.add_argument("--rerank-per-sensor", action="store_true",
                   help="with --rerank K, a query of a known sensor profile registers that profile's number of "
                        "candidates instead of K (livox 25, the others 10), as a map built with "
                        "rpr-index build --sensor verifies its queries")
    r.add_argument("--rerank-baselines", action="store_true",
                   help="with --rerank, re-rank Scan Context's and PointNetVLAD's answers too (default RPR-Net only)")
    r.add_argument("--verify", action="store_true",
                   help="also the verified evaluation: build a map with rpr-index, re-rank each query's "
                        "top-k by registration, report R@1 before/after, pose error, matched/unknown, time")
    r.add_argument("--verify-k", type=int, default=10, help="candidates verified per query (default 10)")
    r.add_argument("--verify-queries", type=int, default=80,
                   help="queries verified per map and rotation (default 80, evenly spread)")
    r.add_argument("--map-fraction", type=float, default=0.5,
                   help="a run alone in its frame: this first share of it is the map (default 0.5)")
    r.add_argument("--map-runs", default=None,
                   help="runs sharing a frame: these make the map (default the first run), minus the "
                        "dataset's held-out test regions; the other runs are the queries")
    r.add_argument("--unmapped-radius", type=float, default=25.0,
                   help="--verify: a query with no map scan this close (metres) is from an unmapped place "
                        "(default 25; between the first --radius and this it counts in neither)")
    r.add_argument("--cross-sensor", action="store_true",
                   help="let a query match scans of other sensor profiles (default: its own profile only)")
    r.add_argument("--sensor", action="append", default=[], metavar="LABEL=SENSOR",
                   help="prepare and register the scans whose profile label is LABEL (a run's name, or "
                        "dataset.json's sensor) as those of SENSOR, a profile rpr-index build --sensor knows "
                        "(livox, vlp16, os0-64:handheld...), as a map of them would be built; repeatable")
    r.add_argument("--verify-profile", default=None,
                   help="the sensor profile whose scans make the verified map and queries (default the first; "
                        "'all': one map and query set per profile)")
    r.add_argument("--calibration-queries", type=int, default=60,
                   help="map entries rpr-index calibrate uses as queries (default 60)")
    r.add_argument("--no-calibrate", action="store_true",
                   help="keep the uncalibrated confidence instead of rpr-index calibrate on the map")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    if args.version:
        from model import __version__

        print(f"rpr-eval {__version__}")
        return 0
    args.model = args.model or ["rprnet"]
    args.rotation = args.rotation or ["none,yaw:180,so3"]
    args.kitti_rotation = args.kitti_rotation or ["none,so3"]
    args.radius = args.radius or ["5,10"]
    args.revisit_modes = args.revisit_modes or ["within,across"]
    if args.verify and args.protocol != "revisit":
        print("rpr-eval: error: --verify needs --protocol revisit", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    from model.errors import RprError

    try:
        if args.protocol == "revisit":
            run_revisit(args)
            for name in ("revisit.md", "verified.md"):
                if (args.out / name).is_file() and (name == "revisit.md" or args.verify):
                    print((args.out / name).read_text())
            print(f"wrote {args.out}/revisit.json, revisit.md, revisit-pr-*.png"
                  + (", verified.json, verified.md, verified-pr.png" if args.verify else ""))
            return 0
        results = run(args)
    except RprError as exc:
        print(f"rpr-eval: error [{exc.code}]: {exc}", file=sys.stderr)
        return exit_code(exc)
    for md in [args.out / "results.md", *sorted(args.out.glob("*/results.md"))]:
        if md.is_file() and (md.parent != args.out or results.get("models")
                             or results.get("kitti_mini")):
            print(md.read_text())
            print(f"wrote {md.parent}/results.json, results.md, recall.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
