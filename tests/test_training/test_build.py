from dataclasses import replace

import cv2
import h5py
import numpy as np
import pytest

from lcd.cli import main as cli_main
from lcd.geometry import backproject_pixels, project, rigid_inverse, transform
from lcd.patches import crop_resize
from lcd.scans import open_scan
from lcd.pairs import visible
from lcd.training.build import BuildError, build_dataset, confs, parse_frames, render_points, render_sheet

EXTRAS = {
    "scan": "S",
    "frame_i": "int32",
    "frame_j": "int32",
    "world_point": "float32",
    "pixel_i": "float32",
    "pixel_j": "float32",
    "depth_j": "float32",
    "box_j": "int32",
    "pose_j": "float32",
    "intrinsics_j": "float32",
}


def load(path) -> dict:
    with h5py.File(path, "r") as h5:
        return {k: h5[k][()] for k in h5} | {"attrs": dict(h5.attrs)}


@pytest.fixture(scope="module")
def data(synthetic_h5):
    return load(synthetic_h5)


class TestBuildDataset:
    def test_official_format(self, synthetic_h5):
        with h5py.File(synthetic_h5, "r") as h5:
            assert h5["points"].shape == (64, 1024, 6) and h5["points"].dtype == np.float32
            assert h5["images"].shape == (64, 64, 64, 3) and h5["images"].dtype == np.float32
            for name in ("points", "images"):
                assert h5[name].chunks[0] == 64 and h5[name].compression == "gzip"
            for name, kind in EXTRAS.items():
                assert len(h5[name]) == 64 and h5[name].dtype.str.lstrip("<|").startswith(kind[0] if kind == "S" else np.dtype(kind).str.lstrip("<|"))
            assert h5.attrs["seed"] == 0 and h5.attrs["min_distance"] == 0.5 and h5.attrs["radius"] == 0.15
            assert "lcd.training.build" in h5.attrs["creator"]

    def test_value_ranges(self, data):
        xyz, rgb = data["points"][..., :3], data["points"][..., 3:]
        assert np.abs(xyz).max() <= 1.0 and rgb.min() >= 0 and rgb.max() <= 1
        assert data["images"].min() >= 0 and data["images"].max() <= 1
        assert set(data["scan"].tolist()) == {b"synthetic-room"}

    def test_deterministic_across_workers(self, synthetic_scan, tmp_path):
        conf = replace(confs["default"], chunk=16)  # 4 chunks, so two workers interleave
        one = load(build_dataset([synthetic_scan], tmp_path / "one.h5", 64, seed=3, conf=conf, workers=1, progress=False))
        two = load(build_dataset([synthetic_scan], tmp_path / "two.h5", 64, seed=3, conf=conf, workers=2, progress=False))
        for name in ("points", "images", *EXTRAS):
            assert one[name].tobytes() == two[name].tobytes(), name

    def test_seed_changes_pairs(self, synthetic_scan, data, tmp_path):
        other = load(build_dataset([synthetic_scan], tmp_path / "s1.h5", 64, seed=1, workers=1, progress=False))
        assert not np.array_equal(other["world_point"], data["world_point"])

    def test_3d_centre_projects_to_2d_centre(self, synthetic_scene, data):
        poses = synthetic_scene.poses[data["frame_j"]]
        np.testing.assert_allclose(data["pose_j"], poses, atol=1e-6)
        for k in range(64):
            cam = transform(rigid_inverse(poses[k]), data["world_point"][k][None].astype(np.float64))
            uv, z = project(cam, synthetic_scene.intrinsics)
            np.testing.assert_allclose(uv[0], data["pixel_j"][k], atol=1e-3)
            np.testing.assert_allclose(z[0], data["depth_j"][k], atol=1e-5)
        # pixel_j is the centre of the crop, up to the perspective offset of the corner box
        box, uv, z = data["box_j"], data["pixel_j"].astype(np.float64), data["depth_j"].astype(np.float64)
        intr = synthetic_scene.intrinsics
        x = np.abs(uv - [intr.cx, intr.cy]) * z[:, None] / intr.fx
        bound = intr.fx * 0.15**2 * (z[:, None] + x) / (z[:, None] * (z[:, None] ** 2 - 0.15**2)) + 1.0
        assert (np.abs((box[:, :2] + box[:, 2:]) / 2 - uv) <= bound).all()

    def test_world_point_is_frame_i_pixel(self, synthetic_scene, data):
        intr = synthetic_scene.intrinsics
        for k in range(64):
            i = data["frame_i"][k]
            cam = transform(rigid_inverse(synthetic_scene.poses[i]), data["world_point"][k][None].astype(np.float64))
            uv, z = project(cam, intr)
            np.testing.assert_allclose(uv[0], data["pixel_i"][k], atol=1e-3)
            # on the surface the scene ray-casts there (depth PNGs hold millimetres)
            assert abs(synthetic_scene.first_hit_depth(i, data["world_point"][k][None])[0] - z[0]) < 1e-3

    def test_frames_far_apart(self, synthetic_scene, data):
        t = synthetic_scene.poses[:, :3, 3]
        assert (np.linalg.norm(t[data["frame_i"]] - t[data["frame_j"]], axis=1) >= 0.5).all()

    def test_no_occluded_pairs(self, synthetic_scene, data):
        # the truth: along the ray from camera j to q the first surface is q's own
        for k in range(64):
            hit = synthetic_scene.first_hit_depth(data["frame_j"][k], data["world_point"][k][None])[0]
            assert abs(hit - data["depth_j"][k]) < 0.03 + 1e-3

    def test_patches_come_from_the_frames(self, synthetic_scene, synthetic_scan, data):
        scan = open_scan(synthetic_scan)
        for k in range(0, 64, 7):
            # the 2D patch is frame j's crop at box_j
            want = crop_resize(scan.color(data["frame_j"][k]), data["box_j"][k])
            np.testing.assert_array_equal(data["images"][k], want)
            # the 3D patch's points lie on frame i's surfaces, inside the cube
            pts = data["points"][k, :, :3].astype(np.float64) * 0.15 + data["world_point"][k]
            i = data["frame_i"][k]
            z = transform(rigid_inverse(synthetic_scene.poses[i]), pts)[:, 2]
            assert np.abs(synthetic_scene.first_hit_depth(i, pts) - z).max() < 2e-3

    def test_frames_restriction(self, synthetic_scan, tmp_path):
        out = load(build_dataset([synthetic_scan], tmp_path / "f.h5", 16, seed=0, frames="0:10", workers=1, progress=False))
        assert out["frame_i"].max() < 10 and out["frame_j"].max() < 10 and out["attrs"]["frames"] == "0:10"


class TestVisible:
    def test_occluded_point_rejected(self, synthetic_scene, synthetic_scan):
        """A far-wall point seen in frame 0 and hidden behind a box in frame j fails the depth test there."""
        s, scan = synthetic_scene, open_scan(synthetic_scan)
        h, w = s.depths[0].shape
        vv, uu = np.mgrid[0:h:3, 0:w:3]
        uv0 = np.stack([uu.ravel(), vv.ravel()], 1).astype(float)
        q = transform(s.poses[0], backproject_pixels(uv0, s.depths[0][vv.ravel(), uu.ravel()], s.intrinsics))
        q = q[np.isclose(q[:, 1], s.room[1, 1])]  # on the far wall
        checked = {"hidden": 0, "seen": 0}
        for j in range(5, 20):
            uv, z = project(transform(rigid_inverse(s.poses[j]), q), s.intrinsics)
            inside = (uv[:, 0] >= 1) & (uv[:, 0] < w - 1) & (uv[:, 1] >= 1) & (uv[:, 1] < h - 1)
            hit = s.first_hit_depth(j, q[inside])
            result = visible(scan.depth(j), uv[inside], z[inside], 0.03)
            # a box stands in between, and covers the centre of q's nearest pixel (not just grazes its ray)
            centre = transform(s.poses[j], backproject_pixels(np.floor(uv[inside] + 0.5), z[inside], s.intrinsics))
            hidden = (hit < z[inside] - 0.2) & (s.first_hit_depth(j, centre) < z[inside] - 0.2)
            seen = np.abs(hit - z[inside]) < 1e-6
            assert not result[hidden].any()
            # seen points pass, but for a few whose nearest pixel falls on a box's silhouette
            assert result[seen].mean() > 0.97
            checked["hidden"] += int(hidden.sum())
            checked["seen"] += int(seen.sum())
        assert checked["hidden"] > 100 and checked["seen"] > 1000

    def test_invalid_depth_and_outside(self):
        depth = np.full((10, 10), 2.0, np.float32)
        depth[5, 5] = 0.0
        uv = np.array([[5.0, 5.0], [-1.0, 3.0], [np.nan, 2.0], [3.0, 3.0], [3.0, 3.0]])
        z = np.array([2.0, 2.0, 2.0, 2.02, 2.05])
        assert visible(depth, uv, z, 0.03).tolist() == [False, False, False, True, False]

    def test_exception(self):
        with pytest.raises(ValueError, match=r"\(K, 2\)"):
            visible(np.zeros((4, 4)), np.zeros((3, 3)), np.zeros(3), 0.03)


class TestErrors:
    def test_no_baseline(self, synthetic_scan, tmp_path):
        with pytest.raises(BuildError, match="no two usable frames are 10.0 m apart"):
            build_dataset([synthetic_scan], tmp_path / "x.h5", 4, conf=replace(confs["default"], min_distance=10.0), workers=1, progress=False)

    def test_nothing_visible_leaves_no_file(self, synthetic_scan, tmp_path):
        conf = replace(confs["default"], visibility=0.0, max_tries=3)
        with pytest.raises(BuildError, match="no valid pair after 3 attempts"):
            build_dataset([synthetic_scan], tmp_path / "x.h5", 4, conf=conf, workers=1, progress=False)
        assert list(tmp_path.iterdir()) == []  # written atomically: no partial file, no temp file

    def test_bad_arguments(self, synthetic_scan, tmp_path):
        with pytest.raises(ValueError, match="pairs must be >= 1"):
            build_dataset([synthetic_scan], tmp_path / "x.h5", 0)
        with pytest.raises(ValueError, match="a:b"):
            parse_frames("12")
        assert parse_frames("5:") == slice(5, None) and parse_frames(None) is None


class TestSheet:
    def test_splat_matches_image_patch(self, data):
        """Rendered as frame j saw them, the 3D points carry the colours of the 2D patch."""
        keys = ("world_point", "pose_j", "intrinsics_j", "box_j")

        def error(k_points, k_image):
            img = render_points(data["points"][k_points], 64, {key: data[key][k_points] for key in keys})
            mask = (img != 40).any(-1)  # 40: the background grey
            return np.abs(img[mask] / 255.0 - data["images"][k_image][mask]).mean()

        matched = np.array([error(k, k) for k in range(64)])
        shuffled = np.array([error(k, (k + 1) % 64) for k in range(64)])
        assert matched.mean() < 0.5 * shuffled.mean() and (matched < shuffled).mean() > 0.9

    def test_render_sheet(self, synthetic_h5, tmp_path):
        out = render_sheet(synthetic_h5, tmp_path / "sheet.png", count=6)
        img = cv2.imread(str(out))
        assert img.shape == (2 * (128 + 16 + 8) + 8, 4 * (256 + 8) + 8, 3)


class TestCli:
    def test_build_and_sheet(self, synthetic_scan, tmp_path, capsys):
        out, png = tmp_path / "cli.h5", tmp_path / "cli.png"
        cli_main(["dataset", "build", "--scan", str(synthetic_scan), "--out", str(out), "--pairs", "8", "--seed", "1", "--workers", "1"])
        assert "wrote 8 pairs" in capsys.readouterr().out
        with h5py.File(out, "r") as h5:
            assert h5["points"].shape == (8, 1024, 6) and h5.attrs["seed"] == 1
        cli_main(["dataset", "sheet", str(out), "--out", str(png), "--count", "4"])
        assert cv2.imread(str(png)).shape[0] > 128
