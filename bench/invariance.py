"""End-to-end rotation invariance of ``prepare`` + RPR-Net on the real KITTI scans, and its speed.

For every scan: turn the raw scan about the sensor (a random yaw, or a random SO(3) rotation,
seeded per scan), shuffle its points (a sensor facing elsewhere starts its sweep elsewhere),
``prepare`` it, encode it with the shipped weights. The figure is issue 11's ratio:

    median over scans of |d(turned) - d(unturned)|  /  median |d_i - d_j| over scans of different places

(different places: scans of different KITTI sequences; the 10 scans of a sequence are
consecutive frames of one place). Target: at most 0.02 for yaw (gravity known) and for SO(3)
(gravity unknown). The "f32" columns store the turned scan as float32 first, as a scan sent to
the service would be: a check that rounding, not only exact arithmetic, leaves the choice alone.

The rule before issue 11 (``sampler="random"``: horizontal crop, z-axis RANSAC, axis-aligned
voxels, a sorted seeded random choice) runs in the same process on the same rotations.

    .venv/bin/python bench/invariance.py                 # all 60 scans
    .venv/bin/python bench/invariance.py --scans 12      # the first 2 of each sequence
    .venv/bin/python bench/invariance.py --json bench/results/invariance.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
KITTI = ROOT.parent / "shared" / "data" / "kitti-mini" / "sequences"

RULES = {  # label -> PrepareConfig keyword arguments
    "before: random (legacy)": {"sampler": "random"},
    "after: hash, gravity known": {},
    "after: hash, gravity unknown": {"gravity": "unknown"},
}


def scans(limit: int | None) -> list[tuple[str, Path]]:
    """(sequence, file) of the KITTI-mini scans, the first ``limit / 6`` of each sequence."""
    seqs = sorted(p for p in KITTI.iterdir() if (p / "velodyne").is_dir())
    per = None if limit is None else max(1, limit // len(seqs))
    return [(s.name, f) for s in seqs for f in sorted((s / "velodyne").glob("*.bin"))[:per]]


def turned(points: np.ndarray, kind: str, i: int, float32: bool) -> np.ndarray:
    from model.rotation import random_so3, random_yaw

    rng = np.random.default_rng(1000 + i)
    rotation = random_yaw(rng) if kind == "yaw" else random_so3(rng)
    out = (points @ rotation.T)[rng.permutation(len(points))]
    return out.astype(np.float32) if float32 else out


def ratio_table(files, encoder) -> list[dict]:
    from model.errors import PointCountError
    from model.io import read_scan
    from model.preprocess import PrepareConfig, prepare

    raw = [read_scan(f, "kitti") for _, f in files]
    places = np.array([s for s, _ in files])
    different = places[:, None] != places[None, :]
    rows = []
    for label, kwargs in RULES.items():
        config = PrepareConfig(**kwargs)
        ref = encoder.encode([prepare(p, config) for p in raw])
        between = np.linalg.norm(ref[:, None] - ref[None], axis=-1)[np.triu(different, 1)]
        row = {"rule": label, "config": config.to_dict(), "between_median": float(np.median(between))}
        variants = [("yaw", False), ("so3", False)]
        if "after" in label:
            variants += [("yaw", True), ("so3", True)]
        for kind, f32 in variants:
            clouds, ok, failed = [], [], 0
            for i, p in enumerate(raw):
                try:
                    clouds.append(prepare(turned(p, kind, i, f32), config))
                    ok.append(i)
                except PointCountError:
                    failed += 1
            name = kind + ("_f32" if f32 else "")
            if ok:
                moved = np.linalg.norm(encoder.encode(clouds) - ref[ok], axis=1)
                row[name] = float(np.median(moved) / row["between_median"])
                row[name + "_max"] = float(moved.max() / row["between_median"])
            else:
                row[name] = row[name + "_max"] = None
            row[name + "_failed"] = failed
        rows.append(row)
        print(f"  {label}: done", file=sys.stderr)
    return rows


def timings(reps: int) -> dict:
    """Median ``prepare`` time of a 120,000-point scan per rule, and the stages of the new one."""
    import model.preprocess as pp
    from model.io import read_scan

    raw = read_scan(KITTI / "00" / "velodyne" / "000000.bin", "kitti")
    scan = raw[np.sort(np.random.default_rng(0).choice(len(raw), 120_000, replace=False))]
    out: dict = {"points": len(scan), "reps": reps, "rules_ms": {}, "stages_ms": {}}

    def median_ms(fn) -> float:
        fn()  # warm-up (numba compiles on first use when its cache is cold)
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        return float(np.median(ts) * 1000)

    for label, kwargs in RULES.items():
        config = pp.PrepareConfig(**kwargs)
        out["rules_ms"][label] = median_ms(lambda c=config: pp.prepare(scan, c))
    config = pp.PrepareConfig()
    pts = np.ascontiguousarray(scan, dtype=np.float64)
    crop = pp._crop_shell(pts, config.min_range, config.crop_radius)
    kept, cut = pp._ground_split(crop, config)
    weights = pp._frame_weights(kept, cut, True, config.min_range, config.crop_radius, pp._FADE)
    frame = pp.cloud_frame(kept, config.gravity, weights)
    voxels, ranks = pp.frame_voxels(kept, config.voxel_size, frame, config.seed)
    stages = {
        "checks (float64, finite, benchmark form)":
            lambda: (np.isfinite(pts).all(), pp.is_benchmark_form(pts, config.n_points)),
        "crop (3D range)": lambda: pp._crop_shell(pts, config.min_range, config.crop_radius),
        "ground: RANSAC sample": lambda: pp._ransac_sample(crop, config),
        "ground: fit (sample, RANSAC, IRLS)": lambda: pp._fit_plane(crop, config),
        "ground: fit + removal": lambda: pp.remove_ground(crop, config),
        "frame (weights, PCA, skew)": lambda: pp.cloud_frame(
            kept, config.gravity, pp._frame_weights(kept, cut, True, config.min_range, config.crop_radius, pp._FADE)),
        "voxels (hash grid in the frame)": lambda: pp.frame_voxels(kept, config.voxel_size, frame, config.seed),
        "choice + unit ball": lambda: pp.normalize(pp._select(voxels, ranks, config.n_points, config)),
    }
    for name, fn in stages.items():
        out["stages_ms"][name] = median_ms(fn)
    out["sizes"] = {"cropped": len(crop), "ground-free": len(kept), "voxels": len(voxels)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scans", type=int, default=None, help="a subset: this many scans, spread over the sequences")
    ap.add_argument("--reps", type=int, default=50, help="timed prepare runs per rule (default 50)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures to this file")
    args = ap.parse_args()
    if not KITTI.is_dir():
        sys.exit(f"KITTI-mini scans not found at {KITTI}")
    import torch

    from model.encoder import Encoder

    torch.set_num_threads(1)
    encoder = Encoder.from_pretrained(workers=2)
    files = scans(args.scans)
    print(f"{len(files)} KITTI scans of {len({s for s, _ in files})} sequences; encoder {encoder.source}",
          file=sys.stderr)
    rows = ratio_table(files, encoder)
    timing = timings(args.reps)

    def cell(row, key):
        v = row.get(key)
        if key not in row:
            return "-"
        text = "fails all" if v is None else f"{v:.4f} (max {row[key + '_max']:.3f})"
        return text + (f", {row[key + '_failed']} failed" if row[key + "_failed"] else "")

    print(f"\nratio = median |d(turned) - d(unturned)| / median |d_i - d_j| (different places); "
          f"{len(files)} scans; target <= 0.02\n")
    print("| rule | yaw | SO(3) | yaw, float32 scan | SO(3), float32 scan | prepare ms (120k pts, p50) |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['rule']} | {cell(row, 'yaw')} | {cell(row, 'so3')} | {cell(row, 'yaw_f32')} "
              f"| {cell(row, 'so3_f32')} | {timing['rules_ms'][row['rule']]:.1f} |")
    print("\nmedian distance between different places: "
          + ", ".join(f"{r['rule']} {r['between_median']:.4f}" for r in rows))
    print(f"\nwhere the default rule's time goes ({timing['points']} points -> {timing['sizes']['cropped']} cropped "
          f"-> {timing['sizes']['ground-free']} ground-free -> {timing['sizes']['voxels']} voxels; "
          f"median of {timing['reps']}):")
    for name, ms in timing["stages_ms"].items():
        print(f"  {name:42s} {ms:6.2f} ms")
    if args.json:
        args.json.write_text(json.dumps({"ratios": rows, "timing": timing}, indent=2))
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
