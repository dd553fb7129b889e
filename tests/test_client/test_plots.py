"""Pictures of results (``lcd.client.plots``): pure figures from synthetic arrays, then ``lcd localize / track --plot``
against a real ``lcd serve`` holding a small synthetic map."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from matplotlib.image import imread  # noqa: E402

from lcd.client import LCDError, Localization  # noqa: E402
from lcd.client import plots  # noqa: E402

H, W = 120, 160
K = {"fx": 150.0, "fy": 150.0, "cx": 80.0, "cy": 60.0}


def look(centre, yaw_deg: float) -> np.ndarray:
    """A level camera-to-world pose at ``centre`` looking along yaw (world z up, OpenCV camera axes)."""
    a = np.radians(yaw_deg)
    z = np.array([np.cos(a), np.sin(a), 0.0])
    y = np.array([0.0, 0.0, -1.0])
    T = np.eye(4)
    T[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
    T[:3, 3] = centre
    return T


@pytest.fixture(scope="module")
def localization() -> Localization:
    """60 map points seen by a camera at (0, 0, 1.5) looking along +x: 40 exact matches (inliers), 20 shifted ones."""
    rng = np.random.default_rng(0)
    T = look([0.0, 0.0, 1.5], 0.0)
    xyz = np.c_[rng.uniform(2, 3, 60), rng.uniform(-0.8, 0.8, 60), rng.uniform(0.9, 2.1, 60)]
    cam = (xyz - T[:3, 3]) @ T[:3, :3]
    uv = np.c_[K["fx"] * cam[:, 0] / cam[:, 2] + K["cx"], K["fy"] * cam[:, 1] / cam[:, 2] + K["cy"]]
    inliers = np.arange(60) < 40
    uv[~inliers] += 9.0
    return Localization(True, "ok", T, 40, 60, 80, 500, uv.astype(np.float32), xyz.astype(np.float32), inliers, submap_id="room-000", method="features")


def pixels(fig, path):
    """Save ``fig``, read the PNG back as (H, W, 3) uint8."""
    plots.save_png(fig, path)
    return (imread(path)[..., :3] * 255).round().astype(np.uint8)


def at(fig, ax, xy: np.ndarray) -> np.ndarray:
    """PNG (row, column) of data points xy (N, 2) on ``ax``."""
    d = ax.transData.transform(xy)
    return np.c_[fig.bbox.height - d[:, 1], d[:, 0]].round().astype(int)


def green(rgb: np.ndarray) -> np.ndarray:
    rgb = rgb.astype(int)
    return (rgb[..., 1] > 140) & (rgb[..., 1] > rgb[..., 0] + 60) & (rgb[..., 1] > rgb[..., 2] + 60)


class TestViewBasis:
    def test_level_cameras_see_the_floor_plane(self):
        """World z up (lcd.synthetic): the view is the x-y plane, right-handed about +z."""
        B = plots.view_basis([look([0, 0, 1.5], 0), look([1, 0, 1.5], 70)])
        np.testing.assert_allclose(B, [[1, 0, 0], [0, 1, 0]], atol=1e-9)

    def test_y_down_world(self):
        """World -y up (3DMatch / 7-Scenes): the x-z plane, seen from above (e1 x e2 = up), not mirrored."""
        R = np.diag([1.0, 1.0, 1.0])  # camera axes = world axes: camera y (down) is world +y
        T = np.eye(4)
        T[:3, :3] = R
        B = plots.view_basis(T)
        np.testing.assert_allclose(np.cross(B[0], B[1]), [0, -1, 0], atol=1e-9)
        np.testing.assert_allclose(np.abs(B) @ [0, 1, 0], 0, atol=1e-9)

    def test_pitch_is_removed_when_the_heading_turns(self):
        tilt = np.eye(4)
        c, s = np.cos(np.radians(20)), np.sin(np.radians(20))
        tilt[:3, :3] = [[1, 0, 0], [0, c, -s], [0, s, c]]  # pitched down 20 degrees, about the camera x axis
        B = plots.view_basis([look([0, 0, 1], yaw) @ tilt for yaw in (0, 60, 120)])
        np.testing.assert_allclose(np.cross(B[0], B[1]), [0, 0, 1], atol=1e-9)

    def test_without_poses_the_largest_extent(self):
        pts = np.c_[np.linspace(0, 5, 10), np.zeros(10), np.linspace(0, 2, 10)]
        np.testing.assert_array_equal(plots.view_basis(None, pts), [[1, 0, 0], [0, 0, 1]])
        np.testing.assert_array_equal(plots.view_basis(), [[1, 0, 0], [0, 1, 0]])


class TestLocalizationFigure:
    def test_smoke(self, localization, tmp_path):
        fig = plots.localization_figure(np.full((H, W, 3), 128, np.uint8), localization.uv, localization.xyz, localization.inliers, localization.pose,
                                        intrinsics=K, size=(1000, 420), dpi=100)  # fmt: skip
        rgb = pixels(fig, tmp_path / "loc.png")
        assert rgb.shape == (420, 1000, 3)
        assert len(np.unique(rgb.reshape(-1, 3), axis=0)) > 50  # not a blank canvas

    def test_inliers_are_drawn_green_on_the_photo(self, localization, tmp_path):
        """Each inlier's ring sits where its pixel is: green pixels within a few of every inlier, on a grey photo."""
        fig = plots.localization_figure(np.full((H, W, 3), 128, np.uint8), localization.uv, localization.xyz, localization.inliers, localization.pose,
                                        size=(1000, 420))  # fmt: skip
        rgb = pixels(fig, tmp_path / "loc.png")
        g = green(rgb)
        rows = at(fig, fig.axes[0], localization.uv[localization.inliers])
        near = [g[max(r - 6, 0):r + 7, max(c - 6, 0):c + 7].any() for r, c in rows]
        assert np.mean(near) > 0.9, np.mean(near)
        left = fig.axes[0].get_window_extent()
        assert g[:, : int(left.x1)].sum() > 100  # the photo's panel holds the rings

    def test_estimate_and_truth_on_the_top_view(self, localization, tmp_path):
        """The estimated camera is drawn blue at its centre; the truth's error is in the title; a failed one has no camera."""
        gt = localization.pose.copy()
        gt[:3, 3] += [0.1, 0.0, 0.0]
        cloud = np.c_[np.random.default_rng(1).uniform([-1, -1, 0], [3, 1, 2.5], (4000, 3)), np.full((4000, 3), 0.7)]
        fig = plots.localization_figure(np.zeros((H, W, 3), np.uint8), localization.uv, localization.xyz, localization.inliers, localization.pose,
                                        gt_pose=gt, intrinsics=K, cloud=cloud, cameras=[[0, 0, 1.5, 1, 0, 0]], bounds=[[[-1, -1, 0], [3, 1, 2.5]]])  # fmt: skip
        assert "0.100 m" in fig.axes[1].get_title()
        rgb = pixels(fig, tmp_path / "top.png").astype(int)
        r, c = at(fig, fig.axes[1], localization.pose[:3, 3][None, :2])[0]
        patch = rgb[r - 4:r + 5, c - 4:c + 5]
        assert ((patch[..., 2] > patch[..., 0] + 40)).any()  # blue: the estimate's marker
        failed = plots.localization_figure(np.zeros((H, W, 3), np.uint8), localization.uv, localization.xyz, np.zeros(60, bool), None)
        assert failed.axes[1].get_title() == "no pose"
        assert pixels(failed, tmp_path / "failed.png").shape == (600, 1400, 3)

    def test_exception(self, localization):
        with pytest.raises(ValueError, match=r"uv must have shape \(N, 2\)"):
            plots.localization_figure(np.zeros((H, W, 3), np.uint8), localization.uv[:, :1], localization.xyz, localization.inliers)
        with pytest.raises(ValueError, match="one row per match"):
            plots.localization_figure(np.zeros((H, W, 3), np.uint8), localization.uv, localization.xyz, localization.inliers[:5])
        with pytest.raises(ValueError, match="image must have shape"):
            plots.localization_figure(np.zeros((H, W, 2)), localization.uv, localization.xyz, localization.inliers)


def trajectory(n: int = 20):
    gt = np.stack([look([0.1 * i, np.sin(i / 4), 1.4], 90) for i in range(n)])
    poses, states = [], []
    for i in range(n):
        if i in (8, 9):
            poses.append(None)
            states.append("lost")
        else:
            T = gt[i].copy()
            T[:3, 3] += 0.01 * (i % 3)
            poses.append(T)
            states.append("relocalized" if i in (0, 10) else "tracking")
    return poses, states, gt


class TestTrajectoryFigure:
    def test_with_ground_truth(self, tmp_path):
        poses, states, gt = trajectory()
        fig = plots.trajectory_figure(poses, states, list(range(100, 120)), gt_poses=gt, size=(1200, 500))
        assert len(fig.axes) == 2 and fig.axes[1].get_xlabel() == "frame"
        rgb = pixels(fig, tmp_path / "track.png")
        assert rgb.shape == (500, 1200, 3)
        g = green(rgb)
        assert g[:, : int(fig.axes[0].get_window_extent().x1)].sum() > 50  # tracking points on the top view
        assert g[:, int(fig.axes[1].get_window_extent().x0):].sum() > 50  # and their errors on the error panel
        assert "median 0.0" in fig.axes[1].get_title()
        err = fig.axes[1].collections[1].get_offsets()  # the tracking frames' errors
        assert np.all(np.asarray(err)[:, 1] < 0.04)

    def test_without_ground_truth_one_panel(self, tmp_path):
        poses, states, _ = trajectory()
        fig = plots.trajectory_figure(poses, states)
        assert len(fig.axes) == 1 and pixels(fig, tmp_path / "t.png").shape == (600, 1400, 3)
        assert fig.axes[0].get_title() == "20 frames, 18 with a pose"

    def test_exception(self):
        poses, states, gt = trajectory()
        with pytest.raises(ValueError, match="one entry per frame"):
            plots.trajectory_figure(poses, states[:3])
        with pytest.raises(ValueError, match=r"gt_poses must have shape \(20, 4, 4\)"):
            plots.trajectory_figure(poses, states, gt_poses=gt[:5])


class FakeClient:
    records = [{"id": "a", "bounds": [[0, 0, 0], [1, 1, 1]], "cameras": [[0.5, 0.5, 0.5, 1, 0, 0]]}, {"id": "b", "bounds": [[1, 0, 0], [2, 1, 1]]}]

    def list_submaps(self):
        return self.records


class CloudClient(FakeClient):
    def submap_cloud(self, id, max_points=None):
        if id == "b":
            raise LCDError(404, "NOT_FOUND", "no such route")
        return np.ones((min(max_points, 50), 6), np.float32)


class TestMapLayers:
    def test_records_only(self):
        m = plots.map_layers(FakeClient(), ["a"])
        assert m["cloud"] is None and m["cameras"].shape == (1, 6) and m["bounds"] == [[[0, 0, 0], [1, 1, 1]]]
        assert len(plots.map_layers(FakeClient())["bounds"]) == 2

    def test_clouds_where_the_sdk_has_them(self, capsys):
        m = plots.map_layers(CloudClient(), max_points=40)
        assert m["cloud"].shape == (20, 6) and len(m["bounds"]) == 2  # 40 points shared by two submaps; b's refused
        assert "no cloud for b" in capsys.readouterr().err


def test_require_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(ImportError, match=r"pip install 'lcd-service\[viewer\]'"):
        plots.require()


# --------------------------------------------------------------------------- the CLI against a real server
@pytest.fixture(scope="module")
def mapped(bundle_dir, tmp_path_factory):
    """A 12-frame synthetic room (160x120) mapped without frames 5 and 6 on a real server, one submap: (scan, server)."""
    from lcd.client import LCDClient
    from lcd.scans import open_scan
    from lcd.synthetic import make_scene, write_scene
    from lcdtest.servers import ServerProcess

    root = tmp_path_factory.mktemp("plots")
    path = write_scene(make_scene(seed=3, width=160, height=120, num_frames=12), root / "room", "3dmatch")
    srv = ServerProcess(bundle_dir, root / "data", root / "serve.log").wait_ready()
    with LCDClient(srv.url, timeout=120.0) as c:
        c.build_map(path, "room", exclude="5:7", submap_frames=12, overlap=2, keyframe_stride=2)
    yield open_scan(path), srv
    assert srv.stop() == 0, srv.log()


def cli(capsys, *argv) -> dict:
    from lcd.cli import main

    main([str(a) for a in argv])
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


class TestCli:
    @pytest.mark.parametrize("transport", ["http", "grpc"])
    def test_localize_plot(self, capsys, mapped, tmp_path, transport):
        scan, srv = mapped
        url = srv.url if transport == "http" else f"grpc://127.0.0.1:{srv.grpc_port}"
        np.savetxt(tmp_path / "gt.txt", scan.poses[6])
        K = json.dumps({"fx": scan.intrinsics.fx, "fy": scan.intrinsics.fy, "cx": scan.intrinsics.cx, "cy": scan.intrinsics.cy})
        out = cli(capsys, "localize", scan.color_paths[6], "--intrinsics", K, "--server", url, "--plot", tmp_path / "where.png",
                  "--gt-pose", tmp_path / "gt.txt")  # fmt: skip
        assert out["success"] and out["plot"] == str(tmp_path / "where.png") and out["translation_error_m"] < 0.05
        rgb = (imread(tmp_path / "where.png")[..., :3] * 255).astype(np.uint8)
        assert rgb.shape == (600, 1400, 3) and green(rgb).sum() > 50

    def test_track_plot(self, capsys, mapped, tmp_path):
        scan, srv = mapped
        out = cli(capsys, "track", "--scan", scan.root, "--frames", "5:7", "--server", srv.url, "--plot", tmp_path / "track.png", "--quiet")
        assert out["frames"] == 2 and out["with_pose"] >= 1 and out["plot"] == str(tmp_path / "track.png")
        assert imread(tmp_path / "track.png").shape[:2] == (600, 1400)

    def test_bad_gt_pose(self, capsys, mapped, tmp_path):
        scan, srv = mapped
        with pytest.raises(SystemExit, match="4x4 camera-to-world pose"):
            cli(capsys, "localize", scan.color_paths[6], "--intrinsics", "[1, 1, 1, 1]", "--server", srv.url, "--gt-pose", "[1, 2, 3]")
