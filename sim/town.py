"""A seeded procedural town: a street grid, blocks of buildings, trees, poles, fences, cars.

The static part (ground, buildings, trees, poles, fences) is the same in every run; parked
cars and some clutter (bins, barriers, vans, trucks) differ between runs, as in repeated real
drives. Meshes are built with vectorised numpy (one array per primitive kind) rather than
thousands of small trimesh objects, which keeps a 1 km^2 town to about a second.

``TownConfig.kind`` picks what fills the blocks (:mod:`sim.kinds`): ``classic`` (the default,
built exactly as before kinds existed), or ``downtown``, ``suburb``, ``campus``,
``industrial``, which add facade detail (floor ledges, window ribs, balconies, gable roofs,
roof units), clusters of trees and bushes, hedges, walls and fences, open plazas, parking lots,
industrial yards (containers, tanks, trucks) and hillier ground.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import trimesh

from sim.kinds import FRONTS, LOT_KINDS, Style, style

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
    kind: str = "classic"  # what fills the blocks: one of sim.kinds.KINDS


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
# a gable roof over a unit box: ridge along x at height 1
_GABLE_V = np.array([[-.5, -.5, 0], [.5, -.5, 0], [.5, .5, 0], [-.5, .5, 0], [-.5, 0, 1], [.5, 0, 1]])
_GABLE_F = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 5], [0, 5, 4], [2, 3, 4], [2, 4, 5], [3, 0, 4], [1, 2, 5]])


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
_TANK_V, _TANK_F = _prism(16)


class Town:
    """The static scene of a town plus a generator of each run's changing objects.

    Args:
        config: the town's shape.
        seed: everything drawn here comes from this seed.
    """

    def __init__(self, config: TownConfig, seed: int = 0):
        self.config = config
        self.seed = seed
        self.style = style(config.kind)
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
        # kinds other than classic only: boxes placed at absolute heights (label -> rows of
        # cx, cy, z, sx, sy, sz, yaw), gable roofs (the same rows), bushes (x, y, r, z above
        # the ground), tanks (x, y, r, h) and truck slots (x, y, yaw; trucks differ per run)
        self._free: dict[int, list] = {}
        self._roofs: list = []
        self._bushes: list = []
        self._tanks: list = []
        self.truck_slots: list[tuple[float, float, float]] = []
        for i in range(config.blocks_x):
            for j in range(config.blocks_y):
                if self.style is None:
                    self._block(i, j, rng)
                else:
                    self._styled_block(i, j, rng)
        if self.style is None:
            self._street_furniture(rng)
        else:
            st = self.style
            self._street_furniture(rng, st.street_trees, st.tree_gap, st.light_gap, st.street_parking,
                                   st.clutter_gap)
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

    def _street_furniture(self, rng, p_trees=0.7, tree_gap=(10, 22), light_gap=(28, 40), p_parking=0.75,
                          clutter_gap=(30, 60)) -> None:
        for a, b, _ in self._street_segments():
            d = b - a
            length = float(np.linalg.norm(d))
            u = d / length
            n = np.array([-u[1], u[0]])
            yaw = float(np.arctan2(u[1], u[0]))
            for side in (-1.0, 1.0):
                if rng.random() < p_trees:  # a tree-lined side
                    s = rng.uniform(2, 10)
                    while s < length:
                        p = a + u * s + n * side * (STREET_HALF_WIDTH + 1.6)
                        self.trees.append((float(p[0]), float(p[1])))
                        s += rng.uniform(*tree_gap)
                s = rng.uniform(3, 20)
                while s < length:  # street lights
                    p = a + u * s + n * side * (STREET_HALF_WIDTH + 0.5)
                    self._poles.append((float(p[0]), float(p[1]), 0.12, rng.uniform(6, 9)))
                    s += rng.uniform(*light_gap)
                if rng.random() < p_parking:  # parking allowed on this side
                    s = 4.0
                    while s < length - 4:
                        p = a + u * s + n * side * PARKING_OFFSET
                        self.parking_slots.append((float(p[0]), float(p[1]), yaw))
                        s += 6.5
                s = rng.uniform(5, 40)
                while s < length:
                    p = a + u * s + n * side * (STREET_HALF_WIDTH + 1.0)
                    self.clutter_slots.append((float(p[0]), float(p[1]), yaw))
                    s += rng.uniform(*clutter_gap)

    def _static_parts(self) -> Parts:
        parts = Parts()
        parts.add(*self._ground(), GROUND)
        for label, rows in self._boxes.items():
            if rows:
                arr = np.array(rows, dtype=float)
                ctr = np.c_[arr[:, :2], self.ground_height(arr[:, 0], arr[:, 1]) - 0.3]
                size = np.c_[arr[:, 2:4], arr[:, 4] + 0.3]  # sunk 0.3 m so slopes leave no gap
                if self.style is not None:  # hillier: sink to the lowest corner, keep the top
                    low = np.min([self.ground_height(arr[:, 0] + sx * arr[:, 2] / 2, arr[:, 1] + sy * arr[:, 3] / 2)
                                  for sx in (-1, 1) for sy in (-1, 1)], axis=0) - 0.3
                    size[:, 2] += ctr[:, 2] - low
                    ctr[:, 2] = low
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
        self._styled_parts(parts)
        return parts

    def _styled_parts(self, parts: Parts) -> None:
        """The pieces only kinds other than classic have (all lists are empty in classic)."""
        for label, rows in self._free.items():
            arr = np.concatenate(rows)
            parts.add(*_instances(_BOX_V, _BOX_F, arr[:, :3], arr[:, 3:6], arr[:, 6]), label)
        if self._roofs:
            arr = np.array(self._roofs)
            parts.add(*_instances(_GABLE_V, _GABLE_F, arr[:, :3], arr[:, 3:6], arr[:, 6]), BUILDING)
        if self._bushes:
            b = np.array(self._bushes)
            r = b[:, 2]
            ctr = np.c_[b[:, :2], self.ground_height(b[:, 0], b[:, 1]) + b[:, 3] + 0.5 * r]
            parts.add(*_instances(_SPHERE_V, _SPHERE_F, ctr, np.c_[r, r, 0.7 * r], r * 7.0), VEGETATION)
        if self._tanks:
            t = np.array(self._tanks)
            ctr = np.c_[t[:, :2], self.ground_height(t[:, 0], t[:, 1]) - 0.3]
            parts.add(*_instances(_TANK_V, _TANK_F, ctr, np.c_[t[:, 2], t[:, 2], t[:, 3] + 0.3],
                                  np.zeros(len(t))), BUILDING)

    # ------------------------------------------------------------------ kinds other than classic

    def _kind_style(self) -> Style:
        assert self.style is not None, "classic towns have no style"
        return self.style

    def _box(self, label: int, cx, cy, z, sx, sy, sz, yaw=0.0) -> None:
        self._free.setdefault(label, []).append(np.array([[cx, cy, z, sx, sy, sz, yaw]], dtype=float))

    def _styled_block(self, i: int, j: int, rng) -> None:
        st = self._kind_style()
        inset = STREET_HALF_WIDTH + SIDEWALK
        x0, x1 = self.xs[i] + inset, self.xs[i + 1] - inset
        y0, y1 = self.ys[j] + inset, self.ys[j + 1] - inset
        depth = (y1 - y0) / 2
        for front, sign in ((y0, 1.0), (y1, -1.0)):
            x = x0
            while x < x1 - 4:
                w = min(rng.uniform(*st.lot_width), x1 - x)
                if x1 - (x + w) < 0.6 * st.lot_width[0]:
                    w = x1 - x
                self._styled_lot(x, x + w, front, sign, depth, rng)
                x += w

    def _styled_lot(self, xa: float, xb: float, front: float, sign: float, depth: float, rng) -> None:
        st = self._kind_style()
        w, cx = xb - xa, (xa + xb) / 2
        kind = LOT_KINDS[int(rng.choice(len(LOT_KINDS), p=st.lots))]
        closing = FRONTS[int(rng.choice(len(FRONTS), p=st.fronts))]
        if kind == "building":
            bw = w * rng.uniform(*st.width_share)
            bd = depth * rng.uniform(*st.depth)
            setback = min(rng.uniform(*st.setback), max(depth - bd - 1.0, 0.0))
            h = rng.uniform(*st.tall) if rng.random() < st.tall_share else rng.uniform(*st.height)
            bx = cx + rng.uniform(-1, 1) * (w - bw) / 2
            by = front + sign * (setback + bd / 2)
            self._add_building(bx, by, bw, bd, h)
            gable = rng.random() < st.gable_share
            self._facade(bx, by, bw, bd, h, sign, gable, rng)
            if setback > 5.5 and st.gable_share > 0 and rng.random() < 0.6:  # a car on the driveway
                side = 1.0 if bx < cx else -1.0
                dx = min((bw / 2 + 1.6), w / 2 - 1.2)
                self.parking_slots.append((float(bx + side * dx), float(front + sign * setback / 2),
                                           float(sign * np.pi / 2)))
            if setback > 4:  # a front garden
                self._cluster(xa + 2, xb - 2, front + sign * 1.5, front + sign * (setback - 1.0), 0, 2, rng)
        elif kind == "yard":
            self._boxes[FENCE].append((cx, front + sign * 0.3, w - 1, 0.15, rng.uniform(1.0, 2.2)))
            closing = "none"
            self._cluster(xa + 2, xb - 2, front + sign * 3, front + sign * (depth - 2), 1, 4, rng)
        elif kind == "park":
            for _ in range(int(rng.integers(1, 4))):
                self._cluster(xa + 2, xb - 2, front + sign * 3, front + sign * (depth - 2), 3, 10, rng)
        elif kind == "plaza":
            self._plaza(xa, xb, front, sign, depth, rng)
            closing = "none"
        elif kind == "parking":
            self._parking_lot(xa, xb, front, sign, depth, rng)
            closing = "none"
        else:
            self._works(xa, xb, front, sign, depth, rng)
            closing = "fence"
        self._closing(closing, xa, xb, front, sign, depth, rng)

    def _closing(self, closing: str, xa, xb, front, sign, depth, rng) -> None:
        """A hedge, wall or fence along the lot's front (with a gate), sometimes down one side."""
        y = front + sign * 0.5
        if closing != "none":
            gate = rng.uniform(xa + 2, xb - 2)
            thick, h, label = {"hedge": (0.9, rng.uniform(1.0, 1.8), VEGETATION),
                               "wall": (0.3, rng.uniform(1.4, 2.8), FENCE),
                               "fence": (0.08, rng.uniform(1.0, 2.4), FENCE)}[closing]
            for a, b in ((xa + 0.3, gate - 1.5), (gate + 1.5, xb - 0.3)):
                if b - a > 0.5:
                    gz = self.ground_height((a + b) / 2, y)
                    self._box(label, (a + b) / 2, y, gz - 0.3, b - a, thick, h + 0.3)
        st = self._kind_style()
        if st.side_fences and rng.random() < st.side_fences:
            yc = front + sign * depth * 0.45
            gz = self.ground_height(xa + 0.1, yc)
            self._box(FENCE, xa + 0.1, yc, gz - 0.3, 0.08, depth * 0.85, rng.uniform(1.4, 2.0) + 0.3)

    def _facade(self, cx, cy, w, d, h, sign, gable, rng) -> None:
        """Floor ledges and window ribs on every side, balconies on the street side, a roof."""
        st = self._kind_style()
        gz = float(self.ground_height(cx, cy))
        rows = []
        for nx, ny, length, half in ((0, -1, w, d / 2), (0, 1, w, d / 2), (-1, 0, d, w / 2), (1, 0, d, w / 2)):
            tx, ty = abs(ny), abs(nx)  # the side's direction (axis-aligned buildings)
            ox, oy = cx + nx * (half + 0.1), cy + ny * (half + 0.1)
            if st.floor:
                z = np.arange(gz + st.floor, gz + h - 0.6, st.floor)
                rows.append(np.c_[np.full(len(z), ox), np.full(len(z), oy), z,
                                  np.full(len(z), tx * (length + 0.2) + ty * 0.2),
                                  np.full(len(z), ty * (length + 0.2) + tx * 0.2), np.full(len(z), 0.25),
                                  np.zeros(len(z))])
            if st.rib and length > 2 * st.rib:
                u = np.arange(-length / 2 + st.rib, length / 2 - st.rib / 2, st.rib)
                rows.append(np.c_[ox + tx * u, oy + ty * u, np.full(len(u), gz - 0.3),
                                  np.full(len(u), tx * 0.35 + ty * 0.2), np.full(len(u), ty * 0.35 + tx * 0.2),
                                  np.full(len(u), h + 0.3 - 0.2), np.zeros(len(u))])
        if st.floor and rng.random() < st.balcony_share:
            # the street side faces -sign in y; a slab and a railing every other window bay
            step = 2 * (st.rib or 3.0)
            u = np.arange(-w / 2 + step / 2, w / 2 - 1.2, step)
            z = np.arange(gz + st.floor, gz + h - st.floor + 0.1, st.floor)
            uu, zz = (a.ravel() for a in np.meshgrid(u, z, indexing="ij"))
            ones = np.ones(len(uu))
            edge = cy - sign * d / 2
            rows.append(np.c_[cx + uu, edge - sign * 0.65 * ones, zz, 2.2 * ones, 1.3 * ones, 0.15 * ones, 0 * ones])
            rows.append(np.c_[cx + uu, edge - sign * 1.27 * ones, zz + 0.15, 2.2 * ones, 0.06 * ones, ones, 0 * ones])
        if gable:
            self._roofs.append((cx, cy, gz + h, w + 0.6, d + 0.6, rng.uniform(2.0, 3.5), 0.0))
        else:
            lo, hi = st.roof_units
            n = int(rng.integers(lo, hi + 1)) if hi else 0
            if n:
                size = rng.uniform(1.2, 4.0, (n, 2))
                pos = np.c_[cx + rng.uniform(-0.4, 0.4, n) * w, cy + rng.uniform(-0.4, 0.4, n) * d]
                rows.append(np.c_[pos, np.full(n, gz + h), size, rng.uniform(0.8, 2.5, n), np.zeros(n)])
        if rows:
            self._free.setdefault(BUILDING, []).append(np.concatenate(rows))

    def _cluster(self, xa, xb, ya, yb, lo: int, hi: int, rng) -> None:
        """A clump of ``lo``..``hi`` trees with bushes around it, inside the given rectangle."""
        (xa, xb), (ya, yb) = sorted((xa, xb)), sorted((ya, yb))
        if xb - xa < 1 or yb - ya < 1:
            return
        centre = np.array([rng.uniform(xa, xb), rng.uniform(ya, yb)])
        spread = rng.uniform(2.0, 4.5)
        lo_, hi_ = np.array([xa, ya]), np.array([xb, yb])
        for p in np.clip(centre + rng.normal(0, spread, (int(rng.integers(lo, hi + 1)), 2)), lo_, hi_):
            self.trees.append((float(p[0]), float(p[1])))
        n = int(rng.integers(2, 10))
        for p, r in zip(np.clip(centre + rng.normal(0, 1.3 * spread, (n, 2)), lo_, hi_), rng.uniform(0.4, 1.3, n),
                        strict=True):
            self._bushes.append((float(p[0]), float(p[1]), float(r), 0.0))

    def _plaza(self, xa, xb, front, sign, depth, rng) -> None:
        """An open paved square: lights, benches, planters with bushes, a fountain, a few trees."""
        far = front + sign * (depth - 2)
        ylo, yhi = sorted((front + sign * 2, far))
        for _ in range(int(rng.integers(2, 5))):
            self._poles.append((rng.uniform(xa + 2, xb - 2), rng.uniform(ylo, yhi), 0.1, rng.uniform(4, 7)))
        for _ in range(int(rng.integers(3, 9))):
            x, y = rng.uniform(xa + 2, xb - 2), rng.uniform(ylo, yhi)
            self._box(CLUTTER, x, y, self.ground_height(x, y) - 0.05, 1.8, 0.6, 0.5, rng.choice([0, np.pi / 2]))
        for _ in range(int(rng.integers(2, 6))):
            x, y = rng.uniform(xa + 2, xb - 2), rng.uniform(ylo, yhi)
            self._box(CLUTTER, x, y, self.ground_height(x, y) - 0.1, 1.4, 1.4, 0.7)
            self._bushes.append((x, y, rng.uniform(0.5, 0.8), 0.6))
        if rng.random() < 0.6:
            self._tanks.append(((xa + xb) / 2, (ylo + yhi) / 2, rng.uniform(2.0, 4.0), rng.uniform(0.6, 1.0)))
        for _ in range(int(rng.integers(0, 4))):
            self.trees.append((rng.uniform(xa + 2, xb - 2), rng.uniform(ylo, yhi)))

    def _parking_lot(self, xa, xb, front, sign, depth, rng) -> None:
        """Rows of perpendicular slots (cars differ per run) and a few lights."""
        for d in np.arange(4.5, depth - 3.0, 7.5):
            for x in np.arange(xa + 2.5, xb - 2.0, 2.6):
                self.parking_slots.append((float(x), float(front + sign * d), float(np.pi / 2)))
        for _ in range(int(rng.integers(1, 4))):
            self._poles.append((rng.uniform(xa + 2, xb - 2), front + sign * rng.uniform(2, depth - 2), 0.12,
                                rng.uniform(6, 9)))

    def _works(self, xa, xb, front, sign, depth, rng) -> None:
        """An industrial yard: container stacks, tanks, slots for trucks."""
        ylo, yhi = sorted((front + sign * 5, front + sign * (depth - 4)))
        for _ in range(int(rng.integers(2, 7))):
            x, y, yaw = rng.uniform(xa + 4, xb - 4), rng.uniform(ylo, yhi), rng.choice([0, np.pi / 2])
            gz = self.ground_height(x, y)
            for k in range(int(rng.integers(1, 4))):
                self._box(CLUTTER, x, y, gz - 0.1 + k * 2.59, 6.1, 2.44, 2.59, yaw)
        for _ in range(int(rng.integers(0, 3))):
            self._tanks.append((rng.uniform(xa + 6, xb - 6), rng.uniform(ylo, yhi), rng.uniform(2.5, 6.0),
                                rng.uniform(5.0, 14.0)))
        for _ in range(int(rng.integers(1, 4))):
            self.truck_slots.append((rng.uniform(xa + 7, xb - 7), rng.uniform(ylo, yhi), rng.choice([0, np.pi])))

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
        if self.truck_slots:  # kinds other than classic: a trailer and its cab
            slots = np.array(self.truck_slots)
            trucks = slots[rng.random(len(slots)) < 0.6]
            if len(trucks):
                n = len(trucks)
                g = self.ground_height(trucks[:, 0], trucks[:, 1])
                u = np.c_[np.cos(trucks[:, 2]), np.sin(trucks[:, 2])]
                parts.add(*_instances(_BOX_V, _BOX_F, np.c_[trucks[:, :2], g + 1.1],
                                      np.tile([12.0, 2.5, 2.8], (n, 1)), trucks[:, 2]), CAR)
                parts.add(*_instances(_BOX_V, _BOX_F, np.c_[trucks[:, :2] + 7.3 * u, g + 0.4],
                                      np.tile([2.4, 2.5, 2.8], (n, 1)), trucks[:, 2]), CAR)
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


def kind_config(config: TownConfig, kind: str) -> TownConfig:
    """``config`` as a town of another kind, with that kind's hills (classic: unchanged)."""
    st = style(kind)
    if st is None:
        return replace(config, kind=kind)
    return replace(config, kind=kind, ground_amplitude=st.ground_amplitude)
