"""Building an index and searching it: round trip, kinds, interrupted builds, resume."""

from __future__ import annotations

import faiss
import numpy as np
import pytest

from index.build import build_index, work_dir_for
from index.kinds import choose_kind, make_index
from index.store import MapIndex
from tests.index.helpers import HistogramEncoder, random_rotation


def _noisy_rotated(cloud: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    q = cloud @ random_rotation(rng).T + rng.normal(0, 0.002, cloud.shape)
    return q[rng.permutation(len(q))]


@pytest.mark.parametrize("workers", [0, 2])
def test_round_trip_rotated_queries_find_their_own_submap(tmp_path, small_map, encoder, workers):
    map_dir, clouds = small_map
    summary = build_index(map_dir, tmp_path / "idx", encoder, batch_size=5, workers=workers, progress=False)
    assert summary["count"] == len(clouds) == 16
    assert summary["kind"] == "flat" and "auto" in summary["kind_reason"]
    idx = MapIndex.open(tmp_path / "idx", expected_weights_digest=encoder.weights_digest)
    by_source = {r.source: r for r in idx.records()}
    rng = np.random.default_rng(3)
    keys = list(clouds)
    scores, ids = idx.search(encoder.encode([_noisy_rotated(clouds[k], rng) for k in keys]), 3)
    for key, top, score in zip(keys, ids[:, 0], scores[:, 0], strict=True):
        expected = by_source[str((map_dir / key).resolve())]
        assert top == expected.id, key
        assert score > 0.99
    rec = idx.get(int(ids[0, 0]))
    assert rec.run == "run_00" and rec.x == 50.0 and rec.y == 100.0 and rec.yaw == 0.0
    info = idx.info()
    assert info["count"] == 16 and info["bbox"] == {"min": [47.0, 100.0, 0.0], "max": [50.0, 170.0, 0.0]}
    assert info["runs"] == {"run_00": 8, "run_01": 8}
    assert not work_dir_for(tmp_path / "idx").exists()


def test_search_pads_with_minus_one_and_looks_up_none(tmp_path, small_map, encoder):
    map_dir, clouds = small_map
    build_index(map_dir, tmp_path / "idx", encoder, progress=False)
    idx = MapIndex.open(tmp_path / "idx")
    scores, ids = idx.search(encoder.encode([next(iter(clouds.values()))]), 20)
    assert ids.shape == (1, 20) and ids.dtype == np.int64 and scores.dtype == np.float32
    assert (ids[0, 16:] == -1).all() and np.isneginf(scores[0, 16:]).all()
    assert idx.metadata(ids[0])[16:] == [None] * 4
    assert idx.get(999) is None


@pytest.mark.parametrize("kind", ["hnsw", "ivf"])
def test_approximate_kinds_agree_with_exact_search(kind):
    rng = np.random.default_rng(0)
    base = rng.standard_normal((8_000, 256)).astype(np.float32)
    base /= np.linalg.norm(base, axis=1, keepdims=True)
    picks = rng.choice(len(base), 400, replace=False)
    queries = base[picks] + rng.normal(0, 0.015, (400, 256)).astype(np.float32)  # offset norm ~0.24
    queries /= np.linalg.norm(queries, axis=1, keepdims=True)
    ids = np.arange(len(base), dtype=np.int64) * 3 + 11  # ids that are not positions
    flat, _ = make_index("flat", 256)
    flat.add_with_ids(base, ids)
    approx, params = make_index(kind, 256, train=base)
    approx.add_with_ids(base, ids)
    _, exact_ids = flat.search(queries, 1)
    _, approx_ids = approx.search(queries, 1)
    recall = float((exact_ids[:, 0] == approx_ids[:, 0]).mean())
    assert recall >= 0.99, (kind, params, recall)


def test_auto_kind_switches_to_ivf_for_large_maps():
    from index.kinds import hnsw_params

    assert choose_kind("auto", 1000)[0] == "flat"
    assert choose_kind("auto", 200_000)[0] == "flat"
    kind, reason = choose_kind("auto", 500_000)
    assert kind == "ivf" and "500000" in reason
    assert choose_kind("hnsw", 500_000) == ("hnsw", "requested: hnsw")
    assert hnsw_params(100_000)["efSearch"] == 64 and hnsw_params(500_000)["efSearch"] == 512


def test_ivf_trains_on_a_bounded_reproducible_sample():
    from index.kinds import IVF_TRAIN_PER_CELL, training_sample

    data = np.random.default_rng(3).standard_normal((5000, 8)).astype(np.float64)
    small = training_sample(data, nlist=100)
    assert small.dtype == np.float32 and len(small) == 5000  # under the cap: everything
    capped = training_sample(data, nlist=10)
    assert len(capped) == 10 * IVF_TRAIN_PER_CELL
    assert np.array_equal(capped, training_sample(data, nlist=10))  # same sample every time
    assert {tuple(r) for r in capped.tolist()} <= {tuple(r) for r in data.astype(np.float32).tolist()}


@pytest.mark.parametrize("kind", ["hnsw", "ivf"])
def test_build_with_approximate_kind_reopens_with_params(tmp_path, small_map, encoder, kind):
    map_dir, clouds = small_map
    build_index(map_dir, tmp_path / "idx", encoder, kind=kind, progress=False)
    idx = MapIndex.open(tmp_path / "idx", expected_weights_digest=encoder.weights_digest)
    assert idx.kind == kind and len(idx) == 16
    if kind == "hnsw":
        assert idx.manifest["params"] == {"M": 32, "efConstruction": 80, "efSearch": 64}
        assert faiss.downcast_index(idx.faiss_index.index).hnsw.efSearch == 64
        tuned = MapIndex.open(tmp_path / "idx", ef_search=200)
        assert faiss.downcast_index(tuned.faiss_index.index).hnsw.efSearch == 200
    _, ids = idx.search(encoder.encode(list(clouds.values())), 1)
    assert sorted(ids[:, 0].tolist()) == list(range(16))


class FailingEncoder(HistogramEncoder):
    """Raises on the ``fail_at``-th call, as a crash or Ctrl-C in the middle of a build would."""

    def __init__(self, fail_at: int, exc: type[BaseException] = RuntimeError):
        super().__init__()
        self.fail_at, self.exc = fail_at, exc

    def encode(self, clouds):
        if self.calls + 1 == self.fail_at:
            self.calls += 1
            raise self.exc("injected failure mid-build")
        return super().encode(clouds)


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_interrupted_build_keeps_old_index_and_resumes(tmp_path, small_map, encoder, exc):
    map_dir, clouds = small_map
    out = tmp_path / "idx"
    old = build_index(map_dir, out, encoder, progress=False)
    # a second map replaces the first; its build breaks after two batches of four
    from tests.index.helpers import write_submap_map

    new_map = tmp_path / "map2"
    write_submap_map(new_map, runs=3, per_run=6, seed=9)
    failing = FailingEncoder(fail_at=3, exc=exc)
    with pytest.raises(exc, match="injected"):
        build_index(new_map, out, failing, batch_size=4, workers=2, progress=False)
    idx = MapIndex.open(out, expected_weights_digest=encoder.weights_digest)
    assert idx.index_id == old["index_id"] and len(idx) == 16
    assert not [p for p in tmp_path.iterdir() if "staging" in p.name]
    assert len(list(work_dir_for(out).glob("chunk-*.npz"))) == 2
    # the next run encodes only what the broken one had not finished
    resumed_encoder = HistogramEncoder()
    summary = build_index(new_map, out, resumed_encoder, batch_size=4, progress=False)
    assert summary["resumed"] == 8 and summary["encoded"] == 10 and resumed_encoder.encoded == 10
    fresh = build_index(new_map, tmp_path / "fresh", HistogramEncoder(), progress=False, resume=False)
    a, b = MapIndex.open(out), MapIndex.open(tmp_path / "fresh")
    assert len(a) == 18 and a.index_id == b.index_id == fresh["index_id"]


def test_resume_ignores_work_of_other_weights(tmp_path, small_map):
    map_dir, _ = small_map
    out = tmp_path / "idx"
    with pytest.raises(RuntimeError):
        build_index(map_dir, out, FailingEncoder(fail_at=2), batch_size=4, progress=False)
    other = HistogramEncoder(seed=1)  # another weights digest
    summary = build_index(map_dir, out, other, batch_size=4, progress=False)
    assert summary["resumed"] == 0 and other.encoded == 16


def test_resume_skips_a_chunk_cut_short(tmp_path, small_map):
    map_dir, _ = small_map
    out = tmp_path / "idx"
    with pytest.raises(RuntimeError):
        build_index(map_dir, out, FailingEncoder(fail_at=3), batch_size=4, progress=False)
    chunks = sorted(work_dir_for(out).glob("chunk-*.npz"))
    chunks[1].write_bytes(chunks[1].read_bytes()[:100])  # as if killed while writing
    again = HistogramEncoder()
    summary = build_index(map_dir, out, again, batch_size=4, progress=False)
    assert summary["resumed"] == 4 and again.encoded == 12 and summary["count"] == 16


def test_a_scan_too_sparse_to_encode_is_left_out_not_fatal(tmp_path, encoder):
    """One near-empty keyframe (a narrow sensor facing a wall) must not fail the whole map."""
    from index.build import build_index
    from index.store import MapIndex
    from tests.index.helpers import write_scan_folder

    # frame 2: 20 points, far below what prepare keeps
    seq = write_scan_folder(tmp_path / "scans", [20000, 20000, 20, 20000])
    summary = build_index(seq, tmp_path / "idx", encoder, progress=False, workers=0)
    assert summary["count"] == 3 and summary["too_sparse"] == ["000002.bin"]
    with MapIndex.open(tmp_path / "idx", expected_spec=None, verify=False) as idx:
        assert sorted(r.timestamp for r in idx.records()) == [1000, 1001, 1003]


def test_a_map_of_only_too_sparse_scans_is_a_dataset_error(tmp_path, encoder):
    import numpy as np
    import pytest

    from datasets.errors import DatasetError
    from index.build import build_index
    from model.io import write_kitti

    seq = tmp_path / "scans"
    seq.mkdir()
    write_kitti(seq / "000000.bin", np.ones((5, 3)), np.zeros(5))
    (seq / "poses.csv").write_text("file,timestamp,x,y,z,yaw\n000000.bin,1000,0,0,0,0\n")
    with pytest.raises(DatasetError, match="enough points"):
        build_index(seq, tmp_path / "idx", encoder, progress=False, workers=0)
