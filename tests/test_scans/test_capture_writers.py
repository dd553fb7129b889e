"""The capture writers of lcdtest.captures, checked against each format's description without lcd.scans.

Each test reads what a writer made with the format's own tools (struct, zipfile, the ``lzfse`` binding that
the writer does not use, cv2.VideoCapture, json) and compares it with the scene.
"""

from __future__ import annotations

import json
import struct
import zipfile
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from lcd.geometry import Intrinsics, quaternion_to_matrix, rigid_inverse
from lcdtest import captures
from lcdtest.captures import (
    CAPTURE_WRITERS,
    GL_FROM_CV,
    arkitscenes_timestamps,
    confidence_map,
    depth_mm,
    expected_intrinsics,
    nearest_resize,
    write_arkitscenes,
    write_nerfstudio,
    write_record3d,
    write_record3d_exr,
    write_scannet_sens,
    write_stray,
)

W, H, F = 160, 120, 6


@pytest.fixture(scope="module")
def scene():
    from lcd.synthetic import make_scene

    return make_scene(seed=0, width=W, height=H, num_frames=F)


def _pose(q_xyzw, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(np.asarray(q_xyzw, np.float64))
    T[:3, 3] = t
    return T


def _rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _blur_diff(a: np.ndarray, b: np.ndarray) -> float:
    # the scene's texture has per-pixel noise that JPEG and video coding smear: compare what survives a blur
    blur = lambda x: cv2.GaussianBlur(x.astype(np.float32), (0, 0), 2.0)  # noqa: E731
    return float(np.abs(blur(a) - blur(b)).mean())


def _close_colors(a: np.ndarray, b: np.ndarray, tol: float = 6.0) -> bool:
    return a.shape == b.shape and _blur_diff(a, b) < tol


class TestConventions:
    def test_expected_intrinsics_same_size(self, scene):
        assert expected_intrinsics(scene, (W, H)) == scene.intrinsics

    def test_expected_intrinsics_half_pixel(self, scene):
        k = expected_intrinsics(scene, (2 * W, 3 * H))
        i = scene.intrinsics
        assert (k.width, k.height) == (2 * W, 3 * H)
        assert k.fx == pytest.approx(2 * i.fx) and k.fy == pytest.approx(3 * i.fy)
        assert k.cx == pytest.approx((i.cx + 0.5) * 2 - 0.5) and k.cy == pytest.approx((i.cy + 0.5) * 3 - 0.5)
        # the scene's centred principal point stays centred
        assert k.cx == pytest.approx((2 * W - 1) / 2) and k.cy == pytest.approx((3 * H - 1) / 2)

    def test_projection_maps_by_the_convention(self, scene):
        # a point seen at u in the scene's image is seen at (u + 0.5) * s - 0.5 in the resized one
        k = expected_intrinsics(scene, (256, 192))
        p = np.array([0.3, -0.2, 2.0])
        i = scene.intrinsics
        u, v = i.fx * p[0] / p[2] + i.cx, i.fy * p[1] / p[2] + i.cy
        u2, v2 = k.fx * p[0] / p[2] + k.cx, k.fy * p[1] / p[2] + k.cy
        assert u2 == pytest.approx((u + 0.5) * 256 / W - 0.5) and v2 == pytest.approx((v + 0.5) * 192 / H - 0.5)

    def test_nearest_resize(self):
        img = np.arange(12, dtype=np.uint16).reshape(3, 4)
        up = nearest_resize(img, (8, 6))
        assert up.shape == (6, 8) and up.dtype == np.uint16
        assert (up == np.kron(img, np.ones((2, 2), np.uint16))).all()
        down = nearest_resize(up, (4, 3))
        assert (down == img).all()
        # shrinking by 2 takes the pixel holding the target centre: source 2u + 1 (centre at 2u + 0.5)
        assert (nearest_resize(np.arange(8)[None], (4, 1)) == [[1, 3, 5, 7]]).all()

    def test_confidence_map(self):
        c = confidence_map((256, 192), 0)
        assert c.shape == (192, 256) and c.dtype == np.uint8
        assert set(np.unique(c)) == {0, 1, 2}
        assert (c == 2).mean() > 0.7 and 0 < (c == 0).sum() < 20
        assert (c[0] == 1).all() and (c[:, -1] == 1).all()
        assert not (confidence_map((256, 192), 1) == c).all()


class TestStray:
    def test_layout(self, scene, tmp_path):
        root = write_stray(scene, tmp_path / "s")
        assert root == tmp_path / "s"
        for i in range(F):
            assert (root / "depth" / f"{i:06d}.png").is_file()
            assert (root / "confidence" / f"{i:06d}.png").is_file()
        assert {p.name for p in root.iterdir()} == {"rgb.mp4", "depth", "confidence", "camera_matrix.csv", "odometry.csv"}

    def test_video(self, scene, tmp_path):
        root = write_stray(scene, tmp_path / "s")
        cap = cv2.VideoCapture(str(root / "rgb.mp4"))
        assert cap.isOpened()
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == F
        assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(30, abs=0.01)
        frames = []
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        cap.release()
        assert len(frames) == F
        for i, rgb in enumerate(frames):
            diffs = [_blur_diff(rgb, c) for c in scene.colors]
            assert int(np.argmin(diffs)) == i and diffs[i] < 6.0, (i, diffs)  # in order, none dropped or repeated

    def test_depth_png(self, scene, tmp_path):
        root = write_stray(scene, tmp_path / "s")
        d = cv2.imread(str(root / "depth" / "000003.png"), cv2.IMREAD_UNCHANGED)
        assert d.dtype == np.uint16 and d.shape == (192, 256)
        assert (d == depth_mm(nearest_resize(scene.depths[3], (256, 192)))).all()
        assert np.abs(d / 1000.0 - nearest_resize(scene.depths[3], (256, 192))).max() <= 0.0005 + 1e-6

    def test_depth_npy(self, scene, tmp_path):
        root = write_stray(scene, tmp_path / "s", depth_size=(64, 48), depth_format="npy")
        assert not list((root / "depth").glob("*.png"))
        d = np.load(root / "depth" / "000000.npy")
        assert d.dtype == np.uint16 and d.shape == (48, 64)
        assert (d == depth_mm(nearest_resize(scene.depths[0], (64, 48)))).all()
        assert cv2.imread(str(root / "confidence" / "000000.png"), cv2.IMREAD_UNCHANGED).shape == (48, 64)

    def test_confidence(self, scene, tmp_path):
        root = write_stray(scene, tmp_path / "s")
        c = cv2.imread(str(root / "confidence" / "000002.png"), cv2.IMREAD_UNCHANGED)
        assert c.dtype == np.uint8 and c.shape == (192, 256)
        assert (c == confidence_map((256, 192), 2)).all()

    def test_camera_matrix(self, scene, tmp_path):
        root = write_stray(scene, tmp_path / "s")
        text = (root / "camera_matrix.csv").read_text()
        assert len(text.strip().splitlines()) == 3 and " " not in text.strip().replace("\n", "")
        assert np.allclose(np.loadtxt(root / "camera_matrix.csv", delimiter=","), scene.intrinsics.K)

    def test_odometry(self, scene, tmp_path):
        root = write_stray(scene, tmp_path / "s", fps=15)
        lines = (root / "odometry.csv").read_text().splitlines()
        assert lines[0] == "timestamp, frame, x, y, z, qx, qy, qz, qw"
        assert len(lines) == F + 1
        rows = [line.split(", ") for line in lines[1:]]
        assert all(len(r) == 9 for r in rows)
        assert [r[1] for r in rows] == [str(i) for i in range(F)]
        ts = np.array([float(r[0]) for r in rows])
        assert ts[0] > 0 and np.allclose(np.diff(ts), 1 / 15)
        for i, r in enumerate(rows):
            x = [float(v) for v in r[2:]]
            assert np.allclose(_pose(x[3:], x[:3]), scene.poses[i], atol=1e-9)

    def test_zero_padded_frame(self, scene, tmp_path):
        root = write_stray(scene, tmp_path / "s", zero_pad_frame=True)
        rows = (root / "odometry.csv").read_text().splitlines()[1:]
        assert [r.split(", ")[1] for r in rows] == [f"{i:06d}" for i in range(F)]

    def test_bad_depth_format(self, scene, tmp_path):
        with pytest.raises(ValueError, match="depth_format"):
            write_stray(scene, tmp_path / "s", depth_format="exr")


class TestRecord3D:
    def test_members(self, scene, tmp_path):
        path = write_record3d(scene, tmp_path / "a" / "capture.r3d")
        assert path == tmp_path / "a" / "capture.r3d" and zipfile.is_zipfile(path)
        names = set(zipfile.ZipFile(path).namelist())
        expected = {"metadata"} | {f"rgbd/{i}.{ext}" for i in range(F) for ext in ("jpg", "depth", "conf")}
        assert names == expected

    def test_metadata(self, scene, tmp_path):
        path = write_record3d(scene, tmp_path / "capture.r3d")
        meta = json.loads(zipfile.ZipFile(path).read("metadata"))
        assert (meta["w"], meta["h"], meta["dw"], meta["dh"]) == (W, H, W // 2, H // 2)
        assert meta["fps"] == captures.RECORD3D_FPS
        K = np.array(meta["K"]).reshape(3, 3).T  # column-major
        assert np.allclose(K, scene.intrinsics.K)
        assert meta["K"][2] == 0.0 and meta["K"][6] == pytest.approx(scene.intrinsics.cx)
        assert len(meta["poses"]) == F
        for i, p in enumerate(meta["poses"]):
            assert len(p) == 7
            T_gl = _pose(p[:4], p[4:])
            assert np.allclose(T_gl, scene.poses[i] @ np.diag([1.0, -1.0, -1.0, 1.0]), atol=1e-9)
            # OpenGL camera: it looks down its -z axis, its y axis is up (against the OpenCV y)
            assert np.allclose(-T_gl[:3, 2], scene.poses[i][:3, 2]) and np.allclose(T_gl[:3, 1], -scene.poses[i][:3, 1])

    def test_depth_and_confidence_with_the_other_binding(self, scene, tmp_path):
        lzfse = pytest.importorskip("lzfse")
        path = write_record3d(scene, tmp_path / "capture.r3d", depth_size=(256, 192))
        z = zipfile.ZipFile(path)
        for i in (0, F - 1):
            raw = lzfse.decompress(z.read(f"rgbd/{i}.depth"))
            assert len(raw) == 256 * 192 * 4
            depth = np.frombuffer(raw, "<f4").reshape(192, 256)
            assert (depth == nearest_resize(scene.depths[i], (256, 192))).all()
            conf = np.frombuffer(lzfse.decompress(z.read(f"rgbd/{i}.conf")), np.uint8).reshape(192, 256)
            assert (conf == confidence_map((256, 192), i)).all()

    def test_color(self, scene, tmp_path):
        path = write_record3d(scene, tmp_path / "capture.r3d")
        data = np.frombuffer(zipfile.ZipFile(path).read("rgbd/2.jpg"), np.uint8)
        rgb = cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        assert _close_colors(rgb, scene.colors[2])


def _read_exr(path: Path) -> tuple[dict, np.ndarray]:
    """Parse a single-part, uncompressed, one-FLOAT-channel scanline EXR by the OpenEXR file layout."""
    data = path.read_bytes()
    magic, version = struct.unpack_from("<ii", data, 0)
    assert magic == 20000630 and version & 0xFF == 2 and version >> 8 == 0
    pos, attrs = 8, {}
    while data[pos] != 0:
        name_end = data.index(b"\0", pos)
        type_end = data.index(b"\0", name_end + 1)
        (size,) = struct.unpack_from("<i", data, type_end + 1)
        name, kind = data[pos:name_end].decode(), data[name_end + 1 : type_end].decode()
        attrs[name] = (kind, data[type_end + 5 : type_end + 5 + size])
        pos = type_end + 5 + size
    pos += 1
    x0, y0, x1, y1 = struct.unpack("<4i", attrs["dataWindow"][1])
    w, h = x1 - x0 + 1, y1 - y0 + 1
    offsets = struct.unpack_from(f"<{h}Q", data, pos)
    rows = []
    for y, off in enumerate(offsets):
        line_y, size = struct.unpack_from("<ii", data, off)
        assert line_y == y and size == 4 * w
        rows.append(np.frombuffer(data, "<f4", w, off + 8))
    return attrs, np.stack(rows)


class TestRecord3DExr:
    def test_layout(self, scene, tmp_path):
        root = write_record3d_exr(scene, tmp_path / "exr")
        assert root == tmp_path / "exr"
        for i in range(F):
            for rel in (f"rgb/{i}.jpg", f"depth/{i}.exr", f"confidence/{i}.png"):
                assert (root / rel).is_file(), rel
        meta = json.loads((root / "metadata.json").read_text())
        r3d = write_record3d(scene, tmp_path / "capture.r3d")
        assert meta == json.loads(zipfile.ZipFile(r3d).read("metadata"))
        assert not (write_record3d_exr(scene, tmp_path / "noconf", confidence=False) / "confidence").exists()

    def test_exr_by_the_file_layout(self, scene, tmp_path):
        root = write_record3d_exr(scene, tmp_path / "exr", depth_size=(64, 48))
        attrs, depth = _read_exr(root / "depth" / "1.exr")
        assert attrs["compression"] == ("compression", b"\0")
        kind, chlist = attrs["channels"]
        assert kind == "chlist" and chlist == b"Y\0" + struct.pack("<iB3xii", 2, 0, 1, 1) + b"\0"
        assert depth.shape == (48, 64)
        assert (depth == nearest_resize(scene.depths[1], (64, 48))).all()
        conf = cv2.imread(str(root / "confidence" / "1.png"), cv2.IMREAD_UNCHANGED)
        assert (conf == confidence_map((64, 48), 1)).all()

    def test_exr_with_openexr(self, scene, tmp_path):
        OpenEXR = pytest.importorskip("OpenEXR")
        root = write_record3d_exr(scene, tmp_path / "exr")
        with OpenEXR.File(str(root / "depth" / "0.exr")) as f:
            depth = f.channels()["Y"].pixels
        assert depth.dtype == np.float32 and depth.shape == (H // 2, W // 2)
        assert (depth == nearest_resize(scene.depths[0], (W // 2, H // 2))).all()



class TestNerfstudio:
    def test_transforms(self, scene, tmp_path):
        path = write_nerfstudio(scene, tmp_path / "ns")
        assert path == tmp_path / "ns" / "transforms.json"
        t = json.loads(path.read_text())
        i = scene.intrinsics
        assert (t["fl_x"], t["fl_y"], t["cx"], t["cy"], t["w"], t["h"]) == (i.fx, i.fy, i.cx, i.cy, W, H)
        assert t["camera_model"] == "OPENCV" and "depth_unit_scale_factor" not in t
        assert len(t["frames"]) == F
        for k, fr in enumerate(t["frames"]):
            assert fr["file_path"] == f"images/frame_{k + 1:05d}.jpg"
            assert fr["depth_file_path"] == f"depth/frame_{k + 1:05d}.png"
            assert (path.parent / fr["file_path"]).is_file() and (path.parent / fr["depth_file_path"]).is_file()
            T = np.array(fr["transform_matrix"])
            assert T.shape == (4, 4) and np.allclose(T @ GL_FROM_CV, scene.poses[k])
            assert "fl_x" not in fr

    def test_depth_png_mm(self, scene, tmp_path):
        path = write_nerfstudio(scene, tmp_path / "ns")
        d = cv2.imread(str(path.parent / "depth" / "frame_00002.png"), cv2.IMREAD_UNCHANGED)
        assert d.dtype == np.uint16 and d.shape == (H, W)
        assert (d == depth_mm(scene.depths[1])).all()
        assert _close_colors(_rgb(path.parent / "images" / "frame_00002.jpg"), scene.colors[1])

    def test_scale_factor_and_npy(self, scene, tmp_path):
        path = write_nerfstudio(scene, tmp_path / "ns", depth_format="npy", depth_unit_scale_factor=1 / 5000)
        t = json.loads(path.read_text())
        assert t["depth_unit_scale_factor"] == pytest.approx(2e-4)
        assert t["frames"][0]["depth_file_path"] == "depth/frame_00001.npy"
        d = np.load(path.parent / "depth" / "frame_00001.npy")
        assert d.dtype == np.float32 and d.shape == (H, W)
        assert np.allclose(d * t["depth_unit_scale_factor"], scene.depths[0], rtol=1e-6)

    def test_scale_factor_png(self, scene, tmp_path):
        path = write_nerfstudio(scene, tmp_path / "ns", depth_unit_scale_factor=1e-4)
        d = cv2.imread(str(path.parent / "depth" / "frame_00001.png"), cv2.IMREAD_UNCHANGED)
        assert np.abs(d * 1e-4 - scene.depths[0]).max() <= 0.5e-4 + 1e-7

    def test_per_frame_intrinsics(self, scene, tmp_path):
        t = json.loads(write_nerfstudio(scene, tmp_path / "ns", per_frame_intrinsics=True).read_text())
        assert "fl_x" not in t and t["camera_model"] == "OPENCV"
        for fr in t["frames"]:
            assert (fr["fl_x"], fr["fl_y"], fr["cx"], fr["cy"], fr["w"], fr["h"]) == (
                scene.intrinsics.fx,
                scene.intrinsics.fy,
                scene.intrinsics.cx,
                scene.intrinsics.cy,
                W,
                H,
            )


def _read_sens(path: Path) -> tuple[dict, list[dict], int]:
    """Parse a .sens file the way ScanNet's SensorData.py does; returns header, frames and the end offset."""
    data = path.read_bytes()
    pos = 0

    def take(fmt):
        nonlocal pos
        out = struct.unpack_from("<" + fmt, data, pos)
        pos += struct.calcsize("<" + fmt)
        return out

    (version,) = take("I")
    (n,) = take("Q")
    name = data[pos : pos + n]
    pos += n
    mats = [np.array(take("16f")).reshape(4, 4) for _ in range(4)]
    color_type, depth_type = take("ii")
    cw, ch, dw, dh = take("4I")
    (shift,) = take("f")
    (count,) = take("Q")
    header = dict(version=version, name=name, mats=mats, types=(color_type, depth_type), color=(cw, ch), depth=(dw, dh), shift=shift, count=count)
    frames = []
    for _ in range(count):
        pose = np.array(take("16f")).reshape(4, 4)
        tc, td, nc, nd = take("4Q")
        color, depth = data[pos : pos + nc], data[pos + nc : pos + nc + nd]
        pos += nc + nd
        frames.append(dict(pose=pose, ts=(tc, td), color=color, depth=depth))
    (imu,) = take("Q")
    assert imu == 0
    return header, frames, pos


class TestScanNet:
    def test_header(self, scene, tmp_path):
        path = write_scannet_sens(scene, tmp_path / "scene0000_00.sens")
        header, frames, end = _read_sens(path)
        assert end == path.stat().st_size
        assert header["version"] == 4 and header["name"] == captures.SCANNET_SENSOR
        assert header["types"] == (2, 1)
        assert header["color"] == (1296, 968) and header["depth"] == (640, 480)
        assert header["shift"] == 1000.0 and header["count"] == F == len(frames)
        ic, ec, idp, ed = header["mats"]
        assert np.allclose(ic[:3, :3], expected_intrinsics(scene, (1296, 968)).K, rtol=1e-6)
        assert np.allclose(idp[:3, :3], expected_intrinsics(scene, (640, 480)).K, rtol=1e-6)
        assert (ic[3] == [0, 0, 0, 1]).all() and (ic[:3, 3] == 0).all()
        assert (ec == np.eye(4)).all() and (ed == np.eye(4)).all()

    def test_frames(self, scene, tmp_path):
        path = write_scannet_sens(scene, tmp_path / "s.sens", color_size=(320, 240), depth_size=(200, 150), depth_shift=4000.0)
        header, frames, _ = _read_sens(path)
        assert header["shift"] == 4000.0
        assert [f["ts"][0] for f in frames] == [i * captures.SCANNET_DT_US for i in range(F)]
        for i, fr in enumerate(frames):
            assert np.allclose(fr["pose"], scene.poses[i], atol=1e-6)
            rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(fr["color"], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            assert rgb.shape == (240, 320, 3)
            assert _close_colors(cv2.resize(rgb, (W, H), interpolation=cv2.INTER_AREA), scene.colors[i])
            raw = zlib.decompress(fr["depth"])
            assert len(raw) == 200 * 150 * 2
            depth = np.frombuffer(raw, "<u2").reshape(150, 200)
            assert np.abs(depth / 4000.0 - nearest_resize(scene.depths[i], (200, 150))).max() <= 0.5 / 4000 + 1e-6

    def test_bad_poses(self, scene, tmp_path):
        path = write_scannet_sens(scene, tmp_path / "s.sens", color_size=(160, 120), depth_size=(80, 60), bad_pose_frames=(1, 4))
        _, frames, _ = _read_sens(path)
        for i, fr in enumerate(frames):
            if i in (1, 4):
                assert np.isneginf(fr["pose"]).all()
            else:
                assert np.isfinite(fr["pose"]).all()

    def test_truncate(self, scene, tmp_path):
        full = write_scannet_sens(scene, tmp_path / "full.sens", color_size=(160, 120), depth_size=(80, 60))
        cut = write_scannet_sens(scene, tmp_path / "cut.sens", color_size=(160, 120), depth_size=(80, 60), truncate_bytes=1000)
        assert cut.stat().st_size == 1000
        assert cut.read_bytes() == full.read_bytes()[:1000]
        with pytest.raises(struct.error):
            _read_sens(cut)


class TestARKitScenes:
    def test_layout(self, scene, tmp_path):
        folder = write_arkitscenes(scene, tmp_path / "ak")
        assert folder == tmp_path / "ak" / "41069025_frames"
        t_frames, _, _ = arkitscenes_timestamps(F)
        stems = [f"41069025_{t:.3f}" for t in t_frames]
        assert stems[0] == "41069025_6845.000" and stems[1] == "41069025_6845.100"
        for sub, ext in (("lowres_wide", "png"), ("lowres_depth", "png"), ("lowres_wide_intrinsics", "pincam")):
            assert sorted(p.stem for p in (folder / sub).iterdir()) == stems
            assert all(p.suffix == f".{ext}" for p in (folder / sub).iterdir())
        assert (folder / "lowres_wide.traj").is_file()

    def test_images(self, scene, tmp_path):
        folder = write_arkitscenes(scene, tmp_path / "ak")
        assert (_rgb(folder / "lowres_wide" / "41069025_6845.200.png") == scene.colors[2]).all()  # PNG: lossless
        d = cv2.imread(str(folder / "lowres_depth" / "41069025_6845.200.png"), cv2.IMREAD_UNCHANGED)
        assert d.dtype == np.uint16 and (d == depth_mm(scene.depths[2])).all()

    def test_pincam(self, scene, tmp_path):
        folder = write_arkitscenes(scene, tmp_path / "ak")
        text = (folder / "lowres_wide_intrinsics" / "41069025_6845.000.pincam").read_text()
        assert len(text.strip().splitlines()) == 1
        w, h, fx, fy, cx, cy = np.loadtxt(folder / "lowres_wide_intrinsics" / "41069025_6845.000.pincam")
        assert Intrinsics(fx, fy, cx, cy, int(w), int(h)) == scene.intrinsics

    def test_traj_nearest_pose(self, scene, tmp_path):
        folder = write_arkitscenes(scene, tmp_path / "ak")
        rows = [line.split() for line in (folder / "lowres_wide.traj").read_text().splitlines()]
        assert all(len(r) == 7 for r in rows)
        ts = np.array([float(r[0]) for r in rows])
        t_frames = np.array([float(p.stem.split("_")[1]) for p in sorted((folder / "lowres_wide").iterdir())])
        assert len(rows) > 5 * F and (np.diff(ts) > 0).all()
        assert ts[0] < t_frames[0] and ts[-1] > t_frames[-1]
        assert np.allclose(np.median(np.diff(ts)), 1 / 60, atol=1e-3)
        for i, t in enumerate(t_frames):
            gap = np.abs(ts - t)
            assert gap.min() > 0.001 - 1e-9 and gap.min() < 0.002  # never exact: matched to the nearest
            r = rows[int(gap.argmin())]
            W2C = np.eye(4)
            W2C[:3, :3] = cv2.Rodrigues(np.array([float(x) for x in r[1:4]]))[0]
            W2C[:3, 3] = [float(x) for x in r[4:7]]
            assert np.allclose(rigid_inverse(W2C), scene.poses[i], atol=1e-6)

    def test_traj_between_frames(self, scene, tmp_path):
        folder = write_arkitscenes(scene, tmp_path / "ak", fps=5, pose_rate=30, video_id="42")
        assert folder.name == "42_frames"
        rows = [line.split() for line in (folder / "lowres_wide.traj").read_text().splitlines()]
        centres = []
        for r in rows:
            W2C = np.eye(4)
            W2C[:3, :3] = cv2.Rodrigues(np.array([float(x) for x in r[1:4]]))[0]
            W2C[:3, 3] = [float(x) for x in r[4:7]]
            T = rigid_inverse(W2C)
            assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
            centres.append(T[:3, 3])
        # the camera path is continuous: no jump between consecutive poses larger than between frames
        steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
        frame_steps = np.linalg.norm(np.diff(scene.poses[:, :3, 3], axis=0), axis=1)
        assert steps.max() <= frame_steps.max() + 1e-9

    def test_pose_rate_below_fps(self):
        with pytest.raises(ValueError, match="pose_rate"):
            arkitscenes_timestamps(F, fps=30, pose_rate=10)


@pytest.mark.parametrize("name", sorted(CAPTURE_WRITERS))
def test_capture_writers_registry(scene, tmp_path, name):
    path = CAPTURE_WRITERS[name](scene, tmp_path)
    assert Path(path).exists()
    assert Path(path).is_relative_to(tmp_path)
    assert {"stray", "record3d", "nerfstudio", "scannet", "arkitscenes"} == set(CAPTURE_WRITERS)
