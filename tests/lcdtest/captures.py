"""Test-only writers of phone and dataset captures, one per format, from each format's published description.

Each writer takes a :class:`lcd.synthetic.Scene` and a destination and returns the path a user passes to
``--scan``. They are written from the formats' own documents, not from :mod:`lcd.scans` (nothing of it is
imported), so that a reader test compares two independent readings of one description:

- **Stray Scanner** (``write_stray``): the app's ``docs/format.md`` (github.com/strayrobots/scanner) and its
  ``OdometryEncoder.swift``: ``rgb.mp4``; ``depth/000000.png`` uint16 mm at 256x192 (``.npy`` in older app
  versions); ``confidence/000000.png`` uint8 0/1/2; ``camera_matrix.csv`` (3x3 K of the video); ``odometry.csv``
  with the header ``timestamp, frame, x, y, z, qx, qy, qz, qw``. The app turns ARKit's camera (y up, z back) by
  180 degrees about x before writing, so odometry poses are camera-to-world in OpenCV camera axes.
- **Record3D** (``write_record3d``, ``write_record3d_exr``): the app's ``.r3d`` export (record3d.app), as read by
  e.g. nerfstudio's ``process_data/record3d_utils.py``: a zip of ``metadata`` (JSON: ``w``, ``h``, ``dw``,
  ``dh``, ``K`` the colour camera's 3x3 as 9 numbers column-major, ``fps``, ``poses`` per frame
  ``[qx, qy, qz, qw, tx, ty, tz]``) and ``rgbd/<i>.jpg``, ``rgbd/<i>.depth`` (LZFSE float32 metres, dh x dw),
  ``rgbd/<i>.conf`` (LZFSE uint8 0/1/2). Poses are ARKit's: camera-to-world in OpenGL camera axes (x right,
  y up, z backward): ``T_gl = T_cv @ diag(1, -1, -1, 1)``. The "EXR + JPG" export is a folder of the same
  ``metadata.json``, ``rgb/<i>.jpg``, ``depth/<i>.exr`` (one float32 channel, metres) and ``confidence/<i>.png``.
- **nerfstudio / Polycam** (``write_nerfstudio``): nerfstudio's data conventions (docs.nerf.studio,
  "Data conventions" and ``nerfstudio_dataparser.py``): ``transforms.json`` with ``fl_x, fl_y, cx, cy, w, h``
  (top level, or per frame as Polycam writes them), ``camera_model``, ``frames`` of ``file_path``,
  ``depth_file_path``, ``transform_matrix`` = camera-to-world in OpenGL camera axes. Depth (PNG or ``.npy``)
  times ``depth_unit_scale_factor`` (nerfstudio's default 1e-3: millimetres) is metres.
- **ScanNet** (``write_scannet_sens``): ``SensReader/README.md``, ``c++/src/sensorData.h`` and
  ``python/SensorData.py`` of github.com/ScanNet/ScanNet: a little-endian ``.sens`` file, version 4;
  camera-to-world poses in OpenCV camera axes, all -inf where tracking was lost.
- **ARKitScenes** (``write_arkitscenes``): ``DATA.md`` of github.com/apple/ARKitScenes and its
  ``tenFpsDataLoader.py``: ``lowres_wide/<video>_<ts>.png``, ``lowres_depth/<video>_<ts>.png`` (uint16 mm),
  ``lowres_wide_intrinsics/<video>_<ts>.pincam`` (``w h fx fy cx cy``) and ``lowres_wide.traj`` (``ts rx ry rz
  tx ty tz``: axis-angle and translation of the WORLD-TO-CAMERA transform, OpenCV camera axes; the loader inverts
  it to camera-to-world).

Resampling convention (the project's, :mod:`lcd.geometry`: the centre of pixel (u, v) is at the integers (u, v)):
an image of size (W, H) shown at (W', H') with the same field of view maps u to (u + 0.5) * W'/W - 0.5, so the
intrinsics become ``fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5`` with ``sx = W'/W``,
``sy = H'/H`` (:func:`expected_intrinsics`). Colour is resized by ``cv2.resize`` (INTER_AREA when shrinking,
INTER_LINEAR otherwise: both use this half-pixel mapping); depth and confidence by :func:`nearest_resize`, which
takes for each target pixel the source pixel whose square holds its centre.

Depth sizes by default: Stray 256x192 (the app's LiDAR size, whatever the video size); Record3D half the colour
size; ScanNet 640x480 (colour 1296x968); nerfstudio and ARKitScenes the colour size.
"""

from __future__ import annotations

import json
import struct
import zipfile
import zlib
from pathlib import Path

import cv2
import numpy as np

from lcd.geometry import Intrinsics, matrix_to_quaternion, quaternion_to_matrix, rigid_inverse

# opencv-python-headless here is built without OpenEXR: EXR is written by _write_exr below (and read by the
# reader with the OpenEXR bindings).

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # T_gl = T_cv @ GL_FROM_CV (and back: the same matrix)
JPEG_QUALITY = 95
STRAY_T0 = 2543.217  # ARKit timestamps are seconds since boot: not 0 at the first frame
RECORD3D_FPS = 30
SCANNET_SENSOR = b"StructureSensor"
SCANNET_DT_US = 33333  # timestamps in microseconds at 30 Hz
ARKITSCENES_T0 = 6845.0


# ---------------------------------------------------------------- conventions shared by the writers


def expected_intrinsics(scene, size: tuple[int, int]) -> Intrinsics:
    """The scene's camera seen at ``size`` = (W', H') pixels with the same field of view.

    fx' = fx * sx, fy' = fy * sy, cx' = (cx + 0.5) * sx - 0.5, cy' = (cy + 0.5) * sy - 0.5 with sx = W'/W,
    sy = H'/H (pixel centres at integers: the image's edges stay at -0.5 and W' - 0.5). Every writer here
    stores this for a depth or colour image it resamples.
    """
    return scale_intrinsics(scene.intrinsics, size)


def scale_intrinsics(intr: Intrinsics, size: tuple[int, int]) -> Intrinsics:
    """:func:`expected_intrinsics` for any Intrinsics."""
    w, h = int(size[0]), int(size[1])
    sx, sy = w / intr.width, h / intr.height
    return Intrinsics(intr.fx * sx, intr.fy * sy, (intr.cx + 0.5) * sx - 0.5, (intr.cy + 0.5) * sy - 0.5, w, h)


def nearest_resize(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W[, C]) -> (H', W'[, C]) for size (W', H'): each target pixel takes the source pixel holding its centre.

    Target pixel u' has its centre at source coordinate (u' + 0.5) * W/W' - 0.5, which lies in source pixel
    floor((u' + 0.5) * W/W'). Same dtype; no interpolation (depth and confidence values stay measured values).
    """
    image = np.asarray(image)
    h, w = image.shape[:2]
    tw, th = int(size[0]), int(size[1])
    cols = np.minimum(np.floor((np.arange(tw) + 0.5) * (w / tw)).astype(np.int64), w - 1)
    rows = np.minimum(np.floor((np.arange(th) + 0.5) * (h / th)).astype(np.int64), h - 1)
    return image[rows[:, None], cols[None, :]]


def resize_color(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 -> (H', W', 3) for size (W', H'): INTER_AREA when shrinking both ways, else INTER_LINEAR."""
    h, w = rgb.shape[:2]
    tw, th = int(size[0]), int(size[1])
    if (tw, th) == (w, h):
        return rgb
    interp = cv2.INTER_AREA if tw <= w and th <= h else cv2.INTER_LINEAR
    return cv2.resize(rgb, (tw, th), interpolation=interp)


def depth_mm(depth: np.ndarray) -> np.ndarray:
    """(H, W) float metres -> uint16 millimetres (rounded, clipped to the uint16 range)."""
    return np.clip(np.round(np.asarray(depth, np.float64) * 1000.0), 0, 65535).astype(np.uint16)


def confidence_map(size: tuple[int, int], index: int = 0) -> np.ndarray:
    """(H, W) uint8 LiDAR-like confidence for size (W, H): 2 inside, 1 on a border band, 0 at a few pixels.

    The band is max(1, round(0.05 * min(W, H))) pixels wide; the zeros are 6 interior pixels (rows H/3 and
    2H/3, columns W/4, W/2 and 3W/4), moved right by ``index % 3`` pixels so that frames differ.
    """
    w, h = int(size[0]), int(size[1])
    conf = np.full((h, w), 2, np.uint8)
    band = max(1, round(0.05 * min(w, h)))
    conf[:band], conf[-band:], conf[:, :band], conf[:, -band:] = 1, 1, 1, 1
    for r in (h // 3, (2 * h) // 3):
        for c in (w // 4, w // 2, (3 * w) // 4):
            conf[r, min(c + index % 3, w - 1)] = 0
    return conf


def _bgr(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)


def _imwrite(path: Path, image: np.ndarray, params: list | None = None) -> None:
    if not cv2.imwrite(str(path), image, params or []):
        raise OSError(f"cannot write {path}")


def _jpeg_bytes(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", _bgr(rgb), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise OSError("cannot encode JPEG")
    return buf.tobytes()


def _write_exr(path: Path, image: np.ndarray, channel: str = "Y") -> None:
    """A single-part scanline OpenEXR file of one FLOAT channel, NO_COMPRESSION (openexr.com, "OpenEXR File Layout").

    image: (H, W) float32. Layout: magic 20000630, version 2 (no flags), the required header attributes, a null
    byte, an offset table of one uint64 per scanline, then per scanline int32 y, int32 byte count, W float32.
    OpenCV writes a one-channel image as channel "Y".
    """
    img = np.ascontiguousarray(image, dtype="<f4")
    h, w = img.shape

    def attr(name: str, kind: str, value: bytes) -> bytes:
        return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) + value

    chlist = channel.encode() + b"\0" + struct.pack("<iB3xii", 2, 0, 1, 1) + b"\0"  # FLOAT, not linear, 1x1 sampling
    window = struct.pack("<4i", 0, 0, w - 1, h - 1)
    header = b"".join(
        [
            attr("channels", "chlist", chlist),
            attr("compression", "compression", b"\0"),
            attr("dataWindow", "box2i", window),
            attr("displayWindow", "box2i", window),
            attr("lineOrder", "lineOrder", b"\0"),
            attr("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
            attr("screenWindowCenter", "v2f", struct.pack("<2f", 0.0, 0.0)),
            attr("screenWindowWidth", "float", struct.pack("<f", 1.0)),
        ]
    )
    prefix = struct.pack("<ii", 20000630, 2) + header + b"\0"
    line = 8 + 4 * w
    start = len(prefix) + 8 * h
    table = struct.pack(f"<{h}Q", *(start + y * line for y in range(h)))
    chunks = b"".join(struct.pack("<ii", y, 4 * w) + img[y].tobytes() for y in range(h))
    path.write_bytes(prefix + table + chunks)


# ---------------------------------------------------------------- Stray Scanner


def write_stray(scene, root: str | Path, depth_size: tuple[int, int] = (256, 192), depth_format: str = "png", fps: float = 30, *, zero_pad_frame: bool = False) -> Path:
    """A Stray Scanner dataset folder; returns root.

    rgb.mp4 (fourcc mp4v, the scene's size, ``fps``); depth/000000.png uint16 mm at ``depth_size`` (W, H), or
    depth/000000.npy (uint16 mm, older app versions) for depth_format="npy"; confidence/000000.png
    (:func:`confidence_map`) at depth_size; camera_matrix.csv the 3x3 K of the video, comma separated;
    odometry.csv: header ``timestamp, frame, x, y, z, qx, qy, qz, qw``, one row per frame with ", " separators,
    timestamps STRAY_T0 + i / fps, camera-to-world in OpenCV camera axes. ``frame`` is a plain integer; the
    current app writes it zero-padded (``%06d``): zero_pad_frame=True does that.
    """
    if depth_format not in ("png", "npy"):
        raise ValueError(f"depth_format must be 'png' or 'npy', got {depth_format!r}")
    root = Path(root)
    for sub in ("depth", "confidence"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    intr = scene.intrinsics
    writer = cv2.VideoWriter(str(root / "rgb.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (intr.width, intr.height))
    if not writer.isOpened():
        raise OSError(f"cannot open a video writer for {root / 'rgb.mp4'}")
    try:
        for rgb in scene.colors:
            writer.write(_bgr(rgb))
    finally:
        writer.release()
    rows = ["timestamp, frame, x, y, z, qx, qy, qz, qw"]
    for i in range(len(scene)):
        mm = depth_mm(nearest_resize(scene.depths[i], depth_size))
        if depth_format == "png":
            _imwrite(root / "depth" / f"{i:06d}.png", mm)
        else:
            np.save(root / "depth" / f"{i:06d}.npy", mm)
        _imwrite(root / "confidence" / f"{i:06d}.png", confidence_map(depth_size, i))
        T = scene.poses[i]
        q = matrix_to_quaternion(T[:3, :3])
        frame = f"{i:06d}" if zero_pad_frame else str(i)
        rows.append(", ".join([repr(STRAY_T0 + i / fps), frame, *(repr(float(x)) for x in (*T[:3, 3], *q))]))
    (root / "odometry.csv").write_text("\n".join(rows) + "\n")
    np.savetxt(root / "camera_matrix.csv", intr.K, delimiter=",")
    return root


# ---------------------------------------------------------------- Record3D


def _record3d_metadata(scene, depth_size: tuple[int, int]) -> dict:
    intr = scene.intrinsics
    poses = []
    for T in scene.poses:
        T_gl = T @ GL_FROM_CV
        poses.append([*map(float, matrix_to_quaternion(T_gl[:3, :3])), *map(float, T_gl[:3, 3])])
    return {
        "w": intr.width,
        "h": intr.height,
        "dw": int(depth_size[0]),
        "dh": int(depth_size[1]),
        "K": [float(x) for x in intr.K.T.reshape(-1)],  # column-major
        "fps": RECORD3D_FPS,
        "poses": poses,
    }


def _record3d_depth_size(scene, depth_size: tuple[int, int] | None) -> tuple[int, int]:
    if depth_size is not None:
        return int(depth_size[0]), int(depth_size[1])
    return max(1, scene.intrinsics.width // 2), max(1, scene.intrinsics.height // 2)


def write_record3d(scene, root_file: str | Path, depth_size: tuple[int, int] | None = None) -> Path:
    """A Record3D ``.r3d`` file (a zip); returns root_file.

    Members: ``metadata`` (JSON, no extension; see the module docstring), ``rgbd/<i>.jpg`` colour at the scene's
    size, ``rgbd/<i>.depth`` LZFSE-compressed float32 metres (dh, dw) row-major, ``rgbd/<i>.conf``
    LZFSE-compressed uint8 :func:`confidence_map`. depth_size (dw, dh) defaults to half the colour size; its
    intrinsics are :func:`expected_intrinsics` (the same field of view). Compressed with ``liblzfse``
    (pyliblzfse); the tests decompress with the other binding, ``lzfse``.
    """
    import liblzfse

    root_file = Path(root_file)
    root_file.parent.mkdir(parents=True, exist_ok=True)
    dsize = _record3d_depth_size(scene, depth_size)
    with zipfile.ZipFile(root_file, "w", zipfile.ZIP_STORED) as z:
        z.writestr("metadata", json.dumps(_record3d_metadata(scene, dsize)))
        for i in range(len(scene)):
            z.writestr(f"rgbd/{i}.jpg", _jpeg_bytes(scene.colors[i]))
            depth = nearest_resize(scene.depths[i], dsize).astype("<f4")
            z.writestr(f"rgbd/{i}.depth", liblzfse.compress(depth.tobytes()))
            z.writestr(f"rgbd/{i}.conf", liblzfse.compress(confidence_map(dsize, i).tobytes()))
    return root_file


def write_record3d_exr(scene, root: str | Path, depth_size: tuple[int, int] | None = None, *, confidence: bool = True, exr_channel: str = "Y") -> Path:
    """Record3D's "EXR + JPG" export folder; returns root.

    ``metadata.json`` (the ``.r3d`` metadata), ``rgb/<i>.jpg``, ``depth/<i>.exr`` (one FLOAT channel named
    ``exr_channel``, metres, at depth_size: default half the colour size) and, with confidence,
    ``confidence/<i>.png`` (uint8 0/1/2). The EXR files are uncompressed scanline files (see _write_exr):
    this repository's OpenCV cannot write (or read) EXR.
    """
    root = Path(root)
    subs = ("rgb", "depth", "confidence") if confidence else ("rgb", "depth")
    for sub in subs:
        (root / sub).mkdir(parents=True, exist_ok=True)
    dsize = _record3d_depth_size(scene, depth_size)
    (root / "metadata.json").write_text(json.dumps(_record3d_metadata(scene, dsize)))
    for i in range(len(scene)):
        _imwrite(root / "rgb" / f"{i}.jpg", _bgr(scene.colors[i]), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        _write_exr(root / "depth" / f"{i}.exr", nearest_resize(scene.depths[i], dsize).astype(np.float32), exr_channel)
        if confidence:
            _imwrite(root / "confidence" / f"{i}.png", confidence_map(dsize, i))
    return root


# ---------------------------------------------------------------- nerfstudio / Polycam


def write_nerfstudio(scene, root: str | Path, per_frame_intrinsics: bool = False, depth_format: str = "png", depth_unit_scale_factor: float | None = None) -> Path:
    """A nerfstudio (Polycam-style) folder; returns its ``transforms.json``.

    images/frame_00001.jpg ... (1-based, the scene's size); depth/frame_00001.png uint16 (rounded) or .npy
    float32 (not rounded), both holding metres / depth_unit_scale_factor (default 1e-3: millimetres) at the
    colour size, as nerfstudio multiplies either by the factor. transforms.json: ``fl_x, fl_y, cx, cy, w, h``
    and zero ``k1, k2, p1, p2`` at the top (or in every frame when per_frame_intrinsics, as Polycam writes
    them), ``camera_model: "OPENCV"``, ``frames: [{file_path, depth_file_path, transform_matrix}]`` with
    transform_matrix the camera-to-world 4x4 in OpenGL camera axes, and ``depth_unit_scale_factor`` at the top
    only when given.
    """
    if depth_format not in ("png", "npy"):
        raise ValueError(f"depth_format must be 'png' or 'npy', got {depth_format!r}")
    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "depth").mkdir(parents=True, exist_ok=True)
    scale = 1e-3 if depth_unit_scale_factor is None else float(depth_unit_scale_factor)
    intr = scene.intrinsics
    camera = {"fl_x": intr.fx, "fl_y": intr.fy, "cx": intr.cx, "cy": intr.cy, "w": intr.width, "h": intr.height, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0}
    out: dict = {"camera_model": "OPENCV"}
    if not per_frame_intrinsics:
        out.update(camera)
    if depth_unit_scale_factor is not None:
        out["depth_unit_scale_factor"] = scale
    frames = []
    for i in range(len(scene)):
        name = f"frame_{i + 1:05d}"
        _imwrite(root / "images" / f"{name}.jpg", _bgr(scene.colors[i]), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        units = scene.depths[i].astype(np.float64) / scale
        if depth_format == "png":
            depth_rel = f"depth/{name}.png"
            _imwrite(root / depth_rel, np.clip(np.round(units), 0, 65535).astype(np.uint16))
        else:
            depth_rel = f"depth/{name}.npy"
            np.save(root / depth_rel, units.astype(np.float32))
        frame = {"file_path": f"images/{name}.jpg", "depth_file_path": depth_rel, "transform_matrix": (scene.poses[i] @ GL_FROM_CV).tolist()}
        if per_frame_intrinsics:
            frame.update(camera)
        frames.append(frame)
    out["frames"] = frames
    path = root / "transforms.json"
    path.write_text(json.dumps(out, indent=2))
    return path


# ---------------------------------------------------------------- ScanNet .sens


def _mat4(K: np.ndarray | None = None) -> bytes:
    M = np.eye(4, dtype=np.float32)
    if K is not None:
        M[:3, :3] = K
    return M.astype("<f4").tobytes()  # row-major


def write_scannet_sens(
    scene,
    path: str | Path,
    color_size: tuple[int, int] = (1296, 968),
    depth_size: tuple[int, int] = (640, 480),
    depth_shift: float = 1000.0,
    bad_pose_frames=(),
    truncate_bytes: int | None = None,
) -> Path:
    """A ScanNet ``.sens`` file, version 4, little-endian; returns path.

    Header: uint32 version 4; uint64 name length + the sensor name; intrinsic_color, extrinsic_color,
    intrinsic_depth, extrinsic_depth as 16 float32 each, row-major 4x4 (K in the top-left 3x3 of the
    intrinsics, :func:`expected_intrinsics` at color_size / depth_size; identity extrinsics); int32 colour
    compression 2 (jpeg); int32 depth compression 1 (zlib_ushort); uint32 colour W, H, depth W, H; float32
    depth_shift; uint64 frame count. Per frame: camera_to_world 16 float32 row-major (all -inf for the frames in
    bad_pose_frames); uint64 colour and depth timestamps (microseconds); uint64 colour and depth byte counts;
    JPEG colour at color_size; zlib of (depth H, depth W) uint16 = round(metres * depth_shift), depth resampled by
    :func:`nearest_resize`. Then the IMU section: uint64 0. truncate_bytes cuts the file to that length.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    bad = {int(i) for i in bad_pose_frames}
    cK = expected_intrinsics(scene, color_size).K
    dK = expected_intrinsics(scene, depth_size).K
    parts = [
        struct.pack("<IQ", 4, len(SCANNET_SENSOR)),
        SCANNET_SENSOR,
        _mat4(cK),
        _mat4(),
        _mat4(dK),
        _mat4(),
        struct.pack("<ii", 2, 1),
        struct.pack("<4I", int(color_size[0]), int(color_size[1]), int(depth_size[0]), int(depth_size[1])),
        struct.pack("<f", depth_shift),
        struct.pack("<Q", len(scene)),
    ]
    for i in range(len(scene)):
        pose = np.full((4, 4), -np.inf, np.float32) if i in bad else scene.poses[i].astype(np.float32)
        color = _jpeg_bytes(resize_color(scene.colors[i], color_size))
        raw = np.clip(np.round(nearest_resize(scene.depths[i], depth_size).astype(np.float64) * depth_shift), 0, 65535)
        depth = zlib.compress(raw.astype("<u2").tobytes())
        ts = i * SCANNET_DT_US
        parts += [pose.astype("<f4").tobytes(), struct.pack("<4Q", ts, ts, len(color), len(depth)), color, depth]
    parts.append(struct.pack("<Q", 0))  # no IMU frames
    data = b"".join(parts)
    if truncate_bytes is not None:
        data = data[: int(truncate_bytes)]
    path.write_bytes(data)
    return path


# ---------------------------------------------------------------- ARKitScenes


def _slerp_pose(A: np.ndarray, B: np.ndarray, a: float) -> np.ndarray:
    qa, qb = matrix_to_quaternion(A[:3, :3]), matrix_to_quaternion(B[:3, :3])
    if qa @ qb < 0:
        qb = -qb
    angle = np.arccos(np.clip(qa @ qb, -1.0, 1.0))
    if angle < 1e-9:
        q = qa
    else:
        q = (np.sin((1 - a) * angle) * qa + np.sin(a * angle) * qb) / np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(q)
    T[:3, 3] = (1 - a) * A[:3, 3] + a * B[:3, 3]
    return T


def arkitscenes_timestamps(num_frames: int, fps: float = 10, pose_rate: float = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame times, pose times and, per frame, the index of its nearest pose (what :func:`write_arkitscenes` writes).

    Frames at ARKITSCENES_T0 + i / fps (rounded to 1 ms, as the file names are). Poses at pose_rate from two
    periods before the first frame to two after the last, each shifted by 1.1-1.9 ms (a fixed pattern), so no
    pose time equals a frame time and each frame's nearest pose is within 2 ms.
    """
    if pose_rate < fps:
        raise ValueError(f"pose_rate must be at least fps, got pose_rate={pose_rate} fps={fps}")
    t_frames = np.round(ARKITSCENES_T0 + np.arange(num_frames) / fps, 3)
    n = int(np.ceil((t_frames[-1] - t_frames[0]) * pose_rate)) + 5
    k = np.arange(n)
    t_poses = t_frames[0] + (k - 2) / pose_rate + 0.0011 + 0.0004 * ((7 * k) % 3)
    nearest = np.abs(t_poses[None, :] - t_frames[:, None]).argmin(axis=1)
    if len(set(nearest.tolist())) != num_frames:
        raise ValueError("two frames share a nearest pose; raise pose_rate")
    return t_frames, t_poses, nearest


def write_arkitscenes(scene, root: str | Path, video_id: str = "41069025", fps: float = 10, pose_rate: float = 60, *, traj_decimals: int = 8) -> Path:
    """An ARKitScenes (3dod layout) frames folder ``<root>/<video_id>_frames``; returns that folder.

    lowres_wide/<video_id>_<ts>.png colour PNG and lowres_depth/<video_id>_<ts>.png uint16 mm, both at the
    scene's size; lowres_wide_intrinsics/<video_id>_<ts>.pincam one line ``w h fx fy cx cy``; ts = f"{t:.3f}"
    from :func:`arkitscenes_timestamps`. lowres_wide.traj: one line per pose at pose_rate Hz, ``ts rx ry rz tx
    ty tz`` (ts with traj_decimals places), the axis-angle (cv2.Rodrigues) and translation of the
    world-to-camera transform in OpenCV camera axes. The pose nearest each frame is that frame's exact pose
    (its time 1-2 ms off the frame's); the others interpolate between frames (slerp, lerp).
    """
    folder = Path(root) / f"{video_id}_frames"
    for sub in ("lowres_wide", "lowres_depth", "lowres_wide_intrinsics"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    intr = scene.intrinsics
    t_frames, t_poses, nearest = arkitscenes_timestamps(len(scene), fps, pose_rate)
    for i, t in enumerate(t_frames):
        stem = f"{video_id}_{t:.3f}"
        _imwrite(folder / "lowres_wide" / f"{stem}.png", _bgr(scene.colors[i]))
        _imwrite(folder / "lowres_depth" / f"{stem}.png", depth_mm(scene.depths[i]))
        (folder / "lowres_wide_intrinsics" / f"{stem}.pincam").write_text(f"{intr.width} {intr.height} {intr.fx!r} {intr.fy!r} {intr.cx!r} {intr.cy!r}\n")
    exact = {int(k): i for i, k in enumerate(nearest)}
    lines = []
    for k, t in enumerate(t_poses):
        if k in exact:
            T = scene.poses[exact[k]]
        else:
            j = int(np.clip(np.searchsorted(t_frames, t) - 1, 0, len(t_frames) - 2))
            a = float(np.clip((t - t_frames[j]) / (t_frames[j + 1] - t_frames[j]), 0.0, 1.0))
            T = _slerp_pose(scene.poses[j], scene.poses[j + 1], a)
        W = rigid_inverse(T)
        rvec, _ = cv2.Rodrigues(W[:3, :3])
        lines.append(f"{t:.{traj_decimals}f} " + " ".join(repr(float(x)) for x in (*rvec.ravel(), *W[:3, 3])))
    (folder / "lowres_wide.traj").write_text("\n".join(lines) + "\n")
    return folder


# ---------------------------------------------------------------- registry


def _stray(scene, folder):
    return write_stray(scene, Path(folder) / "stray")


def _record3d(scene, folder):
    return write_record3d(scene, Path(folder) / "capture.r3d")


def _nerfstudio(scene, folder):
    return write_nerfstudio(scene, Path(folder) / "nerfstudio")


def _scannet(scene, folder):
    return write_scannet_sens(scene, Path(folder) / "scene0000_00.sens")


def _arkitscenes(scene, folder):
    return write_arkitscenes(scene, Path(folder) / "arkitscenes")


# name -> writer(scene, folder) -> the --scan path: each writes its default capture inside folder under its
# real-world file name (capture.r3d, scene0000_00.sens, ...), so one folder can hold all five.
CAPTURE_WRITERS = {"stray": _stray, "record3d": _record3d, "nerfstudio": _nerfstudio, "scannet": _scannet, "arkitscenes": _arkitscenes}
