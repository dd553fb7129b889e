"""Tracking streams of a real ``lcd serve``: gRPC ``Track`` and the ``/track`` WebSocket, through the SDK's four
clients, the raw stub and the ``lcd track`` CLI.

One server for the module, with API keys and small tracking limits; its map is a synthetic room built over
HTTP with ``build_map`` (keyframe submaps) without the frames the streams then track, so every tracked
frame is one the map never saw. The poses are checked against the scene's true ones.
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
import time

import grpc
import numpy as np
import pytest

from lcd.client import AsyncLCDClient, AsyncLCDGrpcClient, LCDClient, LCDError, LCDGrpcClient
from lcd.codec import encode_png
from lcd.localize import pose_error
from lcd.v1 import lcd_pb2, lcd_pb2_grpc
from lcdtest.helpers import metric as metric_of, wait_for
from lcdtest.servers import REPO, ServerProcess

TRACKED = range(15, 30)
READER, WRITER = "track-reader", "track-writer"


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    from lcd.synthetic import make_scene, write_scene

    scene = make_scene(seed=3, width=320, height=240, num_frames=40)
    return scene, write_scene(scene, tmp_path_factory.mktemp("track") / "room", layout="3dmatch")


@pytest.fixture(scope="module")
def srv(bundle_dir, room, tmp_path_factory):
    root = tmp_path_factory.mktemp("track-server")
    env = {"LCD_API_KEYS": f"{READER}:read,{WRITER}", "LCD_TRACK_MAX_SESSIONS": "2", "LCD_TRACK_IDLE_TIMEOUT_S": "3", "LCD_SUBMAP_VOXEL_SIZE": "0.3",
           "LCD_MAX_REQUEST_BYTES": str(4 * 2**20), "LCD_GRPC_MAX_RECEIVE_BYTES": str(4 * 2**20)}  # fmt: skip
    s = ServerProcess(bundle_dir, root / "data", root / "serve.log", env).wait_ready()
    try:
        with LCDClient(s.url, api_key=WRITER, timeout=120) as c:
            records = c.build_map(room[1], frames="0:40", exclude=f"{TRACKED[0]}:{TRACKED[-1] + 1}", submap_frames=10, overlap=3, progress=False)
        assert len(records) == 4 and all("bounds" in r for r in records)
    except BaseException:
        s.stop()
        raise
    yield s
    assert s.stop() == 0, s.log()


@pytest.fixture(scope="module")
def frames(room):
    scene = room[0]
    return [scene.frame(i).color for i in TRACKED]


@pytest.fixture(scope="module")
def intr(room):
    return room[0].intrinsics.to_dict()


def check_poses(results, scene, frames=TRACKED):
    assert [r.index for r in results] == list(range(len(frames)))
    assert results[0].state == "relocalized"
    assert all(r.state in ("tracking", "relocalized") for r in results[1:])
    assert sum(r.state == "relocalized" for r in results[1:]) <= 1
    for r, i in zip(results, frames):
        rot, trans = pose_error(r.pose, scene.frame(i).pose)
        assert trans < 0.05 and rot < 2.0, (i, r.state, rot, trans)
    assert len({r.session for r in results}) == 1 and results[0].session


def metric(url: str, name: str, **labels) -> float:
    return metric_of(url, name, api_key=READER, **labels)


def grpc_url(srv) -> str:
    return f"127.0.0.1:{srv.grpc_port}"


class TestTrack:
    def test_grpc_tracks_frames_the_map_never_saw(self, srv, room, frames, intr):
        with LCDGrpcClient(grpc_url(srv), api_key=READER, timeout=60) as c:  # tracking is a read
            results = list(c.track(frames, intr))
        check_poses(results, room[0])
        assert results[0].submap_id is not None and all(r.dropped == () and r.dropped_total == 0 for r in results)
        assert all(r.server_ms > 0 for r in results)

    def test_the_websocket_tracks_the_same_frames(self, srv, room, frames, intr):
        with LCDClient(srv.url, api_key=READER, timeout=60) as c:
            results = list(c.track(((f, 0.1 * i) for i, f in enumerate(frames)), intr))
        check_poses(results, room[0])
        assert [r.timestamp for r in results] == pytest.approx([0.1 * i for i in range(len(frames))])

    def test_async_clients(self, srv, room, frames, intr):
        async def run(make):
            async with make() as c:
                return [r async for r in c.track(frames[:6], intr)]

        for make in (lambda: AsyncLCDGrpcClient(grpc_url(srv), api_key=READER), lambda: AsyncLCDClient(srv.url, api_key=READER)):
            check_poses(asyncio.run(run(make)), room[0], TRACKED[:6])

    @pytest.mark.parametrize("transport", ["grpc", "ws"])
    def test_frames_with_depth_are_tracked_by_icp(self, srv, room, intr, transport):
        """Each frame with its depth: the keyframe submaps store their clouds too, so frames after the first are tracked
        by colored ICP (a fitness in every reply); a frame whose depth is unreadable is that frame's error."""
        scene = room[0]
        sent = [{"image": scene.frame(i).color, "depth": scene.frame(i).depth} for i in TRACKED[:8]]
        sent.insert(3, {"image": scene.frame(TRACKED[2]).color, "depth": np.zeros((240, 320), np.uint16)})
        client = LCDGrpcClient(grpc_url(srv), api_key=READER) if transport == "grpc" else LCDClient(srv.url, api_key=READER)
        with client as c:
            results = list(c.track(sent, intr))
        bad = results.pop(3)
        assert bad.state == "error" and bad.error_code == "INVALID_ARGUMENT" and "no pixel > 0" in bad.reason
        assert results[0].state == "relocalized" and [r.state for r in results[1:]] == ["tracking"] * 7
        for r, i in zip(results, TRACKED[:8]):
            rot, trans = pose_error(r.pose, scene.frame(i).pose)
            assert trans < 0.05 and rot < 2.0, (i, r.state, rot, trans)
        assert all(r.fitness is not None and r.fitness >= 0.5 for r in results[1:])

    @pytest.mark.parametrize("transport", ["grpc", "ws"])
    def test_a_bad_frame_gets_an_error_reply_and_the_stream_goes_on(self, srv, room, frames, intr, transport):
        small = np.zeros((50, 60, 3), np.uint8)
        sent = [frames[0], b"not an image", frames[1], small, {"image": frames[2], "intrinsics": {**intr, "fx": float("nan")}}, frames[3]]
        client = LCDGrpcClient(grpc_url(srv), api_key=READER) if transport == "grpc" else LCDClient(srv.url, api_key=READER)
        with client as c:
            results = list(c.track(sent, intr))
        assert [r.state for r in results] == ["relocalized", "error", "tracking", "error", "error", "tracking"]
        assert results[1].error_code == "INVALID_ARGUMENT" and "image" in results[1].reason
        assert "60x50" in results[3].reason and "intrinsics" in results[3].reason
        assert "fx" in results[4].reason
        for r, i in ((results[2], TRACKED[1]), (results[5], TRACKED[3])):
            rot, trans = pose_error(r.pose, room[0].frame(i).pose)
            assert trans < 0.05 and rot < 2.0

    @pytest.mark.parametrize("transport", ["grpc", "ws"])
    def test_an_oversized_frame_is_refused_with_resource_exhausted(self, srv, frames, intr, transport):
        huge = b"\xff\xd8" + bytes(5 * 2**20)  # 5 MiB, over the server's 4 MiB message limits
        if transport == "grpc":  # gRPC's own receive limit ends the call
            with LCDGrpcClient(grpc_url(srv), api_key=READER) as c, pytest.raises(LCDError) as e:
                list(c.track([frames[0], huge], intr))
            assert e.value.status == 413 and e.value.code == "RESOURCE_EXHAUSTED"
        else:  # the WebSocket answers that frame and goes on
            with LCDClient(srv.url, api_key=READER) as c:
                results = list(c.track([frames[0], huge, frames[1]], intr))
            assert [r.state for r in results] == ["relocalized", "error", "tracking"]
            assert results[1].error_code == "RESOURCE_EXHAUSTED" and "max_request_bytes" in results[1].reason

    def test_frames_sent_faster_than_served_drop_the_oldest(self, srv, frames, intr):
        """No window: all 15 frames arrive while the first one relocalizes; the inbox keeps the newest."""
        with LCDGrpcClient(grpc_url(srv), api_key=READER) as c:
            results = list(c.track(frames, intr, window=None))
        answered = [r.index for r in results]
        dropped = [i for r in results for i in r.dropped]
        assert sorted(answered + dropped) == list(range(len(frames)))
        assert dropped and results[-1].dropped_total == len(dropped)
        assert answered[-1] == len(frames) - 1  # the newest frame is always answered
        assert results[0].state == "relocalized"

    def test_a_bad_config_ends_the_stream_with_its_status(self, srv, intr):
        with LCDGrpcClient(grpc_url(srv), api_key=READER) as c:
            with pytest.raises(LCDError) as e:
                list(c.track([], {**intr, "fy": -1.0}))
            assert e.value.code == "INVALID_ARGUMENT" and "fy" in e.value.message
            with pytest.raises(LCDError) as e:
                list(c.track([], intr, submaps=["no-such-submap"]))
            assert e.value.code == "NOT_FOUND" and "no-such-submap" in e.value.message
        with LCDClient(srv.url, api_key=READER) as c, pytest.raises(LCDError) as e:
            list(c.track([], intr, method="sift"))
        assert e.value.status == 400 and "method" in e.value.message
        stub = lcd_pb2_grpc.LCDStub(grpc.insecure_channel(grpc_url(srv)))
        frame = lcd_pb2.TrackRequest(frame=lcd_pb2.TrackFrame(image=b"x"))
        with pytest.raises(grpc.RpcError) as e:
            list(stub.Track(iter([frame]), metadata=(("authorization", f"Bearer {READER}"),), timeout=30))
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "TrackConfig" in e.value.details()

    def test_keys_apply(self, srv, frames, intr):
        for client in (LCDGrpcClient(grpc_url(srv)), LCDClient(srv.url), LCDGrpcClient(grpc_url(srv), api_key="wrong")):
            with client as c, pytest.raises(LCDError) as e:
                list(c.track(frames[:1], intr))
            assert e.value.status == 401 and e.value.code == "UNAUTHENTICATED"
        # a browser cannot set headers on a WebSocket: the key may come in the config message
        import websockets.sync.client as wsc

        with wsc.connect(srv.url.replace("http://", "ws://") + "/track") as ws:
            ws.send(json.dumps({"intrinsics": intr, "api_key": READER}))
            ws.send(encode_png(frames[0]))
            ws.send(json.dumps({"end": True}))
            reply = json.loads(ws.recv(timeout=60))
        assert reply["state"] == "relocalized" and len(reply["pose"]) == 4

    def test_sessions_are_capped_and_freed_at_once(self, srv, frames, intr):
        """Two sessions held open (the server's cap), a third refused; closing one frees its slot."""
        clients = [LCDGrpcClient(grpc_url(srv), api_key=READER) for _ in range(3)]
        gates = [threading.Event(), threading.Event()]

        def held(gate):  # one frame, then wait for the gate: the stream stays open
            yield frames[0]
            gate.wait(30)

        streams = [clients[i].track(held(gates[i]), intr) for i in range(2)]
        try:
            for s in streams:
                assert next(s).state == "relocalized"
            assert metric(srv.url, "lcd_track_sessions") == 2
            with pytest.raises(LCDError) as e:
                list(clients[2].track(frames[:1], intr))
            assert e.value.status == 503 and "track_max_sessions" in e.value.message
            streams[0].close()  # the client goes away (cancels the call)
            wait_for(lambda: metric(srv.url, "lcd_track_sessions") == 1, 10, "the closed session's slot")
            assert [r.state for r in clients[2].track(frames[:1], intr)] == ["relocalized"]
        finally:
            for g in gates:
                g.set()
            for s in streams:
                s.close()
            for c in clients:
                c.close()
        wait_for(lambda: metric(srv.url, "lcd_track_sessions") == 0, 10, "every session closed")

    @pytest.mark.parametrize("transport", ["grpc", "ws"])
    def test_an_idle_session_ends(self, srv, frames, intr, transport):
        stop = threading.Event()

        def stalled():
            yield frames[0]
            stop.wait(30)  # no frame for longer than LCD_TRACK_IDLE_TIMEOUT_S (3 s)

        client = LCDGrpcClient(grpc_url(srv), api_key=READER) if transport == "grpc" else LCDClient(srv.url, api_key=READER)
        try:
            with client as c:
                stream = c.track(stalled(), intr)
                assert next(stream).state == "relocalized"
                t0 = time.monotonic()
                with pytest.raises(LCDError) as e:
                    next(stream)
                assert e.value.status == 504 and "track_idle_timeout_s" in e.value.message
                assert time.monotonic() - t0 < 25
        finally:
            stop.set()

    def test_metrics_count_frames_states_and_drops(self, srv):
        assert metric(srv.url, "lcd_track_frames_total", state="tracking") >= 20
        assert metric(srv.url, "lcd_track_frames_total", state="relocalized") >= 5
        assert metric(srv.url, "lcd_track_frames_total", state="error") >= 6
        assert metric(srv.url, "lcd_track_dropped_frames_total") >= 1
        assert metric(srv.url, "lcd_track_frame_duration_seconds_count") >= 30
        assert metric(srv.url, "lcd_grpc_requests_total", method="Track", code="OK") >= 3

    def test_the_cli_streams_a_scan_and_writes_poses(self, srv, room, tmp_path):
        out, tum = tmp_path / "track.json", tmp_path / "track.txt"
        env = {**os.environ, "LCD_API_KEY": READER}
        cmd = [sys.executable, "-m", "lcd.cli", "track", "--scan", str(room[1]), "--frames", f"{TRACKED[0]}:{TRACKED[-1] + 1}", "--server",
               f"grpc://{grpc_url(srv)}", "--out", str(out), "--tum", str(tum), "--quiet"]  # fmt: skip
        done = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO, timeout=300)
        assert done.returncode == 0, done.stderr
        data = json.loads(out.read_text())
        rows = data["frames"]
        assert [r["frame"] for r in rows] == list(TRACKED)
        for r in rows:
            rot, trans = pose_error(np.array(r["pose"]), room[0].frame(r["frame"]).pose)
            assert trans < 0.05 and rot < 2.0
            assert r["server_ms"] > 0 and r["round_trip_ms"] >= r["server_ms"] and r["received_at"] > 1e9
        summary = data["summary"]
        assert summary["frames"] == len(TRACKED) and summary["with_pose"] == len(TRACKED) and summary["dropped"] == 0
        assert json.loads(done.stdout)["with_pose"] == len(TRACKED)
        lines = [x.split() for x in tum.read_text().splitlines() if not x.startswith("#")]
        assert len(lines) == len(TRACKED) and [float(x[0]) for x in lines] == list(TRACKED)
        np.testing.assert_allclose([float(v) for v in lines[0][1:4]], np.array(rows[0]["pose"])[:3, 3], atol=1e-5)

    def test_the_cli_reads_an_image_folder_and_a_video(self, srv, room, intr, tmp_path):
        folder = tmp_path / "frames"
        folder.mkdir()
        for n, i in enumerate(TRACKED[:5]):
            (folder / f"{n:04d}.png").write_bytes(encode_png(room[0].frame(i).color))
        cmd = [sys.executable, "-m", "lcd.cli", "track", "--images", str(folder), "--intrinsics", json.dumps(intr), "--server", srv.url,
               "--out", str(tmp_path / "t.json"), "--quiet"]  # fmt: skip
        done = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "LCD_API_KEY": READER}, cwd=REPO, timeout=300)
        assert done.returncode == 0, done.stderr
        rows = json.loads((tmp_path / "t.json").read_text())["frames"]
        assert [r["frame"] for r in rows] == list(range(5)) and all(r["pose"] is not None for r in rows)
        import cv2

        video = tmp_path / "walk.avi"
        writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (intr["width"], intr["height"]))
        for i in TRACKED[:6]:
            writer.write(cv2.cvtColor(room[0].frame(i).color, cv2.COLOR_RGB2BGR))
        writer.release()
        cmd = [sys.executable, "-m", "lcd.cli", "track", "--video", str(video), "--frames", "1:6", "--intrinsics", json.dumps(intr), "--server",
               f"grpc://{grpc_url(srv)}", "--out", str(tmp_path / "v.json"), "--quiet"]  # fmt: skip
        done = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "LCD_API_KEY": READER}, cwd=REPO, timeout=300)
        assert done.returncode == 0, done.stderr
        rows = json.loads((tmp_path / "v.json").read_text())["frames"]
        assert [r["frame"] for r in rows] == [1, 2, 3, 4, 5] and all(r["pose"] is not None for r in rows)
        for r in rows:  # MJPG's loss moves a keypoint a little, not the pose
            rot, trans = pose_error(np.array(r["pose"]), room[0].frame(TRACKED[r["frame"]]).pose)
            assert trans < 0.05 and rot < 2.0
        bad = subprocess.run([sys.executable, "-m", "lcd.cli", "track", "--images", str(folder), "--server", srv.url], capture_output=True,
                             text=True, cwd=REPO, timeout=120)  # fmt: skip
        assert bad.returncode != 0 and "--intrinsics" in bad.stderr

    def test_no_500_was_served(self, srv):
        assert metric(srv.url, "lcd_grpc_requests_total", code="INTERNAL") == 0
        assert "Traceback" not in srv.log()


def test_a_shutdown_ends_open_streams_with_unavailable(bundle_dir, room, frames, intr, tmp_path):
    """SIGTERM while a stream waits for its next frame: the stream ends with 503 / UNAVAILABLE at once and the
    server exits 0 well inside its drain timeout (a stream has no end of its own to wait for)."""
    import signal

    s = ServerProcess(bundle_dir, tmp_path / "data", tmp_path / "serve.log", {"LCD_SUBMAP_VOXEL_SIZE": "0.3"}).wait_ready()
    stop = threading.Event()
    try:
        with LCDClient(s.url, timeout=120) as c:
            c.build_map(room[1], frames="0:12", submap_frames=12, progress=False)

        def held():
            yield frames[0]
            stop.wait(60)

        with LCDGrpcClient(f"127.0.0.1:{s.grpc_port}") as g:
            stream = g.track(held(), intr)
            assert next(stream).state in ("relocalized", "lost")
            t0 = time.monotonic()
            s.proc.send_signal(signal.SIGTERM)
            with pytest.raises(LCDError) as e:
                next(stream)
            assert e.value.status == 503 and "shutting down" in e.value.message
            assert s.proc.wait(30) == 0 and time.monotonic() - t0 < 25
    finally:
        stop.set()
        s.stop()
