"""Whole-process behaviour of ``lcd serve``: overload, restart, crash, drain (real subprocesses)."""

from __future__ import annotations

import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from lcd import arrays

from lcdtest.servers import ServerProcess
from .test_rest import metric, ok_json, png, rand_point_patches

enc, dec = arrays.encode, arrays.decode


class TestQueueFull:
    def test_overload_gets_503_with_retry_after(self, bundle_dir, reference, card, tmp_path):
        """A 64-patch queue and 60-patch requests: any two queued at once cannot both fit."""
        env = {"LCD_MAX_QUEUE_SIZE": "64", "LCD_MAX_BATCH_SIZE": "4", "LCD_RETRY_AFTER_S": "3", "LCD_GRPC_ENABLED": "false"}
        srv = ServerProcess(bundle_dir, tmp_path / "data", tmp_path / "serve.log", env).wait_ready()
        try:
            rng = np.random.default_rng(0)
            inputs = [rand_point_patches(rng, 60, card["num_points"]) for _ in range(16)]

            def call(x):
                with httpx.Client(base_url=srv.url, timeout=60) as c:
                    return c.post("/describe/points", json={"patches": enc(x)})

            with ThreadPoolExecutor(len(inputs)) as pool:
                responses = list(pool.map(call, inputs))
            codes = [r.status_code for r in responses]
            assert set(codes) <= {200, 503} and 503 in codes, codes
            for x, r in zip(inputs, responses):
                if r.status_code == 503:
                    assert r.headers["retry-after"] == "3"
                    err = r.json()["error"]
                    assert err["code"] == "UNAVAILABLE" and "queue is full" in err["message"]
                else:
                    assert np.abs(dec(r.json()["descriptors"]) - reference("point_encoder", x)).max() <= 1e-5
            with httpx.Client(base_url=srv.url) as c:
                assert metric(c, "lcd_rejected_requests_total", model="point_encoder", reason="queue_full") == codes.count(503)
                assert c.post("/describe/points", json={"patches": enc(inputs[0])}).status_code == 200  # still serving
        finally:
            assert srv.stop() == 0


class TestPersistence:
    @pytest.mark.slow  # three server processes in a row
    def test_submaps_survive_restart_and_crash(self, bundle_dir, clouds, scene, tmp_path):
        data = tmp_path / "data"
        env = {"LCD_GRPC_ENABLED": "false", "LCD_SUBMAP_VOXEL_SIZE": "0.3"}  # ~170 patches per submap
        srv = ServerProcess(bundle_dir, data, tmp_path / "a.log", env).wait_ready()
        query = {"image": ("q.png", png(scene.colors[1]), "image/png")}
        try:
            with httpx.Client(base_url=srv.url, timeout=60) as c:
                for i in range(3):
                    ok_json(c.post("/submaps", json={"id": f"frame-{i}", "cloud": enc(clouds[i]), "metadata": {"frame": i}}))
                ok_json(c.delete("/submaps/frame-2"))
                listed = ok_json(c.get("/submaps"))
                hits = ok_json(c.post("/submaps/search", files=query, data={"k": "5"}))
        finally:
            assert srv.stop() == 0  # clean SIGTERM

        srv = ServerProcess(bundle_dir, data, tmp_path / "b.log", env).wait_ready()
        try:
            with httpx.Client(base_url=srv.url, timeout=60) as c:
                assert ok_json(c.get("/submaps")) == listed
                again = ok_json(c.post("/submaps/search", files=query, data={"k": "5"}))
                assert [h["id"] for h in again] == [h["id"] for h in hits] and {h["id"] for h in hits} == {"frame-0", "frame-1"}
                np.testing.assert_allclose([h["score"] for h in again], [h["score"] for h in hits], atol=1e-6)
                # acknowledged, then killed without any shutdown: the write must already be durable
                ok_json(c.post("/submaps", json={"id": "after-crash", "cloud": enc(clouds[3]), "metadata": {"k": 1}}))
            srv.proc.send_signal(signal.SIGKILL)
            srv.proc.wait()
        finally:
            srv.stop()

        srv = ServerProcess(bundle_dir, data, tmp_path / "c.log", env).wait_ready()
        try:
            with httpx.Client(base_url=srv.url, timeout=60) as c:
                ids = [s["id"] for s in ok_json(c.get("/submaps"))["submaps"]]
                assert ids == ["after-crash", "frame-0", "frame-1"]
                assert ok_json(c.get("/submaps/after-crash"))["metadata"] == {"k": 1}
        finally:
            assert srv.stop() == 0


class TestDrain:
    @pytest.mark.slow
    def test_sigterm_finishes_in_flight_work(self, bundle_dir, reference, card, tmp_path):
        """SIGTERM while a request is being computed: it still gets its full, correct answer; then exit 0."""
        env = {"LCD_MAX_BATCH_SIZE": "8", "LCD_GRPC_ENABLED": "false", "LCD_DRAIN_TIMEOUT_S": "300"}  # any machine load fits the drain
        srv = ServerProcess(bundle_dir, tmp_path / "data", tmp_path / "serve.log", env).wait_ready()
        x = rand_point_patches(np.random.default_rng(1), 160, card["num_points"])
        result = {}

        def call():
            with httpx.Client(base_url=srv.url, timeout=120) as c:
                result["response"] = c.post("/describe/points", json={"patches": enc(x)})

        t = threading.Thread(target=call)
        try:
            t.start()
            with httpx.Client(base_url=srv.url, timeout=10) as c:
                # wait (no time limit asserted) until the request's first batches ran
                while metric(c, "lcd_inference_count_total", model="point_encoder") == 0 and t.is_alive():
                    time.sleep(0.005)
            srv.proc.send_signal(signal.SIGTERM)
            t.join(120)
            assert srv.proc.wait(60) == 0, srv.log()
            r = result["response"]
            assert r.status_code == 200, r.text
            assert np.abs(dec(r.json()["descriptors"]) - reference("point_encoder", x)).max() <= 1e-5
        finally:
            srv.stop()


class TestStartup:
    def test_missing_model_exits_with_a_message(self, tmp_path):
        srv = ServerProcess(tmp_path / "no-such-bundle", tmp_path / "data", tmp_path / "serve.log", {"LCD_GRPC_ENABLED": "false"})
        assert srv.proc.wait(60) == 1
        assert "no model.json in" in srv.log() and "--model PATH" in srv.log()
        srv.stop()

    def test_not_ready_until_loaded(self, tmp_path):
        """Before Service.start(): liveness yes, readiness and every call 503."""
        import asyncio

        from lcd.server.rest import create_app
        from lcd.server.service import Service
        from lcd.server.settings import Settings

        settings = Settings(data_dir=tmp_path)
        app = create_app(Service(settings), settings)

        async def calls():
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://lcd") as c:
                return await c.get("/healthz"), await c.get("/readyz"), await c.post("/match", json={"a": [[1.0]], "b": [[1.0]]})

        health, ready, call = asyncio.run(calls())
        assert health.status_code == 200
        assert ready.status_code == 503 and ready.json()["status"] == "loading"
        assert call.status_code == 503 and call.json()["error"]["code"] == "UNAVAILABLE" and "loading" in call.json()["error"]["message"]
        assert call.headers["retry-after"] == "1"


class TestHotPath:
    def test_every_route_and_dependency_runs_on_the_event_loop(self, tmp_path):
        """FastAPI runs a plain ``def`` endpoint or dependency in its thread pool: a thread hand-off per request each."""
        import inspect

        from fastapi.routing import APIRoute

        from lcd.server.rest import ROUTERS, create_app, oip_router
        from lcd.server.service import Service
        from lcd.server.settings import Settings

        settings = Settings(data_dir=tmp_path)
        app = create_app(Service(settings), settings)

        def sync_calls(dependant, where):
            for dep in dependant.dependencies:
                yield from sync_calls(dep, where)
            if dependant.call is not None and not inspect.iscoroutinefunction(dependant.call):
                yield f"{where}: {dependant.call.__name__}"

        included = [r for router in (*ROUTERS, oip_router) for r in router.routes]
        routes = [r for r in (*app.routes, *included) if isinstance(r, APIRoute)]
        assert len(routes) > 20 and {"/describe/points", "/v2/models/{name}/infer", "/docs"} <= {r.path for r in routes}
        found = [c for r in routes for c in sync_calls(r.dependant, f"{sorted(r.methods)[0]} {r.path}")]
        assert found == []


class TestImports:
    def test_server_never_imports_torch_or_training(self):
        import subprocess
        import sys

        code = ("import sys, lcd.server.app, lcd.server.rest, lcd.server.service, lcd.server.submaps, lcd.matching, lcd.vlad; "
                "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith(('torch.', 'lcd.training'))); print(bad); sys.exit(bool(bad))")
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr

    def test_domain_code_has_no_onnxruntime_or_faiss(self):
        import subprocess
        import sys

        code = "import sys, lcd.matching, lcd.vlad; bad = [m for m in ('onnxruntime', 'faiss', 'torch') if m in sys.modules]; print(bad); sys.exit(bool(bad))"
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr
