"""The PointNetVLAD benchmark protocol (Uy and Lee, CVPR 2018), model-agnostic.

The protocol, as ``docs/pointnetvlad-protocol.md`` states it: for every ordered pair
(database run m, query run n), m != n, retrieve the 25 nearest database descriptors of each
query; queries with no database submap within 25 m are skipped; recall@N counts a query
when a true match is among its first N results (cumulative); the top-1% cut-off of a
database of D submaps is ``max(int(round(D / 100.0)), 1)`` (Python's round: halves to even).
Per pair, hits / evaluated queries x 100; the average recall@N curve is the per-pair curves
summed and divided by the number of pairs, and the average recall@1% is the mean over pairs.

Layers, from the bottom:

- :func:`pair_recall` and :func:`evaluate_runs` score plain arrays: per run, database and
  query descriptors with their (northing, easting). Retrieval is a function
  ``retrieve(db, queries, k) -> (n_queries, k) indices`` best first; :func:`euclidean_retrieval`
  is the default, :func:`retrieval_from_distance` builds one from a distance matrix, and a
  method such as Scan Context brings its own search.
- :class:`Method` pairs an ``embed(clouds (n, 4096, 3) float64) -> descriptors`` with its
  retrieval; :func:`evaluate_method` reads the submaps, rotates each one about its centroid
  by the rotation seeded by its file (``model.rotation``), embeds and scores.
- :func:`write_report` writes ``results.json``, ``results.md`` (a markdown table) and
  ``recall.png`` (recall against rotation level, one line per model).
- :func:`kitti_mini_check` is a small real-data check on the KITTI scans.

Two details the protocol leaves open, decided here: a pair whose query run has no query with
a true match is left out of the averages (the reference code would divide by zero) and
counted in ``pairs_skipped``; when D < 25, only D results exist and the curve stays flat
after N = D. As in the reference code, the top-1% test looks only at the 25 retrieved results
(it matters only for databases of more than 2,549 submaps).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from datasets.errors import DatasetError
from model.rotation import RotationSetting

log = logging.getLogger(__name__)

TOP_K = 25  # the protocol retrieves 25 results per query
MATCH_RADIUS = 25.0  # metres: a database submap this close to the query is a true match

Retrieve = Callable[[Any, Any, int], np.ndarray]
Embed = Callable[[np.ndarray], Any]


# --------------------------------------------------------------------------- core metrics


def one_percent_cutoff(database_size: int) -> int:
    """The protocol's top-1% cut-off: ``max(int(round(D / 100.0)), 1)``, halves to even.

    >>> one_percent_cutoff(250), one_percent_cutoff(350), one_percent_cutoff(50)
    (2, 4, 1)
    """
    return max(int(round(database_size / 100.0)), 1)


def true_matches(
    database_xy: np.ndarray, query_xy: np.ndarray, radius: float = MATCH_RADIUS
) -> list[np.ndarray]:
    """For each query, the indices of database submaps within ``radius`` metres (inclusive).

    Args:
        database_xy: (D, 2) northing, easting.
        query_xy: (Q, 2) northing, easting.
    """
    db = np.asarray(database_xy, dtype=np.float64).reshape(-1, 2)
    q = np.asarray(query_xy, dtype=np.float64).reshape(-1, 2)
    d2 = ((q[:, None, :] - db[None, :, :]) ** 2).sum(axis=2)
    return [np.flatnonzero(row <= radius * radius) for row in d2]


def euclidean_retrieval(database: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    """Indices of the ``k`` nearest database rows (Euclidean, exact) per query, best first.

    For unit vectors this is the same order as the largest inner product. Ties keep the
    lower index (a stable sort), so results do not depend on the platform.
    """
    db = np.asarray(database, dtype=np.float64)
    q = np.asarray(queries, dtype=np.float64)
    d2 = (q * q).sum(1)[:, None] - 2.0 * q @ db.T + (db * db).sum(1)[None, :]
    return np.argsort(d2, axis=1, kind="stable")[:, :k]


def euclidean_distance(candidates: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Euclidean distance from one descriptor to each of several: (C, ...) and (...) -> (C,)."""
    c = np.asarray(candidates, dtype=np.float64).reshape(len(candidates), -1)
    return np.linalg.norm(c - np.asarray(query, dtype=np.float64).reshape(1, -1), axis=1)


def retrieval_from_distance(distance: Callable[[Any, Any], np.ndarray]) -> Retrieve:
    """A retrieval function from ``distance(db, queries) -> (Q, D)`` (smaller is nearer)."""

    def retrieve(database: Any, queries: Any, k: int) -> np.ndarray:
        return np.argsort(np.asarray(distance(database, queries)), axis=1, kind="stable")[:, :k]

    return retrieve


@dataclass
class PairRecall:
    """One (database run, query run) pair's figures, as percentages."""

    database_run: str
    query_run: str
    recall_curve: np.ndarray  # (TOP_K,) cumulative recall@1..25, percent
    recall_one_percent: float
    n_evaluated: int
    cutoff: int


def pair_recall(
    database: Any,
    database_xy: np.ndarray,
    queries: Any,
    query_xy: np.ndarray,
    retrieve: Retrieve = euclidean_retrieval,
    k: int = TOP_K,
    radius: float = MATCH_RADIUS,
    names: tuple[str, str] = ("db", "query"),
) -> PairRecall | None:
    """Score one ordered pair; None when no query has a true match (nothing to evaluate).

    Args:
        database, queries: descriptors, anything ``retrieve`` accepts (row i = submap i).
        database_xy, query_xy: (D, 2) and (Q, 2) northing, easting.
        retrieve: ``(database, queries, k) -> (Q, k)`` indices, best first.
    """
    matches = true_matches(database_xy, query_xy, radius)
    evaluated = [i for i, m in enumerate(matches) if len(m)]
    if not evaluated:
        return None
    d = len(database_xy)
    cutoff = one_percent_cutoff(d)
    kk = min(k, d)
    sub_queries = _take(queries, evaluated)
    found = np.asarray(retrieve(database, sub_queries, kk))
    if found.shape != (len(evaluated), kk):
        raise ValueError(f"retrieve must return ({len(evaluated)}, {kk}) indices, got {found.shape}")
    first_hit = np.zeros(k, dtype=np.int64)  # queries whose first true match is at rank j
    one_pct = 0
    for row, qi in zip(found, evaluated, strict=True):
        is_true = np.isin(row, matches[qi])
        if is_true.any():
            first_hit[int(np.argmax(is_true))] += 1
        if is_true[:cutoff].any():
            one_pct += 1
    n = len(evaluated)
    return PairRecall(
        database_run=names[0],
        query_run=names[1],
        recall_curve=np.cumsum(first_hit) / n * 100.0,
        recall_one_percent=one_pct / n * 100.0,
        n_evaluated=n,
        cutoff=cutoff,
    )


@dataclass
class RunDescriptors:
    """One run's descriptors and positions: its database and its queries."""

    name: str
    database: Any  # (D, ...) descriptors
    database_xy: np.ndarray  # (D, 2)
    queries: Any  # (Q, ...) descriptors
    query_xy: np.ndarray  # (Q, 2)


@dataclass
class Recall:
    """Average figures over all ordered pairs of runs."""

    recall_curve: np.ndarray  # (TOP_K,) average recall@1..25, percent
    recall_one_percent: float
    pairs: list[PairRecall] = field(default_factory=list)
    pairs_skipped: int = 0

    @property
    def recall_at_1(self) -> float:
        return float(self.recall_curve[0])

    def to_dict(self) -> dict:
        return {
            "recall_at_1": round(self.recall_at_1, 4),
            "recall_at_1pct": round(float(self.recall_one_percent), 4),
            "recall_curve": [round(float(v), 4) for v in self.recall_curve],
            "n_pairs": len(self.pairs),
            "pairs_skipped": self.pairs_skipped,
            "n_queries_evaluated": int(sum(p.n_evaluated for p in self.pairs)),
        }


def evaluate_runs(
    runs: Sequence[RunDescriptors],
    retrieve: Retrieve = euclidean_retrieval,
    k: int = TOP_K,
    radius: float = MATCH_RADIUS,
) -> Recall:
    """Average recall over every ordered pair (database run m, query run n), m != n.

    Raises:
        DatasetError: fewer than two runs, or no pair with a query that has a true match.
    """
    if len(runs) < 2:
        raise DatasetError(f"the protocol needs at least 2 runs, found {len(runs)}")
    pairs, skipped = [], 0
    for m in runs:
        for n in runs:
            if m is n:
                continue
            p = pair_recall(m.database, m.database_xy, n.queries, n.query_xy, retrieve, k,
                            radius, names=(m.name, n.name))
            if p is None:
                skipped += 1
                log.warning("pair (db %s, queries %s): no query has a true match; left out",
                            m.name, n.name)
            else:
                pairs.append(p)
    if not pairs:
        raise DatasetError(
            f"no pair of the {len(runs)} runs has a query with a database submap within "
            f"{radius} m; expected overlapping runs"
        )
    curve = np.sum([p.recall_curve for p in pairs], axis=0) / len(pairs)
    one_pct = float(np.mean([p.recall_one_percent for p in pairs]))
    return Recall(curve, one_pct, pairs, skipped)


def _take(descriptors: Any, rows: Sequence[int]) -> Any:
    if isinstance(descriptors, np.ndarray):
        return descriptors[np.asarray(rows, dtype=np.int64)]
    return [descriptors[i] for i in rows]


# --------------------------------------------------------------------------- methods


@dataclass
class Method:
    """A model under evaluation: how it embeds clouds and how its descriptors are searched.

    Attributes:
        name: shown in tables and plots.
        embed: ``(n, 4096, 3) float64 -> (n, ...)`` descriptors.
        retrieve: ``(db, queries, k) -> (Q, k)`` indices; Euclidean by default.
        info: anything worth recording beside the figures (weights digest, config).
        batch_size: clouds per ``embed`` call, to bound memory.
        distance: ``(candidates (C, ...), query (...)) -> (C,)`` in the order ``retrieve``
            ranks by; thresholds the top-1 answer in the revisit protocol's precision-recall
            curve. None: Euclidean.
    """

    name: str
    embed: Embed
    retrieve: Retrieve = euclidean_retrieval
    info: dict = field(default_factory=dict)
    batch_size: int = 32
    distance: Callable[[Any, Any], np.ndarray] | None = None

    def embed_all(self, clouds: Sequence[np.ndarray]) -> np.ndarray:
        out = [
            np.asarray(self.embed(np.stack(clouds[i : i + self.batch_size])))
            for i in range(0, len(clouds), self.batch_size)
        ]
        return np.concatenate(out, axis=0)


@dataclass
class EvalRun:
    """One run's test clouds: database and query clouds, their file keys and positions."""

    name: str
    database: list[np.ndarray]
    database_keys: list[str]
    database_xy: np.ndarray
    queries: list[np.ndarray]
    query_keys: list[str]
    query_xy: np.ndarray


def _rotated(clouds: list[np.ndarray], keys: list[str], setting: RotationSetting,
             seed: int) -> list[np.ndarray]:
    return [setting.apply(c, key, seed) for c, key in zip(clouds, keys, strict=True)]


def evaluate_method(
    method: Method,
    runs: Sequence[EvalRun],
    setting: RotationSetting | str = "none",
    seed: int = 0,
) -> tuple[Recall, float]:
    """Rotate every cloud by its file's seeded rotation, embed, score; (recall, seconds).

    Each database and query cloud is rotated independently (about its centroid); a cloud that
    is both a database and a query submap gets the same rotation in both roles.
    """
    if isinstance(setting, str):
        setting = RotationSetting.parse(setting)
    t0 = time.perf_counter()
    described = []
    for run in runs:
        # a query submap that is also in the database (the benchmark's case) is embedded once
        keys = list(dict.fromkeys(run.database_keys + run.query_keys))
        by_key = dict(zip(run.database_keys + run.query_keys, run.database + run.queries,
                          strict=True))
        emb = method.embed_all(_rotated([by_key[k] for k in keys], keys, setting, seed))
        row = {k: i for i, k in enumerate(keys)}
        db = emb[[row[k] for k in run.database_keys]]
        q = emb[[row[k] for k in run.query_keys]]
        described.append(RunDescriptors(run.name, db, run.database_xy, q, run.query_xy))
    recall = evaluate_runs(described, method.retrieve)
    seconds = time.perf_counter() - t0
    log.info("%s, rotation %s: recall@1 %.2f, recall@1%% %.2f (%d pairs, %.1f s)", method.name,
             setting.label, recall.recall_at_1, recall.recall_one_percent, len(recall.pairs),
             seconds)
    return recall, seconds


def evaluate_settings(
    methods: Sequence[Method],
    runs: Sequence[EvalRun],
    settings: Sequence[str],
    seed: int = 0,
) -> dict:
    """Every method under every rotation setting, as the ``models`` part of results.json."""
    out: dict = {}
    for method in methods:
        entry = out.setdefault(method.name, {"info": method.info, "settings": {}})
        for text in settings:
            setting = RotationSetting.parse(text)
            recall, seconds = evaluate_method(method, runs, setting, seed)
            entry["settings"][setting.label] = {**recall.to_dict(), "seconds": round(seconds, 2)}
    return out


# --------------------------------------------------------------------------- data


def runs_from_sets(sets: dict, root: str | Path) -> list[EvalRun]:
    """The test runs of an evaluation-sets dict of ``datasets.sets``, clouds read into memory.

    Args:
        sets: ``{"runs", "database": [[entry] per run], "queries": [[entry] per run]}``, each
            entry with ``run``, ``timestamp``, ``file`` (relative to ``root``), ``northing``,
            ``easting``. True matches are recomputed here from the positions (25 m).
        root: the folder the entries' files are relative to.
    """
    from datasets.layout import load_submap

    root = Path(root)
    cache: dict[str, np.ndarray] = {}

    def cloud(e: dict) -> np.ndarray:
        if e["file"] not in cache:
            cache[e["file"]] = load_submap(root / e["file"])
        return cache[e["file"]]

    def xy(entries: list[dict]) -> np.ndarray:
        return np.array([[e["northing"], e["easting"]] for e in entries]).reshape(-1, 2)

    out = []
    for name, db, qs in zip(sets["runs"], sets["database"], sets["queries"], strict=True):
        out.append(EvalRun(
            name=name,
            database=[cloud(e) for e in db],
            database_keys=[f"{e['run']}/{e['timestamp']}" for e in db],
            database_xy=xy(db),
            queries=[cloud(e) for e in qs],
            query_keys=[f"{e['run']}/{e['timestamp']}" for e in qs],
            query_xy=xy(qs),
        ))
    if len(out) < 2:
        raise DatasetError(f"{root}: expected at least 2 test runs, found {len(out)}")
    return out


def load_eval_runs(dataset_dir: str | Path) -> dict[str, list[EvalRun]]:
    """The test sets of a dataset folder: ``{set name: runs}``.

    One of this project's datasets gives ``{"test": runs}`` (test regions from its
    ``dataset.json``); the real benchmark's folder (holding ``oxford/``) gives ``test_oxford``
    and, with the in-house data, ``test_business``, ``test_residential``, ``test_university``.
    Sets come from ``datasets.sets``, which follows the protocol's run indices and regions.
    """
    from datasets import sets

    dataset_dir = Path(dataset_dir)
    if sets.is_benchmark_root(dataset_dir):
        found = sets.benchmark_sets(dataset_dir)
        return {k: runs_from_sets(v, dataset_dir) for k, v in found.items() if k.startswith("test")}
    return {"test": runs_from_sets(sets.dataset_sets(dataset_dir)["test"], dataset_dir)}


# --------------------------------------------------------------------------- report


def _x_of(label: str) -> float | None:
    s = RotationSetting.parse(label)
    return {"none": 0.0, "yaw": s.max_deg}.get(s.kind)


def markdown_table(models: dict) -> str:
    """Models x rotation settings, each cell ``recall@1 / recall@1%``."""
    labels: list[str] = []
    for entry in models.values():
        for label in entry["settings"]:
            if label not in labels:
                labels.append(label)
    order = {"none": -1.0}
    labels.sort(key=lambda lb: (lb == "so3", order.get(lb, _x_of(lb) or 0.0)))
    head = "| model | " + " | ".join(labels) + " |"
    rule = "|---|" + "---|" * len(labels)
    rows = [head, rule]
    for name, entry in models.items():
        cells = []
        for label in labels:
            r = entry["settings"].get(label)
            cells.append(f"{r['recall_at_1']:.1f} / {r['recall_at_1pct']:.1f}" if r else "-")
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n\nEach cell: average recall@1 / average recall@1% (percent).\n"


def plot_recall(models: dict, path: str | Path) -> None:
    """Recall@1% and recall@1 against the rotation level, one line per model."""
    import matplotlib

    matplotlib.use("Agg")  # files only: no display on servers
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    so3_x = 210.0  # SO(3) sits right of the yaw sweep, on its own tick
    for key, ax, title in (("recall_at_1pct", axes[0], "average recall@1%"),
                           ("recall_at_1", axes[1], "average recall@1")):
        for name, entry in models.items():
            pts = sorted((_x_of(lb), r[key]) for lb, r in entry["settings"].items()
                         if _x_of(lb) is not None)
            line = None
            if pts:
                (line,) = ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=name)
            if "so3" in entry["settings"]:
                color = line.get_color() if line is not None else None
                ax.plot([so3_x], [entry["settings"]["so3"][key]], marker="*", markersize=12,
                        linestyle="none", color=color, label=None if line else name)
        ax.set_xticks([0, 30, 60, 90, 120, 150, 180, so3_x],
                      ["0", "30", "60", "90", "120", "150", "180", "SO(3)"])
        ax.set_xlabel("maximum yaw rotation (degrees), then full SO(3)")
        ax.set_ylabel("percent")
        ax.set_ylim(0, 100)
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(results: dict, out_dir: str | Path, merge: bool = True) -> dict:
    """Write ``results.json``, ``results.md`` and ``recall.png`` under ``out_dir``.

    With ``merge``, models and settings already in ``out_dir/results.json`` are kept unless
    re-measured, so separate runs (one per model) build one table and one plot.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "results.json"
    if merge and path.exists():
        old = json.loads(path.read_text())
        for name, entry in results.get("models", {}).items():
            kept = old.setdefault("models", {}).setdefault(name, {"info": {}, "settings": {}})
            kept["info"] = entry.get("info", kept.get("info", {}))
            kept["settings"].update(entry["settings"])
        for name, entry in results.get("kitti_mini", {}).items():
            old.setdefault("kitti_mini", {}).setdefault(name, {}).update(entry)
        for key in ("dataset", "protocol", "seed"):
            if key in results:
                old[key] = results[key]
        results = old
    path.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    md = "# Place recognition under rotation\n\n"
    if results.get("dataset"):
        md += f"Dataset: `{results['dataset']}`\n\n"
    if results.get("models"):
        md += markdown_table(results["models"])
    if results.get("kitti_mini"):
        md += ("\n## KITTI mini check\n\nEven frames of each sequence are the database, odd "
               "frames (rotated) the queries; recall@1 is the share of queries whose nearest "
               "database frame is from their own sequence.\n\n")
        md += "| model | rotation | recall@1 | queries |\n|---|---|---|---|\n"
        for name, by_rot in results["kitti_mini"].items():
            for label, r in by_rot.items():
                md += f"| {name} | {label} | {r['recall_at_1']:.1f} | {r['n_queries']} |\n"
    (out_dir / "results.md").write_text(md)
    if results.get("models"):
        plot_recall(results["models"], out_dir / "recall.png")
    return results


# --------------------------------------------------------------------------- KITTI check


def load_kitti_mini(kitti_root: str | Path, frames: int = 10) -> dict[str, list[np.ndarray]]:
    """Prepared (4096, 3) clouds of ``sequences/SS/velodyne/00000F.bin``, per sequence.

    Raises:
        DatasetError: no sequence folder with scans under ``kitti_root``.
    """
    from model.io import read_scan
    from model.preprocess import prepare

    root = Path(kitti_root)
    seqs = sorted(p for p in (root / "sequences").glob("*") if (p / "velodyne").is_dir())
    out = {}
    for seq in seqs:
        files = sorted((seq / "velodyne").glob("*.bin"))[:frames]
        if files:
            out[seq.name] = [prepare(read_scan(f, "kitti")) for f in files]
    if not out:
        raise DatasetError(f"{root}: expected sequences/SS/velodyne/*.bin, found none")
    return out


def kitti_mini_check(
    embed: Embed,
    kitti_root: str | Path | dict,
    retrieve: Retrieve = euclidean_retrieval,
    rotation: str = "so3",
    seed: int = 0,
) -> dict:
    """Even frames of each sequence as database, odd frames, rotated, as queries.

    Each sequence is one place: a query is found when its top-1 database frame comes from its
    own sequence. The clouds are rotated after preparation (about their centroid, as the
    benchmark's submaps are), each by the rotation seeded by ``"kitti/SS/F"``.

    Args:
        embed: ``(n, 4096, 3) float64 -> descriptors``.
        kitti_root: the ``kitti-mini`` folder, or the dict :func:`load_kitti_mini` returns
            (to prepare the scans once for several models).
        retrieve: as in :func:`pair_recall`.
        rotation: the queries' rotation setting (``none``, ``yaw:DEG``, ``so3``).

    Returns:
        ``{"recall_at_1", "n_queries", "n_database", "rotation", "per_sequence"}``.
    """
    clouds = kitti_root if isinstance(kitti_root, dict) else load_kitti_mini(kitti_root)
    setting = RotationSetting.parse(rotation)
    db, db_seq, qs, q_seq = [], [], [], []
    for seq, frames in sorted(clouds.items()):
        for f, c in enumerate(frames):
            if f % 2 == 0:
                db.append(c)
                db_seq.append(seq)
            else:
                qs.append(setting.apply(c, f"kitti/{seq}/{f}", seed))
                q_seq.append(seq)
    if not db or not qs:
        raise DatasetError("the KITTI check needs even and odd frames, found too few frames")
    method = Method("kitti", embed, retrieve)
    top1 = np.asarray(retrieve(method.embed_all(db), method.embed_all(qs), 1))[:, 0]
    hit = np.array([db_seq[j] == s for j, s in zip(top1, q_seq, strict=True)])
    per_seq = {s: float(hit[np.array(q_seq) == s].mean() * 100.0) for s in sorted(set(q_seq))}
    return {
        "recall_at_1": float(hit.mean() * 100.0),
        "n_queries": len(qs),
        "n_database": len(db),
        "rotation": setting.label,
        "per_sequence": per_seq,
    }
