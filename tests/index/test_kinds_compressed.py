"""The compressed kind (ivfpq): automatic choice by size, recall against exact search,
memory-mapped opening, and add/remove switching to and from it as the other kinds do."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import faiss
import numpy as np
import pytest

from index import kinds
from index.build import add_to_index, build_index, remove_from_index
from index.kinds import choose_kind, kind_for_new_size, make_index, pq_shape, stored_ids
from index.records import SubmapRecord
from index.store import FAISS_FILE, MapIndex, write_index_dir
from index.verify import approximate_recall, verify_index
from model.errors import ConfigError
from model.spec import DESCRIPTOR_SPEC
from tests.index.helpers import write_submap_map


def clustered(n: int, dim: int = 256, segment: int = 50, seed: int = 0) -> np.ndarray:
    """Unit descriptors along random walks (segments of ``segment``), as a drive's keyframes lie:
    neighbours are close, which is what makes compressed codes alone rank them wrongly."""
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((n // segment, 1, dim))
    centres /= np.linalg.norm(centres, axis=2, keepdims=True)
    steps = rng.normal(0, 0.1 / np.sqrt(dim), (n // segment, segment, dim))
    x = (centres + np.cumsum(steps, axis=1)).reshape(-1, dim)
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def revisits(x: np.ndarray, n: int, seed: int = 1) -> np.ndarray:
    """Stored descriptors moved by a step of norm ~0.2 (a re-visit, as bench/index.py queries)."""
    rng = np.random.default_rng(seed)
    q = x[rng.choice(len(x), n, replace=False)] + rng.normal(0, 0.2 / np.sqrt(x.shape[1]), (n, x.shape[1]))
    return (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)


def test_the_automatic_kind_is_compressed_past_the_memory_budget(monkeypatch):
    # the limit is where a float32 IVF's vectors pass the stated budget
    assert kinds.AUTO_COMPRESSED_LIMIT * DESCRIPTOR_SPEC.dim * 4 <= kinds.FLOAT_VECTOR_BUDGET
    assert choose_kind("auto", kinds.AUTO_COMPRESSED_LIMIT)[0] == "ivf"
    kind, reason = choose_kind("auto", kinds.AUTO_COMPRESSED_LIMIT + 1)
    assert kind == "ivfpq" and "2 GiB memory budget" in reason
    assert choose_kind("ivfpq", 10) == ("ivfpq", "requested: ivfpq")
    monkeypatch.setattr(kinds, "AUTO_COMPRESSED_LIMIT", 1000)  # read at call time: tests can lower it
    assert choose_kind("auto", 1001)[0] == "ivfpq" and choose_kind("auto", 1000)[0] == "flat"
    with pytest.raises(ConfigError, match="expected auto or one of flat, hnsw, ivf, ivfpq"):
        choose_kind("pq", 10)


def test_kind_for_new_size_moves_automatic_maps_to_and_from_ivfpq():
    limit = kinds.AUTO_COMPRESSED_LIMIT
    kind, reason = kind_for_new_size("auto", "ivf", {"nlist": 5000, "nprobe": 16}, limit + 1)
    assert kind == "ivfpq" and "(was ivf)" in reason
    assert kind_for_new_size("auto", "flat", {}, 3 * limit)[0] == "ivfpq"
    pq = {"nlist": 4096, "nprobe": 16}
    assert kind_for_new_size("auto", "ivfpq", pq, int(limit * 0.9)) is None  # hysteresis
    assert kind_for_new_size("auto", "ivfpq", pq, int(limit * 0.7))[0] == "ivf"
    assert kind_for_new_size("auto", "ivfpq", pq, 50 * limit) is None  # cells capped: no re-training
    kind, reason = kind_for_new_size("auto", "ivfpq", {"nlist": 1000, "nprobe": 16}, 3 * limit)
    assert kind == "ivfpq" and "4096 cells (was 1000)" in reason
    assert kind_for_new_size("ivfpq", "ivfpq", pq, 10) is None  # asked for by name: kept
    assert kind_for_new_size("ivf", "ivf", {"nlist": 5000}, 3 * limit) is None


def test_pq_shape_follows_dimension_and_training_size():
    assert pq_shape(256, 262_144) == (32, 8)  # 32 one-byte codes
    assert pq_shape(256, 1000) == (32, 4)  # 16 codewords: >= 39 training points each
    assert pq_shape(100, 10**6) == (10, 8)  # the largest divisor of 100 not above 100 / 8
    assert pq_shape(7, 10**6) == (1, 8)
    assert pq_shape(256, 3) == (32, 1)
    assert kinds.ivfpq_nlist(10_000_000) == kinds.IVFPQ_MAX_NLIST < kinds.ivf_nlist(10_000_000)


def test_ivfpq_needs_descriptors_to_train_on():
    with pytest.raises(ConfigError, match="ivfpq index needs at least 2 descriptors"):
        make_index("ivfpq", 256)
    with pytest.raises(ConfigError, match="found 1"):
        make_index("ivfpq", 256, train=np.ones((1, 256), np.float32))


def test_ivfpq_recall_against_exact_search_comes_from_the_exact_re_ranking():
    x = clustered(20_000)
    ids = np.arange(len(x), dtype=np.int64) * 3 + 7  # submap ids, not positions
    queries = revisits(x, 300)
    index, params = make_index("ivfpq", 256, train=x)
    assert params == {"nlist": kinds.ivfpq_nlist(len(x)), "nprobe": kinds.IVFPQ_NPROBE, "pq_m": 32, "pq_nbits": 8,
                      "rerank": kinds.IVFPQ_RERANK, "refine": "fp16"}
    index.add_with_ids(x, ids)
    flat, _ = make_index("flat", 256)
    flat.add_with_ids(x, ids)
    _, exact = flat.search(queries, 1)
    scores, found = index.search(queries, 1)
    recall = float((found[:, 0] == exact[:, 0]).mean())
    assert recall >= 0.99
    # re-ranked scores are exact inner products with the float16 copy of the found descriptor
    x16 = x.astype(np.float16).astype(np.float32)
    rows = (found[:, 0] - 7) // 3
    np.testing.assert_allclose(scores[:, 0], (queries * x16[rows]).sum(axis=1), atol=1e-5)
    kinds.apply_search_params(index, "ivfpq", {"rerank": 1})  # the compressed codes alone
    _, codes_only = index.search(queries, 1)
    assert float((codes_only[:, 0] == exact[:, 0]).mean()) < recall
    # what verify reports, on the index's own data
    kinds.apply_search_params(index, "ivfpq", params)
    assert approximate_recall(index, queries=200)[0] >= 0.99
    # reconstructed descriptors are the float16 copy: a rebuild from them does not drift
    np.testing.assert_array_equal(kinds.stored_vectors(index), x16)
    np.testing.assert_array_equal(stored_ids(index), ids)


def _write(index_dir: Path, x: np.ndarray) -> dict:
    index, params = make_index("ivfpq", x.shape[1], train=x)
    ids = np.arange(len(x), dtype=np.int64)
    index.add_with_ids(x, ids)
    records = [SubmapRecord(int(i), f"s{i}.bin", "r", int(i), float(i), 0.0, 0.0, None, None, None, None, None)
               for i in ids]
    return write_index_dir(index_dir, index, records, spec=DESCRIPTOR_SPEC, encoder_config={},
                           weights_digest="0" * 64, kind="ivfpq", params=params, next_id=len(ids),
                           sources=[], preprocess={})


def _mapped(path: Path) -> bool:
    return str(path.resolve()) in Path("/proc/self/maps").read_text()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/maps")
def test_an_ivfpq_index_opens_memory_mapped_and_searches_as_in_memory(tmp_path):
    x = clustered(5000, seed=3)
    _write(tmp_path / "a", x)
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    mapped = MapIndex.open(tmp_path / "a", expected_spec=None)
    whole = MapIndex.open(tmp_path / "b", expected_spec=None, mmap=False)
    assert mapped.kind == "ivfpq" and len(mapped) == 5000
    assert _mapped(tmp_path / "a" / FAISS_FILE)  # the float16 copy stays in the file, paged in on use
    assert not _mapped(tmp_path / "b" / FAISS_FILE)
    refine = faiss.downcast_index(mapped.faiss_index.index)
    assert refine.k_factor == kinds.IVFPQ_RERANK
    assert faiss.downcast_index(refine.base_index).nprobe == kinds.IVFPQ_NPROBE
    queries = revisits(x, 100)
    s1, i1 = mapped.search(queries, 3)
    s2, i2 = whole.search(queries, 3)
    np.testing.assert_array_equal(i1, i2)
    np.testing.assert_array_equal(s1, s2)
    # a search for more neighbours re-ranks as many candidates, not k times as many
    _, i10 = mapped.search(queries, 10)
    np.testing.assert_array_equal(i10[:, :3], i1)
    for k, candidates in ((1, kinds.IVFPQ_RERANK), (7, kinds.IVFPQ_RERANK), (10, kinds.IVFPQ_RERANK), (1000, 1000)):
        assert int(k * kinds.search_params("ivfpq", mapped.manifest["params"], k).k_factor) == candidates
    assert kinds.search_params("ivf", {"nprobe": 16}, 10) is None
    checks = {name: (ok, detail) for name, ok, detail in verify_index(tmp_path / "a")}
    assert all(ok for ok, _ in checks.values()) and "ivfpq recall@1" in checks["recall"][1]
    mapped.close()
    whole.close()


def test_an_auto_index_moves_to_ivfpq_and_back_as_add_and_remove_cross_the_limit(tmp_path, encoder, monkeypatch):
    monkeypatch.setattr(kinds, "AUTO_FLAT_LIMIT", 5)
    monkeypatch.setattr(kinds, "AUTO_COMPRESSED_LIMIT", 10)
    first = write_submap_map(tmp_path / "a", runs=1, per_run=8, seed=1)
    more = write_submap_map(tmp_path / "b", runs=1, per_run=5, seed=2)
    index_dir = tmp_path / "idx"
    build_index(tmp_path / "a", index_dir, encoder, progress=False)
    assert MapIndex.open(index_dir).kind == "ivf"
    summary = add_to_index(index_dir, tmp_path / "b", encoder, progress=False)
    assert summary["kind"] == "ivfpq" and "(was ivf)" in summary["kind_reason"]
    idx = _consistent(index_dir)
    assert idx.kind == "ivfpq" and idx.manifest["kind_requested"] == "auto" and len(idx) == 13
    assert set(idx.manifest["params"]) == {"nlist", "nprobe", "pq_m", "pq_nbits", "rerank", "refine"}
    queries = encoder.encode(list(first.values()) + list(more.values()))
    _, ids = MapIndex.open(index_dir).search(queries, 1)  # memory-mapped, as the service opens it
    assert ids[:, 0].tolist() == list(range(13))  # old and new submaps all found after the rebuild
    assert remove_from_index(index_dir, [0, 1])["kind"] == "ivfpq"  # 11: still above the limit
    assert remove_from_index(index_dir, [2, 3, 4])["kind"] == "ivfpq"  # 8: not below 0.8 of it, kept
    assert remove_from_index(index_dir, [5])["kind"] == "ivf"  # 7: back to float vectors
    idx = _consistent(index_dir)
    assert idx.kind == "ivf" and len(idx) == 7
    _, ids = idx.search(queries[6:], 1)
    assert ids[:, 0].tolist() == list(range(6, 13))


def test_an_ivfpq_index_asked_for_by_name_keeps_its_kind(tmp_path, encoder, monkeypatch):
    first = write_submap_map(tmp_path / "a", runs=1, per_run=8, seed=1)
    more = write_submap_map(tmp_path / "b", runs=1, per_run=5, seed=2)
    build_index(tmp_path / "a", tmp_path / "idx", encoder, kind="ivfpq", progress=False)
    assert add_to_index(tmp_path / "idx", tmp_path / "b", encoder, progress=False)["kind"] == "ivfpq"
    assert remove_from_index(tmp_path / "idx", [0, 1, 2, 3, 4, 5, 6, 7, 8])["kind"] == "ivfpq"
    idx = _consistent(tmp_path / "idx")
    assert idx.manifest["kind_requested"] == "ivfpq" and len(idx) == 4
    _, ids = idx.search(encoder.encode(list(first.values()) + list(more.values()))[9:], 1)
    assert ids[:, 0].tolist() == [9, 10, 11, 12]


def _consistent(index_dir: Path) -> MapIndex:
    idx = MapIndex.open(index_dir, mmap=False)
    assert sorted(stored_ids(idx.faiss_index).tolist()) == idx.ids() == sorted(r.id for r in idx.records())
    assert all(ok for _, ok, _ in verify_index(index_dir))
    return idx
