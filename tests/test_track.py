"""lcd.track: the tracker's parts against references, and whole runs on a synthetic camera path.

The relocalization here is the service's feature route (:func:`lcd.relocalize.localize_in_map`
with method "features" against lifted SIFT features of keyframes), so no model is needed;
the served path (a real server, both transports) is tests/test_server/test_track.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from lcd.checks import InvalidInput
from lcd.evaluation.tracking import ate_rmse, horn_align, score
from lcd.geometry import rigid_inverse
from lcd.localize import pose_error
from lcd.maps import Keyframe, lift_features
from lcd.relocalize import MapData, MapLocalization, localize_in_map
from lcd.synthetic import make_scene
from lcd.track import Tracker, box_distance, near, pose_gap, scale_motion, window_matches

TRACKED = range(15, 30)


def rotation(axis, deg) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(axis, np.float64) / np.linalg.norm(axis) * np.radians(deg))[0]


def rigid(axis, deg, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotation(axis, deg), t
    return T


@pytest.fixture(scope="module")
def room():
    """A synthetic camera path of 40 frames and a map (lifted SIFT) of its frames outside 15..29, every third."""
    scene = make_scene(seed=3, width=320, height=240, num_frames=40)
    keys = [i for i in range(40) if i not in TRACKED][::3]
    features = lift_features([Keyframe(*(lambda f: (f.color, f.depth, f.pose, f.intrinsics))(scene.frame(i))) for i in keys])
    data = MapData(np.zeros((0, 256), np.float32), np.zeros((0, 3), np.float32), features)
    return scene, {"room": data}


def feature_relocalize(maps):
    return lambda encode, image, intr: localize_in_map(None, None, image, intr, [(sid, None) for sid in maps], maps.__getitem__, "features",
                                                       min_inliers=12, reprojection_px=8.0)  # fmt: skip


def test_window_matches_equal_a_brute_force_reference():
    rng = np.random.default_rng(0)
    uv_q, uv_m = rng.uniform(0, 100, (60, 2)), rng.uniform(0, 100, (80, 2))
    desc_q, desc_m = rng.normal(size=(60, 8)).astype(np.float32), rng.normal(size=(80, 8)).astype(np.float32)
    radius, ratio = 20.0, 0.9
    got = window_matches(uv_q, desc_q, uv_m, desc_m, radius, ratio)
    best: dict[int, tuple[float, int]] = {}
    for q in range(60):
        window = [m for m in range(80) if np.linalg.norm(uv_q[q] - uv_m[m]) <= radius]
        if not window:
            continue
        d = sorted((float(np.linalg.norm(desc_q[q] - desc_m[m])), m) for m in window)
        if len(d) > 1 and not d[0][0] < ratio * d[1][0]:
            continue
        dist, m = d[0]
        if m not in best or dist < best[m][0]:
            best[m] = (dist, q)
    expected = sorted((q, m) for m, (_, q) in best.items())
    assert sorted(map(tuple, got.tolist())) == expected
    assert len(expected) > 5
    assert window_matches(uv_q[:0], desc_q[:0], uv_m, desc_m, radius, ratio).shape == (0, 2)


def test_scale_motion_takes_a_motion_k_times():
    delta = rigid([0.2, 1.0, 0.1], 6.0, [0.05, -0.02, 0.1])
    np.testing.assert_allclose(scale_motion(delta, 0.0), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(scale_motion(delta, 1.0), delta, atol=1e-12)
    np.testing.assert_allclose(scale_motion(delta, 2.0)[:3, :3], delta[:3, :3] @ delta[:3, :3], atol=1e-9)
    half = scale_motion(delta, 0.5)
    np.testing.assert_allclose((half @ half)[:3, :3], delta[:3, :3], atol=1e-9)


def test_pose_gap_and_boxes():
    T = rigid([0, 0, 1], 30.0, [1.0, 2.0, 3.0])
    dt, dr = pose_gap(T, T @ rigid([1, 0, 0], 4.0, [0.3, 0.4, 0.0]))
    assert dt == pytest.approx(0.5) and dr == pytest.approx(4.0)
    box = [[0, 0, 0], [1, 1, 1]]
    assert box_distance(box, np.array([0.5, 0.5, 0.5])) == 0.0
    assert box_distance(box, np.array([2.0, 0.5, 3.0])) == pytest.approx(np.hypot(1.0, 2.0))
    T = np.eye(4)
    T[:3, 3] = [0.5, 0.5, 0.5]  # looking along +z
    records = {"far": {"bounds": [[10, 10, 10], [11, 11, 11]]}, "near": {"bounds": [[1.5, 0, 0], [2, 1, 1]]}, "in": {"bounds": box},
               "behind": {"cameras": [[0.5, 0.5, 0.6, 0, 0, -1]]}, "same": {"cameras": [[0.6, 0.5, 0.5, 0, 0, 1], [5, 5, 5, 0, 0, 1]]}}  # fmt: skip
    # a keyframe 0.1 m away looking the same way first; one as near looking back costs 0.5 m x (1 - cos 180 deg)
    assert near(records, T, 3.0) == ["in", "same", "near", "behind"]
    assert near(records, T, 0.5) == ["in", "same"]


def test_horn_alignment_and_ate():
    rng = np.random.default_rng(1)
    gt = rng.uniform(-1, 1, (30, 3))
    T = rigid([1, 2, 3], 25.0, [0.5, -1.0, 2.0])
    est = (gt - T[:3, 3]) @ T[:3, :3]  # gt seen through the inverse motion
    R, t = horn_align(est, gt)
    np.testing.assert_allclose(est @ R.T + t, gt, atol=1e-9)
    assert ate_rmse(est, gt) == pytest.approx(0.0, abs=1e-9)
    assert ate_rmse(gt + [0.1, 0.0, 0.0], gt, align=False) == pytest.approx(0.1)
    assert ate_rmse(gt[:2], gt[:2]) is None


def test_tracker_follows_a_camera_through_frames_held_out_of_the_map(room):
    scene, maps = room
    tracker = Tracker(scene.intrinsics, feature_relocalize(maps), maps.__getitem__)
    results = [tracker.step(scene.frame(i).color) for i in TRACKED]
    assert [r.index for r in results] == list(range(len(TRACKED)))
    assert results[0].state == "relocalized"
    assert [r.state for r in results[1:]] == ["tracking"] * (len(TRACKED) - 1)
    for r, i in zip(results, TRACKED):
        rot, trans = pose_error(r.pose, scene.frame(i).pose)
        assert trans < 0.05 and rot < 2.0, (i, rot, trans)
        assert r.submap_id == "room" and r.num_inliers >= 15
    rows = [{"frame": i, "state": r.state, "pose": r.pose, "ms": r.ms} for r, i in zip(results, TRACKED)]
    summary = score(rows, {i: scene.frame(i).pose for i in TRACKED}, {"threshold": (0.1, 5.0), "jump_m": 0.2}, 1.0)
    assert summary["within_0.1m_5deg"] == 1.0 and summary["jumps"] == 0 and summary["relocalizations_after_first"] == 0
    assert summary["ate_rmse_m"] < 0.02


def test_dropped_frames_widen_the_motion_prior(room):
    """Every second frame only, numbered as sent (gaps of 2): the constant-velocity prior spans the gap."""
    scene, maps = room
    tracker = Tracker(scene.intrinsics, feature_relocalize(maps), maps.__getitem__)
    states = []
    for i in list(TRACKED)[::2]:
        r = tracker.step(scene.frame(i).color, index=i)
        states.append(r.state)
        rot, trans = pose_error(r.pose, scene.frame(i).pose)
        assert trans < 0.05 and rot < 2.0
    assert states == ["relocalized"] + ["tracking"] * (len(states) - 1)
    prior = tracker.prior(TRACKED[-1] + 2, None)
    assert pose_gap(prior, scene.frame(TRACKED[-1] + 2).pose)[0] < 0.05


def test_a_pose_that_jumps_from_the_prior_without_support_is_not_reported(room):
    scene, maps = room
    real = feature_relocalize(maps)
    calls = []

    def relocalize(encode, image, intr):
        loc = real(encode, image, intr)
        calls.append(loc)
        if len(calls) == 1:
            return loc
        # a wrong pose 1 m away, with few inliers: must not be taken
        bad = scene.frame(16).pose @ rigid([0, 1, 0], 20.0, [1.0, 0.0, 0.0])
        return MapLocalization(success=True, reason="ok", pose=bad, num_keypoints=100, num_points=100, num_matches=30, num_inliers=20,
                               uv=loc.uv[:0], xyz=loc.xyz[:0], inliers=loc.inliers[:0], submap_id="room")  # fmt: skip

    tracker = Tracker(scene.intrinsics, relocalize, maps.__getitem__)
    assert tracker.step(scene.frame(15).color).state == "relocalized"
    assert tracker.step(scene.frame(16).color).state == "tracking"
    blank = np.full_like(scene.frame(17).color, 128)  # nothing to follow: the frame goes to relocalization
    r = tracker.step(blank)
    assert r.state == "lost" and r.pose is None and "motion prior" in r.reason
    assert len(calls) == 2


def test_bad_frames_and_settings_are_refused(room):
    scene, maps = room
    tracker = Tracker(scene.intrinsics, feature_relocalize(maps), maps.__getitem__)
    with pytest.raises(InvalidInput, match="320x240"):
        tracker.step(np.zeros((100, 100, 3), np.uint8))
    with pytest.raises(InvalidInput, match="intrinsics"):
        Tracker(None, feature_relocalize(maps), maps.__getitem__).step(scene.frame(15).color)
    tracker.step(scene.frame(15).color, index=5)
    with pytest.raises(InvalidInput, match="not after"):
        tracker.step(scene.frame(16).color, index=5)
    with pytest.raises(ValueError, match="unknown tracking settings"):
        Tracker(scene.intrinsics, feature_relocalize(maps), maps.__getitem__, conf={"window": 3})


def test_motion_prior_uses_timestamps(room):
    scene, maps = room
    tracker = Tracker(scene.intrinsics, feature_relocalize(maps), maps.__getitem__)
    tracker.step(scene.frame(15).color, timestamp=10.0)
    tracker.step(scene.frame(16).color, timestamp=10.1)
    T15, T16 = tracker._poses[0][2], tracker._poses[1][2]
    step = rigid_inverse(T15) @ T16
    np.testing.assert_allclose(tracker.prior(2, 10.2), T16 @ step, atol=1e-9)
    np.testing.assert_allclose(tracker.prior(2, 10.15), T16 @ scale_motion(step, 0.5), atol=1e-9)
    assert tracker.prior(2, 12.0) is None  # older than max_prior_gap_s: relocalize


def test_a_resized_stream_relocalizes_instead_of_following_flow(room):
    """Frames whose size changes mid-stream (each with its own intrinsics): no flow across sizes, no error."""
    import cv2

    from lcd.geometry import Intrinsics

    scene, maps = room
    tracker = Tracker(None, feature_relocalize(maps), maps.__getitem__)
    assert tracker.step(scene.frame(15).color, intrinsics=scene.intrinsics).state == "relocalized"
    assert tracker.step(scene.frame(16).color, intrinsics=scene.intrinsics).state == "tracking"
    k = scene.intrinsics
    small = Intrinsics(k.fx * 1.5, k.fy * 1.5, (k.cx + 0.5) * 1.5 - 0.5, (k.cy + 0.5) * 1.5 - 0.5, 480, 360)
    r = tracker.step(cv2.resize(scene.frame(17).color, (480, 360), interpolation=cv2.INTER_LINEAR), intrinsics=small)
    assert r.state == "relocalized"
    rot, trans = pose_error(r.pose, scene.frame(17).pose)
    assert trans < 0.05 and rot < 2.0


# -- frames with depth: colored ICP against the submaps' clouds -----------------------------------------


@pytest.fixture(scope="module")
def cloud_room(room):
    """The same room's submap with its cloud stored too (the map frames fused at 1 cm, as the service stores it): frames
    with depth track against the cloud; relocalization ("auto") takes the keyframe features first."""
    from lcdtest.helpers import fake_encode

    from lcd.bundle import ModelSpec
    from lcd.describe import describe_map
    from lcd.patches import cloud_from_frame, voxel_mean

    scene, maps = room
    keys = [i for i in range(40) if i not in TRACKED][::3]
    cloud = np.concatenate([cloud_from_frame(scene.frame(i), stride=2) for i in keys])
    desc, xyz = describe_map(fake_encode, ModelSpec(descriptor_dim=4, point_axes="camera"), cloud, 0.15, 1024)
    return scene, {"room": MapData(desc, xyz, maps["room"].features, None, voxel_mean(cloud, 0.01).astype(np.float32))}


@pytest.fixture(scope="module")
def bare_room(room):
    """Frames 10-14 fused into a bare cloud (no features): relocalization by registration of the depth frame."""
    from lcdtest.helpers import fake_encode

    from lcd.bundle import ModelSpec
    from lcd.describe import describe_map
    from lcd.patches import cloud_from_frame, voxel_mean

    scene, _ = room
    cloud = np.concatenate([cloud_from_frame(scene.frame(i), stride=2) for i in (10, 12, 13, 14)])
    desc, xyz = describe_map(fake_encode, ModelSpec(descriptor_dim=4, point_axes="camera"), cloud, 0.15, 1024)
    return scene, {"near": MapData(desc, xyz, None, None, voxel_mean(cloud, 0.01).astype(np.float32))}


def registration_relocalize(maps, calls=None):
    from lcdtest.helpers import fake_encode

    from lcd.bundle import ModelSpec

    spec = ModelSpec(descriptor_dim=4, point_axes="camera")

    def relocalize(encode, image, intr, depth=None):
        if calls is not None:
            calls.append(depth is not None)
        return localize_in_map(fake_encode, spec, image, intr, [(sid, None) for sid in maps], maps.__getitem__, "auto", depth=depth)

    return relocalize


def test_frames_with_depth_are_tracked_by_icp_against_the_cloud(cloud_room):
    scene, maps = cloud_room
    calls = []
    tracker = Tracker(scene.intrinsics, registration_relocalize(maps, calls), maps.__getitem__)
    results = [tracker.step(scene.frame(i).color, depth=scene.frame(i).depth) for i in TRACKED]
    assert results[0].state == "relocalized" and results[0].fitness is None  # by the keyframe features
    assert [r.state for r in results[1:]] == ["tracking"] * (len(TRACKED) - 1)
    assert calls == [True]  # one relocalization, given the depth
    for r, i in zip(results, TRACKED):
        rot, trans = pose_error(r.pose, scene.frame(i).pose)
        assert trans < 0.03 and rot < 1.0, (i, rot, trans)
    assert all(r.fitness >= 0.5 and r.num_inliers > 100 for r in results[1:])  # ICP's


def test_icp_that_loses_the_map_falls_back_to_relocalization(cloud_room):
    """A frame whose depth belongs elsewhere (another frame's, shifted 0.5 m): ICP's fitness drops, the frame relocalizes."""
    scene, maps = cloud_room
    calls = []
    tracker = Tracker(scene.intrinsics, registration_relocalize(maps, calls), maps.__getitem__)
    tracker.step(scene.frame(15).color, depth=scene.frame(15).depth)
    assert tracker.step(scene.frame(16).color, depth=scene.frame(16).depth).state == "tracking"
    wrong = np.full_like(scene.frame(17).depth, 0.4)  # a flat wall 0.4 m ahead: nothing of the map is there
    r = tracker.step(scene.frame(17).color, depth=wrong)
    assert len(calls) == 2 and r.state == "relocalized"  # the features find the frame again; the wrong depth is not used for a pose
    assert pose_error(r.pose, scene.frame(17).pose)[1] < 0.05


def test_a_bare_cloud_relocalizes_by_registration(bare_room):
    scene, maps = bare_room
    tracker = Tracker(scene.intrinsics, registration_relocalize(maps), maps.__getitem__)
    frames = range(15, 21)
    results = [tracker.step(scene.frame(i).color, depth=scene.frame(i).depth) for i in frames]
    states = [r.state for r in results]
    first = states.index("relocalized")
    assert first <= 1 and results[first].fitness >= 0.5 and results[first].submap_id == "near"
    assert states[first + 1 :] == ["tracking"] * (len(states) - first - 1)
    if first:  # frame 15 registers slid 0.3 m along the walls (fitness 0.80): the colour check refuses it
        assert states[0] == "lost" and results[0].pose is None and "colour correlation" in results[0].reason
    for r, i in zip(results[first:], frames[first:]):
        rot, trans = pose_error(r.pose, scene.frame(i).pose)
        assert trans < 0.03 and rot < 1.0, (i, rot, trans)


def test_bad_depth_is_refused(cloud_room):
    scene, maps = cloud_room
    tracker = Tracker(scene.intrinsics, registration_relocalize(maps), maps.__getitem__)
    with pytest.raises(InvalidInput, match="depth must have shape"):
        tracker.step(scene.frame(15).color, depth=np.ones((10, 10), np.float32))
    with pytest.raises(InvalidInput, match="no pixel > 0"):
        tracker.step(scene.frame(15).color, depth=np.zeros((240, 320), np.float32))
    with pytest.raises(InvalidInput, match="NaN"):
        tracker.step(scene.frame(15).color, depth=np.full((240, 320), np.nan, np.float32))
