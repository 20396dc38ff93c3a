"""The rpr-data command: help, summaries, exit codes."""

from __future__ import annotations

import shutil

import pytest

from sim.cli import main


def test_help_explains_each_command(capsys):
    for cmd in ("synth", "kitti", "sets"):
        with pytest.raises(SystemExit) as exc:
            main([cmd, "--help"])
        assert exc.value.code == 0
        assert "--out" in capsys.readouterr().out


def test_sets_and_errors(small_dataset, tmp_path, capsys):
    root, _ = small_dataset
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    assert main(["sets", str(copy)]) == 0
    out = capsys.readouterr().out
    assert "test" in out and "training" in out and (copy / "sets" / "test.json").is_file()
    assert main(["synth", "--out", str(copy), "--runs", "1"]) == 4  # dataset: not empty, refused
    assert "error [dataset]" in capsys.readouterr().err
    assert main(["sets", str(tmp_path / "absent")]) == 4


def test_kitti_command(kitti_root, tmp_path, capsys):
    assert main(["kitti", str(kitti_root / "sequences" / "01"), "--out", str(tmp_path / "k")]) == 0
    assert "submaps" in capsys.readouterr().out
    assert (tmp_path / "k" / "kitti_01" / "pointcloud_locations_20m.csv").is_file()


def test_synth_sensor_options(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["synth", "--help"])
    text = capsys.readouterr().out
    for option in ("--sensor", "--scan-spacing", "--kind", "--attitude", "os1-128", "livox", "handheld"):
        assert option in text
    assert main(["synth", "--out", str(tmp_path / "a"), "--runs", "1", "--sensor", "hdl65"]) == 8
    assert "unknown sensor 'hdl65'; expected one of hdl64e" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "a"), "--runs", "1", "--scan-spacing", "-1"]) == 8
    assert "scan spacing must be between" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["synth", "--out", str(tmp_path / "a"), "--kind", "harbour"])
    assert exc.value.code == 2
    assert not (tmp_path / "a").exists()
