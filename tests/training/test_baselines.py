import numpy as np
import pytest
import torch

from model.errors import CheckpointError
from model.rotation import RotationSetting, random_so3, rotate_about_centroid, yaw_matrix
from model.spec import DESCRIPTOR_SPEC
from training.baselines.pointnetvlad import (
    PointNetVLAD,
    PointNetVLADConfig,
    PointNetVLADEmbedder,
    load_pointnetvlad,
    save_pointnetvlad,
    weights_digest,
)
from training.baselines.scan_context import (
    ScanContext,
    ScanContextConfig,
    column_shift_distances,
    ring_key,
    scan_context,
)


def _scene(seed: int, n: int = 4096) -> np.ndarray:
    """A benchmark-form cloud of a few walls and poles: zero mean, inside the unit ball."""
    rng = np.random.default_rng(seed)
    parts = []
    for _ in range(8):
        c = rng.uniform(-0.7, 0.7, 2)
        size = rng.uniform(0.05, 0.35, 2)
        h = rng.uniform(0.1, 0.6)
        m = n // 8
        parts.append(np.column_stack([c[0] + rng.uniform(-1, 1, m) * size[0],
                                      c[1] + rng.uniform(-1, 1, m) * size[1],
                                      rng.uniform(0, h, m)]))
    pts = np.concatenate(parts)[:n]
    pts -= pts.mean(axis=0)
    return pts / (np.linalg.norm(pts, axis=1).max() * 1.001)


# ----------------------------------------------------------------- Scan Context


def test_grid_shape_and_occupancy():
    cloud = _scene(0)
    g = scan_context(cloud)
    assert g.shape == (20, 60) and g.dtype == np.float32
    assert (g >= 0).all() and (g > 0).any() and (g == 0).any()
    # the highest bin holds the highest point, measured from z = -1
    assert np.isclose(g.max(), cloud[:, 2].max() + 1.0, atol=1e-5)
    key = ring_key(g)
    assert key.shape == (20,) and np.all((key >= 0) & (key <= 1))


def test_empty_bins_stay_zero_and_far_points_are_cut():
    pts = np.array([[0.05, 0.0, -0.5], [0.0, 0.96, 0.2], [2.0, 0.0, 0.0]])
    g = scan_context(pts, ScanContextConfig())
    assert np.count_nonzero(g) == 2
    assert np.isclose(g[1, 0], 0.5)  # ring 1 (r = 0.05), sector 0, height -0.5 + 1
    assert np.isclose(g[19, 15], 1.2)  # ring 19 (r = 0.96), sector 15 (90 degrees)


@pytest.mark.parametrize("sectors_turned", [1, 7, 30, 59])
def test_column_shift_distance_ignores_yaw_by_whole_sectors(sectors_turned):
    cloud = _scene(1)
    turned = rotate_about_centroid(cloud, yaw_matrix(np.deg2rad(6.0 * sectors_turned)))
    a, b = scan_context(cloud), scan_context(turned)
    assert not np.allclose(a, b)
    dist, shift = column_shift_distances(a, b[None])
    assert dist[0] < 1e-3
    assert shift[0] == sectors_turned
    assert np.allclose(np.roll(b, -shift[0], axis=1), a, atol=1e-5)
    assert np.allclose(ring_key(a), ring_key(b))


def test_distance_separates_places_under_any_yaw():
    cloud, other = _scene(2), _scene(3)
    rng = np.random.default_rng(0)
    a = scan_context(cloud)
    d_other = column_shift_distances(a, scan_context(other)[None])[0][0]
    for _ in range(5):
        turned = RotationSetting.parse("yaw:180").apply(cloud, f"k/{rng.integers(1e9)}")
        d_same = column_shift_distances(a, scan_context(turned)[None])[0][0]
        assert d_same < d_other / 2


def test_retrieval_finds_the_turned_place_first():
    sc = ScanContext()
    places = [_scene(s) for s in range(10)]
    db = sc.embed(np.stack(places))
    yaw = RotationSetting.parse("yaw:180")
    queries = sc.embed(np.stack([yaw.apply(p, f"q/{i}") for i, p in enumerate(places)]))
    found = sc.retrieve(db, queries, 5)
    assert found.shape == (10, 5)
    assert found[:, 0].tolist() == list(range(10))


def test_scan_context_is_not_tilt_invariant():
    cloud = _scene(4)
    tilted = rotate_about_centroid(cloud, random_so3(np.random.default_rng(5)))
    d = column_shift_distances(scan_context(cloud), scan_context(tilted)[None])[0][0]
    assert d > 0.05


# ----------------------------------------------------------------- PointNetVLAD


@pytest.fixture(scope="module")
def pnv():
    torch.manual_seed(0)
    return PointNetVLAD().eval()


def test_output_obeys_the_descriptor_spec(pnv):
    clouds = np.stack([_scene(s, 1024) for s in range(3)])
    d = PointNetVLADEmbedder(pnv)(clouds)
    assert d.shape == (3, 256)
    DESCRIPTOR_SPEC.check(d)


def test_permutation_invariant(pnv):
    cloud = _scene(6, 1024)
    perm = np.random.default_rng(0).permutation(len(cloud))
    e = PointNetVLADEmbedder(pnv)
    assert np.allclose(e(cloud[None]), e(cloud[perm][None]), atol=1e-5)


def test_not_rotation_invariant(pnv):
    e = PointNetVLADEmbedder(pnv)
    clouds = np.stack([_scene(s, 1024) for s in range(6)])
    d = e(clouds)
    rotated = e(np.stack([RotationSetting.parse("so3").apply(c, f"r/{i}")
                          for i, c in enumerate(clouds)]))
    changes = np.linalg.norm(rotated - d, axis=1)
    between_places = np.linalg.norm(d[:, None] - d[None], axis=2)[np.triu_indices(6, 1)]
    noise = np.linalg.norm(d[0] - e(clouds[:1] + 1e-4)[0])
    assert changes.min() > 100 * max(noise, 1e-6)
    # turning a place moves its descriptor about as far as going to another place
    assert changes.mean() > 0.5 * between_places.mean()


def test_trains_on_cpu(pnv):
    torch.manual_seed(0)
    model = PointNetVLAD(PointNetVLADConfig(widths=(32, 64), clusters=4, output_dim=32))
    x = torch.as_tensor(np.stack([_scene(s, 256) for s in range(4)]), dtype=torch.float32)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    target = torch.eye(4, 32)
    losses = []
    for _ in range(15):
        loss = ((model(x) - target) ** 2).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0]


def test_checkpoint_round_trip(tmp_path, pnv):
    model = PointNetVLAD(PointNetVLADConfig(widths=(32, 64), clusters=4))
    path = tmp_path / "pnv.pt"
    save_pointnetvlad(model, path, epoch=3)
    loaded = load_pointnetvlad(path)
    assert loaded.config == model.config
    assert weights_digest(loaded) == weights_digest(model)
    assert weights_digest(loaded) != weights_digest(pnv)
    x = torch.as_tensor(_scene(7, 512)[None], dtype=torch.float32)
    with torch.no_grad():
        assert torch.allclose(model.eval()(x), loaded(x))


def test_bad_checkpoints_are_refused(tmp_path):
    with pytest.raises(CheckpointError, match="found no file"):
        load_pointnetvlad(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable"):
        load_pointnetvlad(junk)
    wrong = tmp_path / "wrong.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, wrong)
    with pytest.raises(CheckpointError, match="do not fit"):
        load_pointnetvlad(wrong)
