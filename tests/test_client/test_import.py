"""The SDK imports with numpy, httpx, grpcio, protobuf and plyfile only: no torch, onnxruntime, OpenCV or server code."""

from __future__ import annotations

import subprocess
import sys
import textwrap

BLOCKED = ("torch", "onnxruntime", "fastapi", "uvicorn", "starlette", "pydantic", "pydantic_settings", "faiss", "cv2", "scipy", "onnx")

SCRIPT = textwrap.dedent(
    """
    import importlib.abc, sys

    BLOCKED = set(sys.argv[1].split(","))

    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED or name.startswith("lcd.server") or name.startswith("lcd.training"):
                raise ImportError(f"blocked import of {name} (the SDK must not need it)")
            return None

    sys.meta_path.insert(0, Block())
    import numpy as np
    import lcd.client
    from lcd.client import AsyncLCDClient, AsyncLCDGrpcClient, LCDClient, LCDError, LCDGrpcClient
    from lcd.client import cli  # the client commands too

    # build requests of both transports without a server
    from lcd.client import calls, grpc_client, http
    grpc_client.encode(calls.describe_points(patches=np.zeros((1, 1024, 6), np.float32)))
    http.encode(calls.describe_image(np.zeros((1, 64, 64, 3), np.uint8), None, None, None, None, None, None), 1.0)
    LCDClient("http://127.0.0.1:9").close()
    LCDGrpcClient("127.0.0.1:9").close()
    print(sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED))
    """
)


class TestImport:
    def test_sdk_needs_no_server_dependencies(self):
        result = subprocess.run([sys.executable, "-c", SCRIPT, ",".join(BLOCKED)], capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, result.stderr
        assert result.stdout.strip() == "[]"
