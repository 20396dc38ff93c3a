"""What an uncalibrated map answers, through the service's own verification, under several status judges.

For each town and sensor profile: ``python -m training.calibration_eval --uncalibrated`` (a map
of the first run's scans of that profile, built as ``rpr-index build --sensor`` builds it; 50
queries with a map scan within 5 m and 50 with none within 25 m from the other runs; none and
SO(3); the profile's verification depth), the same registrations judged under each ``--judge``.
Then one table of totals over the profiles: mapped queries answered ``matched`` with the right
place first (within 5 m) or a wrong one, and given a pose (``matched`` or ``ambiguous``) within
1 m and 5 deg of the truth or not; unmapped queries not answered ``unknown``, and those given a
wrong pose. Per-profile tables are in ``OUT/<town>-<profile>/calibration.md``.

    .venv/bin/python bench/uncalibrated_status.py --data /tmp/revisit/small11 --data /tmp/revisit/small12 \\
        --judge legacy --judge shipped=index/default_calibration.json --out eval/uncalibrated-status
    .venv/bin/python bench/uncalibrated_status.py --out eval/uncalibrated-status --summarise   # table only

The towns: ``rpr-data synth --size small --seed N --sensor hdl64e,vlp16,os1-128,livox
--scan-spacing 2 --out /tmp/revisit/smallN``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

PROFILES = ("hdl64e", "vlp16", "os1-128", "livox")
POSE_M, POSE_DEG = 1.0, 5.0  # a pose a robot can act on (the revisit protocol's "localised")


def run(data: Path, profile: str, out: Path, judges: list[str], queries: int) -> int:
    """One town and profile through training.calibration_eval; its exit status."""
    from model.sensors import verify_depth
    from training import calibration_eval

    k = verify_depth(profile)
    depth = ["-k", str(k)] + (["--more-k", "25"] if k < 25 else [])
    argv = ["--data", str(data), "--sensor", profile, "--uncalibrated", "--queries", str(queries),
            "--settings", "none,so3", *depth, "--out", str(out)]
    for j in judges:
        argv += ["--judge", j]
    return calibration_eval.main(argv)


def posed(answer: dict) -> bool:
    """The answer gives a pose (the service does for ``matched`` and ``ambiguous``)."""
    return answer["status"] != "unknown"


def pose_right(answer: dict) -> bool:
    """The answered pose within POSE_M and POSE_DEG of the truth."""
    m, d = answer.get("pose_error_m"), answer.get("pose_error_deg")
    return m is not None and d is not None and m <= POSE_M and d <= POSE_DEG


def totals(out: Path) -> list[tuple]:
    """Per town, rotation and judge: mapped queries, ``matched`` with the right place first, with
    a wrong one, a pose given and right, given and wrong; unmapped queries, claimed, a wrong pose
    given."""
    rows = []
    for folder in sorted(p for p in out.iterdir() if (p / "calibration.json").is_file()):
        [res] = json.loads((folder / "calibration.json").read_text())["datasets"].values()
        town = Path(res["source"]).name
        for label, queries in res["queries"].items():
            judges = sorted({j for q in queries for j in q["under"]})
            for j in judges:
                mapped = [q["under"][j] for q in queries if q["mapped"]]
                unmapped = [q["under"][j] for q in queries if q["unmapped"]]
                rows.append((town, label, j, len(mapped), sum(m["matched_right"] for m in mapped),
                             sum(m["status"] == "matched" and not m["right_after"] for m in mapped),
                             sum(posed(m) and pose_right(m) for m in mapped),
                             sum(posed(m) and not pose_right(m) for m in mapped),
                             len(unmapped), sum(u["status"] != "unknown" for u in unmapped),
                             sum(posed(u) and not pose_right(u) for u in unmapped)))
    summed: dict[tuple, list[int]] = {}
    for town, label, j, *counts in rows:
        acc = summed.setdefault((town, label, j), [0] * len(counts))
        for n, c in enumerate(counts):
            acc[n] += c
    return [(*key, *v) for key, v in summed.items()]


def markdown(rows: list[tuple]) -> str:
    lines = ["| town | rotation | judge | mapped | `matched`, right place | `matched`, wrong place | pose given, "
             "right | pose given, wrong | unmapped | not `unknown` | pose given, wrong |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for town, label, j, n_m, ok, bad, p_ok, p_bad, n_u, claimed, u_bad in rows:
        lines.append(f"| {town} | {label} | {j} | {n_m} | {ok} ({100 * ok / max(n_m, 1):.1f}%) | {bad} | "
                     f"{p_ok} ({100 * p_ok / max(n_m, 1):.1f}%) | {p_bad} | {n_u} | "
                     f"{claimed} ({100 * claimed / max(n_u, 1):.1f}%) | {u_bad} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, action="append", default=[], help="a town (rpr-data synth output); repeatable")
    p.add_argument("--out", type=Path, required=True, help="one folder per town and profile goes here")
    p.add_argument("--judge", action="append", default=[], help="as calibration_eval's --judge; repeatable")
    p.add_argument("--profiles", default=",".join(PROFILES), help="sensor profiles, comma-separated")
    p.add_argument("--queries", type=int, default=50, help="mapped queries per town and profile, and as many unmapped")
    p.add_argument("--summarise", action="store_true", help="only print the totals of the folders under --out")
    args = p.parse_args(argv)
    if not args.summarise:
        if not args.data:
            p.error("--data is needed unless --summarise")
        for data in args.data:
            for profile in args.profiles.split(","):
                print(f"{data.name} {profile} ...", file=sys.stderr, flush=True)
                rc = run(data, profile, args.out / f"{data.name}-{profile}", args.judge, args.queries)
                if rc:
                    return rc
    if not args.out.is_dir():
        print(f"uncalibrated_status: error: {args.out} is not a folder of results", file=sys.stderr)
        return 2
    table = markdown(totals(args.out))
    (args.out / "totals.md").write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
