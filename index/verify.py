"""Checking an index directory end to end: checksums, readability, counts, ids, encoder fit,
and for approximate kinds the recall of its own search against exact search on its own data."""

from __future__ import annotations

from pathlib import Path

import faiss
import numpy as np

from index import kinds
from index.manifest import check_compatible, read_manifest, verify_checksums
from index.metadata import METADATA_FILE, MetadataReader
from index.store import FAISS_FILE
from model.errors import RprError
from model.spec import DescriptorSpec


def verify_index(index_dir: str | Path, encoder=None) -> list[tuple[str, bool, str]]:
    """Run every check and return (name, passed, detail) for each; never raises on a bad index.

    Args:
        index_dir: the index directory.
        encoder: when given, also check the index's spec and weights digest against it.
    """
    index_dir = Path(index_dir)
    checks: list[tuple[str, bool, str]] = []
    try:
        manifest = read_manifest(index_dir)
    except RprError as e:
        return [("manifest", False, str(e))]
    checks.append(("manifest", True, f"format {manifest['format_version']}, id {manifest['index_id']}"))
    problems = verify_checksums(index_dir, manifest)
    checks.append(("checksums", not problems,
                   "; ".join(problems) or f"{len(manifest['files'])} files match their sha256"))
    try:
        index = faiss.read_index(str(index_dir / FAISS_FILE))
        meta = MetadataReader(index_dir / METADATA_FILE)
    except (RuntimeError, RprError) as e:
        checks.append(("readable", False, str(e).splitlines()[0]))
        return checks
    try:
        spec = DescriptorSpec.from_dict(manifest["spec"])
        checks.append(("readable", True, f"FAISS {type(index).__name__}, SQLite metadata"))
        checks.append(("dimension", index.d == spec.dim, f"FAISS d={index.d}, manifest dim={spec.dim}"))
        n_meta = meta.count()
        counts_ok = index.ntotal == manifest["count"] == n_meta
        checks.append(("count", counts_ok,
                       f"FAISS {index.ntotal}, SQLite {n_meta}, manifest {manifest['count']}"))
        faiss_ids = set(kinds.stored_ids(index).tolist()) if isinstance(index, faiss.IndexIDMap2) else set()
        sql_ids = set(meta.ids())
        only_f, only_s = sorted(faiss_ids - sql_ids), sorted(sql_ids - faiss_ids)
        checks.append(("ids", not only_f and not only_s,
                       f"{len(faiss_ids)} ids agree" if not only_f and not only_s else
                       f"only in FAISS: {only_f[:10]}, only in SQLite: {only_s[:10]}"))
        if manifest["kind"] != "flat" and index.ntotal and isinstance(index, faiss.IndexIDMap2):
            kinds.apply_search_params(index, manifest["kind"], manifest.get("params", {}))
            recall, n = approximate_recall(index)
            checks.append(("recall", recall >= MIN_RECALL,
                           f"{manifest['kind']} recall@1 {recall:.3f} against exact search on {n} re-visits "
                           f"of stored descriptors (at least {MIN_RECALL} expected)"))
    finally:
        meta.close()
    if encoder is not None:
        try:
            check_compatible(manifest, encoder.spec, encoder.weights_digest, str(index_dir))
            checks.append(("encoder", True, f"spec and weights digest {encoder.weights_digest[:16]}... agree"))
        except RprError as e:
            checks.append(("encoder", False, str(e)))
    return checks


MIN_RECALL = 0.99  # the index issue's target for approximate search


def approximate_recall(index, queries: int = 1000, noise: float = 0.2, seed: int = 0,
                       block: int = 20_000) -> tuple[float, int]:
    """Recall@1 of ``index`` (an ``IndexIDMap2``) against exact search, on its own descriptors.

    Queries are stored descriptors a step of norm ~``noise`` away (0.2: a re-visit of a mapped
    place, on this map's real descriptor distribution rather than on benchmark vectors); a
    query counts as found when the index's best score is within 1e-5 of the exact best. The
    stored descriptors are read and scored ``block`` at a time, so a 1M map costs tens of MB
    more than the index itself, not another copy of it.

    Returns:
        (recall, number of queries).
    """
    inner = faiss.downcast_index(index.index)
    if isinstance(inner, faiss.IndexIVF):
        inner.make_direct_map()  # on this in-memory copy only: verify never writes the index
    n, d = inner.ntotal, inner.d
    rng = np.random.default_rng(seed)
    rows = np.sort(rng.choice(n, min(queries, n), replace=False))
    picked = np.stack([inner.reconstruct(int(r)) for r in rows])
    q = picked + rng.normal(0, noise / np.sqrt(d), picked.shape)
    q = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)
    best = np.full(len(q), -np.inf, np.float32)
    for start in range(0, n, block):
        stored = inner.reconstruct_n(start, min(block, n - start))
        best = np.maximum(best, (q @ stored.T).max(axis=1))
    scores, _ = index.search(q, 1)
    return float(np.mean(scores[:, 0] >= best - 1e-5)), len(q)
