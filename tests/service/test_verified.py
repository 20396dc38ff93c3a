"""Verified answers over HTTP: pose, status, confidence and the per-request switches."""

from __future__ import annotations

import numpy as np
import pytest

from index.records import quaternion_from_matrix
from model.io import read_scan
from model.rotation import random_so3
from tests.conftest import KITTI_MINI
from tests.service.conftest import kitti_bytes, oxford_bytes, place_cloud, rotate_z

OCTET = {"content-type": "application/octet-stream"}
KITTI_00 = KITTI_MINI / "sequences" / "00"


@pytest.fixture(scope="module")
def kitti_client(tmp_path_factory, encoder, make_settings):
    """A service on KITTI 00's even frames (the odd ones are queries the map lacks)."""
    if not KITTI_00.is_dir():
        pytest.skip(f"real KITTI scans not found at {KITTI_00} (the project's ../shared/data)")
    from fastapi.testclient import TestClient

    from index.build import build_index, remove_from_index
    from index.sources import read_map
    from service.app import create_app

    out = tmp_path_factory.mktemp("kitti_service") / "idx"
    build_index(KITTI_00, out, encoder, progress=False, workers=0)
    remove_from_index(out, [1, 3, 5, 7, 9])
    items = read_map(KITTI_00)[1]
    with TestClient(create_app(make_settings(index_dir=out), encoder=encoder)) as c:
        yield c, items


def _truth(item) -> np.ndarray:
    """The item's ground-truth sensor pose, 4x4 in the map frame."""
    from index.records import SubmapRecord
    from index.verification import record_pose

    return record_pose(SubmapRecord(id=0, run=item.run, timestamp=item.timestamp, source="",
                                    x=item.x, y=item.y, z=item.z, qw=item.qw, qx=item.qx,
                                    qy=item.qy, qz=item.qz, yaw=item.yaw))


def _pose_error(matrix, truth):
    d = np.linalg.inv(truth) @ np.asarray(matrix)
    angle = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(d[:3, 3])), float(angle)


@pytest.mark.parametrize("turn", ["none", "so3"])
def test_an_unmapped_kitti_frame_is_answered_with_its_pose(kitti_client, turn):
    client, items = kitti_client
    rot = np.eye(3) if turn == "none" else random_so3(np.random.default_rng(3))
    points = read_scan(items[5].path, "kitti")[:, :3] @ rot.T
    r = client.post("/localize", params={"format": "kitti", "top_k": 3}, content=kitti_bytes(points),
                    headers=OCTET)
    assert r.status_code == 200, r.text
    body = r.json()
    answer = body["answer"]
    assert answer["status"] == "matched" and answer["scale"] == "metric"
    assert 0.0 < answer["confidence"] <= 1.0 and answer["inliers"] > 0 and answer["fitness"] > 0.3
    # the scan's frame is the rotated one: its pose is the truth with the turn undone
    undo = np.eye(4)
    undo[:3, :3] = rot.T
    metres, degrees = _pose_error(answer["pose"]["matrix"], _truth(items[5]) @ undo)
    assert metres < 0.2 and degrees < 1.0, (metres, degrees)
    pose = answer["pose"]
    assert [pose["position"][k] for k in "xyz"] == pytest.approx(np.asarray(pose["matrix"])[:3, 3].tolist())
    q = quaternion_from_matrix(np.asarray(pose["matrix"])[:3, :3])
    assert [pose["orientation"][k] for k in ("qw", "qx", "qy", "qz")] == pytest.approx(q)
    assert body["matches"][0]["id"] == answer["submap_id"] and body["matches"][0]["check"] is not None
    assert len(body["matches"]) == 3 and [m["rank"] for m in body["matches"]] == [1, 2, 3]
    # the query's features ran beside the encoder, the rest after the search
    assert body["timings_ms"]["verify"] > 0 and body["timings_ms"]["verify_features"] > 0


def test_verify_false_is_the_descriptor_fast_path(kitti_client):
    client, items = kitti_client
    r = client.post("/localize", params={"format": "kitti", "verify": "false", "top_k": 4},
                    content=kitti_bytes(read_scan(items[5].path, "kitti")[:, :3]), headers=OCTET)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["answer"]["status"] == "unverified"
    assert body["answer"]["pose"] is None and body["answer"]["confidence"] is None
    assert all(m["check"] is None for m in body["matches"]) and len(body["matches"]) == 4
    assert body["timings_ms"]["verify"] == 0 and body["timings_ms"]["verify_features"] == 0
    scores = [m["score"] for m in body["matches"]]
    assert scores == sorted(scores, reverse=True)


def test_verify_k_limits_the_checked_candidates(kitti_client):
    client, items = kitti_client
    data = kitti_bytes(read_scan(items[5].path, "kitti")[:, :3])
    body = client.post("/localize", params={"format": "kitti", "verify_k": 2, "top_k": 5},
                       content=data, headers=OCTET).json()
    checked = [m for m in body["matches"] if m["check"] is not None]
    assert body["matches"][:len(checked)] == checked  # verified first, the rest after
    assert len(body["matches"]) == 5 and len({m["id"] for m in body["matches"]}) == 5
    ranks = sorted(m["check"]["rank_before"] for m in checked)
    # the top 2, and where the map's entry nearest the trusted pose ranked lower, that one too
    assert ranks[:2] == [1, 2] and len(checked) in (2, 3)
    if len(checked) == 3:
        assert checked[0]["check"]["rank_before"] == ranks[2] > 2 and body["answer"]["status"] != "unknown"


@pytest.mark.parametrize("value", ["0", "51", "many"])
def test_a_bad_verify_k_is_a_422_naming_it(client, value):
    r = client.post("/localize", params={"format": "oxford", "verify_k": value},
                    content=oxford_bytes(place_cloud(1)), headers=OCTET)
    assert r.status_code == 422
    assert "verify_k" in r.text


def test_a_benchmark_form_map_is_verified_up_to_its_scale(client):
    """The seeded maps hold normalised submaps: a status and a check, but no metric pose."""
    r = client.post("/localize", params={"format": "oxford", "top_k": 3},
                    content=oxford_bytes(rotate_z(place_cloud(4), 1.1)), headers=OCTET)
    assert r.status_code == 200, r.text
    answer = r.json()["answer"]
    assert answer["scale"] == "normalised" and answer["pose"] is None
    assert answer["status"] in ("matched", "ambiguous", "unknown")
    assert answer["position"]["x"] == pytest.approx(80.0)


def test_a_scan_from_another_place_is_answered_unknown(kitti_client):
    """A scan of a scene the map does not hold: the top-1 still comes back, marked unknown."""
    client, _ = kitti_client
    scene = place_cloud(77, 20000) * 25.0
    r = client.post("/localize", params={"format": "kitti"}, content=kitti_bytes(scene), headers=OCTET)
    assert r.status_code == 200, r.text
    answer = r.json()["answer"]
    assert answer["status"] == "unknown" and answer["pose"] is None
    assert answer["confidence"] < 0.9


def test_the_entry_at_the_verified_pose_joins_the_matches_scored_by_the_descriptor(tmp_path):
    """The search's list lacks the entries next to the query (frames 4 and 6 of KITTI 00); the
    pose verified through frame 2 or 8 finds one in the map, which is answered first with the
    query's descriptor score as the index holds it and a check with rank_before 0."""
    if not KITTI_00.is_dir():
        pytest.skip(f"real KITTI scans not found at {KITTI_00} (the project's ../shared/data)")
    from index.build import build_index, remove_from_index
    from index.sources import read_map
    from index.store import MapIndex
    from model.preprocess import prepare
    from service.answers import answer_of, verify_matches
    from service.routers.localize import search
    from tests.index.helpers import HistogramEncoder

    enc = HistogramEncoder()
    out = tmp_path / "idx"
    build_index(KITTI_00, out, enc, progress=False, workers=0)
    remove_from_index(out, [1, 3, 5, 7, 9])
    raw = read_scan(read_map(KITTI_00)[1][5].path, "kitti")
    with MapIndex.open(out, expected_spec=None) as mi:
        desc = enc.encode(prepare(raw[:, :3], mi.prepare_config)[None])[0]
        [found], _ = search(mi, desc[None], 5)
        head = [m for m in found if m.id in (0, 2, 8)]
        verified = verify_matches(mi, raw, head, 3, 1, desc)
        plain = verify_matches(mi, raw, head, 3, 1)  # no descriptor: nothing it cannot score
        stored = {m.id: m.score for m in found}
    first = verified.matches[0]
    assert first.id in (4, 6) and first.check.rank_before == 0 and first.rank == 1
    assert first.score == pytest.approx(float(desc @ mi_descriptor(out, first.id)), abs=1e-5)
    if first.id in stored:
        assert first.score == pytest.approx(stored[first.id], abs=1e-5)
    assert [m.rank for m in verified.matches] == list(range(1, len(verified.matches) + 1))
    assert answer_of(verified.matches, verified).submap_id == first.id and verified.status != "unknown"
    assert {m.id for m in plain.matches} == {0, 2, 8}


def mi_descriptor(index_dir, submap_id):
    """The descriptor an index stores for an entry (exact for the flat kind)."""
    from index.store import MapIndex

    with MapIndex.open(index_dir, expected_spec=None) as mi:
        return mi.faiss_index.reconstruct(int(submap_id))


def test_a_request_failing_at_the_encoder_waits_for_its_query_features(kitti_client, monkeypatch):
    # The query's registration features start beside the encoder; when the encoder refuses the
    # request (a full queue here), the answer is the encoder's error, sent only once the
    # features' thread is done with the request.
    import time

    import index.verification as verification
    from service.errors import OverloadedError

    client, items = kitti_client
    done = []
    real = verification.prepare_query

    def slow_features(points, config=None):
        time.sleep(0.3)
        out = real(points, config)
        done.append(True)
        return out

    async def refuse(clouds):
        raise OverloadedError("the encoder queue is full; retry shortly")

    monkeypatch.setattr(verification, "prepare_query", slow_features)
    monkeypatch.setattr(client.app.state.runtime.batcher, "submit", refuse)
    r = client.post("/localize", params={"format": "kitti"}, headers=OCTET,
                    content=kitti_bytes(read_scan(items[5].path, "kitti")[:, :3]))
    assert r.status_code == 503 and r.json()["error"]["code"] == "overloaded"
    assert done == [True]


def test_verify_more_k_registers_the_next_candidates_of_an_unknown_scan(kitti_client):
    client, _ = kitti_client
    other = KITTI_MINI / "sequences" / "01" / "velodyne" / "000005.bin"
    if not other.is_file():
        pytest.skip(f"{other} not found (the project's ../shared/data)")
    data = kitti_bytes(read_scan(other, "kitti")[:, :3])  # a place the map lacks: unknown
    checked = {}
    for more in (0, 3):
        r = client.post("/localize", params={"format": "kitti", "top_k": 5, "verify_k": 1, "verify_more_k": more},
                        content=data, headers=OCTET)
        assert r.status_code == 200, r.text
        assert r.json()["answer"]["status"] == "unknown"
        checked[more] = sum(m["check"] is not None for m in r.json()["matches"])
    assert checked == {0: 1, 3: 3}
    # the server's default (25) reaches every entry of this five-entry map
    r = client.post("/localize", params={"format": "kitti", "top_k": 5, "verify_k": 1}, content=data, headers=OCTET)
    assert sum(m["check"] is not None for m in r.json()["matches"]) == 5
    r = client.post("/localize", params={"format": "kitti", "verify_k": 4, "verify_more_k": 3},
                    content=data, headers=OCTET)
    assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_request"
    assert "verify_more_k must be 0 (off) or above verify_k (4), got 3" in r.json()["error"]["message"]
    r = client.post("/localize", params={"format": "kitti", "verify_more_k": -1}, content=data, headers=OCTET)
    assert r.status_code == 422
