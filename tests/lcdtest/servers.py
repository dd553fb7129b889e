"""Real ``lcd serve`` processes for the tests: free loopback ports, a temp data folder, SIGTERM to stop."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[2]
DEFAULT_BUNDLE = REPO / "models" / "lcd-d256-untrained"


_GIVEN: set[int] = set()


def free_port() -> int:
    """A free loopback port, never one this process handed out before: the kernel may offer a port it just freed
    again, and a server given two such ports for its listeners fails with "address already in use"."""
    for _ in range(1000):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in _GIVEN:
            _GIVEN.add(port)
            return port
    raise RuntimeError("no free loopback port that was not handed out already")


class Process:
    """A server subprocess the tests start: its log file, readiness polling, SIGTERM to stop (SIGKILL after ``timeout``)."""

    name = "server"

    def _spawn(self, cmd: list[str], env: dict[str, str], log_path: Path, cwd: Path | None = None) -> None:
        self.log_path = log_path
        self._log = open(log_path, "ab")
        self.proc = subprocess.Popen(cmd, env=env, stdout=self._log, stderr=subprocess.STDOUT, cwd=cwd)

    def _ready_url(self) -> str:
        raise NotImplementedError

    def wait_ready(self, timeout: float = 90.0):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"{self.name} exited with {self.proc.returncode}:\n{self.log()[-4000:]}")
            try:
                if httpx.get(self._ready_url(), timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.05)
        self.stop()
        raise RuntimeError(f"{self.name} not ready after {timeout} s:\n{self.log()[-4000:]}")

    def log(self) -> str:
        if not self._log.closed:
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


class ServerProcess(Process):
    """A running ``lcd serve``: ``url``, ``grpc_port``, ``data_dir``, ``log()``; ``stop()`` sends SIGTERM."""

    name = "lcd serve"

    def __init__(self, model: Path, data_dir: Path, log_path: Path, env: dict[str, str] | None = None):
        self.model, self.data_dir = model, data_dir
        self.port, self.grpc_port = free_port(), free_port()
        env = dict(env or {})
        tls = bool(env.get("LCD_TLS_CERT"))
        self.url = f"{'https' if tls else 'http'}://127.0.0.1:{self.port}"
        # with TLS the readiness probe goes to the plain health port (the tests give one, or get one here)
        if tls and "LCD_HEALTH_PORT" not in env:
            env["LCD_HEALTH_PORT"] = str(free_port())
        self.health_url = f"http://127.0.0.1:{env['LCD_HEALTH_PORT']}" if env.get("LCD_HEALTH_PORT") else self.url
        full_env = {k: v for k, v in os.environ.items() if not k.startswith("LCD_")}
        full_env.update({"LCD_LOG_LEVEL": "warning", **env})
        cmd = [sys.executable, "-m", "lcd.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port),
               "--grpc-port", str(self.grpc_port), "--model", str(model), "--data-dir", str(data_dir)]
        self._spawn(cmd, full_env, log_path, cwd=REPO)

    def _ready_url(self) -> str:
        return self.health_url + "/readyz"
