"""An asyncio micro-batcher: requests that arrive close together share one encoder call.

Each request puts its clouds on a bounded queue and awaits a future. One consumer task waits
for a free encoder worker, takes the first waiting group and runs the encoder on that worker's
thread so the event loop keeps serving. Batches are formed only when a worker is free, so
requests that arrive while every worker is busy join the next batch instead of queueing behind
each other one by one.

How much goes into one batch depends on the number of workers:

- one worker (a GPU, or one worker using every core): wait at most ``max_wait`` for more
  clouds, up to ``max_batch``, since batching is the only way to share the hardware;
- several workers (the CPU default): no waiting, and the waiting clouds are shared evenly over
  the workers, ``ceil(waiting / workers)`` each, because two calls side by side finish sooner
  than one call of twice the size when the encoder's cost per cloud hardly falls with the batch.

A full queue raises :class:`OverloadedError` at once (the route answers 503) instead of piling
up work. Every submitted future is resolved: with descriptors, with the encoder's error, or with
:class:`NotReadyError` when the batcher stops.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from service.errors import NotReadyError, OverloadedError

log = logging.getLogger(__name__)


@dataclass
class _Job:
    clouds: np.ndarray  # (n, P, 3)
    future: asyncio.Future
    enqueued: float = field(default_factory=time.perf_counter)


@dataclass(frozen=True)
class BatchResult:
    """One group's descriptors and how its batch went."""

    descriptors: np.ndarray  # (n, dim) float32
    encode_ms: float  # the encoder call that held this group
    wait_ms: float  # from enqueue to the start of that call
    batch_size: int  # clouds in that call, this group's and others'


class MicroBatcher:
    """Group concurrent encode requests into batches, off the event loop.

    Args:
        encode: ``(n, P, 3) -> (n, dim)``; called from up to ``workers`` threads at once.
        max_batch: most clouds per call (a group larger than this runs alone).
        max_wait_s: longest wait for more clouds once one is waiting.
        max_queue: most clouds waiting; past it :meth:`submit` raises ``OverloadedError``.
        workers: encoder calls in flight at once.
        executor: the threads to run them on (at least ``workers`` of them, already set up for
            torch, see ``model.encoder.set_encoder_threads``); default: a pool of its own.
        on_batch: optional ``(batch_size, seconds)`` callback, for metrics.
    """

    def __init__(self, encode: Callable[[np.ndarray], np.ndarray], *, max_batch: int = 16,
                 max_wait_s: float = 0.002, max_queue: int = 64, workers: int = 1,
                 executor: ThreadPoolExecutor | None = None,
                 on_batch: Callable[[int, float], None] | None = None):
        if workers < 1:
            raise ValueError(f"workers must be at least 1, found {workers}")
        self._encode = encode
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self.max_queue = max_queue
        self.workers = workers
        self._on_batch = on_batch
        self._jobs: asyncio.Queue[_Job] | None = None
        self._waiting = 0  # clouds queued, not yet taken by the consumer
        self._task: asyncio.Task | None = None
        self._free: asyncio.Semaphore | None = None  # one permit per idle worker
        self._calls: set[asyncio.Task] = set()  # encoder calls in flight
        self._own_pool = executor is None
        self._pool = executor or ThreadPoolExecutor(max_workers=workers, thread_name_prefix="rpr-encode")

    @property
    def depth(self) -> int:
        """Clouds waiting for the encoder."""
        return self._waiting

    @property
    def busy(self) -> int:
        """Encoder calls in flight."""
        return len(self._calls)

    async def start(self) -> None:
        """Start the consumer task on the running loop."""
        self._jobs = asyncio.Queue()
        self._free = asyncio.Semaphore(self.workers)
        self._task = asyncio.create_task(self._run(), name="rpr-batcher")

    async def stop(self) -> None:
        """Stop taking work: calls in flight finish, what is still queued fails, threads are released.

        A stopped batcher cannot be started again when it owns its thread pool.
        """
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            await asyncio.wait({task})  # not `await task`: that would swallow a cancel aimed at us
        if self._calls:
            await asyncio.gather(*self._calls, return_exceptions=True)
        if self._jobs is not None:
            while not self._jobs.empty():
                _fail(self._jobs.get_nowait())
        self._waiting = 0
        if self._own_pool:
            self._pool.shutdown(wait=True)

    async def submit(self, clouds: np.ndarray) -> BatchResult:
        """Encode ``clouds`` (n, P, 3), batched with whatever else is waiting.

        Raises:
            OverloadedError: the queue holds ``max_queue`` clouds already.
            NotReadyError: the batcher is not running.
        """
        if self._jobs is None or self._task is None or self._task.done():
            raise NotReadyError("the encoder is not running")
        n = len(clouds)
        # A group bigger than the whole queue is still accepted when the queue is empty.
        if self._waiting and self._waiting + n > self.max_queue:
            raise OverloadedError(
                f"the encoder queue holds {self._waiting} clouds, limit {self.max_queue}; retry shortly")
        job = _Job(clouds, asyncio.get_running_loop().create_future())
        self._waiting += n
        self._jobs.put_nowait(job)
        return await job.future

    async def _run(self) -> None:
        assert self._jobs is not None and self._free is not None
        loop = asyncio.get_running_loop()
        carry: _Job | None = None  # a job that did not fit the previous batch
        batch: list[_Job] = []
        try:
            while True:
                await self._free.acquire()  # form a batch only once a worker can take it
                first = carry or await self._jobs.get()
                carry = None
                batch, size = [first], len(first.clouds)
                limit, wait_s = self._limit()
                deadline = loop.time() + wait_s
                while size < limit:
                    job = await self._next_job(deadline - loop.time())
                    if job is None:
                        break
                    if size + len(job.clouds) > limit:
                        carry = job
                        break
                    batch.append(job)
                    size += len(job.clouds)
                self._waiting -= size
                call = asyncio.create_task(self._dispatch(loop, batch))
                batch = []
                self._calls.add(call)
        except asyncio.CancelledError:
            for job in [*batch, *([carry] if carry else [])]:  # taken off the queue, never dispatched
                _fail(job)
            raise

    def _limit(self) -> tuple[int, float]:
        """(most clouds for the batch being formed, how long to wait for more); see the module doc."""
        if self.workers == 1:
            return self.max_batch, self.max_wait_s
        share = -(-self._waiting // self.workers)  # what is waiting (first job included), shared
        return max(1, min(self.max_batch, share)), 0.0

    async def _next_job(self, timeout: float) -> _Job | None:
        """The next queued job, waiting at most ``timeout`` seconds; None when there is none."""
        assert self._jobs is not None
        if timeout <= 0:
            try:
                return self._jobs.get_nowait()
            except asyncio.QueueEmpty:
                return None
        try:
            # asyncio.timeout, not wait_for: on 3.11 wait_for can swallow the consumer's own
            # cancellation when get() has just finished, and stop() would then wait forever
            async with asyncio.timeout(timeout):
                return await self._jobs.get()
        except TimeoutError:
            return None

    async def _dispatch(self, loop: asyncio.AbstractEventLoop, batch: list[_Job]) -> None:
        assert self._free is not None
        try:
            await self._call(loop, batch)
        except Exception:
            log.exception("encoder batch of %d requests failed outside the encoder", len(batch))
        finally:
            for job in batch:  # whatever went wrong, nobody waits forever
                if not job.future.done():
                    job.future.set_exception(NotReadyError("the encoder call was aborted; retry"))
            self._calls.discard(asyncio.current_task())  # before the permit: `busy` reads _calls
            self._free.release()

    async def _call(self, loop: asyncio.AbstractEventLoop, batch: list[_Job]) -> None:
        live = [j for j in batch if not j.future.cancelled()]  # clients that went away
        if not live:
            return
        clouds = live[0].clouds if len(live) == 1 else np.concatenate([j.clouds for j in live])
        start = time.perf_counter()
        try:
            out = await loop.run_in_executor(self._pool, self._encode, clouds)
        except Exception as exc:  # one failed call must not stop the consumer
            log.exception("encoder call failed for a batch of %d", len(clouds))
            for j in live:
                if not j.future.done():
                    j.future.set_exception(exc)
            return
        seconds = time.perf_counter() - start
        offset = 0
        for j in live:
            n = len(j.clouds)
            if not j.future.done():
                j.future.set_result(BatchResult(out[offset:offset + n], seconds * 1e3,
                                                (start - j.enqueued) * 1e3, len(clouds)))
            offset += n
        if self._on_batch is not None:  # after the answers: a metrics failure must not lose them
            self._on_batch(len(clouds), seconds)


def _fail(job: _Job) -> None:
    if not job.future.done():
        job.future.set_exception(NotReadyError("the service is shutting down"))
