"""Dynamic micro-batcher (Triton's dynamic-batcher semantics, on asyncio).

One :class:`Batcher` per graph. Callers ``await batcher.submit(rows, deadline)``;
one worker task forms batches:

- a batch is cut when ``max_batch_size`` *patches* (rows, not requests) wait, or
  when the oldest waiting request has waited ``max_queue_delay``;
- work-conserving (``dispatch_when_idle``, the default): while none of this
  batcher's batches is running, what is queued is cut at once instead of waiting
  ``max_queue_delay`` for company. Waiting then only idles the engine: the
  requests that arrive while this batch runs are coalesced into the next one
  anyway. While a batch runs (see pipelining below) the next one collects
  requests for up to ``max_queue_delay`` as above, and is cut early when the
  running batch finishes (with ``max_in_flight=1`` the worker only forms a batch
  when nothing runs, so the delay never applies). With ``dispatch_when_idle=False`` every partial batch
  waits the full delay (strict Triton behaviour; the tests' "tight" server uses
  it to hold requests on purpose);
- a request larger than the room left in a batch is split across batches; its
  rows are written back at their offsets, so each caller gets its rows in order;
- the queue is bounded in patches: a request that does not fit is refused at
  once with :class:`~lcd.server.errors.Unavailable` (503 / UNAVAILABLE);
- each request has a deadline; requests that expired, or whose caller went away
  (the future was cancelled), are dropped before they run; a caller whose
  deadline passes while its rows run gets DeadlineExceeded at that moment;
- a batch that raises fails every request with rows in it, with that error.

The worker awaits the compute function (the engine's executor), so inference
never blocks the event loop and the next batch fills while one runs.

Pipelining (``max_in_flight``, default 1): with 2, the worker may cut the next
batch while one runs, so it waits in the executor and the compute thread goes
straight on to it instead of idling while the event loop delivers the last
results and forms the next batch (on a 2-core machine the event loop is often
busy with HTTP work exactly then). The cost: a batch waiting behind a running one
was cut up to one execution earlier, so its deadline checks are that much older.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from typing import Awaitable, Callable

import numpy as np

from lcd.errors import DeadlineExceeded, Internal, InvalidInput, ServiceError, TooLarge, Unavailable
from .telemetry import Metrics

log = logging.getLogger("lcd.server")

RunFn = Callable[[np.ndarray], Awaitable[np.ndarray]]


class _Request:
    """One caller's rows; ``taken`` rows were handed to batches, ``done`` came back."""

    __slots__ = ("rows", "n", "taken", "done", "out", "future", "deadline", "enqueued", "expired")

    def __init__(self, rows: np.ndarray, future: asyncio.Future, deadline: float):
        self.rows = rows
        self.n = len(rows)
        self.taken = 0
        self.done = 0
        self.out: np.ndarray | None = None
        self.future = future
        self.deadline = deadline
        self.enqueued = time.monotonic()
        self.expired = False  # failed by its deadline timer (Batcher._expire)


class Batcher:
    """Coalesce row-wise work for one graph.

    Args:
        name: graph name, the ``model`` label of the metrics.
        run: async function (B, *item_in) float32 -> (B, *item_out) float32.
        max_batch_size: most rows per execution.
        max_queue_delay: seconds the oldest request may wait for a fuller batch.
        max_queue_size: most rows waiting (not yet handed to a batch).
        metrics: where to count; optional.
        retry_after: seconds suggested to refused callers.
        dispatch_when_idle: cut a batch at once while none of this batcher's batches
            runs (see the module docstring); False waits ``max_queue_delay`` regardless.
        max_in_flight: batches handed to ``run`` and not finished, at most.
    """

    def __init__(
        self,
        name: str,
        run: RunFn,
        max_batch_size: int = 256,
        max_queue_delay: float = 0.002,
        max_queue_size: int = 8192,
        metrics: Metrics | None = None,
        retry_after: float = 1.0,
        dispatch_when_idle: bool = True,
        max_in_flight: int = 1,
    ):
        if max_batch_size < 1 or max_queue_size < 1 or max_queue_delay < 0 or max_in_flight < 1:
            raise ValueError(f"need max_batch_size >= 1, max_queue_size >= 1, max_queue_delay >= 0, max_in_flight >= 1; "
                             f"got {max_batch_size}, {max_queue_size}, {max_queue_delay}, {max_in_flight}")
        self.name = name
        self._run = run
        self.max_batch_size = max_batch_size
        self.max_queue_delay = max_queue_delay
        self.max_queue_size = max_queue_size
        self.metrics = metrics
        self.retry_after = retry_after
        self.dispatch_when_idle = dispatch_when_idle
        self.max_in_flight = max_in_flight
        self._slots = asyncio.Semaphore(max_in_flight)
        self._running: set[asyncio.Task] = set()  # batches handed to run, not finished
        self._queue: deque[_Request] = deque()
        self._pending = 0  # rows queued and not yet taken
        self._hurry = False
        self._wakeup = asyncio.Event()
        self._idle = asyncio.Event()
        self._idle.set()
        self._accepting = True
        self._task: asyncio.Task | None = None

    # -- caller side -------------------------------------------------------------------
    @property
    def pending(self) -> int:
        """Rows waiting to be batched."""
        return self._pending

    def start(self) -> None:
        """Start the worker task on the running loop."""
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._worker(), name=f"batcher-{self.name}")

    async def submit(self, rows: np.ndarray, deadline: float) -> np.ndarray:
        """Run ``rows`` (N, *item_in) and return (N, *item_out), rows in order.

        Args:
            rows: the request's rows; N >= 1.
            deadline: absolute ``time.monotonic()`` time.

        Raises:
            Unavailable: queue full, or the batcher is draining.
            TooLarge: N exceeds the whole queue.
            DeadlineExceeded: the deadline passed before the result was ready.
        """
        n = len(rows)
        if n == 0:
            raise InvalidInput(f"{self.name}: no rows to run")
        if not self._accepting or self._task is None:
            self._count_rejection("draining")
            raise Unavailable("the server is shutting down", self.retry_after)
        if time.monotonic() >= deadline:
            self._count_rejection("deadline")
            raise DeadlineExceeded(f"deadline exceeded before {n} patches were queued")
        if n > self.max_queue_size:
            self._count_rejection("too_large")
            raise TooLarge(f"{n} patches in one request exceed the {self.name} queue of {self.max_queue_size}; send smaller requests")
        if self._pending + n > self.max_queue_size:
            self._count_rejection("queue_full")
            raise Unavailable(f"{self.name} queue is full ({self._pending} of {self.max_queue_size} patches waiting); retry later", self.retry_after)
        loop = asyncio.get_running_loop()
        req = _Request(rows, loop.create_future(), deadline)
        self._queue.append(req)
        self._pending += n
        self._idle.clear()
        self._set_depth()
        self._wakeup.set()
        # one timer per request (asyncio.wait_for would add a waiter future and callbacks): at the
        # deadline it fails the future; a caller that is cancelled cancels the future it awaits. Either
        # way the worker then drops the request's rows that did not run yet.
        timer = loop.call_later(max(0.0, deadline - time.monotonic()), self._expire, req)
        try:
            return await req.future
        except DeadlineExceeded:
            if req.expired:
                self._count_outcome("deadline")
                self._forget(req)
            raise
        except asyncio.CancelledError:
            self._count_outcome("cancelled")
            self._forget(req)
            raise
        finally:
            timer.cancel()

    def _expire(self, req: _Request) -> None:
        """The deadline of a request still waiting for (some of) its rows."""
        if not req.future.done():
            req.expired = True
            req.future.set_exception(DeadlineExceeded(f"deadline exceeded after {time.monotonic() - req.enqueued:.3f} s waiting for {req.n} {self.name} patches"))

    def _forget(self, req: _Request) -> None:
        """A caller that stopped waiting: its rows not yet handed to a batch leave the queue now (not when a batch is cut)."""
        try:
            self._queue.remove(req)
        except ValueError:  # already taken in full
            return
        self._pending -= req.n - req.taken
        self._set_depth()
        self._check_idle()

    def hurry(self) -> None:
        """Cut every batch at once from now on, without refusing work (the service refuses new requests
        while it drains; the ones it admitted still submit their later chunks here)."""
        self._hurry = True
        self._wakeup.set()

    async def drain(self, timeout: float) -> None:
        """Refuse new work, let queued and running work finish (up to ``timeout`` s), stop.

        Queued requests are cut into batches at once: no new request can join them.
        """
        self._accepting = False
        self._wakeup.set()
        try:
            await asyncio.wait_for(self._idle.wait(), timeout)
        except TimeoutError:
            log.warning("%s: drain timed out with %d patches waiting", self.name, self._pending)
        await self.close()

    async def close(self) -> None:
        """Stop the worker; requests still waiting fail with Unavailable."""
        self._accepting = False
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        running = list(self._running)
        for task in running:  # their requests fail with Unavailable (see _execute)
            task.cancel()
        await asyncio.gather(*running, return_exceptions=True)
        while self._queue:
            req = self._queue.popleft()
            if not req.future.done():
                req.future.set_exception(Unavailable("the server shut down before this request ran", self.retry_after))
        self._pending = 0
        self._set_depth()
        self._idle.set()

    # -- worker side -------------------------------------------------------------------
    async def _worker(self) -> None:
        while True:
            try:
                await self._slots.acquire()  # at most max_in_flight batches handed to run
                try:
                    await self._wait_for_batch()
                    parts = self._take()
                except BaseException:
                    self._slots.release()
                    raise
                if not parts:
                    self._slots.release()
                    self._check_idle()
                    continue
                task = asyncio.get_running_loop().create_task(self._execute(parts))
                self._running.add(task)
                task.add_done_callback(self._finished)
            except asyncio.CancelledError:
                raise
            except Exception:  # a bug here must not kill the batcher
                log.exception("%s: batcher worker error", self.name)
                await asyncio.sleep(0.01)

    def _finished(self, task: asyncio.Task) -> None:
        self._running.discard(task)
        self._slots.release()
        self._wakeup.set()  # a batch waiting for company may go now (dispatch_when_idle)
        if not task.cancelled() and task.exception() is not None:  # _execute handles errors; this is a bug
            log.error("%s: batch task failed: %r", self.name, task.exception())
        self._check_idle()

    def _check_idle(self) -> None:
        if not self._queue and not self._running:
            self._idle.set()

    async def _wait_for_batch(self) -> None:
        """Return when a batch should be cut: full, nothing running (see dispatch_when_idle), or the oldest request waited long enough."""
        while not self._queue:
            self._check_idle()
            self._wakeup.clear()
            await self._wakeup.wait()
        cut_at = self._queue[0].enqueued + self.max_queue_delay
        while self._pending < self.max_batch_size:
            if self.dispatch_when_idle and not self._running:
                return  # the submitters of this loop pass are all queued already: one batch
            if not self._accepting or self._hurry:
                return  # draining: nothing new will join, so waiting for company only delays the drain
            remaining = cut_at - time.monotonic()
            if remaining <= 0:
                return
            self._wakeup.clear()
            try:
                await asyncio.wait_for(self._wakeup.wait(), remaining)
            except TimeoutError:
                return

    def _take(self) -> list[tuple[_Request, int, int]]:
        """Pop up to max_batch_size rows from the head; drop cancelled and expired requests."""
        parts: list[tuple[_Request, int, int]] = []
        total = 0
        now = time.monotonic()
        while self._queue and total < self.max_batch_size:
            req = self._queue[0]
            if req.future.done() or req.deadline <= now:
                self._queue.popleft()
                self._pending -= req.n - req.taken
                if not req.future.done():
                    req.future.set_exception(DeadlineExceeded(f"deadline exceeded after {now - req.enqueued:.3f} s in the {self.name} queue"))
                    self._count_outcome("deadline")
                continue
            k = min(req.n - req.taken, self.max_batch_size - total)
            if req.taken == 0 and self.metrics:
                self.metrics.child(self.metrics.queue_time, self.name).observe(now - req.enqueued)
            parts.append((req, req.taken, req.taken + k))
            req.taken += k
            total += k
            self._pending -= k
            if req.taken == req.n:
                self._queue.popleft()
        self._set_depth()
        return parts

    async def _execute(self, parts: list[tuple[_Request, int, int]]) -> None:
        """Run one batch and hand each request its rows."""
        if len(parts) == 1:
            req, a, b = parts[0]
            batch = req.rows[a:b]
        else:
            batch = np.concatenate([req.rows[a:b] for req, a, b in parts])
        t0 = time.monotonic()
        try:
            out = await self._run(batch)
            if len(out) != len(batch):
                raise RuntimeError(f"returned {len(out)} rows for a batch of {len(batch)}")
        except asyncio.CancelledError:
            for req, _, _ in parts:
                if not req.future.done():
                    req.future.set_exception(Unavailable("the server shut down while this request ran", self.retry_after))
            raise
        except Exception as exc:
            err = exc if isinstance(exc, ServiceError) else Internal(f"{self.name} inference failed: {exc}")
            log.error("%s: batch of %d failed: %s", self.name, len(batch), exc)
            for req, _, _ in parts:
                if not req.future.done():
                    req.future.set_exception(err)
                    self._count_outcome("error")
            return
        if self.metrics:
            m = self.metrics
            m.compute_time.labels(self.name).observe(time.monotonic() - t0)
            m.inference_execs.labels(self.name).inc()
            m.inference_count.labels(self.name).inc(len(batch))
            m.batch_size.labels(self.name).observe(len(batch))
        offset = 0
        for req, a, b in parts:
            k = b - a
            if not req.future.done():
                if req.out is None:
                    req.out = np.empty((req.n, *out.shape[1:]), dtype=out.dtype)
                req.out[a:b] = out[offset : offset + k]
                req.done += k
                if req.done == req.n:
                    req.future.set_result(req.out)
                    self._count_outcome("ok")
            offset += k

    # -- metrics -----------------------------------------------------------------------
    def _set_depth(self) -> None:
        if self.metrics:
            self.metrics.child(self.metrics.queue_depth, self.name).set(self._pending)

    def _count_rejection(self, reason: str) -> None:
        if self.metrics:
            self.metrics.rejections.labels(self.name, reason).inc()

    def _count_outcome(self, outcome: str) -> None:
        if self.metrics:
            self.metrics.child(self.metrics.inference_requests, self.name, outcome).inc()
