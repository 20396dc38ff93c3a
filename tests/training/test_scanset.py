"""Training on scans: the scan set cache equals what it caches, pairs by distance, and trains."""

import json
import shutil

import numpy as np
import pytest
import torch

from datasets.errors import DatasetError
from model.geometry import neighbourhoods
from model.network import NetworkConfig, RPRNet
from model.preprocess import prepare
from model.sensors import prepare_config
from training.revisit import load_scans
from training.scanset import ScanSet, ScanTrainingSet, build_scanset, scan_recall
from training.train import Trainer, config_from_dict

TINY_NET = {"n_points": 1024, "n_seeds": 128, "k": 16, "channels": 16, "hidden": 4, "rif_hidden": 8,
            "attention_reduction": 4}
NET = NetworkConfig(**TINY_NET)


@pytest.fixture(scope="module")
def scanset(small_town, tmp_path_factory):
    out = tmp_path_factory.mktemp("scanset") / "set"
    summary = build_scanset([small_town], out, variants=2, n_points=NET.n_points, n_seeds=NET.n_seeds, k=NET.k,
                            progress=False)
    return out, summary


def test_variant_zero_is_the_scan_prepared_as_its_sensor_would_and_neighbourhoods_match(small_town, scanset):
    out, summary = scanset
    ss = ScanSet.open(out)
    assert summary["scans"] == len(ss) > 4 and ss.variants == 2
    scans = {s.key: s for s in load_scans(small_town)}
    for i in (0, len(ss) // 2, len(ss) - 1):
        scan = scans[ss.table[i]["key"]]
        expected = prepare(scan.read(), prepare_config(scan.profile, n_points=NET.n_points))
        np.testing.assert_allclose(ss.clouds[i, 0], expected, atol=1e-6)
        g = neighbourhoods(np.asarray(ss.clouds[i, 0], np.float64), NET.n_seeds, NET.k)
        # the cached indices are those of the float64 cloud; float32 storage may flip exact ties only
        assert (ss.seeds[i, 0] == g.seeds).mean() > 0.99
        assert (ss.to_cloud[i, 0] == g.to_cloud).mean() > 0.99
        # variant 1 is a rotated, gravity-unknown preparation: a different selection of points
        assert not np.allclose(ss.clouds[i, 1], ss.clouds[i, 0])


def test_workers_give_the_same_bytes(small_town, scanset, tmp_path):
    out, _ = scanset
    other = tmp_path / "two"
    build_scanset([small_town], other, variants=2, n_points=NET.n_points, n_seeds=NET.n_seeds, k=NET.k,
                  progress=False, workers=2)
    for name in ("clouds", "seeds", "to_cloud", "to_seeds", "valid"):
        assert np.array_equal(np.load(out / f"{name}.npy"), np.load(other / f"{name}.npy")), name


def test_pairs_are_within_the_radii_of_the_same_frame(scanset):
    out, _ = scanset
    ts = ScanTrainingSet.open(out, pos_radius=15.0, neg_radius=40.0)
    pos = ts.scans.positions
    for i in range(len(ts)):
        if len(ts.positives[i]):
            assert i not in ts.positives[i]
            assert (np.linalg.norm(pos[ts.positives[i]] - pos[i], axis=1) <= 15.0).all()
        others = np.setdiff1d(np.arange(len(ts)), ts.non_negatives[i])
        assert (np.linalg.norm(pos[others] - pos[i], axis=1) > 40.0).all()
    batches = ts.batches(8, 3, np.random.default_rng(0))
    for b in batches:
        assert len(set(b)) == len(b) and len({ts.scans.frames[i] for i in b}) == 1
        for a, p in zip(b[::2], b[1::2], strict=True):
            assert p in ts.positives[a]


def test_cached_inputs_give_the_descriptors_of_a_plain_forward(scanset):
    out, _ = scanset
    ts = ScanTrainingSet.open(out, pos_radius=15.0, neg_radius=40.0)
    torch.manual_seed(0)
    model = RPRNet(NET).eval()
    clouds, geometry = ts.inputs([0, 1, 2], np.random.default_rng(0))
    with torch.no_grad():
        cached = model(torch.from_numpy(clouds), geometry)
        plain = model(torch.from_numpy(clouds))
    assert torch.allclose(cached, plain, atol=1e-4)


def test_errors_are_named(tmp_path, scanset, small_town):
    with pytest.raises(DatasetError, match="not a scan set"):
        ScanSet.open(tmp_path)
    with pytest.raises(DatasetError, match="pos_radius < neg_radius"):
        ScanTrainingSet.open(scanset[0], pos_radius=30.0, neg_radius=20.0)
    lonely = tmp_path / "lonely"  # scans 100 m apart: nobody has a positive
    shutil.copytree(scanset[0], lonely)
    meta = json.loads((lonely / "scanset.json").read_text())
    for i, t in enumerate(meta["scans"]):
        t["x"], t["y"] = 100.0 * i, 0.0
    (lonely / "scanset.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="have another within"):
        ScanTrainingSet.open(lonely, pos_radius=0.5, neg_radius=20.0)
    with pytest.raises(DatasetError, match="at least 1"):
        build_scanset([tmp_path], tmp_path / "x", variants=0)


def test_trainer_trains_on_scans_and_validates_by_revisit_recall(scanset, tmp_path):
    out, _ = scanset
    cfg = config_from_dict({"out_dir": str(tmp_path / "run"), "network": TINY_NET,
                            "data": {"dir": str(out), "val_dir": str(out), "kind": "scans", "pos_radius": 15.0,
                                     "neg_radius": 40.0},
                            "augment": {"jitter_sigma": 0.001, "translation": 0.01},
                            "optim": {"epochs": 2, "batch_size": 8, "batches_per_epoch": 2, "val_every": 1,
                                      "lr": 3e-3, "threads": 1}})
    trainer = Trainer.from_config(cfg)
    summary = trainer.fit()
    trainer.close()
    assert summary["state"]["step"] == 4
    records = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["loss"]) for r in records)
    val = records[-1]["val"]
    assert 0 <= val["none"]["recall_at_1"] <= 100 and "so3" in val and (tmp_path / "run" / "best.pt").is_file()
    # the recall is the one scan_recall computes for the saved weights
    again = scan_recall(trainer.model, out)
    assert again["recall_at_1"] == pytest.approx(val["none"]["recall_at_1"])


def test_fine_tuning_starts_from_the_given_weights(scanset, tmp_path):
    from model.encoder import save_checkpoint, state_digest

    out, _ = scanset
    torch.manual_seed(5)
    start = RPRNet(NET)
    save_checkpoint(tmp_path / "start.pt", start)
    cfg = config_from_dict({"out_dir": str(tmp_path / "run"), "network": TINY_NET,
                            "data": {"dir": str(out), "kind": "scans", "pos_radius": 15.0, "neg_radius": 40.0},
                            "optim": {"epochs": 1, "batch_size": 4, "val_every": 0,
                                      "init_weights": str(tmp_path / "start.pt")}})
    trainer = Trainer.from_config(cfg)
    assert state_digest(trainer.model.state_dict()) == state_digest(start.state_dict())
    trainer.close()
