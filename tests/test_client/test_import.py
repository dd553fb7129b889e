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
    from lcd.client import maps  # the map builder reads scans without OpenCV
    from lcd import scans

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

    def test_map_build_plans_a_scan_without_server_dependencies(self, tmp_path):
        """``lcd map build``'s planning (scan reading, submaps, the upload calls) runs on the SDK's dependencies alone."""
        from lcd.synthetic import make_scene, write_scene

        scan = write_scene(make_scene(seed=2, width=64, height=48, num_frames=6), tmp_path / "scan", "tum")
        plan = SCRIPT.split("# build requests of both transports")[0] + textwrap.dedent(
            f"""
            from lcd.client import calls, grpc_client, http, maps
            p = maps.plan(r"{scan}", submap_frames=4, overlap=1, keyframe_stride=2)
            call = calls.add_submap(p.submaps[0].id, None, p.submaps[0].metadata, None, p.submaps[0].keyframes())
            http.encode(call, 5.0)
            grpc_client.encode(call)
            print(len(p.submaps), sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED))
            """
        )
        result = subprocess.run([sys.executable, "-c", plan, ",".join(BLOCKED)], capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, result.stderr
        assert result.stdout.strip() == "2 []"
