"""The descriptor service: what REST and gRPC both call; transports only translate.

Data flow::

    image or cloud -> checks (lcd.checks, limits) -> pipeline on a prep thread
                   (lcd.describe / lcd.localize / lcd.depth: patch extraction, matching)
                   -> encode(graph, rows) -> micro-batcher (one per graph, asyncio)
                   -> ONNX session (one compute thread) -> unit descriptors
                   -> VLAD + FAISS (the submap store) -> response

The pipelines are domain functions (numpy in, numpy out, an ``encode`` callable);
this class owns only what a service owns: deadlines, limits, the batchers, the prep
executor, the submap store and the life cycle. Every argument left None takes its
default from the settings (or the bundle: the cube radius is the model's own).

Threads: the event loop parses and checks; preparation (decoding, patch extraction,
matching, the pipelines) runs on ``settings.prep_threads`` prep threads, at most
``settings.max_prep_queue`` jobs at once (503 beyond); ONNX inference and FAISS searches
run on the engine's compute threads; store writes (file fsyncs, database round trips) on
one store thread of their own, one at a time. A pipeline's ``encode`` submits to the batchers
from its prep thread (:class:`Job`), so cutting chunk k + 1 overlaps encoding chunk
k. Each job checks its deadline and its caller's cancellation before every chunk; a
caller that goes away (REST disconnect, gRPC cancel) drops its queued rows.

``deadline`` is an absolute ``time.monotonic()`` time or None (``default_timeout_s``
from now); a deadline error says how long the request took and where the time went.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from typing import Any, Callable, TypeVar

import cv2
import faiss
import numpy as np

from lcd import checks, codec
from lcd.bundle import Bundle, ModelSpec, load_bundle
from lcd.describe import check_axes, describe_cloud, describe_grid, describe_image, describe_map, grid_size
from lcd.depth import check_samples, complete_depth
from lcd.errors import DeadlineExceeded, InvalidInput, NotFound, ServiceError, Unavailable
from lcd.maps import Keyframe, build_submap, decode_keyframes, keyframe_views, stored_fields, subsample
from lcd.matching import match_descriptors
from lcd.relocalize import MapLocalization, check_map_source, localize_in_cloud, localize_in_map, relocalize
from lcd.rgbd import MapCache, check_depth

from . import defaults
from .batcher import Batcher
from .jobs import Job
from .engine import Engine
from .settings import Settings, keys_of
from .submaps import DEFAULT_SITE, MAX_METADATA_BYTES, Sites, SubmapStore, check_id, check_site, open_sites
from .telemetry import Metrics

log = logging.getLogger("lcd.server")
T = TypeVar("T")

Image = np.ndarray | bytes  # (H, W, 3) uint8 RGB or encoded PNG / JPEG


class Service:
    """The model, its batchers and the submap store, shared by REST and gRPC.

    Life cycle: ``await start()`` (load + verify the bundle, create sessions, warm up,
    open the store; ``ready`` becomes True), then the methods below, then ``await
    stop()`` (refuse new work, drain queued work, close).
    """

    def __init__(self, settings: Settings, metrics: Metrics | None = None):
        self.settings = settings
        self.metrics = metrics or Metrics()
        self.keys = keys_of(settings)  # the API keys both transports check; reloaded on SIGHUP (lcd.server.auth)
        self.ready = False
        self.draining = False
        self.bundle: Bundle | None = None
        self.spec: ModelSpec | None = None
        self.engine: Engine | None = None
        self.sites: Sites | None = None  # the submap store's sites, each its own index (lcd.server.submaps.sites)
        self.batchers: dict[str, Batcher] = {}
        self._prep = ThreadPoolExecutor(max_workers=settings.prep_threads, thread_name_prefix="lcd-prep")
        self._store_io = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lcd-store")  # store writes: file fsyncs, database round trips
        self._site_io = ThreadPoolExecutor(max_workers=2, thread_name_prefix="lcd-site")  # loading a site's index from the store
        self._prep_jobs = 0
        self._store_lock: asyncio.Lock | None = None
        self.track_sessions: set = set()  # open tracking sessions (lcd.server.tracking)
        self.map_cache = MapCache(settings.registration_cache_mb << 20)  # prepared submap clouds of RGB-D registration
        self.in_flight = 0  # requests the transports are serving (see track)
        self._idle: asyncio.Event | None = None

    # -- life cycle --------------------------------------------------------------------
    async def start(self) -> None:
        """Load the model and the store (off the event loop), start the batchers, warm up."""
        s = self.settings
        faiss.omp_set_num_threads(s.faiss_threads)
        cv2.setNumThreads(1)  # OpenCV runs on the prep threads; no extra pool
        t0 = time.monotonic()
        self.bundle, self.engine, self.sites = await asyncio.to_thread(self._load)
        self.spec = self.bundle.spec
        self._store_lock = asyncio.Lock()
        for name in self.engine.sessions:
            b = Batcher(name, partial(self.engine.arun, name), s.batch_size_for(name), s.max_queue_delay_s, s.max_queue_size, self.metrics, s.retry_after_s,
                        dispatch_when_idle=s.dispatch_when_idle, max_in_flight=s.max_batches_in_flight)  # fmt: skip
            b.start()
            self.batchers[name] = b
        self.metrics.submaps.set_function(self.sites.total)  # every site's; replicas see each other's writes
        self.metrics.sites_loaded.set_function(lambda: len(self.sites.in_memory))
        self.metrics.index_memory.set_function(lambda: self.sites.memory_bytes)
        self.metrics.registration_cache.set_function(lambda: len(self.map_cache))
        self.ready = True
        self.metrics.ready.set(1)
        log.info("service: %s ready in %.1f s (D=%d, %d submaps in %d sites)", self.bundle.name, time.monotonic() - t0, self.bundle.descriptor_dim,
                 self.sites.total(), len(self.sites.shared.counts))  # fmt: skip
        if s.registration_warm and s.registration_cache_mb > 0:
            self._prep.submit(self._warm_clouds)

    def _warm_clouds(self) -> None:
        """On a prep thread after start: the stored clouds of the sites in memory into the registration cache
        (:meth:`lcd.rgbd.MapCache.warm`), newest submap first."""
        def load(store: SubmapStore, id: str) -> np.ndarray | None:
            try:
                return store.cloud(id)
            except (NotFound, ServiceError):  # deleted since, or the database is away: a query will prepare it
                return None

        t0 = time.monotonic()
        stores = [st for st in map(self.sites.loaded, self.sites.in_memory) if st is not None]
        records = sorted(((st, r) for st in stores for r in st.list() if r.get("cloud")), key=lambda sr: sr[1].get("created", ""), reverse=True)
        done = self.map_cache.warm((partial(load, st, r["id"]) for st, r in records), defaults.localize(self.settings)["registration"], lambda: self.draining)
        if done:
            log.info("service: prepared %d submap clouds for registration in %.1f s", done, time.monotonic() - t0)

    def _load(self) -> tuple[Bundle, Engine, Sites]:
        s = self.settings
        bundle = load_bundle(s.model_path)
        engine = Engine(bundle, s)
        if s.warmup:
            engine.warmup((1, min(16, s.max_batch_size)))
            if s.chunk_tune_s > 0:
                engine.tune_chunks(s.chunk_tune_s, max_size=s.max_batch_size)
        model_id = {"model": bundle.name, "point_encoder_sha256": bundle.graphs["point_encoder"].sha256}
        sites = open_sites(s, bundle.descriptor_dim, model_id, bundle.vocabulary)
        return bundle, engine, sites

    def begin_drain(self) -> None:
        """Readiness off, new requests refused (503 / UNAVAILABLE); admitted ones run on, their batches cut at once."""
        self.ready = False
        self.draining = True
        self.metrics.ready.set(0)
        for b in self.batchers.values():
            b.hurry()
        for session in list(self.track_sessions):
            session.drain()  # a stream has no end of its own: it ends after its current frame

    async def stop(self, timeout: float | None = None) -> None:
        """Refuse new work, finish what is queued (up to ``timeout`` s), release threads."""
        timeout = self.settings.drain_timeout_s if timeout is None else timeout
        self.ready = False
        self.draining = True
        self.metrics.ready.set(0)
        await asyncio.gather(*(b.drain(timeout) for b in self.batchers.values()))
        self._store_io.shutdown(wait=True)
        self._site_io.shutdown(wait=True, cancel_futures=True)
        if self.sites is not None:
            await asyncio.to_thread(self.sites.close, timeout)
        if self.engine is not None:
            self.engine.close()
        self._prep.shutdown(wait=True, cancel_futures=True)

    @contextlib.contextmanager
    def track(self):
        """Count one request as in flight while the block runs (the transports wrap every call in it)."""
        if self._idle is None:
            self._idle = asyncio.Event()
        self.in_flight += 1
        self._idle.clear()
        try:
            yield
        finally:
            self.in_flight -= 1
            if self.in_flight == 0:
                self._idle.set()

    async def wait_idle(self, timeout: float) -> bool:
        """Wait until no request is in flight (at most ``timeout`` s); True when none is."""
        if self.in_flight == 0:
            return True
        try:
            await asyncio.wait_for(self._idle.wait(), timeout)
        except TimeoutError:
            return False
        return True

    @property
    def card(self) -> dict:
        """The model card (``model.json`` of the served bundle)."""
        self._check_ready()
        return self.bundle.card

    @property
    def model_name(self) -> str:
        return self.bundle.name if self.bundle else ""

    # -- deadlines, limits, the prep executor ------------------------------------------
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

    def limit(self, value: int | float, cap: int | float, what: str, setting: str, note: str = "") -> None:
        """:func:`lcd.checks.at_most`, counted in ``lcd_limit_rejections_total{limit=setting}`` when it refuses."""
        if value > cap:
            self.metrics.limit_rejections.labels(setting).inc()
            checks.at_most(value, cap, what, setting, note)

    async def _prep_run(self, fn: Callable[..., T], *args, job: Job | None = None, **kwargs) -> T:
        """Run ``fn`` on a prep thread; refused with 503 when ``max_prep_queue`` jobs are queued or running."""
        if self._prep_jobs >= self.settings.max_prep_queue:
            self.metrics.limit_rejections.labels("max_prep_queue").inc()
            raise Unavailable(f"the preparation queue is full ({self._prep_jobs} jobs); retry later", self.settings.retry_after_s)
        self._prep_jobs += 1
        self.metrics.prep_queue.set(self._prep_jobs)

        def run() -> T:
            if job is not None:
                job.started = time.monotonic()
                job.check("while waiting for a prep thread")
            return fn(*args, **kwargs)

        try:
            return await asyncio.get_running_loop().run_in_executor(self._prep, run)
        except asyncio.CancelledError:
            if job is not None:
                job.cancel()
            raise
        except ServiceError:
            raise
        except ValueError as exc:  # a library's own check
            raise InvalidInput(str(exc)) from None
        finally:
            self._prep_jobs -= 1
            self.metrics.prep_queue.set(self._prep_jobs)

    async def _pipeline(self, deadline: float, fn: Callable[..., T], *args, spec: ModelSpec | None = None, **kwargs) -> T:
        """``fn(encode, spec, *args, **kwargs)`` on a prep thread, ``encode`` bridged into the batchers."""
        job = Job(self, asyncio.get_running_loop(), deadline, time.monotonic())
        try:
            return await self._prep_run(fn, job, spec or self.spec, *args, job=job, **kwargs)
        except DeadlineExceeded as exc:
            if "in all" not in exc.message:  # the batcher's own message: say where the whole request's time went
                exc.message = job.expired("in the inference queue") + f" ({exc.message})"
                exc.args = (exc.message,)
            raise

    async def _encode(self, graph: str, rows: np.ndarray, deadline: float) -> np.ndarray:
        return await self.batchers[graph].submit(rows, deadline)

    def check_rows(self, rows: int, what: str = "rows") -> None:
        """TooLarge when one request would run more than ``max_keypoints`` rows through a graph."""
        self.limit(rows, self.settings.max_keypoints, f"{rows} {what}", "max_keypoints")

    async def run_graph(self, graph: str, rows: np.ndarray, deadline: float | None = None, name: str = "input") -> np.ndarray:
        """One graph of the bundle on (N, ...) float32 rows, through its batcher (the Open Inference Protocol's call).

        rows: the graph's input item shape (``ModelSpec.item_shapes``), finite (checked here, once; ``name``
        is what the error calls them); N is bounded by ``max_keypoints``. Returns (N, ...) float32 in the
        output item shape.
        """
        d = self._begin(deadline)
        item_in, _ = self.spec.item_shapes()[graph]
        rows = checks.array(rows, name, ("N", *item_in))
        self.check_rows(len(rows))
        return await self._encode(graph, rows, d)

    # -- inputs ------------------------------------------------------------------------
    async def _image(self, image: Image, name: str = "image") -> np.ndarray:
        """:func:`lcd.codec.image_input`; encoded bytes are decoded on a prep thread."""
        run = partial(codec.image_input, image, name, self.settings.max_image_pixels, self.limit)
        return await self._prep_run(run) if isinstance(image, codec.ENCODED) else run()

    async def _depth(self, depth: np.ndarray | bytes, h: int, w: int, depth_scale: float | None) -> np.ndarray:
        """:func:`lcd.codec.depth_input`: (H, W) float32 metres; a 16-bit PNG is decoded on a prep thread."""
        run = partial(codec.depth_input, depth, h, w, depth_scale, self.settings.max_image_pixels)
        return await self._prep_run(run) if isinstance(depth, codec.ENCODED) else run()

    async def _cloud(self, cloud: np.ndarray | bytes, name: str = "cloud") -> np.ndarray:
        if isinstance(cloud, (bytes, bytearray, memoryview)):
            cloud = await self._prep_run(codec.decode_ply, bytes(cloud), name, self.settings.max_cloud_points)
        cloud = checks.cloud(cloud, name, dtype="float")
        self.limit(len(cloud), self.settings.max_cloud_points, f"{name}: {len(cloud)} points", "max_cloud_points")
        return cloud

    def _keypoints(self, keypoints: Any, cols: int) -> np.ndarray:
        keypoints = checks.array(keypoints, "keypoints", ("K", cols))
        self.limit(len(keypoints), self.settings.max_keypoints, f"{len(keypoints)} keypoints", "max_keypoints")
        return keypoints

    def _radius_spec(self, radius: float | None) -> ModelSpec:
        if radius is None:
            return self.spec
        r = checks.positive(radius, "radius")
        f = self.settings.max_radius_factor
        self.limit(r, f * self.spec.radius, f"radius {r:g} m", "max_radius_factor", f" m, {f:g} x the model's radius of {self.spec.radius:g} m")
        return dataclasses.replace(self.spec, radius=r)

    # -- 2D ----------------------------------------------------------------------------
    async def describe_image_patches(self, patches: np.ndarray, deadline: float | None = None) -> np.ndarray:
        """Descriptors of image patches: (N, P, P, 3) uint8, or float32 in [0, 1] -> (N, D) float32."""
        d = self._begin(deadline)
        patches = checks.unit_patches(patches, "patches", self.spec.patch_size)
        self.limit(len(patches), self.settings.max_keypoints, f"{len(patches)} patches", "max_keypoints")
        return await self._encode("patch_encoder", patches, d)

    async def describe_image(
        self, image: Image, keypoints: np.ndarray, depth: np.ndarray | bytes | None = None, intrinsics: Any = None,
        patch_size: int | None = None, depth_scale: float | None = None, deadline: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Descriptors of patches around image keypoints (:func:`lcd.describe.describe_image`).

        image: (H, W, 3) uint8 RGB or PNG/JPEG bytes; keypoints: (K, 2) pixel (x, y); the
        footprint: ``depth`` ((H, W) float32 metres, uint16 raw / depth_scale, or 16-bit PNG)
        with ``intrinsics``, or ``patch_size`` pixels.
        Returns descriptors (K, D) float32 (zero rows where invalid) and valid (K,) bool.
        """
        d = self._begin(deadline)
        keypoints = self._keypoints(keypoints, 2)
        checks.exactly_one(depth=depth, patch_size=patch_size)
        if patch_size is not None:
            checks.integer(patch_size, "patch_size", 1, self.settings.max_patch_px)
        image = await self._image(image)
        h, w = image.shape[:2]
        intr = None
        if depth is not None:
            intr = codec.intrinsics(intrinsics, w, h) if intrinsics is not None else None
            if intr is None:
                raise InvalidInput("depth needs intrinsics (fx, fy, cx, cy)")
            depth = await self._depth(depth, h, w, depth_scale)
        return await self._pipeline(d, describe_image, image, keypoints, depth=depth, intrinsics=intr, patch_size=patch_size)

    # -- 3D ----------------------------------------------------------------------------
    async def describe_point_patches(self, patches: np.ndarray, deadline: float | None = None) -> np.ndarray:
        """Descriptors of point patches (N, NP, 6) float32 (xyz / radius in [-1, 1], rgb in [0, 1]) -> (N, D)."""
        d = self._begin(deadline)
        patches = checks.array(patches, "patches", ("N", self.spec.num_points, 6))
        self.limit(len(patches), self.settings.max_keypoints, f"{len(patches)} patches", "max_keypoints")
        return await self._encode("point_encoder", patches, d)

    async def describe_cloud(
        self, cloud: np.ndarray | bytes, keypoints: np.ndarray | None = None, voxel_size: float | None = None,
        radius: float | None = None, axes: Any = None, deadline: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """Descriptors of cube patches of a cloud (:func:`lcd.describe.describe_cloud`).

        cloud: (M, 6) xyz metres + rgb in [0, 1], or PLY bytes; keypoints (K, 3) or
        voxel_size (m); radius: the cube half side (default: the model's); axes: the patch
        axes in the cloud's frame, a (3, 3) rotation or (4, 4) camera-to-cloud pose (default:
        the cloud's own axes).
        Returns descriptors (K, D) float32 (zero rows where invalid), keypoints (K, 3)
        float32 and valid (K,) bool: one row per keypoint.
        """
        d = self._begin(deadline)
        checks.exactly_one(keypoints=keypoints, voxel_size=voxel_size)
        spec = self._radius_spec(radius)
        axes = check_axes(axes)
        if keypoints is not None:
            keypoints = self._keypoints(keypoints, 3)
        else:
            voxel_size = checks.positive(voxel_size, "voxel_size")
        cloud = await self._cloud(cloud)
        if keypoints is None:  # the voxel keypoints are known only now: cap them before any patch is cut
            from lcd.patches import voxel_keypoints

            keypoints = await self._prep_run(voxel_keypoints, cloud, voxel_size)
            self.limit(len(keypoints), self.settings.max_keypoints, f"{len(keypoints)} voxel keypoints (voxel_size {voxel_size} m)", "max_keypoints")
        return await self._pipeline(d, describe_cloud, cloud, keypoints, axes=axes, seed=self.settings.seed, max_patch_points=self.settings.max_patch_points, spec=spec)

    # -- matching / decoding -----------------------------------------------------------
    async def amatch(
        self, a: np.ndarray, b: np.ndarray, mutual: bool | None = None, ratio: float | None = None, max_distance: float | None = None,
        deadline: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Nearest-neighbour matches of a (N, D) in b (M, D) on a prep thread (:func:`lcd.matching.match_descriptors`).

        Returns matches (L, 2) int64 [i, j] and distances (L,) float32; refused (413) when
        N x M exceeds ``max_match_pairs``.
        """
        d = self._begin(deadline)
        a = checks.array(a, "a", ("N", "D"))
        b = checks.array(b, "b", ("M", "D"))
        self.limit(len(a) * len(b), self.settings.max_match_pairs, f"{len(a)} x {len(b)} descriptor pairs", "max_match_pairs")
        job = Job(self, asyncio.get_running_loop(), d, time.monotonic())
        mutual = True if mutual is None else bool(mutual)
        return await self._prep_run(match_descriptors, a, b, mutual, ratio, max_distance, job.check, job=job)

    async def reconstruct(self, descriptors: np.ndarray, domain: str, deadline: float | None = None) -> np.ndarray:
        """Decode descriptors (N, D) to image patches (N, P, P, 3) or point patches (N, NP, 6) float32."""
        d = self._begin(deadline)
        graph = {"image": "patch_decoder", "points": "point_decoder"}[checks.one_of(domain, "domain", ("image", "points"))]
        descriptors = checks.array(descriptors, "descriptors", ("N", self.spec.descriptor_dim))
        self.limit(len(descriptors), self.settings.max_keypoints, f"{len(descriptors)} descriptors", "max_keypoints")
        return await self._encode(graph, descriptors, d)

    # -- sites -------------------------------------------------------------------------
    async def site(self, site: str | None = None) -> SubmapStore:
        """The submaps of one site (None or "": ``default``), its index loaded from the store on a site thread if it
        is not in memory. Raises InvalidInput for a bad name."""
        site = check_site(site)
        store = self.sites.loaded(site)
        if store is None:
            store = await asyncio.get_running_loop().run_in_executor(self._site_io, self.sites.get, site)
        return store

    async def list_sites(self, allowed: frozenset[str] | None = None) -> list[dict]:
        """The sites that hold submaps, [{"site", "submaps", "loaded"}] by name; ``allowed``: only these (a key's sites;
        None: all)."""
        self._check_ready()
        counts = await asyncio.get_running_loop().run_in_executor(self._site_io, self.sites.counts)
        loaded = set(self.sites.in_memory)
        return [{"site": k, "submaps": n, "loaded": k in loaded} for k, n in counts.items() if allowed is None or k in allowed]

    async def delete_site(self, site: str, confirm: str | None) -> int:
        """Delete every submap of a site; ``confirm`` must repeat the site's name. Returns how many were deleted."""
        self._check_ready()
        site = check_site(site)
        if confirm != site:
            raise InvalidInput(f"deleting site {site!r} removes all of its submaps: repeat its name as confirm={site!r}")
        async with self._store_lock:
            return await asyncio.get_running_loop().run_in_executor(self._store_io, self.sites.drop, site)

    # -- submaps -----------------------------------------------------------------------
    async def add_submap(
        self, id: str, cloud: np.ndarray | bytes | None = None, metadata: dict | None = None, axes: Any = None, deadline: float | None = None,
        keyframes: list[dict] | None = None, writer: str | None = None, site: str | None = None,
    ) -> dict:  # fmt: skip
        """Store a submap: point descriptors on a voxel grid of the cloud (in ``axes``), its VLAD, indexed and persisted.

        id: 1-128 characters of [A-Za-z0-9._-]; an existing id is replaced. The map is a
        ``cloud`` ((M, 6) or PLY bytes) or ``keyframes``: dicts {color (PNG/JPEG bytes or
        (H, W, 3) uint8), depth (16-bit PNG bytes, (H, W) uint16 raw or float32 metres), pose
        (4, 4) camera-to-world, intrinsics, depth_scale}, fused into the cloud, their SIFT
        features lifted to 3D and stored beside the descriptors (:func:`lcd.maps.build_submap`).
        writer: the fingerprint of the key that writes it (:func:`lcd.server.auth.fingerprint`), kept in the
        record as ``written_by`` (both stores; in PostgreSQL in the row's record). site: the site it goes to (``default``).
        Returns the record: id, site, metadata, num_points, num_descriptors, voxel_size, created (+ keyframes, features, written_by).
        """
        d = self._begin(deadline)
        check_id(id)
        site = check_site(site)
        metadata = checks.json_object(metadata, "metadata", MAX_METADATA_BYTES)
        checks.exactly_one(cloud=cloud, keyframes=keyframes)
        axes = check_axes(axes)
        if keyframes is not None and axes is not None:
            raise InvalidInput("axes go with a cloud; a submap of keyframes is cut in its middle keyframe's camera axes")
        s = self.settings
        store = await self.site(site)
        if id not in store:
            self.limit(len(store) + 1, s.max_submaps, f"{len(store) + 1} submaps in site {site!r}", "max_submaps")
        extra = {"site": site, "voxel_size": s.submap_voxel_size}
        if writer is not None:
            extra["written_by"] = writer
        features, frames, nominal = None, None, None
        if keyframes is not None:
            frames = await self._keyframes(keyframes)
            built = await self._pipeline(d, build_submap, frames, s.submap_voxel_size, s.submap_max_keypoints, {"features_per_keyframe": s.submap_features_per_keyframe, "feature_voxel": s.submap_feature_voxel},
                                         seed=s.seed, max_patch_points=s.max_patch_points, max_points=s.max_cloud_points, features=s.submap_features)  # fmt: skip
            descriptors, keypoints, cloud, axes, features, nominal = built.descriptors, built.keypoints, built.cloud, built.axes, built.features, built.nominal_depth
        else:
            cloud = await self._cloud(cloud)
            descriptors, keypoints = await self._pipeline(d, describe_map, cloud, s.submap_voxel_size, s.submap_max_keypoints, axes=axes, seed=s.seed, max_patch_points=s.max_patch_points)
        if len(descriptors) == 0:
            raise InvalidInput(f"submap {id!r}: no voxel of the cloud has enough points for a {self.spec.radius} m patch")
        more, reg_cloud = await self._prep_run(stored_fields, cloud, frames, nominal, axes, s.submap_cloud_voxel)
        extra.update(more)
        views = await self._prep_run(keyframe_views, frames, s.submap_thumbnail_px) if frames is not None and s.submap_thumbnail_px > 0 else None
        num_points = len(cloud)
        async with self._store_lock:
            if time.monotonic() >= d:
                raise DeadlineExceeded(f"deadline exceeded before submap {id!r} was stored")
            # one writer, on the store's own thread: its fsyncs or database round trips never hold up inference
            def add(store: SubmapStore) -> dict:
                return store.add(id, descriptors, keypoints, metadata, num_points, extra, features, reg_cloud, views)

            record = await asyncio.get_running_loop().run_in_executor(self._store_io, self.sites.write, site, add)
        if reg_cloud is not None:  # its registration side (normals, gradients, FPFH) prepared now, not by the first RGB-D query
            self._prep.submit(self.map_cache.prepare, reg_cloud, defaults.localize(s)["registration"])
        return record

    async def _keyframes(self, keyframes: Any) -> list[Keyframe]:
        """:func:`lcd.maps.decode_keyframes` on a prep thread, within the submap_max_keyframe* settings."""
        s = self.settings
        return await self._prep_run(decode_keyframes, keyframes, s.submap_max_keyframes, s.submap_max_keyframe_pixels, s.max_image_pixels, self.limit)

    async def list_submaps(self, site: str | None = None) -> list[dict]:
        """Records of a site's submaps, sorted by id."""
        self._check_ready()
        return (await self.site(site)).list()

    async def submap_index(self, site: str | None = None) -> dict:
        """A site's search index: ``{"kind": "flat"|"ivf", "size", "dim", "threshold", ...}``."""
        self._check_ready()
        return (await self.site(site)).index_info

    async def get_submap(self, id: str, site: str | None = None) -> dict:
        """The record of one submap of a site. Raises NotFound."""
        self._check_ready()
        check_id(id)
        return (await self.site(site)).get(id)

    async def submap_cloud(self, id: str, max_points: int | None = None, site: str | None = None) -> tuple[np.ndarray, int]:
        """What a viewer shows of a submap (:meth:`SubmapStore.view_cloud`: its stored cloud, else its descriptor points, grey),
        thinned to at most ``max_points`` (``submap_cloud_points`` by default, at most ``submap_cloud_max_points``) by a
        uniform seeded subset. Returns (N, 6) float32 xyz metres + rgb in [0, 1] and the stored count. Raises NotFound."""
        self._check_ready()
        max_points = defaults.cloud_points(self.settings, max_points)
        check_id(id)
        store = await self.site(site)
        store.get(id)
        cloud = await self._prep_run(store.view_cloud, id)  # a file or a database row: off the event loop
        return subsample(cloud, max_points, self.settings.seed), len(cloud)

    async def submap_keyframes(self, id: str, site: str | None = None) -> list[dict]:
        """The stored views of a submap's keyframes, in keyframe order: [{"pose" (4, 4) float64 camera-to-world, "intrinsics"
        {fx, fy, cx, cy, width, height} of the thumbnail, "thumbnail" JPEG bytes}]; [] for a cloud submap or one stored
        before views were kept (its record's ``cameras`` still say where the keyframes were). Raises NotFound."""
        self._check_ready()
        check_id(id)
        store = await self.site(site)
        store.get(id)
        return await self._prep_run(store.views, id)

    async def delete_submap(self, id: str, site: str | None = None) -> None:
        """Delete a submap of a site (file and index entry). Raises NotFound."""
        self._check_ready()
        check_id(id)
        (await self.site(site)).get(id)  # NotFound before taking the lock
        async with self._store_lock:
            await asyncio.get_running_loop().run_in_executor(self._store_io, self.sites.write, site, lambda store: store.remove(id))

    async def search_submaps(
        self, image: Image, k: int | None = None, patch_size: int | None = None, grid_step: int | None = None, deadline: float | None = None,
        site: str | None = None,
    ) -> list[dict]:
        """A site's submaps most similar to an image, best first: grid descriptors -> VLAD -> inner-product search.

        Returns [{"id", "score", "metadata"}], at most k (``search_k`` by default).
        """
        d = self._begin(deadline)
        s = self.settings
        k, patch_size, grid_step = defaults.search(s, k, patch_size, grid_step)
        store = await self.site(site)
        image = await self._image(image)
        n = grid_size(image.shape[0], image.shape[1], grid_step, patch_size)
        self.limit(n, s.max_keypoints, f"{n} grid keypoints (grid_step {grid_step} px)", "max_keypoints")
        descriptors = await self._pipeline(d, describe_grid, image, grid_step, patch_size)
        # the index is thread-safe: a search does not wait for a write in progress
        return await asyncio.get_running_loop().run_in_executor(self.engine.executor, store.search, descriptors, k)

    # -- localization and depth completion ---------------------------------------------
    async def localize(
        self, image: Image, intrinsics: Any, submap_id: str | None = None, cloud: np.ndarray | bytes | None = None, axes: Any = None,
        max_keypoints: int | None = None, patch_size: int | None = None, ratio: float | None = None, reprojection_px: float | None = None,
        depth: np.ndarray | bytes | None = None, depth_scale: float | None = None, method: str | None = None, candidates: int | None = None,
        deadline: float | None = None, retrieval: str | None = None, site: str | None = None,
    ) -> MapLocalization:  # fmt: skip
        """The camera pose of an image (:func:`lcd.relocalize.localize_in_map`): in a stored submap, a given cloud,
        or, with neither, the top ``candidates`` submaps of the store by VLAD (:func:`lcd.relocalize.retrieve`).

        method: "auto" (keyframe features where a submap has them; elsewhere registration for a query with depth, LCD
        without), "features", "lcd" or "registration" (the depth cloud registered to the submap's stored cloud,
        :mod:`lcd.rgbd`). A cloud is described on the submap voxel grid in ``axes`` (as :meth:`add_submap`
        does) and matched on LCD, or registered to. The 2D footprint of LCD: a fixed ``patch_size`` or the cube at
        each keypoint's ``depth``. retrieval: how a query with depth finds its candidates ("image", "cloud", "fused").
        A pose that cannot be found is success=False with a reason (and every candidate's outcome), not an error; an
        empty site is NotFound. site: whose submaps (``default``); a given cloud needs none.
        """
        d = self._begin(deadline)
        s = self.settings
        options = defaults.localize(s, max_keypoints=max_keypoints, ratio=ratio, reprojection_px=reprojection_px, patch_size=patch_size, method=method)
        source = check_map_source(submap_id, cloud, axes, candidates, options["method"], depth, patch_size)
        k = defaults.candidates(s, candidates)
        retrieval = defaults.retrieval(s, retrieval)
        if options["method"] == "registration" and depth is None:
            raise InvalidInput("method registration needs the query's depth (with its intrinsics)")
        store = await self.site(site) if source != "cloud" else None
        if source == "submap":
            store.get(check_id(submap_id))  # an unknown id is 404 before the image is described
        elif source == "retrieve" and len(store) == 0:
            where = "" if store.site == DEFAULT_SITE else f" in site {store.site!r}"
            raise NotFound(f"no submaps are stored to localize in{where}: add some (POST /submaps, lcd map build), or give submap_id or cloud")
        axes = check_axes(axes)
        image = await self._image(image)
        h, w = image.shape[:2]
        intr = codec.image_intrinsics(intrinsics, w, h)
        if depth is not None:
            depth = check_depth(await self._depth(depth, h, w, depth_scale))
        options["map_cache"] = self.map_cache
        if cloud is not None:
            return await self._pipeline(d, localize_in_cloud, image, intr, await self._cloud(cloud), voxel_size=s.submap_voxel_size, map_keypoints=s.submap_max_keypoints,
                                        axes=axes, max_patch_points=s.max_patch_points, depth=depth, **options)  # fmt: skip
        load = partial(store.map_data, with_cloud=depth is not None)
        if submap_id is not None:
            return await self._pipeline(d, localize_in_map, image, intr, [(submap_id, None)], load, depth=depth, **options)
        return await self._pipeline(d, relocalize, image, intr, partial(self.search_in, store), load, k, grid_step=s.search_grid_step_px,
                                    search_patch=tuple(s.search_patch_px), depth=depth, retrieval=retrieval, **options)  # fmt: skip

    def search_in(self, store: SubmapStore, descriptors: np.ndarray, k: int) -> list[dict]:
        """A site's search from a prep thread, run on a compute thread (FAISS never runs beside ONNX)."""
        return self.engine.executor.submit(store.search, descriptors, k).result()

    async def complete_depth(
        self, image: Image, sparse_uv: np.ndarray, sparse_z: np.ndarray, intrinsics: Any, grid: int | None = None, pose: Any = None,
        deadline: float | None = None,
    ) -> np.ndarray:  # fmt: skip
        """Dense depth from an image and sparse depth samples, through the model's 3D decoder (:func:`lcd.depth.complete_depth`).

        sparse_uv (S, 2) pixels inside the image, sparse_z (S,) metres > 0; grid: grid x grid
        patches (``depth_grid``, at most ``depth_max_grid``). ``pose`` (4, 4) camera-to-map is
        needed only by a model that cuts its 3D patches in map (world) axes; a camera-axes
        model decodes straight into the camera's axes. Returns (H, W) float32 metres, 0 = unknown.
        """
        d = self._begin(deadline)
        s = self.settings
        grid = checks.integer(s.depth_grid if grid is None else grid, "grid", 1, s.depth_max_grid)
        self.limit(grid * grid, s.max_keypoints, f"grid {grid} x {grid} depth patches", "max_keypoints")
        sparse_uv = checks.array(sparse_uv, "sparse_uv", ("S", 2))
        self.limit(len(sparse_uv), s.depth_max_samples, f"{len(sparse_uv)} depth samples", "depth_max_samples")
        sparse_uv, sparse_z = check_samples(sparse_uv, sparse_z)
        R_cw = None
        if pose is not None:
            T = checks.pose(pose, "pose")
            if self.spec.point_axes != "camera":
                R_cw = T[:3, :3].T.copy()
        image = await self._image(image)
        h, w = image.shape[:2]
        intr = codec.image_intrinsics(intrinsics, w, h)
        check_samples(sparse_uv, sparse_z, (w, h))
        return await self._pipeline(d, complete_depth, image, sparse_uv, sparse_z, intr, grid=grid, R_cw=R_cw)
