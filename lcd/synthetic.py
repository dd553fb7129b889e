"""Synthetic RGB-D scenes for tests: a textured room with boxes, ray-cast analytically.

A scene is an axis-aligned room (floor, ceiling, four walls; world z is up) holding a
few axis-aligned boxes standing on the floor. Every face carries its own procedural
texture (checker + stripes + fine and coarse value noise, all in metres on the face)
so that 0.3 m patches are distinctive. A camera sweeps sideways across the room looking
at the far wall: frames a few steps apart are more than 0.5 m apart yet see the same
surfaces, and the boxes hide different parts of the wall from different views.

Everything is numpy and deterministic for a seed. :func:`write_scene` writes a scene in
the 3DMatch, Redwood or TUM layout so that :mod:`lcd.scans` can read it back.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from lcd.geometry import Intrinsics, matrix_to_quaternion
from lcd.scans import Frame

ROOM = ((-2.0, -1.5, 0.0), (2.0, 2.0, 2.5))
BOXES = (
    ((-0.4, 0.6, 0.0), (0.2, 1.1, 0.9)),  # in front of the far wall: the main occluder
    ((0.7, 0.1, 0.0), (1.2, 0.6, 0.55)),
    ((-1.5, -0.2, 0.0), (-1.0, 0.3, 1.2)),
)
_NOISE_SIZE = 512
_EPS = 1e-9


@dataclass
class _Texture:
    c0: np.ndarray  # (3,) colour of the checker's even squares
    c1: np.ndarray
    period: float  # metres, checker square size
    wavelength: float  # metres, stripe period
    angle: float  # stripe direction
    cell: float  # metres, fine noise cell
    offset: np.ndarray  # (2,) int, where this face reads the shared noise table
    shade: float


@dataclass
class Scene:
    """A rendered synthetic scene.

    poses: (F, 4, 4) float64 camera-to-world; colors: (F, H, W, 3) uint8 RGB;
    depths: (F, H, W) float32 metres (every pixel hits a surface, so none is 0).
    boxes: (B, 2, 3) lower / upper corners; room: (2, 3).
    """

    seed: int
    intrinsics: Intrinsics
    poses: np.ndarray
    room: np.ndarray
    boxes: np.ndarray
    textures: list = field(repr=False)
    noise: np.ndarray = field(repr=False)
    colors: np.ndarray = field(default=None, repr=False)
    depths: np.ndarray = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.poses)

    def raycast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hit along rays from inside the room.

        origins, dirs: (N, 3) (dirs need not be unit). Returns t (N,) float64 with the hit
        at origins + t * dirs, and surface (N,) int64: 2 * axis + side for the room
        (side 1 = upper wall), 6 + 6 * box + 2 * axis + side for the boxes.
        """
        o = np.asarray(origins, np.float64).reshape(-1, 3)
        d = np.asarray(dirs, np.float64).reshape(-1, 3)
        # Column-wise minima/maxima: reductions over a length-3 axis are slow in numpy.
        inv = 1.0 / np.where(np.abs(d) < _EPS, _EPS, d)
        t_lo = (self.room[0] - o) * inv
        t_hi = (self.room[1] - o) * inv
        ex = np.maximum(t_lo, t_hi)
        t = ex[:, 0].copy()
        surface = np.where(d[:, 0] > 0, 1, 0)
        for a in (1, 2):
            closer = ex[:, a] < t
            t[closer] = ex[closer, a]
            surface[closer] = 2 * a + (d[closer, a] > 0)
        for b, (lo, hi) in enumerate(self.boxes):
            t1, t2 = (lo - o) * inv, (hi - o) * inv
            near, far = np.minimum(t1, t2), np.maximum(t1, t2)
            t_in = np.maximum(np.maximum(near[:, 0], near[:, 1]), near[:, 2])
            t_out = np.minimum(np.minimum(far[:, 0], far[:, 1]), far[:, 2])
            hit = (t_in <= t_out) & (t_in > 1e-6) & (t_in < t)
            if hit.any():
                nh, dh = near[hit], d[hit]
                ax = np.where(nh[:, 0] >= nh[:, 1], 0, 1)
                ax = np.where(nh[:, 2] > nh[np.arange(len(ax)), ax], 2, ax)
                t[hit] = t_in[hit]
                # side 0 (lower face) when the ray travels up that axis
                surface[hit] = 6 + 6 * b + 2 * ax + (dh[np.arange(len(ax)), ax] < 0)
        return t, surface

    def shade(self, points: np.ndarray, surface: np.ndarray) -> np.ndarray:
        """(N, 3) world points on surfaces (N,) -> (N, 3) float64 colours in [0, 1]."""
        out = np.zeros((len(points), 3))
        for s in np.unique(surface):
            m = surface == s
            axis = (s % 6) // 2
            st = np.delete(points[m], axis, axis=1)  # the face's own 2D coordinates
            tex = self.textures[s]
            out[m] = _photo_colour(tex, st) if isinstance(tex, PhotoTexture) else _texture_colour(tex, st, self.noise)
        return out

    def render(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Colour (H, W, 3) uint8 and depth (H, W) float32 metres seen from a camera-to-world pose."""
        intr = self.intrinsics
        u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
        d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, dtype=np.float64)], -1).reshape(-1, 3)
        d_world = d_cam @ pose[:3, :3].T
        origin = np.broadcast_to(pose[:3, 3], d_world.shape)
        # with camera z = 1 the ray parameter is the depth itself
        t, surface = self.raycast(origin, d_world)
        rgb = self.shade(origin + t[:, None] * d_world, surface)
        color = np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8).reshape(intr.height, intr.width, 3)
        return color, t.astype(np.float32).reshape(intr.height, intr.width)

    def frame(self, i: int) -> Frame:
        """Frame i as an :class:`lcd.scans.Frame` (exact depth, no file round trip)."""
        return Frame(i, f"frame-{i:06d}", self.colors[i], self.depths[i], self.poses[i].copy(), self.intrinsics)

    def first_hit_depth(self, i: int, points_world: np.ndarray) -> np.ndarray:
        """Depth in camera i of the first surface along the rays to points (N, 3): the truth for visibility."""
        pose = self.poses[i]
        pts = np.asarray(points_world, np.float64).reshape(-1, 3)
        d_world = pts - pose[:3, 3]
        z = d_world @ pose[:3, 2]  # depth of each point along the optical axis
        t, _ = self.raycast(np.broadcast_to(pose[:3, 3], d_world.shape), d_world / z[:, None])
        return t


@dataclass
class PhotoTexture:
    """A face textured with a photograph: ``image`` (h, w, 3) float in [0, 1] spans ``scale`` metres, mirrored beyond."""

    image: np.ndarray
    scale: float
    offset: np.ndarray  # (2,) metres
    shade: float


def _photo_colour(tex: PhotoTexture, st: np.ndarray) -> np.ndarray:
    h, w = tex.image.shape[:2]
    px = (st + tex.offset) / tex.scale * w  # the same pixel size along both face axes
    out = []
    for a, n in ((0, w), (1, h)):
        m = np.mod(np.floor(px[:, a]).astype(np.int64), 2 * n)
        out.append(np.where(m >= n, 2 * n - 1 - m, m))  # mirrored repeat: no seams
    return np.clip(tex.image[out[1], out[0]] * tex.shade, 0.0, 1.0)


def _texture_colour(tex: _Texture, st: np.ndarray, noise: np.ndarray) -> np.ndarray:
    n = noise.shape[0]
    checker = (np.floor(st[:, 0] / tex.period) + np.floor(st[:, 1] / tex.period)) % 2
    base = np.where(checker[:, None] > 0, tex.c0, tex.c1)
    phase = (np.cos(tex.angle) * st[:, 0] + np.sin(tex.angle) * st[:, 1]) * (2 * np.pi / tex.wavelength)
    stripes = 0.8 + 0.2 * np.sin(phase)
    fine = np.floor(st / tex.cell).astype(np.int64) + tex.offset
    coarse = np.floor(st / 0.11).astype(np.int64) + tex.offset[::-1] + 7
    fine_n = noise[fine[:, 0] % n, fine[:, 1] % n]
    coarse_n = noise[coarse[:, 1] % n, coarse[:, 0] % n]
    rgb = base * stripes[:, None] + 0.35 * (fine_n - 0.5) + 0.45 * (coarse_n - 0.5)
    return np.clip(rgb * tex.shade, 0.0, 1.0)


def _look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    f = target - position
    f /= np.linalg.norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, f], axis=1)  # OpenCV camera: x right, y down, z forward
    T[:3, 3] = position
    return T


def trajectory(num_frames: int) -> np.ndarray:
    """(F, 4, 4) camera-to-world poses: a 2.4 m sideways sweep looking at the far wall."""
    poses = []
    for t in np.linspace(0.0, 1.0, num_frames):
        pos = np.array([-1.2 + 2.4 * t, -0.9 + 0.25 * np.sin(np.pi * t), 1.3 + 0.15 * np.sin(2 * np.pi * t)])
        target = np.array([-0.5 + 1.0 * t, 2.0, 0.6])
        poses.append(_look_at(pos, target))
    return np.stack(poses)


def make_scene(seed: int = 0, width: int = 320, height: int = 240, num_frames: int = 20, focal: float | None = None) -> Scene:
    """Build and render a scene; deterministic for a seed.

    focal defaults to 0.78 * width (about a Kinect's 60 degree horizontal field of view).
    """
    if num_frames < 2 or width < 16 or height < 16:
        raise ValueError(f"need num_frames >= 2 and an image of at least 16x16, got {num_frames} frames of {width}x{height}")
    rng = np.random.default_rng(seed)
    f = 0.78 * width if focal is None else float(focal)
    intr = Intrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)
    boxes = np.array(BOXES, np.float64)
    textures = []
    for s in range(6 + 6 * len(boxes)):
        textures.append(
            _Texture(
                c0=rng.uniform(0.15, 0.95, 3),
                c1=rng.uniform(0.05, 0.8, 3),
                period=rng.uniform(0.12, 0.25),
                wavelength=rng.uniform(0.035, 0.08),
                angle=rng.uniform(0, np.pi),
                cell=rng.uniform(0.015, 0.03),
                offset=rng.integers(0, _NOISE_SIZE, 2),
                shade=(1.0, 0.85, 0.7)[(s % 6) // 2],
            )
        )
    noise = rng.random((_NOISE_SIZE, _NOISE_SIZE, 3))
    scene = Scene(seed, intr, trajectory(num_frames), np.array(ROOM, np.float64), boxes, textures, noise)
    rendered = [scene.render(T) for T in scene.poses]
    scene.colors = np.stack([c for c, _ in rendered])
    scene.depths = np.stack([d for _, d in rendered])
    return scene


def _random_boxes(rng: np.random.Generator, room: np.ndarray, count: int) -> np.ndarray:
    boxes = []
    for _ in range(count):
        size = rng.uniform([0.3, 0.3, 0.3], [1.3, 1.3, 1.6])
        lo = rng.uniform(room[0, :2] + 0.05, room[1, :2] - size[:2] - 0.05)
        boxes.append([[lo[0], lo[1], 0.0], [lo[0] + size[0], lo[1] + size[1], size[2]]])
    return np.array(boxes, np.float64).reshape(-1, 2, 3)


def _free(p: np.ndarray, room: np.ndarray, boxes: np.ndarray, margin: float) -> bool:
    if ((p < room[0] + margin) | (p > room[1] - margin)).any():
        return False
    return not any(((b[0] - margin <= p) & (p <= b[1] + margin)).all() for b in boxes)


def random_trajectory(rng: np.random.Generator, room: np.ndarray, boxes: np.ndarray, num_frames: int) -> np.ndarray:
    """(F, 4, 4) poses: a 1.5-3 m sweep between two free points at eye height, looking at a target that moves too.

    The camera stays 0.3 m from every wall and box; roll up to 8 degrees.
    """
    for _ in range(1000):
        a = np.append(rng.uniform(room[0, :2], room[1, :2]), rng.uniform(1.0, 1.8))
        b = np.append(rng.uniform(room[0, :2], room[1, :2]), rng.uniform(1.0, 1.8))
        length = np.linalg.norm(b - a)
        if not 1.5 <= length <= 3.0:
            continue
        path = a + np.linspace(0, 1, num_frames)[:, None] * (b - a)
        if all(_free(p, room, boxes, 0.3) for p in path):
            break
    else:
        raise ValueError("no free camera path in this layout")
    side = np.cross(b - a, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    side *= rng.choice([-1.0, 1.0])
    mid = (a + b) / 2
    t0 = mid + side * rng.uniform(1.5, 3.0) - (b - a) * rng.uniform(0.1, 0.4)
    t1 = mid + side * rng.uniform(1.5, 3.0) + (b - a) * rng.uniform(0.1, 0.4)
    t0[2], t1[2] = rng.uniform(0.2, 1.4, 2)
    roll = np.deg2rad(rng.uniform(-8, 8))
    poses = []
    for k, t in enumerate(np.linspace(0, 1, num_frames)):
        T = _look_at(path[k], t0 + t * (t1 - t0))
        c, s_ = np.cos(roll * np.sin(np.pi * t)), np.sin(roll * np.sin(np.pi * t))
        T[:3, :3] = T[:3, :3] @ np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])
        poses.append(T)
    return np.stack(poses)


def random_photo_scene(
    seed: int, photos: list[np.ndarray], width: int = 640, height: int = 480, num_frames: int = 40, focal: float | None = None
) -> Scene:
    """A room of random size and box layout whose every face carries a crop of a real photograph.

    photos: (H, W, 3) uint8 RGB images (e.g. frames of training scans); each face gets a
    random crop of a random photo, spanning 0.6-2.5 m. A source of geometry and
    appearance variety for training; deterministic for a seed and the photos.
    """
    if not photos:
        raise ValueError("random_photo_scene needs at least one photo")
    rng = np.random.default_rng(seed)
    f = 0.9 * width if focal is None else float(focal)
    intr = Intrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)
    room = np.array([[0.0, 0.0, 0.0], [rng.uniform(3.0, 6.0), rng.uniform(3.0, 6.0), rng.uniform(2.3, 3.0)]])
    boxes = _random_boxes(rng, room, int(rng.integers(2, 7)))
    textures = []
    for s in range(6 + 6 * len(boxes)):
        photo = photos[int(rng.integers(len(photos)))]
        h, w = photo.shape[:2]
        ch, cw = int(rng.uniform(0.3, 0.8) * h), int(rng.uniform(0.3, 0.8) * w)
        y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        crop = photo[y0 : y0 + ch, x0 : x0 + cw].astype(np.float64) / 255.0
        if rng.random() < 0.5:
            crop = crop[:, ::-1]
        textures.append(PhotoTexture(crop, rng.uniform(0.6, 2.5), rng.uniform(0, 3, 2), (1.0, 0.85, 0.7)[(s % 6) // 2] * rng.uniform(0.8, 1.15)))
    poses = random_trajectory(rng, room, boxes, num_frames)
    scene = Scene(seed, intr, poses, room, boxes, textures, np.zeros((1, 1, 3)))
    rendered = [scene.render(T) for T in scene.poses]
    scene.colors = np.stack([c for c, _ in rendered])
    scene.depths = np.stack([d for _, d in rendered])
    return scene


# ---------------------------------------------------------------- writers

TUM_T0 = 1305031100.0  # an epoch in the range of the real TUM sequences
TUM_DT = 0.1


def _write_color(path: Path, rgb: np.ndarray, jpeg_quality: int) -> None:
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if path.suffix == ".jpg" else []
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params):
        raise OSError(f"cannot write {path}")


def _write_depth(path: Path, depth: np.ndarray, scale: float) -> None:
    raw = np.clip(np.round(depth * scale), 0, 65534).astype(np.uint16)  # 65535 means "invalid"
    if not cv2.imwrite(str(path), raw):
        raise OSError(f"cannot write {path}")


def _camera_json(intr: Intrinsics, depth_scale: float) -> str:
    return json.dumps({**intr.to_dict(), "depth_scale": depth_scale}, indent=2)


def write_scene(scene: Scene, root: str | Path, layout: str = "3dmatch", jpeg_quality: int = 95) -> Path:
    """Write scene's frames in a layout ('3dmatch', 'redwood' or 'tum'); returns root.

    3DMatch and Redwood colour is JPEG (as in the real data), TUM colour is PNG; depth is
    uint16 PNG in mm (3DMatch, Redwood) or 1/5000 m (TUM).
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    intr = scene.intrinsics
    if layout == "3dmatch":
        np.savetxt(root / "camera-intrinsics.txt", intr.K)
        for i in range(len(scene)):
            stem = root / f"frame-{i:06d}"
            _write_color(Path(f"{stem}.color.jpg"), scene.colors[i], jpeg_quality)
            _write_depth(Path(f"{stem}.depth.png"), scene.depths[i], 1000.0)
            np.savetxt(f"{stem}.pose.txt", scene.poses[i])
    elif layout == "redwood":
        (root / "image").mkdir(exist_ok=True)
        (root / "depth").mkdir(exist_ok=True)
        (root / "camera.json").write_text(_camera_json(intr, 1000.0))
        lines = []
        for i in range(len(scene)):
            _write_color(root / "image" / f"{i:05d}.jpg", scene.colors[i], jpeg_quality)
            _write_depth(root / "depth" / f"{i:05d}.png", scene.depths[i], 1000.0)
            lines.append(f"{i} {i} {i + 1}")
            lines += [" ".join(f"{x:.12e}" for x in row) for row in scene.poses[i]]
        (root / "trajectory.log").write_text("\n".join(lines) + "\n")
    elif layout == "tum":
        (root / "rgb").mkdir(exist_ok=True)
        (root / "depth").mkdir(exist_ok=True)
        (root / "camera.json").write_text(_camera_json(intr, 5000.0))
        rgb_lines = ["# color images", "# timestamp filename"]
        depth_lines = ["# depth maps", "# timestamp filename"]
        gt_lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
        for i in range(len(scene)):
            ts = TUM_T0 + i * TUM_DT
            # the streams are not synchronised in real TUM data: offset them inside the 0.02 s tolerance
            t_rgb, t_depth, t_gt = ts + 0.008, ts, ts - 0.004
            _write_color(root / "rgb" / f"{t_rgb:.6f}.png", scene.colors[i], jpeg_quality)
            _write_depth(root / "depth" / f"{t_depth:.6f}.png", scene.depths[i], 5000.0)
            rgb_lines.append(f"{t_rgb:.6f} rgb/{t_rgb:.6f}.png")
            depth_lines.append(f"{t_depth:.6f} depth/{t_depth:.6f}.png")
            q = matrix_to_quaternion(scene.poses[i][:3, :3])
            t = scene.poses[i][:3, 3]
            gt_lines.append(f"{t_gt:.6f} " + " ".join(f"{x:.10f}" for x in (*t, *q)))
        (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
        (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
        (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    else:
        raise ValueError(f"layout must be '3dmatch', 'redwood' or 'tum', got {layout!r}")
    return root
