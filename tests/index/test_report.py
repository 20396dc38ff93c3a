"""``rpr-index report``: a map's self-evaluation on its own revisits, from a bag to the files."""

from __future__ import annotations

import builtins
import json

import pytest

from index import cli
from index.report import precision_recall, write_report
from tests.index.helpers import HistogramEncoder

pytest.importorskip("rosbags", reason="rosbags (rpr[bags]) writes the test bag")
pytest.importorskip("trimesh", reason="the simulator (rpr[sim]) makes the test drive")

from sim.bags import simulate_drive, write_bag  # noqa: E402

THERE_AND_BACK = [(0, 0), (1, 0), (0, 0)]  # down a street and back: the lanes are ~9 m apart


@pytest.fixture
def patched_encoder(monkeypatch):
    encoder = HistogramEncoder()
    monkeypatch.setattr(cli, "load_encoder", lambda weights: encoder)
    return encoder


@pytest.fixture(scope="module")
def bag_index(tmp_path_factory):
    """An index of a simulated drive that comes back the way it went: half its entries are revisits."""
    root = tmp_path_factory.mktemp("report")
    drive = simulate_drive(route=THERE_AND_BACK, spacing=2.0)
    bag = write_bag(root / "drive.bag", drive, kind="ros1", poses="odometry")
    from index.build import build_index
    from index.drives import DriveOptions

    build_index(bag, root / "idx", HistogramEncoder(), progress=False, workers=2,
                drive_options=DriveOptions(progress=False))
    return root / "idx"


def test_precision_recall_curve_and_f1max():
    pr = precision_recall([0.9, 0.8, 0.7, 0.6, 0.7], [True, False, True, False, False], revisits=3)
    # accept >= 0.9: 1 of 1 right; >= 0.8: 1 of 2; >= 0.7: 2 of 4; >= 0.6: 2 of 5
    assert pr["thresholds"] == [0.9, 0.8, 0.7, 0.6]
    assert pr["precision"] == [1.0, 0.5, 0.5, 0.4]
    assert pr["recall"] == [0.3333, 0.3333, 0.6667, 0.6667]
    assert pr["f1max"] == pytest.approx(0.5714, abs=1e-4) and pr["threshold_at_f1max"] == 0.7


def test_report_command_writes_markdown_json_and_a_plot(bag_index, capsys, patched_encoder, tmp_path):
    out = tmp_path / "rep"
    code = cli.main(["report", str(bag_index), "--out", str(out), "--gap", "8", "--queries", "24", "-k", "3", "--radius", "12",
                     "--no-progress"])
    printed = capsys.readouterr().out
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    assert (out / "report.md").read_text() in printed
    assert (out / "report.png").stat().st_size > 10_000
    assert report["revisits"] >= 10 and report["queries"] <= min(24, report["entries"])
    for name in ("descriptor", "verified"):
        assert 0 <= report["recall_at_1"][name] <= 100
        curve = report["pr"][name]
        assert len(curve["precision"]) == len(curve["recall"]) == len(curve["thresholds"]) > 1
        assert curve["recall"] == sorted(curve["recall"])  # a lower threshold never finds fewer places
        assert 0 < curve["f1max"] <= 1
    # registration re-ranking finds its own revisits: the recommended threshold is met on them
    assert report["recall_at_1"]["verified"] >= report["recall_at_1"]["descriptor"]
    rec = report["recommended"]
    assert 0 < rec["confidence_threshold"] <= 1 and rec["inlier_threshold"] > 0
    (drive,) = report["drives"]
    assert drive["sensor"]["beams"] == 32 and drive["poses"]["source"].startswith("topic /odom")
    assert "| verified (re-ranked by registration) |" in printed and "Recommended threshold" in printed


def test_report_without_matplotlib_says_so(bag_index, tmp_path, monkeypatch):
    real_import = builtins.__import__

    def no_matplotlib(name, *args, **kwargs):
        if name.startswith("matplotlib"):
            raise ImportError("no matplotlib here")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_matplotlib)
    report = write_report(bag_index, tmp_path / "rep", gap=8, max_queries=10, k=2, progress=False)
    assert report["plot"] is None and "matplotlib is not installed" in report["plot_note"]
    assert not (tmp_path / "rep" / "report.png").exists()
    assert "matplotlib is not installed" in (tmp_path / "rep" / "report.md").read_text()


def test_a_map_without_revisits_gets_a_report_that_says_why(tmp_path):
    drive = simulate_drive(length=20.0, spacing=2.0)
    bag = write_bag(tmp_path / "line.mcap", drive, kind="mcap", poses="tf")
    from index.build import build_index
    from index.drives import DriveOptions

    build_index(bag, tmp_path / "idx", HistogramEncoder(), progress=False, workers=0,
                drive_options=DriveOptions(progress=False))
    report = write_report(tmp_path / "idx", gap=3, k=3, progress=False)
    assert report["recall_at_1"] is None and report["revisits"] < 5
    assert "drive a loop or add a second run" in (tmp_path / "idx.report" / "report.md").read_text()


def test_build_from_a_bag_on_the_command_line(tmp_path, capsys, patched_encoder):
    drive = simulate_drive(length=12.0, spacing=2.0)
    bag = write_bag(tmp_path / "drive_ros2", drive, kind="ros2-sqlite3", poses="odometry")
    code = cli.main(["build", str(bag), "--out", str(tmp_path / "idx"), "--topic", "/points", "--no-progress",
                     "--workers", "0"])
    out = capsys.readouterr().out
    assert code == 0
    manifest = json.loads((tmp_path / "idx" / "manifest.json").read_text())
    assert f"{len(drive.scans)} scans, {manifest['count']} keyframes every 2.0 m" in out
    assert "poses from topic /odom (nav_msgs/msg/Odometry)" in out and "sensor: 32 beams" in out
    assert manifest["drives"][0]["sensor"]["beams"] == 32 and manifest["count"] >= len(drive.scans) - 2
    assert not (tmp_path / ".idx.scans").exists()  # the keyframe scans go once the index is in place
    code = cli.main(["build", str(bag), "--out", str(tmp_path / "idx2"), "--topic", "/velodyne_points"])
    err = capsys.readouterr().err
    assert code == 4 and "no topic '/velodyne_points'" in err and "/points (sensor_msgs/msg/PointCloud2" in err
