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
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from types import SimpleNamespace
from typing import Protocol

import numpy as np

from datasets.errors import DatasetError
from datasets.files import replace_dir, staging_dir
from index import kinds
from index.calibration_state import CALIBRATION_KEY
from index.clouds import CloudReader, CloudWriter, StoredCloud
from index.errors import IndexError_, IndexMismatchError
from index.lock import writer_lock
from index.manifest import write_manifest
from index.records import SubmapRecord
from index.registration_settings import settings_of
from index.sources import MapItem, read_source
from index.store import MapIndex, write_index_dir
from index.verification_settings import MANIFEST_KEY as VERIFICATION_KEY
from index.verification_settings import check_verification
from model.errors import PointCountError
from model.io import read_scan
from model.preprocess import PrepareConfig, prepare
from model.spec import DescriptorSpec
from registration import RegistrationConfig, RegistrationInputError
from registration import prepare as prepare_registration

log = logging.getLogger(__name__)

# Benchmark-form submaps are normalised to the unit ball; their registration clouds are scaled
# by this nominal radius (metres) so the metric registration settings apply, and marked
# non-metric: a pose verified on them is known up to scale.
NOMINAL_SUBMAP_RADIUS_M = 25.0


class EncoderLike(Protocol):
    """What the builder needs of ``model.encoder.Encoder``."""

    spec: DescriptorSpec
    weights_digest: str

    @property
    def config(self) -> dict: ...

    def encode(self, clouds: np.ndarray) -> np.ndarray: ...


def scan_dir_for(out_dir: Path) -> Path:
    """Where the keyframe scans of a bag are kept while an index of it is built."""
    out_dir = Path(out_dir)
    return out_dir.parent / f".{out_dir.name}.scans"


def work_dir_for(out_dir: Path) -> Path:
    """Where partial results of a build of ``out_dir`` are kept until it completes."""
    out_dir = Path(out_dir)
    return out_dir.parent / f".{out_dir.name}.work"


def build_index(map_dir: str | Path, out_dir: str | Path, encoder: EncoderLike, *, kind: str = "auto",
                batch_size: int = 16, workers: int = 2, progress: bool = True, fmt: str | None = None,
                prepare_config: PrepareConfig | None = None, resume: bool = True, drive_options=None,
                encode: Callable[..., tuple[np.ndarray, list[StoredCloud | None], dict]] | None = None,
                registration_config: RegistrationConfig | None = None,
                verification: dict | None = None) -> dict:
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
        drive_options: ``index.drives.DriveOptions`` for a bag or a scan folder with a trajectory.
        encode: what encodes the items, with the signature and result of :func:`encode_items`
            (the default); ``index.distributed`` plugs its Ray encoder in here, so listing the
            map, the work directory, the FAISS index and the atomic commit stay this function's.
        registration_config: how the entries' registration clouds are prepared (default:
            ``RegistrationConfig()``, 60 m; ``index.registration_settings.registration_config_for_sensor``
            gives a sensor's, as ``rpr-index build --sensor`` does). Its cloud settings go into the
            manifest's ``registration``, and queries are prepared with them.
        verification: the manifest's ``verification`` (``{"verify_k": N}``, the candidates a
            query verifies by default; ``index.verification_settings.verification_for``); None
            writes none (the default depth).

    Returns:
        A summary: count, kind, kind_reason, layout, encoded, resumed, timings and throughput,
        and for a recorded drive its description (``drive``: sensor, poses, keyframes).
    """
    if verification is not None:  # refuse, before any encoding, what could not be read back
        check_verification(verification)
    Path(out_dir).resolve().parent.mkdir(parents=True, exist_ok=True)  # a new index may need its parent
    with writer_lock(out_dir, "build"):
        t0 = time.perf_counter()
        out_dir = Path(out_dir)
        layout, items, drive = read_source(map_dir, fmt, drive_options, scan_dir_for(out_dir))
        prepare_config = prepare_config or PrepareConfig()
        registration_config = registration_config or RegistrationConfig()
        chosen, reason = kinds.choose_kind(kind, len(items))
        log.info("index kind %s (%s)", chosen, reason)
        descriptors, stored, stats = (encode or encode_items)(
            items, encoder, work_dir_for(out_dir), batch_size=batch_size, workers=workers,
            progress=progress, prepare_config=prepare_config, resume=resume,
            registration_config=registration_config)
        items = kept_items(items, stats, map_dir)
        ids = np.arange(len(items), dtype=np.int64)
        clouds = CloudWriter()
        for i, cloud in zip(ids, stored, strict=True):
            if cloud is not None:
                clouds.add(int(i), cloud)
        index, params = kinds.make_index(chosen, encoder.spec.dim, train=descriptors)
        index.add_with_ids(descriptors, ids)
        records = [_record(int(i), it) for i, it in zip(ids, items, strict=True)]
        manifest = _commit(out_dir, index, records, encoder=encoder, kind=chosen, params=params,
                           next_id=len(items), sources=[str(Path(map_dir).resolve())],
                           preprocess=prepare_config.to_dict(), kind_requested=kind, clouds=clouds,
                           drives=[drive] if drive else None, registration=settings_of(registration_config),
                           verification=verification)
        shutil.rmtree(work_dir_for(out_dir), ignore_errors=True)
        shutil.rmtree(scan_dir_for(out_dir), ignore_errors=True)
        wall = time.perf_counter() - t0
        return {"index_dir": str(out_dir), "index_id": manifest["index_id"], "layout": layout,
                "count": len(items), "kind": chosen, "kind_reason": reason, **stats,
                "total_s": round(wall, 3), "drive": drive}


def add_to_index(index_dir: str | Path, more_dir: str | Path, encoder: EncoderLike, *, batch_size: int = 16,
                 workers: int = 2, progress: bool = True, fmt: str | None = None,
                 prepare_config: PrepareConfig | None = None, resume: bool = True, drive_options=None,
                 registration_config: RegistrationConfig | None = None) -> dict:
    """Append the scans of ``more_dir`` to an existing index (new ids follow the largest ever used).

    Scans whose source file is already in the index are skipped. The index must have been
    built with the same encoder weights (IndexMismatchError otherwise). The new entries'
    registration clouds are prepared as the index's own were (its manifest's ``registration``;
    an index built before that was recorded: the 60 m defaults of the time);
    ``registration_config``, where given, must agree with them (IndexMismatchError otherwise:
    one map's entries and its queries share one preparation).
    """
    with writer_lock(index_dir, "add"):
        index_dir = Path(index_dir)
        current = MapIndex.open(index_dir, expected_spec=encoder.spec,
                                expected_weights_digest=encoder.weights_digest, mmap=False)
        try:
            manifest = current.manifest
            prepare_config = prepare_config or PrepareConfig.from_dict(manifest.get("preprocess", {}))
            stored_registration = current.registration_config
            if registration_config is not None and settings_of(registration_config) != settings_of(stored_registration):
                raise IndexMismatchError(
                    f"{index_dir}: its entries' registration clouds were prepared with "
                    f"{settings_of(stored_registration)}, the scans to add would be with "
                    f"{settings_of(registration_config)}; add them without other registration "
                    "settings, or rebuild the index with the new ones")
            registration_config = stored_registration
            records = current.records()
            index = current.faiss_index
            clouds = _copy_clouds(index_dir, {r.id for r in records})
        finally:
            current.close()
        layout, items, drive = read_source(more_dir, fmt, drive_options, scan_dir_for(index_dir))
        known = {r.source for r in records}
        fresh = [it for it in items if it.source_name not in known]
        if len(fresh) < len(items):
            log.info("skipping %d scans already in the index", len(items) - len(fresh))
        descriptors, stored, stats = encode_items(fresh, encoder, work_dir_for(index_dir), batch_size=batch_size,
                                                  workers=workers, progress=progress,
                                                  prepare_config=prepare_config, resume=resume,
                                                  registration_config=registration_config)
        present = len(items) - len(fresh)
        fresh = kept_items(fresh, stats, more_dir) if fresh else fresh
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
        for i, cloud in zip(ids, stored, strict=True):
            if cloud is not None:
                clouds.add(int(i), cloud)
        new_manifest = _commit(index_dir, index, records, encoder=encoder, kind=kind,
                               params=params, next_id=next_id + len(fresh),
                               sources=manifest.get("sources", []) + [str(Path(more_dir).resolve())],
                               preprocess=prepare_config.to_dict(),
                               kind_requested=manifest.get("kind_requested"), clouds=clouds,
                               drives=manifest.get("drives", []) + ([drive] if drive else []),
                               registration=settings_of(registration_config),
                               verification=manifest.get(VERIFICATION_KEY),
                               calibration=manifest.get(CALIBRATION_KEY))
        shutil.rmtree(work_dir_for(index_dir), ignore_errors=True)
        shutil.rmtree(scan_dir_for(index_dir), ignore_errors=True)
        return {"index_dir": str(index_dir), "index_id": new_manifest["index_id"], "layout": layout,
                "added": len(fresh), "skipped": present, "count": len(records),
                "kind": kind, "kind_reason": switch[1] if switch else "kept",
                "ids": [int(ids[0]), int(ids[-1])] if len(ids) else [],
                "calibration_kept": CALIBRATION_KEY in manifest, **stats}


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
            # the kept entries' clouds keep their settings (an old index's: now written out)
            registration = settings_of(current.registration_config)
            records = current.records()
            index = current.faiss_index
        finally:
            current.close()
        drop = {int(i) for i in ids}
        clouds = _copy_clouds(index_dir, {r.id for r in records} - drop)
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
                               kind_requested=manifest.get("kind_requested"), clouds=clouds,
                               drives=manifest.get("drives"), registration=registration,
                               verification=manifest.get(VERIFICATION_KEY),
                               calibration=manifest.get(CALIBRATION_KEY))
        return {"index_dir": str(index_dir), "index_id": new_manifest["index_id"], "removed": len(drop),
                "count": len(kept_records), "kind": kind, "calibration_kept": CALIBRATION_KEY in manifest}


def encode_items(items: list[MapItem], encoder: EncoderLike, work_dir: Path, *, batch_size: int = 16,
                 workers: int = 2, progress: bool = True, prepare_config: PrepareConfig | None = None,
                 resume: bool = True, registration_config: RegistrationConfig | None = None
                 ) -> tuple[np.ndarray, list[StoredCloud | None], dict]:
    """Descriptors and registration clouds of ``items`` in their order, encoding only what
    ``work_dir`` does not hold yet. Items too sparse to encode are left out (their keys are in
    ``stats["too_sparse"]``; :func:`kept_items` filters the list the same way). The clouds are
    prepared with ``registration_config`` (default ``RegistrationConfig()``).

    Returns:
        ((n, dim) float32 descriptors, the kept items' stored clouds (None where a scan has too
        few points to register), stats with encoded, resumed, too_sparse, encode_s, wall_s,
        submaps_per_s and encoder_busy, the share of the wall time spent inside the encoder).
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be at least 1, got {batch_size}")
    prepare_config = prepare_config or PrepareConfig()
    registration_config = registration_config or RegistrationConfig()
    spec = encoder.spec
    done = _load_work(work_dir, encoder, prepare_config, registration_config) if resume else {}
    if not resume:
        shutil.rmtree(work_dir, ignore_errors=True)
    _init_work(work_dir, encoder, prepare_config, registration_config)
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

    def flush(batch: list[tuple[str, np.ndarray, StoredCloud | None]]) -> None:
        nonlocal encode_s, chunk_no
        t = time.perf_counter()
        out = np.asarray(encoder.encode(np.stack([c for _, c, _ in batch])), dtype=np.float32)
        encode_s += time.perf_counter() - t
        try:
            spec.check(out)
        except ValueError as e:
            raise IndexMismatchError(f"the encoder's output does not follow its own spec: {e}") from None
        _save_chunk(work_dir, chunk_no, [k for k, _, _ in batch], out, [c for _, _, c in batch])
        chunk_no += 1
        done.update((k, (d, c)) for (k, _, c), d in zip(batch, out, strict=True))
        bar.update(len(batch))
        # tqdm shows s/submap below one a second; say submaps/s always
        bar.set_postfix_str(f"{(bar.n - resumed) / (time.perf_counter() - t0):.2f} submaps/s")

    skipped: list[str] = []  # the items' names (MapItem.key), for the summary and kept_items
    names = {k: it.key for k, it in todo}
    try:
        batch: list[tuple[str, np.ndarray, StoredCloud | None]] = []
        for key, (cloud, stored) in _prepared(todo, workers, prepare_config, registration_config,
                                              window=max(2 * batch_size, 4 * workers)):
            if cloud is None:  # too sparse: see load_entry
                skipped.append(names[key])
                bar.update(1)
                continue
            batch.append((key, cloud, stored))
            if len(batch) == batch_size:
                flush(batch)
                batch = []
        if batch:
            flush(batch)
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    keys = [k for k in keys if k in done]
    descriptors = (np.stack([done[k][0] for k in keys]).astype(np.float32) if keys
                   else np.zeros((0, spec.dim), np.float32))
    stored = [done[k][1] for k in keys]
    if skipped:
        log.warning("left out %d of %d scans with too few points after preprocessing", len(skipped), len(items))
    stats = {
        "encoded": len(todo) - len(skipped), "resumed": resumed, "too_sparse": skipped, "encode_s": round(encode_s, 3), "wall_s": round(wall, 3),
        "submaps_per_s": round(len(todo) / wall, 2) if len(todo) and wall > 0 else None,
        "encoder_submaps_per_s": round(len(todo) / encode_s, 2) if len(todo) and encode_s > 0 else None,
        "encoder_busy": round(encode_s / wall, 3) if wall > 0 and len(todo) else None,
    }
    return descriptors, stored, stats


def _prepared(todo: list[tuple[str, MapItem]], workers: int, config: PrepareConfig,
              registration: RegistrationConfig, window: int):
    """Yield (key, prepared cloud) in order, reading up to ``window`` scans ahead in threads."""
    if workers <= 0:
        for key, item in todo:
            yield key, load_entry(item, config, registration=registration)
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
                    pending.append((nxt[0], pool.submit(load_entry, nxt[1], config, registration=registration)))
                if not pending:
                    return
                key, fut = pending.popleft()
                yield key, fut.result()
        finally:
            for _, fut in pending:  # on error or interrupt, do not finish reading the rest
                fut.cancel()


def kept_items(items: list[MapItem], stats: dict, source: str | Path) -> list[MapItem]:
    """``items`` without those :func:`encode_items` left out; an error when none is left."""
    skipped = set(stats.get("too_sparse", ()))
    kept = [it for it in items if it.key not in skipped]
    if items and not kept:
        raise DatasetError(f"{source}: none of its {len(items)} scans has enough points left after "
                           f"preprocessing to be encoded (first: {items[0].key})")
    return kept


def load_cloud(item: MapItem, config: PrepareConfig) -> np.ndarray:
    """Read one scan and bring it into the network's input form."""
    return prepare(read_scan(item.path, item.fmt), config)


def load_entry(item: MapItem, config: PrepareConfig, data: bytes | None = None, *,
               registration: RegistrationConfig | None = None) -> tuple[np.ndarray | None, StoredCloud | None]:
    """One scan's network input and its registration cloud (None when too sparse to register).

    ``data``: the file's bytes, read elsewhere (a Ray worker gets them from the driver);
    default: read ``item.path``. ``registration``: the cloud's settings (default
    ``RegistrationConfig()``).

    A scan with too few points left after preprocessing (a narrow-view sensor facing a wall, a
    keyframe in an open field) gives ``(None, None)``: the build leaves it out and says so,
    instead of failing a whole map for one frame. Unreadable files still raise.
    """
    points = read_scan(item.path if data is None else data, item.fmt)
    try:
        cloud = prepare(points, config)
    except PointCountError as e:
        log.warning("leaving out %s: %s", item.key, e)
        return None, None
    return cloud, registration_cloud(points, benchmark_form=item.fmt == "oxford", config=registration)


def registration_cloud(points: np.ndarray, *, benchmark_form: bool = False,
                       config: RegistrationConfig | None = None) -> StoredCloud | None:
    """The stored registration form of a scan (sensor frame, metres) or a benchmark submap."""
    xyz = np.asarray(points, np.float64)[:, :3]
    unit = NOMINAL_SUBMAP_RADIUS_M if benchmark_form else 1.0
    try:
        reg = prepare_registration(xyz * unit, config or RegistrationConfig())
    except RegistrationInputError as e:
        log.warning("no registration cloud for a scan of %d points: %s", len(xyz), e)
        return None
    return StoredCloud(arrays=reg.to_compact(), metric=not benchmark_form, unit=unit)


def _copy_clouds(index_dir: Path, keep: set[int]) -> CloudWriter:
    """The stored clouds of the entries ``keep`` of an existing index (none if it has none)."""
    writer = CloudWriter()
    if CloudReader.present(index_dir):
        reader = CloudReader(index_dir)
        for entry_id in sorted(keep):
            cloud = reader.get(entry_id)
            if cloud is not None:
                writer.add(entry_id, StoredCloud({k: np.array(v) for k, v in cloud.arrays.items()},
                                                 cloud.metric, cloud.unit))
    return writer


def _record(submap_id: int, it: MapItem) -> SubmapRecord:
    return SubmapRecord(id=submap_id, source=it.source_name, run=it.run, timestamp=int(it.timestamp),
                        x=float(it.x), y=float(it.y), z=float(it.z), qw=it.qw, qx=it.qx, qy=it.qy,
                        qz=it.qz, yaw=it.yaw)


def _commit(target: Path, index, records: list[SubmapRecord], *, encoder, kind: str, params: dict,
            next_id: int, sources: list[str], preprocess: dict, kind_requested: str | None,
            clouds: CloudWriter | None = None, drives: list[dict] | None = None,
            registration: dict | None = None, verification: dict | None = None,
            calibration: dict | None = None) -> dict:
    staged = staging_dir(target)
    try:
        manifest = write_index_dir(staged, index, records, spec=encoder.spec, encoder_config=encoder.config,
                                   weights_digest=encoder.weights_digest, kind=kind, params=params,
                                   next_id=next_id, sources=sources, preprocess=preprocess,
                                   kind_requested=kind_requested, clouds=clouds, registration=registration)
        # none is part of the index id: what the recorded drives were (sensor, poses,
        # keyframes), how deep a query verifies by default, and the confidence model (kept
        # across add and remove: it was fit on the same sensor and kind of place, and a map
        # that lost it would answer with the uncalibrated default; `info` says it predates the change)
        if drives:
            manifest["drives"] = drives
        if verification is not None:
            manifest[VERIFICATION_KEY] = dict(verification)
        if calibration is not None:
            manifest[CALIBRATION_KEY] = dict(calibration)
        if drives or verification is not None or calibration is not None:
            write_manifest(staged, manifest)
        replace_dir(staged, target)
    finally:
        shutil.rmtree(staged, ignore_errors=True)
    log.info("wrote index %s: %d submaps, kind %s, id %s", target, len(records), kind, manifest["index_id"])
    return manifest


def _work_state(encoder: EncoderLike, config: PrepareConfig, registration: RegistrationConfig) -> dict:
    # the registration settings too: a resumed build must not mix clouds cropped at two ranges
    return {"weights_digest": encoder.weights_digest, "spec": encoder.spec.to_dict(),
            "preprocess": config.to_dict(), "registration": settings_of(registration)}


def _init_work(work_dir: Path, encoder: EncoderLike, config: PrepareConfig,
               registration: RegistrationConfig) -> None:
    work_dir.mkdir(parents=True, exist_ok=True)
    (work_dir / "state.json").write_text(json.dumps(_work_state(encoder, config, registration), sort_keys=True))


def _load_work(work_dir: Path, encoder: EncoderLike, config: PrepareConfig,
               registration: RegistrationConfig) -> dict[str, tuple[np.ndarray, StoredCloud | None]]:
    """Descriptors saved by an earlier, interrupted run with the same encoder, preprocessing and
    registration settings."""
    state_file = work_dir / "state.json"
    if not state_file.is_file():
        return {}
    try:
        state = json.loads(state_file.read_text())
    except json.JSONDecodeError:
        state = None
    if state != _work_state(encoder, config, registration):
        log.info("discarding %s: made with other weights, preprocessing or registration settings", work_dir)
        shutil.rmtree(work_dir, ignore_errors=True)
        return {}
    done: dict[str, tuple[np.ndarray, StoredCloud | None]] = {}
    for chunk in sorted(work_dir.glob("chunk-??????.npz")):
        try:
            with np.load(chunk, allow_pickle=False) as z:
                keys = z["keys"].tolist()
                done.update(zip(keys, zip(z["descriptors"], _chunk_clouds(z, len(keys)), strict=True),
                                strict=True))
        except Exception as e:  # a chunk cut short by a crash: encode its submaps again
            log.warning("ignoring unreadable partial result %s (%s)", chunk, e)
    return done


def _save_chunk(work_dir: Path, n: int, keys: list[str], descriptors: np.ndarray,
                clouds: list[StoredCloud | None]) -> None:
    tmp = work_dir / f"chunk-{n:06d}.tmp.npz"
    arrays: dict[str, np.ndarray] = {
        "has_cloud": np.array([c is not None for c in clouds], bool),
        "metric": np.array([c.metric if c else True for c in clouds], bool),
        "unit": np.array([c.unit if c else 1.0 for c in clouds], np.float32),
    }
    present = [c for c in clouds if c is not None]
    for name in (sorted(present[0].arrays) if present else []):
        parts = [np.asarray(c.arrays[name]) for c in present]
        arrays[f"cloud.{name}"] = np.concatenate(parts, axis=0)
        arrays[f"count.{name}"] = np.array([len(p) for p in parts], np.int64)
    arrays.update(keys=np.array(keys), descriptors=descriptors)
    np.savez(tmp, **arrays)  # type: ignore[arg-type]  # numpy's stub types **kwds as its flags
    tmp.rename(work_dir / f"chunk-{n:06d}.npz")  # whole chunks only, even if killed mid-write


def _resume_key(item: MapItem) -> str:
    # a changed file (size or mtime) must be encoded again
    st = item.path.stat() if item.path.exists() else None
    stamp = f"{st.st_size}:{st.st_mtime_ns}" if st else "missing"
    return hashlib.sha1(f"{item.key}|{stamp}".encode()).hexdigest()


def _short(values: list[int], n: int = 10) -> str:
    text = ", ".join(map(str, values[:n]))
    return text + (f", ... ({len(values)} in all)" if len(values) > n else "")



def _chunk_clouds(z, n: int) -> list[StoredCloud | None]:
    """The stored clouds saved with a work chunk by :func:`_save_chunk`."""
    if "has_cloud" not in z.files:  # a chunk of an older build: its entries get no cloud
        return [None] * n
    names = [f[len("cloud."):] for f in z.files if f.startswith("cloud.")]
    starts = {name: np.concatenate([[0], np.cumsum(z[f"count.{name}"])]) for name in names}
    rows = {name: z[f"cloud.{name}"] for name in names}
    out: list[StoredCloud | None] = []
    j = 0
    for has, metric, unit in zip(z["has_cloud"], z["metric"], z["unit"], strict=True):
        if not has:
            out.append(None)
            continue
        arrays = {name: rows[name][starts[name][j]:starts[name][j + 1]] for name in names}
        out.append(StoredCloud(arrays, bool(metric), float(unit)))
        j += 1
    return out
