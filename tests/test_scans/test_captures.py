"""The phone-app and dataset readers, checked against captures written from each format's published description.

The writers (tests/lcdtest/captures.py) are independent of :mod:`lcd.scans`: a second reading of the same
documents. Each capture of one synthetic room is opened and compared with the room itself: frame count,
the frame camera, poses (within 1e-5 after the axis conventions), depth in metres and colour.
"""

from __future__ import annotations

import pickle
import zipfile

import cv2
import numpy as np
import pytest

from lcd.geometry import Intrinsics
from lcd.scans import LAYOUTS, Scan, ScanError, detect_layout, open_scan
from lcd.synthetic import make_scene
from lcdtest import captures as C

FORMATS = ("stray", "record3d", "record3d-exr", "nerfstudio", "scannet", "arkitscenes")
LAYOUT = {"record3d-exr": "record3d"}


@pytest.fixture(scope="module")
def scene():
    return make_scene(seed=2, width=320, height=240, num_frames=8)


@pytest.fixture(scope="module")
def captures(scene, tmp_path_factory):
    root = tmp_path_factory.mktemp("captures")
    out = {name: w(scene, root) for name, w in C.CAPTURE_WRITERS.items()}
    out["record3d-exr"] = C.write_record3d_exr(scene, root / "record3d-export")
    return out


def frame_camera(fmt: str, scene) -> Intrinsics:
    """The frame camera each reader must give: the colour camera, at most 640 wide."""
    return C.expected_intrinsics(scene, (640, 478)) if fmt == "scannet" else scene.intrinsics


def blurred(rgb: np.ndarray) -> np.ndarray:
    return cv2.GaussianBlur(rgb.astype(np.float32), (0, 0), 2.0)


class TestRead:
    @pytest.mark.parametrize("fmt", FORMATS)
    def test_frames_poses_camera(self, captures, scene, fmt):
        scan = open_scan(captures[fmt])
        assert isinstance(scan, Scan) and scan.layout == LAYOUT.get(fmt, fmt) == detect_layout(captures[fmt])
        assert len(scan) == len(scene) and scan.valid.all()
        cam, want = scan.intrinsics, frame_camera(fmt, scene)
        np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], [want.fx, want.fy, want.cx, want.cy], atol=1e-3)
        assert (cam.width, cam.height) == (want.width, want.height)
        assert np.abs(scan.poses - scene.poses).max() < 1e-5

    @pytest.mark.parametrize("fmt", FORMATS)
    def test_depth_in_metres_and_colour(self, captures, scene, fmt):
        scan = open_scan(captures[fmt])
        cam = scan.intrinsics
        for i in (0, 5):
            depth, color = scan.depth(i), scan.color(i)
            assert depth.dtype == np.float32 and depth.shape == (cam.height, cam.width) and color.shape == (cam.height, cam.width, 3)
            truth = C.nearest_resize(scene.depths[i], (cam.width, cam.height))
            ok = depth > 0
            assert ok.mean() > 0.9  # the confidence filter drops the low-confidence band and pixels only
            assert np.median(np.abs(depth[ok] - truth[ok])) < 0.005, fmt
            rgb = C.resize_color(scene.colors[i], (cam.width, cam.height))
            assert np.abs(blurred(color) - blurred(rgb)).mean() < 6.0, fmt  # lossy JPEG / video of a noisy texture

    @pytest.mark.parametrize("fmt", FORMATS)
    def test_streams_frames_in_order(self, captures, scene, fmt):
        scan = open_scan(captures[fmt])
        frames = list(scan.frames())
        assert [f.index for f in frames] == list(range(len(scene)))
        again = scan.frame(3)  # random access after the stream gives the same frame
        np.testing.assert_array_equal(again.color, frames[3].color)
        np.testing.assert_array_equal(again.depth, frames[3].depth)
        scan.close()

    @pytest.mark.parametrize("fmt", FORMATS)
    def test_crosses_processes(self, captures, fmt):
        """Dataset building sends scans to worker processes: open files stay behind and reopen."""
        scan = open_scan(captures[fmt])
        scan.color(1)
        twin = pickle.loads(pickle.dumps(scan))
        np.testing.assert_array_equal(twin.color(2), scan.color(2))

    def test_timestamps(self, captures, scene):
        stray, r3d = open_scan(captures["stray"]), open_scan(captures["record3d"])
        np.testing.assert_allclose(np.diff(stray.timestamps), 1 / 30, atol=1e-6)
        np.testing.assert_allclose(r3d.timestamps, np.arange(len(scene)) / C.RECORD3D_FPS)
        assert open_scan(captures["arkitscenes"]).timestamp(0) == pytest.approx(C.arkitscenes_timestamps(len(scene))[0][0], abs=1e-3)


class TestStray:
    def test_confidence_setting(self, captures, scene):
        conf = C.confidence_map((256, 192), 4)
        counts = []
        for least in (0, 1, 2):
            scan = open_scan(captures["stray"], min_confidence=least)
            dcam = scan.depth_camera
            raw = scan._read_depth(4)  # in the depth camera, before the frame camera's resampling
            assert (dcam.width, dcam.height) == (256, 192)
            assert (raw[conf < least] == 0).all() and (raw[conf >= least] > 0).all()
            counts.append(int((raw > 0).sum()))
        assert counts[0] > counts[1] > counts[2]

    def test_npy_depth_and_padded_frames(self, scene, tmp_path):
        path = C.write_stray(scene, tmp_path / "old", depth_format="npy", zero_pad_frame=True)
        scan = open_scan(path)
        assert scan.layout == "stray" and len(scan) == len(scene)
        ok = scan.depth(2) > 0
        assert np.median(np.abs(scan.depth(2)[ok] - scene.depths[2][ok])) < 0.005

    def test_phone_video_is_read_at_640(self, tmp_path):
        """A 1280x960 video (the app records 1920x1440) becomes 640x480 frames; the 256x192 depth is upsampled to it."""
        big = make_scene(seed=4, width=1280, height=960, num_frames=2)
        scan = open_scan(C.write_stray(big, tmp_path / "hd"))
        cam = scan.intrinsics
        assert (cam.width, cam.height) == (640, 480) and cam.fx == pytest.approx(big.intrinsics.fx / 2)
        assert scan.color(1).shape == (480, 640, 3) and scan.depth(1).shape == (480, 640)


class TestOthers:
    def test_scannet_lost_tracking_frames_are_invalid(self, scene, tmp_path):
        scan = open_scan(C.write_scannet_sens(scene, tmp_path / "lost.sens", bad_pose_frames=(2, 5)))
        assert scan.valid.tolist() == [i not in (2, 5) for i in range(len(scene))]
        assert scan.depth(2).max() > 0  # the frame is still there

    def test_nerfstudio_per_frame_camera_and_npy(self, scene, tmp_path):
        scan = open_scan(C.write_nerfstudio(scene, tmp_path / "ns", per_frame_intrinsics=True, depth_format="npy"))
        assert scan.intrinsics == scene.intrinsics and np.abs(scan.poses - scene.poses).max() < 1e-5
        np.testing.assert_allclose(scan.depth(3), scene.depths[3], atol=1e-3)

    def test_scan_folder_of_a_nerfstudio_capture(self, captures):
        """--scan takes transforms.json or its folder."""
        a, b = open_scan(captures["nerfstudio"]), open_scan(captures["nerfstudio"].parent)
        assert a.layout == b.layout == "nerfstudio" and len(a) == len(b)

    def test_forced_layout(self, captures):
        assert open_scan(captures["record3d"], "record3d").layout == "record3d"
        with pytest.raises(ScanError, match="missing"):
            open_scan(captures["stray"], "tum")
        with pytest.raises(ValueError, match="layout must be one of"):
            open_scan(captures["stray"], "polycam")
        assert set(LAYOUTS) >= {"stray", "record3d", "nerfstudio", "scannet", "arkitscenes"}


# ---------------------------------------------------------------- malformed captures: one clear error each


def _rezip(src, dst, drop=(), replace=None):
    with zipfile.ZipFile(src) as a, zipfile.ZipFile(dst, "w") as b:
        for name in a.namelist():
            if name not in drop:
                b.writestr(name, (replace or {}).get(name, a.read(name)))
    return dst


def _edit(path, old, new):
    path.write_text(path.read_text().replace(old, new, 1))
    return path


def bad_captures(scene, root):
    """(name, the --scan path, what the error must say, whether it is found at open or at a frame read)."""
    import json
    import shutil

    out = []

    def stray(tag):
        return C.write_stray(scene, root / tag)

    s = stray("no-odometry")
    (s / "odometry.csv").unlink()
    out.append(("stray without odometry", s, "missing odometry", "open"))
    s = stray("no-qw")
    _edit(s / "odometry.csv", ", qw", ", w")
    out.append(("stray odometry without qw", s, "header lacks qw", "open"))
    s = stray("bad-quaternion")
    lines = (s / "odometry.csv").read_text().splitlines()
    parts = lines[3].split(", ")
    parts[-1] = "3.0"
    lines[3] = ", ".join(parts)
    (s / "odometry.csv").write_text("\n".join(lines) + "\n")
    out.append(("stray pose not a rotation", s, "not a unit rotation", "open"))
    s = stray("bad-video")
    (s / "rgb.mp4").write_bytes(b"\0" * 1000)
    out.append(("stray video corrupt", s, "rgb.mp4", "open"))
    r = root / "not-a-zip.r3d"
    r.write_bytes(b"PK\3\4 not really")
    out.append(("record3d not a zip", r, "not a zip", "open"))
    good = C.write_record3d(scene, root / "good.r3d")
    out.append(("record3d without metadata", _rezip(good, root / "no-meta.r3d", drop=("metadata",)), "no 'metadata'", "open"))
    out.append(("record3d frame missing", _rezip(good, root / "no-depth.r3d", drop=("rgbd/3.depth",)), "rgbd/3.depth", "open"))
    out.append(("record3d depth not LZFSE", _rezip(good, root / "bad-lzfse.r3d", replace={"rgbd/1.depth": b"garbage"}), "rgbd/1.depth", "frame"))
    meta = json.loads(zipfile.ZipFile(good).read("metadata"))
    meta["poses"][2] = meta["poses"][2][:5]
    out.append(("record3d short pose", _rezip(good, root / "short-pose.r3d", replace={"metadata": json.dumps(meta)}), "pose 2", "open"))
    n = C.write_nerfstudio(scene, root / "ns-scaled")
    data = json.loads(n.read_text())
    data["frames"][1]["transform_matrix"] = (np.asarray(data["frames"][1]["transform_matrix"]) @ np.diag([2.0, 2, 2, 1])).tolist()
    n.write_text(json.dumps(data))
    out.append(("nerfstudio matrix not a rotation", n, "not a rotation", "open"))
    n = C.write_nerfstudio(scene, root / "ns-no-depth")
    data = json.loads(n.read_text())
    del data["frames"][0]["depth_file_path"]
    n.write_text(json.dumps(data))
    out.append(("nerfstudio frame without depth", n, "no depth_file_path", "open"))
    n = C.write_nerfstudio(scene, root / "ns-not-json")
    n.write_text('{"frames": [{"transform_matrix": ')
    out.append(("nerfstudio truncated JSON", n, "transforms.json", "open"))
    full = C.write_scannet_sens(scene, root / "full.sens")
    out.append(("scannet truncated", C.write_scannet_sens(scene, root / "cut.sens", truncate_bytes=full.stat().st_size // 2), "truncated", "open"))
    v3 = root / "v3.sens"
    v3.write_bytes(b"\3\0\0\0" + full.read_bytes()[4:])
    out.append(("scannet version 3", v3, "version 3", "open"))
    a = C.write_arkitscenes(scene, root / "ark-bad-traj")
    traj = a / "lowres_wide.traj"
    traj.write_text("\n".join(" ".join(line.split()[:6]) for line in traj.read_text().splitlines()))
    out.append(("arkitscenes traj of 6 columns", a, "expected 7 columns", "open"))
    a = C.write_arkitscenes(scene, root / "ark-no-pincam")
    shutil.rmtree(a / "lowres_wide_intrinsics")
    out.append(("arkitscenes without intrinsics", a, ".pincam", "open"))
    t = root / "notes.txt"
    t.write_text("hello")
    out.append(("a file of no format", t, "not a capture file", "layout"))
    return out


@pytest.fixture(scope="module")
def bad(scene, tmp_path_factory):
    return bad_captures(make_scene(seed=5, width=96, height=72, num_frames=5), tmp_path_factory.mktemp("bad"))


class TestBadCaptures:
    def test_each_is_one_clear_error(self, bad):
        assert len(bad) >= 10
        for name, path, says, when in bad:
            with pytest.raises(ScanError) as info:
                scan = open_scan(path)
                assert when == "frame", f"{name}: opened"
                for i in range(len(scan)):
                    scan.frame(i)
            msg = str(info.value)
            assert says in msg and (path.name in msg or path.parent.name in msg), (name, msg)

    def test_the_cli_says_it_before_any_upload(self, bad, capsys):
        """``lcd map build`` stops on the capture's error, not on the (unreachable) server: nothing is sent, nothing stored is touched."""
        from lcd.cli import main

        for name, path, says, when in bad:
            if when == "frame":
                continue
            with pytest.raises(SystemExit) as info:
                main(["map", "build", "--scan", str(path), "--server", "http://127.0.0.1:9", "--quiet"])
            msg = str(info.value.code)  # SystemExit(message): printed to stderr, exit status 1
            assert msg.startswith("lcd map build: --scan") and says in msg and "Traceback" not in msg, (name, msg)
