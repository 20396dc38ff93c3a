"""Training tuples and test sets as the PointNetVLAD benchmark defines them.

The protocol (``shared/docs/pointnetvlad-protocol.md``): a test run's database is all of its
submaps, its queries those inside a test region (squares of half-width 150 m, strict
inequalities); a query's true matches in another run's database lie within 25 m. Training
submaps lie outside the test regions; positives within 10 m (12.5 m in the refined setting),
negatives beyond 50 m. Runs are picked by index into the sorted list of run folders.

Simulated datasets carry their own test regions in ``dataset.json`` (squares around the
intersections that every run crosses, see :mod:`sim.synth`); they train on all runs
but the last, like the baseline setting, and test on all runs. A dataset without regions
(a converted KITTI sequence) uses every submap as a query.

Sets are JSON: no pickle. A training tuple lists its ``positives`` and its ``non_negatives``
(every submap within the negative radius, itself included); its negatives are all the others.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from datasets.errors import DatasetError
from datasets.files import atomic_dir
from datasets.layout import Submap, read_dataset_json, read_run, write_json

TRUE_MATCH_RADIUS = 25.0
POSITIVE_RADIUS = 10.0
REFINED_POSITIVE_RADIUS = 12.5
NEGATIVE_RADIUS = 50.0
BENCHMARK_HALF_WIDTH = 150.0


@dataclass(frozen=True)
class Region:
    """A square test region: a submap is inside when both offsets are strictly below ``half_width``."""

    northing: float
    easting: float
    half_width: float = BENCHMARK_HALF_WIDTH

    def contains(self, northing: np.ndarray, easting: np.ndarray) -> np.ndarray:
        h = self.half_width
        return ((northing > self.northing - h) & (northing < self.northing + h)
                & (easting > self.easting - h) & (easting < self.easting + h))


OXFORD_TEST_RUNS = (5, 6, 7, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 22, 24, 31, 32, 33, 38, 39, 43, 44)
OXFORD_REGIONS = (Region(5735712.768124, 620084.402381), Region(5735611.299219, 620540.270327),
                  Region(5735237.358209, 620543.094379), Region(5734749.303802, 619932.693364))
UNIVERSITY_REGIONS = (Region(363621.292362, 142864.19756), Region(364788.795462, 143125.746609),
                      Region(363597.507711, 144011.414174))
RESIDENTIAL_REGIONS = (Region(360895.486453, 144999.915143), Region(362357.024536, 144894.825301),
                       Region(361368.907155, 145209.663042))
INHOUSE_TEST_RUNS = {"business": range(0, 5), "residential": range(5, 10), "university": range(10, 15)}
INHOUSE_REGIONS = {"business": None, "residential": RESIDENTIAL_REGIONS, "university": UNIVERSITY_REGIONS}
OXFORD_TEST_LAYOUT = ("pointcloud_20m", "pointcloud_locations_20m.csv")
OXFORD_TRAIN_LAYOUT = ("pointcloud_20m_10overlap", "pointcloud_locations_20m_10overlap.csv")
INHOUSE_TEST_LAYOUT = ("pointcloud_25m_25", "pointcloud_centroids_25.csv")
INHOUSE_TRAIN_LAYOUT = ("pointcloud_25m_10", "pointcloud_centroids_10.csv")


def in_regions(submaps: list[Submap], regions) -> np.ndarray:
    """A bool per submap: inside any of ``regions`` (all True where ``regions`` is None)."""
    n = np.array([m.northing for m in submaps])
    e = np.array([m.easting for m in submaps])
    if regions is None:
        return np.ones(len(submaps), dtype=bool)
    inside = np.zeros(len(submaps), dtype=bool)
    for reg in regions:
        inside |= reg.contains(n, e)
    return inside


def _entry(m: Submap, root: Path) -> dict:
    out = {"run": m.run, "timestamp": m.timestamp, "file": m.path.relative_to(root).as_posix(),
           "northing": m.northing, "easting": m.easting}
    if m.heading is not None:
        out["heading"] = m.heading
    return out


def _coords(submaps: list[Submap]) -> np.ndarray:
    return np.array([[m.northing, m.easting] for m in submaps]).reshape(-1, 2)


def evaluation_sets(runs: dict[str, list[Submap]], regions, root: Path, radius: float = TRUE_MATCH_RADIUS) -> dict:
    """Database and query sets of the given test runs (in the given order).

    Returns:
        ``{"runs": [...], "database": [[entry, ...] per run], "queries": [[entry with
        "true_matches": [[database indices] per run] ...] per run]}``; a query's list for its
        own run is empty, since pairs of a run with itself are never scored.
    """
    names = list(runs)
    trees = [cKDTree(_coords(runs[r])) for r in names]
    database = [[_entry(m, root) for m in runs[r]] for r in names]
    queries = []
    for j, r in enumerate(names):
        subs = [m for m, keep in zip(runs[r], in_regions(runs[r], regions), strict=True) if keep]
        coords = _coords(subs)
        per_db = [[[] for _ in subs] if i == j or not subs else trees[i].query_ball_point(coords, radius)
                  for i in range(len(names))]
        queries.append([{**_entry(m, root), "true_matches": [sorted(int(k) for k in per_db[i][q])
                                                              for i in range(len(names))]}
                        for q, m in enumerate(subs)])
    return {"runs": names, "true_match_radius": radius, "database": database, "queries": queries}


def training_tuples(runs: dict[str, list[Submap]], regions, root: Path,
                    positive_radius: float = POSITIVE_RADIUS, negative_radius: float = NEGATIVE_RADIUS) -> dict:
    """Training tuples from the submaps of ``runs`` outside ``regions``.

    Returns:
        ``{"positive_radius", "negative_radius", "tuples": [entry with "positives" (indices
        within positive_radius, itself excluded) and "non_negatives" (indices within
        negative_radius, itself included)]}``; indices point into ``tuples``.
    """
    subs = []
    for r in runs:
        inside = in_regions(runs[r], regions) if regions is not None else np.zeros(len(runs[r]), bool)
        subs += [m for m, skip in zip(runs[r], inside, strict=True) if not skip]
    coords = _coords(subs)
    tree = cKDTree(coords)
    pos = tree.query_ball_point(coords, positive_radius) if subs else []
    near = tree.query_ball_point(coords, negative_radius) if subs else []
    tuples = [{**_entry(m, root), "positives": sorted(int(k) for k in pos[i] if k != i),
               "non_negatives": sorted(int(k) for k in near[i])} for i, m in enumerate(subs)]
    return {"positive_radius": positive_radius, "negative_radius": negative_radius, "tuples": tuples}


def _indexed_runs(folder: Path, indices, layout: tuple[str, str]) -> dict[str, list[Submap]]:
    """Runs picked by index into the sorted list of run folders of ``folder``."""
    if not folder.is_dir():
        raise DatasetError(f"{folder}: no such folder, expected the benchmark's run folders")
    all_runs = sorted(p for p in folder.iterdir() if p.is_dir())
    indices = list(indices) if indices is not None else list(range(len(all_runs)))
    if indices and max(indices) >= len(all_runs):
        raise DatasetError(f"{folder}: {len(all_runs)} run folders, the protocol picks run index "
                           f"{max(indices)} (expected at least {max(indices) + 1} runs)")
    return {all_runs[i].name: read_run(all_runs[i], *layout) for i in indices}


def benchmark_sets(root: str | Path) -> dict[str, dict]:
    """The real benchmark's sets from its folder (``oxford/`` and, if present, ``inhouse_datasets/``).

    Returns:
        name -> sets: ``test_oxford``, ``training_baseline`` and, with the in-house data,
        ``test_business``, ``test_residential``, ``test_university``, ``training_refined``.
    """
    root = Path(root)
    oxford = root / "oxford"
    inhouse = root / "inhouse_datasets"
    out = {}
    out["test_oxford"] = evaluation_sets(_indexed_runs(oxford, OXFORD_TEST_RUNS, OXFORD_TEST_LAYOUT),
                                   OXFORD_REGIONS, root)
    n_oxford = len([p for p in oxford.iterdir() if p.is_dir()])
    train_oxford = _indexed_runs(oxford, range(n_oxford - 1), OXFORD_TRAIN_LAYOUT)
    out["training_baseline"] = training_tuples(train_oxford, OXFORD_REGIONS, root)
    if inhouse.is_dir():
        for name, idx in INHOUSE_TEST_RUNS.items():
            out[f"test_{name}"] = evaluation_sets(_indexed_runs(inhouse, idx, INHOUSE_TEST_LAYOUT),
                                            INHOUSE_REGIONS[name], root)
        # the refined setting adds the residential and university runs (the business district is test only)
        train_inhouse = _indexed_runs(inhouse, range(5, 15), INHOUSE_TRAIN_LAYOUT)
        regions = OXFORD_REGIONS + RESIDENTIAL_REGIONS + UNIVERSITY_REGIONS
        out["training_refined"] = training_tuples({**train_oxford, **train_inhouse}, regions, root,
                                                  positive_radius=REFINED_POSITIVE_RADIUS)
    return out


def dataset_sets(dataset_dir: str | Path) -> dict[str, dict]:
    """Sets of one of this project's datasets (simulated or converted): ``test`` and ``training``."""
    from datasets.layout import read_runs

    dataset_dir = Path(dataset_dir)
    meta = read_dataset_json(dataset_dir) or {}
    runs = read_runs(dataset_dir)
    regions = None
    if meta.get("test_regions"):
        regions = tuple(Region(r["northing"], r["easting"], r["half_width"]) for r in meta["test_regions"])
    names = list(runs)
    train = {r: runs[r] for r in (names[:-1] if len(names) > 1 else names)}
    return {"test": evaluation_sets(runs, regions, dataset_dir),
            "training": training_tuples(train, regions, dataset_dir)}


def is_benchmark_root(path: str | Path) -> bool:
    """True for the real benchmark's folder (it holds ``oxford/``)."""
    return (Path(path) / "oxford").is_dir()


def write_sets(dataset_dir: str | Path, out_dir: str | Path | None = None, overwrite: bool = True) -> dict:
    """Compute the sets of a dataset (the real benchmark or ours) and write them as JSON.

    Args:
        dataset_dir: a benchmark root (holding ``oxford/``) or one of this project's datasets.
        out_dir: where to write ``<name>.json`` files; default ``<dataset_dir>/sets``.

    Returns:
        A summary: per set, its runs, database, query or tuple counts, and the file.
    """
    dataset_dir = Path(dataset_dir)
    sets = benchmark_sets(dataset_dir) if is_benchmark_root(dataset_dir) else dataset_sets(dataset_dir)
    out_dir = Path(out_dir) if out_dir is not None else dataset_dir / "sets"
    summary = {}
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        for name, content in sets.items():
            write_json(tmp / f"{name}.json", content)
            summary[name] = _describe(content) | {"file": str(out_dir / f"{name}.json")}
    return summary


def _describe(content: dict) -> dict:
    if "tuples" in content:
        t = content["tuples"]
        return {"tuples": len(t), "with_positives": sum(1 for x in t if x["positives"]),
                "positive_radius": content["positive_radius"]}
    queries = [q for run in content["queries"] for q in run]
    matched = sum(1 for q in queries if any(q["true_matches"]))
    return {"runs": len(content["runs"]), "database": sum(len(d) for d in content["database"]),
            "queries": len(queries), "queries_with_true_match": matched}


def read_sets(path: str | Path) -> dict:
    """Read one set file written by :func:`write_sets`."""
    import json

    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: no such set file; make it with `rpr-data sets DATASET`") from None
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}:{exc.lineno}: not valid JSON ({exc.msg})") from None
