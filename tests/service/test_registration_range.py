"""The service prepares a query's registration cloud as its map's entries were (issue 11).

A Livox map (``rpr-index build --sensor livox``) keeps 100 m registration clouds, and its
queries are prepared at 100 m; a map built without a sensor, at 60 m; an index built before
the manifest recorded it, at the 60 m of its time.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from index.registration_settings import MANIFEST_KEY, registration_config_for_sensor
from index.verification_settings import verification_for
from model.io import read_scan
from model.sensors import prepare_config
from tests.index.test_registration_settings import write_far_scans
from tests.service.conftest import kitti_bytes

OCTET = {"content-type": "application/octet-stream"}


@pytest.fixture(scope="module")
def maps(tmp_path_factory, encoder):
    """(scan folder, Livox index, default index, default index without the manifest field)."""
    import shutil

    from index.build import build_index

    root = tmp_path_factory.mktemp("regrange")
    scans = write_far_scans(root / "scans", [0.0, 4.0, 8.0, 12.0])
    livox, default = root / "livox", root / "default"
    build_index(scans, livox, encoder, progress=False, workers=0, prepare_config=prepare_config("livox"),
                registration_config=registration_config_for_sensor("livox"), verification=verification_for("livox"))
    build_index(scans, default, encoder, progress=False, workers=0)
    old = root / "old"
    shutil.copytree(default, old)
    manifest = json.loads((old / "manifest.json").read_text())
    del manifest[MANIFEST_KEY]
    (old / "manifest.json").write_text(json.dumps(manifest))
    return scans, livox, default, old


@pytest.fixture
def prepared_with(monkeypatch):
    """The max_range of every query the service prepares for registration."""
    import index.verification as verification

    seen: list[float | None] = []
    real = verification.prepare_query

    def spy(points, config=None):
        out = real(points, config)
        seen.append(out.config.max_range)
        return out

    monkeypatch.setattr(verification, "prepare_query", spy)
    return seen


def _client(make_settings, encoder, index_dir):
    from fastapi.testclient import TestClient

    from service.app import create_app

    return TestClient(create_app(make_settings(index_dir=index_dir), encoder=encoder))


@pytest.mark.parametrize(("which", "want"), [("livox", 100.0), ("default", 60.0), ("old", 60.0)])
def test_a_query_is_prepared_with_its_maps_registration_range(maps, make_settings, encoder, prepared_with,
                                                            which, want):
    scans, livox, default, old = maps
    index_dir = {"livox": livox, "default": default, "old": old}[which]
    points = read_scan(scans / "000002.bin", "kitti")[:, :3]
    assert np.linalg.norm(points, axis=1).max() > 100.0  # the scan reaches past either range
    with _client(make_settings, encoder, index_dir) as client:
        r = client.post("/localize", params={"format": "kitti", "top_k": 3}, content=kitti_bytes(points),
                        headers=OCTET)
        assert r.status_code == 200, r.text
        assert any(m["check"] is not None for m in r.json()["matches"])  # verified against the entries
        assert prepared_with == [want]
        files = [("scans", (f"{n}.bin", kitti_bytes(p), "application/octet-stream"))
                 for n, p in enumerate([points, points[::2]])]
        r = client.post("/localize/batch", params={"format": "kitti", "top_k": 2}, files=files)
        assert r.status_code == 200, r.text
        assert prepared_with == [want] * 3


@pytest.mark.parametrize(("which", "asked", "want"), [("livox", None, 25), ("default", None, 10), ("old", None, 10),
                                                      ("livox", 4, 4), ("default", 12, 12)])
def test_a_request_verifies_its_maps_depth_unless_it_names_one(maps, make_settings, encoder, monkeypatch,
                                                                which, asked, want):
    """A Livox map verifies 25 candidates by default (the manifest's ``verification``), others 10."""
    import service.routers.localize as localize

    depths: list[tuple[int, int]] = []
    real = localize.verify_matches

    def spy(index, query, matches, verify_k, threads, descriptor, more_k):
        depths.append((verify_k, more_k))
        return real(index, query, matches, verify_k, threads, descriptor, more_k)

    monkeypatch.setattr(localize, "verify_matches", spy)
    scans, livox, default, old = maps
    points = read_scan(scans / "000002.bin", "kitti")[:, :3]
    params = {"format": "kitti", "top_k": 3, **({} if asked is None else {"verify_k": asked})}
    with _client(make_settings, encoder, {"livox": livox, "default": default, "old": old}[which]) as client:
        r = client.post("/localize", params=params, content=kitti_bytes(points), headers=OCTET)
        assert r.status_code == 200, r.text
        files = [("scans", ("a.bin", kitti_bytes(points), "application/octet-stream"))]
        r = client.post("/localize/batch", params=params, files=files)
        assert r.status_code == 200, r.text
    # the server's deeper pass (25) is dropped where it reaches no further than the depth
    assert depths == [(want, 25 if want < 25 else 0)] * 2
