"""Opening an index: refusing corrupt files and mismatched manifests; add/remove consistency."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from index.build import add_to_index, build_index, remove_from_index
from index.errors import IndexCorruptError, IndexError_, IndexMismatchError
from index.kinds import stored_ids
from index.manifest import MANIFEST_FILE
from index.store import FAISS_FILE, MapIndex
from index.verify import verify_index
from model.spec import DescriptorSpec
from tests.index.helpers import HistogramEncoder, write_submap_map


@pytest.fixture
def built(tmp_path, small_map, encoder):
    map_dir, clouds = small_map
    build_index(map_dir, tmp_path / "idx", encoder, progress=False)
    return tmp_path / "idx", clouds


def test_corrupted_faiss_file_is_refused(built):
    index_dir, _ = built
    path = index_dir / FAISS_FILE
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(IndexCorruptError, match=r"faiss.index: sha256 expected .*, found"):
        MapIndex.open(index_dir)
    checks = {name: ok for name, ok, _ in verify_index(index_dir)}
    assert checks["checksums"] is False and checks["count"] is True


def test_truncated_and_missing_files_are_refused(built):
    index_dir, _ = built
    (index_dir / "metadata.sqlite").write_bytes(b"")
    with pytest.raises(IndexCorruptError, match=r"metadata.sqlite: expected \d+ bytes, found 0"):
        MapIndex.open(index_dir)
    (index_dir / MANIFEST_FILE).unlink()
    with pytest.raises(IndexCorruptError, match="manifest.json: missing"):
        MapIndex.open(index_dir)
    with pytest.raises(IndexCorruptError, match="no such index directory"):
        MapIndex.open(index_dir / "nope")


def test_unchecked_garbage_is_still_refused(built):
    index_dir, _ = built
    (index_dir / FAISS_FILE).write_bytes(b"not a faiss index at all")
    with pytest.raises(IndexCorruptError, match="not a readable FAISS index"):
        MapIndex.open(index_dir, verify=False)


def test_mismatched_manifest_is_refused(built, encoder):
    index_dir, _ = built
    with pytest.raises(IndexMismatchError, match=r"weights digest expected 0000000000000000\.\.\..*built with"):
        MapIndex.open(index_dir, expected_weights_digest="0" * 64)
    with pytest.raises(IndexMismatchError, match="descriptor dim expected 128 .* built with 256"):
        MapIndex.open(index_dir, expected_spec=DescriptorSpec(dim=128))
    with pytest.raises(IndexMismatchError, match="descriptor normalization expected 'none'"):
        MapIndex.open(index_dir, expected_spec=DescriptorSpec(normalization="none"))
    manifest = json.loads((index_dir / MANIFEST_FILE).read_text())
    manifest["spec"]["dim"] = 512
    (index_dir / MANIFEST_FILE).write_text(json.dumps(manifest))
    with pytest.raises(IndexMismatchError, match="descriptor dim expected 256 .* built with 512"):
        MapIndex.open(index_dir)
    with pytest.raises(IndexCorruptError, match="FAISS index has dimension 256, the manifest says 512"):
        MapIndex.open(index_dir, expected_spec=None)


def test_search_refuses_wrong_dimension(built):
    idx = MapIndex.open(built[0])
    with pytest.raises(IndexMismatchError, match=r"descriptors must be \(n, 256\), found shape \(2, 128\)"):
        idx.search(np.zeros((2, 128), np.float32), 1)


def _consistent(index_dir):
    idx = MapIndex.open(index_dir, mmap=False)
    faiss_ids = sorted(stored_ids(idx.faiss_index).tolist())
    assert faiss_ids == idx.ids() == sorted(r.id for r in idx.records())
    assert all(ok for _, ok, _ in verify_index(index_dir))
    return idx


def test_add_and_remove_keep_faiss_and_sqlite_consistent(tmp_path, built, encoder):
    index_dir, clouds = built
    more = tmp_path / "more"
    more_clouds = write_submap_map(more, runs=1, per_run=5, seed=42)
    summary = add_to_index(index_dir, more, encoder, progress=False)
    assert summary["added"] == 5 and summary["ids"] == [16, 20] and summary["count"] == 21
    idx = _consistent(index_dir)
    scores, ids = idx.search(encoder.encode(list(more_clouds.values())), 1)
    assert ids[:, 0].tolist() == [16, 17, 18, 19, 20]
    assert add_to_index(index_dir, more, encoder, progress=False)["added"] == 0  # same files again

    summary = remove_from_index(index_dir, [3, 17, 20])
    assert summary["count"] == 18
    idx = _consistent(index_dir)
    assert idx.get(3) is None and idx.get(4) is not None
    _, ids = idx.search(encoder.encode(list(clouds.values())), 1)
    assert 3 not in ids[:, 0] and ids[4, 0] == 4
    with pytest.raises(IndexError_, match=r"ids 3, 99 are not in the index .*nothing removed"):
        remove_from_index(index_dir, [3, 99, 5])
    assert len(MapIndex.open(index_dir)) == 18
    # re-adding the map brings back only the removed submap, under a new id: ids are never reused
    add = add_to_index(index_dir, tmp_path / "map", encoder, progress=False)
    assert add["added"] == 1 and add["ids"] == [21, 21]
    more2 = tmp_path / "more2"
    write_submap_map(more2, runs=1, per_run=2, seed=43)
    assert add_to_index(index_dir, more2, encoder, progress=False)["ids"] == [22, 23]
    _consistent(index_dir)


@pytest.mark.parametrize("kind", ["hnsw", "ivf"])
def test_remove_rebuilds_approximate_kinds(tmp_path, small_map, encoder, kind):
    map_dir, clouds = small_map
    build_index(map_dir, tmp_path / "idx", encoder, kind=kind, progress=False)
    remove_from_index(tmp_path / "idx", [0, 1])
    idx = _consistent(tmp_path / "idx")
    assert idx.kind == kind and len(idx) == 14
    _, ids = idx.search(encoder.encode(list(clouds.values())[2:]), 1)
    assert ids[:, 0].tolist() == list(range(2, 16))


def test_add_refuses_other_weights(tmp_path, built):
    index_dir, _ = built
    with pytest.raises(IndexMismatchError, match="weights digest"):
        add_to_index(index_dir, tmp_path / "map", HistogramEncoder(seed=5), progress=False)


def test_concurrent_searches_and_lookups_agree(built, encoder):
    index_dir, clouds = built
    idx = MapIndex.open(index_dir)
    queries = encoder.encode(list(clouds.values()))
    expected_scores, expected_ids = idx.search(queries, 4)
    errors = []

    def worker(seed):
        rng = np.random.default_rng(seed)
        for _ in range(50):
            rows = rng.choice(len(queries), 3)
            s, i = idx.search(queries[rows], 4)
            recs = idx.metadata(i[:, 0])
            if not (np.array_equal(i, expected_ids[rows]) and [r.id for r in recs] == i[:, 0].tolist()):
                errors.append(seed)

    threads = [threading.Thread(target=worker, args=(s,)) for s in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors


@pytest.mark.parametrize("exchange", [True, False])
def test_replace_dir_swaps_in_the_new_index(tmp_path, small_map, encoder, monkeypatch, exchange):
    from datasets import files as atomic

    if not exchange:  # file systems or kernels without renameat2: two renames
        monkeypatch.setattr(atomic, "_exchange", lambda a, b: False)
    map_dir, _ = small_map
    first = build_index(map_dir, tmp_path / "idx", encoder, progress=False)
    reader = MapIndex.open(tmp_path / "idx")  # an open reader keeps working on the old build
    remove_from_index(tmp_path / "idx", [0])
    assert MapIndex.open(tmp_path / "idx").index_id != first["index_id"]
    assert len(reader) == 16 and reader.get(0) is not None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["idx", "map"]


def test_kind_for_new_size_rechooses_only_automatic_kinds():
    from index.kinds import kind_for_new_size

    assert kind_for_new_size(None, "flat", {}, 500_000) is None  # built before the field existed
    assert kind_for_new_size("flat", "flat", {}, 500_000) is None  # asked for by name: kept
    kind, reason = kind_for_new_size("auto", "flat", {}, 250_000)
    assert kind == "ivf" and "was flat" in reason
    assert kind_for_new_size("auto", "ivf", {"nlist": 1788, "nprobe": 16}, 150_000)[0] == "flat"
    assert kind_for_new_size("auto", "ivf", {"nlist": 1788, "nprobe": 16}, 190_000) is None  # hysteresis
    assert kind_for_new_size("auto", "ivf", {"nlist": 2000, "nprobe": 16}, 300_000) is None
    kind, reason = kind_for_new_size("auto", "ivf", {"nlist": 2000, "nprobe": 16}, 1_000_000)
    assert kind == "ivf" and "4000 cells (was 2000)" in reason


def test_an_auto_index_switches_kind_when_add_and_remove_cross_the_limit(tmp_path, encoder, monkeypatch):
    from index import kinds

    monkeypatch.setattr(kinds, "AUTO_FLAT_LIMIT", 10)
    first = write_submap_map(tmp_path / "a", runs=1, per_run=8, seed=1)
    more = write_submap_map(tmp_path / "b", runs=1, per_run=5, seed=2)
    index_dir = tmp_path / "idx"
    build_index(tmp_path / "a", index_dir, encoder, progress=False)
    assert MapIndex.open(index_dir).kind == "flat"
    summary = add_to_index(index_dir, tmp_path / "b", encoder, progress=False)
    assert summary["kind"] == "ivf" and "was flat" in summary["kind_reason"]
    idx = _consistent(index_dir)
    assert idx.kind == "ivf" and idx.manifest["kind_requested"] == "auto" and len(idx) == 13
    _, ids = idx.search(encoder.encode(list(first.values()) + list(more.values())), 1)
    assert ids[:, 0].tolist() == list(range(13))  # old and new submaps all found after the rebuild
    assert remove_from_index(index_dir, [0, 1])["kind"] == "ivf"  # 11: above 0.8 of the limit, kept
    assert remove_from_index(index_dir, [2, 3, 4, 5])["kind"] == "flat"  # 7: back to exact
    assert _consistent(index_dir).kind == "flat"


def test_a_kind_asked_for_by_name_is_kept_as_the_index_grows(tmp_path, encoder, monkeypatch):
    from index import kinds

    monkeypatch.setattr(kinds, "AUTO_FLAT_LIMIT", 10)
    write_submap_map(tmp_path / "a", runs=1, per_run=8, seed=1)
    write_submap_map(tmp_path / "b", runs=1, per_run=5, seed=2)
    build_index(tmp_path / "a", tmp_path / "idx", encoder, kind="flat", progress=False)
    assert add_to_index(tmp_path / "idx", tmp_path / "b", encoder, progress=False)["kind"] == "flat"
    assert _consistent(tmp_path / "idx").manifest["kind_requested"] == "flat"


def test_verify_measures_the_recall_of_approximate_kinds_on_their_own_data(tmp_path, monkeypatch):
    from index import kinds
    from index.records import SubmapRecord
    from index.store import write_index_dir
    from index.verify import approximate_recall
    from model.spec import DESCRIPTOR_SPEC

    rng = np.random.default_rng(0)
    vectors = rng.standard_normal((4000, 256)).astype(np.float32)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    ids = np.arange(len(vectors), dtype=np.int64)
    records = [SubmapRecord(int(i), f"s{i}.bin", "r", int(i), float(i), 0.0, 0.0, None, None, None, None, None)
               for i in ids]

    def write(name, nprobe):
        monkeypatch.setattr(kinds, "ivf_nlist", lambda n: 16)  # big cells: small assignment margins
        monkeypatch.setattr(kinds, "IVF_NPROBE", nprobe)
        index, params = kinds.make_index("ivf", 256, train=vectors)
        index.add_with_ids(vectors, ids)
        write_index_dir(tmp_path / name, index, records, spec=DESCRIPTOR_SPEC, encoder_config={},
                        weights_digest="0" * 64, kind="ivf", params=params, next_id=len(ids),
                        sources=[], preprocess={})
        return {n: (ok, d) for n, ok, d in verify_index(tmp_path / name)}

    good = write("good", nprobe=16)  # every cell: exact
    assert good["recall"][0] and "recall@1 1.000" in good["recall"][1]
    poor = write("poor", nprobe=1)  # one cell of 16 probed: re-visits across a border are missed (~0.85)
    assert not poor["recall"][0] and "at least 0.99 expected" in poor["recall"][1]
    flat, _ = kinds.make_index("flat", 256)
    flat.add_with_ids(vectors, ids)
    assert approximate_recall(flat, queries=200) == (1.0, 200)  # exact search finds every one


def test_a_named_hnsw_index_grown_by_add_searches_as_a_fresh_build_of_its_size(tmp_path, encoder, monkeypatch):
    import faiss

    from index import kinds

    write_submap_map(tmp_path / "a", runs=1, per_run=8, seed=1)
    write_submap_map(tmp_path / "b", runs=1, per_run=5, seed=2)
    build_index(tmp_path / "a", tmp_path / "idx", encoder, kind="hnsw", progress=False)
    assert MapIndex.open(tmp_path / "idx").manifest["params"]["efSearch"] == 64
    monkeypatch.setattr(kinds, "AUTO_FLAT_LIMIT", 10)  # 13 submaps now count as a large map
    add_to_index(tmp_path / "idx", tmp_path / "b", encoder, progress=False)
    idx = _consistent(tmp_path / "idx")
    assert idx.kind == "hnsw" and idx.manifest["params"]["efSearch"] == kinds.LARGE_MAP_EF_SEARCH
    assert faiss.downcast_index(idx.faiss_index.index).hnsw.efSearch == kinds.LARGE_MAP_EF_SEARCH


def test_verify_checks_recall_for_hnsw_and_skips_it_for_flat(tmp_path, small_map, encoder):
    map_dir, _ = small_map
    build_index(map_dir, tmp_path / "h", encoder, kind="hnsw", progress=False)
    build_index(map_dir, tmp_path / "f", encoder, kind="flat", progress=False)
    hnsw = {n: (ok, d) for n, ok, d in verify_index(tmp_path / "h")}
    assert hnsw["recall"][0] and "hnsw recall@1 1.000" in hnsw["recall"][1]
    assert "recall" not in {n for n, _, _ in verify_index(tmp_path / "f")}  # exact: nothing to measure


@pytest.mark.parametrize("kind", ["flat", "hnsw", "ivf", "ivfpq"])
def test_scores_of_given_ids_are_the_stored_similarities_for_every_kind(kind, tmp_path):
    """MapIndex.scores answers entries a search did not return (the entry at a verified pose):
    exact for the float kinds, ivfpq from its float16 re-rank copy; unknown ids are left out."""
    import faiss

    from index import kinds
    from index.store import MapIndex

    rng = np.random.default_rng(0)
    n = 20000 if kind == "ivfpq" else 3000
    x = rng.normal(size=(n, 256)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    idx, params = kinds.make_index(kind, 256, train=x, count=n)
    idx.add_with_ids(x, np.arange(n, dtype=np.int64) * 3 + 7)
    faiss.write_index(idx, str(tmp_path / "i"))
    mi = MapIndex.__new__(MapIndex)  # only the FAISS part: scores needs nothing else
    mi.faiss_index = faiss.read_index(str(tmp_path / "i"), kinds.read_flags(kind))
    mi.manifest = {"kind": kind, "params": params}
    q = x[5]
    got = mi.scores(q, [7 + 3 * 5, 7 + 3 * 100, 7 + 3 * (n - 1), 4])
    want = {22: float(q @ x[5]), 307: float(q @ x[100]), 7 + 3 * (n - 1): float(q @ x[n - 1])}
    assert set(got) == set(want)
    for i, v in want.items():
        assert got[i] == pytest.approx(v, abs=1e-2 if kind == "ivfpq" else 1e-5)
