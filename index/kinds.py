"""The FAISS index kinds (flat, hnsw, ivf, ivfpq), their parameters and the automatic choice.

Every kind is wrapped in ``IndexIDMap2`` so FAISS returns submap ids directly and can
reconstruct every stored descriptor: ``remove`` rebuilds from them, because HNSW cannot
delete in place and IVF under an id map would renumber its entries wrongly.

``ivfpq`` is the kind for maps whose float vectors no longer fit in memory: an inverted file
of product-quantised codes (32 bytes a descriptor at 256-d, in RAM) whose candidates are
re-ranked with exact inner products over a float16 copy of the descriptors that stays on disk,
memory-mapped (``IndexRefine`` over an ``IndexScalarQuantizer`` fp16, opened with
``IO_FLAG_MMAP_IFC``): a query touches only its few candidates' rows of that copy.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import faiss
import numpy as np

from model.errors import ConfigError

log = logging.getLogger(__name__)

# FAISS' SWIG classes carry their attributes (hnsw, nprobe, id_map, ...) dynamically, so the
# index objects handled here are typed loosely; downcast_index gives each its concrete class.
FaissIndex = Any

KINDS = ("flat", "hnsw", "ivf", "ivfpq")
# Exact search costs ~8 ms per query at 100k and ~112 ms at 1M on our CPUs
# (docs/measured.md); up to 200k it stays within a ~16 ms budget.
AUTO_FLAT_LIMIT = 200_000

# Above AUTO_FLAT_LIMIT the automatic kind is IVF, not HNSW. Measured at 1M random 256-d unit
# vectors with re-visit queries (bench/index.py): IVF (4000 cells, nprobe 16) answers in
# p99 < 1 ms with recall@1 1.000 and builds in ~30 s; HNSW (M 32) needs efSearch 512 for
# recall 0.997, at p99 ~10 ms, after a ~16 min build. A graph over descriptors without a
# low-dimensional structure is hard to navigate; an inverted file only has to find the cell.
AUTO_LARGE_KIND = "ivf"

HNSW_PARAMS = {"M": 32, "efConstruction": 80, "efSearch": 64}
# Measured on random 256-d unit vectors (bench/index.py): efSearch 64 gives recall@1 0.999 at
# 100k but 0.72 at 1M, where 512 is needed for 0.997; larger maps start from the larger value.
LARGE_MAP_EF_SEARCH = 512


def hnsw_params(count: int) -> dict:
    """HNSW parameters for a map of ``count`` submaps (efSearch grows past AUTO_FLAT_LIMIT)."""
    params = dict(HNSW_PARAMS)
    if count > AUTO_FLAT_LIMIT:
        params["efSearch"] = LARGE_MAP_EF_SEARCH
    return params

IVF_NPROBE = 16
# k-means sees at most this many descriptors per cell: beyond ~64 the centroids barely move
# (FAISS itself caps at 256), and training on all of a 1M map would take minutes, not seconds.
IVF_TRAIN_PER_CELL = 64


# Above AUTO_COMPRESSED_LIMIT the automatic kind is ivfpq: the float32 descriptors of a flat or
# IVF index (1 KiB each at 256-d) would pass FLOAT_VECTOR_BUDGET, 2 GiB, a twelfth of the 24 GiB
# of our 2-core servers, which also hold the encoder, the registration clouds' page cache and,
# during `rpr-index add`/`remove`, a second in-memory copy of every vector while FAISS is rebuilt.
# ivfpq served memory-mapped holds ~44 B a descriptor of heap (the id map; 423 MiB at 10M), its
# 32-byte codes and its float16 copy stay file-backed pages the kernel can drop, and a query
# reads ~256 rows of that copy (bench/index.py --ten-million).
#
# Why PQ with re-ranking, not IVF with 8-bit scalar quantisation (both on the same 4096 cells,
# 10M clustered descriptors, nprobe 16, bench/index.py --ten-million): both reach recall@1 1.000
# against exact search (SQ8 without re-ranking), but ivfpq costs 1.2 ms of CPU a query (p99 1.8)
# against 2.3 (p99 3.2), reads ~1.4 MB of codes and 256 rows (128 KiB) a query against ~11 MB,
# and needs only its touched rows paged in, where SQ8 pages in most of its 2.7 GB of lists
# within a few hundred queries: past RAM, only ivfpq keeps serving from disk. It pays with a
# 1.6x longer build (PQ training, the float16 copy), 2x the disk (5.6 GB against 2.7 GB) and a
# slower cold start (p50 ~40 ms a query until the rows it needs are paged in).
FLOAT_VECTOR_BUDGET = 2 * 1024**3
AUTO_COMPRESSED_LIMIT = 2_000_000  # ~FLOAT_VECTOR_BUDGET / (256 * 4 B), rounded down


def choose_kind(kind: str, count: int) -> tuple[str, str]:
    """Resolve ``kind`` ("auto" or one of KINDS) for ``count`` descriptors; returns (kind, reason)."""
    if kind == "auto":
        if count > AUTO_COMPRESSED_LIMIT:  # first: the memory budget binds whatever the speed
            return "ivfpq", (
                f"auto: {count} submaps > {AUTO_COMPRESSED_LIMIT}, their float vectors would pass the "
                f"{FLOAT_VECTOR_BUDGET / 1024**3:.0f} GiB memory budget; compressed codes in RAM, "
                f"candidates re-ranked exactly from a memory-mapped float16 copy")
        if count <= AUTO_FLAT_LIMIT:
            return "flat", f"auto: {count} submaps <= {AUTO_FLAT_LIMIT}, exact search stays fast"
        return AUTO_LARGE_KIND, (
            f"auto: {count} submaps > {AUTO_FLAT_LIMIT}, exact search would cost ~{count / 1e4:.0f} ms "
            f"a query; an inverted file (nprobe {IVF_NPROBE}) answers in ~1 ms with recall@1 ~1.0")
    if kind not in KINDS:
        raise ConfigError(f"unknown index kind {kind!r}; expected auto or one of {', '.join(KINDS)}")
    return kind, f"requested: {kind}"


# An automatic IVF map goes back to flat only below this share of AUTO_FLAT_LIMIT (and an
# automatic ivfpq map back to IVF only below this share of AUTO_COMPRESSED_LIMIT).
SHRINK_BACK = 0.8


def grown_hnsw_params(params: dict, count: int) -> dict:
    """HNSW search parameters for a map grown to ``count``: efSearch never below the builder's.

    efSearch is a search-time knob, so an index built small and grown by ``add`` can be given
    what a fresh build of its new size would get (64 is recall 0.72 at 1M, 512 is 0.997).
    """
    return {**params, "efSearch": max(int(params.get("efSearch", 0)), hnsw_params(count)["efSearch"])}


def kind_for_new_size(requested: str | None, kind: str, params: dict, count: int) -> tuple[str, str] | None:
    """The kind an index should be rebuilt as once it holds ``count`` descriptors, or None to keep it.

    Only an index whose kind was chosen automatically (``requested == "auto"``) changes: above
    AUTO_FLAT_LIMIT it switches from flat to IVF, and back below SHRINK_BACK of it; above
    AUTO_COMPRESSED_LIMIT from IVF (or flat) to ivfpq, and back below SHRINK_BACK of it. An IVF
    or ivfpq index that has grown to twice the cells it was trained for (about 4 times the
    submaps) is re-trained, since its cells (and its search time) grow with it.
    """
    if requested != "auto":
        return None
    wanted, reason = choose_kind("auto", count)
    if kind == "ivf" and wanted == "flat" and count >= AUTO_FLAT_LIMIT * SHRINK_BACK:
        return None  # hysteresis: a map hovering around the limit does not flip on every edit
    if kind == "ivfpq" and wanted != "ivfpq" and count >= AUTO_COMPRESSED_LIMIT * SHRINK_BACK:
        return None
    if wanted != kind:
        return wanted, f"{reason} (was {kind})"
    cells = {"ivf": ivf_nlist, "ivfpq": ivfpq_nlist}.get(kind)
    if cells is not None and cells(count) >= 2 * int(params.get("nlist", 0)):
        return kind, f"auto: grew to {count} submaps, re-trained with {cells(count)} cells (was {params.get('nlist')})"
    return None


def ivf_nlist(count: int) -> int:
    """Number of IVF cells: ~4 sqrt(n), with at least 39 training points per cell (FAISS' advice)."""
    return max(1, min(int(4 * math.sqrt(max(count, 1))), count // 39))


# ivfpq's coarse quantizer is exact search over the cell centroids, paid once per query and once
# per added descriptor: 4096 cells at 10M kept assigning 10M descriptors to 13 min on 2 shared
# cores (load ~10) and the centroid scan to ~1M multiply-adds a query, and leave ~2.4k
# descriptors a cell (nprobe 16 scans ~40k 32-byte codes). Measured in bench/index.py --ten-million.
IVFPQ_MAX_NLIST = 4096
IVFPQ_NPROBE = 16
# Candidates re-ranked exactly per query, whatever k (see search_params): the PQ distance only
# has to put the true neighbour among them. Measured at 10M clustered descriptors, nprobe 16
# (bench/index.py --ten-million): recall@1 against exact search 0.137 on the codes alone, 0.733
# with 16 re-ranked, 0.987 with 64, 0.997 with 128 and 1.000 with 256, at p50 ~1-1.5 ms.
IVFPQ_RERANK = 256
# 8 dimensions per sub-quantizer: 32 one-byte codes at 256-d.
IVFPQ_DIMS_PER_CODE = 8


def ivfpq_nlist(count: int) -> int:
    """Number of ivfpq cells: as for IVF (:func:`ivf_nlist`), at most IVFPQ_MAX_NLIST."""
    return min(ivf_nlist(count), IVFPQ_MAX_NLIST)


def pq_shape(dim: int, n_train: int) -> tuple[int, int]:
    """(sub-quantizers, bits per code) of ivfpq's product quantizer for ``dim``-d descriptors.

    One sub-quantizer per IVFPQ_DIMS_PER_CODE dimensions (the largest divisor of ``dim`` not above
    dim / IVFPQ_DIMS_PER_CODE); 8 bits per code, fewer where the training set would give under
    39 points per codeword (FAISS' advice), as on a small map asked for as ivfpq by name.
    """
    m = max(1, dim // IVFPQ_DIMS_PER_CODE)
    while dim % m:
        m -= 1
    nbits = int(max(1, min(8, math.floor(math.log2(max(n_train, 2) / 39)))))
    return m, nbits


def training_sample(train: np.ndarray, nlist: int, seed: int = 0) -> np.ndarray:
    """At most ``IVF_TRAIN_PER_CELL * nlist`` rows of ``train``, drawn reproducibly, as float32."""
    cap = IVF_TRAIN_PER_CELL * nlist
    if len(train) > cap:
        rows = np.sort(np.random.default_rng(seed).choice(len(train), cap, replace=False))
        train = train[rows]
    return np.ascontiguousarray(train, dtype=np.float32)


def make_index(kind: str, dim: int, train: np.ndarray | None = None,
               count: int | None = None) -> tuple[faiss.Index, dict]:
    """A new, empty (but trained) index of ``kind`` for ``dim``-d unit vectors, and its parameters.

    Args:
        kind: one of KINDS.
        dim: descriptor dimension.
        train: descriptors to train IVF's coarse quantizer (and ivfpq's product quantizer) on;
            ignored by flat and HNSW.
        count: expected map size, for size-dependent parameters (default: ``len(train)``, else
            small); ivfpq takes its cells from it, so it may train on a sample of the map.
    """
    if count is None:
        count = len(train) if train is not None else 0
    inner: FaissIndex
    if kind == "flat":
        inner = faiss.IndexFlatIP(dim)
        params: dict = {}
    elif kind == "hnsw":
        params = hnsw_params(count)
        inner = faiss.IndexHNSWFlat(dim, params["M"], faiss.METRIC_INNER_PRODUCT)
        inner.hnsw.efConstruction = params["efConstruction"]
        inner.hnsw.efSearch = params["efSearch"]
    elif kind == "ivf":
        if train is None or len(train) == 0:
            raise ConfigError("an ivf index needs descriptors to train on, found none")
        nlist = ivf_nlist(len(train))
        quantizer = faiss.IndexFlatIP(dim)
        inner = faiss.IndexIVFFlat(quantizer, dim, nlist, faiss.METRIC_INNER_PRODUCT)
        inner.train(training_sample(train, nlist))
        inner.nprobe = min(IVF_NPROBE, nlist)
        params = {"nlist": nlist, "nprobe": inner.nprobe}
    elif kind == "ivfpq":
        inner, params = _make_ivfpq(dim, train, count)
    else:
        raise ConfigError(f"unknown index kind {kind!r}; expected one of {', '.join(KINDS)}")
    # faiss' Python layer keeps `inner` alive as long as the map refers to it
    return faiss.IndexIDMap2(inner), params


def _make_ivfpq(dim: int, train: np.ndarray | None, count: int) -> tuple[FaissIndex, dict]:
    """An empty, trained IndexRefine(IVF-PQ, flat float16) and its parameters (see module doc).

    ``count`` (the map's size) sets the cells, so a caller may train on a sample of the map;
    there are never fewer than 39 training points a cell.
    """
    if train is None or len(train) < 2:
        raise ConfigError(f"an ivfpq index needs at least 2 descriptors to train on, found {0 if train is None else len(train)}")
    nlist = max(1, min(ivfpq_nlist(max(count, len(train))), len(train) // 39))
    sample = training_sample(train, nlist)
    m, nbits = pq_shape(dim, len(sample))
    quantizer = faiss.IndexFlatIP(dim)
    base = faiss.IndexIVFPQ(quantizer, dim, nlist, m, nbits, faiss.METRIC_INNER_PRODUCT)
    base.train(sample)
    base.nprobe = min(IVFPQ_NPROBE, nlist)
    exact = faiss.IndexScalarQuantizer(dim, faiss.ScalarQuantizer.QT_fp16, faiss.METRIC_INNER_PRODUCT)
    refine = faiss.IndexRefine(base, exact)
    refine.k_factor = float(IVFPQ_RERANK)
    # faiss' Python layer keeps base, quantizer and exact alive as long as refine refers to them
    return refine, {"nlist": nlist, "nprobe": base.nprobe, "pq_m": m, "pq_nbits": nbits,
                    "rerank": IVFPQ_RERANK, "refine": "fp16"}


def read_flags(kind: str) -> int:
    """``faiss.read_index`` flags that memory-map what an opened index of ``kind`` can leave on disk.

    IO_FLAG_MMAP maps an IVF's inverted lists but reads an ivfpq's float16 re-ranking copy
    whole; IO_FLAG_MMAP_IFC maps that copy (flat codes) instead and reads the small PQ lists.
    FAISS refuses the two together ("mmap only supported for File objects").
    """
    if kind == "ivfpq":
        return faiss.IO_FLAG_MMAP_IFC | faiss.IO_FLAG_READ_ONLY
    return faiss.IO_FLAG_MMAP | faiss.IO_FLAG_READ_ONLY


def search_params(kind: str, params: dict, k: int) -> FaissIndex | None:
    """Per-call FAISS search parameters for a search of ``k`` neighbours (None: the index's own).

    IndexRefine re-ranks ``k * k_factor`` candidates; ivfpq asks for ``max(rerank, k)`` whatever
    ``k``: a service's k 10 with the static k_factor 256 would re-rank 2560 (p50 16 ms at 10M,
    against 1.6 ms for ~256, at the same recall@1). Per call, so concurrent searches with
    different k never race on the shared index.
    """
    if kind != "ivfpq":
        return None
    sp = faiss.IndexRefineSearchParameters()
    # FAISS truncates k * k_factor (a float32): half a candidate more keeps the count exact
    sp.k_factor = (max(float(params.get("rerank", IVFPQ_RERANK)), float(k)) + 0.5) / k
    return sp


def apply_search_params(index: FaissIndex, kind: str, params: dict) -> None:
    """Re-apply search-time parameters after reading an index from disk."""
    inner: FaissIndex = faiss.downcast_index(index.index) if hasattr(index, "index") else index
    if kind == "hnsw" and "efSearch" in params:
        inner.hnsw.efSearch = int(params["efSearch"])
    elif kind == "ivf" and "nprobe" in params:
        inner.nprobe = int(params["nprobe"])
    elif kind == "ivfpq":
        if "nprobe" in params:
            base: FaissIndex = faiss.downcast_index(inner.base_index)
            base.nprobe = int(params["nprobe"])
        if "rerank" in params:
            inner.k_factor = float(params["rerank"])


def stored_ids(index: FaissIndex) -> np.ndarray:
    """The submap ids held by an ``IndexIDMap2``, in storage order."""
    return faiss.vector_to_array(index.id_map).astype(np.int64)


def stored_vectors(index: FaissIndex) -> np.ndarray:
    """All descriptors held by an ``IndexIDMap2``, in storage order.

    Exact for flat, HNSW and IVF; for ivfpq they come from its float16 copy (rounded to
    float16, which a second round trip leaves unchanged, so repeated rebuilds do not drift).
    """
    n = index.ntotal
    if n == 0:
        return np.zeros((0, index.d), dtype=np.float32)
    inner = faiss.downcast_index(index.index)
    if isinstance(inner, faiss.IndexIVF):
        inner.make_direct_map()
    return inner.reconstruct_n(0, n)
