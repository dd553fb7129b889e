"""Bounded exponential backoff on 503 / UNAVAILABLE, shared by every client.

Only an overloaded, draining or unreachable server is asked again: a 4xx means the
request itself was wrong, and a timed-out call may already have run.
"""

from __future__ import annotations

import asyncio
import random
import time
from dataclasses import dataclass
from typing import Awaitable, Callable, TypeVar

from .errors import LCDError

T = TypeVar("T")


@dataclass(frozen=True)
class Retry:
    """``retries`` extra attempts after the first; the wait before retry i (0-based) is
    ``min(max_backoff, max(backoff * 2**i, retry_after))`` seconds, times a jitter in [0.5, 1]
    so that clients rejected together do not come back together."""

    retries: int = 3
    backoff: float = 0.05
    max_backoff: float = 2.0

    def __post_init__(self) -> None:
        if self.retries < 0 or self.backoff < 0 or self.max_backoff < 0:
            raise ValueError(f"retries, backoff and max_backoff must be >= 0, got {self}")

    def delay(self, attempt: int, retry_after: float | None = None, rng: random.Random | None = None) -> float:
        """Seconds to wait before retry ``attempt`` (0-based)."""
        base = max(self.backoff * 2.0**attempt, retry_after or 0.0)
        jitter = 0.5 + 0.5 * (rng or random).random()
        return min(self.max_backoff, base) * jitter


def as_retry(retries: int | Retry | None) -> Retry:
    if isinstance(retries, Retry):
        return retries
    return Retry(retries=0 if retries is None else int(retries))


def call(policy: Retry, fn: Callable[[], T]) -> T:
    """``fn()``, retried on retryable :class:`LCDError` s."""
    for attempt in range(policy.retries + 1):
        try:
            return fn()
        except LCDError as err:
            if not err.retryable or attempt == policy.retries:
                raise
            time.sleep(policy.delay(attempt, err.retry_after))
    raise AssertionError("unreachable")


async def acall(policy: Retry, fn: Callable[[], Awaitable[T]]) -> T:
    """``await fn()``, retried on retryable :class:`LCDError` s."""
    for attempt in range(policy.retries + 1):
        try:
            return await fn()
        except LCDError as err:
            if not err.retryable or attempt == policy.retries:
                raise
            await asyncio.sleep(policy.delay(attempt, err.retry_after))
    raise AssertionError("unreachable")
