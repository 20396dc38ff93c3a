"""The FAISS index kinds (flat, hnsw, ivf), their parameters and the automatic choice.

Every kind is wrapped in ``IndexIDMap2`` so FAISS returns submap ids directly and can
reconstruct every stored descriptor: ``remove`` rebuilds from them, because HNSW cannot
delete in place and IVF under an id map would renumber its entries wrongly.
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

KINDS = ("flat", "hnsw", "ivf")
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


def choose_kind(kind: str, count: int) -> tuple[str, str]:
    """Resolve ``kind`` ("auto" or one of KINDS) for ``count`` descriptors; returns (kind, reason)."""
    if kind == "auto":
        if count <= AUTO_FLAT_LIMIT:
            return "flat", f"auto: {count} submaps <= {AUTO_FLAT_LIMIT}, exact search stays fast"
        return AUTO_LARGE_KIND, (
            f"auto: {count} submaps > {AUTO_FLAT_LIMIT}, exact search would cost ~{count / 1e4:.0f} ms "
            f"a query; an inverted file (nprobe {IVF_NPROBE}) answers in ~1 ms with recall@1 ~1.0")
    if kind not in KINDS:
        raise ConfigError(f"unknown index kind {kind!r}; expected auto or one of {', '.join(KINDS)}")
    return kind, f"requested: {kind}"


# An automatic IVF map goes back to flat only below this share of AUTO_FLAT_LIMIT.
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
    AUTO_FLAT_LIMIT it switches from flat to IVF, and back below SHRINK_BACK of it; an IVF index
    that has grown to twice the cells it was trained for (about 4 times the submaps) is
    re-trained, since its cells (and its search time) grow with it.
    """
    if requested != "auto":
        return None
    wanted, reason = choose_kind("auto", count)
    if kind == "ivf" and wanted == "flat" and count >= AUTO_FLAT_LIMIT * SHRINK_BACK:
        return None  # hysteresis: a map hovering around the limit does not flip on every edit
    if wanted != kind:
        return wanted, f"{reason} (was {kind})"
    if kind == "ivf" and ivf_nlist(count) >= 2 * int(params.get("nlist", 0)):
        return "ivf", f"auto: grew to {count} submaps, re-trained with {ivf_nlist(count)} cells (was {params.get('nlist')})"
    return None


def ivf_nlist(count: int) -> int:
    """Number of IVF cells: ~4 sqrt(n), with at least 39 training points per cell (FAISS' advice)."""
    return max(1, min(int(4 * math.sqrt(max(count, 1))), count // 39))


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
        train: descriptors to train IVF's coarse quantizer on (ignored by the other kinds).
        count: expected map size, for size-dependent parameters (default: ``len(train)``, else small).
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
    else:
        raise ConfigError(f"unknown index kind {kind!r}; expected one of {', '.join(KINDS)}")
    # faiss' Python layer keeps `inner` alive as long as the map refers to it
    return faiss.IndexIDMap2(inner), params


def apply_search_params(index: FaissIndex, kind: str, params: dict) -> None:
    """Re-apply search-time parameters after reading an index from disk."""
    inner: FaissIndex = faiss.downcast_index(index.index) if hasattr(index, "index") else index
    if kind == "hnsw" and "efSearch" in params:
        inner.hnsw.efSearch = int(params["efSearch"])
    elif kind == "ivf" and "nprobe" in params:
        inner.nprobe = int(params["nprobe"])


def stored_ids(index: FaissIndex) -> np.ndarray:
    """The submap ids held by an ``IndexIDMap2``, in storage order."""
    return faiss.vector_to_array(index.id_map).astype(np.int64)


def stored_vectors(index: FaissIndex) -> np.ndarray:
    """All descriptors held by an ``IndexIDMap2`` over flat or HNSW storage, in storage order."""
    n = index.ntotal
    if n == 0:
        return np.zeros((0, index.d), dtype=np.float32)
    inner = faiss.downcast_index(index.index)
    if isinstance(inner, faiss.IndexIVF):
        inner.make_direct_map()
    return inner.reconstruct_n(0, n)
