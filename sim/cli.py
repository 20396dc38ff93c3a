"""``rpr-data``: simulate a dataset, convert a KITTI sequence, compute the benchmark's sets.

A thin layer over :func:`sim.synth.synthesize`, :func:`datasets.kitti.convert_sequence`
and :func:`datasets.sets.write_sets`; heavy imports happen inside the commands.
"""

from __future__ import annotations

import argparse
import logging
import sys

from model import __version__
from model.errors import EXIT_HELP, exit_code


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rpr-data",
        description="Make and read place-recognition datasets in the PointNetVLAD layout "
                    "(<dataset>/<run>/pointcloud_20m/<timestamp>.bin + pointcloud_locations_20m.csv).",
        epilog=EXIT_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser(
        "synth", help="simulate LiDAR runs through a seeded town",
        description="Simulate runs of a car with a Velodyne HDL-64E-like LiDAR (or other sensor "
                    "profiles, on a vehicle or handheld) through a seeded procedural town and write benchmark submaps (4096 x 3 float64, ground removed, "
                    "zero mean, inside [-1, 1], heading-aligned), their locations and headings, "
                    "a few raw KITTI scans per run with scan_poses.csv, and dataset.json with the "
                    "test regions. Same seed, same bytes.")
    s.add_argument("--out", required=True, help="dataset folder to create (written aside, then renamed)")
    s.add_argument("--size", choices=("small", "town"), default="small",
                   help="small: 255 m square, 3 runs, ~40 submaps each, seconds; "
                        "town: 1 km^2, 5 runs, >2000 submaps, minutes (default: small)")
    s.add_argument("--runs", type=int, default=None, help="number of runs (default: the size's)")
    s.add_argument("--seed", type=int, default=0, help="seed of the town, routes and noise (default 0)")
    s.add_argument("--kind", default="classic",
                   choices=("classic", "downtown", "suburb", "campus", "industrial"),
                   help="what fills the blocks: classic (the default, the town the shipped weights know), or "
                        "downtown, suburb, campus, industrial (facade detail, vegetation clusters, walls, "
                        "plazas, parking, hills)")
    s.add_argument("--sensor", default=None, metavar="NAME[,NAME...]",
                   help="raw-scan sensors: hdl64e (default), vlp16, hdl32e, os1-128, os0-64, livox; "
                        "NAME:handheld for a sensor carried at walking height at any orientation. The "
                        "first goes in <run>/velodyne with scan_poses.csv, others in velodyne_NAME/")
    s.add_argument("--scan-spacing", type=float, default=None, metavar="M",
                   help="a raw scan every M metres along every run (e.g. 1.5; default: a few per run). "
                        "Disk: about 1.6 MB a 64-beam scan")
    s.add_argument("--attitude", choices=("level", "terrain"), default=None,
                   help="vehicle attitude: level (yaw only) or terrain (pitch and roll with the ground); "
                        "default terrain, except level for the classic town's default few scans")
    s.add_argument("--retrace", type=int, default=None, metavar="RUN",
                   help="make the last run drive run RUN's route (0 = run00) the other way round, keeping to "
                        "the inner lane, so its scans pass 3.6 m from RUN's (6.4 m where RUN took the outer "
                        "lane): opposite-direction revisits all along. RUN must be earlier than the last run; "
                        "the other runs are the same bytes as without it (default: every run its own route)")
    s.add_argument("--plot", default=None, metavar="PNG", help="also write a map of the town and runs")
    s.add_argument("--force", action="store_true", help="replace an existing --out folder")

    k = sub.add_parser(
        "kitti", help="convert a KITTI odometry sequence into the submap layout",
        description="Read sequences/SS (velodyne/*.bin, calib.txt, times.txt) and its poses "
                    "(SS/poses.txt or ../../poses/SS.txt), and write a one-run dataset: submaps of "
                    "the scans within 10 m around centres 10 m apart (in the centre scan's frame), "
                    "and the raw scans with their poses (z-up frame of the first scan).")
    k.add_argument("seq_dir", help="the sequences/SS folder")
    k.add_argument("--out", required=True, help="dataset folder to create")
    k.add_argument("--poses", default=None, help="poses file (default: found beside the sequence)")
    k.add_argument("--spacing", type=float, default=10.0, help="metres between submap centres")
    k.add_argument("--force", action="store_true", help="replace an existing --out folder")

    t = sub.add_parser(
        "sets", help="write the training tuples and test sets of a dataset",
        description="Compute the PointNetVLAD benchmark's sets as JSON. For the real benchmark folder "
                    "(holding oxford/ and optionally inhouse_datasets/): test_oxford, test_business, "
                    "test_residential, test_university (exact run indices and test regions, true "
                    "matches within 25 m), training_baseline and training_refined (positives within "
                    "10 m / 12.5 m, negatives beyond 50 m, outside the test regions). For a dataset "
                    "made here: test and training, with the test regions from its dataset.json.")
    t.add_argument("dataset", help="a benchmark root or a dataset made by `rpr-data synth|kitti`")
    t.add_argument("--out", default=None, help="folder for the JSON files (default DATASET/sets)")
    return p


def _print_table(rows: list[tuple[str, object]]) -> None:
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        print(f"  {key:<{width}}  {value}")


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``rpr-data``; returns the exit status (2 for bad data or config)."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    from model.errors import RprError

    try:
        if args.command == "synth":
            from sim.synth import synthesize

            sensors = None
            if args.sensor is not None:
                sensors = tuple(n for n in args.sensor.split(",") if n.strip())
            s = synthesize(args.out, size=args.size, runs=args.runs, seed=args.seed, plot=args.plot,
                           overwrite=args.force, progress=True, kind=args.kind, sensors=sensors,
                           scan_spacing=args.scan_spacing, attitude=args.attitude, retrace=args.retrace)
            print(f"rpr-data synth: wrote {s['dataset']} in {s['seconds']} s")
            rows = [(f"{run}", f"{v['submaps']} submaps, {v['raw_scans']} raw scans, {v['length_m']} m")
                    for run, v in s["per_run"].items()]
            rows += [("runs", s["runs"]), ("submaps", s["submaps"]), ("raw scans", s["raw_scans"]),
                     ("revisits (<= 25 m, other run)", f"{s['revisits']} ({s['revisit_fraction']:.0%})"),
                     ("relative headings (deg)", s["relative_heading_deg"]),
                     ("test regions", len(s["test_regions"]))]
            if s.get("retrace"):
                rows.append(("retrace", f"{s['retrace']['run']} drives {s['retrace']['of']}'s route the other way"))
            if s.get("plot"):
                rows.append(("plot", s["plot"]))
            _print_table(rows)
        elif args.command == "kitti":
            from datasets.kitti import convert_sequence

            s = convert_sequence(args.seq_dir, args.out, poses=args.poses, spacing=args.spacing,
                                 overwrite=args.force, progress=True)
            print(f"rpr-data kitti: wrote {s['dataset']}")
            _print_table([("run", s["run"]), ("scans", s["scans"]), ("submaps", s["submaps"]),
                          ("trajectory (m)", s["length_m"])])
        else:
            from datasets.sets import write_sets

            s = write_sets(args.dataset, args.out)
            print(f"rpr-data sets: {args.dataset}")
            _print_table([(name, {k: v for k, v in d.items() if k != "file"}) for name, d in s.items()])
            print(f"  written to {next(iter(s.values()))['file'].rsplit('/', 1)[0]}")
    except RprError as exc:
        print(f"rpr-data {args.command}: error [{exc.code}]: {exc}", file=sys.stderr)
        return exit_code(exc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
