"""The revisit re-ranking registers each sensor profile's scans at its registration range, as
the service registers a query against a map built with ``--sensor`` (issue 11)."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from registration import RegistrationConfig
from training.revisit import RotationSetting, Scan, pose_matrix
from training.revisit_rerank import registration_config_for, rerank_by_registration

XS = [0.0, 4.0, 8.0]


def test_a_known_sensor_gets_its_range_any_other_label_the_default():
    assert registration_config_for("livox").max_range == 100.0 == registration_config_for("Livox:handheld").max_range
    for label in ("vlp16", "os0-64:handheld", "kitti", "toy64", "livox-hku1", None):
        assert registration_config_for(label) == RegistrationConfig(), label  # the service's default map


@pytest.fixture(scope="module")
def scans(tmp_path_factory) -> list[Scan]:
    """The same three far-reaching scans (returns out to 115 m), labelled Livox (0-2) and VLP-16 (3-5)."""
    from tests.index.test_registration_settings import write_far_scans

    root = write_far_scans(tmp_path_factory.mktemp("revisit-range") / "scans", XS)
    return [Scan(f"{profile}/{i}", profile, float(i), pose_matrix(x, 0.0, 1.8, 0.0), root / f"{i:06d}.bin",
                 "kitti", profile, "town")
            for profile in ("livox", "vlp16") for i, x in enumerate(XS)]


@pytest.fixture
def ranges(monkeypatch) -> list:
    """The max_range of every registration cloud the re-ranking prepares."""
    import registration

    seen: list = []
    real = registration.prepare

    def spy(points, config=None, **kw):
        seen.append(config.max_range)
        return real(points, config, **kw)

    monkeypatch.setattr(registration, "prepare", spy)
    return seen


def _found(n: int, lists: dict[int, list[int]]) -> list[np.ndarray]:
    return [np.array(lists.get(i, []), np.int64) for i in range(n)]


def test_each_profiles_scans_are_registered_at_its_range(scans, ranges):
    rr = rerank_by_registration(scans, RotationSetting.parse("none"), _found(6, {0: [2, 1], 3: [5, 4]}), k=2)
    assert Counter(ranges) == {100.0: 3, 60.0: 3}  # the Livox query and candidates, the VLP-16 ones
    assert rr.found[0][0] == 1 and rr.found[3][0] == 4  # the nearer scan registers best
    assert rr.localised()[[0, 3]].all()


def test_a_query_is_prepared_as_each_candidate_it_meets(scans, ranges):
    """Across sensors (a Livox query, a VLP-16 and a Livox candidate) the query is prepared at
    each candidate's range, as the service prepares a query with its map's settings."""
    rr = rerank_by_registration(scans, RotationSetting.parse("none"), _found(6, {0: [4, 1]}), k=2)
    assert Counter(ranges) == {100.0: 2, 60.0: 2}
    assert rr.localised()[0]


def test_a_config_given_holds_for_every_scan(scans, ranges):
    rerank_by_registration(scans, RotationSetting.parse("none"), _found(6, {0: [2, 1], 3: [5, 4]}), k=2,
                           config=RegistrationConfig(max_range=50.0))
    assert ranges == [50.0] * 6
