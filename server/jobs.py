"""A request's preparation work as its prep thread sees it: the ``encode`` bridge into the batchers.

A :class:`Job` is the ``encode`` callable every domain pipeline takes: ``encode(graph, rows)``
(blocking) or ``encode.submit(graph, rows)`` from a prep thread; each call first checks the
request's deadline and its caller's cancellation, then submits the rows to the graph's batcher
on the event loop (:attr:`lcd.server.service.Service.batchers`). It also keeps where the
request's time went, for the deadline error's message.
"""

from __future__ import annotations

import asyncio
import threading
import time
from concurrent.futures import Future

import numpy as np

from lcd.errors import Cancelled, DeadlineExceeded


class TimedFuture:
    """A batcher future seen from a prep thread; ``result()`` adds its blocking time to the job's."""

    __slots__ = ("future", "job")

    def __init__(self, future: Future, job: "Job"):
        self.future, self.job = future, job

    def result(self):
        t0 = time.monotonic()
        try:
            return self.future.result()
        finally:
            self.job.waited += time.monotonic() - t0

    def cancel(self) -> bool:
        return self.future.cancel()


class Job:
    """One request's preparation work: its deadline, its cancellation, and where its time goes.

    Called as ``encode(graph, rows)`` (blocking) or ``encode.submit(graph, rows)`` from a
    prep thread: each call first checks the deadline and the cancellation, then submits
    the rows to the graph's batcher on the event loop.
    """

    def __init__(self, service, loop: asyncio.AbstractEventLoop, deadline: float, t0: float):
        self.service, self.loop, self.deadline, self.t0 = service, loop, deadline, t0
        self.cancelled = threading.Event()
        self.futures: set[Future] = set()
        self.started: float | None = None
        self.waited = 0.0  # seconds blocked on the batchers
        self.rows = 0

    def check(self, what: str = "") -> None:
        if self.cancelled.is_set():
            raise Cancelled("the caller went away")
        if time.monotonic() >= self.deadline:
            raise DeadlineExceeded(self.expired(what or "while preparing"))

    def expired(self, what: str) -> str:
        now = time.monotonic()
        start = self.started or now
        return (
            f"deadline of {self.deadline - self.t0:.3g} s exceeded {what}, after {now - self.t0:.3f} s in all: "
            f"{start - self.t0:.3f} s waiting for a prep thread, {max(0.0, now - start - self.waited):.3f} s preparing "
            f"(decoding, patch extraction, matching), {self.waited:.3f} s waiting for inference of {self.rows} patches"
        )

    def submit(self, graph: str, rows: np.ndarray) -> TimedFuture:
        self.check(f"before {len(rows)} {graph} patches were queued")
        self.rows += len(rows)
        future = asyncio.run_coroutine_threadsafe(self.service.batchers[graph].submit(rows, self.deadline), self.loop)
        self.futures.add(future)
        future.add_done_callback(self.futures.discard)
        return TimedFuture(future, self)

    def __call__(self, graph: str, rows: np.ndarray) -> np.ndarray:
        return self.submit(graph, rows).result()

    def cancel(self) -> None:
        self.cancelled.set()
        for future in list(self.futures):
            future.cancel()
