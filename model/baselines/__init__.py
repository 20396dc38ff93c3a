"""Peers that RPR-Net is measured against: PointNetVLAD (learned, not rotation invariant) and
Scan Context (hand-crafted, invariant to yaw only)."""
