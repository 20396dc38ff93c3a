"""Drives through a town: routes on the street grid, smoothed into timed trajectories.

A route visits every anchor intersection (the centres of the test regions) in a
run-specific order, joined by staircase paths that prefer going straight and never turn
back on the spot (a dead end is left around the block), then wanders on until it is long
enough. The car keeps to the right, changes lane now and then, and rounds its corners.
Different runs thus cross the same places along different streets and in opposite
directions: the headings at a revisit differ by about 0, 90 or 180 degrees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.town import LANE_OFFSETS, Town

_MOVES = ((1, 0), (-1, 0), (0, 1), (0, -1))


@dataclass(frozen=True)
class Trajectory:
    """Poses every ``spacing`` metres along a drive.

    Attributes:
        s: arc length of each pose, metres.
        xy: (M, 2) easting, northing.
        yaw: heading, radians counter-clockwise from east.
        timestamp: microseconds, int64, strictly increasing.
    """

    s: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    timestamp: np.ndarray

    @property
    def length(self) -> float:
        return float(self.s[-1])


def _step_towards(node, target, last, shape, rng):
    """Next grid move from ``node`` towards ``target``, never reversing ``last``."""
    dx, dy = target[0] - node[0], target[1] - node[1]
    wanted = [m for m in _MOVES if (m[0] and np.sign(dx) == m[0]) or (m[1] and np.sign(dy) == m[1])]
    reverse = (-last[0], -last[1]) if last else None
    ok = [m for m in wanted if m != reverse]
    if ok:
        straight = [m for m in ok if m == last]
        if straight and len(ok) > 1 and rng.random() < 0.7:
            return straight[0]
        return ok[int(rng.integers(len(ok)))]
    # the target lies straight behind: go around the block, through a side street
    side = [m for m in _MOVES if m != reverse and m not in wanted
            and 0 <= node[0] + m[0] < shape[0] and 0 <= node[1] + m[1] < shape[1]]
    return side[int(rng.integers(len(side)))] if side else reverse


def plan_route(town: Town, anchors: list[tuple[int, int]], min_length: float, rng: np.random.Generator
               ) -> tuple[list[tuple[int, int]], float, float]:
    """Intersections a run drives through: all anchors (shuffled), then on to ``min_length``.

    Returns:
        the intersections, and the route's length (metres) when it reached its first and its
        last anchor.
    """
    shape = (len(town.xs), len(town.ys))
    order = [anchors[k] for k in rng.permutation(len(anchors))]
    first = order[0]
    starts = [(first[0] + m[0], first[1] + m[1]) for m in _MOVES
              if 0 <= first[0] + m[0] < shape[0] and 0 <= first[1] + m[1] < shape[1]]
    node = starts[int(rng.integers(len(starts)))]
    route, last, length = [node], None, 0.0
    targets = []
    for a in order:  # a detour through a random intersection before some anchors: other routes
        if targets and rng.random() < 0.5:
            targets.append((int(rng.integers(shape[0])), int(rng.integers(shape[1]))))
        targets.append(a)
    anchors_done, first_done = 0.0, None
    while targets or length < min_length:
        if not targets:
            anchors_done = anchors_done or length
            targets.append((int(rng.integers(shape[0])), int(rng.integers(shape[1]))))
        target = targets[0]
        if tuple(node) == tuple(target):
            if first_done is None:
                first_done = length
            targets.pop(0)
            continue
        move = _step_towards(node, target, last, shape, rng)
        nxt = (node[0] + move[0], node[1] + move[1])
        length += float(np.linalg.norm(town.node_xy(*nxt) - town.node_xy(*node)))
        route.append(nxt)
        node, last = nxt, move
    return route, first_done or 0.0, anchors_done or length


def drive(town: Town, route: list[tuple[int, int]], spacing: float, rng: np.random.Generator,
          t0_us: int, speed: float = 9.0, smooth: float = 9.0, lane: float | None = None,
          start: float = 0.0) -> Trajectory:
    """Turn a route into poses every ``spacing`` metres, keeping right, with rounded corners.

    ``lane``: metres right of the centreline on every street (no lane changes, and no draws
    from ``rng`` for them); None: start on the inner lane and change lanes now and then.
    ``start``: metres along the drive of the first pose, at ``t0_us`` (the car records from
    there on; the same place whatever the spacing).
    """
    step = 0.5
    dense = []
    fixed = lane is not None
    lane = LANE_OFFSETS[0] if lane is None else float(lane)
    for a, b in zip(route[:-1], route[1:], strict=True):
        pa, pb = town.node_xy(*a), town.node_xy(*b)
        d = pb - pa
        length = float(np.linalg.norm(d))
        u = d / length
        right = np.array([u[1], -u[0]])
        if not fixed and rng.random() < 0.2:  # a lane change on this street
            lane = LANE_OFFSETS[1] if lane == LANE_OFFSETS[0] else LANE_OFFSETS[0]
        s = np.arange(0.0, length, step)
        dense.append(pa + np.outer(s, u) + right * lane)
    pts = np.concatenate(dense)
    k = int(smooth / step)
    kernel = np.ones(2 * k + 1) / (2 * k + 1)
    padded = np.pad(pts, ((k, k), (0, 0)), mode="edge")
    pts = np.stack([np.convolve(padded[:, i], kernel, mode="valid") for i in range(2)], axis=1)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.r_[True, seg > 1e-6]
    pts = pts[keep]
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    grad = np.gradient(pts, axis=0)
    yaw_dense = np.unwrap(np.arctan2(grad[:, 1], grad[:, 0]))
    if not 0.0 <= start < arc[-1]:
        raise ValueError(f"drive: start {start:.1f} m is outside the {arc[-1]:.1f} m drive")
    s = np.arange(float(start), arc[-1], spacing)
    xy = np.stack([np.interp(s, arc, pts[:, 0]), np.interp(s, arc, pts[:, 1])], axis=1)
    yaw = np.angle(np.exp(1j * np.interp(s, arc, yaw_dense)))
    # speed varies smoothly along the drive; time is the integral of ds / v
    v = speed * (1 + 0.25 * np.sin(s / 90.0 + rng.uniform(0, 2 * np.pi)))
    dt = np.r_[0.0, np.diff(s) / v[1:]]
    timestamp = t0_us + np.round(np.cumsum(dt) * 1e6).astype(np.int64)
    return Trajectory(s=s - s[0], xy=xy, yaw=yaw, timestamp=timestamp)


def truncate(traj: Trajectory, length: float) -> Trajectory:
    """The first ``length`` metres of a trajectory."""
    keep = traj.s <= length + 1e-9
    return Trajectory(traj.s[keep], traj.xy[keep], traj.yaw[keep], traj.timestamp[keep])

