"""``rpr-eval``: the benchmark protocol for RPR-Net and its peers, under rotation.

    rpr-eval --data DIR --out DIR [--model rprnet,pointnetvlad,scancontext]
             [--weights W] [--baseline-weights W] [--rotation none,yaw:180,so3|sweep]
             [--kitti ROOT] [--seed S] [--tag T]

Results accumulate in ``OUT/results.json`` (one model per call is fine); ``results.md`` and
``recall.png`` are rewritten from all of them each time. On the real benchmark's folder (one
holding ``oxford/``) each test set gets its own report in ``OUT/<set>/`` (``test_oxford``,
``test_business``, ...).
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
        from training.baselines.scan_context import ScanContext

        sc = ScanContext()
        return Method(key, sc.embed, sc.retrieve, info={"config": sc.config.to_dict()})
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

    def weights_for(m: str) -> str | None:
        if m == "pointnetvlad":
            from training.baselines import DEFAULT_BASELINE_WEIGHTS

            given = args.baseline_weights or (args.weights if "rprnet" not in models else None)
            # the packaged baseline (trained on the simulated town) unless told otherwise
            return given or (str(DEFAULT_BASELINE_WEIGHTS) if DEFAULT_BASELINE_WEIGHTS.is_file() else None)
        return args.weights if m == "rprnet" else None

    methods = [build_method(m, weights_for(m), args.tag) for m in models]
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
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    from model.errors import RprError

    try:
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
