"""``rpr-index``: build, extend, shrink, inspect, verify and query a map index.

A thin layer over ``index.build``, ``index.store`` and ``index.verify``; heavy imports
happen inside each command so ``--help`` and ``--version`` answer at once.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from model.errors import EXIT_CHECK_FAILED, EXIT_HELP, EXIT_INTERRUPTED, EXIT_USAGE, exit_code

MAP_HELP = """\
MAP_DIR layouts:
  submaps     <run>/pointcloud_locations_20m.csv (timestamp,northing,easting[,heading])
              and <run>/pointcloud_20m/<timestamp>.bin (4096x3 float64, benchmark form);
              stored as x = easting, y = northing, yaw = heading
  poses.csv   a folder of scans with poses.csv: header, then one row per scan with
              file (or id: name, relative path or stem), x, y, z and either qw,qx,qy,qz
              or yaw (radians); optional timestamp (integer) and run. Scan format from the
              suffix (.bin = kitti, .npy, .pcd, .ply) unless --format names one.
  KITTI       a sequence folder (velodyne/*.bin, calib.txt, poses.txt or ../../poses/SS.txt)
              or a dataset root with sequences/SS/ (each sequence with poses is a run)
  bag         a ROS 1 .bag, a ROS 2 bag folder (sqlite3 or MCAP) or a bare .mcap file
              (rpr[bags]): PointCloud2 scans of --topic, poses from an Odometry or
              PoseStamped topic, from /tf, or computed with KISS-ICP (rpr[odometry])
              when the bag has none; a scan every --keyframe-m metres becomes an entry
  scans+traj  a folder of .pcd/.ply/.bin/.npy scans with a TUM (t x y z qx qy qz qw;
              scans named by their time) or KITTI (a 3x4 pose a line, in file order)
              trajectory: trajectory.txt, poses.txt, groundtruth.txt or --trajectory
Raw scans are preprocessed (ground removal, 4096 points, unit ball); benchmark-form
submaps pass through unchanged."""


def _parser() -> argparse.ArgumentParser:
    from model.io import SCAN_FORMATS

    p = argparse.ArgumentParser(prog="rpr-index", description="Build and use RPR-Net map indexes.",
                                epilog=MAP_HELP + "\n\n" + EXIT_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="store_true", help="print the package version and exit")
    p.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG level")
    sub = p.add_subparsers(dest="command")

    def encoding_args(sp):
        sp.add_argument("--weights", default=None, help="encoder checkpoint (.pt); default: packaged weights")
        sp.add_argument("--batch-size", type=int, default=16, help="clouds per encoder call (default 16)")
        sp.add_argument("--workers", type=int, default=2, help="reader/preprocess threads (default 2)")
        sp.add_argument("--encode-workers", type=int, default=None, metavar="N",
                        help="threads encoding chunks of each batch side by side, one torch thread "
                             "each (default: the usable cores, at most 8; 1: one call using torch's threads)")
        sp.add_argument("--format", choices=SCAN_FORMATS, default=None, help="scan format of a poses.csv folder")
        sp.add_argument("--no-resume", action="store_true", help="ignore partial results of an interrupted run")
        sp.add_argument("--no-progress", action="store_true", help="hide the progress bar")
        sp.add_argument("--topic", default=None, help="a bag's PointCloud2 topic (default: its only one)")
        sp.add_argument("--poses", default=None, metavar="TOPIC|tf|kiss-icp",
                        help="a bag's poses: an Odometry/PoseStamped topic, tf, or kiss-icp "
                             "(default: the pose topic, else /tf, else KISS-ICP)")
        sp.add_argument("--map-frame", default=None, help="with /tf: the fixed frame (default: the tree's root)")
        sp.add_argument("--sensor-frame", default=None,
                        help="the frame the scans are taken in (default: the clouds' header frame)")
        sp.add_argument("--keyframe-m", type=float, default=2.0,
                        help="a drive's scan becomes an entry every this many metres (default 2)")
        sp.add_argument("--trajectory", type=Path, default=None,
                        help="a scan folder's TUM or KITTI trajectory file (default: found by name)")

    b = sub.add_parser("build", help="encode a map into a new index", epilog=MAP_HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    b.add_argument("map_dir", type=Path, metavar="MAP_DIR")
    b.add_argument("--out", type=Path, required=True, metavar="INDEX_DIR", help="index directory (replaced atomically)")
    b.add_argument("--sensor", default=None, metavar="NAME[:handheld]",
                   help="the LiDAR the scans come from, for their preprocessing (hdl64e, vlp16, hdl32e, "
                        "os1-128, os0-64, livox; ':handheld' for any orientation); default: hdl64e on a "
                        "vehicle. Queries are prepared the same way (the manifest keeps it), and registered "
                        "with the sensor's registration range (livox 100 m, the others 60 m) and verify "
                        "the sensor's number of candidates (livox 25, the others 10)")
    b.add_argument("--verify-k", type=int, default=None, metavar="N",
                   help="candidates a query of this map verifies where it names no number, kept in the "
                        "manifest (1-50; default: the --sensor's, else 10)")
    b.add_argument("--kind", choices=("auto", "flat", "hnsw", "ivf", "ivfpq"), default="auto",
                   help="auto (default): flat (exact) up to 200k submaps, IVF up to 2M, IVF-PQ with exact "
                        "re-ranking from a memory-mapped float16 copy beyond")
    b.add_argument("--ray", default=None, metavar="auto|ADDRESS",
                   help="encode on a Ray cluster (rpr[ray]): auto (RAY_ADDRESS, a cluster started here "
                        "with `ray start`, else a local one) or the head's HOST:PORT / ray://HOST:PORT; "
                        "this process lists the map and writes the same index a local build would")
    b.add_argument("--ray-workers", type=int, default=None, metavar="N",
                   help="with --ray: encoder actors, one CPU each (default: the cluster's CPUs)")
    b.add_argument("--ray-retries", type=int, default=3, metavar="N",
                   help="with --ray: worker deaths tolerated before the build stops (default 3; "
                        "finished chunks are kept for a resume)")
    encoding_args(b)

    a = sub.add_parser("add", help="append the scans of another map folder")
    a.add_argument("index_dir", type=Path, metavar="INDEX_DIR")
    a.add_argument("more_dir", type=Path, metavar="MORE_DIR")
    encoding_args(a)

    r = sub.add_parser("remove", help="remove submaps by id")
    r.add_argument("index_dir", type=Path, metavar="INDEX_DIR")
    r.add_argument("ids", nargs="+", metavar="IDS", help="ids, comma lists or ranges: 3 7,8 10-20")

    i = sub.add_parser("info", help="count, kind, spec, weights digest, build date, bounding box")
    i.add_argument("index_dir", type=Path, metavar="INDEX_DIR")
    i.add_argument("--json", action="store_true")

    v = sub.add_parser("verify", help="checksums, ids in FAISS and SQLite, spec against the encoder")
    v.add_argument("index_dir", type=Path, metavar="INDEX_DIR")
    v.add_argument("--weights", default=None, help="encoder checkpoint to check against (default: packaged)")
    v.add_argument("--no-encoder", action="store_true", help="skip the check against the encoder")
    v.add_argument("--json", action="store_true")

    q = sub.add_parser("query", help="the top-k submaps of one scan, with scores and poses")
    q.add_argument("index_dir", type=Path, metavar="INDEX_DIR")
    q.add_argument("scan", type=Path, metavar="SCAN")
    q.add_argument("--format", choices=SCAN_FORMATS, default=None, help="scan format (default: from the suffix)")
    q.add_argument("-k", type=int, default=5, help="neighbours (default 5)")
    q.add_argument("--weights", default=None, help="encoder checkpoint (default: packaged weights)")
    q.add_argument("--no-verify", action="store_true",
                   help="descriptor ranking only (default: re-rank the top --verify-k by registration)")
    q.add_argument("--verify-k", type=int, default=None,
                   help="candidates to verify (default: the map's, 10 unless built for a sensor that needs more)")
    q.add_argument("--verify-more-k", type=int, default=None,
                   help="where the top --verify-k leave the scan unknown, also verify the search's candidates "
                        "up to this rank (0: never; default: the service's)")
    q.add_argument("--json", action="store_true")

    c = sub.add_parser("calibrate", help="fit the confidence of verified answers on the map's own revisits")
    c.add_argument("index_dir", type=Path, metavar="INDEX_DIR")
    c.add_argument("--target-precision", type=float, default=0.99,
                   help="precision of 'matched' answers the threshold is set for (default 0.99)")
    c.add_argument("--radius", type=float, default=5.0, help="a right answer is within this many metres (default 5)")
    c.add_argument("--queries", type=int, default=200, help="map entries used as queries (default 200)")
    c.add_argument("-k", type=int, default=25, help="candidates each trial verifies: the deepest answers go "
                   "(default 25, the service's verify_more_k)")
    c.add_argument("--method", choices=("logistic", "inliers"), default="logistic",
                   help="logistic: a model over registration features, with held-out-place trials (default); "
                        "inliers: the earlier logistic of the inlier count")
    c.add_argument("--label", choices=("pose", "place"), default="pose",
                   help="what makes a trial's answer right: pose, the query's registered pose within 1 m and "
                        "5 deg of the truth (default; maps without orientations fall back to place); place, the "
                        "answer's entry within --radius (--method inliers always judges by place)")
    c.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    c.add_argument("--json", action="store_true")

    rp = sub.add_parser("report", help="how well the map will localise, from its own revisits: recall@1, "
                                       "precision-recall, F1max, a recommended threshold (Markdown, JSON, plot)")
    rp.add_argument("index_dir", type=Path, metavar="INDEX_DIR")
    rp.add_argument("--out", type=Path, default=None, help="report folder (default: INDEX_DIR.report beside it)")
    rp.add_argument("--target-precision", type=float, default=0.99,
                    help="precision the recommended threshold is set for (default 0.99)")
    rp.add_argument("--radius", type=float, default=5.0, help="a right answer is within this many metres (default 5)")
    rp.add_argument("--queries", type=int, default=200, help="map entries tried as queries (default 200)")
    rp.add_argument("--gap", type=int, default=50,
                    help="with one run, entries this close along the drive are not a revisit (default 50)")
    rp.add_argument("-k", type=int, default=10, help="candidates verified per query (default 10)")
    rp.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    rp.add_argument("--json", action="store_true", help="print the JSON report instead of the Markdown")
    return p


def load_encoder(weights: str | None):
    """The encoder the commands use (tests replace this function)."""
    from model.errors import ConfigError

    try:
        from model.encoder import Encoder
    except ImportError as e:
        raise ConfigError(f"the encoder (model.encoder) is not available in this installation: {e}") from None
    return Encoder.from_pretrained(weights=weights)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.version:
        from index.manifest import package_version

        print(f"rpr-index {package_version()}")
        return 0
    if not args.command:
        _parser().print_help()
        return EXIT_USAGE
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("faiss.loader").setLevel(logging.WARNING)  # its CPU-feature probing is noise here
    from model.errors import RprError

    try:
        return _COMMANDS[args.command](args)
    except RprError as e:
        print(f"error [{e.code}]: {e}", file=sys.stderr)
        return exit_code(e)
    except KeyboardInterrupt:
        print("interrupted: the previous index is untouched; run the same command to resume", file=sys.stderr)
        return EXIT_INTERRUPTED


def _encoder_for_building(args):
    """The encoder, spreading each batch over ``--encode-workers`` one-thread workers."""
    from model.encoder import default_workers
    from model.errors import ConfigError

    workers = default_workers() if args.encode_workers is None else args.encode_workers
    if workers < 1:
        raise ConfigError(f"--encode-workers must be at least 1, found {workers}")
    encoder = load_encoder(args.weights)
    if hasattr(encoder, "workers"):
        encoder.workers = workers
    return encoder


def _build(args) -> int:
    from index.build import build_index
    from index.registration_settings import registration_config_for_sensor
    from index.verification_settings import verification_for
    from model.sensors import prepare_config

    config = prepare_config(args.sensor) if args.sensor else None  # ConfigError (exit 8) names the known ones
    registration = registration_config_for_sensor(args.sensor)  # the profile's registration range and feature radius
    verification = verification_for(args.sensor, args.verify_k)  # ConfigError: outside 1..50
    if args.ray is None and (args.ray_workers is not None or args.ray_retries != 3):
        from model.errors import ConfigError

        raise ConfigError("--ray-workers and --ray-retries need --ray auto|ADDRESS")
    options = dict(kind=args.kind, batch_size=args.batch_size, workers=args.workers,
                   progress=not args.no_progress, fmt=args.format, resume=not args.no_resume,
                   drive_options=_drive_options(args), prepare_config=config,
                   registration_config=registration, verification=verification)
    if args.ray is not None:  # only here is Ray imported (index.distributed)
        from index.distributed import EncoderFactory, build_index_on_ray, import_ray

        import_ray()  # the install hint before the encoder is loaded
        encoder = load_encoder(args.weights)
        factory = EncoderFactory.for_weights(args.weights, chunk=int(getattr(encoder, "chunk", 2)))
        s = build_index_on_ray(args.map_dir, args.out, encoder, address=args.ray, factory=factory,
                               ray_workers=args.ray_workers, retries=args.ray_retries, **options)
        print(f"encoded on Ray: {s['ray_workers']} workers did the work, {s['ray_worker_deaths']} died and "
              "were replaced")
    else:
        encoder = _encoder_for_building(args)
        s = build_index(args.map_dir, args.out, encoder, **options)
    _print_drive(s.get("drive"))
    print(f"index kind: {s['kind']} ({s['kind_reason']})")
    print(f"built {s['index_dir']}: {s['count']} submaps ({s['layout']} layout), id {s['index_id']}")
    print(f"encoded {s['encoded']} (resumed {s['resumed']}) at {s['submaps_per_s']} submaps/s, "
          f"encoder busy {s['encoder_busy']}, total {s['total_s']} s")
    _print_too_sparse(s)
    # the shipped default was fitted on simulated towns, not on this map's sensor and streets
    print(f"confidence: the shipped default (index/default_calibration.json, fitted on simulated towns); "
          f"`rpr-index calibrate {s['index_dir']}` fits it to this map")
    return 0


def _print_too_sparse(summary: dict) -> None:
    sparse = summary.get("too_sparse") or []
    if sparse:
        shown = ", ".join(sparse[:5]) + (f" and {len(sparse) - 5} more" if len(sparse) > 5 else "")
        print(f"left out {len(sparse)} scans with too few points after preprocessing: {shown}")


def _drive_options(args):
    from index.drives import DriveOptions

    return DriveOptions(topic=args.topic, poses=args.poses, map_frame=args.map_frame, sensor_frame=args.sensor_frame,
                        keyframe_m=args.keyframe_m, trajectory=args.trajectory, progress=not args.no_progress)


def _print_drive(drive: dict | None) -> None:
    """What was read from a recorded drive: scans, keyframes, poses, sensor, anything skipped."""
    if not drive:
        return
    sensor = drive.get("sensor") or {}
    print(f"drive {drive['path']} ({drive['format']}{', ' + drive['topic'] if drive.get('topic') else ''}): "
          f"{drive['scans']} scans, {drive['keyframes']} keyframes every {drive['keyframe_m']} m over "
          f"{drive['path_length_m']} m; poses from {drive['poses']['source']}")
    if drive.get("scans_per_s"):
        print(f"  read at {drive['scans_per_s']} scans/s (decoding alone {drive['decode_scans_per_s']} scans/s)")
    if sensor.get("beams") is not None:
        fov = sensor["vertical_fov_deg"]
        print(f"  sensor: {sensor['beams']} beams ({sensor['beams_from']}), vertical view {fov[0]} to {fov[1]} deg, "
              f"range {sensor['range_m']} m, {sensor['points_per_scan']} points a scan")
    if drive.get("scans_without_pose"):
        print(f"  skipped {drive['scans_without_pose']} scans without a pose")
    if drive.get("truncated") or drive.get("undecodable"):
        print(f"  warning: {drive['read']}")


def _add(args) -> int:
    from index.build import add_to_index

    encoder = _encoder_for_building(args)
    s = add_to_index(args.index_dir, args.more_dir, encoder, batch_size=args.batch_size, workers=args.workers,
                     progress=not args.no_progress, fmt=args.format, resume=not args.no_resume,
                     drive_options=_drive_options(args))
    _print_drive(s.get("drive"))
    print(f"added {s['added']} submaps (ids {s['ids'][0]}-{s['ids'][1]}), skipped {s['skipped']} already present; "
          f"{s['count']} in all, id {s['index_id']}" if s["added"] else
          f"nothing added ({s['skipped']} already present); {s['count']} in all")
    _print_too_sparse(s)
    _print_calibration_kept(s, args.index_dir)
    return 0


def _print_calibration_kept(summary: dict, index_dir) -> None:
    if summary["calibration_kept"]:
        print(f"kept the map's calibration, fit before this change; `rpr-index calibrate {index_dir}` refits it")


def parse_ids(tokens: list[str]) -> list[int]:
    """'3', '7,8' and '10-12' forms to a sorted list of ids."""
    from model.errors import ConfigError

    ids: set[int] = set()
    for token in tokens:
        for part in filter(None, token.split(",")):
            try:
                if "-" in part:
                    lo, hi = part.split("-", 1)
                    ids.update(range(int(lo), int(hi) + 1))
                else:
                    ids.add(int(part))
            except ValueError:
                raise ConfigError(f"ids must be integers, comma lists or ranges like 10-20, found {part!r}") from None
    return sorted(ids)


def _remove(args) -> int:
    from index.build import remove_from_index

    s = remove_from_index(args.index_dir, parse_ids(args.ids))
    print(f"removed {s['removed']} submaps; {s['count']} remain, id {s['index_id']}")
    _print_calibration_kept(s, args.index_dir)
    return 0


def _info(args) -> int:
    from index.calibration_state import describe as describe_calibration
    from index.store import MapIndex

    with MapIndex.open(args.index_dir, expected_spec=None, verify=False) as idx:
        info = idx.info()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    bbox = info["bbox"]
    rows = [
        ("index", info["index_dir"]), ("index id", info["index_id"]), ("count", info["count"]),
        ("kind", f"{info['kind']} {info['params'] or ''}".strip()),
        ("spec", ", ".join(f"{k}={v}" for k, v in info["spec"].items())),
        ("weights digest", info["weights_digest"]), ("built at", info["built_at"]),
        ("package", info["package_version"]),
        ("bbox min", bbox and " ".join(f"{v:.2f}" for v in bbox["min"])),
        ("bbox max", bbox and " ".join(f"{v:.2f}" for v in bbox["max"])),
        ("runs", ", ".join(f"{k} ({v})" for k, v in info["runs"].items())),
        ("registration", f"max_range {info['registration']['max_range']} m, voxel {info['registration']['voxel']} m"
                         + ("" if info["registration"]["recorded"] else " (not recorded: built before; defaults)")),
        ("verify_k", f"{info['verify_k']} candidates verified by default"),
        ("calibration", describe_calibration(info["calibration"], info["count"])),
    ]
    for key, value in rows:
        print(f"{key:<15} {value}")
    return 0


def _verify(args) -> int:
    from index.verify import verify_index

    encoder = None if args.no_encoder else load_encoder(args.weights)
    checks = verify_index(args.index_dir, encoder)
    ok = all(passed for _, passed, _ in checks)
    if args.json:
        print(json.dumps({"ok": ok, "checks": [{"check": n, "ok": p, "detail": d} for n, p, d in checks]}, indent=2))
    else:
        for name, passed, detail in checks:
            print(f"{'ok  ' if passed else 'FAIL'} {name:<10} {detail}")
        print("verified" if ok else "verification FAILED")
    return 0 if ok else EXIT_CHECK_FAILED


def _query(args) -> int:
    import numpy as np

    from index.store import MapIndex
    from index.verification import DEFAULT_VERIFY_MORE_K, more_depth
    from model.io import format_from_suffix, read_scan
    from model.preprocess import prepare

    encoder = load_encoder(args.weights)
    with MapIndex.open(args.index_dir, expected_spec=encoder.spec,
                       expected_weights_digest=encoder.weights_digest) as idx:
        verify_k = idx.verify_k if args.verify_k is None else args.verify_k
        more_k = more_depth(verify_k, args.verify_more_k, DEFAULT_VERIFY_MORE_K)
        points = read_scan(args.scan, args.format or format_from_suffix(args.scan))
        cloud = prepare(points, idx.prepare_config)
        descriptor = np.asarray(encoder.encode(cloud[None]), dtype=np.float32)
        scores, ids = idx.search(descriptor, max(args.k, 0 if args.no_verify else max(verify_k, more_k)))
        hits = [(float(s), r) for s, r in zip(scores[0], idx.metadata(ids[0]), strict=True) if r is not None]
        verdict = None
        if not args.no_verify and idx.has_clouds:
            from index.verification import verify

            verdict = verify(idx, points, [r.id for _, r in hits[:verify_k]],
                             calibration=idx.calibration, more_ids=[r.id for _, r in hits[verify_k:more_k]])
            score_of = {r.id: s for s, r in hits}
            rec_of = {r.id: r for _, r in hits}
            added = [v.id for v in verdict.candidates if v.id not in rec_of]  # found at the verified pose
            if added:
                score_of.update(idx.scores(descriptor[0], added))
                rec_of.update((r.id, r) for r in idx.metadata(added) if r is not None)
            verified = [(score_of[v.id], rec_of[v.id]) for v in verdict.candidates
                        if v.id in score_of and v.id in rec_of]
            hits = (verified + [h for h in hits if h[1].id not in {v.id for v in verdict.candidates}])[:args.k]
        else:
            hits = hits[:args.k]
    if args.json:
        out: dict = {"index_id": idx.index_id, "scan": str(args.scan),
               "results": [{"rank": n + 1, "score": s, **r.to_dict()} for n, (s, r) in enumerate(hits)]}
        if verdict is not None:
            best = verdict.best
            out.update(status=verdict.status, confidence=verdict.confidence, verify_ms=round(verdict.verify_ms, 1),
                       pose=None if best is None or best.pose is None else best.pose.tolist(),
                       fitness=None if best is None else best.fitness, inliers=None if best is None else best.inliers)
        print(json.dumps(out, indent=2))
        return 0
    print(f"{'rank':>4} {'id':>7} {'score':>7} {'run':<12} {'timestamp':>17} {'x':>10} {'y':>10} {'z':>8} {'yaw':>7}")
    for n, (s, r) in enumerate(hits):
        yaw = "" if r.yaw is None else f"{r.yaw:7.3f}"
        print(f"{n + 1:>4} {r.id:>7} {s:7.4f} {r.run:<12} {r.timestamp:>17} {r.x:10.2f} {r.y:10.2f} {r.z:8.2f} {yaw:>7}")
    if verdict is not None:
        best = verdict.best
        print(f"status {verdict.status}, confidence {verdict.confidence:.3f}, verified {len(verdict.candidates)} "
              f"candidates in {verdict.verify_ms:.0f} ms")
        if best is not None and best.pose is not None:
            x, y, z = best.pose[:3, 3]
            print(f"pose of the scan in the map: x {x:.2f} y {y:.2f} z {z:.2f} (entry {best.id}, "
                  f"{best.inliers} inliers, fitness {best.fitness:.2f})")
    elif not args.no_verify:
        print("(this index stores no registration clouds: descriptor ranking only; rebuild it to verify)")
    return 0


def _calibrate(args) -> int:
    from index.calibrate import calibrate

    summary = calibrate(args.index_dir, target_precision=args.target_precision, radius_m=args.radius,
                        k=args.k, max_queries=args.queries, progress=not args.no_progress, method=args.method,
                        label=args.label)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    cal = summary["calibration"]
    print(f"calibrated {args.index_dir} on {summary['queries']} of its own revisits "
          f"({summary['correct_at_1']} right at rank 1 after verification)")
    basis = (f">= {cal['inlier_threshold']:.0f} inliers" if cal.get("inlier_threshold") is not None
             else f"a logistic of {', '.join(cal.get('features', []))}")
    print(f"  threshold: confidence {cal['threshold']:.3f} ({basis}) for precision {cal['target_precision']}")
    if cal.get("min_inliers"):
        print(f"  matched needs at least {cal['min_inliers']} inliers")
    if summary.get("label_note"):
        print(f"  {summary['label_note']}")
    right = {"pose": "pose within 1 m and 5 deg", "place": f"entry within {cal.get('radius_m', args.radius):g} m"}
    print(f"  matched answers ({right.get(summary.get('label', 'place'))}): precision {summary['precision_matched']}, "
          f"recall {summary['recall_matched']}")
    if summary["unmapped_queries"]:
        print(f"  queries of places the map lacks: {summary['unmapped_queries']}, "
              f"answered unknown {summary['unmapped_unknown']}")
    return 0


def _report(args) -> int:
    from index.report import write_report

    if not 0 < args.target_precision <= 1:
        from model.errors import ConfigError

        raise ConfigError(f"--target-precision must be in (0, 1], found {args.target_precision}")
    report = write_report(args.index_dir, args.out, radius_m=args.radius, k=args.k, max_queries=args.queries,
                          gap=args.gap, target_precision=args.target_precision, progress=not args.no_progress)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(Path(report["markdown"]).read_text(), end="")
    print(f"\nwrote {report['markdown']}, {report['json']}" + (f", {report['plot']}" if report["plot"] else
                                                               f" ({report['plot_note']})"))
    return 0


_COMMANDS = {"build": _build, "add": _add, "remove": _remove, "info": _info, "verify": _verify, "query": _query,
             "calibrate": _calibrate, "report": _report}

if __name__ == "__main__":
    sys.exit(main())
