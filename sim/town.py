"""A seeded procedural town: a street grid, blocks of buildings, trees, poles, fences, cars.

The static part (ground, buildings, trees, poles, fences) is the same in every run; parked
cars and some clutter (bins, barriers, vans) differ between runs, as in repeated real drives.
Meshes are built with vectorised numpy (one array per primitive kind) rather than thousands
of small trimesh objects, which keeps a 1 km^2 town to about a second.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

# face labels, used for reflectance and plots
GROUND, BUILDING, VEGETATION, POLE, FENCE, CAR, CLUTTER = range(7)
ALBEDO = np.array([0.25, 0.45, 0.3, 0.7, 0.5, 0.8, 0.6])

STREET_HALF_WIDTH = 8.0  # centreline to curb: two lanes each way
SIDEWALK = 3.0
LANE_OFFSETS = (1.8, 4.6)  # right of the centreline, inner and outer lane
PARKING_OFFSET = 6.7


@dataclass(frozen=True)
class TownConfig:
    """Shape of a town: ``blocks_x`` x ``blocks_y`` blocks on a jittered grid of ``pitch`` m."""

    blocks_x: int = 3
    blocks_y: int = 3
    pitch: float = 85.0
    jitter: float = 0.12  # fraction of the pitch that street positions may move
    ground_amplitude: float = 0.35  # metres, long-wavelength undulation of the ground


@dataclass
class Parts:
    """Triangle soup under construction: vertices, faces and a label per face."""

    vertices: list = field(default_factory=list)
    faces: list = field(default_factory=list)
    labels: list = field(default_factory=list)
    count: int = 0

    def add(self, vertices: np.ndarray, faces: np.ndarray, label: int) -> None:
        if len(faces) == 0:
            return
        self.vertices.append(vertices)
        self.faces.append(faces + self.count)
        self.labels.append(np.full(len(faces), label, dtype=np.uint8))
        self.count += len(vertices)

    def mesh(self) -> tuple[trimesh.Trimesh, np.ndarray]:
        mesh = trimesh.Trimesh(np.concatenate(self.vertices), np.concatenate(self.faces), process=False)
        return mesh, np.concatenate(self.labels)


_BOX_V = np.array([[-.5, -.5, 0], [.5, -.5, 0], [.5, .5, 0], [-.5, .5, 0],
                   [-.5, -.5, 1], [.5, -.5, 1], [.5, .5, 1], [-.5, .5, 1]])
_BOX_F = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                   [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
_SPHERE = trimesh.creation.icosphere(subdivisions=1)
_SPHERE_V, _SPHERE_F = np.asarray(_SPHERE.vertices), np.asarray(_SPHERE.faces)


def _instances(template_v: np.ndarray, template_f: np.ndarray, centers: np.ndarray,
               sizes: np.ndarray, yaws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Copies of a template scaled by ``sizes``, turned by ``yaws`` and moved to ``centers``."""
    n = len(centers)
    if n == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    v = template_v[None] * sizes[:, None, :]
    c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    x = c * v[..., 0] - s * v[..., 1]
    y = s * v[..., 0] + c * v[..., 1]
    v = np.stack([x, y, v[..., 2]], axis=-1) + centers[:, None, :]
    f = template_f[None] + (np.arange(n) * len(template_v))[:, None, None]
    return v.reshape(-1, 3), f.reshape(-1, 3)


def _prism(sides: int) -> tuple[np.ndarray, np.ndarray]:
    """A unit-radius, unit-height prism standing on z = 0 (poles and trunks)."""
    a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], axis=1)
    v = np.concatenate([np.c_[ring, np.zeros(sides)], np.c_[ring, np.ones(sides)]])
    f = []
    for i in range(sides):
        j = (i + 1) % sides
        f += [[i, j, sides + j], [i, sides + j, sides + i]]
    for i in range(1, sides - 1):
        f += [[0, i + 1, i], [sides, sides + i, sides + i + 1]]
    return v, np.array(f)


_PRISM_V, _PRISM_F = _prism(6)


class Town:
    """The static scene of a town plus a generator of each run's changing objects.

    Args:
        config: the town's shape.
        seed: everything drawn here comes from this seed.
    """

    def __init__(self, config: TownConfig, seed: int = 0):
        self.config = config
        self.seed = seed
        rng = np.random.default_rng([seed, 1])
        p = config.pitch
        self.xs = self._street_positions(config.blocks_x, p, config.jitter, rng)
        self.ys = self._street_positions(config.blocks_y, p, config.jitter, rng)
        self._phases = rng.uniform(0, 2 * np.pi, 4)
        self.buildings: list[tuple[float, float, float, float, float]] = []  # cx, cy, w, d, h
        self.trees: list[tuple[float, float]] = []
        self._boxes: dict[int, list] = {BUILDING: [], FENCE: []}
        self._poles: list = []
        self.parking_slots: list[tuple[float, float, float]] = []  # x, y, yaw
        self.clutter_slots: list[tuple[float, float, float]] = []
        for i in range(config.blocks_x):
            for j in range(config.blocks_y):
                self._block(i, j, rng)
        self._street_furniture(rng)
        self.static = self._static_parts()

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the street grid."""
        return float(self.xs[0]), float(self.ys[0]), float(self.xs[-1]), float(self.ys[-1])

    def node_xy(self, i: int, j: int) -> np.ndarray:
        """Position of the intersection of street column ``i`` and street row ``j``."""
        return np.array([self.xs[i], self.ys[j]])

    def ground_height(self, x, y):
        """Height of the (gently undulating) ground at x, y."""
        a = self.config.ground_amplitude
        ph = self._phases
        return (a * np.sin(2 * np.pi * x / 410.0 + ph[0]) * np.cos(2 * np.pi * y / 370.0 + ph[1])
                + 0.25 * a * np.sin(2 * np.pi * (0.6 * x + 0.8 * y) / 230.0 + ph[2])
                + 0.002 * (x - self.xs[0]) * np.cos(ph[3]))

    @staticmethod
    def _street_positions(blocks: int, pitch: float, jitter: float, rng) -> np.ndarray:
        pos = np.arange(blocks + 1) * pitch
        pos[1:-1] += rng.uniform(-jitter, jitter, blocks - 1) * pitch
        return pos

    def _block(self, i: int, j: int, rng) -> None:
        inset = STREET_HALF_WIDTH + SIDEWALK
        x0, x1 = self.xs[i] + inset, self.xs[i + 1] - inset
        y0, y1 = self.ys[j] + inset, self.ys[j + 1] - inset
        depth = (y1 - y0) / 2
        for front, sign in ((y0, 1.0), (y1, -1.0)):  # south strip faces south, north strip north
            x = x0
            while x < x1 - 4:
                w = min(rng.uniform(12, 30), x1 - x)
                if x1 - (x + w) < 8:
                    w = x1 - x
                self._lot(x, x + w, front, sign, depth, rng)
                x += w

    def _lot(self, xa: float, xb: float, front: float, sign: float, depth: float, rng) -> None:
        w = xb - xa
        kind = rng.choice(3, p=[0.74, 0.14, 0.12])
        cx = (xa + xb) / 2
        if kind == 0:  # building, sometimes L-shaped
            bw = w * rng.uniform(0.7, 0.95)
            bd = depth * rng.uniform(0.45, 0.9)
            setback = rng.uniform(0.0, 3.0)
            h = rng.uniform(4, 12) if rng.random() < 0.6 else rng.uniform(12, 28)
            cy = front + sign * (setback + bd / 2)
            self._add_building(cx + rng.uniform(-1, 1) * (w - bw) / 2, cy, bw, bd, h)
            if rng.random() < 0.3:
                ww, wd = bw * 0.4, min(depth - setback - bd, bd * 0.8)
                if wd > 3:
                    side = rng.choice([-1, 1])
                    self._add_building(cx + side * (bw - ww) / 2, cy + sign * (bd + wd) / 2, ww, wd,
                                       h * rng.uniform(0.5, 1.3))
        else:  # a fenced yard or a small park, with trees
            if kind == 1:
                fh = rng.uniform(1.0, 2.5)
                self._boxes[FENCE].append((cx, front + sign * 0.3, w - 1, 0.15 if fh < 2 else 0.35, fh))
            for _ in range(int(rng.integers(1, 4 if kind == 1 else 7))):
                self.trees.append((rng.uniform(xa + 2, xb - 2), front + sign * rng.uniform(3, depth - 2)))

    def _add_building(self, cx, cy, w, d, h) -> None:
        self.buildings.append((float(cx), float(cy), float(w), float(d), float(h)))
        self._boxes[BUILDING].append((cx, cy, w, d, h))

    def _street_segments(self):
        """Each street between two intersections: start, end (centreline, intersections excluded)."""
        inset = STREET_HALF_WIDTH + 2.0
        for j, y in enumerate(self.ys):
            for i in range(len(self.xs) - 1):
                yield np.array([self.xs[i] + inset, y]), np.array([self.xs[i + 1] - inset, y]), ("h", i, j)
        for i, x in enumerate(self.xs):
            for j in range(len(self.ys) - 1):
                yield np.array([x, self.ys[j] + inset]), np.array([x, self.ys[j + 1] - inset]), ("v", i, j)

    def _street_furniture(self, rng) -> None:
        for a, b, _ in self._street_segments():
            d = b - a
            length = float(np.linalg.norm(d))
            u = d / length
            n = np.array([-u[1], u[0]])
            yaw = float(np.arctan2(u[1], u[0]))
            for side in (-1.0, 1.0):
                if rng.random() < 0.7:  # a tree-lined side
                    s = rng.uniform(2, 10)
                    while s < length:
                        p = a + u * s + n * side * (STREET_HALF_WIDTH + 1.6)
                        self.trees.append((float(p[0]), float(p[1])))
                        s += rng.uniform(10, 22)
                s = rng.uniform(3, 20)
                while s < length:  # street lights
                    p = a + u * s + n * side * (STREET_HALF_WIDTH + 0.5)
                    self._poles.append((float(p[0]), float(p[1]), 0.12, rng.uniform(6, 9)))
                    s += rng.uniform(28, 40)
                if rng.random() < 0.75:  # parking allowed on this side
                    s = 4.0
                    while s < length - 4:
                        p = a + u * s + n * side * PARKING_OFFSET
                        self.parking_slots.append((float(p[0]), float(p[1]), yaw))
                        s += 6.5
                s = rng.uniform(5, 40)
                while s < length:
                    p = a + u * s + n * side * (STREET_HALF_WIDTH + 1.0)
                    self.clutter_slots.append((float(p[0]), float(p[1]), yaw))
                    s += rng.uniform(30, 60)

    def _static_parts(self) -> Parts:
        parts = Parts()
        parts.add(*self._ground(), GROUND)
        for label, rows in self._boxes.items():
            if rows:
                arr = np.array(rows, dtype=float)
                ctr = np.c_[arr[:, :2], self.ground_height(arr[:, 0], arr[:, 1]) - 0.3]
                size = np.c_[arr[:, 2:4], arr[:, 4] + 0.3]  # sunk 0.3 m so slopes leave no gap
                parts.add(*_instances(_BOX_V, _BOX_F, ctr, size, np.zeros(len(arr))), label)
        if self._poles:
            arr = np.array(self._poles)
            ctr = np.c_[arr[:, :2], self.ground_height(arr[:, 0], arr[:, 1]) - 0.2]
            size = np.c_[arr[:, 2], arr[:, 2], arr[:, 3]]
            parts.add(*_instances(_PRISM_V, _PRISM_F, ctr, size, np.zeros(len(arr))), POLE)
        if self.trees:
            rng = np.random.default_rng([self.seed, 2])
            t = np.array(self.trees)
            n = len(t)
            trunk_h = rng.uniform(1.8, 3.5, n)
            radius = rng.uniform(1.4, 3.4, n)
            ground = self.ground_height(t[:, 0], t[:, 1])
            ctr = np.c_[t, ground - 0.2]
            r = rng.uniform(0.12, 0.3, n)
            parts.add(*_instances(_PRISM_V, _PRISM_F, ctr, np.c_[r, r, trunk_h + 0.4 + radius * 0.3],
                                  rng.uniform(0, np.pi, n)), VEGETATION)
            crown = np.c_[t, ground + trunk_h + radius]
            parts.add(*_instances(_SPHERE_V, _SPHERE_F, crown,
                                  np.c_[radius, radius, radius * rng.uniform(0.9, 1.4, n)],
                                  rng.uniform(0, np.pi, n)), VEGETATION)
        return parts

    def _ground(self, cell: float = 5.0, margin: float = 120.0) -> tuple[np.ndarray, np.ndarray]:
        x0, y0, x1, y1 = self.extent
        gx = np.arange(x0 - margin, x1 + margin + cell, cell)
        gy = np.arange(y0 - margin, y1 + margin + cell, cell)
        xx, yy = np.meshgrid(gx, gy, indexing="ij")
        rough = np.random.default_rng([self.seed, 3]).normal(0, 0.015, xx.shape)
        v = np.stack([xx, yy, self.ground_height(xx, yy) + rough], axis=-1).reshape(-1, 3)
        nx, ny = len(gx), len(gy)
        idx = np.arange(nx * ny).reshape(nx, ny)
        a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
        c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
        f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
        return v, f

    def run_parts(self, run_index: int) -> Parts:
        """The objects that change between runs: parked cars and clutter, drawn for this run."""
        rng = np.random.default_rng([self.seed, 100 + run_index])
        parts = Parts()
        slots = np.array(self.parking_slots).reshape(-1, 3)
        cars = slots[rng.random(len(slots)) < 0.45]
        if len(cars):
            n = len(cars)
            along = rng.uniform(-0.8, 0.8, n)
            xy = cars[:, :2] + np.c_[np.cos(cars[:, 2]), np.sin(cars[:, 2])] * along[:, None]
            length = rng.uniform(3.9, 4.9, n)
            ground = self.ground_height(xy[:, 0], xy[:, 1])
            body = np.c_[xy, ground + 0.3]
            parts.add(*_instances(_BOX_V, _BOX_F, body, np.c_[length, np.full(n, 1.8), np.full(n, 0.8)],
                                  cars[:, 2]), CAR)
            cabin = np.c_[xy, ground + 1.1]
            parts.add(*_instances(_BOX_V, _BOX_F, cabin,
                                  np.c_[length * 0.55, np.full(n, 1.6), rng.uniform(0.4, 0.6, n)],
                                  cars[:, 2]), CAR)
        slots = np.array(self.clutter_slots).reshape(-1, 3)
        items = slots[rng.random(len(slots)) < 0.5]
        if len(items):
            n = len(items)
            kinds = np.array([[2.0, 1.2, 1.3], [3.0, 0.3, 1.0], [5.5, 2.0, 2.4]])[rng.integers(0, 3, n)]
            ctr = np.c_[items[:, :2], self.ground_height(items[:, 0], items[:, 1]) - 0.05]
            parts.add(*_instances(_BOX_V, _BOX_F, ctr, kinds, items[:, 2]), CLUTTER)
        return parts

    def scene(self, run_index: int) -> tuple[trimesh.Trimesh, np.ndarray]:
        """The whole mesh a run's LiDAR sees, and a label per face."""
        both = Parts(list(self.static.vertices), list(self.static.faces), list(self.static.labels),
                     self.static.count)
        extra = self.run_parts(run_index)
        offset = 0
        for v, f, lab in zip(extra.vertices, extra.faces, extra.labels, strict=True):
            both.add(v, f - offset, int(lab[0]))
            offset += len(v)
        return both.mesh()
