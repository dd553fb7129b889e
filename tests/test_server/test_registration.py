"""An RGB-D frame localized against a submap stored as a bare cloud, on a real ``lcd serve`` (the shared loopback server):
POST /localize and rpc Localize with depth (method registration, auto), the stored registration cloud, and bad depth.

The served model may be untrained: the LCD hypotheses may find nothing, FPFH's do (the scene's boxes), so these tests
hold the route and the contract: a verified pose near the truth, its fitness and thresholds in the reply, the same
answer over both transports, and a clear 400 / INVALID_ARGUMENT naming the field for bad depth.
"""

from __future__ import annotations

import grpc
import numpy as np
import pytest

from lcd import arrays
from lcd.client import LCDError
from lcd.codec import to_tensor
from lcd.localize import pose_error
from lcd.patches import cloud_from_frame
from lcd.v1 import lcd_pb2

enc = arrays.encode
SUBMAP = "rgbd-room"
QUERY = 10


@pytest.fixture(scope="module")
def room(synthetic_scene):
    return synthetic_scene


@pytest.fixture(scope="module")
def intr(room) -> dict:
    return room.intrinsics.to_dict()


@pytest.fixture(scope="module")
def submap(client, room):
    """Frames 8 and 12 of the 320x240 scene fused into one cloud, stored as a bare cloud (no keyframes)."""
    cloud = np.concatenate([cloud_from_frame(room.frame(i), stride=2) for i in (8, 12)])
    r = client.post("/submaps", json={"id": SUBMAP, "cloud": enc(cloud), "metadata": {"room": "rgbd"}})
    assert r.status_code == 200, r.text
    return r.json()


def rgbd(room, **fields) -> dict:
    base = {"image": enc(room.colors[QUERY]), "intrinsics": room.intrinsics.to_dict(), "submap_id": SUBMAP, "depth": enc(room.depths[QUERY])}
    base.update(fields)
    return {k: v for k, v in base.items() if v is not None}


@pytest.fixture(scope="module")
def reply(client, room, submap):
    r = client.post("/localize", json=rgbd(room))
    assert r.status_code == 200, r.text
    return r.json()


class TestRegistration:
    def test_the_submap_keeps_its_cloud(self, submap):
        assert submap["cloud"]["count"] > 1000 and "features" not in submap

    def test_auto_registers_the_depth_frame(self, reply, room):
        assert reply["success"], reply["reason"]
        assert reply["method"] == "registration" and reply["submap_id"] == SUBMAP
        rot, trans = pose_error(np.asarray(reply["pose"]), room.poses[QUERY])
        assert rot < 1.0 and trans < 0.03, (rot, trans)
        th = reply["thresholds"]
        assert th == {"min_fitness": 0.5, "max_rmse": 0.012, "max_free_space": 0.15, "min_colour_correlation": 0.6}
        assert reply["fitness"] >= th["min_fitness"] and reply["inlier_rmse"] <= th["max_rmse"]
        c = reply["candidates"][0]
        assert c["method"] == "registration" and c["fitness"] == reply["fitness"] and c["num_inliers"] >= 6

    def test_every_transport_agrees(self, reply, room, intr, sdk_http, sdk_grpc):
        for sdk in (sdk_http, sdk_grpc):
            loc = sdk.localize(room.colors[QUERY], intr, submap_id=SUBMAP, depth=room.depths[QUERY])
            assert loc.success and loc.method == "registration" and loc.fitness == pytest.approx(reply["fitness"])
            assert np.allclose(loc.pose, np.asarray(reply["pose"]), atol=1e-6)
            assert loc.thresholds == pytest.approx(reply["thresholds"]) and loc.candidates[0]["fitness"] == pytest.approx(reply["fitness"])

    def test_a_cloud_in_the_request(self, client, room, submap):
        cloud = np.concatenate([cloud_from_frame(room.frame(i), stride=2) for i in (8, 12)])
        r = client.post("/localize", json=rgbd(room, submap_id=None, cloud=enc(cloud)))
        assert r.status_code == 200 and r.json()["success"] and r.json()["method"] == "registration", r.text

    def test_the_2d3d_route_stays_on_request(self, client, room, submap):
        r = client.post("/localize", json=rgbd(room, method="lcd"))
        assert r.status_code == 200 and r.json()["method"] == "lcd" and "thresholds" not in r.json(), r.text

    def test_a_wrong_depth_scale_gives_no_pose(self, client, room, submap):
        """Depth read at twice its scale: a cloud of the wrong size does not register, and says why."""
        raw = np.round(room.depths[QUERY] * 1000).astype(np.uint16)
        r = client.post("/localize", json=rgbd(room, depth=enc(raw), depth_scale=2000.0))
        body = r.json()
        assert r.status_code == 200 and body["success"] is False and body["pose"] is None, r.text
        assert any(w in body["reason"] for w in ("fitness", "RMSE", "in front of", "RANSAC inliers")), body["reason"]

    def test_the_cli_sends_the_depth_png(self, server, room, submap, tmp_path):
        import json
        import subprocess
        import sys

        import cv2

        image, depth = tmp_path / "frame.png", tmp_path / "depth.png"
        cv2.imwrite(str(image), cv2.cvtColor(room.colors[QUERY], cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(depth), np.round(room.depths[QUERY] * 1000).astype(np.uint16))
        run = subprocess.run([sys.executable, "-m", "lcd.cli", "localize", str(image), "--depth", str(depth), "--submap", SUBMAP, "--server", server.url,
                              "--intrinsics", json.dumps(room.intrinsics.to_dict()), "--out", str(tmp_path / "pose.npz")],
                             capture_output=True, text=True, timeout=300)  # fmt: skip
        assert run.returncode == 0, run.stderr
        out = json.loads(run.stdout)
        assert out["method"] == "registration" and out["success"] and out["thresholds"]["min_fitness"] == 0.5 and out["fitness"] >= 0.5
        assert np.load(tmp_path / "pose.npz")["pose"].shape == (4, 4)

    def test_retrieval_by_cloud(self, client, room, submap):
        r = client.post("/localize", json=rgbd(room, submap_id=None, retrieval="cloud", candidates=2))
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["success"] and body["submap_id"] == SUBMAP and body["candidates"][0]["score"] is not None, body["reason"]


ZEROS = np.zeros((240, 320), np.float32)

BAD_DEPTH = [
    ("all zeros", {"depth": enc(ZEROS)}, "depth has no pixel > 0"),
    ("NaN", {"depth": enc(np.full((240, 320), np.nan, np.float32))}, "depth"),
    ("negative", {"depth": enc(-np.ones((240, 320), np.float32))}, "depth has negative values"),
    ("wrong size", {"depth": enc(np.ones((10, 10), np.float32))}, "depth must have shape (240, 320)"),
    ("zero depth scale", {"depth": enc(np.ones((240, 320), np.uint16)), "depth_scale": 0.0}, "depth_scale must be a finite number > 0"),
    ("zero depth scale, float depth", {"depth_scale": 0.0}, "depth_scale must be a finite number > 0"),
    ("registration without depth", {"depth": None, "method": "registration"}, "needs the query's depth"),
    ("unknown retrieval", {"retrieval": "lidar"}, "retrieval"),
]


class TestBadDepth:
    @pytest.mark.parametrize("name,fields,phrase", BAD_DEPTH, ids=[b[0] for b in BAD_DEPTH])
    def test_rest(self, client, room, submap, name, fields, phrase):
        r = client.post("/localize", json=rgbd(room, **fields))
        assert r.status_code == 400, r.text
        err = r.json()["error"]
        assert err["code"] == "INVALID_ARGUMENT" and phrase in err["message"], err["message"]

    def test_grpc(self, stub, room, submap):
        base = {"image_array": to_tensor(room.colors[QUERY]), "intrinsics": lcd_pb2.Intrinsics(**room.intrinsics.to_dict()), "submap_id": SUBMAP}
        for depth, phrase in ((ZEROS, "no pixel > 0"), (np.ones((10, 10), np.float32), "depth must have shape")):
            with pytest.raises(grpc.RpcError) as info:
                stub.Localize(lcd_pb2.LocalizeRequest(**base, depth=to_tensor(depth)))
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT and phrase in info.value.details(), info.value.details()

    def test_sdk(self, sdk_grpc, room, intr, submap):
        with pytest.raises(LCDError) as info:
            sdk_grpc.localize(room.colors[QUERY], intr, submap_id=SUBMAP, depth=ZEROS)
        assert info.value.status == 400 and "no pixel > 0" in info.value.message

    def test_no_500_was_served(self, client, submap):
        text = client.get("/metrics").text
        assert not [line for line in text.splitlines() if 'route="/localize"' in line and 'status="500"' in line]


def test_a_restarted_server_prepares_the_stored_clouds(bundle_dir, room, tmp_path):
    """The registration sides of stored submaps are prepared in the background after start, not by the first query."""
    from lcd.client import LCDClient
    from lcdtest.helpers import metric, wait_for
    from lcdtest.servers import ServerProcess

    data, env = tmp_path / "data", {"LCD_SUBMAP_VOXEL_SIZE": "0.3"}
    first = ServerProcess(bundle_dir, data, tmp_path / "one.log", env).wait_ready()
    try:
        with LCDClient(first.url, timeout=120) as c:
            c.add_submap("warm", cloud=cloud_from_frame(room.frame(8), stride=2))
    finally:
        assert first.stop() == 0
    again = ServerProcess(bundle_dir, data, tmp_path / "two.log", env).wait_ready()
    try:
        wait_for(lambda: metric(again.url, "lcd_registration_cache_submaps") == 1, timeout=60, what="the background preparation")
    finally:
        assert again.stop() == 0, again.log()
