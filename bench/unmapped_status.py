"""How often an uncalibrated map's verified answer claims a place: the one it lacks, and the one it has.

A map that was never calibrated (``rpr-index calibrate``) orders its candidates by agreeing
support and judges the first: ``matched`` or ``ambiguous`` when its confidence clears the
threshold, ``unknown`` below. Two such judges are compared on the same queries:

- ``legacy``: 15 inliers of that candidate (``index.verification.LEGACY_DEFAULT_CALIBRATION``,
  the default before the shipped model);
- ``shipped``: the confidence model fitted on a training town's maps of four sensors
  (``index/default_calibration.json``, ``python -m training.default_calibration``).

On a revisit source, each scan with candidates but none within ``--unmapped-m`` metres is a
query of a place the map lacks, and each with a candidate within 5 m one of a place it has.
Each registers its descriptor top 10 (25 for a Livox, 25 more where the first leave it
unknown: the service's defaults) as the revisit protocol's re-ranking does. The table counts,
per judge, the unmapped queries it does not call ``unknown`` (wrong claims), and the mapped
queries it claims with the right place first (within 5 m) and with a wrong one.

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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a revisit source (rpr-data synth output, ...)")
    p.add_argument("--max-scans", type=int, default=None, help="thin each run and sensor to this many scans")
    p.add_argument("--rotation", action="append", help="none, yaw, so3 (repeatable; default none and so3)")
    p.add_argument("--unmapped-m", type=float, default=25.0, help="no candidate within this many metres")
    args = p.parse_args(argv)

    from index.verification import DEFAULT_CALIBRATION, LEGACY_DEFAULT_CALIBRATION
    from training.evaluate_cli import build_method

    judges = {"legacy": LEGACY_DEFAULT_CALIBRATION, "shipped": DEFAULT_CALIBRATION}
    scans = revisit.thin(revisit.load_scans(args.data), args.max_scans)
    data = revisit.revisit_data(Path(args.data).name, scans)
    truth = data.truths[5.0]
    pos = np.array([s.position for s in scans])
    method = build_method("rprnet", None)
    rows = []
    for text in args.rotation or ["none", "so3"]:
        setting = RotationSetting.parse(text)
        clouds, _ = revisit.prepare_all(scans, setting)
        desc, valid = revisit.embed_prepared(method, clouds)
        found, _ = revisit.search_candidates(method, desc, valid, data.candidates)
        unmapped = np.array([valid[i] and len(c) > 0 and np.linalg.norm(pos[c] - pos[i], axis=1).min() > args.unmapped_m
                             for i, c in enumerate(data.candidates)])
        mapped = truth.has_revisit & valid
        found = [f if unmapped[i] or mapped[i] else np.zeros(0, np.int64) for i, f in enumerate(found)]
        pools = [c[valid[c]] for c in data.candidates]
        for name, cal in judges.items():
            rr = rerank_by_registration(scans, setting, found, 10, pools=pools, more_k=25, per_sensor_k=True,
                                        calibration=cal)
            claimed = np.nan_to_num(rr.top1_confidence, nan=0.0) >= cal["threshold"]
            right = np.array([bool(len(rr.found_near[i])) and bool(np.isin(rr.found_near[i][0], truth.true[i]))
                              for i in range(len(scans))])
            rows.append((setting.label, name, int(unmapped.sum()), int((claimed & unmapped).sum()),
                         int(mapped.sum()), int((claimed & mapped & right).sum()), int((claimed & mapped & ~right).sum())))
            print(f"\r{setting.label} {name} done", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    print(f"# What an uncalibrated map claims: {data.name} (unmapped: no candidate within {args.unmapped_m:g} m; "
          "mapped: one within 5 m)\n")
    print("| rotation | judge | unmapped | claimed (wrong) | mapped | claimed, right first | claimed, wrong first |")
    print("|---|---|---|---|---|---|---|")
    for label, name, n_u, wrong, n_m, ok, bad in rows:
        print(f"| {label} | {name} | {n_u} | {wrong} ({100 * wrong / max(n_u, 1):.1f}%) | {n_m} | "
              f"{ok} ({100 * ok / max(n_m, 1):.1f}%) | {bad} ({100 * bad / max(n_m, 1):.1f}%) |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
