"""The descriptor service: what REST and gRPC both call; transports only translate.

Data flow::

    image or cloud -> patch extraction (lcd.patches, prep thread)
                   -> micro-batcher (one per graph, asyncio)
                   -> ONNX session (one compute thread) -> unit descriptors
                   -> matching (lcd.matching) / VLAD + FAISS (submaps) -> response

Every public method validates its inputs (shape, dtype, NaN/Inf, empty, ranges)
and raises :class:`~lcd.server.errors.InvalidInput` with a message saying what was
wrong, so both transports give the same answers. ``deadline`` is an absolute
``time.monotonic()`` time or None (``settings.default_timeout_s`` from now).

Threads: the event loop parses and validates; CPU-heavy preparation (image
decoding, KD-tree patch extraction, matching) runs on one *prep* thread; ONNX
inference and FAISS run on the engine's one *compute* thread.

API (all arrays numpy; ``deadline`` last, optional)::

    await start(); await stop(timeout=None); ready; draining; card; model_name
    await describe_image_patches(patches (N,64,64,3) uint8|float32) -> (N,D)
    await describe_image(image (H,W,3) uint8 | PNG/JPEG bytes, keypoints (K,2), depth=None,
                         intrinsics=None, patch_size=None, deadline=None, depth_scale=1000.0)
                         -> (descriptors (K,D), valid (K,) bool)
    await describe_point_patches(patches (N,1024,6)) -> (N,D)
    await describe_cloud(cloud (M,6) | PLY bytes, keypoints (K,3)=None, voxel_size=None, radius=None)
                         -> (descriptors (L,D), keypoints (L,3))
    match(a (N,D), b (M,D), mutual=True, ratio=None, max_distance=None) -> (matches (L,2), distances (L,))
    await amatch(...same..., deadline=None)            # on the prep thread
    await reconstruct(descriptors (N,D), "image" | "points") -> (N,64,64,3) | (N,1024,6)
    await add_submap(id, cloud (M,6), metadata=None) -> record
    list_submaps() -> [record]; get_submap(id) -> record; await delete_submap(id)
    await search_submaps(image (H,W,3) uint8 | bytes, k=5, patch_size=None, grid_step=None)
                         -> [{"id", "score", "metadata"}]
    await localize(image, intrinsics, submap_id=None | cloud=None (M,6) | PLY, max_keypoints=None,
                   patch_size=None, ratio=None, reprojection_px=None, depth=None, depth_scale=1000.0)
                   -> {"success", "reason", "pose" (4,4) | None, "num_inliers", "uv", "xyz", "inliers", ...}
    await complete_depth(image, sparse_uv (S,2), sparse_z (S,), intrinsics, grid=None, pose=None) -> (H,W) float32
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from typing import Any, Callable, TypeVar

import cv2
import faiss
import numpy as np

from lcd.geometry import Intrinsics

from .batcher import Batcher
from .bundle import Bundle, load_bundle
from .engine import Engine
from .errors import DeadlineExceeded, InvalidInput, TooLarge, Unavailable
from .metrics import Metrics
from .settings import Settings
from .submaps import MAX_METADATA_BYTES, SubmapStore, check_id

log = logging.getLogger("lcd.server")
T = TypeVar("T")

CLOUD_CHUNK = 1024  # keypoints extracted and submitted at a time (bounds memory: 1024 x 24 KiB)


# --------------------------------------------------------------------------- decoding helpers
def decode_image(data: bytes) -> np.ndarray:
    """Encoded PNG/JPEG bytes -> (H, W, 3) uint8 RGB. Raises InvalidInput."""
    if not data:
        raise InvalidInput("image: the upload is empty")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise InvalidInput(f"image: {len(data)} bytes are not a PNG or JPEG image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_depth_png(data: bytes, depth_scale: float) -> np.ndarray:
    """16-bit PNG bytes (raw units) -> (H, W) float32 metres = raw / depth_scale. Raises InvalidInput."""
    if not data:
        raise InvalidInput("depth: the upload is empty")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InvalidInput(f"depth: {len(data)} bytes are not a PNG image")
    if img.ndim != 2 or img.dtype != np.uint16:
        raise InvalidInput(f"depth must be a single-channel 16-bit PNG, got {img.dtype} with shape {img.shape}")
    return _depth_metres(img, depth_scale)


def _depth_metres(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    if not (isinstance(depth_scale, (int, float)) and math.isfinite(depth_scale) and depth_scale > 0):
        raise InvalidInput(f"depth_scale must be a finite number > 0 (raw units per metre, e.g. 1000), got {depth_scale!r}")
    return (depth.astype(np.float32) / np.float32(depth_scale)).astype(np.float32)


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def decode_ply(data: bytes) -> np.ndarray:
    """PLY bytes (ascii or binary; vertex x, y, z and optional red, green, blue) -> (M, 6) float32.

    Colours: integer properties are divided by 255, float ones kept (must be in [0, 1]);
    without colour the cloud is grey (0.5). The vertex element must come first in
    binary files; other elements (faces) are ignored. Raises InvalidInput.
    """
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise InvalidInput("cloud: not a PLY file (no 'ply' magic / 'end_header')")
    body_start = data.index(b"\n", end) + 1 if b"\n" in data[end:] else len(data)
    header = data[:end].decode("ascii", errors="replace").splitlines()
    fmt, count, props, element, first = None, None, [], None, None
    for line in header:
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info", "ply"):
            continue
        if parts[0] == "format" and len(parts) >= 2:
            fmt = parts[1]
        elif parts[0] == "element" and len(parts) == 3:
            element = parts[1]
            first = first or element
            if element == "vertex":
                count = int(parts[2]) if parts[2].isdigit() else None
        elif parts[0] == "property" and element == "vertex":
            if len(parts) != 3 or parts[1] == "list" or parts[1] not in _PLY_TYPES:
                raise InvalidInput(f"cloud: unsupported PLY vertex property {line.strip()!r}")
            props.append((parts[2], _PLY_TYPES[parts[1]]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InvalidInput(f"cloud: unsupported PLY format {fmt!r}")
    if count is None:
        raise InvalidInput("cloud: PLY has no 'element vertex N'")
    names = [n for n, _ in props]
    if not {"x", "y", "z"} <= set(names):
        raise InvalidInput(f"cloud: PLY vertices need x, y, z properties, got {names}")
    body = data[body_start:]
    if fmt == "ascii":
        rows = body.decode("ascii", errors="replace").split("\n")[:count]
        try:
            table = np.array([r.split()[: len(props)] for r in rows], dtype=np.float64)
        except ValueError:
            raise InvalidInput("cloud: PLY ascii vertex rows are not numbers") from None
        if table.shape != (count, len(props)):
            raise InvalidInput(f"cloud: PLY declares {count} vertices with {len(props)} properties, the body has {table.shape}")
        cols = {n: table[:, i] for i, n in enumerate(names)}
        kinds = {n: t for n, t in props}
    else:
        if first != "vertex":
            raise InvalidInput("cloud: binary PLY must list the vertex element first")
        order = "<" if fmt == "binary_little_endian" else ">"
        dt = np.dtype([(n, order + t) for n, t in props])
        if len(body) < dt.itemsize * count:
            raise InvalidInput(f"cloud: PLY body has {len(body)} bytes, {count} vertices need {dt.itemsize * count}")
        rec = np.frombuffer(body, dtype=dt, count=count)
        cols = {n: rec[n].astype(np.float64) for n in names}
        kinds = {n: t for n, t in props}
    xyz = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)
    if {"red", "green", "blue"} <= set(names):
        rgb = np.stack([cols["red"], cols["green"], cols["blue"]], axis=1)
        if kinds["red"][0] in "iu":
            rgb = rgb / 255.0
    else:
        rgb = np.full((count, 3), 0.5)
    return np.concatenate([xyz, rgb], axis=1).astype(np.float32)


def intrinsics_from(value: Any, width: int, height: int) -> Intrinsics:
    """Intrinsics from an object {fx, fy, cx, cy[, width, height]}, a list [fx, fy, cx, cy] or a 3x3 matrix.

    width/height default to the image's. Raises InvalidInput.
    """
    if isinstance(value, Intrinsics):
        return value
    try:
        if isinstance(value, dict):
            unknown = set(value) - {"fx", "fy", "cx", "cy", "width", "height"}
            if unknown:
                raise InvalidInput(f"intrinsics: unknown fields {sorted(unknown)}; expected fx, fy, cx, cy (width, height)")
            return Intrinsics(float(value["fx"]), float(value["fy"]), float(value["cx"]), float(value["cy"]), int(value.get("width", width)), int(value.get("height", height)))
        arr = np.asarray(value, dtype=np.float64)
        if arr.shape == (4,):
            return Intrinsics(*map(float, arr), width, height)
        if arr.shape == (3, 3):
            return Intrinsics.from_matrix(arr, width, height)
    except InvalidInput:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise InvalidInput(f"intrinsics: {exc}") from None
    raise InvalidInput("intrinsics must be {fx, fy, cx, cy}, [fx, fy, cx, cy] or a 3x3 matrix")


# --------------------------------------------------------------------------- validation helpers
def _array(x: Any, name: str) -> np.ndarray:
    if not isinstance(x, np.ndarray):
        raise InvalidInput(f"{name} must be an array, got {type(x).__name__}")
    return x


def _shape_str(shape: tuple) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ")"


def _check_shape(x: np.ndarray, expected: tuple, name: str) -> None:
    """expected: ints or names (str) for free dimensions."""
    ok = x.ndim == len(expected) and all(isinstance(e, str) or e == s for e, s in zip(expected, x.shape))
    if not ok:
        raise InvalidInput(f"{name} must have shape {_shape_str(expected)}, got {_shape_str(x.shape)}")


def _float_array(x: np.ndarray, name: str) -> np.ndarray:
    if x.dtype.kind not in "fiu" or x.dtype == np.bool_:
        raise InvalidInput(f"{name} must be a float array, got dtype {x.dtype}")
    x = x.astype(np.float32, copy=False)
    if not np.isfinite(x).all():
        raise InvalidInput(f"{name} contains NaN or Inf")
    return x


def _nonempty(x: np.ndarray, name: str) -> None:
    if x.size == 0 or len(x) == 0:
        raise InvalidInput(f"{name} is empty (shape {_shape_str(x.shape)})")


def _positive(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise InvalidInput(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


def _int_in(value: Any, name: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
        raise InvalidInput(f"{name} must be an integer in [{lo}, {hi}], got {value!r}")
    return int(value)


def _rotation_cw(pose: Any) -> np.ndarray:
    """R_cw (3, 3) of a (4, 4) rigid camera-to-world pose: the transpose of its rotation. Raises InvalidInput."""
    pose = _float_array(_array(pose, "pose"), "pose").astype(np.float64)
    _check_shape(pose, (4, 4), "pose")
    R = pose[:3, :3]
    if np.abs(pose[3] - [0, 0, 0, 1]).max() > 1e-6 or np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) <= 0:
        raise InvalidInput("pose must be a rigid 4x4 camera-to-world transform (orthonormal rotation, det +1, last row 0 0 0 1)")
    return R.T.copy()


# --------------------------------------------------------------------------- the service
class Service:
    """The model, its batchers and the submap store, shared by REST and gRPC.

    Life cycle: ``await start()`` (load + verify the bundle, create sessions, warm
    up, open the store; ``ready`` becomes True), then the methods below, then
    ``await stop()`` (refuse new work, drain queued work, close).
    """

    def __init__(self, settings: Settings, metrics: Metrics | None = None):
        self.settings = settings
        self.metrics = metrics or Metrics()
        self.ready = False
        self.draining = False
        self.bundle: Bundle | None = None
        self.engine: Engine | None = None
        self.store: SubmapStore | None = None
        self.batchers: dict[str, Batcher] = {}
        self._prep = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lcd-prep")
        self._store_lock: asyncio.Lock | None = None

    # -- life cycle --------------------------------------------------------------------
    async def start(self) -> None:
        """Load the model and the store (off the event loop), start the batchers, warm up."""
        s = self.settings
        faiss.omp_set_num_threads(s.faiss_threads)
        cv2.setNumThreads(1)  # OpenCV runs on the prep thread only; no extra pool
        t0 = time.monotonic()
        self.bundle, self.engine, self.store = await asyncio.to_thread(self._load)
        self._store_lock = asyncio.Lock()
        for name in self.engine.sessions:
            b = Batcher(name, partial(self.engine.arun, name), s.batch_size_for(name), s.max_queue_delay_s, s.max_queue_size, self.metrics, s.retry_after_s,
                        dispatch_when_idle=s.dispatch_when_idle, max_in_flight=s.max_batches_in_flight)
            b.start()
            self.batchers[name] = b
        self.metrics.submaps.set(len(self.store))
        self.ready = True
        self.metrics.ready.set(1)
        log.info("service: %s ready in %.1f s (D=%d, %d submaps)", self.bundle.name, time.monotonic() - t0, self.bundle.descriptor_dim, len(self.store))

    def _load(self) -> tuple[Bundle, Engine, SubmapStore]:
        s = self.settings
        bundle = load_bundle(s.model_path)
        engine = Engine(bundle, s)
        if s.warmup:
            engine.warmup((1, min(16, s.max_batch_size)))
            if s.chunk_tune_s > 0:
                engine.tune_chunks(s.chunk_tune_s, max_size=s.max_batch_size)
        model_id = {"model": bundle.name, "point_encoder_sha256": bundle.graphs["point_encoder"].sha256}
        store = SubmapStore(
            s.data_dir, bundle.descriptor_dim, model_id, s.vlad_clusters, s.seed,
            ivf_threshold=s.submap_ivf_threshold, pca_dim=s.submap_pca_dim, nprobe=s.submap_nprobe,
        )
        return bundle, engine, store

    async def stop(self, timeout: float | None = None) -> None:
        """Refuse new work, finish what is queued (up to ``timeout`` s), release threads."""
        timeout = self.settings.drain_timeout_s if timeout is None else timeout
        self.ready = False
        self.draining = True
        self.metrics.ready.set(0)
        await asyncio.gather(*(b.drain(timeout) for b in self.batchers.values()))
        if self.engine is not None:
            self.engine.close()
        self._prep.shutdown(wait=True, cancel_futures=True)

    @property
    def card(self) -> dict:
        """The model card (``model.json`` of the served bundle)."""
        self._check_ready()
        return self.bundle.card

    @property
    def model_name(self) -> str:
        return self.bundle.name if self.bundle else ""

    # -- helpers -----------------------------------------------------------------------
    def _check_ready(self) -> None:
        if self.draining:
            raise Unavailable("the server is shutting down", self.settings.retry_after_s)
        if not self.ready:
            raise Unavailable("the model is still loading", self.settings.retry_after_s)

    def deadline(self, deadline: float | None) -> float:
        """Absolute deadline: the caller's, capped at max_timeout_s, or the default from now."""
        now = time.monotonic()
        if deadline is None:
            return now + self.settings.default_timeout_s
        return min(deadline, now + self.settings.max_timeout_s)

    def _begin(self, deadline: float | None) -> float:
        self._check_ready()
        d = self.deadline(deadline)
        if time.monotonic() >= d:
            raise DeadlineExceeded("deadline exceeded before the request started")
        return d

    async def _prep_run(self, fn: Callable[..., T], *args) -> T:
        """Run CPU-heavy preparation on the prep thread; library ValueErrors become InvalidInput."""
        try:
            return await asyncio.get_running_loop().run_in_executor(self._prep, fn, *args)
        except InvalidInput:
            raise
        except ValueError as exc:
            raise InvalidInput(str(exc)) from None

    def _cap(self, n: int, what: str) -> None:
        if n > self.settings.max_queue_size:
            raise TooLarge(f"{n} {what} exceed the limit of {self.settings.max_queue_size} per request")

    def _check_image_patches(self, patches: np.ndarray) -> np.ndarray:
        p = self.bundle.patch_size
        patches = _array(patches, "patches")
        _check_shape(patches, ("N", p, p, 3), "patches")
        _nonempty(patches, "patches")
        if patches.dtype == np.uint8:
            return patches.astype(np.float32) * np.float32(1.0 / 255.0)
        if patches.dtype.kind != "f":
            raise InvalidInput(f"patches must be uint8, or float32 in [0, 1]; got dtype {patches.dtype}")
        patches = _float_array(patches, "patches")
        lo, hi = float(patches.min()), float(patches.max())
        if lo < 0.0 or hi > 1.0:
            raise InvalidInput(f"float patches must lie in [0, 1], got values in [{lo:.4g}, {hi:.4g}] (uint8 data? send dtype uint8)")
        return patches

    def _check_image(self, image: np.ndarray) -> np.ndarray:
        image = _array(image, "image")
        if image.ndim != 3 or image.shape[2] != 3:
            raise InvalidInput(f"image must have shape (H, W, 3) RGB, got {_shape_str(image.shape)}")
        _nonempty(image, "image")
        if image.dtype != np.uint8:
            raise InvalidInput(f"image must be uint8 RGB, got dtype {image.dtype}")
        return image

    async def _image(self, image: np.ndarray | bytes) -> np.ndarray:
        if isinstance(image, (bytes, bytearray, memoryview)):
            image = await self._prep_run(decode_image, bytes(image))
        return self._check_image(image)

    async def _depth_image(self, depth: np.ndarray | bytes, h: int, w: int, depth_scale: float) -> np.ndarray:
        """(H, W) float32 metres from an array (metres, or uint16 / depth_scale) or 16-bit PNG bytes."""
        if isinstance(depth, (bytes, bytearray, memoryview)):
            depth = await self._prep_run(decode_depth_png, bytes(depth), depth_scale)
        depth = _array(depth, "depth")
        if depth.dtype == np.uint16:
            depth = _depth_metres(depth, depth_scale)
        depth = _float_array(depth, "depth")
        if depth.shape != (h, w):
            raise InvalidInput(f"depth must have the image's shape ({h}, {w}), got {_shape_str(depth.shape)}")
        return depth

    async def _encode(self, name: str, rows: np.ndarray, deadline: float) -> np.ndarray:
        return await self.batchers[name].submit(rows, deadline)

    # -- 2D ----------------------------------------------------------------------------
    async def describe_image_patches(self, patches: np.ndarray, deadline: float | None = None) -> np.ndarray:
        """Descriptors of image patches.

        patches: (N, 64, 64, 3) uint8, or float32 in [0, 1] (RGB, NHWC).
        Returns (N, D) float32 unit descriptors.
        """
        d = self._begin(deadline)
        patches = self._check_image_patches(patches)
        self._cap(len(patches), "patches")
        return await self._encode("patch_encoder", patches, d)

    async def describe_image(
        self,
        image: np.ndarray | bytes,
        keypoints: np.ndarray,
        depth: np.ndarray | bytes | None = None,
        intrinsics: Intrinsics | dict | list | None = None,
        patch_size: int | None = None,
        deadline: float | None = None,
        depth_scale: float = 1000.0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Descriptors of patches around image keypoints.

        Args:
            image: (H, W, 3) uint8 RGB, or encoded PNG/JPEG bytes.
            keypoints: (K, 2) pixel (x, y) = (column, row).
            depth: (H, W) float32 metres (0 = no depth), (H, W) uint16 raw units
                (/ depth_scale), or 16-bit PNG bytes; needs intrinsics. The patch
                footprint is the 0.15 m cube projected at each keypoint's depth.
            intrinsics: pinhole camera of the depth (see :func:`intrinsics_from`).
            patch_size: footprint side in pixels, instead of depth.
        Returns:
            descriptors (K, D) float32 (zero rows where invalid) and valid (K,) bool
            (False where the footprint leaves the image or the depth is missing).
        """
        d = self._begin(deadline)
        return await self._describe_image(d, image, keypoints, depth, intrinsics, patch_size, depth_scale)

    async def _describe_image(self, d: float, image, keypoints, depth, intrinsics, patch_size, depth_scale) -> tuple[np.ndarray, np.ndarray]:
        image = await self._image(image)
        h, w = image.shape[:2]
        keypoints = _float_array(_array(keypoints, "keypoints"), "keypoints")
        _check_shape(keypoints, ("K", 2), "keypoints")
        _nonempty(keypoints, "keypoints")
        self._cap(len(keypoints), "keypoints")
        if (depth is None) == (patch_size is None):
            raise InvalidInput("give either depth (with intrinsics) or patch_size to set the patch footprint")
        kp_depth = intr = None
        if depth is not None:
            if intrinsics is None:
                raise InvalidInput("depth needs intrinsics (fx, fy, cx, cy)")
            intr = intrinsics_from(intrinsics, w, h)
            depth = await self._depth_image(depth, h, w, depth_scale)
            # nearest pixel's depth; keypoints off the image get NaN (-> invalid)
            u = np.floor(keypoints[:, 0] + 0.5).astype(np.int64)
            v = np.floor(keypoints[:, 1] + 0.5).astype(np.int64)
            inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
            kp_depth = np.full(len(keypoints), np.nan)
            kp_depth[inside] = depth[v[inside], u[inside]]
        else:
            if isinstance(patch_size, bool) or not isinstance(patch_size, (int, np.integer)) or patch_size < 1:
                raise InvalidInput(f"patch_size must be an integer number of pixels >= 1, got {patch_size!r}")
        from lcd.patches import image_patches  # numpy/OpenCV domain code

        patches, valid = await self._prep_run(
            partial(image_patches, image, keypoints, kp_depth, intr, patch_size, radius=self.settings.radius, out_size=self.bundle.patch_size)
        )
        out = np.zeros((len(keypoints), self.bundle.descriptor_dim), np.float32)
        if valid.any():
            out[valid] = await self._encode("patch_encoder", patches[valid], d)
        return out, valid

    # -- 3D ----------------------------------------------------------------------------
    async def describe_point_patches(self, patches: np.ndarray, deadline: float | None = None) -> np.ndarray:
        """Descriptors of point patches.

        patches: (N, 1024, 6) float32: xyz normalised by the radius (in [-1, 1]), rgb in [0, 1].
        Returns (N, D) float32 unit descriptors.
        """
        d = self._begin(deadline)
        patches = _array(patches, "patches")
        _check_shape(patches, ("N", self.bundle.num_points, 6), "patches")
        _nonempty(patches, "patches")
        patches = _float_array(patches, "patches")
        self._cap(len(patches), "patches")
        return await self._encode("point_encoder", patches, d)

    def _check_cloud(self, cloud: np.ndarray) -> np.ndarray:
        cloud = _array(cloud, "cloud")
        _check_shape(cloud, ("M", 6), "cloud")
        _nonempty(cloud, "cloud")
        cloud = _float_array(cloud, "cloud")
        lo, hi = float(cloud[:, 3:].min()), float(cloud[:, 3:].max())
        if lo < 0.0 or hi > 1.0:
            raise InvalidInput(f"cloud rgb must lie in [0, 1], got [{lo:.4g}, {hi:.4g}] (uint8 colours? divide by 255)")
        return cloud

    async def _cloud_descriptors(self, patcher, centers: np.ndarray, radius: float, deadline: float) -> tuple[np.ndarray, np.ndarray]:
        """(K, 3) centres -> descriptors (L, D) and keypoints (L, 3) of the valid patches, in order."""
        rng = np.random.default_rng(self.settings.seed)
        descs, kps = [], []
        for s in range(0, len(centers), CLOUD_CHUNK):
            c = centers[s : s + CLOUD_CHUNK]
            patches, valid = await self._prep_run(partial(patcher.patches, c, rng, radius=radius, num_points=self.bundle.num_points))
            if valid.any():
                descs.append(await self._encode("point_encoder", patches[valid], deadline))
                kps.append(c[valid].astype(np.float32))
        if not descs:
            return np.zeros((0, self.bundle.descriptor_dim), np.float32), np.zeros((0, 3), np.float32)
        return np.concatenate(descs), np.concatenate(kps)

    async def describe_cloud(
        self,
        cloud: np.ndarray | bytes,
        keypoints: np.ndarray | None = None,
        voxel_size: float | None = None,
        radius: float | None = None,
        deadline: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Descriptors of cube patches of a cloud.

        Args:
            cloud: (M, 6) xyz metres + rgb in [0, 1], or PLY bytes (see :func:`decode_ply`).
            keypoints: (K, 3) patch centres, or None with voxel_size (one
                keypoint per occupied voxel: the centroid of its points).
            radius: half side of the cube, default 0.15 m.
        Returns:
            descriptors (L, D) float32 and keypoints (L, 3) float32 of the patches
            that hold enough points (at least 32 in the cube), in keypoint order.
        """
        d = self._begin(deadline)
        if isinstance(cloud, (bytes, bytearray, memoryview)):
            cloud = await self._prep_run(decode_ply, bytes(cloud))
        cloud = self._check_cloud(cloud)
        radius = self.settings.radius if radius is None else _positive(radius, "radius")
        if (keypoints is None) == (voxel_size is None):
            raise InvalidInput("give either keypoints (K, 3) or voxel_size")
        from lcd.patches import CloudPatcher, voxel_keypoints

        if keypoints is not None:
            keypoints = _float_array(_array(keypoints, "keypoints"), "keypoints")
            _check_shape(keypoints, ("K", 3), "keypoints")
            _nonempty(keypoints, "keypoints")
        else:
            voxel_size = _positive(voxel_size, "voxel_size")
            keypoints = await self._prep_run(voxel_keypoints, cloud, voxel_size)
        self._cap(len(keypoints), "keypoints")
        patcher = await self._prep_run(CloudPatcher, cloud)
        return await self._cloud_descriptors(patcher, np.asarray(keypoints, np.float64), radius, d)

    # -- matching / decoding -----------------------------------------------------------
    def match(
        self, a: np.ndarray, b: np.ndarray, mutual: bool = True, ratio: float | None = None, max_distance: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Nearest-neighbour matches of a (N, D) in b (M, D), on the calling thread.

        Returns matches (L, 2) int64 [i, j] and distances (L,) float32 (L2). See
        :func:`lcd.matching.match_descriptors` for mutual / ratio / max_distance.
        :meth:`amatch` is the same on the prep thread (for large sets).
        """
        self._check_ready()
        from lcd.matching import match_descriptors

        for x, name in ((a, "a"), (b, "b")):
            _check_shape(_array(x, name), ("N" if name == "a" else "M", "D"), name)
            _nonempty(x, name)
        a, b = _float_array(a, "a"), _float_array(b, "b")
        if a.shape[1] != b.shape[1]:
            raise InvalidInput(f"a and b must have the same descriptor size, got {a.shape[1]} and {b.shape[1]}")
        if ratio is not None:
            ratio = _positive(ratio, "ratio")
            if ratio > 1:
                raise InvalidInput(f"ratio must be in (0, 1], got {ratio}")
        if max_distance is not None and not (isinstance(max_distance, (int, float)) and not isinstance(max_distance, bool) and math.isfinite(max_distance) and max_distance >= 0):
            raise InvalidInput(f"max_distance must be a finite number >= 0, got {max_distance!r}")
        return match_descriptors(a, b, mutual=bool(mutual), ratio=ratio, max_distance=max_distance)

    async def amatch(
        self, a: np.ndarray, b: np.ndarray, mutual: bool = True, ratio: float | None = None, max_distance: float | None = None, deadline: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`match` on the prep thread, so large sets do not stall the event loop."""
        self._begin(deadline)
        return await self._prep_run(partial(self.match, a, b, mutual, ratio, max_distance))

    async def reconstruct(self, descriptors: np.ndarray, domain: str, deadline: float | None = None) -> np.ndarray:
        """Decode descriptors (N, D) to image patches (N, 64, 64, 3) or point patches (N, 1024, 6) float32."""
        d = self._begin(deadline)
        graphs = {"image": "patch_decoder", "points": "point_decoder"}
        if domain not in graphs:
            raise InvalidInput(f"domain must be 'image' or 'points', got {domain!r}")
        descriptors = _array(descriptors, "descriptors")
        _check_shape(descriptors, ("N", self.bundle.descriptor_dim), "descriptors")
        _nonempty(descriptors, "descriptors")
        descriptors = _float_array(descriptors, "descriptors")
        self._cap(len(descriptors), "descriptors")
        return await self._encode(graphs[domain], descriptors, d)

    # -- submaps -----------------------------------------------------------------------
    async def add_submap(self, id: str, cloud: np.ndarray, metadata: dict | None = None, deadline: float | None = None) -> dict:
        """Store a submap: point descriptors on a voxel grid of the cloud, its VLAD, indexed and persisted.

        Args:
            id: 1-128 characters of [A-Za-z0-9._-]; an existing id is replaced.
            cloud: (M, 6) xyz metres + rgb in [0, 1].
            metadata: a JSON object, stored and returned as given.
        Returns:
            the record: id, metadata, num_points, num_descriptors, voxel_size, created.
        """
        d = self._begin(deadline)
        check_id(id)
        metadata = {} if metadata is None else metadata
        if not isinstance(metadata, dict):
            raise InvalidInput(f"metadata must be a JSON object, got {type(metadata).__name__}")
        try:
            size = len(json.dumps(metadata, allow_nan=False))
        except (TypeError, ValueError) as exc:
            raise InvalidInput(f"metadata must be plain JSON: {exc}") from None
        if size > MAX_METADATA_BYTES:
            raise InvalidInput(f"metadata is {size} bytes of JSON; the limit is {MAX_METADATA_BYTES}")
        cloud = self._check_cloud(cloud)
        from lcd.patches import CloudPatcher, voxel_keypoints

        s = self.settings
        keypoints = await self._prep_run(voxel_keypoints, cloud, s.submap_voxel_size)
        if len(keypoints) > s.submap_max_keypoints:  # deterministic subsample, kept in voxel order
            pick = np.sort(np.random.default_rng(s.seed).choice(len(keypoints), s.submap_max_keypoints, replace=False))
            keypoints = keypoints[pick]
        patcher = await self._prep_run(CloudPatcher, cloud)
        descriptors, used = await self._cloud_descriptors(patcher, keypoints, s.radius, d)
        if len(descriptors) == 0:
            raise InvalidInput(f"submap {id!r}: no voxel of the cloud has enough points for a {s.radius} m patch")
        extra = {"voxel_size": s.submap_voxel_size}
        async with self._store_lock:
            if time.monotonic() >= d:
                raise DeadlineExceeded(f"deadline exceeded before submap {id!r} was stored")
            # FAISS and the file writes run on the compute thread (thread budget, one writer)
            record = await asyncio.get_running_loop().run_in_executor(
                self.engine.executor, partial(self.store.add, id, descriptors, used, metadata, len(cloud), extra)
            )
        self.metrics.submaps.set(len(self.store))
        return record

    def list_submaps(self) -> list[dict]:
        """Records of all stored submaps, sorted by id."""
        self._check_ready()
        return self.store.list()

    def submap_index(self) -> dict:
        """The store's search index: ``{"kind": "flat"|"ivf", "size", "dim", "threshold", ...}``."""
        self._check_ready()
        return self.store.index_info

    def get_submap(self, id: str) -> dict:
        """The record of one submap. Raises NotFound."""
        self._check_ready()
        return self.store.get(id)

    async def delete_submap(self, id: str) -> None:
        """Delete a submap (file and index entry). Raises NotFound."""
        self._check_ready()
        self.store.get(id)  # NotFound before taking the lock
        async with self._store_lock:
            await asyncio.get_running_loop().run_in_executor(self.engine.executor, self.store.remove, id)
        self.metrics.submaps.set(len(self.store))

    async def search_submaps(
        self, image: np.ndarray | bytes, k: int = 5, deadline: float | None = None, patch_size: int | None = None, grid_step: int | None = None
    ) -> list[dict]:
        """Submaps most similar to an image, best first.

        Image descriptors on a regular grid (``grid_step`` px, patches of
        ``patch_size`` px; settings by default) -> VLAD with the store's dictionary
        -> inner-product search. Returns [{"id", "score", "metadata"}], at most k.
        """
        d = self._begin(deadline)
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= 1000:
            raise InvalidInput(f"k must be an integer in [1, 1000], got {k!r}")
        s = self.settings
        patch_size = s.search_patch_px if patch_size is None else patch_size
        grid_step = s.search_grid_step_px if grid_step is None else grid_step
        for value, name in ((patch_size, "patch_size"), (grid_step, "grid_step")):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise InvalidInput(f"{name} must be an integer number of pixels >= 1, got {value!r}")
        image = await self._image(image)
        h, w = image.shape[:2]
        from lcd.patches import grid_keypoints

        uv = grid_keypoints(h, w, int(grid_step), margin_px=int(patch_size) // 2)
        if len(uv) == 0:
            raise InvalidInput(f"image of {w}x{h} pixels is too small for {patch_size} px patches")
        self._cap(len(uv), "grid keypoints")
        descriptors, valid = await self._describe_image(d, image, uv, None, None, int(patch_size), 1000.0)
        descriptors = descriptors[valid]
        async with self._store_lock:
            return await asyncio.get_running_loop().run_in_executor(self.engine.executor, self.store.search, descriptors, int(k))

    # -- localization and depth completion ---------------------------------------------
    def _expire(self, deadline: float, what: str) -> None:
        if time.monotonic() >= deadline:
            raise DeadlineExceeded(f"deadline exceeded {what}")

    def _camera(self, intrinsics: Any, width: int, height: int) -> Intrinsics:
        if intrinsics is None:
            raise InvalidInput("intrinsics {fx, fy, cx, cy} of the image are required")
        intr = intrinsics_from(intrinsics, width, height)
        if (intr.width, intr.height) != (width, height):
            raise InvalidInput(f"intrinsics are for a {intr.width}x{intr.height} image, the image is {width}x{height}")
        return intr

    async def _map_points(self, submap_id: str | None, cloud: np.ndarray | bytes | None, deadline: float) -> tuple[np.ndarray, np.ndarray]:
        """The 3D side of a localization: descriptors (P, D) and keypoints (P, 3) of a stored
        submap, or of a cloud described on the submap voxel grid (as :meth:`add_submap` does)."""
        if submap_id is not None:
            return await self._prep_run(self.store.arrays, submap_id)
        if isinstance(cloud, (bytes, bytearray, memoryview)):
            cloud = await self._prep_run(decode_ply, bytes(cloud))
        cloud = self._check_cloud(cloud)
        from lcd.patches import CloudPatcher, voxel_keypoints

        s = self.settings
        keypoints = await self._prep_run(voxel_keypoints, cloud, s.submap_voxel_size)
        if len(keypoints) > s.submap_max_keypoints:  # the same seeded subsample as a stored submap
            pick = np.sort(np.random.default_rng(s.seed).choice(len(keypoints), s.submap_max_keypoints, replace=False))
            keypoints = keypoints[pick]
        patcher = await self._prep_run(CloudPatcher, cloud)
        return await self._cloud_descriptors(patcher, keypoints, s.radius, deadline)

    async def localize(
        self,
        image: np.ndarray | bytes,
        intrinsics: Intrinsics | dict | list | None,
        submap_id: str | None = None,
        cloud: np.ndarray | bytes | None = None,
        max_keypoints: int | None = None,
        patch_size: int | None = None,
        ratio: float | None = None,
        reprojection_px: float | None = None,
        depth: np.ndarray | bytes | None = None,
        depth_scale: float = 1000.0,
        deadline: float | None = None,
    ) -> dict:
        """The camera pose of an image in a 3D map: 2D-3D descriptor matches + PnP RANSAC.

        Args:
            image: (H, W, 3) uint8 RGB, or PNG/JPEG bytes.
            intrinsics: its pinhole camera (see :func:`intrinsics_from`).
            submap_id: a stored submap (its voxel-grid descriptors and keypoints), or
            cloud: (M, 6) xyz metres + rgb in [0, 1] or PLY bytes, described on the submap grid.
            max_keypoints: SIFT keypoints of the image (``settings.localize_keypoints``).
            patch_size: 2D patch footprint in px (``settings.localize_patch_px``); with
                ``depth`` ((H, W) metres, uint16 / depth_scale, or 16-bit PNG) the footprint
                is the 0.15 m cube at each keypoint's depth instead.
            ratio: Lowe's ratio of the mutual nearest-neighbour matches (``settings.localize_ratio``).
            reprojection_px: RANSAC inlier threshold (``settings.localize_reprojection_px``).
        Returns:
            {"success" bool, "reason" str ("ok" on success), "pose" (4, 4) float64 camera-to-world
            in the map's frame or None, "num_keypoints" (2D descriptors), "num_points" (3D
            descriptors), "num_matches" M, "num_inliers", "uv" (M, 2) float32 matched pixels,
            "xyz" (M, 3) float32 matched map points, "inliers" (M,) bool}. A pose that cannot
            be found is success=False with a reason, not an error.
        """
        d = self._begin(deadline)
        s = self.settings
        max_keypoints = _int_in(s.localize_keypoints if max_keypoints is None else max_keypoints, "max_keypoints", 1, s.localize_max_keypoints)
        ratio = s.localize_ratio if ratio is None else _positive(ratio, "ratio")
        if ratio > 1:
            raise InvalidInput(f"ratio must be in (0, 1], got {ratio}")
        reprojection_px = s.localize_reprojection_px if reprojection_px is None else _positive(reprojection_px, "reprojection_px")
        if depth is not None and patch_size is not None:
            raise InvalidInput("give depth or patch_size for the 2D patch footprint, not both")
        if depth is None:
            patch_size = _int_in(s.localize_patch_px if patch_size is None else patch_size, "patch_size", 1, 100_000)
        if (submap_id is None) == (cloud is None):
            raise InvalidInput("give exactly one of submap_id (a stored submap) or cloud (M, 6) / PLY to localize against")
        image = await self._image(image)
        h, w = image.shape[:2]
        intr = self._camera(intrinsics, w, h)
        if depth is not None:  # checked before any work, whether or not a keypoint needs it
            depth = await self._depth_image(depth, h, w, depth_scale)
        if submap_id is not None:
            check_id(submap_id)
            self.store.get(submap_id)  # an unknown id is 404 before the image is described

        from lcd.localize import detect_keypoints, localize

        # fixed footprints keep the keypoints half a patch from the border, or most patches would be cut off
        margin = int(patch_size) // 2 if depth is None else 0
        uv = await self._prep_run(partial(detect_keypoints, image, max_keypoints=max_keypoints, margin_px=margin))
        uv = np.asarray(uv, np.float32).reshape(-1, 2)
        self._expire(d, "while detecting keypoints")
        desc3d, xyz = await self._map_points(submap_id, cloud, d)
        desc2d = np.zeros((0, self.bundle.descriptor_dim), np.float32)
        if len(uv):
            desc2d, valid = await self._describe_image(d, image, uv, depth, intr, None if depth is not None else patch_size, depth_scale)
            desc2d, uv = desc2d[valid], uv[valid]
        result = {"success": False, "reason": "", "pose": None, "num_keypoints": int(len(uv)), "num_points": int(len(desc3d)),
                  "num_matches": 0, "num_inliers": 0, "uv": np.zeros((0, 2), np.float32), "xyz": np.zeros((0, 3), np.float32), "inliers": np.zeros(0, bool)}
        if len(uv) == 0:
            result["reason"] = "no keypoint of the image could be described (a featureless image, or every patch leaves it)"
            return result
        if len(desc3d) == 0:
            result["reason"] = "no point of the map could be described (no voxel holds enough points for a patch)"
            return result
        self._expire(d, "before matching")
        loc = await self._prep_run(
            partial(localize, desc2d, uv, desc3d, xyz, intr, ratio=ratio, mutual=True, reprojection_px=reprojection_px,
                    iterations=s.localize_iterations, min_inliers=s.localize_min_inliers, seed=s.seed)
        )
        matches = np.asarray(loc.matches, np.int64).reshape(-1, 2)
        inliers = np.asarray(loc.inliers, bool).reshape(-1)
        result.update(
            success=bool(loc.success), reason=str(loc.reason),
            pose=None if loc.T_wc is None or not loc.success else np.asarray(loc.T_wc, np.float64),
            num_matches=int(len(matches)), num_inliers=int(loc.num_inliers),
            uv=uv[matches[:, 0]].astype(np.float32), xyz=np.asarray(xyz, np.float32)[matches[:, 1]], inliers=inliers,
        )
        return result

    async def complete_depth(
        self,
        image: np.ndarray | bytes,
        sparse_uv: np.ndarray,
        sparse_z: np.ndarray,
        intrinsics: Intrinsics | dict | list | None,
        grid: int | None = None,
        pose: np.ndarray | None = None,
        deadline: float | None = None,
    ) -> np.ndarray:
        """Dense depth from an image and sparse depth samples, through the model's 3D decoder.

        Image patches on a grid x grid partition of the image, each centre moved onto its
        nearest sample (footprint: the 0.15 m cube at that sample's depth) -> patch encoder ->
        point decoder -> decoded point patches placed at their centre's depth and projected
        with a z-buffer, small holes filled, the samples' own pixels set to their depth
        (:mod:`lcd.depth`). The decoded patches are in map axes: ``pose`` (4, 4)
        camera-to-world turns them into the camera's (identity when absent).

        Args:
            image: (H, W, 3) uint8 RGB, or PNG/JPEG bytes.
            sparse_uv: (S, 2) pixel (x, y) of the samples, inside the image.
            sparse_z: (S,) metres > 0.
            intrinsics: the image's pinhole camera.
            grid: grid x grid patches (``settings.depth_grid``, at most ``settings.depth_max_grid``
                and grid * grid <= ``settings.max_queue_size``).
        Returns:
            (H, W) float32 metres, 0 where unknown.
        """
        d = self._begin(deadline)
        s = self.settings
        grid = _int_in(s.depth_grid if grid is None else grid, "grid", 1, s.depth_max_grid)
        image = await self._image(image)
        h, w = image.shape[:2]
        intr = self._camera(intrinsics, w, h)
        sparse_uv = _float_array(_array(sparse_uv, "sparse_uv"), "sparse_uv")
        _check_shape(sparse_uv, ("S", 2), "sparse_uv")
        _nonempty(sparse_uv, "sparse_uv")
        if len(sparse_uv) > s.depth_max_samples:
            raise TooLarge(f"{len(sparse_uv)} depth samples exceed the limit of {s.depth_max_samples} per request")
        sparse_z = _float_array(_array(sparse_z, "sparse_z"), "sparse_z")
        if sparse_z.shape != (len(sparse_uv),):
            raise InvalidInput(f"sparse_z must have shape ({len(sparse_uv)},) like sparse_uv, got {_shape_str(sparse_z.shape)}")
        if float(sparse_z.min()) <= 0:
            raise InvalidInput(f"sparse_z must be depths in metres > 0, got a minimum of {float(sparse_z.min()):.4g}")
        outside = (sparse_uv[:, 0] < -0.5) | (sparse_uv[:, 0] >= w - 0.5) | (sparse_uv[:, 1] < -0.5) | (sparse_uv[:, 1] >= h - 0.5)
        if outside.any():
            i = int(np.flatnonzero(outside)[0])
            raise InvalidInput(f"sparse_uv must lie inside the {w}x{h} image; {int(outside.sum())} do not, e.g. #{i} at {sparse_uv[i].tolist()}")
        R_cw = None if pose is None else _rotation_cw(pose)
        self._cap(grid * grid, f"depth patches (grid {grid} x {grid})")
        from lcd.depth import assemble_depth, plan_depth_patches

        plan = await self._prep_run(
            partial(plan_depth_patches, image, sparse_uv, sparse_z, intr, grid=grid, radius=s.radius, out_size=self.bundle.patch_size)
        )
        valid = np.asarray(plan.valid, bool)
        self._cap(int(valid.sum()), "depth patches")
        clouds = np.zeros((len(valid), self.bundle.num_points, 6), np.float32)
        if valid.any():
            descriptors = await self._encode("patch_encoder", np.asarray(plan.patches, np.float32)[valid], d)
            clouds[valid] = await self._encode("point_decoder", descriptors, d)
        self._expire(d, "before the depth was assembled")
        # the samples are measurements: their pixels keep the given depth
        dense = await self._prep_run(partial(assemble_depth, plan, clouds, intr, h, w, radius=s.radius, R_cw=R_cw, sparse_uv=sparse_uv, sparse_z=sparse_z))
        return np.asarray(dense, np.float32)
