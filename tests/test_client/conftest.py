"""Fixtures of the SDK tests: real ``lcd serve`` subprocesses on free loopback ports.

``server`` runs the default settings; ``tight_server`` is built to misbehave on
purpose: a 64-patch queue, a 400 ms batching delay applied even when idle (so a queued request waits
long enough for a second one to find the queue full), no Retry-After wait, and
1 MiB body / message limits. Both use the bundle of the server tests (the shipped
default when present, else the stand-in) and :class:`ServerProcess` from there.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lcdtest.servers import ServerProcess

TIGHT = {
    "LCD_MAX_QUEUE_SIZE": "64",
    "LCD_MAX_QUEUE_DELAY_MS": "400",
    "LCD_DISPATCH_WHEN_IDLE": "false",  # strict delay: an idle server still holds a request 400 ms
    "LCD_RETRY_AFTER_S": "0",
    "LCD_MAX_REQUEST_BYTES": str(2**20),
    "LCD_GRPC_MAX_RECEIVE_BYTES": str(2**20),
}


def _start(bundle_dir: Path, root: Path, env: dict | None = None) -> ServerProcess:
    return ServerProcess(bundle_dir, root / "data", root / "serve.log", env).wait_ready()


@pytest.fixture(scope="session")
def server(bundle_dir, tmp_path_factory):
    srv = _start(bundle_dir, tmp_path_factory.mktemp("sdk-server"))
    yield srv
    assert srv.stop() == 0, srv.log()


@pytest.fixture(scope="session")
def tight_server(bundle_dir, tmp_path_factory):
    srv = _start(bundle_dir, tmp_path_factory.mktemp("sdk-tight"), TIGHT)
    yield srv
    assert srv.stop() == 0, srv.log()


@pytest.fixture(scope="session")
def grpc_target(server) -> str:
    return f"127.0.0.1:{server.grpc_port}"


@pytest.fixture(scope="session")
def http_client(server):
    from lcd.client import LCDClient

    with LCDClient(server.url, timeout=60.0) as c:
        yield c


@pytest.fixture(scope="session")
def grpc_client(grpc_target):
    from lcd.client import LCDGrpcClient

    with LCDGrpcClient(grpc_target, timeout=60.0) as c:
        yield c


@pytest.fixture(params=["http", "grpc"])
def sdk(request, http_client, grpc_client):
    """Each SDK client in turn: the tests hold for both transports."""
    return http_client if request.param == "http" else grpc_client


@pytest.fixture(scope="session")
def clouds(scene) -> list[np.ndarray]:
    from lcd.patches import cloud_from_frame

    return [cloud_from_frame(scene.frame(i), stride=2) for i in range(len(scene))]
