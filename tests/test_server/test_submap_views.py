"""What a viewer reads of a map: ``GET /submaps/{id}/cloud`` and ``/keyframes``, rpc ``GetSubmapCloud`` and
``GetSubmapKeyframes``, the SDK's ``submap_cloud`` / ``submap_keyframes``, and the keyframe views both stores keep.

The routes run on a real ``lcd serve`` with API keys (a read key reads them), real HTTP and gRPC clients; the stores
on real files and a real PostgreSQL (skipped, saying why, where none can start).
"""

from __future__ import annotations

import cv2
import grpc
import httpx
import numpy as np
import pytest

from lcd import arrays
from lcd.client import LCDClient, LCDError, LCDGrpcClient
from lcd.maps import Keyframe, keyframe_views, subsample
from lcd.server.submaps import FolderStore
from lcd.v1 import lcd_pb2, lcd_pb2_grpc
from lcdtest.helpers import crop
from lcdtest.servers import ServerProcess

CAP = 30_000  # LCD_SUBMAP_CLOUD_MAX_POINTS of the server below
KEYS = {"reader": "reader-key", "writer": "writer-key"}
D = 16
MODEL = {"model": "m", "point_encoder_sha256": "abc"}


@pytest.fixture(scope="module")
def srv(bundle_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("views")
    env = {"LCD_API_KEYS": "reader-key:read,writer-key", "LCD_SUBMAP_VOXEL_SIZE": "0.3", "LCD_SUBMAP_CLOUD_MAX_POINTS": str(CAP)}
    s = ServerProcess(bundle_dir, root / "data", root / "serve.log", env).wait_ready()
    yield s
    assert s.stop() == 0, s.log()


@pytest.fixture(scope="module")
def sdks(srv):
    with LCDClient(srv.url, api_key=KEYS["reader"], timeout=60, retries=0) as h, \
            LCDGrpcClient(f"127.0.0.1:{srv.grpc_port}", api_key=KEYS["reader"], timeout=60, retries=0) as g:  # fmt: skip
        yield {"http": h, "grpc": g}


@pytest.fixture(scope="module")
def stored(srv, scene):
    """A keyframe submap of the scene's four frames and a bare-cloud submap, written with the write key."""
    intr = scene.intrinsics.to_dict()
    kfs = [{"color": scene.colors[i], "depth": scene.depths[i], "pose": scene.poses[i], "intrinsics": intr} for i in range(len(scene))]
    from lcd.patches import cloud_from_frame

    with LCDClient(srv.url, api_key=KEYS["writer"], timeout=120) as w:
        room = w.add_submap("view-room", keyframes=kfs, metadata={"map": "view"})
        bare = w.add_submap("view-bare", crop(cloud_from_frame(scene.frame(3), stride=1), 1.0))
    return {"room": room, "bare": bare}


def rest(srv, path: str, key: str | None = "reader", **params) -> httpx.Response:
    headers = {"Authorization": f"Bearer {KEYS[key]}"} if key else {}
    return httpx.get(srv.url + path, params=params, headers=headers, timeout=60)


def stub_call(srv, method: str, request, key: str = "reader"):
    with grpc.insecure_channel(f"127.0.0.1:{srv.grpc_port}") as ch:
        return getattr(lcd_pb2_grpc.LCDStub(ch), method)(request, metadata=(("authorization", f"Bearer {KEYS[key]}"),), timeout=60)


class TestSubmapCloud:
    def test_smoke(self, srv, stored):
        r = rest(srv, "/submaps/view-room/cloud")
        assert r.status_code == 200, r.text
        body = r.json()
        points = arrays.decode(body["points"])
        total = stored["room"]["cloud"]["count"]
        assert body["id"] == "view-room" and body["total"] == total
        assert points.dtype == np.float32 and points.shape == (min(total, 20_000), 6)
        assert ((points[:, 3:] >= 0) & (points[:, 3:] <= 1)).all() and len(np.unique(points[:, 3:], axis=0)) > 100
        lo, hi = (np.asarray(b) for b in stored["room"]["bounds"])
        assert (points[:, :3] >= lo - 0.01).all() and (points[:, :3] <= hi + 0.01).all()

    def test_cardinality_and_determinism(self, srv, stored, sdks):
        total = stored["room"]["cloud"]["count"]
        everything = sdks["http"].submap_cloud("view-room", max_points=CAP)
        assert len(everything) == min(total, CAP)
        for n in (1, 500, 5000):
            a = sdks["http"].submap_cloud("view-room", max_points=n)
            b = sdks["grpc"].submap_cloud("view-room", max_points=n)
            assert a.shape == (n, 6) and a.dtype == np.float32
            np.testing.assert_array_equal(a, b)  # the same rows over both transports, and again
            np.testing.assert_array_equal(a, sdks["http"].submap_cloud("view-room", max_points=n))
            if total <= CAP:  # a subset of the stored points, in their stored order
                rows = {tuple(p) for p in everything.tolist()}
                assert all(tuple(p) in rows for p in a.tolist())
        grpc_reply = stub_call(srv, "GetSubmapCloud", lcd_pb2.GetSubmapCloudRequest(id="view-room", max_points=10))
        assert grpc_reply.total == total and list(grpc_reply.points.shape) == [10, 6]

    def test_subsample_is_uniform_and_seeded(self):
        x = np.arange(100_000, dtype=np.float32)[:, None]
        a, b = subsample(x, 1000, seed=0), subsample(x, 1000, seed=0)
        np.testing.assert_array_equal(a, b)
        assert len(np.unique(a)) == 1000 and np.all(np.diff(a[:, 0]) > 0)  # distinct rows, stored order
        counts = np.histogram(a[:, 0], bins=10, range=(0, 100_000))[0]
        assert counts.min() > 60  # about 100 a decile
        assert subsample(x[:5], 1000) is not None and len(subsample(x[:5], 1000)) == 5

    def test_a_submap_without_a_cloud_shows_its_descriptor_points(self, tmp_path):
        rng = np.random.default_rng(0)
        s = FolderStore(tmp_path, D, MODEL, clusters=8, seed=0)
        keypoints = rng.random((60, 3)).astype(np.float32)
        s.add("old", unit(rng, 60), keypoints, {}, num_points=600)
        shown = s.view_cloud("old")
        np.testing.assert_array_equal(shown[:, :3], keypoints)
        assert shown.dtype == np.float32 and (shown[:, 3:] == 0.5).all()

    @pytest.mark.parametrize("bad", ["0", "-3", str(CAP + 1), "abc", "1.5"])
    def test_exception_bad_max_points(self, srv, stored, sdks, bad):
        r = rest(srv, "/submaps/view-room/cloud", max_points=bad)
        assert r.status_code == 400 and r.json()["error"]["code"] == "INVALID_ARGUMENT" and "max_points" in r.json()["error"]["message"], r.text
        if bad.lstrip("-").isdigit():
            for sdk in sdks.values():
                with pytest.raises(LCDError) as info:
                    sdk.submap_cloud("view-room", max_points=int(bad))
                assert info.value.status == 400 and info.value.code == "INVALID_ARGUMENT" and "max_points" in info.value.message

    def test_exception_unknown_id(self, srv, sdks):
        assert rest(srv, "/submaps/never-stored/cloud").status_code == 404
        assert rest(srv, "/submaps/never-stored/keyframes").status_code == 404
        for sdk in sdks.values():
            for read in (sdk.submap_cloud, sdk.submap_keyframes):
                with pytest.raises(LCDError) as info:
                    read("never-stored")
                assert info.value.status == 404 and info.value.code == "NOT_FOUND" and "never-stored" in info.value.message
        with pytest.raises(grpc.RpcError) as info:
            stub_call(srv, "GetSubmapKeyframes", lcd_pb2.GetSubmapKeyframesRequest(id="never-stored"))
        assert info.value.code() == grpc.StatusCode.NOT_FOUND

    def test_bad_id_is_invalid(self, srv):
        with pytest.raises(grpc.RpcError) as info:
            stub_call(srv, "GetSubmapCloud", lcd_pb2.GetSubmapCloudRequest(id="../etc"))
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT


class TestSubmapKeyframes:
    def test_one_view_per_keyframe(self, srv, stored, scene, sdks):
        assert stored["room"]["views"] == {"count": len(scene)} and "views" not in stored["bare"]
        for sdk in sdks.values():
            views = sdk.submap_keyframes("view-room")
            assert len(views) == len(scene)
            for i, v in enumerate(views):
                np.testing.assert_allclose(v["pose"], scene.poses[i], atol=1e-6)
                image = cv2.imdecode(np.frombuffer(v["thumbnail"], np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
                k = v["intrinsics"]
                assert image.shape == (k["height"], k["width"], 3) and max(image.shape[:2]) == 160 >= scene.intrinsics.width
                assert k["fx"] == pytest.approx(scene.intrinsics.fx) and k["cx"] == pytest.approx(scene.intrinsics.cx)
                err = [np.abs(cv2.blur(image, (5, 5)).astype(int) - cv2.blur(c, (5, 5)).astype(int)).mean() for c in scene.colors]
                assert np.argmin(err) == i and err[i] < 10, err  # the keyframe's own image (JPEG, a noisy texture)
        a, b = (sdks[t].submap_keyframes("view-room") for t in ("http", "grpc"))
        assert [x["thumbnail"] for x in a] == [x["thumbnail"] for x in b] and [x["intrinsics"] for x in a] == [x["intrinsics"] for x in b]

    def test_rest_body(self, srv, stored):
        body = rest(srv, "/submaps/view-room/keyframes").json()
        assert body["id"] == "view-room" and len(body["keyframes"]) == 4
        kf = body["keyframes"][0]
        assert set(kf) == {"pose", "intrinsics", "thumbnail"} and np.asarray(kf["pose"]).shape == (4, 4)
        import base64

        assert base64.b64decode(kf["thumbnail"])[:3] == b"\xff\xd8\xff"  # a JPEG

    def test_a_cloud_submap_has_none(self, stored, sdks):
        for sdk in sdks.values():
            assert sdk.submap_keyframes("view-bare") == []
            assert len(sdk.submap_cloud("view-bare", max_points=100)) == 100

    def test_thumbnails_are_scaled_with_their_intrinsics(self):
        """A 640x480 keyframe: a 160x120 thumbnail, the focal lengths / 4 and the principal point on the same pixel centre."""
        from lcd.geometry import Intrinsics

        rng = np.random.default_rng(0)
        kf = Keyframe(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8), np.ones((480, 640), np.float32), np.eye(4), Intrinsics(500, 510, 319.5, 239.5, 640, 480))
        (v,) = keyframe_views([kf])
        assert v["intrinsics"] == {"fx": 125.0, "fy": 127.5, "cx": 79.5, "cy": 59.5, "width": 160, "height": 120}
        assert cv2.imdecode(np.frombuffer(v["thumbnail"], np.uint8), cv2.IMREAD_COLOR).shape == (120, 160, 3)


class TestKeys:
    def test_read_key_reads_no_key_does_not(self, srv, stored):
        assert rest(srv, "/submaps/view-room/cloud", key=None).status_code == 401
        assert rest(srv, "/submaps/view-room/keyframes", key=None).status_code == 401
        assert rest(srv, "/submaps/view-room/keyframes", key="reader").status_code == 200
        with grpc.insecure_channel(f"127.0.0.1:{srv.grpc_port}") as ch:
            with pytest.raises(grpc.RpcError) as info:
                lcd_pb2_grpc.LCDStub(ch).GetSubmapCloud(lcd_pb2.GetSubmapCloudRequest(id="view-room"), timeout=30)
        assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert len(stub_call(srv, "GetSubmapKeyframes", lcd_pb2.GetSubmapKeyframesRequest(id="view-room")).keyframes) == 4


# --------------------------------------------------------------------------- the stores
def unit(rng, n: int, d: int = D) -> np.ndarray:
    x = rng.standard_normal((n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def some_views(n: int = 3) -> list[dict]:
    from lcd.geometry import Intrinsics

    rng = np.random.default_rng(4)
    poses = [np.eye(4) for _ in range(n)]
    for i, pose in enumerate(poses):
        pose[:3, 3] = [i, 0, 0]
    return keyframe_views([Keyframe(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), np.ones((48, 64), np.float32), pose,
                                    Intrinsics(50, 50, 31.5, 23.5, 64, 48)) for pose in poses])  # fmt: skip


def same_views(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x["pose"], y["pose"])
        assert x["intrinsics"] == y["intrinsics"] and x["thumbnail"] == y["thumbnail"]


class TestStores:
    def test_folder_store_keeps_views_across_a_reopen(self, tmp_path):
        rng = np.random.default_rng(1)
        views = some_views()
        s = FolderStore(tmp_path, D, MODEL, clusters=8, seed=0)
        record = s.add("kf", unit(rng, 60), np.zeros((60, 3), np.float32), {}, num_points=60, views=views)
        s.add("old", unit(rng, 60), np.zeros((60, 3), np.float32), {}, num_points=60)  # stored without views (an older release)
        assert record["views"] == {"count": 3} and "views" not in s.get("old")
        again = FolderStore(tmp_path, D, MODEL, clusters=8, seed=0)
        same_views(again.views("kf"), views)
        assert again.views("old") == []
        again.add("kf", unit(rng, 60), np.zeros((60, 3), np.float32), {}, num_points=60)  # replaced without: they go
        assert again.views("kf") == []

    def test_postgres_store_keeps_views_in_the_row(self, pg_url):
        from lcd.server.submaps.postgres import PostgresStore

        rng = np.random.default_rng(2)
        views = some_views(2)
        a = PostgresStore(pg_url, D, MODEL, clusters=8, seed=0)
        try:
            assert a.add("kf", unit(rng, 60), np.zeros((60, 3), np.float32), {}, num_points=60, views=views)["views"] == {"count": 2}
            a.add("bare", unit(rng, 60), np.zeros((60, 3), np.float32), {}, num_points=60)
        finally:
            a.close()
        b = PostgresStore(pg_url, D, MODEL, clusters=8, seed=0)  # another replica: the table holds them
        try:
            same_views(b.views("kf"), views)
            assert b.views("bare") == []
        finally:
            b.close()

    def test_postgres_table_of_an_older_release_gets_the_column(self, pg_url):
        """A table made before views were kept (no views column) is altered at start-up; its rows have none."""
        import psycopg

        from lcd.server.submaps.postgres import PostgresStore

        rng = np.random.default_rng(3)
        a = PostgresStore(pg_url, D, MODEL, clusters=8, seed=0)
        try:
            a.add("old", unit(rng, 60), np.zeros((60, 3), np.float32), {}, num_points=60)
        finally:
            a.close()
        with psycopg.connect(pg_url, autocommit=True) as conn:
            conn.execute("ALTER TABLE lcd_submaps DROP COLUMN views")
        b = PostgresStore(pg_url, D, MODEL, clusters=8, seed=0)
        try:
            assert b.views("old") == []
            b.add("new", unit(rng, 60), np.zeros((60, 3), np.float32), {}, num_points=60, views=some_views(1))
            assert len(b.views("new")) == 1
        finally:
            b.close()
