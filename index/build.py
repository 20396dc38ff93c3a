"""Building, extending and shrinking a map index: read -> prepare -> encode -> FAISS + SQLite.

Reading and preprocessing run in a thread pool (numpy and file reads release the GIL) a
bounded window ahead of the encoder, which takes batches in the calling thread, so the
encoder never waits for input once the window is full. Every encoded batch is saved to a
work directory next to the output, so an interrupted build resumes without re-encoding
what is done. The finished index is written to a staging directory and swapped in
atomically: a crash or Ctrl-C at any point leaves the previous index intact.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from collections import deque
from collections.abc import Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from types import SimpleNamespace
from typing import Protocol

import numpy as np

from datasets.files import replace_dir, staging_dir
from index import kinds
from index.errors import IndexError_, IndexMismatchError
from index.lock import writer_lock
from index.records import SubmapRecord
from index.sources import MapItem, read_map
from index.store import MapIndex, write_index_dir
from model.io import read_scan
from model.preprocess import PrepareConfig, prepare
from model.spec import DescriptorSpec

log = logging.getLogger(__name__)


class EncoderLike(Protocol):
    """What the builder needs of ``model.encoder.Encoder``."""

    spec: DescriptorSpec
    weights_digest: str

    @property
    def config(self) -> dict: ...

    def encode(self, clouds: np.ndarray) -> np.ndarray: ...


def work_dir_for(out_dir: Path) -> Path:
    """Where partial results of a build of ``out_dir`` are kept until it completes."""
    out_dir = Path(out_dir)
    return out_dir.parent / f".{out_dir.name}.work"


def build_index(map_dir: str | Path, out_dir: str | Path, encoder: EncoderLike, *, kind: str = "auto",
                batch_size: int = 16, workers: int = 2, progress: bool = True, fmt: str | None = None,
                prepare_config: PrepareConfig | None = None, resume: bool = True) -> dict:
    """Encode every scan of ``map_dir`` and write a complete index to ``out_dir``.

    Args:
        map_dir: a map folder (see ``index.sources`` for the layouts).
        out_dir: the index directory; an existing index there is replaced atomically at the end.
        encoder: an ``Encoder`` (or anything with ``spec``, ``weights_digest``, ``config``, ``encode``).
        kind: "auto", "flat", "hnsw" or "ivf".
        batch_size: clouds per ``encoder.encode`` call.
        workers: threads reading and preprocessing scans (0 reads in the calling thread).
        progress: show a tqdm bar with submaps per second.
        fmt: scan format for a plain folder (default: from the suffix).
        prepare_config: preprocessing of raw scans (benchmark-form clouds pass through).
        resume: reuse batches encoded by an interrupted build of the same ``out_dir``.

    Returns:
        A summary: count, kind, kind_reason, layout, encoded, resumed, timings and throughput.
    """
    Path(out_dir).resolve().parent.mkdir(parents=True, exist_ok=True)  # a new index may need its parent
    with writer_lock(out_dir, "build"):
        t0 = time.perf_counter()
        out_dir = Path(out_dir)
        layout, items = read_map(map_dir, fmt)
        prepare_config = prepare_config or PrepareConfig()
        chosen, reason = kinds.choose_kind(kind, len(items))
        log.info("index kind %s (%s)", chosen, reason)
        descriptors, stats = encode_items(items, encoder, work_dir_for(out_dir), batch_size=batch_size,
                                          workers=workers, progress=progress, prepare_config=prepare_config,
                                          resume=resume)
        ids = np.arange(len(items), dtype=np.int64)
        index, params = kinds.make_index(chosen, encoder.spec.dim, train=descriptors)
        index.add_with_ids(descriptors, ids)
        records = [_record(int(i), it) for i, it in zip(ids, items, strict=True)]
        manifest = _commit(out_dir, index, records, encoder=encoder, kind=chosen, params=params,
                           next_id=len(items), sources=[str(Path(map_dir).resolve())],
                           preprocess=prepare_config.to_dict(), kind_requested=kind)
        shutil.rmtree(work_dir_for(out_dir), ignore_errors=True)
        wall = time.perf_counter() - t0
        return {"index_dir": str(out_dir), "index_id": manifest["index_id"], "layout": layout,
                "count": len(items), "kind": chosen, "kind_reason": reason, **stats,
                "total_s": round(wall, 3)}


def add_to_index(index_dir: str | Path, more_dir: str | Path, encoder: EncoderLike, *, batch_size: int = 16,
                 workers: int = 2, progress: bool = True, fmt: str | None = None,
                 prepare_config: PrepareConfig | None = None, resume: bool = True) -> dict:
    """Append the scans of ``more_dir`` to an existing index (new ids follow the largest ever used).

    Scans whose source file is already in the index are skipped. The index must have been
    built with the same encoder weights (IndexMismatchError otherwise).
    """
    with writer_lock(index_dir, "add"):
        index_dir = Path(index_dir)
        current = MapIndex.open(index_dir, expected_spec=encoder.spec,
                                expected_weights_digest=encoder.weights_digest, mmap=False)
        try:
            manifest = current.manifest
            prepare_config = prepare_config or PrepareConfig(**manifest.get("preprocess", {}))
            records = current.records()
            index = current.faiss_index
        finally:
            current.close()
        layout, items = read_map(more_dir, fmt)
        known = {r.source for r in records}
        fresh = [it for it in items if str(it.path.resolve()) not in known]
        if len(fresh) < len(items):
            log.info("skipping %d scans already in the index", len(items) - len(fresh))
        descriptors, stats = encode_items(fresh, encoder, work_dir_for(index_dir), batch_size=batch_size,
                                          workers=workers, progress=progress, prepare_config=prepare_config,
                                          resume=resume)
        next_id = int(manifest.get("next_id", max((r.id for r in records), default=-1) + 1))
        ids = np.arange(next_id, next_id + len(fresh), dtype=np.int64)
        kind, params = manifest["kind"], manifest["params"]
        switch = kinds.kind_for_new_size(manifest.get("kind_requested"), kind, params, len(records) + len(fresh))
        if switch is not None:  # rebuild FAISS from what it holds plus the new descriptors
            kind, reason = switch
            log.info("index kind %s (%s)", kind, reason)
            all_ids = np.concatenate([kinds.stored_ids(index), ids])
            all_vectors = np.concatenate([kinds.stored_vectors(index), descriptors])
            index, params = kinds.make_index(kind, index.d, train=all_vectors)
            index.add_with_ids(all_vectors, all_ids)
        elif len(fresh):
            index.add_with_ids(descriptors, ids)
        if kind == "hnsw":  # also a kind named by the user: search as a fresh build of this size would
            params = kinds.grown_hnsw_params(params, len(records) + len(fresh))
            kinds.apply_search_params(index, kind, params)
        records += [_record(int(i), it) for i, it in zip(ids, fresh, strict=True)]
        new_manifest = _commit(index_dir, index, records, encoder=encoder, kind=kind,
                               params=params, next_id=next_id + len(fresh),
                               sources=manifest.get("sources", []) + [str(Path(more_dir).resolve())],
                               preprocess=prepare_config.to_dict(),
                               kind_requested=manifest.get("kind_requested"))
        shutil.rmtree(work_dir_for(index_dir), ignore_errors=True)
        return {"index_dir": str(index_dir), "index_id": new_manifest["index_id"], "layout": layout,
                "added": len(fresh), "skipped": len(items) - len(fresh), "count": len(records),
                "kind": kind, "kind_reason": switch[1] if switch else "kept",
                "ids": [int(ids[0]), int(ids[-1])] if len(ids) else [], **stats}


def remove_from_index(index_dir: str | Path, ids: Iterable[int]) -> dict:
    """Remove submaps by id; FAISS is rebuilt from the remaining descriptors (no encoder needed).

    Raises:
        IndexError_: when some ids are not in the index (nothing is removed then).
    """
    with writer_lock(index_dir, "remove"):
        index_dir = Path(index_dir)
        current = MapIndex.open(index_dir, expected_spec=None, mmap=False)
        try:
            manifest = current.manifest
            records = current.records()
            index = current.faiss_index
        finally:
            current.close()
        drop = {int(i) for i in ids}
        unknown = sorted(drop - {r.id for r in records})
        if unknown:
            raise IndexError_(f"{index_dir}: ids {_short(unknown)} are not in the index (it holds {len(records)} submaps); nothing removed")
        stored = kinds.stored_ids(index)
        vectors = kinds.stored_vectors(index)
        keep = ~np.isin(stored, np.fromiter(drop, dtype=np.int64))
        kept_vectors = np.ascontiguousarray(vectors[keep])
        kind = manifest["kind"]
        switch = kinds.kind_for_new_size(manifest.get("kind_requested"), kind, manifest["params"],
                                         int(keep.sum()))
        if switch is not None:
            kind = switch[0]
            log.info("index kind %s (%s)", kind, switch[1])
        new_index, params = kinds.make_index(kind, index.d,
                                             train=kept_vectors if len(kept_vectors) else vectors)
        if keep.any():
            new_index.add_with_ids(kept_vectors, stored[keep])
        kept_records = [r for r in records if r.id not in drop]

        # the new manifest names the encoder that made the stored descriptors
        made_by = SimpleNamespace(spec=DescriptorSpec.from_dict(manifest["spec"]), config=manifest["encoder"]["config"],
                                  weights_digest=manifest["encoder"]["weights_digest"])
        new_manifest = _commit(index_dir, new_index, kept_records, encoder=made_by, kind=kind,
                               params=params if switch is not None else (params or manifest["params"]),
                               next_id=manifest["next_id"], sources=manifest.get("sources", []),
                               preprocess=manifest.get("preprocess", {}),
                               kind_requested=manifest.get("kind_requested"))
        return {"index_dir": str(index_dir), "index_id": new_manifest["index_id"], "removed": len(drop),
                "count": len(kept_records), "kind": kind}


def encode_items(items: list[MapItem], encoder: EncoderLike, work_dir: Path, *, batch_size: int = 16,
                 workers: int = 2, progress: bool = True, prepare_config: PrepareConfig | None = None,
                 resume: bool = True) -> tuple[np.ndarray, dict]:
    """Descriptors of ``items`` in their order, encoding only what ``work_dir`` does not hold yet.

    Returns:
        ((n, dim) float32 descriptors, stats with encoded, resumed, encode_s, wall_s,
        submaps_per_s and encoder_busy, the share of the wall time spent inside the encoder).
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be at least 1, got {batch_size}")
    prepare_config = prepare_config or PrepareConfig()
    spec = encoder.spec
    done = _load_work(work_dir, encoder, prepare_config) if resume else {}
    if not resume:
        shutil.rmtree(work_dir, ignore_errors=True)
    _init_work(work_dir, encoder, prepare_config)
    keys = [_resume_key(it) for it in items]
    todo = [(k, it) for k, it in zip(keys, items, strict=True) if k not in done]
    resumed = len(items) - len(todo)
    if resumed:
        log.info("resuming: %d of %d submaps already encoded in %s", resumed, len(items), work_dir)

    from tqdm import tqdm

    bar = tqdm(total=len(items), initial=resumed, unit="submap", desc="encoding", disable=not progress,
               dynamic_ncols=True)
    t0 = time.perf_counter()
    encode_s = 0.0
    chunk_no = len(list(work_dir.glob("chunk-??????.npz")))

    def flush(batch: list[tuple[str, np.ndarray]]) -> None:
        nonlocal encode_s, chunk_no
        t = time.perf_counter()
        out = np.asarray(encoder.encode(np.stack([c for _, c in batch])), dtype=np.float32)
        encode_s += time.perf_counter() - t
        try:
            spec.check(out)
        except ValueError as e:
            raise IndexMismatchError(f"the encoder's output does not follow its own spec: {e}") from None
        _save_chunk(work_dir, chunk_no, [k for k, _ in batch], out)
        chunk_no += 1
        done.update(zip((k for k, _ in batch), out, strict=True))
        bar.update(len(batch))
        # tqdm shows s/submap below one a second; say submaps/s always
        bar.set_postfix_str(f"{(bar.n - resumed) / (time.perf_counter() - t0):.2f} submaps/s")

    try:
        batch: list[tuple[str, np.ndarray]] = []
        for key, cloud in _prepared(todo, workers, prepare_config, window=max(2 * batch_size, 4 * workers)):
            batch.append((key, cloud))
            if len(batch) == batch_size:
                flush(batch)
                batch = []
        if batch:
            flush(batch)
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    descriptors = (np.stack([done[k] for k in keys]).astype(np.float32) if keys
                   else np.zeros((0, spec.dim), np.float32))
    stats = {
        "encoded": len(todo), "resumed": resumed, "encode_s": round(encode_s, 3), "wall_s": round(wall, 3),
        "submaps_per_s": round(len(todo) / wall, 2) if len(todo) and wall > 0 else None,
        "encoder_submaps_per_s": round(len(todo) / encode_s, 2) if len(todo) and encode_s > 0 else None,
        "encoder_busy": round(encode_s / wall, 3) if wall > 0 and len(todo) else None,
    }
    return descriptors, stats


def _prepared(todo: list[tuple[str, MapItem]], workers: int, config: PrepareConfig, window: int):
    """Yield (key, prepared cloud) in order, reading up to ``window`` scans ahead in threads."""
    if workers <= 0:
        for key, item in todo:
            yield key, load_cloud(item, config)
        return
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="rpr-read") as pool:
        pending: deque[tuple[str, Future]] = deque()
        source = iter(todo)
        try:
            while True:
                while len(pending) < window:
                    nxt = next(source, None)
                    if nxt is None:
                        break
                    pending.append((nxt[0], pool.submit(load_cloud, nxt[1], config)))
                if not pending:
                    return
                key, fut = pending.popleft()
                yield key, fut.result()
        finally:
            for _, fut in pending:  # on error or interrupt, do not finish reading the rest
                fut.cancel()


def load_cloud(item: MapItem, config: PrepareConfig) -> np.ndarray:
    """Read one scan and bring it into the network's input form."""
    return prepare(read_scan(item.path, item.fmt), config)


def _record(submap_id: int, it: MapItem) -> SubmapRecord:
    return SubmapRecord(id=submap_id, source=str(it.path.resolve()), run=it.run, timestamp=int(it.timestamp),
                        x=float(it.x), y=float(it.y), z=float(it.z), qw=it.qw, qx=it.qx, qy=it.qy,
                        qz=it.qz, yaw=it.yaw)


def _commit(target: Path, index, records: list[SubmapRecord], *, encoder, kind: str, params: dict,
            next_id: int, sources: list[str], preprocess: dict, kind_requested: str | None) -> dict:
    staged = staging_dir(target)
    try:
        manifest = write_index_dir(staged, index, records, spec=encoder.spec, encoder_config=encoder.config,
                                   weights_digest=encoder.weights_digest, kind=kind, params=params,
                                   next_id=next_id, sources=sources, preprocess=preprocess,
                                   kind_requested=kind_requested)
        replace_dir(staged, target)
    finally:
        shutil.rmtree(staged, ignore_errors=True)
    log.info("wrote index %s: %d submaps, kind %s, id %s", target, len(records), kind, manifest["index_id"])
    return manifest


def _work_state(encoder: EncoderLike, config: PrepareConfig) -> dict:
    return {"weights_digest": encoder.weights_digest, "spec": encoder.spec.to_dict(),
            "preprocess": config.to_dict()}


def _init_work(work_dir: Path, encoder: EncoderLike, config: PrepareConfig) -> None:
    work_dir.mkdir(parents=True, exist_ok=True)
    (work_dir / "state.json").write_text(json.dumps(_work_state(encoder, config), sort_keys=True))


def _load_work(work_dir: Path, encoder: EncoderLike, config: PrepareConfig) -> dict[str, np.ndarray]:
    """Descriptors saved by an earlier, interrupted run with the same encoder and preprocessing."""
    state_file = work_dir / "state.json"
    if not state_file.is_file():
        return {}
    try:
        state = json.loads(state_file.read_text())
    except json.JSONDecodeError:
        state = None
    if state != _work_state(encoder, config):
        log.info("discarding %s: made with other weights or preprocessing", work_dir)
        shutil.rmtree(work_dir, ignore_errors=True)
        return {}
    done: dict[str, np.ndarray] = {}
    for chunk in sorted(work_dir.glob("chunk-??????.npz")):
        try:
            with np.load(chunk, allow_pickle=False) as z:
                done.update(zip(z["keys"].tolist(), z["descriptors"], strict=True))
        except Exception as e:  # a chunk cut short by a crash: encode its submaps again
            log.warning("ignoring unreadable partial result %s (%s)", chunk, e)
    return done


def _save_chunk(work_dir: Path, n: int, keys: list[str], descriptors: np.ndarray) -> None:
    tmp = work_dir / f"chunk-{n:06d}.tmp.npz"
    np.savez(tmp, keys=np.array(keys), descriptors=descriptors)
    tmp.rename(work_dir / f"chunk-{n:06d}.npz")  # whole chunks only, even if killed mid-write


def _resume_key(item: MapItem) -> str:
    # a changed file (size or mtime) must be encoded again
    st = item.path.stat() if item.path.exists() else None
    stamp = f"{st.st_size}:{st.st_mtime_ns}" if st else "missing"
    return hashlib.sha1(f"{item.key}|{stamp}".encode()).hexdigest()


def _short(values: list[int], n: int = 10) -> str:
    text = ", ".join(map(str, values[:n]))
    return text + (f", ... ({len(values)} in all)" if len(values) > n else "")

