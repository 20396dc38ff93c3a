"""``rpr-index`` end to end: build, info, verify, query, add, remove and their exit codes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from index import cli
from index.store import FAISS_FILE
from tests.index.helpers import HistogramEncoder, random_rotation, write_submap_map


@pytest.fixture
def patched_encoder(monkeypatch):
    encoder = HistogramEncoder()
    monkeypatch.setattr(cli, "load_encoder", lambda weights: encoder)
    return encoder


def _run(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_version_and_help(capsys):
    code, out, _ = _run(capsys, "--version")
    assert code == 0 and out.startswith("rpr-index ")
    with pytest.raises(SystemExit):
        cli.main(["build", "--help"])
    assert "poses.csv" in capsys.readouterr().out


def test_build_info_verify_query_remove_add(tmp_path, capsys, small_map, patched_encoder):
    map_dir, clouds = small_map
    idx = tmp_path / "idx"
    code, out, _ = _run(capsys, "build", map_dir, "--out", idx, "--no-progress", "--batch-size", "4")
    assert code == 0 and "index kind: flat (auto:" in out and "16 submaps" in out
    assert f"`rpr-index calibrate {idx}` fits it" in out

    code, out, _ = _run(capsys, "info", idx, "--json")
    info = json.loads(out)
    assert code == 0 and info["count"] == 16 and info["weights_digest"] == patched_encoder.weights_digest
    code, out, _ = _run(capsys, "info", idx)
    assert "bbox min        47.00 100.00 0.00" in out and "run_00 (8)" in out

    code, out, _ = _run(capsys, "verify", idx)
    assert code == 0 and out.strip().endswith("verified") and "FAIL" not in out

    rng = np.random.default_rng(5)
    key = list(clouds)[11]
    scan = tmp_path / "q.npy"
    np.save(scan, clouds[key] @ random_rotation(rng).T)
    code, out, _ = _run(capsys, "query", idx, scan, "-k", "3", "--json")
    result = json.loads(out)
    assert code == 0 and len(result["results"]) == 3
    assert result["results"][0]["source"].endswith(key) and result["results"][0]["id"] == 11
    code, out, _ = _run(capsys, "query", idx, map_dir / key, "--format", "oxford", "-k", "2")
    assert code == 0 and out.splitlines()[1].split()[:2] == ["1", "11"]
    code, _, err = _run(capsys, "query", idx, scan, "--verify-k", "10", "--verify-more-k", "5")
    assert code == 7 and "verify_more_k must be 0 (off) or above verify_k (10), got 5" in err

    code, out, _ = _run(capsys, "remove", idx, "0-2,5", "7")
    assert code == 0 and "removed 5 submaps; 11 remain" in out
    code, _, err = _run(capsys, "remove", idx, "0")
    assert code == 7 and "error [index]: " in err and "ids 0 are not in the index" in err

    more = tmp_path / "more"
    write_submap_map(more, runs=1, per_run=3, seed=77)
    code, out, _ = _run(capsys, "add", idx, more, "--no-progress")
    assert code == 0 and "added 3 submaps (ids 16-18)" in out and "14 in all" in out
    code, out, _ = _run(capsys, "verify", idx, "--json")
    assert code == 0 and json.loads(out)["ok"] is True


def test_exit_codes_for_corrupt_and_mismatched_index(tmp_path, capsys, small_map, patched_encoder):
    map_dir, _ = small_map
    idx = tmp_path / "idx"
    assert _run(capsys, "build", map_dir, "--out", idx, "--no-progress")[0] == 0
    patched_encoder.weights_digest = "f" * 64  # the encoder now has other weights
    code, _, err = _run(capsys, "query", idx, next(map_dir.rglob("*.bin")), "--format", "oxford")
    assert code == 5 and "error [index_mismatch]" in err and "weights digest expected ffff" in err
    code, out, _ = _run(capsys, "verify", idx)
    assert code == 1 and "FAIL encoder" in out
    assert _run(capsys, "verify", idx, "--no-encoder")[0] == 0
    with open(idx / FAISS_FILE, "r+b") as f:
        f.seek(100)
        f.write(b"\x00\x01\x02\x03")
    code, out, _ = _run(capsys, "verify", idx, "--no-encoder")
    assert code == 1 and "FAIL checksums" in out
    code, _, err = _run(capsys, "add", idx, map_dir)
    assert code == 5  # the mismatch is found before the checksums are read
    code, _, err = _run(capsys, "build", tmp_path / "nowhere", "--out", idx)
    assert code == 4 and "error [dataset]" in err


def test_real_encoder_round_trip(tmp_path, capsys, monkeypatch):
    """The RPR-Net encoder (a tiny seeded config, to stay fast) through build and query."""
    encoder_mod = pytest.importorskip("model.encoder", reason="model.encoder is not available")
    encoder = encoder_mod.Encoder.from_config({"n_seeds": 256, "k": 16, "channels": 32})
    monkeypatch.setattr(cli, "load_encoder", lambda weights: encoder)
    clouds = write_submap_map(tmp_path / "map", runs=1, per_run=4, seed=3)
    idx = tmp_path / "idx"
    assert _run(capsys, "build", tmp_path / "map", "--out", idx, "--no-progress", "--batch-size", "4",
                "--encode-workers", "2")[0] == 0
    assert encoder.workers == 2
    code, _, err = _run(capsys, "build", tmp_path / "map", "--out", idx, "--encode-workers", "0")
    assert code == 8 and "--encode-workers must be at least 1" in err
    rng = np.random.default_rng(8)
    for n, key in enumerate(clouds):
        np.save(tmp_path / "q.npy", clouds[key] @ random_rotation(rng).T)
        code, out, _ = _run(capsys, "query", idx, tmp_path / "q.npy", "-k", "1", "--json")
        top = json.loads(out)["results"][0]
        assert code == 0 and top["id"] == n and top["score"] > 0.999
    assert _run(capsys, "verify", idx)[0] == 0


def test_build_takes_a_sensor_profile_and_keeps_it_for_queries(tmp_path, capsys):
    """--sensor sets the preprocessing; a bad name is a config error (exit 8) naming the known ones."""
    import json

    from index.cli import main
    from model.sensors import prepare_config
    from tests.index.helpers import write_scan_folder

    scans = write_scan_folder(tmp_path / "scans", [20000, 20000], seed=1, spacing=5.0)
    assert main(["build", str(scans), "--out", str(tmp_path / "bad"), "--sensor", "hdl65", "--no-progress"]) == 8
    assert "vlp16" in capsys.readouterr().err
    assert main(["build", str(scans), "--out", str(tmp_path / "idx"), "--sensor", "os0-64:handheld",
                 "--no-progress", "--workers", "0"]) == 0
    manifest = json.loads((tmp_path / "idx" / "manifest.json").read_text())
    assert manifest["preprocess"] == prepare_config("os0-64:handheld").to_dict()
    assert manifest["preprocess"]["gravity"] == "unknown"
