"""The inference encoder: checkpoints load safely, digests identify weights, inputs are checked."""

import logging
import pickle

import numpy as np
import pytest
import torch

from model.encoder import Encoder, load_checkpoint, save_checkpoint
from model.errors import CheckpointError, PointCountError, ScanValueError
from model.network import NetworkConfig, RPRNet
from model.preprocess import normalize

SMALL = NetworkConfig(n_points=512, n_seeds=128, k=16)


def cloud(seed=0, n=512):
    return normalize(np.random.default_rng(seed).normal(size=(n, 3)))


def test_checkpoint_round_trip(tmp_path):
    enc = Encoder.from_config(SMALL, seed=3)
    path = tmp_path / "w.pt"
    save_checkpoint(path, enc.model, meta={"epochs": 0})
    loaded = Encoder.from_pretrained(path)
    assert loaded.weights_digest == enc.weights_digest
    assert loaded.config == enc.config
    np.testing.assert_array_equal(loaded.encode_one(cloud()), enc.encode_one(cloud()))
    assert load_checkpoint(path)["meta"] == {"epochs": 0}


def test_different_weights_have_different_digests():
    assert Encoder.from_config(SMALL, seed=1).weights_digest != Encoder.from_config(SMALL, seed=2).weights_digest


def test_untrained_default_says_so(caplog, monkeypatch, tmp_path):
    import model.encoder as encoder_module

    monkeypatch.setattr(encoder_module, "DEFAULT_WEIGHTS", tmp_path / "absent.pt")
    with caplog.at_level(logging.WARNING):
        enc = Encoder.from_pretrained()
    assert "untrained network seeded with 0" in caplog.text
    assert enc.source == "seeded-init:0"


def test_bad_checkpoints_refused(tmp_path):
    with pytest.raises(CheckpointError, match="no such weights file"):
        Encoder.from_pretrained(tmp_path / "none.pt")

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    evil = tmp_path / "evil.pt"
    evil.write_bytes(pickle.dumps({"format": "rpr-checkpoint/1", "x": Evil()}))
    with pytest.raises(CheckpointError, match="not a loadable weights-only checkpoint"):
        Encoder.from_pretrained(evil)
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(CheckpointError, match="expected a checkpoint of format 'rpr-checkpoint/1'"):
        Encoder.from_pretrained(other)
    mismatched = tmp_path / "mismatch.pt"
    save_checkpoint(mismatched, RPRNet(SMALL))
    payload = torch.load(mismatched, weights_only=True)
    payload["config"]["channels"] = 32
    torch.save(payload, mismatched)
    with pytest.raises(CheckpointError, match="weights do not fit their config"):
        Encoder.from_pretrained(mismatched)


def test_input_checks():
    enc = Encoder.from_config(SMALL, seed=0)
    with pytest.raises(PointCountError, match=r"expected prepared clouds of shape \(n, 512, 3\)"):
        enc.encode(np.zeros((1, 100, 3)))
    bad = cloud()[None].copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ScanValueError, match="NaN"):
        enc.encode(bad)
    assert enc.encode([]).shape == (0, 256)


def test_batch_equals_single():
    enc = Encoder.from_config(SMALL, seed=0)
    clouds = np.stack([cloud(i) for i in range(5)])
    batch = enc.encode(clouds)
    singles = np.stack([enc.encode_one(c) for c in clouds])
    np.testing.assert_allclose(batch, singles, atol=1e-6)


def test_parallel_workers_give_the_sequential_descriptors():
    import threading

    enc = Encoder.from_config(SMALL, seed=0)
    par = Encoder(enc.model, workers=2)
    clouds = np.stack([cloud(i) for i in range(5)])  # an odd count: the last chunk is short
    np.testing.assert_allclose(par.encode(clouds), enc.encode(clouds), atol=1e-6)
    assert any(t.name.startswith("rpr-encoder") for t in threading.enumerate())  # it did fan out
    np.testing.assert_allclose(par.encode(clouds[:1]), enc.encode(clouds[:1]), atol=1e-6)
    with pytest.raises(ValueError, match="at least 1"):
        Encoder(enc.model, workers=0)
