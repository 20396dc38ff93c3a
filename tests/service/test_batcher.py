"""The micro-batcher on its own: grouping, bounded queue, failures that do not stop it."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest

from service.batcher import MicroBatcher
from service.errors import OverloadedError


class _SlowSum:
    """A real encode function (row sums) that takes a fixed time and records its batch sizes."""

    def __init__(self, seconds: float = 0.05):
        self.seconds = seconds
        self.sizes: list[int] = []
        self.threads: set[str] = set()

    def __call__(self, clouds: np.ndarray) -> np.ndarray:
        self.sizes.append(len(clouds))
        self.threads.add(threading.current_thread().name)
        time.sleep(self.seconds)
        if np.isnan(clouds).any():
            raise ValueError("nan")
        return clouds.reshape(len(clouds), -1).sum(axis=1, keepdims=True)


def _clouds(values):
    return np.array(values, dtype=np.float64).reshape(-1, 1, 1)


def test_concurrent_submissions_are_batched_in_order():
    fn = _SlowSum()

    async def go():
        b = MicroBatcher(fn, max_batch=8, max_wait_s=0.02, max_queue=32)
        await b.start()
        out = await asyncio.gather(*(b.submit(_clouds([i])) for i in range(6)))
        await b.stop()
        return out

    out = asyncio.run(go())
    assert [float(r.descriptors[0, 0]) for r in out] == [0, 1, 2, 3, 4, 5]
    assert fn.sizes == [6] and all(r.batch_size == 6 for r in out)
    assert all(name.startswith("rpr-encode") for name in fn.threads)  # never on the event loop


def test_batches_never_exceed_max_batch():
    fn = _SlowSum(0.01)

    async def go():
        b = MicroBatcher(fn, max_batch=4, max_wait_s=0.02, max_queue=64)
        await b.start()
        out = await asyncio.gather(*(b.submit(_clouds([i, i])) for i in range(5)))
        await b.stop()
        return out

    out = asyncio.run(go())
    assert max(fn.sizes) <= 4 and sum(fn.sizes) == 10
    assert [r.descriptors.ravel().tolist() for r in out] == [[i, i] for i in range(5)]


def test_full_queue_raises_overloaded_at_once():
    fn = _SlowSum(0.2)

    async def go():
        b = MicroBatcher(fn, max_batch=1, max_wait_s=0.0, max_queue=2)
        await b.start()
        first = asyncio.create_task(b.submit(_clouds([1])))
        await asyncio.sleep(0.05)  # the consumer takes it; the queue is empty again
        waiting = [asyncio.create_task(b.submit(_clouds([i]))) for i in (2, 3)]
        await asyncio.sleep(0)
        assert b.depth == 2
        with pytest.raises(OverloadedError, match="limit 2"):
            await b.submit(_clouds([4]))
        results = await asyncio.gather(first, *waiting)
        await b.stop()
        return results

    results = asyncio.run(go())
    assert [float(r.descriptors[0, 0]) for r in results] == [1, 2, 3]


def test_a_failing_batch_fails_its_requests_only():
    fn = _SlowSum(0.01)

    async def go():
        b = MicroBatcher(fn, max_batch=1, max_wait_s=0.0, max_queue=8)
        await b.start()
        with pytest.raises(ValueError):
            await b.submit(_clouds([np.nan]))
        ok = await b.submit(_clouds([7]))
        await b.stop()
        return ok

    assert float(asyncio.run(go()).descriptors[0, 0]) == 7
