"""Peers that RPR-Net is measured against: PointNetVLAD (learned, not rotation invariant) and
Scan Context (hand-crafted, invariant to yaw only)."""

from pathlib import Path

# The non-invariant peer's shipped weights, for rpr-eval (trained in the same harness).
DEFAULT_BASELINE_WEIGHTS = Path(__file__).resolve().parent / "pointnetvlad-town.pt"
