"""How often an uncalibrated map's verified answer claims a place the map does not have.

A map that was never calibrated (``rpr-index calibrate``) judges its answer's status on the
default bar: ``matched`` or ``ambiguous`` from 15 inliers of the candidate that comes first
(``index.verification.DEFAULT_CALIBRATION``), ``unknown`` below. On a revisit source, each scan
with candidates but none within ``--unmapped-m`` metres is a query of a place the map lacks;
this registers its descriptor top 10 (25 for a Livox, 25 more where the first leave it unknown:
the service's defaults) as the revisit protocol's re-ranking does and counts the queries whose
first candidate clears the bar, under each candidate order:

- ``own``: each candidate's support (inliers x fitness) alone, the order before agreement;
- ``agreeing``: support summed over the candidates that place the query alike
  (:func:`registration.agreeing_support`), what an uncalibrated map answers with.

    rpr-data synth --size small --seed 11 --sensor hdl64e,vlp16,os1-128,livox --scan-spacing 2 \\
        --out /tmp/revisit/small11
    .venv/bin/python bench/unmapped_status.py --data /tmp/revisit/small11 --max-scans 50
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.rotation import RotationSetting  # noqa: E402
from training import revisit  # noqa: E402
from training.revisit_rerank import rerank_by_registration  # noqa: E402


def bar_inliers() -> int:
    """The fewest inliers the uncalibrated default does not call ``unknown``."""
    from index.verification import DEFAULT_CALIBRATION, confidence_of

    return next(n for n in range(1, 1000)
                if confidence_of(n, 1.0, DEFAULT_CALIBRATION) >= DEFAULT_CALIBRATION["threshold"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a revisit source (rpr-data synth output, ...)")
    p.add_argument("--max-scans", type=int, default=None, help="thin each run and sensor to this many scans")
    p.add_argument("--rotation", action="append", help="none, yaw, so3 (repeatable; default none and so3)")
    p.add_argument("--unmapped-m", type=float, default=25.0, help="no candidate within this many metres")
    args = p.parse_args(argv)

    from training.evaluate_cli import build_method

    scans = revisit.thin(revisit.load_scans(args.data), args.max_scans)
    data = revisit.revisit_data(Path(args.data).name, scans)
    pos = np.array([s.position for s in scans])
    method = build_method("rprnet", None)
    bar = bar_inliers()
    rows = []
    for text in args.rotation or ["none", "so3"]:
        setting = RotationSetting.parse(text)
        clouds, _ = revisit.prepare_all(scans, setting)
        desc, valid = revisit.embed_prepared(method, clouds)
        found, _ = revisit.search_candidates(method, desc, valid, data.candidates)
        unmapped = np.array([valid[i] and len(c) > 0 and np.linalg.norm(pos[c] - pos[i], axis=1).min() > args.unmapped_m
                             for i, c in enumerate(data.candidates)])
        found = [f if unmapped[i] else np.zeros(0, np.int64) for i, f in enumerate(found)]
        pools = [c[valid[c]] for c in data.candidates]
        for name, agreeing in (("own", False), ("agreeing", True)):
            rr = rerank_by_registration(scans, setting, found, 10, pools=pools, more_k=25, per_sensor_k=True,
                                        agreeing=agreeing)
            claimed = rr.top1_inliers[unmapped] >= bar
            rows.append((setting.label, name, int(unmapped.sum()), int(claimed.sum())))
            print(f"\r{setting.label} {name} done", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    print(f"# Places the map lacks: {data.name} (no candidate within {args.unmapped_m:g} m), uncalibrated bar "
          f"{bar} inliers\n")
    print("| rotation | order | queries | not `unknown` | share |")
    print("|---|---|---|---|---|")
    for label, name, n, claimed in rows:
        print(f"| {label} | {name} | {n} | {claimed} | {100 * claimed / max(n, 1):.1f}% |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
