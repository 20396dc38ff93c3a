"""The revisit protocol: raw scans of sequences with poses, each searched among earlier scans.

Where the PointNetVLAD protocol matches accumulated submaps of one run against another, this
one asks the question a vehicle asks: *has this raw scan's place been seen before?*

- Sources (:func:`load_scans`): a dataset folder of runs (``<run>/velodyne/*.bin`` with
  ``<run>/scan_poses.csv``; every run in the dataset's world frame), a KITTI sequence or a
  folder of sequences, or keyframe folders (``scans/*.pcd|bin`` with ``poses.txt`` 3x4 rows
  and ``times.txt``), alone or several side by side (each in its own frame). The sensor
  profile of a scan is a label: ``dataset.json``'s ``sensor`` / ``sensors`` where present,
  else ``hdl64e`` for KITTI and the folder name for keyframes.
- Candidates of query i (:func:`candidate_sets`): scans of the same run taken at least
  ``gap`` seconds before it (``within``) and scans of other runs in the same frame
  (``across``), or both; of the query's own sensor profile unless ``cross_sensor``.
- A hit is a candidate within ``radius`` metres (3D) of the query. Queries with no such
  candidate count only as negatives in the precision-recall curve.
- Figures (:func:`score_revisits`): recall@1/5/25 over queries that have a revisit; the
  opposite-direction revisits (every true match's heading differs by more than 135 degrees)
  separately; F1max and the precision-recall curve of accepting the top-1 answer when its
  descriptor distance is below a threshold (precision = right answers / accepted, recall =
  right accepted answers / queries with a revisit).
- Rotations (:func:`rotated_scan`): each scan turned about its sensor by the rotation seeded by
  its key (``model.rotation``); under ``so3`` every scan is prepared with
  ``PrepareConfig(gravity="unknown")``, since "up" is then unknown.

:func:`evaluate_revisits` runs every method under every rotation, sharing the prepared clouds.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from datasets.errors import DatasetError
from model.errors import ConfigError
from model.rotation import RotationSetting

log = logging.getLogger(__name__)

RECALL_AT = (1, 5, 25)
DEFAULT_RADII = (5.0, 10.0)
DEFAULT_GAP_S = 30.0
OPPOSITE_DEG = 135.0  # a revisit is "opposite" when every true match faces more than this away
MODES = ("within", "across")
KITTI_PROFILE = "hdl64e"  # KITTI's Velodyne HDL-64E


# --------------------------------------------------------------------------- scans


@dataclass(frozen=True)
class Scan:
    """One raw scan with its ground-truth pose.

    Attributes:
        key: ``"<run>/<timestamp>"``, unique in a set; seeds the scan's rotation.
        run: the sequence it belongs to.
        time: seconds (any origin, the same within a run).
        pose: 4x4 sensor -> world (the run's frame).
        path, fmt: where to read it and its format (``model.io.read_scan``).
        profile: the sensor profile label.
        frame: runs with the same frame share world coordinates (revisits across them count).
    """

    key: str
    run: str
    time: float
    pose: np.ndarray = field(repr=False)
    path: Path
    fmt: str
    profile: str
    frame: str

    @property
    def position(self) -> np.ndarray:
        return self.pose[:3, 3]

    @property
    def heading(self) -> float:
        """Yaw of the sensor's x axis in the world frame, radians."""
        return float(math.atan2(self.pose[1, 0], self.pose[0, 0]))

    def read(self) -> np.ndarray:
        from model.io import read_scan

        return read_scan(self.path, self.fmt)


def pose_matrix(x: float, y: float, z: float, yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """4x4 pose from a position and z-y-x Euler angles (yaw, then pitch, then roll), radians."""
    cy, sy, cp, sp, cr, sr = (math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch),
                              math.cos(roll), math.sin(roll))
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
    rx = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
    out = np.eye(4)
    out[:3, :3] = rz @ ry @ rx
    out[:3, 3] = (x, y, z)
    return out


def _profile_of(meta: dict | None, run: str, default: str) -> str:
    """The sensor label ``dataset.json`` gives a run: ``sensors[run]``, else ``sensor``."""
    if not meta:
        return default
    per_run = meta.get("sensors")
    if isinstance(per_run, dict) and run in per_run:
        value = per_run[run]
    else:
        value = meta.get("sensor", meta.get("profile"))
    if isinstance(value, dict):  # a profile written out in full: its name
        value = value.get("name") or value.get("profile")
    return str(value) if value else default


def _dataset_scans(root: Path, meta: dict | None) -> list[Scan]:
    """A dataset's scans: ``velodyne/`` of each run, and each further sensor's folder that
    ``dataset.json`` names (``extra_sensors``: ``{name: {"scan_dir", "poses"}}``)."""
    from datasets.layout import SCAN_DIR, SCAN_POSES_CSV

    sources: list[tuple[str | None, str, str]] = [(None, SCAN_DIR, SCAN_POSES_CSV)]
    extra = (meta or {}).get("extra_sensors") or {}
    if isinstance(extra, dict):
        sources += [(str(name), str(v["scan_dir"]), str(v["poses"])) for name, v in sorted(extra.items())
                    if isinstance(v, dict) and v.get("scan_dir") and v.get("poses")]
    out = []
    runs = sorted(p for p in root.iterdir() if p.is_dir() and (p / SCAN_POSES_CSV).is_file())
    for run_dir in runs:
        for sensor, _scan_dir, poses in sources:
            if sensor is not None and not (run_dir / poses).is_file():
                continue
            profile = sensor or _profile_of(meta, run_dir.name, "unlabelled")
            out += _pose_table(root, run_dir, sensor, profile)
    return out


def _pose_table(root: Path, run_dir: Path, sensor: str | None, profile: str) -> list[Scan]:
    """A run's scans of ``sensor`` (None: the first) with their 6-DoF poses (datasets.layout)."""
    from datasets.layout import read_scan_poses

    return [Scan(f"{run_dir.name}/{sensor}/{sp.timestamp}" if sensor else f"{run_dir.name}/{sp.timestamp}",
                 run_dir.name, sp.timestamp / 1e6, sp.matrix, sp.path, "kitti", profile, frame=str(root))
            for sp in read_scan_poses(run_dir, sensor)]


def _kitti_scans(seq_dir: Path, meta: dict | None) -> list[Scan]:
    from datasets.kitti import KittiSequence

    seq = KittiSequence(seq_dir)
    profile = _profile_of(meta, seq.name, KITTI_PROFILE)
    return [Scan(f"kitti_{seq.name}/{seq.frames[k]}", f"kitti_{seq.name}", float(seq.times[k]),
                 seq.velo_pose(k), seq.scans[k], "kitti", profile, frame=f"kitti_{seq.name}")
            for k in range(len(seq))]


def _keyframe_scans(folder: Path, meta: dict | None) -> list[Scan]:
    from model.io import format_from_suffix

    files = sorted(p for p in (folder / "scans").iterdir() if p.suffix in (".pcd", ".bin", ".ply", ".npy"))
    poses_path = folder / "poses.txt"
    try:
        rows = np.loadtxt(poses_path, ndmin=2)
    except (OSError, ValueError) as e:
        raise DatasetError(f"{poses_path}: expected one 3x4 pose (12 numbers) a line ({e})") from None
    if rows.shape[1] != 12 or len(rows) < len(files):
        raise DatasetError(f"{poses_path}: {len(rows)} rows of {rows.shape[1]} numbers for {len(files)} scans; "
                           "expected one row of 12 numbers per scan")
    times_path = folder / "times.txt"
    times = np.loadtxt(times_path, ndmin=1) if times_path.is_file() else np.arange(len(files), dtype=float)
    if len(times) < len(files):
        raise DatasetError(f"{times_path}: {len(times)} times for {len(files)} scans")
    profile = _profile_of(meta, folder.name, folder.name)
    out = []
    for k, path in enumerate(files):
        pose = np.eye(4)
        pose[:3, :] = rows[k].reshape(3, 4)
        out.append(Scan(f"{folder.name}/{k:06d}", folder.name, float(times[k]), pose, path,
                        format_from_suffix(path), profile, frame=folder.name))
    return out


def load_scans(source: str | Path) -> list[Scan]:
    """The scans of a source folder, in (run, time) order; see the module docstring for layouts.

    Raises:
        DatasetError: a folder that fits none of the layouts, or a malformed pose file.
    """
    from datasets.layout import SCAN_POSES_CSV, read_dataset_json

    root = Path(source)
    if not root.is_dir():
        raise DatasetError(f"{root}: no such folder, expected scans with poses")
    meta = read_dataset_json(root)
    if any((p / SCAN_POSES_CSV).is_file() for p in root.iterdir() if p.is_dir()):
        scans = _dataset_scans(root, meta)
    elif (root / "velodyne").is_dir():
        scans = _kitti_scans(root, meta)
    elif (root / "sequences").is_dir():
        scans = [s for seq in sorted((root / "sequences").iterdir()) if (seq / "velodyne").is_dir()
                 for s in _kitti_scans(seq, meta)]
    elif (root / "scans").is_dir() and (root / "poses.txt").is_file():
        scans = _keyframe_scans(root, meta)
    else:
        folders = sorted(p for p in root.iterdir() if (p / "scans").is_dir() and (p / "poses.txt").is_file())
        scans = [s for f in folders for s in _keyframe_scans(f, read_dataset_json(f) or meta)]
    if not scans:
        raise DatasetError(f"{root}: expected <run>/velodyne/*.bin with <run>/{SCAN_POSES_CSV}, a KITTI "
                           "sequence (velodyne/ or sequences/), or keyframes (scans/ with poses.txt); found none")
    return sorted(scans, key=lambda s: (s.run, s.time, s.key))


def parse_sensor_labels(pairs: Sequence[str]) -> dict[str, str]:
    """``["livox-hku1=livox"]`` -> ``{"livox-hku1": "livox"}``: profile labels to the sensor
    profiles of :mod:`model.sensors` (``rpr-eval --sensor``).

    Raises:
        ConfigError: not ``LABEL=SENSOR``, a label given twice, or a sensor (or mount) that
            :mod:`model.sensors` does not know.
    """
    from model.sensors import parse_sensor

    out: dict[str, str] = {}
    for pair in pairs:
        label, sep, sensor = pair.partition("=")
        label, sensor = label.strip(), sensor.strip()
        if not sep or not label or not sensor:
            raise ConfigError(f"--sensor takes LABEL=SENSOR (e.g. livox-hku1=livox), found {pair!r}")
        if label in out:
            raise ConfigError(f"--sensor names the label {label!r} twice ({out[label]!r} and {sensor!r})")
        parse_sensor(sensor)  # an unknown sensor or mount is refused here, before any work
        out[label] = sensor.lower()
    return out


def relabel(scans: Sequence[Scan], sensors: dict[str, str]) -> list[Scan]:
    """``scans`` with each profile label of ``sensors`` replaced by its sensor profile (the
    preprocessing and registration settings follow the profile; a label none of the scans has is
    refused, as a typo would otherwise leave the scans on the defaults unnoticed).

    Raises:
        ConfigError: a label that no scan carries, naming the labels found.
    """
    if not sensors:
        return list(scans)
    found = {s.profile for s in scans}
    missing = sorted(set(sensors) - found)
    if missing:
        raise ConfigError(f"--sensor: no scan has the profile label {', '.join(map(repr, missing))}; "
                          f"the labels found are {', '.join(sorted(found))}")
    return [replace(s, profile=sensors.get(s.profile, s.profile)) for s in scans]


def thin(scans: Sequence[Scan], max_per_run: int | None) -> list[Scan]:
    """At most ``max_per_run`` scans of each run and sensor, evenly spread in time (all when None)."""
    if not max_per_run:
        return list(scans)
    out: list[Scan] = []
    for run, profile in sorted({(s.run, s.profile) for s in scans}):
        mine = [s for s in scans if s.run == run and s.profile == profile]
        if len(mine) > max_per_run:
            keep = np.unique(np.round(np.linspace(0, len(mine) - 1, max_per_run)).astype(int))
            mine = [mine[i] for i in keep]
        out += mine
    return out


# --------------------------------------------------------------------------- rotation, preparation


def rotation_of(setting: RotationSetting, key: str, seed: int = 0) -> np.ndarray:
    """The 3x3 rotation a scan gets under ``setting`` (about its sensor)."""
    return setting.matrix(key, seed)


def rotated_scan(points: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Points turned about the sensor origin; the turned scan's pose is ``pose @ inv(R)``."""
    return np.asarray(points, np.float64)[:, :3] @ rotation.T


def prepare_config_for(setting: RotationSetting, profile: str | None = None):
    """The preprocessing of a scan of sensor ``profile`` under ``setting``.

    A profile :mod:`model.sensors` knows (``livox``, ``vlp16:handheld``, ...) gets that sensor's
    preprocessing, as ``rpr-index build --sensor`` and the service give it (a Livox's wider crop,
    a VLP-16's nearest returns dropped); any other profile (``kitti``, a label of one's own) the
    default. Under SO(3) gravity is unknown whatever the mount: no axis can be trusted as up.
    """
    from model.preprocess import PrepareConfig
    from model.sensors import names_a_sensor, prepare_config

    config = prepare_config(profile) if names_a_sensor(profile) else PrepareConfig()
    return replace(config, gravity="unknown") if setting.kind == "so3" else config


def prepare_all(scans: Sequence[Scan], setting: RotationSetting, seed: int = 0,
                progress: bool = False) -> tuple[list[np.ndarray | None], list[str]]:
    """Each scan rotated and prepared; None (with the reason logged) where ``prepare`` refuses it."""
    from model.errors import RprError
    from model.preprocess import prepare

    configs: dict[str, object] = {}
    out: list[np.ndarray | None] = []
    failures: list[str] = []
    bar = _bar(len(scans), f"preparing ({setting.label})", progress)
    for s in scans:
        if s.profile not in configs:
            configs[s.profile] = prepare_config_for(setting, s.profile)
        try:
            out.append(prepare(rotated_scan(s.read(), rotation_of(setting, s.key, seed)), configs[s.profile]))
        except RprError as e:  # a scan the encoder cannot take is a miss, not a crash
            out.append(None)
            failures.append(f"{s.key}: {e}")
        bar.update(1)
    bar.close()
    if failures:
        log.warning("%d of %d scans could not be prepared under %s (first: %s)", len(failures), len(scans),
                    setting.label, failures[0])
    return out, failures


def _bar(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="scan", disable=not enabled, dynamic_ncols=True, leave=False)


# --------------------------------------------------------------------------- candidates and scores


def candidate_sets(scans: Sequence[Scan], gap: float = DEFAULT_GAP_S,
                   modes: Sequence[str] = MODES, cross_sensor: bool = False) -> list[np.ndarray]:
    """For each query, the indices of the scans it may be matched to (ascending).

    ``within``: same run, taken at least ``gap`` seconds earlier; ``across``: another run in
    the same frame (any time). Only scans of the query's own sensor profile unless
    ``cross_sensor``.
    """
    for m in modes:
        if m not in MODES:
            raise DatasetError(f"revisit mode must be one of {', '.join(MODES)}, found {m!r}")
    runs = np.array([s.run for s in scans])
    frames = np.array([s.frame for s in scans])
    times = np.array([s.time for s in scans])
    profiles = np.array([s.profile for s in scans])
    out = []
    for s in scans:
        ok = np.zeros(len(scans), bool)
        if "within" in modes:
            ok |= (runs == s.run) & (frames == s.frame) & (times <= s.time - gap)
        if "across" in modes:
            ok |= (runs != s.run) & (frames == s.frame)
        if not cross_sensor:
            ok &= profiles == s.profile
        out.append(np.flatnonzero(ok))
    return out


def heading_difference_deg(a: float, b: np.ndarray) -> np.ndarray:
    """|a - b| wrapped into [0, 180] degrees."""
    return np.degrees(np.abs(np.angle(np.exp(1j * (np.asarray(b) - a)))))


def view_deg(profile: str) -> float:
    """The horizontal field of view of a sensor profile label, degrees: the sensor table's
    (:attr:`model.sensors.SensorPrep.view_deg`: ``livox`` 70.4, the spinning ones 360), and 360
    for a label no profile has (real data under its own label: no constraint)."""
    from model.sensors import SENSORS, names_a_sensor, parse_sensor

    return float(SENSORS[parse_sensor(profile)[0]].view_deg) if names_a_sensor(profile) else 360.0


@dataclass
class RevisitTruth:
    """Ground truth of one radius: each query's true matches, whether it is opposite, and
    whether its sensor could see what a true match saw."""

    radius: float
    true: list[np.ndarray]  # indices of candidates within radius
    opposite: np.ndarray  # (n,) bool: has a revisit and every true match faces > 135 deg away
    # (n,) bool: has a true match facing less than the sensor's field of view away, so the two
    # views share directions. Always so for a 360-degree sensor; a forward-looking one whose
    # only revisits face across or against it has nothing in common to recognise.
    in_view: np.ndarray | None = None

    @property
    def has_revisit(self) -> np.ndarray:
        return np.array([len(t) > 0 for t in self.true])


def revisit_truth(positions: np.ndarray, headings: np.ndarray, candidates: Sequence[np.ndarray],
                  radius: float, views: np.ndarray | None = None) -> RevisitTruth:
    """True matches (candidates within ``radius`` m, 3D), the opposite-direction flags and,
    with ``views`` (each query's horizontal field of view in degrees, :func:`view_deg`; 360
    everywhere by default), the in-view flags."""
    pos = np.asarray(positions, np.float64)
    view = np.full(len(pos), 360.0) if views is None else np.asarray(views, np.float64)
    true, opposite, in_view = [], [], []
    for i, cand in enumerate(candidates):
        d = np.linalg.norm(pos[cand] - pos[i], axis=1) if len(cand) else np.zeros(0)
        t = cand[d <= radius]
        true.append(t)
        turn = heading_difference_deg(headings[i], headings[t])
        opposite.append(bool(len(t)) and bool((turn > OPPOSITE_DEG).all()))
        in_view.append(bool(len(t)) and (view[i] >= 360.0 or bool((turn < view[i]).any())))
    return RevisitTruth(radius, true, np.array(opposite, bool), np.array(in_view, bool))


def precision_recall(distance: np.ndarray, correct: np.ndarray, n_positive: int) -> dict:
    """Accept a top-1 answer when its distance is at most a threshold; sweep the threshold.

    Args:
        distance: (n,) top-1 distances of the answered queries (NaN: no answer, never accepted).
        correct: (n,) whether each top-1 answer is a true match.
        n_positive: queries that have a revisit (the recall's denominator).

    Returns:
        ``{"f1max", "threshold", "precision", "recall", "thresholds"}`` with the curve in order
        of growing threshold.
    """
    d = np.asarray(distance, np.float64)
    c = np.asarray(correct, bool)
    answered = np.isfinite(d)
    d, c = d[answered], c[answered]
    order = np.argsort(d, kind="stable")
    d, c = d[order], c[order]
    if not len(d) or n_positive == 0:
        return {"f1max": 0.0, "threshold": None, "precision": [], "recall": [], "thresholds": []}
    # a threshold between distinct values accepts every answer up to it: the last of equal values
    last = np.r_[d[1:] != d[:-1], True]
    tp = np.cumsum(c)[last]
    accepted = (np.arange(1, len(d) + 1))[last]
    precision = tp / accepted
    recall = tp / n_positive
    f1 = np.where(precision + recall > 0, 2 * precision * recall / np.maximum(precision + recall, 1e-12), 0.0)
    best = int(np.argmax(f1))
    return {"f1max": float(f1[best]), "threshold": float(d[last][best]), "precision": precision.tolist(),
            "recall": recall.tolist(), "thresholds": d[last].tolist()}


def score_revisits(found: Sequence[np.ndarray], distance: np.ndarray, truth: RevisitTruth,
                   subset: np.ndarray | None = None, ks: Sequence[int] = RECALL_AT,
                   localised: np.ndarray | None = None) -> dict:
    """Recall@k, F1max and the precision-recall curve of one method, rotation and radius.

    Args:
        found: per query, the retrieved candidate indices best first (empty: no answer).
        distance: (n,) the top-1 descriptor distance (NaN where no answer).
        truth: :func:`revisit_truth` of the same queries.
        subset: (n,) bool, the queries to score (a sensor profile); all by default.
        localised: (n,) bool, where the answer carries a pose: the top-1's pose is right
            (:mod:`training.revisit_rerank`); adds ``localised_at_1``, the share of queries
            with a revisit that it localises.
    """
    n = len(found)
    sel = np.ones(n, bool) if subset is None else np.asarray(subset, bool)
    has = truth.has_revisit & sel
    hit_rank = np.full(n, np.inf)  # rank (1-based) of the first true match
    for i in np.flatnonzero(has).tolist():
        is_true = np.isin(found[i], truth.true[i])
        if is_true.any():
            hit_rank[i] = int(np.argmax(is_true)) + 1

    def recalls(mask: np.ndarray) -> dict:
        m = int(mask.sum())
        out = {"n_queries": m, **{f"recall_at_{k}": round(float((hit_rank[mask] <= k).mean() * 100), 2) if m else None
                                  for k in ks}}
        if localised is not None:
            out["localised_at_1"] = round(float(np.asarray(localised)[mask].mean() * 100), 2) if m else None
        return out

    top1_correct = np.array([len(found[i]) > 0 and bool(np.isin(found[i][0], truth.true[i]).any())
                             for i in range(n)], bool)
    answered = sel & np.array([len(f) > 0 for f in found])
    pr = precision_recall(np.where(answered, distance, np.nan)[sel], top1_correct[sel], int(has.sum()))
    return {
        "radius_m": truth.radius,
        **recalls(has),
        "f1max": round(pr["f1max"], 4),
        "f1_threshold": pr["threshold"],
        "pr_curve": _thin_curve(pr["precision"], pr["recall"]),
        "n_candidates_queries": int(answered.sum()),  # answered queries, revisits or not (PR negatives)
        "opposite": recalls(has & truth.opposite),
        "not_opposite": recalls(has & ~truth.opposite),
        "in_view": recalls(has & (truth.has_revisit if truth.in_view is None else truth.in_view)),
    }


def _thin_curve(precision: list[float], recall: list[float], points: int = 101) -> dict:
    if len(precision) > points:
        keep = np.unique(np.round(np.linspace(0, len(precision) - 1, points)).astype(int))
        precision, recall = [precision[i] for i in keep], [recall[i] for i in keep]
    return {"precision": [round(p, 4) for p in precision], "recall": [round(r, 4) for r in recall]}


# --------------------------------------------------------------------------- retrieval


def embed_prepared(method, clouds: Sequence[np.ndarray | None]) -> tuple[np.ndarray, np.ndarray]:
    """``(descriptors, valid)``: a row per cloud of :func:`prepare_all` (zeros where it refused
    the scan, ``valid`` False), in the layout :func:`search_candidates` takes."""
    valid = np.array([c is not None for c in clouds], bool)
    ok = [c for c in clouds if c is not None]
    emb = method.embed_all(ok) if ok else np.zeros((0, 1))
    desc = np.zeros((len(clouds), *emb.shape[1:]), dtype=emb.dtype)
    desc[valid] = emb
    return desc, valid


def search_candidates(method, descriptors: np.ndarray, valid: np.ndarray, candidates: Sequence[np.ndarray],
                      k: int = max(RECALL_AT)) -> tuple[list[np.ndarray], np.ndarray]:
    """Each query's best ``k`` among its own candidates (the method's retrieval) and top-1 distance.

    Args:
        method: a :class:`training.evaluate.Method` (its ``retrieve`` and ``distance``).
        descriptors: (n, ...) descriptors of every scan (rows of invalid scans are ignored).
        valid: (n,) bool, scans that were prepared (others are neither queries nor candidates).
        candidates: one entry per scan, scan ``i``'s candidate indices at entry ``i``
            (:func:`candidate_sets`): entry ``i`` is searched with descriptor ``i``.
    """
    from training.evaluate import euclidean_distance

    if len(candidates) != len(descriptors):
        raise ValueError(f"one candidate set per scan: {len(candidates)} sets for {len(descriptors)} "
                         "descriptors (entry i is searched with scan i's descriptor)")

    dist_fn = method.distance or euclidean_distance
    found: list[np.ndarray] = []
    top1 = np.full(len(candidates), np.nan)
    for i, cand in enumerate(candidates):
        cand = cand[valid[cand]]
        if not valid[i] or not len(cand):
            found.append(np.zeros(0, np.int64))
            continue
        kk = min(k, len(cand))
        rows = np.asarray(method.retrieve(descriptors[cand], descriptors[i:i + 1], kk))[0]
        best = cand[rows]
        found.append(best)
        top1[i] = float(np.asarray(dist_fn(descriptors[best[:1]], descriptors[i]))[0])
    return found, top1


@dataclass
class RevisitData:
    """Scans of one source and what the protocol derives from them."""

    name: str
    scans: list[Scan]
    candidates: list[np.ndarray]
    truths: dict[float, RevisitTruth]

    @property
    def profiles(self) -> list[str]:
        return sorted({s.profile for s in self.scans})


def revisit_data(name: str, scans: list[Scan], gap: float = DEFAULT_GAP_S, modes: Sequence[str] = MODES,
                 radii: Sequence[float] = DEFAULT_RADII, cross_sensor: bool = False) -> RevisitData:
    """Candidates and ground truth for ``scans``; DatasetError when no query has a revisit."""
    candidates = candidate_sets(scans, gap, modes, cross_sensor)
    pos = np.array([s.position for s in scans])
    head = np.array([s.heading for s in scans])
    view_of = {p: view_deg(p) for p in {s.profile for s in scans}}
    views = np.array([view_of[s.profile] for s in scans])
    truths = {float(r): revisit_truth(pos, head, candidates, float(r), views) for r in radii}
    if not any(t.has_revisit.any() for t in truths.values()):
        raise DatasetError(f"{name}: none of {len(scans)} scans has a revisit within {max(radii)} m among its "
                           f"candidates (gap {gap} s, modes {','.join(modes)}); expected sequences that return "
                           "to a place (lower --gap or add runs)")
    return RevisitData(name, scans, candidates, truths)


def evaluate_revisits(methods: Sequence, data: RevisitData, settings: Sequence[str], seed: int = 0,
                      progress: bool = False,
                      on_prepared: Callable[[RotationSetting, list[np.ndarray | None]], None] | None = None,
                      on_setting: Callable[[dict], None] | None = None,
                      rerank: int = 0, rerank_methods: Sequence[str] | None = None,
                      rerank_more: int = 0, rerank_per_sensor: bool = False) -> dict:
    """Every method under every rotation on one source: ``{"rows": [...], "failures": {...}}``.

    Each row: dataset, profile (``all`` and each profile), model, rotation, and the figures of
    :func:`score_revisits` for each radius. ``on_prepared`` sees each setting's prepared clouds;
    ``on_setting`` the results so far after each setting (to write a report a long run keeps).
    ``rerank`` > 0 adds, for each method named in ``rerank_methods`` (default: all), a row
    ``<name>+reg`` whose top ``rerank`` are re-ordered by registration
    (:func:`training.revisit_rerank.rerank_by_registration`, as the service's ``verify=true``),
    and a row ``<name>+pose`` whose top ``rerank`` are ordered by distance from the verified
    pose, as the service answers (the pool's scan nearest the pose may come to the top).
    ``rerank_more`` and ``rerank_per_sensor`` are :func:`~training.revisit_rerank.rerank_by_registration`'s
    ``more_k`` and ``per_sensor_k``.
    """
    rows, failures, timings = [], {}, {}
    for text in settings:
        setting = RotationSetting.parse(text)
        clouds, failed = prepare_all(data.scans, setting, seed, progress)
        failures[setting.label] = {"count": len(failed), "first": failed[:3]}
        valid = np.array([c is not None for c in clouds])
        if on_prepared is not None:
            on_prepared(setting, clouds)
        for method in methods:
            t0 = time.perf_counter()
            desc, _ = embed_prepared(method, clouds)
            found, top1 = search_candidates(method, desc, valid, data.candidates)
            seconds = time.perf_counter() - t0
            timings[f"{method.name}/{setting.label}"] = round(seconds, 2)
            answers: list[tuple] = [(method.name, found, top1)]
            if rerank > 0 and (rerank_methods is None or method.name in rerank_methods):
                from training.revisit_rerank import rerank_by_registration

                t0 = time.perf_counter()
                pools = [c[valid[c]] for c in data.candidates]
                rr = rerank_by_registration(data.scans, setting, found, rerank, seed, progress=progress,
                                            pools=pools, more_k=rerank_more, per_sensor_k=rerank_per_sensor)
                timings[f"{method.name}+reg/{setting.label}"] = round(time.perf_counter() - t0, 2)
                answers.append((f"{method.name}+reg", rr.found, rr.top1_distance, rr.localised()))
                answers.append((f"{method.name}+pose", rr.found_near, rr.top1_distance, rr.localised()))
            for name, found, top1, *localised in answers:
                rows += _score_rows(data, name, setting, found, top1, *localised)
        if on_setting is not None:
            on_setting({"rows": rows, "prepare_failures": failures, "seconds": timings})
    return {"rows": rows, "prepare_failures": failures, "seconds": timings}


def _score_rows(data: RevisitData, name: str, setting: RotationSetting, found: list[np.ndarray],
                top1: np.ndarray, localised: np.ndarray | None = None) -> list[dict]:
    """One row per profile (``all`` first where there are several) of one answer list."""
    rows = []
    for profile in ["all", *data.profiles] if len(data.profiles) > 1 else ["all"]:
        subset = None if profile == "all" else np.array([s.profile == profile for s in data.scans])
        row = {"dataset": data.name, "profile": profile if len(data.profiles) > 1 else data.profiles[0],
               "model": name, "rotation": setting.label,
               "radii": {f"{r:g}": score_revisits(found, top1, t, subset, localised=localised)
                         for r, t in data.truths.items()}}
        rows.append(row)
        r5 = next(iter(row["radii"].values()))
        log.info("%s %s %s %s: R@1 %s (%d queries), F1max %.3f", data.name, row["profile"], name,
                 setting.label, r5["recall_at_1"], r5["n_queries"], r5["f1max"])
    return rows


def summary(data: RevisitData) -> dict:
    """How many scans, runs, profiles and revisits a source holds."""
    out = {"scans": len(data.scans), "runs": sorted({s.run for s in data.scans}), "profiles": data.profiles}
    for r, t in data.truths.items():
        out[f"revisits_{r:g}m"] = int(t.has_revisit.sum())
        out[f"opposite_{r:g}m"] = int(t.opposite.sum())
        if t.in_view is not None and not t.in_view[t.has_revisit].all():
            out[f"in_view_{r:g}m"] = int(t.in_view.sum())
    return out


# --------------------------------------------------------------------------- report


def markdown(results: dict) -> str:
    """One table of every row and radius; the opposite-direction figures beside them."""
    lines = ["# Revisit protocol: raw scans", ""]
    p = results.get("protocol", {})
    lines.append(f"Candidates: {', '.join(p.get('modes', []))}; gap {p.get('gap_s')} s; "
                 f"hit within R metres (3D); opposite = every true match faces > {OPPOSITE_DEG:g} deg away; "
                 "in view = a true match faces less than the sensor's horizontal field of view away (all of "
                 "a 360-degree sensor's revisits; a forward-looking one sees nothing of the others). "
                 "F1max: accept the top-1 when its descriptor distance is below a threshold.")
    lines.append("")
    for name, ds in results.get("datasets", {}).items():
        lines.append(f"## {name}")
        lines.append("")
        lines.append(f"`{ds['source']}`: {ds['summary']['scans']} scans, runs {', '.join(ds['summary']['runs'])}; "
                     + ", ".join(f"{k} {v}" for k, v in ds["summary"].items() if k.startswith(("revisits", "opposite"))))
        lines.append("")
        lines.append("| profile | model | rotation | R m | queries | R@1 | R@5 | R@25 | F1max | localised | opposite n "
                     "| opp. R@1 | opp. R@25 | opp. localised | in view n | in-view R@1 | in-view localised |")
        lines.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for row in ds["rows"]:
            for r, f in row["radii"].items():
                o = f["opposite"]
                v = f.get("in_view", {"n_queries": f["n_queries"], "recall_at_1": f["recall_at_1"],
                                      "localised_at_1": f.get("localised_at_1")})  # older results
                lines.append(f"| {row['profile']} | {row['model']} | {row['rotation']} | {r} | {f['n_queries']} | "
                             f"{_cell(f['recall_at_1'])} | {_cell(f['recall_at_5'])} | {_cell(f['recall_at_25'])} | "
                             f"{f['f1max']:.3f} | {_cell(f.get('localised_at_1'))} | {o['n_queries']} | "
                             f"{_cell(o['recall_at_1'])} | {_cell(o['recall_at_25'])} | {_cell(o.get('localised_at_1'))} | "
                             f"{v['n_queries']} | {_cell(v['recall_at_1'])} | {_cell(v.get('localised_at_1'))} |")
        if any("localised_at_1" in f for row in ds["rows"] for f in row["radii"].values()):
            from training.revisit_rerank import LOCALISED_DEG, LOCALISED_M

            lines.append("")
            lines.append(f"localised: the top-1's verified pose within {LOCALISED_M:g} m and {LOCALISED_DEG:g} deg of "
                         "the query's true pose (rows with registration), over the queries with a revisit.")
        fails = {k: v["count"] for k, v in ds.get("prepare_failures", {}).items() if v["count"]}
        if fails:
            lines.append("")
            lines.append(f"Scans `prepare` refused (counted as misses): {fails}")
        lines.append("")
    return "\n".join(lines) + "\n"


def _cell(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def plot_pr(dataset: dict, path: str | Path, radius: str = "5") -> None:
    """Precision-recall curves of one source at one radius: a panel per rotation, a line per model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    profiles = dataset["summary"]["profiles"]
    shown = "all" if len(profiles) > 1 else profiles[0]
    rows = [r for r in dataset["rows"] if r["profile"] == shown and radius in r["radii"]]
    rotations = list(dict.fromkeys(r["rotation"] for r in rows))
    fig, axes = plt.subplots(1, max(len(rotations), 1), figsize=(4.2 * max(len(rotations), 1), 4), squeeze=False)
    for ax, rot in zip(axes[0], rotations, strict=False):
        for r in rows:
            if r["rotation"] != rot:
                continue
            f = r["radii"][radius]
            ax.plot(f["pr_curve"]["recall"], f["pr_curve"]["precision"],
                    label=f"{r['model']} (F1max {f['f1max']:.2f})")
        ax.set_title(f"rotation {rot}, hit within {radius} m")
        ax.set_xlabel("recall")
        ax.set_ylabel("precision")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
