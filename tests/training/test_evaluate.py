import json
from pathlib import Path

import numpy as np
import pytest

from datasets.errors import DatasetError
from training.evaluate import (
    EvalRun,
    Method,
    RunDescriptors,
    euclidean_retrieval,
    evaluate_method,
    evaluate_runs,
    kitti_mini_check,
    load_kitti_mini,
    markdown_table,
    one_percent_cutoff,
    pair_recall,
    retrieval_from_distance,
    true_matches,
    write_report,
)

KITTI = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "kitti-mini"


def _xy(*northings):
    return np.array([[n, 0.0] for n in northings])


def _tiny_runs():
    """Two runs with 1-D descriptors whose rankings are worked out by hand below."""
    a = RunDescriptors(
        "A",
        database=np.array([[0.0], [1.0], [2.0], [3.0], [4.0]]),
        database_xy=_xy(0, 100, 200, 300, 400),
        queries=np.array([[0.0], [3.0]]),
        query_xy=_xy(0, 300),
    )
    b = RunDescriptors(
        "B",
        database=np.array([[0.1], [0.9], [7.0], [3.6]]),
        database_xy=_xy(10, 190, 1000, 305),
        queries=np.array([[0.1], [0.9], [7.0], [3.6]]),
        query_xy=_xy(10, 190, 1000, 305),
    )
    return a, b


def test_cutoff_rounds_halves_to_even():
    assert one_percent_cutoff(250) == 2  # round(2.5) = 2
    assert one_percent_cutoff(350) == 4  # round(3.5) = 4
    assert one_percent_cutoff(50) == 1  # round(0.5) = 0, then max with 1
    assert one_percent_cutoff(149) == 1
    assert one_percent_cutoff(151) == 2
    assert one_percent_cutoff(1) == 1
    assert one_percent_cutoff(400) == 4


def test_true_matches_within_25m_inclusive():
    m = true_matches(_xy(0, 25, 25.001, 60), _xy(0, 1000))
    assert m[0].tolist() == [0, 1]
    assert m[1].tolist() == []


def test_pair_recall_by_hand():
    a, b = _tiny_runs()
    # queries of B against A's database: B0 (x=10, desc .1) -> A0 first (hit at 1);
    # B1 (x=190, desc .9) -> A1 (.1), A0 (.9), A2 (1.1): true A2 at rank 3;
    # B2 (x=1000) has no true match and is skipped; B3 (x=305, desc 3.6) -> A4, A3: rank 2.
    p = pair_recall(a.database, a.database_xy, b.queries, b.query_xy, names=("A", "B"))
    assert p.n_evaluated == 3
    assert p.cutoff == 1
    assert np.allclose(p.recall_curve[:4], [100 / 3, 200 / 3, 100, 100])
    assert np.allclose(p.recall_curve[4:], 100)
    assert len(p.recall_curve) == 25
    assert np.isclose(p.recall_one_percent, 100 / 3)
    # A's queries against B's database: both hit at rank 1
    p2 = pair_recall(b.database, b.database_xy, a.queries, a.query_xy)
    assert p2.n_evaluated == 2
    assert np.allclose(p2.recall_curve, 100) and p2.recall_one_percent == 100


def test_average_over_pairs_by_hand():
    a, b = _tiny_runs()
    r = evaluate_runs([a, b])
    assert len(r.pairs) == 2 and r.pairs_skipped == 0
    assert np.isclose(r.recall_at_1, (100 / 3 + 100) / 2)
    assert np.isclose(r.recall_curve[1], (200 / 3 + 100) / 2)
    assert np.allclose(r.recall_curve[2:], 100)
    assert np.isclose(r.recall_one_percent, (100 / 3 + 100) / 2)
    d = r.to_dict()
    assert d["n_queries_evaluated"] == 5 and d["n_pairs"] == 2


def test_average_is_over_pairs_not_queries():
    # pair 1 has 1 query (a miss), pair 2 has 3 queries (all hits): mean over pairs is 50,
    # a mean over queries would be 75.
    a = RunDescriptors("A", np.array([[0.0], [5.0]]), _xy(0, 500), np.array([[4.9]]), _xy(0))
    b = RunDescriptors("B", np.array([[0.0], [5.0]]), _xy(0, 500),
                       np.array([[0.1], [0.2], [4.8]]), _xy(0, 5, 500))
    r = evaluate_runs([a, b])
    assert np.isclose(r.recall_at_1, 50.0)


def _fixed_ranking(ranking):
    def retrieve(db, q, k):
        return np.tile(np.asarray(ranking[:k]), (len(q), 1))

    return retrieve


@pytest.mark.parametrize(
    "size, rank_of_match, counted",
    [(250, 1, True), (250, 2, False), (350, 3, True), (350, 4, False), (50, 0, True),
     (50, 1, False)],
)
def test_one_percent_uses_the_rounded_cutoff(size, rank_of_match, counted):
    db_xy = np.array([[1e4 + 100.0 * i, 0.0] for i in range(size)])
    db_xy[7] = [0.0, 0.0]  # the only true match of a query at the origin
    others = [i for i in range(size) if i != 7]
    ranking = others[:rank_of_match] + [7] + others[rank_of_match:]
    p = pair_recall(np.zeros((size, 1)), db_xy, np.zeros((1, 1)), _xy(0),
                    retrieve=_fixed_ranking(ranking))
    assert p.recall_one_percent == (100.0 if counted else 0.0)
    assert p.recall_curve[rank_of_match] == 100.0
    assert rank_of_match == 0 or p.recall_curve[rank_of_match - 1] == 0.0


def test_pairs_without_evaluable_queries_are_left_out():
    a, b = _tiny_runs()
    far = RunDescriptors("C", np.array([[0.0]]), _xy(5000), np.array([[0.0]]), _xy(5000))
    r = evaluate_runs([a, b, far])
    assert r.pairs_skipped == 4  # C against A and B, and A and B against C
    assert np.isclose(r.recall_at_1, (100 / 3 + 100) / 2)


def test_errors_name_what_was_expected():
    a, _ = _tiny_runs()
    with pytest.raises(DatasetError, match="at least 2 runs"):
        evaluate_runs([a])
    far = RunDescriptors("C", np.array([[0.0]]), _xy(5000), np.array([[0.0]]), _xy(5000))
    with pytest.raises(DatasetError, match="within"):
        evaluate_runs([a, far])


def test_distance_and_custom_retrieval_agree_with_euclidean():
    rng = np.random.default_rng(0)
    db, q = rng.normal(size=(40, 8)), rng.normal(size=(10, 8))
    by_dist = retrieval_from_distance(
        lambda d, x: np.linalg.norm(x[:, None] - d[None], axis=2))
    assert np.array_equal(by_dist(db, q, 25), euclidean_retrieval(db, q, 25))


def _blob_cloud(rng, n=512):
    centres = rng.uniform(-0.6, 0.6, size=(6, 3))
    pts = centres[rng.integers(0, 6, n)] + rng.normal(scale=0.05, size=(n, 3))
    pts -= pts.mean(axis=0)
    return pts / np.linalg.norm(pts, axis=1).max()


def _radial_histogram(clouds):
    """A rotation-invariant toy descriptor: the histogram of distances to the centroid."""
    out = []
    for c in clouds:
        r = np.linalg.norm(c - c.mean(axis=0), axis=1)
        h = np.histogram(r, bins=32, range=(0, 1))[0].astype(np.float32)
        out.append(h / np.linalg.norm(h))
    return np.stack(out)


def _raw_coordinates(clouds):
    """A toy descriptor that changes with rotation: the first 64 points' coordinates."""
    out = []
    for c in clouds:
        v = c[:64].ravel().astype(np.float32)
        out.append(v / np.linalg.norm(v))
    return np.stack(out)


def _sim_runs(n_places=12, n_runs=3, seed=0):
    rng = np.random.default_rng(seed)
    places = [_blob_cloud(rng) for _ in range(n_places)]
    runs = []
    for r in range(n_runs):
        clouds = [p + rng.normal(scale=0.004, size=p.shape) for p in places]
        xy = np.array([[100.0 * i + r, 0.0] for i in range(n_places)])
        keys = [f"run{r}/{i}" for i in range(n_places)]
        runs.append(EvalRun(f"run{r}", clouds, keys, xy, clouds, keys, xy))
    return runs


def test_rotated_settings_leave_an_invariant_model_unchanged():
    runs = _sim_runs()
    inv = Method("inv", _radial_histogram)
    none, _ = evaluate_method(inv, runs, "none")
    so3, _ = evaluate_method(inv, runs, "so3")
    assert none.recall_at_1 > 90
    assert np.isclose(so3.recall_at_1, none.recall_at_1)
    raw = Method("raw", _raw_coordinates)
    raw_none, _ = evaluate_method(raw, runs, "none")
    raw_so3, _ = evaluate_method(raw, runs, "so3")
    assert raw_none.recall_at_1 > 90 and raw_so3.recall_at_1 < 50


def test_report_files_and_merge(tmp_path):
    runs = _sim_runs(n_places=6, n_runs=2)
    from training.evaluate import evaluate_settings

    res = evaluate_settings([Method("inv", _radial_histogram)], runs, ["none", "yaw:90", "so3"])
    write_report({"models": res, "dataset": "sim"}, tmp_path)
    res2 = evaluate_settings([Method("raw", _raw_coordinates)], runs, ["none", "so3"])
    merged = write_report({"models": res2}, tmp_path)
    assert set(merged["models"]) == {"inv", "raw"}
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert set(on_disk["models"]["inv"]["settings"]) == {"none", "yaw:90", "so3"}
    md = (tmp_path / "results.md").read_text()
    assert "| model | none | yaw:90 | so3 |" in md
    assert "| raw |" in md and " - |" in md  # raw has no yaw:90 cell
    png = (tmp_path / "recall.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


def test_markdown_cells():
    models = {"m": {"settings": {"none": {"recall_at_1": 81.04, "recall_at_1pct": 92.2}}}}
    assert "| m | 81.0 / 92.2 |" in markdown_table(models)


def test_kitti_check_on_constructed_sequences():
    rng = np.random.default_rng(3)
    seqs = {f"{s:02d}": [] for s in range(4)}
    for s in seqs:
        base = _blob_cloud(rng)
        seqs[s] = [base + rng.normal(scale=0.004, size=base.shape) for _ in range(6)]
    r = kitti_mini_check(_radial_histogram, seqs, rotation="so3")
    assert r["n_queries"] == 12 and r["n_database"] == 12
    assert r["recall_at_1"] == 100.0
    r_raw = kitti_mini_check(_raw_coordinates, seqs, rotation="so3")
    assert r_raw["recall_at_1"] < 100.0


@pytest.mark.skipif(not KITTI.is_dir(), reason=f"real KITTI scans not found at {KITTI}")
def test_kitti_check_on_real_scans():
    clouds = load_kitti_mini(KITTI)
    assert sorted(clouds) == ["00", "01", "02", "03", "04", "05"]
    assert all(len(v) == 10 and v[0].shape == (4096, 3) for v in clouds.values())
    none = kitti_mini_check(_radial_histogram, clouds, rotation="none")
    so3 = kitti_mini_check(_radial_histogram, clouds, rotation="so3")
    assert none["n_queries"] == 30
    assert so3["recall_at_1"] == none["recall_at_1"]  # an invariant descriptor ignores rotation
    assert none["recall_at_1"] > 100 / 6  # better than guessing a sequence


def _write_dataset(root: Path, n_runs=3, n_places=8, seed=0) -> Path:
    """A PointNetVLAD-layout folder: runs that revisit the same places, 50 m apart."""
    from datasets.layout import write_locations

    rng = np.random.default_rng(seed)
    places = [_blob_cloud(rng, 4096) for _ in range(n_places)]
    for r in range(n_runs):
        run = root / f"run_{r}"
        (run / "pointcloud_20m").mkdir(parents=True)
        rows = []
        for i, p in enumerate(places):
            ts = 1000 * r + i
            cloud = p + rng.normal(scale=0.003, size=p.shape)
            cloud -= cloud.mean(axis=0)
            cloud /= np.linalg.norm(cloud, axis=1).max() * 1.001
            cloud.astype("<f8").tofile(run / "pointcloud_20m" / f"{ts}.bin")
            rows.append((ts, 50.0 * i + r, 0.0, None))
        write_locations(run / "pointcloud_locations_20m.csv", rows)
    # one test region holding places 0-3 (northing 0 to 152 m): only they are queries
    region = {"northing": 75.0, "easting": 0.0, "half_width": 100.0}
    (root / "dataset.json").write_text(json.dumps({"test_regions": [region]}))
    return root


def test_cli_writes_the_report(tmp_path, capsys):
    from training.evaluate_cli import main

    data = _write_dataset(tmp_path / "data")
    out = tmp_path / "out"
    rc = main(["--data", str(data), "--model", "scancontext",
               "--rotation", "none,yaw:90", "--rotation", "so3", "--out", str(out)])
    assert rc == 0
    # a second call adds its model to the same report
    assert main(["--data", str(data), "--model", "pointnetvlad", "--rotation", "none",
                 "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    sc = res["models"]["scancontext"]["settings"]
    assert set(sc) == {"none", "yaw:90", "so3"}
    assert sc["none"]["n_pairs"] == 6 and sc["none"]["n_queries_evaluated"] == 6 * 4
    assert sc["none"]["recall_at_1"] == 100.0 and sc["yaw:90"]["recall_at_1"] > 80.0
    assert "pointnetvlad" in res["models"]
    assert (out / "recall.png").is_file()
    assert "| scancontext |" in capsys.readouterr().out


def test_cli_evaluates_extra_weights_beside_the_models_on_the_pointnetvlad_protocol(tmp_path):
    """``--extra-weights`` adds RPR-Net with those weights as ``rprnet-<stem>`` (it was once
    read by the revisit protocol only, and silently left out here)."""
    from model.encoder import DEFAULT_WEIGHTS
    from training.evaluate_cli import main

    data = _write_dataset(tmp_path / "data")
    out = tmp_path / "out"
    assert main(["--data", str(data), "--model", "scancontext", "--extra-weights", str(DEFAULT_WEIGHTS),
                 "--rotation", "none", "--out", str(out)]) == 0
    models = json.loads((out / "results.json").read_text())["models"]
    assert set(models) == {"scancontext", f"rprnet-{DEFAULT_WEIGHTS.stem}"}
    assert models[f"rprnet-{DEFAULT_WEIGHTS.stem}"]["settings"]["none"]["n_queries_evaluated"] == 6 * 4


def test_cli_refuses_bad_arguments(tmp_path, capsys):
    from training.evaluate_cli import expand_rotations, main

    assert main(["--data", str(tmp_path), "--model", "minkloc", "--out", str(tmp_path)]) == 8  # config
    assert "found 'minkloc'" in capsys.readouterr().err
    assert main(["--data", str(tmp_path), "--rotation", "yaw:400", "--out", str(tmp_path)]) == 8
    assert "yaw:400" in capsys.readouterr().err
    assert main(["--data", str(tmp_path / "none"), "--model", "scancontext",
                 "--out", str(tmp_path)]) == 4  # dataset
    assert "[dataset]" in capsys.readouterr().err
    assert expand_rotations(["sweep", "so3"]) == ["none", "yaw:30", "yaw:60", "yaw:90",
                                                  "yaw:120", "yaw:150", "yaw:180", "so3"]
