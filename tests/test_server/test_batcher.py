"""Batcher semantics with a controllable compute function (no model, no timing assertions)."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from lcd.server.batcher import Batcher
from lcd.errors import DeadlineExceeded, Internal, InvalidInput, TooLarge, Unavailable
from lcd.server.telemetry import Metrics


class Compute:
    """Records batch sizes; returns rows * 2 + 1; optionally waits for ``gate`` or raises."""

    def __init__(self, gate: asyncio.Event | None = None, fail: Exception | None = None):
        self.batches: list[np.ndarray] = []
        self.gate = gate
        self.fail = fail
        self.started = asyncio.Event()

    async def __call__(self, batch: np.ndarray) -> np.ndarray:
        self.batches.append(batch.copy())
        self.started.set()
        if self.gate is not None:
            await self.gate.wait()
        if self.fail is not None:
            raise self.fail
        return batch * 2 + 1

    @property
    def sizes(self) -> list[int]:
        return [len(b) for b in self.batches]


def rows(n: int, start: int = 0) -> np.ndarray:
    return np.arange(start, start + n, dtype=np.float32)[:, None].repeat(3, axis=1)


def later(seconds: float = 30.0) -> float:
    return time.monotonic() + seconds


def run(coro):
    return asyncio.run(coro)


class TestSubmit:
    def test_results_in_order_across_split_batches(self):
        async def main():
            compute = Compute()
            b = Batcher("m", compute, max_batch_size=64, max_queue_delay=0.001)
            b.start()
            sizes = [1, 300, 7, 64, 65]
            inputs = [rows(n, 1000 * i) for i, n in enumerate(sizes)]
            outs = await asyncio.gather(*(b.submit(x, later()) for x in inputs))
            await b.close()
            return compute, inputs, outs

        compute, inputs, outs = run(main())
        for x, y in zip(inputs, outs):
            np.testing.assert_array_equal(y, x * 2 + 1)
        assert max(compute.sizes) <= 64 and sum(compute.sizes) == 437
        # batches are full except the last one: rows are packed across requests
        assert compute.sizes[:-1] == [64] * (len(compute.sizes) - 1)

    def test_coalesces_requests_into_one_batch(self):
        async def main():
            compute = Compute()
            b = Batcher("m", compute, max_batch_size=30, max_queue_delay=10.0)  # only a full batch cuts early
            b.start()
            outs = await asyncio.gather(*(b.submit(rows(3, 10 * i), later()) for i in range(10)))
            await b.close()
            return compute, outs

        compute, outs = run(main())
        assert compute.sizes == [30]
        assert [o[0, 0] for o in outs] == [10 * i * 2 + 1 for i in range(10)]

    def test_delay_cuts_a_partial_batch(self):
        async def main():
            compute = Compute()
            b = Batcher("m", compute, max_batch_size=256, max_queue_delay=0.005, dispatch_when_idle=False)
            b.start()
            out = await b.submit(rows(3), later())
            await b.close()
            return compute, out

        compute, out = run(main())
        assert compute.sizes == [3] and out.shape == (3, 3)

    def test_idle_batcher_runs_a_lone_request_without_the_delay(self):
        async def main():
            compute = Compute()
            b = Batcher("m", compute, max_batch_size=256, max_queue_delay=3600.0)  # only idle dispatch can cut
            b.start()
            out = await asyncio.wait_for(b.submit(rows(3), later()), 30.0)
            await b.close()
            return compute, out

        compute, out = run(main())
        assert compute.sizes == [3]
        np.testing.assert_array_equal(out, rows(3) * 2 + 1)

    def test_strict_mode_holds_a_lone_request_for_the_delay(self):
        async def main():
            b = Batcher("m", Compute(), max_batch_size=256, max_queue_delay=3600.0, dispatch_when_idle=False)
            b.start()
            try:
                with pytest.raises(DeadlineExceeded):  # still waiting for company when its deadline passes
                    await b.submit(rows(3), time.monotonic() + 0.05)
            finally:
                await b.close()

        run(main())

    def test_requests_arriving_while_busy_coalesce(self):
        async def main():
            gate = asyncio.Event()
            compute = Compute(gate)
            b = Batcher("m", compute, max_batch_size=6, max_queue_delay=3600.0)
            b.start()
            first = asyncio.create_task(b.submit(rows(1), later()))
            await compute.started.wait()  # ran at once (idle); the next ones queue behind it
            rest = [asyncio.create_task(b.submit(rows(2, 10 * i), later())) for i in range(1, 4)]
            await asyncio.sleep(0)
            gate.set()
            outs = await asyncio.gather(first, *rest)
            await b.close()
            return compute, outs

        compute, outs = run(main())
        assert compute.sizes == [1, 6]  # one full batch of the three queued requests
        assert [o[0, 0] for o in outs] == [1.0] + [10 * i * 2 + 1 for i in range(1, 4)]

    def test_pipelined_batches_wait_behind_a_running_one(self):
        async def main():
            gate = asyncio.Event()
            compute = Compute(gate)
            b = Batcher("m", compute, max_batch_size=4, max_queue_delay=0.0, max_in_flight=2)
            b.start()
            first = asyncio.create_task(b.submit(rows(4), later()))
            await compute.started.wait()
            second = asyncio.create_task(b.submit(rows(3, 10), later()))
            third = asyncio.create_task(b.submit(rows(2, 20), later()))
            while len(compute.batches) < 2:  # the second batch is handed over while the first runs
                await asyncio.sleep(0.001)
            held = (len(compute.batches), b.pending)
            gate.set()
            outs = await asyncio.gather(first, second, third)
            await b.close()
            return compute, held, outs

        compute, held, outs = run(main())
        assert held == (2, 1)  # 4 running, 4 handed over (3 + 1 of the third), 1 row still queued
        assert compute.sizes == [4, 4, 1]
        for o, x in zip(outs, [rows(4), rows(3, 10), rows(2, 20)]):
            np.testing.assert_array_equal(o, x * 2 + 1)

    def test_waiting_batch_is_cut_when_the_running_one_finishes(self):
        async def main():
            gate = asyncio.Event()
            compute = Compute(gate)
            b = Batcher("m", compute, max_batch_size=256, max_queue_delay=3600.0, max_in_flight=2)
            b.start()
            first = asyncio.create_task(b.submit(rows(1), later()))
            await compute.started.wait()
            second = asyncio.create_task(b.submit(rows(2, 10), later()))  # waits for company: a batch runs
            await asyncio.sleep(0.01)
            waited = len(compute.batches)
            gate.set()
            outs = await asyncio.wait_for(asyncio.gather(first, second), 30.0)  # not the hour-long delay
            await b.close()
            return compute, waited, outs

        compute, waited, (o1, o2) = run(main())
        assert waited == 1 and compute.sizes == [1, 2]
        np.testing.assert_array_equal(o2, rows(2, 10) * 2 + 1)

    def test_close_fails_pipelined_batches_with_unavailable(self):
        async def main():
            compute = Compute(asyncio.Event())  # never released
            b = Batcher("m", compute, max_batch_size=2, max_queue_delay=0.0, max_in_flight=2)
            b.start()
            tasks = [asyncio.create_task(b.submit(rows(2, 10 * i), later())) for i in range(2)]
            while len(compute.batches) < 2:
                await asyncio.sleep(0.001)
            await b.close()
            return await asyncio.gather(*tasks, return_exceptions=True)

        results = run(main())
        assert all(isinstance(r, Unavailable) for r in results)

    def test_empty_request_is_invalid(self):
        async def main():
            b = Batcher("m", Compute())
            b.start()
            try:
                with pytest.raises(InvalidInput):
                    await b.submit(rows(0), later())
            finally:
                await b.close()

        run(main())


class TestQueueBound:
    def test_full_queue_rejects_at_once(self):
        async def main():
            gate = asyncio.Event()
            compute = Compute(gate)
            b = Batcher("m", compute, max_batch_size=4, max_queue_delay=0.0, max_queue_size=10, metrics=Metrics(), retry_after=2.0)
            b.start()
            first = asyncio.create_task(b.submit(rows(4), later()))
            await compute.started.wait()  # first batch is running, queue empty
            second = asyncio.create_task(b.submit(rows(8, 100), later()))
            await asyncio.sleep(0)
            assert b.pending == 8
            with pytest.raises(Unavailable) as err:
                await b.submit(rows(3), later())
            assert err.value.retry_after == 2.0 and "queue is full" in err.value.message
            gate.set()
            results = await asyncio.gather(first, second)
            await b.close()
            return b, results

        b, (r1, r2) = run(main())
        np.testing.assert_array_equal(r2, rows(8, 100) * 2 + 1)
        assert b.metrics.rejections.labels("m", "queue_full")._value.get() == 1

    def test_request_larger_than_queue_is_too_large(self):
        async def main():
            b = Batcher("m", Compute(), max_queue_size=10)
            b.start()
            try:
                with pytest.raises(TooLarge):
                    await b.submit(rows(11), later())
            finally:
                await b.close()

        run(main())


class TestDeadlines:
    def test_expired_deadline_never_runs(self):
        async def main():
            compute = Compute()
            b = Batcher("m", compute)
            b.start()
            with pytest.raises(DeadlineExceeded):
                await b.submit(rows(2), time.monotonic() - 1)
            await b.close()
            return compute

        assert run(main()).sizes == []

    def test_request_expiring_in_the_queue_is_dropped(self):
        async def main():
            gate = asyncio.Event()
            compute = Compute(gate)
            b = Batcher("m", compute, max_batch_size=4, max_queue_delay=0.0)
            b.start()
            first = asyncio.create_task(b.submit(rows(4), later()))
            await compute.started.wait()
            with pytest.raises(DeadlineExceeded):
                await b.submit(rows(2, 50), time.monotonic() + 0.02)
            gate.set()
            await first
            third = await b.submit(rows(1, 70), later())
            await b.close()
            return compute, third

        compute, third = run(main())
        ran = np.concatenate(compute.batches)[:, 0].tolist()
        assert 50.0 not in ran and 51.0 not in ran and 70.0 in ran

    def test_cancelled_request_is_dropped(self):
        async def main():
            gate = asyncio.Event()
            compute = Compute(gate)
            b = Batcher("m", compute, max_batch_size=4, max_queue_delay=0.0)
            b.start()
            first = asyncio.create_task(b.submit(rows(4), later()))
            await compute.started.wait()
            gone = asyncio.create_task(b.submit(rows(2, 50), later()))
            await asyncio.sleep(0)
            gone.cancel()
            gate.set()
            await first
            await b.submit(rows(1, 70), later())
            await b.close()
            return compute, gone

        compute, gone = run(main())
        assert gone.cancelled()
        assert 50.0 not in np.concatenate(compute.batches)[:, 0].tolist()


class TestFailures:
    def test_failed_batch_fails_each_request(self):
        async def main():
            compute = Compute(fail=RuntimeError("boom"))
            b = Batcher("m", compute, max_batch_size=10, max_queue_delay=10.0)
            b.start()
            results = await asyncio.gather(*(b.submit(rows(5), later()) for _ in range(2)), return_exceptions=True)
            compute.fail = None
            after = await b.submit(rows(10), later())  # the worker survives
            await b.close()
            return compute, results, after

        compute, results, after = run(main())
        assert compute.sizes[0] == 10  # one batch held both requests
        assert all(isinstance(r, Internal) and "boom" in r.message for r in results)
        assert after.shape == (10, 3)

    def test_service_errors_pass_through(self):
        async def main():
            b = Batcher("m", Compute(fail=InvalidInput("bad rows")), max_queue_delay=0.0)
            b.start()
            try:
                with pytest.raises(InvalidInput, match="bad rows"):
                    await b.submit(rows(1), later())
            finally:
                await b.close()

        run(main())


class TestDrain:
    def test_drain_finishes_queued_work_then_refuses(self):
        async def main():
            compute = Compute()
            b = Batcher("m", compute, max_batch_size=8, max_queue_delay=0.01)
            b.start()
            tasks = [asyncio.create_task(b.submit(rows(5, 10 * i), later())) for i in range(4)]
            await asyncio.sleep(0)
            await b.drain(timeout=10.0)
            outs = await asyncio.gather(*tasks)
            with pytest.raises(Unavailable):
                await b.submit(rows(1), later())
            return outs

        outs = run(main())
        assert [o[0, 0] for o in outs] == [10 * i * 2 + 1 for i in range(4)]


class TestMetrics:
    def test_counts_patches_executions_and_requests(self):
        async def main():
            m = Metrics()
            b = Batcher("point_encoder", Compute(), max_batch_size=16, max_queue_delay=10.0, metrics=m)
            b.start()
            await asyncio.gather(*(b.submit(rows(4), later()) for _ in range(4)))
            await b.close()
            return m

        m = run(main())
        assert m.inference_count.labels("point_encoder")._value.get() == 16
        assert m.inference_execs.labels("point_encoder")._value.get() == 1
        assert m.inference_requests.labels("point_encoder", "ok")._value.get() == 4
        assert m.queue_depth.labels("point_encoder")._value.get() == 0
        text = m.render().decode()
        assert 'lcd_batch_size_sum{model="point_encoder"} 16.0' in text


class TestDrainAndCancel:
    def test_a_cancelled_request_leaves_the_queue_at_once(self):
        async def main():
            b = Batcher("m", Compute(), max_batch_size=64, max_queue_delay=600.0, dispatch_when_idle=False)  # nothing would cut a batch
            b.start()
            task = asyncio.create_task(b.submit(rows(5), later()))
            while b.pending != 5:
                await asyncio.sleep(0)
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            pending = b.pending
            await b.close()
            return pending

        assert run(main()) == 0

    def test_hurry_cuts_a_waiting_batch_and_keeps_accepting(self):
        async def main():
            compute = Compute()
            b = Batcher("m", compute, max_batch_size=64, max_queue_delay=600.0, dispatch_when_idle=False)
            b.start()
            waiting = asyncio.create_task(b.submit(rows(3), later()))
            while b.pending != 3:
                await asyncio.sleep(0)
            b.hurry()
            first = await waiting  # cut without the ten-minute wait
            second = await b.submit(rows(2, 10), later())  # admitted work may still submit later chunks
            await b.close()
            return first, second, compute.sizes

        first, second, sizes = run(main())
        np.testing.assert_array_equal(first, rows(3) * 2 + 1)
        np.testing.assert_array_equal(second, rows(2, 10) * 2 + 1)
        assert sizes == [3, 2]
