"""Retries with backoff on 503 / UNAVAILABLE only, against a server whose queue fills on purpose.

``tight_server`` holds a request for 400 ms before batching it and queues at most 64
patches, so of two concurrent 40-patch requests exactly one finds the queue full.
"""

from __future__ import annotations

import random
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from lcd.client import LCDClient, LCDError, LCDGrpcClient, Retry
from lcd.client import retry as retry_module

from lcdtest.helpers import image_patches, metric, point_patches


def make_client(kind: str, server, retries):
    if kind == "http":
        return LCDClient(server.url, timeout=30.0, retries=retries)
    return LCDGrpcClient(f"127.0.0.1:{server.grpc_port}", timeout=30.0, retries=retries)


def two_at_once(kind: str, server, retries) -> list:
    """Two concurrent 40-patch requests; returns their results or LCDErrors."""
    patches = image_patches(40, seed=5)

    def one(_):
        with make_client(kind, server, retries) as client:
            try:
                return client.describe_image(patches=patches)
            except LCDError as err:
                return err

    with ThreadPoolExecutor(2) as pool:
        return list(pool.map(one, range(2)))


class TestRetryDelay:
    def test_backoff_grows_and_is_bounded(self):
        policy = Retry(retries=10, backoff=0.1, max_backoff=1.0)
        rng = random.Random(0)
        delays = [policy.delay(i, rng=rng) for i in range(10)]
        for i, d in enumerate(delays):
            base = min(1.0, 0.1 * 2**i)
            assert 0.5 * base <= d <= base
        assert max(delays) <= 1.0

    def test_retry_after_raises_the_floor(self):
        policy = Retry(retries=3, backoff=0.01, max_backoff=5.0)
        assert policy.delay(0, retry_after=2.0, rng=random.Random(1)) >= 1.0

    def test_exception(self):
        with pytest.raises(ValueError, match="retries"):
            Retry(retries=-1)


class TestCall:
    def test_only_unavailable_is_retried(self):
        calls = []

        def fail(status, code):
            def fn():
                calls.append(code)
                raise LCDError(status, code, "no")

            return fn

        policy = Retry(retries=2, backoff=0.0)
        for status, code in ((400, "INVALID_ARGUMENT"), (504, "DEADLINE_EXCEEDED"), (413, "RESOURCE_EXHAUSTED")):
            calls.clear()
            with pytest.raises(LCDError):
                retry_module.call(policy, fail(status, code))
            assert calls == [code]
        calls.clear()
        with pytest.raises(LCDError):
            retry_module.call(policy, fail(503, "UNAVAILABLE"))
        assert calls == ["UNAVAILABLE"] * 3  # the first attempt and two retries, then it gives up


@pytest.mark.parametrize("kind", ["http", "grpc"])
class TestQueueFull:
    def test_without_retry_one_is_refused(self, kind, tight_server, reference):
        results = two_at_once(kind, tight_server, retries=0)
        errors = [r for r in results if isinstance(r, LCDError)]
        ok = [r for r in results if not isinstance(r, LCDError)]
        assert len(errors) == 1 and len(ok) == 1
        err = errors[0]
        assert err.status == 503 and err.code == "UNAVAILABLE" and "queue is full" in err.message
        assert err.retry_after == 0  # the server's Retry-After (LCD_RETRY_AFTER_S=0)
        np.testing.assert_allclose(ok[0], reference("patch_encoder", image_patches(40, seed=5) / np.float32(255)), atol=1e-5)

    def test_with_retry_both_succeed(self, kind, tight_server, reference):
        before = metric(tight_server.url, "lcd_rejected_requests_total", model="patch_encoder", reason="queue_full")
        results = two_at_once(kind, tight_server, retries=Retry(retries=6, backoff=0.1, max_backoff=1.0))
        assert not [r for r in results if isinstance(r, LCDError)]
        want = reference("patch_encoder", image_patches(40, seed=5) / np.float32(255))
        for r in results:
            np.testing.assert_allclose(r, want, atol=1e-5)
        # at least one attempt was refused and retried
        assert metric(tight_server.url, "lcd_rejected_requests_total", model="patch_encoder", reason="queue_full") > before


class TestNoRetryOnBadInput:
    def test_http(self, tight_server):
        labels = dict(route="/describe/points", method="POST", status="400")
        before = metric(tight_server.url, "lcd_http_requests_total", **labels)
        with LCDClient(tight_server.url, retries=3) as client, pytest.raises(LCDError) as info:
            client.describe_points(patches=point_patches(1)[:, :100])
        assert info.value.status == 400
        assert metric(tight_server.url, "lcd_http_requests_total", **labels) == before + 1

    def test_grpc(self, tight_server):
        labels = dict(method="DescribePoints", code="INVALID_ARGUMENT")
        before = metric(tight_server.url, "lcd_grpc_requests_total", **labels)
        with LCDGrpcClient(f"127.0.0.1:{tight_server.grpc_port}", retries=3) as client, pytest.raises(LCDError) as info:
            client.describe_points(patches=point_patches(1)[:, :100])
        assert info.value.code == "INVALID_ARGUMENT"
        assert metric(tight_server.url, "lcd_grpc_requests_total", **labels) == before + 1
