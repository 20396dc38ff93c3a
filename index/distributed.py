"""``rpr-index build MAP --ray auto|ADDRESS``: encode a map on a Ray cluster, write the index here.

The driver (this process) does what a local build does (:func:`index.build.build_index`):
it lists the map's items, keeps the work directory of finished chunks, builds FAISS and
swaps the finished folder in atomically. Only the encoding step is replaced: chunks of
``batch_size`` items go to CPU actors (one per core by default), each of which loads the
encoder once and returns, per item, the descriptor and the registration cloud that
verification stores, exactly as :func:`index.build.load_entry` makes them locally.

* **Inputs travel with the tasks.** The driver reads each scan's bytes and sends them
  (through Ray's object store), so workers need neither the map nor the driver's scratch
  files (a bag's keyframes) on a shared file system; they need the same ``rpr`` install.
  The weights travel the same way, and every worker's weights digest is checked against
  the driver's before it gets work.
* **Byte-equal to a local build.** A cloud's descriptor depends on its own points and on
  the size of the forward pass it is part of (measured: a cloud alone and the same cloud in
  a pair differ in the last bits; which cloud it is paired with does not matter). Workers
  encode in full forward passes of the encoder's ``chunk`` (padding with a copy where a
  chunk's kept clouds do not fill one); at the end the driver works out which clouds a
  fresh local build would have encoded in a shorter pass (the tail of each batch) and has
  just those encoded again in passes of that size. The result does not depend on how the
  work was split, which workers died, or on resumes.
* **Resumable.** Each finished chunk is saved to the build's work directory as it arrives
  (``index.build``'s chunk files), so a killed driver resumes with the same command. A
  worker that dies (its process or its node) costs only its chunks in flight: they go to
  the other workers and a replacement actor is started, up to ``retries`` deaths in all.

Ray is imported only here, and this module only when ``--ray`` is given.
"""

from __future__ import annotations

import logging
import os
import socket
import tempfile
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from index.build import (
    EncoderLike,
    _init_work,
    _load_work,
    _resume_key,
    _save_chunk,
    build_index,
    load_entry,
)
from index.clouds import StoredCloud
from index.errors import IndexMismatchError
from index.sources import MapItem
from model.errors import ConfigError, RprError
from model.preprocess import PrepareConfig
from registration import RegistrationConfig

log = logging.getLogger(__name__)

INSTALL_HINT = "pip install 'rpr[ray]'"


class RayClusterError(RprError):
    """The Ray cluster cannot be reached, or its workers died more often than allowed."""

    code = "ray_cluster"


def import_ray() -> Any:
    """The ``ray`` module, or a ConfigError that says how to install it."""
    try:
        import ray
    except ImportError as e:
        raise ConfigError(f"--ray needs Ray, which is not installed here ({e}); install it with "
                          f"{INSTALL_HINT}") from None
    return ray


@dataclass(frozen=True)
class EncoderFactory:
    """Makes the encoder on a worker: the checkpoint's bytes travel with the factory.

    ``weights`` None means the seeded untrained network (what the driver uses when no
    weights file exists); ``chunk`` is the clouds per forward pass.
    """

    weights: bytes | None = None
    chunk: int = 2

    @classmethod
    def for_weights(cls, weights: str | Path | None, chunk: int = 2) -> EncoderFactory:
        """The factory of the encoder ``Encoder.from_pretrained(weights)`` loads here."""
        from model.weights import DEFAULT_WEIGHTS

        path = Path(weights) if weights is not None else (DEFAULT_WEIGHTS if DEFAULT_WEIGHTS.is_file() else None)
        if path is not None and not path.is_file():
            from model.errors import CheckpointError

            raise CheckpointError(f"{path}: no such weights file")
        return cls(weights=path.read_bytes() if path is not None else None, chunk=chunk)

    def __call__(self) -> EncoderLike:
        from model.encoder import Encoder, set_encoder_threads

        set_encoder_threads(1)  # one actor per CPU: one torch thread each (see set_encoder_threads)
        if self.weights is None:
            return Encoder.from_pretrained(None, chunk=self.chunk)
        with tempfile.TemporaryDirectory(prefix="rpr-weights-") as tmp:
            path = Path(tmp) / "weights.pt"
            path.write_bytes(self.weights)
            return Encoder.from_pretrained(path, chunk=self.chunk)


def forward_sizes(n: int, batch_size: int, chunk: int) -> list[int]:
    """The forward-pass size each of ``n`` clouds gets in a fresh local build.

    The local build encodes the kept clouds in batches of ``batch_size``; the encoder splits
    each batch into passes of ``chunk`` clouds, the last pass of a batch possibly shorter.
    """
    sizes: list[int] = []
    for b0 in range(0, n, batch_size):
        length = min(batch_size, n - b0)
        for j0 in range(0, length, chunk):
            s = min(chunk, length - j0)
            sizes += [s] * s
    return sizes


def short_passes(n: int, batch_size: int, chunk: int) -> list[list[int]]:
    """Positions (among the kept clouds) of the passes a local build makes shorter than ``chunk``."""
    groups: list[list[int]] = []
    sizes = forward_sizes(n, batch_size, chunk)
    p = 0
    while p < n:
        s = sizes[p]
        if s != chunk:
            groups.append(list(range(p, p + s)))
        p += s
    return groups


class _EncodeWorker:
    """A Ray actor: loads the encoder once, prepares and encodes the chunks it is sent."""

    def __init__(self, factory, prepare_config: PrepareConfig,
                 registration_config: RegistrationConfig | None = None):
        self.encoder = factory()
        self.config = prepare_config
        self.registration = registration_config  # the stored clouds' settings (None: the defaults)
        self.chunk = getattr(self.encoder, "chunk", None)  # None: one pass per encode call

    def ready(self) -> dict:
        from index.manifest import package_version

        return {"pid": os.getpid(), "host": socket.gethostname(), "chunk": self.chunk,
                "weights_digest": self.encoder.weights_digest, "package": package_version()}

    def _load(self, entries: list[tuple[str, MapItem, bytes]]):
        kept, skipped = [], []
        for key, item, data in entries:
            try:
                cloud, stored = load_entry(item, self.config, data, registration=self.registration)
            except RprError as e:  # name the file, not "scan bytes"
                raise type(e)(str(e).replace("scan bytes", str(item.path))) from None
            if cloud is None:
                skipped.append(key)
            else:
                kept.append((key, cloud, stored))
        return kept, skipped

    def encode_chunk(self, entries: list[tuple[str, MapItem, bytes]], pass_size: int) -> dict:
        """Descriptors and stored clouds of the kept entries, in passes of ``pass_size`` clouds."""
        t0 = time.perf_counter()
        kept, skipped = self._load(entries)
        out = np.zeros((0, 0), np.float32)
        t1 = time.perf_counter()
        if kept:
            clouds = [c for _, c, _ in kept]
            pad = (-len(clouds)) % pass_size  # full passes only: see the module docstring
            out = np.asarray(self.encoder.encode(np.stack(clouds + [clouds[-1]] * pad)), np.float32)[:len(kept)]
        return {"keys": [k for k, _, _ in kept], "descriptors": out, "clouds": [s for _, _, s in kept],
                "skipped": skipped, "encode_s": time.perf_counter() - t1, "busy_s": time.perf_counter() - t0,
                "pid": os.getpid()}

    def encode_passes(self, groups: list[list[tuple[str, MapItem, bytes]]]) -> dict:
        """Each group encoded in one forward pass of its own size (the local build's short passes)."""
        keys, parts = [], []
        for group in groups:
            kept, skipped = self._load(group)
            if skipped or len(kept) != len(group):
                raise RuntimeError(f"a short pass changed on the worker: {len(kept)} kept, {len(skipped)} too sparse")
            keys += [k for k, _, _ in kept]
            parts.append(np.asarray(self.encoder.encode(np.stack([c for _, c, _ in kept])), np.float32))
        return {"keys": keys, "descriptors": np.concatenate(parts) if parts else np.zeros((0, 0), np.float32)}


@dataclass
class _Actor:
    handle: Any
    ready: Any  # the ObjectRef of ready() until it answered, then None
    inflight: int = 0
    info: dict = field(default_factory=dict)


class RayEncoder:
    """Encodes a build's items on Ray actors; pass :meth:`encode_items` to ``build_index(encode=...)``.

    Args:
        factory: makes the encoder on each worker (:class:`EncoderFactory`, or any picklable
            callable returning an ``EncoderLike``).
        workers: actors to run (default: the cluster's CPUs).
        retries: worker deaths tolerated over the whole build before it gives up.
        start_timeout_s: how long to wait for the first worker to load its encoder.
        cpus_per_worker: Ray CPUs each actor claims.
    """

    def __init__(self, factory, *, workers: int | None = None, retries: int = 3,
                 start_timeout_s: float = 300.0, cpus_per_worker: float = 1.0):
        if workers is not None and workers < 1:
            raise ConfigError(f"--ray-workers must be at least 1, found {workers}")
        if retries < 0:
            raise ConfigError(f"--ray-retries must be at least 0, found {retries}")
        self.factory = factory
        self.workers = workers
        self.retries = retries
        self.start_timeout_s = start_timeout_s
        self.cpus_per_worker = cpus_per_worker
        self.deaths: list[str] = []
        self.pids: set[int] = set()  # every worker process that did work (tests kill one)
        self.on_result = None  # called with each chunk's result on the driver (tests use it)

    # ------------------------------------------------------------- the actors
    def _start_actor(self, ray, config: PrepareConfig, registration: RegistrationConfig | None = None) -> _Actor:
        cls = ray.remote(num_cpus=self.cpus_per_worker, max_restarts=0, max_task_retries=0)(_EncodeWorker)
        handle = cls.remote(self.factory, config, registration)
        return _Actor(handle, handle.ready.remote())

    def _worker_count(self, ray) -> int:
        cpus = float(ray.cluster_resources().get("CPU", 0))
        fit = max(1, int(cpus // self.cpus_per_worker))
        if self.workers is None:
            return fit
        if self.workers > fit:
            log.warning("asked for %d Ray workers, the cluster has CPUs for %d: the others wait for CPUs",
                        self.workers, fit)
        return self.workers

    def encode_items(self, items: list[MapItem], encoder: EncoderLike, work_dir: Path, *, batch_size: int = 16,
                     workers: int = 2, progress: bool = True, prepare_config: PrepareConfig | None = None,
                     resume: bool = True, registration_config: RegistrationConfig | None = None
                     ) -> tuple[np.ndarray, list[StoredCloud | None], dict]:
        """:func:`index.build.encode_items` on the cluster (same arguments, same result).

        ``workers`` (the local reader threads) is unused: the actors read and prepare.
        """
        import shutil

        from tqdm import tqdm

        ray = import_ray()
        if batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {batch_size}")
        config = prepare_config or PrepareConfig()
        registration = registration_config or RegistrationConfig()
        spec = encoder.spec
        # clouds per forward pass: the encoder's chunk, or a whole batch for an encoder without one
        chunk_attr = getattr(encoder, "chunk", None)
        chunk = int(chunk_attr or batch_size)
        done = _load_work(work_dir, encoder, config, registration) if resume else {}
        if not resume:
            shutil.rmtree(work_dir, ignore_errors=True)
        _init_work(work_dir, encoder, config, registration)
        keys = [_resume_key(it) for it in items]
        by_key = dict(zip(keys, items, strict=True))
        todo = [k for k in keys if k not in done]
        resumed = len(items) - len(todo)
        if resumed:
            log.info("resuming: %d of %d submaps already encoded in %s", resumed, len(items), work_dir)
        chunks: deque[list[str]] = deque(todo[i:i + batch_size] for i in range(0, len(todo), batch_size))
        chunk_no = len(list(work_dir.glob("chunk-??????.npz")))
        skipped: set[str] = set()
        bar = tqdm(total=len(items), initial=resumed, unit="submap", desc="encoding on ray",
                   disable=not progress, dynamic_ncols=True)
        t0 = time.perf_counter()
        encode_s = busy_s = 0.0
        first_ready = 0.0  # when the first worker had loaded its encoder
        actors: list[_Actor] = []
        try:
            n_actors = min(self._worker_count(ray), len(chunks))  # none when all is resumed
            actors = [self._start_actor(ray, config, registration) for _ in range(n_actors)]
            pending: dict[Any, tuple[_Actor, str, Any]] = {}  # ref -> (actor, what, payload)
            for a in actors:
                pending[a.ready] = (a, "ready", None)
            last_ready = time.monotonic()

            def entries(ks: list[str]) -> list[tuple[str, MapItem, bytes]]:
                return [(k, by_key[k], _read_bytes(by_key[k])) for k in ks]

            def feed(a: _Actor) -> None:
                while a.ready is None and a.inflight < 2 and chunks:  # one running, one queued
                    ks = chunks.popleft()
                    pending[a.handle.encode_chunk.remote(entries(ks), chunk)] = (a, "chunk", ks)
                    a.inflight += 1

            def replace(a: _Actor, err: Exception) -> None:
                self.deaths.append(f"{a.info.get('host', '?')} pid {a.info.get('pid', '?')}: {_first_line(err)}")
                log.warning("a Ray worker died (%d of %d tolerated): %s", len(self.deaths), self.retries,
                            self.deaths[-1])
                # its other tasks fail the same way and are put back as their errors arrive
                if a in actors:
                    actors.remove(a)
                    ray.kill(a.handle, no_restart=True)
                if len(self.deaths) > self.retries:
                    raise RayClusterError(
                        f"Ray workers died {len(self.deaths)} times, more than the {self.retries} tolerated "
                        f"(--ray-retries); last: {self.deaths[-1]}. {bar.n} of {len(items)} submaps are "
                        f"saved in {work_dir}: run the same command to resume")
                b = self._start_actor(ray, config, registration)
                actors.append(b)
                pending[b.ready] = (b, "ready", None)

            while pending:
                ready_refs, _ = ray.wait(list(pending), num_returns=1, timeout=5.0)
                if not ready_refs:
                    if not any(a.ready is None for a in actors) and time.monotonic() - last_ready > self.start_timeout_s:
                        raise RayClusterError(
                            f"no Ray worker became ready in {self.start_timeout_s:.0f} s (the cluster has "
                            f"{ray.cluster_resources().get('CPU', 0)} CPUs; each worker needs "
                            f"{self.cpus_per_worker}); {bar.n} of {len(items)} submaps are saved in {work_dir}")
                    continue
                ref = ready_refs[0]
                a, what, payload = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayTaskError as e:  # the task raised: the map's problem, not the cluster's
                    cause = getattr(e, "cause", None)
                    if isinstance(cause, RprError):
                        raise cause from None
                    raise RayClusterError(f"a Ray worker failed: {_first_line(e)}") from None
                except (ray.exceptions.RayActorError, ray.exceptions.WorkerCrashedError,
                        ray.exceptions.ObjectLostError, ray.exceptions.NodeDiedError) as e:
                    if what == "chunk":
                        chunks.appendleft(payload)  # another worker encodes it
                        a.inflight -= 1
                    if a in actors:
                        replace(a, e)
                    for b in actors:
                        feed(b)
                    continue
                if what == "ready":
                    a.ready, a.info = None, result
                    last_ready = time.monotonic()
                    first_ready = first_ready or time.perf_counter()
                    if result["weights_digest"] != encoder.weights_digest:
                        raise IndexMismatchError(
                            f"a Ray worker on {result['host']} loaded weights {result['weights_digest'][:12]}, "
                            f"the driver {encoder.weights_digest[:12]} (rpr {result['package']} there): "
                            f"install the same rpr on every node")
                    if result["chunk"] != chunk_attr:
                        raise IndexMismatchError(f"a Ray worker encodes {result['chunk']} clouds a pass, the driver {chunk_attr}")
                    feed(a)
                    continue
                a.inflight -= 1
                self.pids.add(result["pid"])
                out = np.asarray(result["descriptors"], np.float32)
                if result["keys"]:
                    try:
                        spec.check(out)
                    except ValueError as e:
                        raise IndexMismatchError(f"the encoder's output does not follow its own spec: {e}") from None
                    _save_chunk(work_dir, chunk_no, result["keys"], out, result["clouds"])
                    chunk_no += 1
                    done.update((k, (d, c)) for k, d, c in zip(result["keys"], out, result["clouds"], strict=True))
                skipped.update(result["skipped"])
                encode_s += result["encode_s"]
                busy_s += result["busy_s"]
                bar.update(len(payload))
                bar.set_postfix_str(f"{(bar.n - resumed) / (time.perf_counter() - t0):.2f} submaps/s, "
                                    f"{len(actors)} workers")
                if self.on_result is not None:
                    self.on_result(result)
                feed(a)
                if not chunks and all(w != "chunk" for _, w, _ in pending.values()):
                    break  # every chunk is in; workers still starting are not needed

            kept = [k for k in keys if k in done]
            groups = short_passes(len(kept), batch_size, chunk)
            if groups:
                self._short_passes(ray, actors, (config, registration), [[kept[p] for p in g] for g in groups],
                                   entries, done)
        finally:
            bar.close()
            for a in actors:
                try:
                    ray.kill(a.handle, no_restart=True)
                except Exception:  # already gone
                    pass
        wall = time.perf_counter() - t0
        kept = [k for k in keys if k in done]
        descriptors = (np.stack([done[k][0] for k in kept]).astype(np.float32) if kept
                       else np.zeros((0, spec.dim), np.float32))
        names = [by_key[k].key for k in todo if k in skipped]
        if names:
            log.warning("left out %d of %d scans with too few points after preprocessing", len(names), len(items))
        stats = {
            "encoded": len(todo) - len(names), "resumed": resumed, "too_sparse": names,
            "encode_s": round(encode_s, 3), "wall_s": round(wall, 3),
            "submaps_per_s": round(len(todo) / wall, 2) if todo and wall > 0 else None,
            "encoder_submaps_per_s": round(len(todo) / encode_s, 2) if todo and encode_s > 0 else None,
            # the workers' share of their time in the encoder, summed over workers: ~1 per busy worker
            "encoder_busy": round(encode_s / wall, 3) if wall > 0 and todo else None,
            "ray_workers": len(self.pids),  # the workers that did work (one ready early may do it all)
            "ray_worker_deaths": len(self.deaths),
            # the workers' start (Ray scheduling, imports, loading the encoder), and the rate after it
            "ray_start_s": round(first_ready - t0, 3) if first_ready else None,
            "ray_submaps_per_s": (round(len(todo) / (t0 + wall - first_ready), 2)
                                  if first_ready and todo and t0 + wall > first_ready else None),
        }
        return descriptors, [done[k][1] for k in kept], stats

    def _short_passes(self, ray, actors, configs, groups, entries, done) -> None:
        """Encode the local build's short passes again in passes of their own size (not saved:
        which passes are short depends on the whole map, so a resumed build works them out anew).
        ``configs``: the (preprocessing, registration) settings a replacement actor starts with."""
        config, registration = configs
        while True:  # ends by returning, or by raising once deaths pass self.retries
            live = [a for a in actors if a.ready is None]
            if not live:
                b = self._start_actor(ray, config, registration)
                actors.append(b)
                ray.get(b.ready, timeout=self.start_timeout_s)
                b.ready = None
                live = [b]
            parts = [groups[i::len(live)] for i in range(len(live))]
            refs = [a.handle.encode_passes.remote([entries(g) for g in part]) for a, part in zip(live, parts, strict=True) if part]
            try:
                for result in ray.get(refs):
                    for k, d in zip(result["keys"], result["descriptors"], strict=True):
                        done[k] = (np.asarray(d, np.float32), done[k][1])
                return
            except (ray.exceptions.RayActorError, ray.exceptions.WorkerCrashedError,
                    ray.exceptions.NodeDiedError) as e:
                self.deaths.append(_first_line(e))
                if len(self.deaths) > self.retries:
                    raise RayClusterError(f"Ray workers died {len(self.deaths)} times, more than the "
                                          f"{self.retries} tolerated; last: {self.deaths[-1]}") from None
                actors[:] = [a for a in actors if a not in live]


def connect(address: str, *, runtime_env: dict | None = None) -> bool:
    """Connect this process to Ray; True when this call did (and should shut it down).

    ``auto``: the cluster named by ``RAY_ADDRESS`` or started on this machine with ``ray start``,
    else a local one for this build. Any other value is a cluster address (``HOST:PORT`` of
    the head's GCS, or ``ray://HOST:PORT`` for Ray Client), checked for reachability first
    so that a wrong address fails in seconds with a clear message.

    Raises:
        ConfigError: Ray is not installed.
        RayClusterError: the address cannot be reached or Ray refuses the connection.
    """
    ray = import_ray()
    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": False}
    if runtime_env:
        kwargs["runtime_env"] = runtime_env
    if address == "auto":
        try:
            ray.init(address="auto", **kwargs)
        except ConnectionError:
            log.info("no running Ray cluster found: starting a local one for this build")
            ray.init(include_dashboard=False, **kwargs)
        return True
    _check_reachable(address)
    try:
        ray.init(address=address, **kwargs)
    except Exception as e:  # ConnectionError, RuntimeError, grpc errors: all "cannot use that cluster"
        raise RayClusterError(f"cannot connect to the Ray cluster at {address}: {_first_line(e)}") from None
    return True


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise ConfigError(f"--ray expects auto, HOST:PORT or ray://HOST:PORT, found {address!r}")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise RayClusterError(f"cannot reach the Ray cluster at {address} ({e.strerror or e}); is "
                              f"`ray start --head` running there and the port open?") from None


def build_index_on_ray(map_dir: str | Path, out_dir: str | Path, encoder: EncoderLike, *, address: str = "auto",
                       factory=None, ray_workers: int | None = None, retries: int = 3,
                       runtime_env: dict | None = None, ray_encoder: RayEncoder | None = None,
                       **build_kwargs) -> dict:
    """:func:`index.build.build_index` with the encoding done on a Ray cluster.

    Args:
        encoder: the driver's encoder: its spec, digest and config go into the manifest, and
            every worker's must match.
        address: ``auto`` or a cluster address (see :func:`connect`).
        factory: makes the encoder on each worker (default: ``EncoderFactory.for_weights`` of
            the packaged weights, chunked as ``encoder``).
        ray_workers, retries: the actors and the deaths tolerated (see :class:`RayEncoder`).
        build_kwargs: the rest of ``build_index``'s keyword arguments.

    Returns:
        ``build_index``'s summary plus ``ray_workers`` and ``ray_worker_deaths``.
    """
    import_ray()  # before any work, with the install hint
    if factory is None:
        factory = EncoderFactory.for_weights(None, chunk=int(getattr(encoder, "chunk", 2)))
    remote = ray_encoder or RayEncoder(factory, workers=ray_workers, retries=retries)
    owned = connect(address, runtime_env=runtime_env)
    try:
        return build_index(map_dir, out_dir, encoder, encode=remote.encode_items, **build_kwargs)
    finally:
        if owned:
            import ray

            ray.shutdown()


def _read_bytes(item: MapItem) -> bytes:
    from model.errors import ScanFormatError

    try:
        return Path(item.path).read_bytes()
    except FileNotFoundError:
        raise ScanFormatError(f"{item.path}: no such file") from None
    except IsADirectoryError:
        raise ScanFormatError(f"{item.path}: is a directory, expected a scan file") from None


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}"[:300]
