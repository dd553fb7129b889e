import json
import shutil

import cv2
import numpy as np
import pytest

from lcd.geometry import Intrinsics
from lcd.scans import Scan, ScanError, detect_layout, open_scan, read_intrinsics_json
from lcd.synthetic import make_scene, write_scene

# Lossy colour (JPEG) and quantised depth: the tolerances of each layout.
DEPTH_STEP = {"3dmatch": 1e-3, "redwood": 1e-3, "tum": 1 / 5000}


def jpeg_roundtrip(rgb: np.ndarray, quality: int = 95) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


@pytest.fixture(scope="module")
def small_scene():
    return make_scene(seed=1, width=64, height=48, num_frames=4)


@pytest.fixture
def written(small_scene, tmp_path):
    def write(layout):
        return write_scene(small_scene, tmp_path / layout, layout=layout)

    return write


class TestOpenScan:
    @pytest.mark.parametrize("layout", ["3dmatch", "redwood", "tum"])
    def test_roundtrip(self, small_scene, written, layout):
        scan = open_scan(written(layout))
        assert isinstance(scan, Scan) and scan.layout == layout and len(scan) == len(small_scene)
        assert scan.intrinsics == small_scene.intrinsics
        assert scan.valid.all()
        np.testing.assert_allclose(scan.poses, small_scene.poses, atol=1e-8)
        for i in range(len(scan)):
            f = scan.frame(i)
            assert f.index == i and f.color.dtype == np.uint8 and f.color.shape == (48, 64, 3)
            assert f.depth.dtype == np.float32 and f.depth.shape == (48, 64)
            assert np.abs(f.depth - small_scene.depths[i]).max() <= DEPTH_STEP[layout] / 2 + 1e-6
            # TUM colour is PNG (lossless), the others JPEG as in the real data: expect exactly the codec's output
            want = small_scene.colors[i] if layout == "tum" else jpeg_roundtrip(small_scene.colors[i])
            np.testing.assert_array_equal(f.color, want)
            np.testing.assert_array_equal(f.pose, scan.poses[i])

    def test_detect_layout(self, written):
        assert [detect_layout(written(x)) for x in ("3dmatch", "redwood", "tum")] == ["3dmatch", "redwood", "tum"]

    def test_unknown_layout(self, tmp_path):
        with pytest.raises(ScanError, match="unknown scan layout"):
            open_scan(tmp_path)
        with pytest.raises(ScanError, match="does not exist"):
            open_scan(tmp_path / "nope")

    def test_3dmatch_sequences(self, small_scene, tmp_path):
        # 3DMatch scenes keep their frames in seq-XX/ folders under one camera-intrinsics.txt
        write_scene(small_scene, tmp_path / "seq-01")
        write_scene(small_scene, tmp_path / "seq-02")
        shutil.move(tmp_path / "seq-01" / "camera-intrinsics.txt", tmp_path / "camera-intrinsics.txt")
        (tmp_path / "seq-02" / "camera-intrinsics.txt").unlink()
        scan = open_scan(tmp_path)
        assert len(scan) == 8 and scan.frame_names[4] == "seq-02/frame-000000"


class TestDepth:
    def test_invalid_values_read_as_zero(self, written):
        root = written("3dmatch")
        raw = cv2.imread(str(root / "frame-000000.depth.png"), cv2.IMREAD_UNCHANGED)
        raw[0, :5] = 65535
        raw[1, :5] = 0
        cv2.imwrite(str(root / "frame-000000.depth.png"), raw)
        depth = open_scan(root).depth(0)
        assert (depth[0, :5] == 0).all() and (depth[1, :5] == 0).all() and (depth[2:] > 0).all()


class TestErrors:
    def test_missing_color_names_file(self, written):
        root = written("3dmatch")
        (root / "frame-000002.color.jpg").unlink()
        scan = open_scan(root)  # frames load lazily: the error comes with the frame
        scan.frame(1)
        with pytest.raises(ScanError, match="missing colour image .*frame-000002.color.jpg"):
            scan.frame(2)

    def test_corrupt_depth_names_file(self, written):
        root = written("redwood")
        (root / "depth" / "00001.png").write_bytes(b"not a png")
        with pytest.raises(ScanError, match=r"cannot decode depth image .*00001\.png"):
            open_scan(root).frame(1)

    def test_missing_pose_names_file(self, written):
        root = written("3dmatch")
        (root / "frame-000003.pose.txt").unlink()
        with pytest.raises(ScanError, match="missing pose file .*frame-000003.pose.txt"):
            open_scan(root)

    def test_malformed_pose(self, written):
        root = written("3dmatch")
        (root / "frame-000001.pose.txt").write_text("1 2 3\n")
        with pytest.raises(ScanError, match="frame-000001.pose.txt: expected 4x4"):
            open_scan(root)

    def test_wrong_size_image(self, written):
        root = written("3dmatch")
        cv2.imwrite(str(root / "frame-000001.color.jpg"), np.zeros((10, 10, 3), np.uint8))
        with pytest.raises(ScanError, match="frame-000001.color.jpg is 10x10, expected 64x48"):
            open_scan(root).frame(1)

    def test_trajectory_count_mismatch(self, written):
        root = written("redwood")
        lines = (root / "trajectory.log").read_text().splitlines()
        (root / "trajectory.log").write_text("\n".join(lines[:-5]) + "\n")
        with pytest.raises(ScanError, match="trajectory.log has 3 poses but depth/ has 4"):
            open_scan(root)

    def test_missing_tum_file(self, written):
        root = written("tum")
        (root / "groundtruth.txt").unlink()
        with pytest.raises(ScanError, match="missing .*groundtruth.txt"):
            open_scan(root, layout="tum")


class TestPoses:
    def test_non_finite_pose_is_flagged(self, written):
        root = written("3dmatch")
        (root / "frame-000001.pose.txt").write_text("\n".join(["-inf -inf -inf -inf"] * 4))
        scan = open_scan(root)
        assert scan.valid.tolist() == [True, False, True, True]

    def test_tum_association_drops_unmatched_frames(self, small_scene, written):
        root = written("tum")
        lines = (root / "groundtruth.txt").read_text().splitlines()
        # remove the pose of frame 2: no pose within 0.02 s of its depth image
        (root / "groundtruth.txt").write_text("\n".join(lines[:4] + lines[5:]) + "\n")
        scan = open_scan(root)
        assert len(scan) == 3
        np.testing.assert_allclose(scan.poses, small_scene.poses[[0, 1, 3]], atol=1e-8)


class TestIntrinsicsJson:
    def test_open3d_pinhole_json(self, tmp_path):
        K = [[525.0, 0, 319.5], [0, 520.0, 239.5], [0, 0, 1]]
        path = tmp_path / "intrinsic.json"
        # Open3D writes the matrix column-major
        path.write_text(json.dumps({"width": 640, "height": 480, "intrinsic_matrix": np.array(K).T.ravel().tolist()}))
        intr, scale = read_intrinsics_json(path)
        assert intr == Intrinsics(525.0, 520.0, 319.5, 239.5, 640, 480) and scale == 1000.0

    def test_camera_json(self, tmp_path):
        path = tmp_path / "camera.json"
        path.write_text(json.dumps({"width": 640, "height": 480, "fx": 525, "fy": 525, "cx": 319.5, "cy": 239.5, "depth_scale": 1000.0}))
        intr, scale = read_intrinsics_json(path)
        assert intr == Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480) and scale == 1000.0

    def test_exception(self, tmp_path):
        path = tmp_path / "camera.json"
        path.write_text(json.dumps({"width": 640}))
        with pytest.raises(ScanError, match="camera.json needs fx"):
            read_intrinsics_json(path)


class TestPlanSubmaps:
    def test_runs_overlap_and_cover_every_frame(self):
        from lcd.scans import plan_submaps

        frames = list(range(0, 100, 2))  # 50 usable frames
        runs = plan_submaps(frames, submap_frames=20, overlap=5, keyframe_stride=3)
        assert [r[0] for r in runs] == [0, 30, 60]  # starts 15 usable frames apart; the last run ends on the last frame
        assert runs[-1][-1] == 98 and all(r == sorted(r) for r in runs)
        assert set().union(*map(set, runs)) <= set(frames)
        assert runs[0] == frames[0:20:3] + [frames[19]]  # every 3rd frame and the run's last
        assert plan_submaps(frames[:7], 20, 5, 3) == [[0, 6, 12]]  # shorter than a run: one submap

    def test_exception(self):
        from lcd.scans import plan_submaps

        for args in ((0, 0, 1), (10, 10, 1), (10, -1, 1), (10, 2, 0)):
            with pytest.raises(ValueError, match="submap_frames"):
                plan_submaps(range(30), *args)
        assert plan_submaps([], 10, 2, 1) == []


class TestParseFrameSet:
    def test_ranges_and_indices(self):
        from lcd.scans import parse_frame_set

        assert sorted(parse_frame_set("1:4, 7,-1", 10)) == [1, 2, 3, 7, 9] and parse_frame_set(None, 5) == set()

    def test_exception(self):
        from lcd.scans import parse_frame_set

        with pytest.raises(ValueError, match="out of range"):
            parse_frame_set("12", 10)
        with pytest.raises(ValueError, match="not a frame index"):
            parse_frame_set("a", 10)


def test_opening_a_scan_decodes_no_pixel(tmp_path):
    """The SDK's map builder opens scans without OpenCV: layouts, poses and the image size come from files and headers."""
    import subprocess
    import sys

    scene = make_scene(seed=1, width=64, height=48, num_frames=3)
    for layout in ("3dmatch", "redwood", "tum"):
        write_scene(scene, tmp_path / layout, layout=layout)
    script = (
        "import sys; sys.modules['cv2'] = None\n"  # any import of cv2 fails
        "from lcd.scans import open_scan\n"
        f"print([(s.layout, len(s), s.intrinsics.width, s.intrinsics.height) for s in (open_scan(r'{tmp_path}/' + n) for n in ('3dmatch', 'redwood', 'tum'))])"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[('3dmatch', 3, 64, 48), ('redwood', 3, 64, 48), ('tum', 3, 64, 48)]"
