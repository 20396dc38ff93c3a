"""``rpr-train``: train RPR-Net from a YAML config (single process, or under torchrun)."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys

from model import __version__
from model.errors import EXIT_HELP, exit_code

EPILOG = """examples:
  rpr-train --config training/configs/cpu-town.yaml
  rpr-train --config training/configs/cpu-town.yaml --resume            # continue after Ctrl-C
  rpr-train --config training/configs/cpu-town.yaml --set optim.epochs=2 --set data.dir=data/town
  torchrun --nproc_per_node 2 -m training.train_cli --config training/configs/oxford-baseline.yaml
  rpr-train --export runs/cpu-town/best.pt model/weights/rprnet.pt   # ship weights only
  rpr-train scanset data/t21 data/t22 --out data/scans --variants 2   # cache scans for data.kind: scans
"""


def _scanset_main(argv: list[str]) -> int:
    """``rpr-train scanset SOURCE... --out DIR``: prepare raw scans once for training on scans."""
    ap = argparse.ArgumentParser(
        prog="rpr-train scanset",
        description="Prepare the raw scans of some sources (simulated datasets with scan_poses.csv, KITTI "
                    "sequences, keyframe folders) a few times each (as taken, and turned by random 3D rotations "
                    "with gravity unknown), with their seeds and neighbourhoods, into a scan set that "
                    "`data.kind: scans` trains from. Each source is its own frame.")
    ap.add_argument("sources", nargs="+", help="source folders")
    ap.add_argument("--out", required=True, help="scan set folder to write (atomically)")
    ap.add_argument("--variants", type=int, default=2, help="variants per scan: 1 as taken + rotated ones (default 2)")
    ap.add_argument("--max-per-run", type=int, default=None, help="at most this many scans per run and sensor")
    ap.add_argument("--seed", type=int, default=0, help="seed of the rotations (default 0)")
    ap.add_argument("--workers", type=int, default=1, help="processes (default 1)")
    ap.add_argument("--force", action="store_true", help="replace an existing --out folder")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    from model.errors import RprError
    from training.scanset import build_scanset

    try:
        summary = build_scanset(args.sources, args.out, variants=args.variants, seed=args.seed,
                                max_per_run=args.max_per_run, overwrite=args.force,
                                progress=not args.no_progress, workers=args.workers)
    except RprError as exc:
        print(f"rpr-train scanset: error [{exc.code}]: {exc}", file=sys.stderr)
        return exit_code(exc)
    print(json.dumps(summary))
    return 0





def _interrupt(signum, frame):
    raise KeyboardInterrupt


def _parse_value(text: str):
    import yaml

    return yaml.safe_load(text)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "scanset":
        return _scanset_main(argv[1:])
    ap = argparse.ArgumentParser(prog="rpr-train", description=__doc__, epilog=EPILOG + "\n" + EXIT_HELP,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", help="YAML training config (see training/configs/)")
    ap.add_argument("--resume", action="store_true", help="continue from OUT_DIR/last.pt")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override one config key, e.g. optim.epochs=2 (repeatable)")
    ap.add_argument("--max-steps", type=int, default=0, help="stop after this many steps (smoke tests)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--export", nargs=2, metavar=("CHECKPOINT", "TARGET"),
                    help="write a checkpoint's weights and config only (no optimizer state) and exit")
    ap.add_argument("--version", action="version", version=f"rpr-train {__version__}")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from model.errors import RprError

    try:
        if args.export:
            from training.train import export_weights

            digest = export_weights(*args.export)
            print(f"wrote {args.export[1]} (weights digest {digest[:16]})")
            return 0
        if not args.config:
            ap.error("--config is required (or --export)")
        from training.train import load_config, train

        overrides = {}
        for item in args.set:
            if "=" not in item:
                ap.error(f"--set expects KEY=VALUE, found {item!r}")
            key, value = item.split("=", 1)
            overrides[key] = _parse_value(value)
        cfg = load_config(args.config, overrides)
        # a scheduler's SIGTERM saves a checkpoint the same way Ctrl-C does
        signal.signal(signal.SIGTERM, _interrupt)
        summary = train(cfg, resume=args.resume, progress=not args.no_progress, max_steps=args.max_steps)
    except RprError as exc:
        print(f"rpr-train: error [{exc.code}]: {exc}", file=sys.stderr)
        return exit_code(exc)
    last = summary["epochs"][-1] if summary["epochs"] else {}
    print(json.dumps({"out_dir": summary["out_dir"], "state": summary["state"], "last_epoch": last}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
