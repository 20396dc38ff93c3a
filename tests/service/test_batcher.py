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


def test_workers_run_calls_side_by_side_and_keep_answers_apart():
    fn = _SlowSum(0.1)

    async def go():
        b = MicroBatcher(fn, max_batch=1, max_wait_s=0.0, max_queue=8, workers=2)
        await b.start()
        t = time.perf_counter()
        out = await asyncio.gather(*(b.submit(_clouds([i])) for i in range(4)))
        wall = time.perf_counter() - t
        await b.stop()
        return out, wall

    out, wall = asyncio.run(go())
    assert [float(r.descriptors[0, 0]) for r in out] == [0, 1, 2, 3]
    assert len(fn.threads) == 2
    # 4 calls of 0.1 s: one worker needs 0.4 s, two need 0.2 s
    assert wall < 0.35, wall


def test_requests_arriving_while_workers_are_busy_join_the_next_batch():
    fn = _SlowSum(0.15)

    async def go():
        b = MicroBatcher(fn, max_batch=8, max_wait_s=0.0, max_queue=32, workers=1)
        await b.start()
        first = asyncio.create_task(b.submit(_clouds([0])))
        await asyncio.sleep(0.05)  # the only worker is busy with the first
        rest = [asyncio.create_task(b.submit(_clouds([i]))) for i in range(1, 6)]
        await asyncio.gather(first, *rest)
        await b.stop()

    asyncio.run(go())
    assert fn.sizes == [1, 5]  # not five batches of one queued behind each other


def test_stop_lets_calls_in_flight_finish_and_fails_the_queued():
    from service.errors import NotReadyError

    fn = _SlowSum(0.2)

    async def go():
        b = MicroBatcher(fn, max_batch=1, max_wait_s=0.0, max_queue=8, workers=1)
        await b.start()
        running = asyncio.create_task(b.submit(_clouds([1])))
        await asyncio.sleep(0.05)
        queued = asyncio.create_task(b.submit(_clouds([2])))
        await asyncio.sleep(0)
        await b.stop()
        return await running, await asyncio.gather(queued, return_exceptions=True)

    done, (queued,) = asyncio.run(go())
    assert float(done.descriptors[0, 0]) == 1
    assert isinstance(queued, NotReadyError)


def test_workers_must_be_positive():
    with pytest.raises(ValueError, match="at least 1"):
        MicroBatcher(_SlowSum(), workers=0)


def test_waiting_clouds_are_shared_among_idle_workers():
    fn = _SlowSum(0.1)

    async def go():
        b = MicroBatcher(fn, max_batch=16, max_wait_s=0.01, max_queue=32, workers=2)
        await b.start()
        out = await asyncio.gather(*(b.submit(_clouds([i])) for i in range(4)))
        await b.stop()
        return out

    out = asyncio.run(go())
    assert [float(r.descriptors[0, 0]) for r in out] == [0, 1, 2, 3]
    # shared over the workers (at most ceil(4 / 2) each), not one call of 4
    assert max(fn.sizes) == 2 and sum(fn.sizes) == 4 and len(fn.threads) == 2


def test_a_single_worker_waits_max_wait_for_more_clouds():
    fn = _SlowSum(0.01)

    async def go():
        b = MicroBatcher(fn, max_batch=8, max_wait_s=0.3, max_queue=8, workers=1)
        await b.start()
        first = asyncio.create_task(b.submit(_clouds([1])))
        await asyncio.sleep(0.05)  # well inside the wait
        second = await b.submit(_clouds([2]))
        await first
        await b.stop()
        return second

    assert asyncio.run(go()).batch_size == 2 and fn.sizes == [2]


def test_several_workers_do_not_wait_for_more():
    fn = _SlowSum(0.01)

    async def go():
        b = MicroBatcher(fn, max_batch=8, max_wait_s=5.0, max_queue=8, workers=2)
        await b.start()
        t = time.perf_counter()
        await b.submit(_clouds([1]))
        waited = time.perf_counter() - t
        await b.stop()
        return waited

    assert asyncio.run(go()) < 1.0  # an idle second worker makes waiting pointless


def test_stop_while_a_batch_is_being_gathered_does_not_hang():
    # the consumer is cancelled inside its wait for more jobs, right after one arrived
    fn = _SlowSum(0.01)

    async def go():
        b = MicroBatcher(fn, max_batch=8, max_wait_s=0.5, max_queue=32, workers=1)
        await b.start()
        tasks = [asyncio.create_task(b.submit(_clouds([i]))) for i in range(4)]
        await asyncio.sleep(0)
        await asyncio.wait_for(b.stop(), 5)
        return await asyncio.gather(*tasks, return_exceptions=True)

    for _ in range(5):
        results = asyncio.run(go())
        assert len(results) == 4  # each either answered or refused, none left hanging


def test_a_failure_outside_the_encoder_resolves_every_request():
    from service.errors import NotReadyError

    calls = []

    def bad_metrics(size, seconds):
        calls.append(size)
        raise RuntimeError("metrics backend down")

    async def go():
        b = MicroBatcher(_SlowSum(0.01), max_batch=8, max_wait_s=0.05, max_queue=8, workers=1,
                         on_batch=bad_metrics)
        await b.start()
        answered = await b.submit(_clouds([3]))  # the metrics fail after the answer is set
        # clouds of different shapes cannot be concatenated into one batch
        mixed = await asyncio.gather(b.submit(np.zeros((1, 1, 1))), b.submit(np.zeros((1, 2, 1))),
                                     return_exceptions=True)
        after = await b.submit(_clouds([4]))
        await b.stop()
        return answered, mixed, after

    answered, mixed, after = asyncio.run(go())
    assert float(answered.descriptors[0, 0]) == 3 and calls
    assert all(isinstance(r, NotReadyError) for r in mixed)
    assert float(after.descriptors[0, 0]) == 4  # the consumer kept going


def test_stop_passes_on_a_cancel_aimed_at_its_caller():
    async def go():
        b = MicroBatcher(_SlowSum(0.5), max_batch=1, max_wait_s=0.0, max_queue=8, workers=1)
        await b.start()
        running = asyncio.create_task(b.submit(_clouds([1])))
        await asyncio.sleep(0.05)
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(b.stop(), 0.1)  # stop waits for the 0.5 s call in flight
        # stopping was cut short: the call in flight is abandoned and its request told so
        return await asyncio.gather(running, return_exceptions=True)

    from service.errors import NotReadyError

    [result] = asyncio.run(go())
    assert isinstance(result, NotReadyError)


def test_submit_after_the_consumer_died_is_refused():
    from service.errors import NotReadyError

    async def go():
        b = MicroBatcher(_SlowSum(0.01), workers=1)
        await b.start()
        b._task.cancel()
        await asyncio.sleep(0)
        with pytest.raises(NotReadyError):
            await b.submit(_clouds([1]))
        await b.stop()

    asyncio.run(go())
