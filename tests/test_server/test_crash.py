"""Crash safety, graceful shutdown under load and memory growth of a real ``lcd serve``.

- ``TestKills``: a write load of submap adds and deletes, the server SIGKILLed at seeded
  random moments ``KILLS`` times; after each restart every acknowledged write is there and
  searchable, every acknowledged delete stays deleted, every unacknowledged write is either
  fully there or absent, and start-up never fails on a half-written file.
- ``TestShutdownUnderLoad``: SIGTERM during sustained REST + gRPC load: every admitted request
  completes correctly, the rest get 503 / UNAVAILABLE (or find the port closed), health turns
  NOT_SERVING first, the process exits 0 within its drain timeout.
- ``TestLeaks``: after warm-up, 200 malformed and 200 good requests grow the server's RSS by
  less than 32 MiB (in the style of Triton's input-size tests).
"""

from __future__ import annotations

import os
import signal
import threading
import time

import grpc
import httpx
import numpy as np
import pytest

from lcd import arrays
from lcd.codec import from_tensor, to_tensor
from lcd.v1 import lcd_pb2, lcd_pb2_grpc
from lcdtest.helpers import crop, metric, point_patches, wait_for
from lcdtest.servers import ServerProcess

KILLS = 20
MIN_PRESENT = 3  # the write load deletes only while more submaps than this are acknowledged as present
FAST = {"LCD_CHUNK_TUNE_S": "0", "LCD_LOG_LEVEL": "warning"}


def enc(x):
    return arrays.encode(np.ascontiguousarray(x))


def rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS")


@pytest.mark.slow
class TestKills:
    def test_sigkill_during_writes_loses_nothing_acknowledged(self, bundle_dir, clouds, scene, tmp_path):
        rng = np.random.default_rng(20261215)
        data = tmp_path / "data"
        base = crop(clouds[1], 1.0)  # enough descriptors for the dictionary of the first submap
        acked: dict[str, str] = {}  # id -> "present" | "deleted", only for acknowledged writes
        pending: set[str] = set()  # ids whose last write was never acknowledged
        clouds_of: dict[str, np.ndarray] = {}
        counter = [0]
        restarts = []

        for kill in range(KILLS):
            t0 = time.monotonic()
            srv = ServerProcess(bundle_dir, data, tmp_path / f"serve-{kill}.log", FAST).wait_ready(120)
            restarts.append(time.monotonic() - t0)
            try:
                self._check(srv, acked, pending, clouds_of, scene)
                stop = threading.Event()
                acks = [0]
                writers = [threading.Thread(target=self._write, args=(srv, rng.integers(2**31), base, acked, pending, clouds_of, counter, stop, acks)) for _ in range(3)]
                for w in writers:
                    w.start()
                # a seeded random moment of the write load: after 1-4 acknowledged writes, plus up to 0.4 s
                target = int(rng.integers(1, 5))
                wait_for(lambda: acks[0] >= target, timeout=180, what=f"{target} acknowledged writes")
                time.sleep(float(rng.uniform(0.0, 0.4)))
                srv.proc.send_signal(signal.SIGKILL)
                srv.proc.wait(30)
                stop.set()
                for w in writers:
                    w.join(60)
            finally:
                srv.stop()
        srv = ServerProcess(bundle_dir, data, tmp_path / "serve-final.log", FAST).wait_ready(120)
        try:
            self._check(srv, acked, pending, clouds_of, scene)
        finally:
            assert srv.stop() == 0
        present, deleted = sum(v == "present" for v in acked.values()), sum(v == "deleted" for v in acked.values())
        print(f"\nkills survived: {KILLS}/{KILLS}; acknowledged writes: {len(acked)} ({present} present, {deleted} deleted), "
              f"unacknowledged at a kill: {len(pending)}; restart to ready: median {np.median(restarts):.2f} s")  # fmt: skip
        assert present + deleted >= KILLS and present > 0 and deleted > 0, acked

    @staticmethod
    def _write(srv, seed, base, acked, pending, clouds_of, counter, stop, acks):
        rng = np.random.default_rng(seed)
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            while not stop.is_set():
                present = [k for k, v in acked.items() if v == "present"]
                # Deletes are fast and adds slow (a cloud to describe), so deleting whenever anything is present
                # could leave no submap acknowledged as present at the end: keep a few.
                if len(present) > MIN_PRESENT and rng.random() < 0.25:
                    sid, op = str(rng.choice(present)), "delete"
                else:
                    counter[0] += 1
                    sid, op = f"s{counter[0]:04d}-{seed % 1000}", "add"
                    cloud = base.copy()
                    cloud[:, :3] += rng.normal(scale=0.02, size=3).astype(np.float32)
                    clouds_of[sid] = cloud
                pending.add(sid)
                try:
                    r = c.post("/submaps", json={"id": sid, "cloud": enc(clouds_of[sid]), "metadata": {"n": int(counter[0])}}) if op == "add" else c.delete(f"/submaps/{sid}")
                except httpx.HTTPError:
                    return  # killed mid-request: this write stays unacknowledged
                if r.status_code == 200:
                    acked[sid] = "present" if op == "add" else "deleted"
                    pending.discard(sid)
                    acks[0] += 1

    @staticmethod
    def _check(srv, acked, pending, clouds_of, scene):
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            listed = {s["id"]: s for s in c.get("/submaps").json()["submaps"]}
            index = c.get("/submaps").json()["index"]
            assert index["size"] == len(listed)  # every stored submap is in the index
            for sid, state in acked.items():
                if sid in pending:
                    continue  # a later write of it was not acknowledged: either outcome is allowed
                if state == "present":
                    assert sid in listed and c.get(f"/submaps/{sid}").status_code == 200, sid
                else:
                    assert sid not in listed and c.get(f"/submaps/{sid}").status_code == 404, sid
            for sid in pending:  # fully there (a complete record with its descriptors) or absent
                if sid in listed:
                    assert listed[sid]["num_descriptors"] > 0
            if listed:
                hits = c.post("/submaps/search", json={"image": enc(scene.colors[1]), "k": len(listed)}).json()
                assert {h["id"] for h in hits} == set(listed)  # searchable, every one of them


@pytest.mark.slow
class TestShutdownUnderLoad:
    def test_sigterm_during_mixed_load(self, bundle_dir, reference, tmp_path):
        srv = ServerProcess(bundle_dir, tmp_path / "data", tmp_path / "serve.log", {"LCD_DRAIN_TIMEOUT_S": "60", "LCD_CHUNK_TUNE_S": "0", "LCD_LOG_LEVEL": "info"}).wait_ready()
        x = point_patches(4, seed=5)
        want = reference("point_encoder", x)
        failures, admitted, refused, late_cancelled, t_term = [], [0], [0], [0], [None]
        stop = threading.Event()
        lock = threading.Lock()

        def rest():
            with httpx.Client(base_url=srv.url, timeout=60) as c:
                while not stop.is_set():
                    try:
                        r = c.post("/describe/points", json={"patches": enc(x)})
                    except httpx.HTTPError:
                        with lock:
                            refused[0] += 1  # the port closed: never admitted
                        return
                    with lock:
                        if r.status_code == 200:
                            admitted[0] += 1
                            if not np.allclose(arrays.decode(r.json()["descriptors"]), want, atol=1e-5):
                                failures.append("REST: wrong descriptors")
                        elif r.status_code == 503:
                            refused[0] += 1
                            return  # told to go away: a client backs off (the SDK retries later)
                        else:
                            failures.append(f"REST {r.status_code}: {r.text[:200]}")

        def rpc():
            with grpc.insecure_channel(f"127.0.0.1:{srv.grpc_port}") as ch:
                stub = lcd_pb2_grpc.LCDStub(ch)
                while not stop.is_set():
                    started = time.monotonic()
                    try:
                        (reply,) = list(stub.DescribePoints(iter([lcd_pb2.DescribePointsRequest(patches=to_tensor(x))]), timeout=60))
                    except grpc.RpcError as exc:
                        with lock:
                            if exc.code() == grpc.StatusCode.UNAVAILABLE:
                                refused[0] += 1
                            elif exc.code() == grpc.StatusCode.CANCELLED and t_term[0] is not None and started > t_term[0]:
                                # sent after the signal and cut by the transport's own stop: never admitted
                                late_cancelled[0] += 1
                            else:
                                failures.append(f"gRPC {exc.code().name}: {exc.details()}")
                        return
                    with lock:
                        admitted[0] += 1
                        if not np.allclose(from_tensor(reply.descriptors), want, atol=1e-5):
                            failures.append("gRPC: wrong descriptors")

        from grpc_health.v1 import health_pb2, health_pb2_grpc

        threads = [threading.Thread(target=f) for f in (rest, rest, rest, rpc, rpc, rpc)]
        try:
            with grpc.insecure_channel(f"127.0.0.1:{srv.grpc_port}") as hch:
                watch = health_pb2_grpc.HealthStub(hch).Watch(health_pb2.HealthCheckRequest(service="lcd.v1.LCD"))
                assert next(watch).status == health_pb2.HealthCheckResponse.SERVING
                for t in threads:
                    t.start()
                wait_for(lambda: admitted[0] >= 30, timeout=120, what="the load to flow")
                t_term[0] = time.monotonic()
                srv.proc.send_signal(signal.SIGTERM)
                assert next(watch).status == health_pb2.HealthCheckResponse.NOT_SERVING  # readiness goes first
                code = srv.proc.wait(90)
                took = time.monotonic() - t_term[0]
                watch.cancel()
        finally:
            stop.set()
            for t in threads:
                t.join(120)
            srv.stop()
        assert code == 0, srv.log()
        assert took < 60 + 15  # within the drain timeout (plus process exit)
        assert "all completed" in srv.log(), srv.log()  # the server's own count: nothing in flight was dropped
        assert not failures, failures[:5]
        assert admitted[0] >= 30
        print(f"\nSIGTERM under load: {admitted[0]} admitted and correct, {refused[0]} refused (503 / UNAVAILABLE / port closed), "
              f"{late_cancelled[0]} sent after the signal and cancelled by the gRPC transport's stop; exit in {took:.1f} s")  # fmt: skip


@pytest.mark.slow
class TestLeaks:
    def test_rss_after_bad_and_good_requests(self, bundle_dir, tmp_path):
        srv = ServerProcess(bundle_dir, tmp_path / "data", tmp_path / "serve.log", {"LCD_CHUNK_TUNE_S": "0"}).wait_ready()
        rng = np.random.default_rng(0)
        good = {"patches": enc(point_patches(4, seed=1))}
        bad = [
            {"patches": {"dtype": "float32", "shape": [2**20, 2**20, 2**20], "b64": ""}},
            {"patches": {"dtype": "float32", "shape": [4, 1024, 6], "b64": "AAAA"}},
            {"cloud": enc(rng.uniform(0, 1, (50, 6)).astype(np.float32)), "voxel_size": -1},
            {"patches": enc(np.full((2, 1024, 6), np.nan, np.float32))},
            {"nonsense": 1},
        ]
        try:
            with httpx.Client(base_url=srv.url, timeout=60) as c:
                for _ in range(50):  # warm-up: allocator arenas, caches
                    c.post("/describe/points", json=good)
                    c.post("/describe/points", json=bad[_ % len(bad)])
                before = rss_mib(srv.proc.pid)
                for i in range(200):
                    assert c.post("/describe/points", json=bad[i % len(bad)]).status_code == 400
                    c.post("/describe/points", content=os.urandom(64), headers={"content-type": "application/json"})
                for _ in range(200):
                    assert c.post("/describe/points", json=good).status_code == 200
                after = rss_mib(srv.proc.pid)
            print(f"\nleak test: RSS {before:.1f} -> {after:.1f} MiB ({after - before:+.1f}) over 400 malformed and 200 good requests")
            assert after - before < 32.0, (before, after)
            assert metric(srv.url, "lcd_http_requests_total", route="/describe/points", status="500") == 0
        finally:
            assert srv.stop() == 0
