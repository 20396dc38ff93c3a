"""training.default_calibration: the fit behind index/default_calibration.json, from kept trials."""

from __future__ import annotations

import json

import numpy as np
import pytest

from index.confidence import FEATURES
from index.verification import shipped_default_calibration
from training.default_calibration import load_trials, main, save_trials


def _trials(n_queries=80, seed=0):
    """Per query a revisit (first candidate right where the query is mapped) and a held-out trial
    (all wrong); right candidates have more inliers and a small offset."""
    rng = np.random.default_rng(seed)
    out = []
    for q in range(n_queries):
        for kind in ("revisit", "held_out"):
            mapped = kind == "revisit" and q % 4 != 0
            right = np.zeros(5, bool)
            right[0] = mapped
            x = rng.normal(size=(5, len(FEATURES)))
            x[:, FEATURES.index("log_inliers")] += np.where(right, 2.5, 0.0)
            x[:, FEATURES.index("offset_m")] = np.where(right, 1.0, 30.0)
            # the query's pose through candidate 0 is right also at a held-out place (an entry 30 m on
            # registering it): 'pose' labels count it, 'place' labels do not
            pose_right = right.copy()
            pose_right[0] = pose_right[0] or (kind == "held_out" and q % 8 == 1)
            out.append({"features": x, "right": right, "pose_right": pose_right, "inliers": np.where(right, 40, 5),
                        "fitness": np.full(5, 0.5),
                        "query": q, "kind": kind, "mapped": mapped, "profile": "hdl64e" if q % 2 else "livox"})
    return out


def test_kept_trials_come_back_as_they_were_saved(tmp_path):
    trials = _trials(6)
    save_trials(tmp_path / "t.npz", trials)
    back = load_trials(tmp_path / "t.npz")
    assert len(back) == len(trials)
    for a, b in zip(trials, back, strict=True):
        np.testing.assert_array_equal(a["features"], b["features"])
        np.testing.assert_array_equal(a["right"], b["right"])
        assert (a["query"], a["kind"], a["mapped"], a["profile"]) == (b["query"], b["kind"], b["mapped"], b["profile"])


def test_a_refit_from_kept_trials_writes_a_default_the_index_accepts(tmp_path):
    (tmp_path / "town").mkdir()
    (tmp_path / "town" / "dataset.json").write_text(json.dumps({"seed": 21}))
    save_trials(tmp_path / "t.npz", _trials())
    out = tmp_path / "default.json"
    assert main(["--data", str(tmp_path / "town"), "--out", str(out), "--trials", str(tmp_path / "t.npz"),
                 "--sensors", "hdl64e,livox", "--target", "0.99", "--label", "place"]) == 0
    cal = shipped_default_calibration(out)
    assert cal["fitted_on"]["seed"] == 21 and cal["fitted_on"]["profiles"] == ["hdl64e", "livox"]
    assert cal["fitted_on"]["rotations"] == ["none"] and cal["fitted_on"]["label"] == "place"
    assert cal["target_precision"] == 0.99 and cal["out_of_fold"]["unmapped_queries"] == 80
    # separable trials at 99% precision: every right revisit passes on the fit's own trials, no unmapped one
    for profile in ("hdl64e", "livox"):
        figures = cal["per_profile"][profile]["none"]
        assert figures["revisits_passed_right"] == figures["revisits"] > 0 and figures["unmapped_passed"] == 0


def test_pose_labels_count_a_right_pose_wherever_its_entry_lies():
    from index.calibrate import labelled

    trials = _trials()
    place, pose = labelled(trials, "place"), labelled(trials, "pose")
    assert all(a["right"] is t["right"] for a, t in zip(place, trials, strict=True))
    assert all((b["right"] == t["pose_right"]).all() for b, t in zip(pose, trials, strict=True))
    held = [(b, t) for b, t in zip(pose, trials, strict=True) if t["kind"] == "held_out"]
    assert sum(bool(b["right"][0]) for b, _ in held) == 10 and not any(t["right"].any() for _, t in held)
    with pytest.raises(ValueError, match="label must be one of pose, place"):
        labelled(trials, "entry")


def test_a_target_that_cannot_be_meant_is_refused(tmp_path, capsys):
    assert main(["--data", str(tmp_path), "--out", str(tmp_path / "x.json"), "--target", "1.0"]) == 2
    assert "--target must be in [0.5, 1)" in capsys.readouterr().err


def test_calibration_eval_reads_the_calibrations_it_is_asked_to_judge_under(tmp_path):
    from model.errors import ConfigError
    from training.calibration_eval import _judged

    (tmp_path / "m.json").write_text(json.dumps({"calibration": {"threshold": 0.5, "a": 1.0, "b": 0.0}}))
    (tmp_path / "none.json").write_text(json.dumps({"count": 3}))
    got = _judged(["legacy", f"mine={tmp_path / 'm.json'}"])
    assert got["legacy"]["feature"] == "inliers" and got["mine"]["threshold"] == 0.5
    with pytest.raises(ConfigError, match="NAME=FILE"):
        _judged(["mine"])
    with pytest.raises(ConfigError, match="holds no calibration"):
        _judged([f"x={tmp_path / 'none.json'}"])
    with pytest.raises(ConfigError, match="cannot read"):
        _judged([f"x={tmp_path / 'absent.json'}"])
