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
    assert par._pool is not None and enc._pool is None  # this encoder did fan out, the other not
    assert any(t.name.startswith("rpr-encoder") for t in threading.enumerate())
    np.testing.assert_allclose(par.encode(clouds[:1]), enc.encode(clouds[:1]), atol=1e-6)
    with pytest.raises(ValueError, match="at least 1"):
        Encoder(enc.model, workers=0)


def test_workers_can_change_and_close_and_the_caller_keeps_its_threads():
    import torch

    enc = Encoder.from_config(SMALL, seed=0, workers=2)
    clouds = np.stack([cloud(i) for i in range(4)])
    before = torch.get_num_threads()
    first = enc.encode(clouds)
    assert torch.get_num_threads() == before  # the workers' one thread is theirs only
    assert enc._pool._max_workers == 2
    enc.workers = 3  # resized on the next call
    np.testing.assert_allclose(enc.encode(clouds), first, atol=1e-6)
    assert enc._pool._max_workers == 3
    enc.close()
    assert enc._pool is None
    np.testing.assert_allclose(enc.encode(clouds), first, atol=1e-6)  # starts again
    with pytest.raises(ValueError, match="at least 1"):
        enc.workers = 0


def test_a_forked_child_encodes_with_fresh_workers():
    import subprocess
    import sys

    code = """
import os, sys, numpy as np
sys.path.insert(0, sys.argv[1])
from model.encoder import Encoder
enc = Encoder.from_config({"n_seeds": 256, "k": 16, "channels": 32}, seed=0, workers=2)
import torch; torch.set_num_threads(1)  # a parent without an OpenMP team: fork-safe otherwise
clouds = np.random.default_rng(0).normal(size=(4, 4096, 3)); clouds /= np.abs(clouds).max()
clouds -= clouds.mean(axis=1, keepdims=True)
parent = enc.encode(clouds)
pid = os.fork()
if pid == 0:
    child = enc.encode(clouds)
    os._exit(0 if np.allclose(child, parent, atol=1e-6) else 3)
_, status = os.waitpid(pid, 0)
sys.exit(os.waitstatus_to_exitcode(status))
"""
    from pathlib import Path

    repo = str(Path(__file__).resolve().parents[2])
    r = subprocess.run([sys.executable, "-c", code, repo], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]


def test_usable_cores_follows_a_cgroup_cpu_quota(tmp_path):
    from model.encoder import cpu_quota, usable_cores

    v2 = tmp_path / "v2"
    v2.mkdir()
    (v2 / "cpu.max").write_text("150000 100000\n")  # docker --cpus 1.5
    assert cpu_quota(v2) == 1.5 and usable_cores(v2) == min(2, usable_cores(tmp_path / "none"))
    (v2 / "cpu.max").write_text("max 100000\n")
    assert cpu_quota(v2) is None
    v1 = tmp_path / "v1"
    (v1 / "cpu").mkdir(parents=True)
    (v1 / "cpu" / "cpu.cfs_quota_us").write_text("100000\n")
    (v1 / "cpu" / "cpu.cfs_period_us").write_text("100000\n")
    assert cpu_quota(v1) == 1.0 and usable_cores(v1) == 1
    (v1 / "cpu" / "cpu.cfs_quota_us").write_text("-1\n")  # v1's "unlimited"
    assert cpu_quota(v1) is None
    (v2 / "cpu.max").write_text("garbage")
    assert cpu_quota(v2) is None  # unreadable: no quota, not a crash
