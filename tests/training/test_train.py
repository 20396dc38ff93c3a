"""Training: mining, dynamic batch sizing, loss going down, resume, torchrun, config errors."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml

from model.errors import ConfigError
from training.train import (
    AugmentConfig,
    OptimConfig,
    TrainingSet,
    augment,
    batch_hard_triplet_loss,
    config_from_dict,
    next_batch_size,
    pair_batches,
    train,
)

TINY_NET = {"n_seeds": 128, "k": 16, "channels": 16, "hidden": 4, "rif_hidden": 8, "attention_reduction": 4}


def tiny_config(town, out, **optim):
    return {"out_dir": str(out), "data": {"dir": str(town)}, "network": TINY_NET,
            "augment": {"removal_max": 0.0, "erase_probability": 0.0, "jitter_sigma": 0.0, "translation": 0.0},
            "optim": {"epochs": 2, "batch_size": 8, "batches_per_epoch": 2, "val_every": 0, "lr": 3e-3, **optim}}


def test_batch_hard_mining_picks_hardest_positive_and_negative():
    # anchor 0; positives 1 (near) and 2 (far); negatives 3 (near: the hard one) and 4 (far)
    d = torch.tensor([[0.0, 0], [0.1, 0], [0.5, 0], [0.3, 0], [2.0, 0]])
    pos = torch.zeros(5, 5, dtype=torch.bool)
    neg = torch.zeros(5, 5, dtype=torch.bool)
    pos[0, [1, 2]] = True
    neg[0, [3, 4]] = True
    loss, stats = batch_hard_triplet_loss(d, pos, neg, margin=0.1)
    assert stats["triplets"] == 1 and stats["active"] == 1
    assert float(stats["hardest_pos"][0]) == pytest.approx(0.5)
    assert float(stats["hardest_neg"][0]) == pytest.approx(0.3)
    assert float(loss) == pytest.approx(0.5 - 0.3 + 0.1)
    # an easy triplet is inactive
    easy_d = torch.tensor([[0.0, 0], [0.1, 0], [0.1, 0], [3.0, 0], [3.0, 0]])
    _, easy = batch_hard_triplet_loss(easy_d, pos, neg, 0.1)
    assert easy["active"] == 0


def test_dynamic_batch_size_grows_by_40_percent_up_to_96():
    cfg = OptimConfig()
    sizes = [16]
    for _ in range(8):
        sizes.append(next_batch_size(sizes[-1], active_share=0.5, cfg=cfg))
    assert sizes == [16, 22, 30, 42, 58, 81, 96, 96, 96]
    assert next_batch_size(16, active_share=0.7, cfg=cfg) == 16  # at the threshold: keep


def test_pair_batches_and_augment_keep_shapes():
    xy = np.array([[0.0, 0], [5, 0], [100, 0], [105, 0], [200, 0], [205, 0]])
    pos = [np.array([1]), np.array([0]), np.array([3]), np.array([2]), np.array([5]), np.array([4])]
    non_neg = [np.flatnonzero(np.abs(xy[:, 0] - x) < 50) for x in xy[:, 0]]
    ts = TrainingSet([f"{i}" for i in range(6)], xy, pos, non_neg)
    for batch in pair_batches(ts, 4, 5, np.random.default_rng(0)):
        assert len(batch) == 4 and batch[1] in pos[batch[0]]
    cloud = np.random.default_rng(0).uniform(-1, 1, size=(4096, 3))
    out = augment(cloud, np.random.default_rng(1), AugmentConfig(erase_probability=1.0))
    assert out.shape == cloud.shape and not np.array_equal(out, cloud)


def _mean_loss(model, town, batches=4):
    from datasets.layout import load_submap
    from training.train import DataConfig, batch_masks, training_set

    ts = training_set(DataConfig(dir=str(town)))
    rng = np.random.default_rng(123)
    total = 0.0
    model.train()  # batch statistics: a few steps cannot settle BatchNorm's running averages
    with torch.no_grad():
        for batch in pair_batches(ts, 8, batches, rng):
            clouds = torch.from_numpy(np.stack([load_submap(ts.paths[i]) for i in batch]))
            pos, neg = batch_masks(ts, batch)
            loss, _ = batch_hard_triplet_loss(model(clouds), pos, neg, 0.2)
            total += float(loss)
    return total / batches


def test_training_steps_reduce_the_loss(small_town, tmp_path):
    from model.encoder import Encoder

    cfg = config_from_dict(tiny_config(small_town, tmp_path / "run", epochs=5, batches_per_epoch=4))
    before = _mean_loss(Encoder.from_config(cfg.network, seed=0).model, small_town)
    summary = train(cfg, progress=False)
    after_model = Encoder.from_pretrained(tmp_path / "run" / "last.pt").model
    after = _mean_loss(after_model, small_town)
    assert summary["state"]["epoch"] == 5
    assert after < before * 0.95, (before, after)
    lines = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [1, 2, 3, 4, 5]
    assert {"loss", "active_share", "batch_size", "clouds_per_s"} <= set(lines[0])


def test_resume_continues_where_it_stopped(small_town, tmp_path):
    cfg = config_from_dict(tiny_config(small_town, tmp_path / "run", epochs=3, batches_per_epoch=1))
    first = train(cfg, progress=False, max_steps=2)  # stops after epoch 2
    assert first["state"]["epoch"] == 2 and first["state"]["step"] == 2
    second = train(cfg, resume=True, progress=False)
    assert second["state"]["epoch"] == 3 and second["state"]["step"] == 3
    epochs = [json.loads(x)["epoch"] for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert epochs == [1, 2, 3]
    # resuming reproduces an uninterrupted run exactly
    straight = train(config_from_dict(tiny_config(small_town, tmp_path / "straight", epochs=3,
                                                  batches_per_epoch=1)), progress=False)
    assert straight["weights_digest"] == second["weights_digest"]


def test_torchrun_two_processes_on_cpu(small_town, tmp_path):
    cfg_path = tmp_path / "cfg.yaml"
    cfg_path.write_text(yaml.safe_dump(tiny_config(small_town, tmp_path / "ddp", epochs=1, batches_per_epoch=2)))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           "-m", "training.train_cli", "--config", str(cfg_path), "--no-progress"],
                          capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "ddp" / "last.pt").is_file()
    assert json.loads((tmp_path / "ddp" / "log.jsonl").read_text().splitlines()[0])["step"] == 2


def test_bad_configs_are_refused_before_work(small_town, tmp_path):
    with pytest.raises(ConfigError, match=r"optim: unknown keys \['epochz'\]"):
        config_from_dict({"data": {"dir": str(small_town)}, "optim": {"epochz": 3}})
    with pytest.raises(ConfigError, match=r"unknown top-level keys \['trainer'\]"):
        config_from_dict({"trainer": {}})
    with pytest.raises(ConfigError, match="optim.batch_size: expected between 2 and batch_size_max"):
        config_from_dict({"data": {"dir": str(small_town)}, "optim": {"batch_size": 200}})
    with pytest.raises(ConfigError, match=r"network: unknown keys \['depth'\]"):
        config_from_dict({"data": {"dir": str(small_town)}, "network": {"depth": 3}})
    empty = tmp_path / "empty"
    empty.mkdir()
    cfg = config_from_dict({"data": {"dir": str(empty)}, "out_dir": str(tmp_path / "o")})
    with pytest.raises(ConfigError, match="has no training sets .* make them with `rpr-data sets"):
        train(cfg, progress=False)
    assert not (tmp_path / "o" / "last.pt").exists()


def test_cli_reports_config_errors(tmp_path):
    from training.train_cli import main

    bad = tmp_path / "bad.yaml"
    bad.write_text("optim: {lr: -1}\ndata: {dir: x}\n")
    assert main(["--config", str(bad)]) == 8  # config (model.errors.EXIT_HELP)
    assert main(["--config", str(tmp_path / "missing.yaml")]) == 8
