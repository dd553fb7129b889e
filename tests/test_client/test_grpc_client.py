"""gRPC-specific SDK behaviour: the DescribePoints stream, deadlines, limits, the async client."""

from __future__ import annotations

import asyncio
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from lcd.client import AsyncLCDGrpcClient, LCDError, LCDGrpcClient

from lcdtest.helpers import image_patches, point_patches

TOL = 1e-5
# mixed sizes; image requests over max_batch_size (256) are split and reassembled. Point
# patches cost ~14 ms each on the shipped model (2 cores), so their requests stay small.
IMAGE_SIZES = [1, 300, 5, 64, 2, 257, 17]
POINT_SIZES = [1, 7, 3, 12, 2]


class TestDescribePointsStream:
    def test_concurrent_streams_keep_order(self, grpc_client, reference):
        def stream(seed):
            chunks = [point_patches(n, seed=seed * 100 + i) for i, n in enumerate(POINT_SIZES)]
            return chunks, list(grpc_client.describe_points_stream(iter(chunks)))

        with ThreadPoolExecutor(3) as pool:
            runs = list(pool.map(stream, range(3)))
        for chunks, out in runs:
            assert [len(o) for o in out] == POINT_SIZES
            for chunk, d in zip(chunks, out):
                np.testing.assert_allclose(d, reference("point_encoder", chunk), atol=TOL)

    def test_failing_chunk_ends_the_stream(self, grpc_client):
        chunks = [point_patches(2), point_patches(1)[:, :10], point_patches(3)]
        got = []
        with pytest.raises(LCDError) as info:
            for d in grpc_client.describe_points_stream(chunks):
                got.append(d)
        assert [len(d) for d in got] == [2]
        assert info.value.code == "INVALID_ARGUMENT" and "chunk 1" in info.value.message and "(N, 1024, 6)" in info.value.message
        assert grpc_client.ready()

    def test_bad_item_raises_on_the_caller_side(self, grpc_client):
        with pytest.raises(ValueError, match="unknown keys"):
            list(grpc_client.describe_points_stream([point_patches(1), {"clouds": None}]))

    def test_empty_stream(self, grpc_client):
        assert list(grpc_client.describe_points_stream([])) == []


class TestDeadline:
    def test_expired_deadline(self, tight_server):
        # the tight server holds requests for 400 ms before batching: a 0.1 s deadline expires in the queue
        with LCDGrpcClient(f"127.0.0.1:{tight_server.grpc_port}", retries=0) as client:
            with pytest.raises(LCDError) as info:
                client.describe_image(patches=image_patches(4), timeout=0.1)
            assert info.value.status == 504 and info.value.code == "DEADLINE_EXCEEDED"
            assert client.describe_image(patches=image_patches(4), timeout=10.0).shape[0] == 4


class TestLimits:
    def test_message_over_the_receive_limit(self, tight_server):
        with LCDGrpcClient(f"127.0.0.1:{tight_server.grpc_port}", retries=0) as client:
            with pytest.raises(LCDError) as info:
                client.describe_points(patches=point_patches(50))  # 1.2 MB > 1 MiB
            assert info.value.status == 413 and info.value.code == "RESOURCE_EXHAUSTED"
            assert "larger than max" in info.value.message
            assert client.describe_points(patches=point_patches(2)).shape[0] == 2


class TestAsyncClient:
    def test_concurrent_mixed_sizes(self, grpc_target, reference):
        async def main():
            async with AsyncLCDGrpcClient(grpc_target, timeout=60.0) as client:
                points = [point_patches(n, seed=i) for i, n in enumerate(POINT_SIZES)]
                images = [image_patches(n, seed=i) for i, n in enumerate(IMAGE_SIZES)]
                calls = [client.describe_points(patches=p) for p in points] + [client.describe_image(patches=p) for p in images]
                return points, images, await asyncio.gather(*calls)

        points, images, out = asyncio.run(main())
        for p, d in zip(points, out[: len(points)]):
            np.testing.assert_allclose(d, reference("point_encoder", p), atol=TOL)
        for p, d in zip(images, out[len(points) :]):
            np.testing.assert_allclose(d, reference("patch_encoder", p / np.float32(255)), atol=TOL)

    def test_async_stream_from_async_iterable(self, grpc_target, reference):
        chunks = [point_patches(n, seed=50 + i) for i, n in enumerate([3, 9, 1])]

        async def produce():
            for c in chunks:
                await asyncio.sleep(0)
                yield c

        async def main():
            async with AsyncLCDGrpcClient(grpc_target) as client:
                return [d async for d in client.describe_points_stream(produce())], await client.ready(), await client.model_card()

        out, ready, card = asyncio.run(main())
        assert ready and card["descriptor_dim"] == out[0].shape[1]
        for c, d in zip(chunks, out):
            np.testing.assert_allclose(d, reference("point_encoder", c), atol=TOL)

    def test_async_errors(self, grpc_target):
        async def main():
            async with AsyncLCDGrpcClient(grpc_target) as client:
                with pytest.raises(LCDError) as info:
                    await client.get_submap("no-such-submap")
                return info.value

        err = asyncio.run(main())
        assert err.status == 404 and err.code == "NOT_FOUND" and "no-such-submap" in err.message
