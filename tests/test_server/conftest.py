"""Fixtures of the server tests: the shared ``lcd serve`` subprocess and clients on it.

The bundle and the scene are the session fixtures of ``tests/conftest.py``; servers run
as ``python -m lcd.cli serve`` on free loopback ports with a temp data folder
(:class:`lcdtest.servers.ServerProcess`).
"""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from lcdtest.servers import ServerProcess


@pytest.fixture(scope="session")
def server(bundle_dir, tmp_path_factory):
    """The shared server: defaults, except a 16 MiB body limit (to test 413 cheaply), batches of
    64 (requests split at test sizes) and a 0.3 m submap grid (fewer patches per submap: the
    real point encoder takes ~5 ms a patch on these cores)."""
    root = tmp_path_factory.mktemp("server")
    srv = ServerProcess(bundle_dir, root / "data", root / "serve.log", {"LCD_MAX_REQUEST_BYTES": str(16 * 2**20), "LCD_MAX_BATCH_SIZE": "64", "LCD_SUBMAP_VOXEL_SIZE": "0.3"})
    srv.wait_ready()
    yield srv
    code = srv.stop()
    assert code == 0, srv.log()


@pytest.fixture(scope="session")
def client(server):
    with httpx.Client(base_url=server.url, timeout=60.0) as c:
        yield c


@pytest.fixture(scope="session")
def stub(server):
    """A raw gRPC stub on the shared server (test_grpc_api.py has its own, on a tuned channel)."""
    import grpc

    from lcd.v1 import lcd_pb2_grpc

    with grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}", options=[("grpc.max_receive_message_length", -1)]) as ch:
        yield lcd_pb2_grpc.LCDStub(ch)


@pytest.fixture(scope="session")
def sdk_http(server):
    from lcd.client import LCDClient

    with LCDClient(server.url, timeout=60.0) as c:
        yield c


@pytest.fixture(scope="session")
def sdk_grpc(server):
    from lcd.client import LCDGrpcClient

    with LCDGrpcClient(f"127.0.0.1:{server.grpc_port}", timeout=60.0) as c:
        yield c


@pytest.fixture(scope="session")
def clouds(scene) -> list[np.ndarray]:
    """(M, 6) float32 world clouds of each frame of ``scene``."""
    from lcd.patches import cloud_from_frame

    return [cloud_from_frame(scene.frame(i), stride=1) for i in range(len(scene))]
