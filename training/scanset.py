"""A training cache of raw scans: prepared clouds and their neighbourhoods, per variant.

Training on single scans spends most of a step in the network, but a plain loader would also
prepare every scan (crop, ground, voxels: ~15 ms) and sample its seeds and neighbours (FPS and
two k-NN searches: ~10-25 ms) at every step. Neither depends on the network's weights, so
:func:`build_scanset` does both once, for a few *variants* of every scan:

- variant 0: the scan as the sensor took it, prepared with its profile's configuration
  (``model.sensors.prepare_config``: gravity known for a vehicle, unknown when handheld);
- variants 1..V-1: the scan turned by a seeded random 3D rotation about the sensor and prepared
  with ``gravity="unknown"``, as a tilted or handheld query would be. The network is invariant to
  the rotation itself; what changes is what preprocessing keeps (its ground step and voxel
  choice), which is exactly the variation SO(3) queries bring.

A step then only picks a variant per scan and reads its arrays (memory-mapped). Small jitter may
still be added by the trainer: it moves points by millimetres, which leaves the cached
neighbourhoods valid.

Folder layout (written atomically)::

    scanset.json        format, sources, variants, network sizes, per-scan table
    clouds.npy          (S, V, n_points, 3) float32, normalised network inputs
    seeds.npy           (S, V, n_seeds) int16 indices into the cloud
    to_cloud.npy        (S, V, n_seeds, k) int16 indices into the cloud
    to_seeds.npy        (S, V, n_seeds, k) int16 indices into the seeds
    valid.npy           (S, V) bool, False where preprocessing refused the variant
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datasets.errors import DatasetError

log = logging.getLogger(__name__)

FORMAT = "rpr-scanset/1"
ARRAYS = ("clouds", "seeds", "to_cloud", "to_seeds", "valid")


@dataclass
class ScanSet:
    """A cache written by :func:`build_scanset`, opened memory-mapped.

    Attributes:
        root: the folder.
        table: one dict per scan: key, run, frame, profile, time, x, y, z, heading.
        positions: (S, 3) scan positions in their frame's coordinates.
        frames: (S,) the frame label of each scan (scans of one frame share coordinates).
        clouds, seeds, to_cloud, to_seeds, valid: the arrays of the module docstring.
    """

    root: Path
    meta: dict
    table: list[dict]
    positions: np.ndarray
    frames: np.ndarray
    clouds: np.ndarray
    seeds: np.ndarray
    to_cloud: np.ndarray
    to_seeds: np.ndarray
    valid: np.ndarray

    def __len__(self) -> int:
        return len(self.table)

    @property
    def variants(self) -> int:
        return int(self.valid.shape[1])

    @classmethod
    def open(cls, root: str | Path) -> ScanSet:
        """Open a scan set folder.

        Raises:
            DatasetError: the folder is not a scan set, or its arrays disagree with its table.
        """
        root = Path(root)
        meta_path = root / "scanset.json"
        if not meta_path.is_file():
            raise DatasetError(f"{root}: not a scan set ({meta_path.name} is missing); "
                               f"make one with `rpr-data scanset SOURCE... --out {root}`")
        try:
            meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as exc:
            raise DatasetError(f"{meta_path}: not valid JSON ({exc})") from None
        if meta.get("format") != FORMAT:
            raise DatasetError(f"{meta_path}: format {meta.get('format')!r}, expected {FORMAT!r}")
        arrays = {}
        for name in ARRAYS:
            path = root / f"{name}.npy"
            if not path.is_file():
                raise DatasetError(f"{root}: {path.name} is missing")
            arrays[name] = np.load(path, mmap_mode="r")
        table = meta["scans"]
        s = len(table)
        for name, arr in arrays.items():
            if arr.shape[0] != s:
                raise DatasetError(f"{root}: {name}.npy holds {arr.shape[0]} scans, the table {s}")
        positions = np.array([[t["x"], t["y"], t["z"]] for t in table], dtype=np.float64).reshape(-1, 3)
        frames = np.array([t["frame"] for t in table])
        return cls(root, meta, table, positions, frames, **arrays)

    def neighbourhoods(self, items: Sequence[tuple[int, int]]):
        """A ``model.network.GeometryBatch`` of (scan, variant) pairs, indices widened to int64."""
        import torch

        from model.network import GeometryBatch

        def stack(arr: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.stack([arr[s, v] for s, v in items]).astype(np.int64))

        return GeometryBatch(stack(self.seeds), stack(self.to_cloud), stack(self.to_seeds))

    def cloud_batch(self, items: Sequence[tuple[int, int]]) -> np.ndarray:
        """(B, n_points, 3) float64 clouds of (scan, variant) pairs."""
        return np.stack([np.asarray(self.clouds[s, v], dtype=np.float64) for s, v in items])


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation uniform on SO(3) (QR of a Gaussian matrix, signs fixed)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _prepare_scan(job) -> tuple[int, list]:
    """One scan's variants: (cloud, seeds, to_cloud, to_seeds) each, or the refusal as text."""
    from model.errors import RprError
    from model.geometry import neighbourhoods
    from model.preprocess import prepare
    from model.sensors import SENSORS, parse_sensor, prepare_config

    i, scan, variants, seed, n_points, n_seeds, k = job
    known = scan.profile.split(":")[0] in SENSORS
    sensor, mount = parse_sensor(scan.profile) if known else ("hdl64e", "vehicle")
    raw = scan.read()
    rng = np.random.default_rng([seed, i])  # the variant's rotation depends on the scan, not the worker
    out: list = []
    for v in range(variants):
        if v == 0:
            points, config = raw, prepare_config(sensor, mount, n_points=n_points)
        else:
            points = raw[:, :3] @ _random_rotation(rng).T
            config = prepare_config(sensor, mount, n_points=n_points, gravity="unknown")
        try:
            cloud = prepare(points, config)
        except RprError as exc:
            out.append(f"{scan.key} variant {v}: {exc}")
            continue
        g = neighbourhoods(cloud, n_seeds, k)
        out.append((cloud, g.seeds, g.to_cloud, g.to_seeds))
    return i, out


@contextlib.contextmanager
def _pool(workers: int):
    """An ordered map over jobs: in this process, or on ``workers`` forked ones."""
    if workers <= 1:
        yield lambda fn, jobs: map(fn, jobs)
        return
    import multiprocessing

    with multiprocessing.get_context("fork").Pool(workers) as pool:
        yield lambda fn, jobs: pool.imap(fn, jobs, chunksize=4)


def build_scanset(sources: Sequence[str | Path], out: str | Path, *, variants: int = 3, seed: int = 0,
                  n_points: int = 4096, n_seeds: int = 1024, k: int = 32, max_per_run: int | None = None,
                  overwrite: bool = False, progress: bool = True, workers: int = 1) -> dict:
    """Prepare every scan of ``sources`` ``variants`` times and cache clouds and neighbourhoods.

    Args:
        sources: folders ``training.revisit.load_scans`` reads (simulated datasets with
            ``scan_poses.csv``, KITTI sequences, keyframe folders). Each source is its own frame.
        out: the scan set folder to write (atomically).
        variants: 1 (as taken) plus rotated, gravity-unknown variants.
        max_per_run: keep at most this many scans per run and sensor, spread evenly in time.
        workers: processes preparing scans (1: this one); the result does not depend on it.

    Returns:
        A summary: scans, variants, refused variants, dropped scans, seconds.

    Raises:
        DatasetError: no source, an unreadable source, or no scan that could be prepared.
    """
    from tqdm import tqdm

    from datasets.files import atomic_dir
    from training.revisit import load_scans, thin

    if variants < 1:
        raise DatasetError(f"variants: expected at least 1, found {variants}")
    if not sources:
        raise DatasetError("no source folders given")
    scans = []
    for i, src in enumerate(sources):
        for s in thin(load_scans(src), max_per_run):
            scans.append((f"src{i}", s))
    t0 = time.perf_counter()
    n = len(scans)
    clouds = np.zeros((n, variants, n_points, 3), np.float32)
    seeds = np.zeros((n, variants, n_seeds), np.int16)
    to_cloud = np.zeros((n, variants, n_seeds, k), np.int16)
    to_seeds = np.zeros((n, variants, n_seeds, k), np.int16)
    valid = np.zeros((n, variants), bool)
    refused: list[str] = []
    table = [{"key": s.key, "run": s.run, "frame": f"{frame}:{s.frame}", "profile": s.profile,
              "time": float(s.time), "x": float(s.position[0]), "y": float(s.position[1]),
              "z": float(s.position[2]), "heading": float(s.heading)} for frame, s in scans]
    jobs = [(i, s, variants, seed, n_points, n_seeds, k) for i, (_, s) in enumerate(scans)]
    bar = tqdm(total=n, desc="preparing scans", unit="scan", disable=not progress, dynamic_ncols=True)
    with _pool(workers) as pool:
        for i, results in pool(_prepare_scan, jobs):
            for v, result in enumerate(results):
                if isinstance(result, str):
                    refused.append(result)
                    continue
                clouds[i, v], seeds[i, v], to_cloud[i, v], to_seeds[i, v] = result
                valid[i, v] = True
            bar.update(1)
    bar.close()
    keep: np.ndarray = np.asarray(valid.any(axis=1))
    if not keep.any():
        raise DatasetError(f"none of the {n} scans could be prepared (first: {refused[:1]})")
    if refused:
        log.warning("%d of %d variants refused by preprocessing (first: %s)", len(refused), n * variants, refused[0])
    meta = {"format": FORMAT, "sources": [str(Path(p)) for p in sources], "variants": variants, "seed": seed,
            "network": {"n_points": n_points, "n_seeds": n_seeds, "k": k},
            "refused": len(refused), "refused_first": refused[:5], "dropped": int((~keep).sum()),
            "scans": [t for t, ok in zip(table, keep, strict=True) if ok]}
    with atomic_dir(out, overwrite=overwrite) as staged:
        arrays: tuple[np.ndarray, ...] = (clouds, seeds, to_cloud, to_seeds, valid)
        for name, arr in zip(ARRAYS, arrays, strict=True):
            np.save(staged / f"{name}.npy", arr[keep])
        (staged / "scanset.json").write_text(json.dumps(meta, indent=1))
    summary = {"scans": int(keep.sum()), "variants": variants, "refused": len(refused),
               "dropped": int((~keep).sum()), "seconds": round(time.perf_counter() - t0, 1), "out": str(out)}
    log.info("scan set %s", summary)
    return summary


# --------------------------------------------------------------------------- training on a scan set


@dataclass
class ScanTrainingSet:
    """A scan set seen as training tuples: positives within ``pos_radius`` metres of a scan (any
    heading, any sensor, same frame, not itself), non-negatives within ``neg_radius``.

    It offers what :class:`training.train.Trainer` asks of a training set (``positives``,
    ``non_negatives``, ``len``) plus :meth:`inputs`, which returns a batch's clouds with their
    cached neighbourhoods instead of file paths to load and augment.
    """

    scans: ScanSet
    positives: list[np.ndarray]
    non_negatives: list[np.ndarray]
    pos_radius: float
    neg_radius: float

    @classmethod
    def open(cls, root: str | Path, pos_radius: float = 3.0, neg_radius: float = 20.0) -> ScanTrainingSet:
        """Open a scan set and pair its scans.

        Raises:
            DatasetError: not a scan set, radii out of order, or fewer than 2 scans with a positive.
        """
        from scipy.spatial import cKDTree

        if not 0 < pos_radius < neg_radius:
            raise DatasetError(f"expected 0 < pos_radius < neg_radius, found {pos_radius} and {neg_radius}")
        ss = ScanSet.open(root)
        positives: list[np.ndarray] = [np.zeros(0, np.int64)] * len(ss)
        non_negatives: list[np.ndarray] = [np.zeros(0, np.int64)] * len(ss)
        for frame in np.unique(ss.frames):
            members = np.flatnonzero(ss.frames == frame)
            tree = cKDTree(ss.positions[members])
            near = tree.query_ball_point(ss.positions[members], pos_radius)
            far = tree.query_ball_point(ss.positions[members], neg_radius)
            for j, i in enumerate(members):
                positives[i] = np.setdiff1d(members[near[j]], [i])
                non_negatives[i] = members[far[j]]
        usable = sum(len(p) > 0 for p in positives)
        if usable < 2:
            raise DatasetError(f"{root}: {usable} scans have another within {pos_radius} m; expected at least 2")
        return cls(ss, positives, non_negatives, pos_radius, neg_radius)

    def __len__(self) -> int:
        return len(self.scans)

    def batches(self, batch_size: int, n_batches: int, rng: np.random.Generator) -> list[list[int]]:
        """Batches of (anchor, positive) pairs, each batch from one frame (one town or drive), so
        that its negatives are other places of the same world, the ones that are hard to tell apart."""
        anchors = np.flatnonzero([len(p) > 0 for p in self.positives])
        frames = self.scans.frames[anchors]
        names, counts = np.unique(frames, return_counts=True)
        out: list[list[int]] = []
        for _ in range(n_batches):
            frame = names[rng.choice(len(names), p=counts / counts.sum())]
            pool = rng.permutation(anchors[frames == frame])
            batch: list[int] = []
            for a in pool:
                if len(batch) >= batch_size:
                    break
                if a in batch:
                    continue
                p = int(rng.choice(self.positives[a]))
                if p in batch:
                    continue
                batch += [int(a), p]
            out.append(batch)
        return out

    def inputs(self, members: Sequence[int], rng: np.random.Generator, jitter_sigma: float = 0.0,
               jitter_clip: float = 0.0, translation: float = 0.0):
        """(clouds (B, N, 3) float64, GeometryBatch) of a batch: one valid variant of each scan,
        jittered and shifted (the cached neighbourhoods stay valid for millimetre moves)."""
        items = []
        for m in members:
            ok = np.flatnonzero(self.scans.valid[m])
            items.append((int(m), int(rng.choice(ok))))
        clouds = self.scans.cloud_batch(items)
        if jitter_sigma > 0:
            clouds = clouds + np.clip(rng.normal(0, jitter_sigma, clouds.shape), -jitter_clip, jitter_clip)
        if translation > 0:
            clouds = clouds + rng.uniform(-translation, translation, size=(len(items), 1, 3))
        return clouds, self.scans.neighbourhoods(items)


def scan_recall(model, root: str | Path | ScanSet, radius: float = 5.0, variant: int = 0, batch: int = 16) -> dict:
    """Revisit recall@1 of a model on a scan set: each scan searches the scans of *other runs* of its
    frame and profile; a hit is the nearest descriptor within ``radius`` metres (3D).

    Queries without such a scan are not counted. ``variant`` picks which cached variant to encode
    (0: as taken; 1: rotated, gravity unknown). Returns ``recall_at_1``, ``recall_at_5``, ``queries``.
    """
    import torch

    ss = root if isinstance(root, ScanSet) else ScanSet.open(root)
    usable = np.flatnonzero(ss.valid[:, variant])
    was_training = model.training
    model.eval()
    desc = np.zeros((len(ss), model.config.out_dim), np.float32)
    with torch.no_grad():
        for start in range(0, len(usable), batch):
            idx = usable[start:start + batch]
            items = [(int(i), variant) for i in idx]
            desc[idx] = model(torch.from_numpy(ss.cloud_batch(items)), ss.neighbourhoods(items)).numpy()
    if was_training:
        model.train()
    runs = np.array([t["run"] for t in ss.table])
    profiles = np.array([t["profile"] for t in ss.table])
    hits1 = hits5 = queries = 0
    for q in usable:
        cand = usable[(ss.frames[usable] == ss.frames[q]) & (runs[usable] != runs[q]) & (profiles[usable] == profiles[q])]
        if not len(cand):
            continue
        near = np.linalg.norm(ss.positions[cand] - ss.positions[q], axis=1) <= radius
        if not near.any():
            continue
        queries += 1
        order = np.argsort(np.linalg.norm(desc[cand] - desc[q], axis=1))
        hits1 += bool(near[order[0]])
        hits5 += bool(near[order[:5]].any())
    return {"recall_at_1": 100.0 * hits1 / max(1, queries), "recall_at_5": 100.0 * hits5 / max(1, queries),
            "queries": queries}
