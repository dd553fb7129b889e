"""Fixtures of the server tests: a model bundle, a real ``lcd serve`` subprocess, a synthetic scene.

The bundle is the shipped untrained placeholder (models/lcd-d256-untrained: fixed, seeded) when it exists, else a
stand-in with the same I/O written by :mod:`tests.server.standin`. Servers run as
``python -m lcd.cli serve`` on free loopback ports with a temp data folder.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from .standin import make_standin_bundle

REPO = Path(__file__).resolve().parents[2]
DEFAULT_BUNDLE = REPO / "models" / "lcd-d256-untrained"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """A running ``lcd serve``: ``url``, ``grpc_port``, ``data_dir``, ``log()``; ``stop()`` sends SIGTERM."""

    def __init__(self, model: Path, data_dir: Path, log_path: Path, env: dict[str, str] | None = None):
        self.model, self.data_dir, self.log_path = model, data_dir, log_path
        self.port, self.grpc_port = free_port(), free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        full_env = {k: v for k, v in os.environ.items() if not k.startswith("LCD_")}
        full_env.update({"LCD_LOG_LEVEL": "warning", **(env or {})})
        cmd = [sys.executable, "-m", "lcd.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port),
               "--grpc-port", str(self.grpc_port), "--model", str(model), "--data-dir", str(data_dir)]
        self._log = open(log_path, "ab")
        self.proc = subprocess.Popen(cmd, env=full_env, stdout=self._log, stderr=subprocess.STDOUT, cwd=REPO)

    def wait_ready(self, timeout: float = 90.0) -> "ServerProcess":
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"lcd serve exited with {self.proc.returncode}:\n{self.log()}")
            try:
                if httpx.get(self.url + "/readyz", timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.05)
        self.stop()
        raise RuntimeError(f"lcd serve not ready after {timeout} s:\n{self.log()}")

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self, timeout: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


@pytest.fixture(scope="session")
def bundle_dir(tmp_path_factory) -> Path:
    if (DEFAULT_BUNDLE / "model.json").is_file():
        return DEFAULT_BUNDLE
    return make_standin_bundle(tmp_path_factory.mktemp("bundle"))


@pytest.fixture(scope="session")
def card(bundle_dir) -> dict:
    return json.loads((bundle_dir / "model.json").read_text())


@pytest.fixture(scope="session")
def reference(bundle_dir, card):
    """Run a bundle graph with onnxruntime directly: ``reference(name, batch) -> array``."""
    import onnxruntime as ort

    sessions = {name: ort.InferenceSession(str(bundle_dir / entry["path"]), providers=["CPUExecutionProvider"]) for name, entry in card["files"].items()}

    def run(name: str, batch: np.ndarray) -> np.ndarray:
        entry = card["files"][name]
        return sessions[name].run([entry["output"]], {entry["input"]: np.asarray(batch, np.float32)})[0]

    return run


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
def scene():
    """A small synthetic RGB-D scene (deterministic)."""
    from lcd.synthetic import make_scene

    return make_scene(seed=0, width=160, height=120, num_frames=4)


@pytest.fixture(scope="session")
def clouds(scene) -> list[np.ndarray]:
    """(M, 6) float32 world clouds of each frame of ``scene``."""
    from lcd.patches import cloud_from_frame

    return [cloud_from_frame(scene.frame(i), stride=1) for i in range(len(scene))]
