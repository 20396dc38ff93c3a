"""How much the voxel grid's frame turns between two scans of one place, per ``prepare`` rule.

``prepare`` lays its voxel grid in a frame of the cloud's own, so that a turned scan keeps its
voxels. Two scans of the same place taken a few metres apart should also get nearly the same
frame (in world axes), or their grids, and so their prepared clouds, differ more than the scene
does. For every pair of scans of one sensor within ``--radius`` metres, this turns each scan's
frame into world axes (its pose, and the rotation the setting gave it) and reports the angle
between the two frames:

- ``known``: gravity known, unrotated scans (z up, the principal horizontal direction);
- ``unknown, ground up``: gravity unknown, scans under a random SO(3) rotation, the grid about
  the removed ground plane's normal (``PrepareConfig.unknown_up="ground"``, the default);
- ``unknown, principal``: the same scans on the cloud's three principal axes (``"principal"``,
  the rule before, still used by manifests that predate the option).

    rpr-data synth --size small --seed 11 --sensor hdl64e,vlp16,os1-128,livox --scan-spacing 2 \\
        --out /tmp/revisit/small11
    .venv/bin/python bench/frame_stability.py --data /tmp/revisit/small11 --max-scans 50
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import model.preprocess as pp  # noqa: E402
from model.errors import RprError  # noqa: E402
from model.rotation import RotationSetting  # noqa: E402
from training import revisit  # noqa: E402

RULES = (("known", "none", None), ("unknown, ground up", "so3", "ground"), ("unknown, principal", "so3", "principal"))


def world_frames(scans, rotation: str, unknown_up: str | None) -> list[tuple]:
    """(scan, its grid frame in world axes) for every scan ``prepare`` accepts."""
    setting = RotationSetting.parse(rotation)
    seen: list[np.ndarray] = []
    real = pp.cloud_frame

    def spy(*args, **kwargs):
        seen.append(real(*args, **kwargs))
        return seen[-1]

    out = []
    pp.cloud_frame = spy
    try:
        for s in scans:
            config = revisit.prepare_config_for(setting, s.profile)
            if unknown_up is not None:
                config = dataclasses.replace(config, unknown_up=unknown_up)
            turn = revisit.rotation_of(setting, s.key, 0)
            try:
                pp.prepare(revisit.rotated_scan(s.read(), turn), config)
            except RprError:
                continue  # refused as too sparse: no frame
            out.append((s, s.pose[:3, :3] @ turn.T @ seen[-1]))
    finally:
        pp.cloud_frame = real
    return out


def pair_angles(frames: list[tuple], radius: float) -> np.ndarray:
    """Angles (deg) between the frames of every two scans of one sensor within ``radius`` m."""
    angles = []
    for i, (a, fa) in enumerate(frames):
        for b, fb in frames[i + 1:]:
            if a.profile == b.profile and np.linalg.norm(a.position - b.position) <= radius:
                cos = np.clip((np.trace(fa.T @ fb) - 1) / 2, -1, 1)
                angles.append(np.degrees(np.arccos(cos)))
    return np.array(angles)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a revisit dataset (rpr-data synth ... --scan-spacing)")
    p.add_argument("--max-scans", type=int, default=50, help="scans per run (thinned evenly)")
    p.add_argument("--radius", type=float, default=5.0, help="metres: pairs of scans this close")
    args = p.parse_args(argv)
    scans = revisit.thin(revisit.load_scans(args.data), args.max_scans)
    print(f"{len(scans)} scans of {args.data}; pairs of one sensor within {args.radius} m\n")
    print("| rule | pairs | median deg | p75 deg | share > 10 deg | share > 45 deg |")
    print("|---|---|---|---|---|---|")
    for name, rotation, up in RULES:
        a = pair_angles(world_frames(scans, rotation, up), args.radius)
        if not len(a):
            print(f"| {name} | 0 | - | - | - | - |")
            continue
        print(f"| {name} | {len(a)} | {np.median(a):.1f} | {np.percentile(a, 75):.1f} | "
              f"{(a > 10).mean():.2f} | {(a > 45).mean():.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
