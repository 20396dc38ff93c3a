"""What the service loads once and shares with every request, and the dependencies that hand it out.

The :class:`Runtime` lives on ``app.state.runtime``; its :meth:`~Runtime.start` and
:meth:`~Runtime.stop` are the lifespan. Routes never read it directly for what they work on:
they ask for it through the small ``get_*`` dependencies below, so a test can replace any of
them with ``app.dependency_overrides[get_index] = lambda: fake``.

Index lifetime: each request leases the index that is current when it starts (see
:func:`get_index`) and keeps it to its end, so an admin reload swaps the index atomically while
requests in flight finish on the old one. The old index is closed once its last lease ends.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import logging
import threading
from collections.abc import AsyncIterator, Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, TypeVar

import numpy as np
from fastapi import Depends, Request

from service.batcher import MicroBatcher
from service.errors import NotReadyError
from service.metrics import Metrics
from service.settings import ServiceSettings

if TYPE_CHECKING:  # faiss is imported when the first index is opened, after torch
    from index.store import MapIndex

log = logging.getLogger("rpr.service")

T = TypeVar("T")


def open_index(index_dir: Path, encoder: Any) -> MapIndex:
    """Open ``index_dir`` for ``encoder``, refusing one built for another spec or other weights."""
    from index.store import MapIndex

    return MapIndex.open(index_dir, expected_spec=encoder.spec,
                         expected_weights_digest=encoder.weights_digest)


def load_encoder(weights: Path | None) -> Any:
    """The encoder of ``weights`` (None: the packaged or seeded weights)."""
    from model.encoder import Encoder

    return Encoder.from_pretrained(weights=str(weights) if weights else None)


def _encode_pool(settings: ServiceSettings) -> ThreadPoolExecutor:
    """The encoder's worker threads, each set to ``torch_threads`` before its first torch call.

    Loading, warm-up and encoding all run here, never on the event loop's thread or the
    preprocessing pool: every other thread that touched torch would add an OpenMP team, and
    more team threads than cores make libgomp give up spin-waiting (see set_encoder_threads).
    """
    from model.encoder import set_encoder_threads

    return ThreadPoolExecutor(settings.encode_workers, thread_name_prefix="rpr-encode",
                              initializer=set_encoder_threads, initargs=(settings.torch_threads,))


def _prepare_pool(settings: ServiceSettings) -> ThreadPoolExecutor:
    from index.store import set_search_threads

    return ThreadPoolExecutor(settings.prepare_threads, thread_name_prefix="rpr-prepare",
                              initializer=set_search_threads, initargs=(1,))


def _warm_up(encoder: Any) -> None:
    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(int(getattr(encoder, "n_points", 4096)), 3))
    cloud = (cloud - cloud.mean(axis=0)) / np.linalg.norm(cloud - cloud.mean(axis=0), axis=1).max()
    encoder.encode(cloud[None])


def _warm_up_kernels(verification: bool) -> None:
    """Compile the numba loops of preprocessing and, where used, registration (seconds on a cold
    cache, e.g. a read-only install) before the first request instead of in it."""
    from model.preprocess import prepare

    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-30, 30, (20000, 2)), rng.normal(-1.7, 0.02, 20000)]
    scan = np.concatenate([ground, rng.uniform([-30, -30, -1], [30, 30, 8], (20000, 3))])
    prepare(scan)
    if verification:
        from registration import limit_blas_threads, register

        limit_blas_threads(1)
        register(scan, scan + [0.5, 0.0, 0.0])


class _IndexSlot:
    """One opened index and the number of requests using it; closed once retired and unused."""

    def __init__(self, index: MapIndex):
        self.index = index
        self._users = 0
        self._retired = False
        self._lock = threading.Lock()

    def acquire(self) -> None:
        with self._lock:
            self._users += 1

    def release(self) -> None:
        with self._lock:
            self._users -= 1
            close = self._retired and self._users == 0
        if close:
            self._close()

    def retire(self) -> None:
        """No new request gets this index; it is closed now, or when its last user releases it."""
        with self._lock:
            if self._retired:
                return
            self._retired = True
            close = self._users == 0
        if close:
            self._close()

    def _close(self) -> None:
        try:
            self.index.close()
        except Exception:  # a failed close must not fail the request that happened to be last
            log.exception("closing index %s failed", getattr(self.index, "index_id", "?"))
        else:
            log.info("index closed", extra={"index_id": getattr(self.index, "index_id", None)})


@dataclass
class Runtime:
    """What the lifespan loads, shared by every request."""

    settings: ServiceSettings
    metrics: Metrics
    encoder: Any = None
    batcher: MicroBatcher | None = None
    pool: ThreadPoolExecutor | None = None  # parsing, preprocessing, search
    encode_pool: ThreadPoolExecutor | None = None  # the encoder's workers: all torch work runs here
    weights_source: str | None = None
    reload_lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    replica: str | None = None  # "i/N" under rpr-serve --replicas (GET /ready says it)
    index_on_disk: str | None = None  # the index_id in index_dir when watched (service.replicas)
    _watcher: asyncio.Task | None = field(default=None, repr=False)
    _slot: _IndexSlot | None = field(default=None, repr=False)

    @property
    def index(self) -> MapIndex | None:
        """The current index (None before start and after stop)."""
        return self._slot.index if self._slot is not None else None

    @property
    def ready(self) -> bool:
        return self.batcher is not None and self._slot is not None and self.encoder is not None

    def require_ready(self) -> None:
        if not self.ready:
            raise NotReadyError("the encoder and the index are still loading (or shutting down)")

    @contextmanager
    def lease_index(self) -> Iterator[MapIndex]:
        """The current index, kept open until the ``with`` block ends even if a reload replaces it.

        Call it on the event loop's thread (as an async dependency does): reading the current
        slot and counting the new user then happen with no reload in between.
        """
        slot = self._slot
        if slot is None:
            raise NotReadyError("the index is still loading (or shutting down)")
        slot.acquire()
        try:
            yield slot.index
        finally:
            slot.release()

    def swap_index(self, new: MapIndex) -> MapIndex | None:
        """Make ``new`` the current index; the previous one is closed once no request uses it."""
        old, self._slot = self._slot, _IndexSlot(new)
        if old is None:
            return None
        old.retire()
        return old.index

    def _drop_index(self) -> None:
        old, self._slot = self._slot, None
        if old is not None:
            old.retire()

    async def run(self, fn: Callable[..., T], *args: Any) -> T:
        """Run CPU work on the preprocessing pool, keeping the request id for its logs.

        A thread cannot be stopped: when the caller is cancelled (a client that went away), it
        still waits for the work to finish, so that the request's lease on the index outlives
        every thread that uses it.
        """
        ctx = contextvars.copy_context()
        future = asyncio.get_running_loop().run_in_executor(self.pool, ctx.run, fn, *args)
        try:
            return await asyncio.shield(future)
        except asyncio.CancelledError:
            await asyncio.wait({future})
            raise

    async def start(self, encoder: Any = None, *,
                    load: Callable[[Path | None], Any] = load_encoder) -> None:
        """Load the encoder (unless given) and the index, warm up, start the batcher.

        Raises:
            ConfigError: a missing index folder or weights file.
            IndexMismatchError, IndexCorruptError: an index that does not fit the encoder.
        """
        s = self.settings
        s.check_paths()
        loop = asyncio.get_running_loop()
        self.encode_pool = _encode_pool(s)
        try:
            self.encoder = encoder if encoder is not None else await loop.run_in_executor(
                self.encode_pool, load, s.weights)
            self.weights_source = str(getattr(self.encoder, "source", s.weights or "default"))
            self.swap_index(open_index(s.index_dir, self.encoder))
            self.pool = _prepare_pool(s)
            # the first forward pass of each worker is slow; pay it before serving
            await asyncio.gather(*(loop.run_in_executor(self.encode_pool, _warm_up, self.encoder)
                                   for _ in range(s.encode_workers)))
            await loop.run_in_executor(self.pool, _warm_up_kernels,
                                       self.index is not None and self.index.has_clouds)
            self.batcher = MicroBatcher(self.encoder.encode, max_batch=s.max_batch,
                                        max_wait_s=s.max_wait_ms / 1e3, max_queue=s.queue_size,
                                        workers=s.encode_workers, executor=self.encode_pool,
                                        on_batch=self.metrics.observe_batch)
            self.metrics.queue_depth.set_function(lambda: self.batcher.depth if self.batcher else 0)
            self.metrics.encoders_busy.set_function(lambda: self.batcher.busy if self.batcher else 0)
            await self.batcher.start()
            if s.watch_index_s:  # a rebuilt index folder is reloaded (service.replicas)
                from service.replicas import manifest_index_id, watch_index

                self.index_on_disk = manifest_index_id(s.index_dir)  # /ready has it from the start
                self._watcher = asyncio.create_task(watch_index(self, s.watch_index_s))
            index = self.index
            assert index is not None
            log.info("ready", extra={"index_dir": str(s.index_dir), "index_id": index.index_id,
                                     "submaps": index.info().get("count"),
                                     "weights_digest": self.encoder.weights_digest,
                                     "encode_workers": s.encode_workers,
                                     "torch_threads": s.torch_threads})
        except BaseException:  # a failed start must not leave worker threads (or the index) behind
            self.encode_pool.shutdown(wait=False, cancel_futures=True)
            if self.pool is not None:
                self.pool.shutdown(wait=False, cancel_futures=True)
            self._drop_index()
            raise

    async def stop(self) -> None:
        """Stop the batcher (calls in flight finish; what is queued gets 503), release the threads."""
        if self._watcher is not None:
            self._watcher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._watcher
            self._watcher = None
        try:
            if self.batcher is not None:
                await self.batcher.stop()
        finally:
            if self.pool is not None:
                self.pool.shutdown(wait=False, cancel_futures=True)
            if self.encode_pool is not None:  # idle once stop() returned
                self.encode_pool.shutdown(wait=False, cancel_futures=True)
            self.batcher = None
            self._drop_index()


# ---------------------------------------------------------------- dependencies

def get_runtime(request: Request) -> Runtime:
    """The app's runtime (``app.state.runtime``)."""
    return request.app.state.runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


def get_settings(rt: RuntimeDep) -> ServiceSettings:
    return rt.settings


def get_metrics(rt: RuntimeDep) -> Metrics:
    return rt.metrics


def get_encoder(rt: RuntimeDep) -> Any:
    """The loaded encoder; 503 while it is loading."""
    if rt.encoder is None:
        raise NotReadyError("the encoder is still loading (or shutting down)")
    return rt.encoder


def get_batcher(rt: RuntimeDep) -> MicroBatcher:
    """The running micro-batcher; 503 while the service starts or stops."""
    if rt.batcher is None:
        raise NotReadyError("the encoder and the index are still loading (or shutting down)")
    return rt.batcher


async def get_index(rt: RuntimeDep) -> AsyncIterator[MapIndex]:
    """This request's index, leased until the route has answered (a reload meanwhile closes it after).

    503 unless the whole service is ready, as before the routes took dependencies. Async on
    purpose: it must run on the event loop's thread (see :meth:`Runtime.lease_index`).
    """
    rt.require_ready()
    with rt.lease_index() as index:
        yield index


SettingsDep = Annotated[ServiceSettings, Depends(get_settings)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
EncoderDep = Annotated[Any, Depends(get_encoder)]
BatcherDep = Annotated[MicroBatcher, Depends(get_batcher)]
IndexDep = Annotated["MapIndex", Depends(get_index)]
