"""A real NVIDIA Triton Inference Server for the tests: the ``tritonserver`` of the ``nvidia-pytriton`` wheel.

The wheel (0.7.0, PyPI) ships Triton 2.51 with its python backend and the backend's stub for
Python 3.8-3.13, but no onnxruntime backend. Its pip metadata pins ``numpy < 2`` and, through
``tritonclient[grpc] ~= 2.50``, ``protobuf < 5``, which the service (numpy 2, the generated
``lcd_pb2`` on protobuf 7) cannot run with, so it cannot be a dependency of the ``dev`` extra.
The harness takes its server binary only, in this order:

1. ``$LCD_TRITONSERVER_ROOT``: a folder holding ``pytriton/tritonserver/`` and ``nvidia_pytriton.libs/``;
2. an installed ``pytriton`` package (e.g. ``pip install --no-deps nvidia-pytriton==0.7.0``);
3. a cache (``$XDG_CACHE_HOME/lcd-tests``, else ``~/.cache/lcd-tests``), filled on first use by
   ``python -m pip download --no-deps nvidia-pytriton==0.7.0`` (the package registry, as the
   README's install command uses) and unpacking those two folders.

The stub for the running Python goes into ``backends/python/`` (Triton looks for it there). The
server runs with ``LD_LIBRARY_PATH`` on the wheel's libraries and this interpreter's ``bin`` first on
``PATH``, so the stub's embedded Python takes this interpreter's prefix and the exported
``model.py`` finds numpy and onnxruntime in its site-packages.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

from lcdtest.servers import Process, free_port

WHEEL = "nvidia-pytriton==0.7.0"
VERSION = "2.51.0"


class Unavailable(RuntimeError):
    """No tritonserver can run here; the message says why (the tests skip with it)."""


@dataclass(frozen=True)
class Install:
    """Where the server, its backends and its libraries are."""

    root: Path

    @property
    def server(self) -> Path:
        return self.root / "pytriton" / "tritonserver" / "bin" / "tritonserver"

    @property
    def backends(self) -> Path:
        return self.root / "pytriton" / "tritonserver" / "backends"

    @property
    def libs(self) -> Path:
        return self.root / "nvidia_pytriton.libs"

    def env(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("LCD_")}
        env["LD_LIBRARY_PATH"] = os.pathsep.join([str(self.libs), env.get("LD_LIBRARY_PATH", "")]).rstrip(os.pathsep)
        env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
        return env


def _cache() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "lcd-tests" / "nvidia-pytriton-0.7.0"


def _unpack(wheel: Path, dest: Path) -> None:
    tmp = Path(tempfile.mkdtemp(prefix=".unpack-", dir=dest.parent))
    try:
        with zipfile.ZipFile(wheel) as z:
            for member in z.infolist():
                if member.filename.startswith(("pytriton/tritonserver/", "nvidia_pytriton.libs/")):
                    z.extract(member, tmp)
                    mode = member.external_attr >> 16
                    if mode:
                        os.chmod(tmp / member.filename, mode)
        if dest.exists():
            shutil.rmtree(dest)
        tmp.rename(dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _download(dest: Path) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as d:
        r = subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "--disable-pip-version-check", "-q", "-d", d, WHEEL],
                           capture_output=True, text=True, timeout=600)  # fmt: skip
        wheels = list(Path(d).glob("nvidia_pytriton-*.whl"))
        if r.returncode != 0 or not wheels:
            raise Unavailable(f"`pip download --no-deps {WHEEL}` failed ({r.returncode}): {(r.stderr or r.stdout).strip()[-400:]}")
        _unpack(wheels[0], dest)


def find() -> Install:
    """The Triton server to run (see the module docstring); raises :class:`Unavailable` with the reason."""
    if os.environ.get("LCD_TRITONSERVER_ROOT"):
        install = Install(Path(os.environ["LCD_TRITONSERVER_ROOT"]))
    else:
        spec = importlib.util.find_spec("pytriton")
        if spec is not None and spec.submodule_search_locations:
            install = Install(Path(list(spec.submodule_search_locations)[0]).parent)
        else:
            install = Install(_cache())
            if not install.server.is_file():
                _download(install.root)
    if not install.server.is_file():
        raise Unavailable(f"no tritonserver binary at {install.server}")
    stub = install.root / "pytriton" / "tritonserver" / "python_backend_stubs" / f"{sys.version_info.major}.{sys.version_info.minor}" / "triton_python_backend_stub"
    if not stub.is_file():
        raise Unavailable(f"the wheel has no python backend stub for Python {sys.version_info.major}.{sys.version_info.minor} ({stub})")
    target = install.backends / "python" / "triton_python_backend_stub"
    if not target.is_file() or target.read_bytes() != stub.read_bytes():
        shutil.copyfile(stub, target)
    for exe in (install.server, target):
        exe.chmod(exe.stat().st_mode | 0o111)
    r = subprocess.run([str(install.server), "--help"], env=install.env(), capture_output=True, text=True, timeout=60)
    if "--model-repository" not in r.stdout + r.stderr:  # it prints its usage (and exits 1) when it can run at all
        raise Unavailable(f"{install.server} cannot run here (exit {r.returncode}): {(r.stderr or r.stdout).strip()[-400:]}")
    return install


class TritonProcess(Process):
    """A running ``tritonserver`` on free loopback ports: ``http_url``, ``grpc_url``, ``log()``, ``stop()`` (SIGTERM)."""

    name = "tritonserver"

    def __init__(self, install: Install, repository: Path, log_path: Path, extra: list[str] | None = None):
        self.http_port, self.grpc_port, self.metrics_port = free_port(), free_port(), free_port()
        self.http_url, self.grpc_url = f"127.0.0.1:{self.http_port}", f"127.0.0.1:{self.grpc_port}"
        cmd = [str(install.server), f"--model-repository={repository}", f"--backend-directory={install.backends}",
               f"--http-port={self.http_port}", f"--grpc-port={self.grpc_port}", f"--metrics-port={self.metrics_port}",
               "--http-address=127.0.0.1", "--grpc-address=127.0.0.1", "--exit-timeout-secs=10", *(extra or [])]  # fmt: skip
        self._spawn(cmd, install.env(), log_path)

    def _ready_url(self) -> str:
        return f"http://{self.http_url}/v2/health/ready"

    def wait_ready(self, timeout: float = 180.0) -> "TritonProcess":
        return super().wait_ready(timeout)

    def stop(self, timeout: float = 60.0) -> int:
        return super().stop(timeout)
