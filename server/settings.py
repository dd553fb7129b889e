"""Service settings: one typed object, created at start-up and passed down.

Every field is also an ``LCD_<NAME>`` environment variable (``LCD_PORT=9000``,
``LCD_MAX_QUEUE_DELAY_MS=5``); ``lcd serve`` flags override the environment.
With no configuration at all the service serves the bundled default model
(``models/lcd-d256``, the trained release model) on 127.0.0.1:8000 (REST) and :50051 (gRPC).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


from lcd import maps as lcd_maps
from lcd import rgbd as lcd_rgbd
from lcd.bundle import GRAPHS
from lcd.relocalize import DEFAULT_SCALES, SEARCH_PATCH_PX, check_scales

DEFAULT_MODEL = Path("models") / "lcd-d256"
# server/ is mapped to lcd.server, so the repository root is one level above this file's folder.
REPO_ROOT = Path(__file__).resolve().parent.parent


def _cores() -> int:
    """Cores this process may run on (CPU affinity, e.g. a container's cpuset), else os.cpu_count()."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def resolve_model_path(model: Path | None) -> Path:
    """The bundle folder to load: ``model`` as given, else the default bundle.

    The default (``models/lcd-d256``) is looked up against the current
    directory first, then against the repository root of this installation, so
    ``lcd serve`` works from a fresh clone whatever the working directory.
    """
    if model is not None:
        return Path(model).expanduser()
    for base in (Path.cwd(), REPO_ROOT):
        if (base / DEFAULT_MODEL / "model.json").is_file():
            return base / DEFAULT_MODEL
    return Path.cwd() / DEFAULT_MODEL  # does not exist: the bundle loader says so


class Settings(BaseSettings):
    """All knobs of ``lcd serve``; env prefix ``LCD_``."""

    model_config = SettingsConfigDict(env_prefix="LCD_", extra="forbid", validate_default=True)

    # transports
    host: str = Field("127.0.0.1", description="address REST and gRPC bind to (0.0.0.0: every interface; set keys and TLS first)")
    port: int = Field(8000, ge=0, le=65535, description="REST port (0: a free one)")
    grpc_port: int = Field(50051, ge=0, le=65535, description="gRPC port: lcd.v1.LCD, the Open Inference Protocol, health, reflection")
    grpc_enabled: bool = Field(True, description="serve gRPC besides REST")
    max_request_bytes: int = Field(64 * 2**20, gt=0, description="REST body limit; larger bodies get 413")
    refusal_drain_bytes: int = Field(128 * 2**20, ge=0, description="a 401 / 403 / 413 answered before the body is read first reads and drops up to this "
                                     "much of it, so clients that send before they read get the status, not a reset (0: close at once)")
    refusal_drain_s: float = Field(10.0, gt=0.0, description="... and for at most this long")
    grpc_max_receive_bytes: int = Field(64 * 2**20, gt=0, description="gRPC message limit; larger ones get RESOURCE_EXHAUSTED")
    docs: bool = Field(True, description="serve /docs, /redoc and /openapi.json (with their assets, no network needed; open with keys on)")
    log_level: str = Field("info", description="debug, info, warning or error (the audit lines of lcd.audit are written at any level)")
    access_log: bool = Field(False, description="uvicorn's access log of every REST request")
    # API keys (lcd.server.auth): set them whenever the service binds to anything but loopback
    api_keys: SecretStr = Field(SecretStr(""), description="comma-separated API keys; empty = no authentication")
    api_keys_file: Path | None = Field(None, description="a file with one API key a line, 'key' or 'key:role' (read | write; bare: write); re-read on SIGHUP")
    # TLS (lcd.server.tls): both transports on their usual ports; with a client CA, mutual TLS
    tls_cert: Path | None = Field(None, description="PEM certificate chain of the server: REST and gRPC serve TLS")
    tls_key: Path | None = Field(None, description="PEM private key of tls_cert")
    tls_client_ca: Path | None = Field(None, description="PEM CA certificates: clients must present a certificate they signed (mutual TLS)")
    health_port: int | None = Field(None, ge=0, le=65535, description="a plain-HTTP port with /healthz and /readyz only, for probes that cannot do (mutual) TLS")

    # model and data
    model: Path | None = Field(None, description="bundle folder; default models/lcd-d256")
    data_dir: Path = Field(Path("lcd-data"), description="the folder store of submaps (when submap_store is unset)")
    # the submap store (lcd.server.submaps): unset = files in data_dir (one process); a
    # postgresql://user:password@host:5432/db URL = a database that many replicas share
    submap_store: SecretStr | None = Field(None, description="postgresql:// URL of a shared submap store; unset: the data_dir folder")
    submap_resync_s: float = Field(30.0, gt=0.0, description="seconds between a replica's full comparisons with the shared store")
    index_memory_mb: int = Field(4096, ge=0, description="MiB the loaded sites' search indexes may hold in a replica; beyond, the least recently used sites are evicted and reloaded from the store on their next use (0: no bound)")
    providers: Literal["auto", "cpu", "cuda"] = Field("auto", description="onnxruntime execution providers: auto takes CUDA when onnxruntime-gpu has it")
    warmup: bool = Field(True, description="run every graph once before /readyz turns ready")

    # thread budget (lcd.server.engine): inference_workers batches run at once, each on its own
    # sessions with intra_op_threads threads; FAISS runs on those same compute threads, never beside them
    threads: int = Field(default_factory=lambda: _cores(), ge=1, description="cores this process may use (default: its CPU affinity)")
    inference_workers: int = Field(1, ge=1, description="batches executed at once, each on its own ORT sessions")
    intra_op_threads: int | None = Field(None, ge=1, description="ORT threads per execution (default: threads / inference_workers)")
    faiss_threads: int = Field(1, ge=1, description="FAISS threads of a submap search")

    # micro-batching (Triton dynamic-batcher semantics, counted in patches)
    max_batch_size: int = Field(256, ge=1, description="patches a micro-batch coalesces, per graph")
    # per-graph overrides, e.g. LCD_MAX_BATCH_SIZES='{"point_encoder": 4}': on CPUs where a graph
    # gains nothing from batching (the benchmark shows it), smaller batches cut latency
    max_batch_sizes: dict[str, int] = Field(default_factory=dict, description="per-graph max_batch_size overrides, JSON")
    max_queue_delay_ms: float = Field(2.0, ge=0.0, description="the longest a request waits for company while a batch of its graph runs")
    # work-conserving: while none of a graph's batches runs, its queued requests are cut at
    # once instead of waiting max_queue_delay for company; the delay applies to the batch
    # formed while one runs (see lcd.server.batcher). false = strict Triton behaviour,
    # every partial batch waits the full delay
    dispatch_when_idle: bool = Field(True, description="an idle graph runs what is queued at once (false: every partial batch waits the delay, as Triton)")
    # batches handed to the compute thread and not finished, per graph: 2 = the next batch
    # waits in the executor while one runs, so the compute thread never idles while the
    # event loop delivers results (see lcd.server.batcher)
    max_batches_in_flight: int = Field(2, ge=1, description="batches of one graph handed to the compute threads and not finished")
    max_queue_size: int = Field(8192, ge=1, description="patches waiting per model before 503")
    # engine chunking (see lcd.server.engine): rows per ONNX execution, per graph. The defaults are measured (the
    # "Operate" guide: rows/s of each graph at batches 1-256 on the quiet machine, repeats, median): whole batches
    # are within 10% of the fastest rate everywhere, so the 2D graphs run each batch whole and the 3D ones in chunks of
    # 64 rows, which keeps PointNet's (64, 1024, 1024) activations at 256 MiB instead of 1 GiB for 8% of their speed.
    # Fixed numbers, so the same load gives the same batches from one run to the next; chunk_tune_s > 0 times them
    # at warm-up instead (the graphs not listed here), a choice that moves with whatever else the machine does.
    chunk_sizes: dict[str, int] = Field(default_factory=lambda: {"point_encoder": 64, "point_decoder": 64},
                                        description="rows per ONNX execution per graph, JSON (a graph not listed runs each batch whole)")
    chunk_tune_s: float = Field(0.0, ge=0.0, description="seconds of warm-up timing that pick the chunk sizes of the graphs chunk_sizes does not list (0: none)")
    default_timeout_s: float = Field(30.0, gt=0.0, description="deadline of requests that bring none")
    max_timeout_s: float = Field(600.0, gt=0.0, description="the longest deadline a request may ask for")
    drain_timeout_s: float = Field(10.0, ge=0.0, description="seconds in-flight requests get after SIGTERM")
    retry_after_s: int = Field(1, ge=0, description="Retry-After of a 503")

    # bounded work: every request is checked against these before any work starts (413 / RESOURCE_EXHAUSTED)
    prep_threads: int = Field(default_factory=lambda: max(4, _cores()), ge=1, description="threads for decoding, patch extraction and matching")
    max_prep_queue: int = Field(64, ge=1, description="preparation jobs queued or running before new ones get 503")
    max_keypoints: int = Field(16384, ge=1, description="keypoints (or patches, descriptors, grid cells) per request")
    max_cloud_points: int = Field(2_000_000, ge=1, description="points of one cloud or submap")
    max_image_pixels: int = Field(25_000_000, ge=1, description="pixels of one image, read from its header before decoding")
    max_match_pairs: int = Field(50_000_000, ge=1, description="rows(a) x rows(b) of one match")
    max_radius_factor: float = Field(4.0, ge=1.0, description="a request's cube radius is at most this many model radii")
    max_patch_points: int = Field(lcd_maps.confs["default"]["max_patch_points"], ge=1024, description="points gathered per cube; a denser cube is subsampled first")
    max_patch_px: int = Field(4096, ge=1, description="largest patch footprint or grid step in pixels")
    max_submaps: int = Field(100_000, ge=1, description="submaps one site holds")
    grpc_max_concurrent_rpcs: int = Field(256, ge=1, description="gRPC calls in progress at once; more get RESOURCE_EXHAUSTED")

    # patch extraction / submaps (the cube radius is the model's own, from model.json)
    seed: int = Field(0, description="seed of subsampling, k-means and RANSAC: the same request gives the same answer")
    submap_voxel_size: float = Field(lcd_maps.confs["default"]["voxel_size"], gt=0.0, description="keypoint grid of a stored submap (m)")
    submap_max_keypoints: int = Field(lcd_maps.confs["default"]["max_keypoints"], ge=1, description="voxel keypoints of a submap beyond this are subsampled (seeded)")
    vlad_clusters: int = Field(64, ge=1, description="VLAD words when the bundle ships no vocabulary")
    # submaps built from RGB-D keyframes (POST /submaps with keyframes, lcd map build): fused cloud, LCD descriptors, lifted SIFT
    submap_max_keyframes: int = Field(64, ge=1, description="keyframes of one submap upload")
    submap_max_keyframe_pixels: int = Field(40_000_000, ge=1, description="colour pixels of all keyframes of one submap upload")
    submap_features: bool = Field(True, description="store the keyframes' SIFT features lifted to 3D (feature localization)")
    submap_features_per_keyframe: int = Field(lcd_maps.confs["default"]["features_per_keyframe"], ge=1, description="SIFT keypoints detected per keyframe")
    submap_feature_voxel: float = Field(lcd_maps.confs["default"]["feature_voxel"], ge=0.0, description="metres: one lifted feature per voxel (0: every one)")
    submap_cloud_voxel: float = Field(lcd_rgbd.confs["default"]["cloud_voxel"], ge=0.0,
                                      description="metres: the cloud an RGB-D query registers to is stored thinned to this (0: none is stored)")
    # what a viewer reads of a submap (GET /submaps/{id}/cloud and /keyframes, lcd map view)
    submap_thumbnail_px: int = Field(160, ge=0, description="longest side (px) of the keyframe thumbnails a keyframe submap stores for viewers (0: none)")
    submap_cloud_points: int = Field(20_000, ge=1, description="points of a submap's cloud read (GET /submaps/{id}/cloud) unless the request says")
    submap_cloud_max_points: int = Field(1_000_000, ge=1, description="the most points a submap cloud read may ask for")
    search_grid_step_px: int = Field(32, ge=1, description="pixels between a search image's grid patches")
    search_patch_px: list[int] = Field(default_factory=lambda: list(SEARCH_PATCH_PX),
                                       description="sides in pixels of a search image's grid patches when the request gives none: each side on a grid of "
                                                   "max(search_grid_step_px, side / 4) px, all in one VLAD (JSON list, or one number; 1-4 sides of at least 4 px). "
                                                   "Two sides find close-range rooms (0.4-1.4 m) that 64 px misses; see docs/guides/place-recognition.md")
    search_k: int = Field(5, ge=1, description="hits of a submap search unless the request says")
    max_search_k: int = Field(1000, ge=1, description="the most hits a search may ask for")
    # submap index (lcd.server.submaps): exact inner product below the threshold, PCA + IVF from it on
    submap_ivf_threshold: int = Field(100_000, ge=16, description="submaps from which search uses a PCA-reduced IVF index instead of exact")
    submap_pca_dim: int = Field(256, ge=1, description="VLAD size after PCA in the IVF index")
    submap_nprobe: int = Field(128, ge=1, description="IVF lists visited per search")

    # localization (POST /localize): SIFT keypoints of the query image, 2D descriptors, matches, PnP + RANSAC
    localize_keypoints: int = Field(1024, ge=1, description="SIFT keypoints of a query image unless the request says")
    localize_max_keypoints: int = Field(4096, ge=1, description="the most a request may ask for")
    localize_patch_px: int = Field(64, ge=4, description="LCD 2D patch footprint (px) of a query without depth against a map of unknown depth (a keyframe submap gives the training footprint at its nominal depth)")
    localize_scales: list[float] = Field(default_factory=lambda: list(DEFAULT_SCALES),
                                         description="LCD 2D footprints of a query without depth, as multiples of its footprint (all matched at once; "
                                                     "JSON list, e.g. [1.0] for one); 1-5 distinct values in [0.25, 4]")
    localize_ratio: float = Field(1.0, gt=0.0, le=1.0, description="Lowe's ratio of the 2D-3D matches (1.0: off, mutual nearest neighbours only)")
    localize_reprojection_px: float = Field(8.0, gt=0.0, description="RANSAC inlier threshold (px)")
    localize_iterations: int = Field(2000, ge=1, description="P3P RANSAC iterations per candidate")
    localize_min_inliers: int = Field(12, ge=4, description="fewer inliers: success=false")
    localize_enough_inliers: int = Field(50, ge=4, description="retrieval: a candidate submap whose pose has this many inliers ends the search (the rest are not tried)")
    localize_sift_scale: float = Field(0.5, gt=0.0, le=1.0, description="the photo's SIFT runs on it resized by this (0.5: 4x faster than 1; as many localized, measured)")
    # a photo with neither submap_id nor cloud: the top localize_candidates submaps by VLAD, a pose in each, the most inliers wins
    localize_candidates: int = Field(3, ge=1, description="submaps retrieved and tried for a photo given no submap_id or cloud")
    localize_max_candidates: int = Field(20, ge=1, description="the most candidates a request may ask for")
    localize_method: Literal["auto", "features", "lcd", "registration"] = Field(
        "auto", description="auto: keyframe features where a submap has them; else registration for a query with depth, LCD 2D-3D without")
    # an RGB-D query against a submap's stored cloud (lcd.rgbd): LCD 3D + FPFH hypotheses, colored ICP, a verified fitness
    localize_retrieval: Literal["image", "cloud", "fused"] = Field(
        "cloud", description="candidates of a query with depth: by the image's VLAD, its depth cloud's (LCD 3D descriptors), or both fused")
    localize_min_fitness: float = Field(lcd_rgbd.confs["default"]["min_fitness"], gt=0.0, le=1.0,
                                        description="registration: the share of the query cloud within 1.5 cm of the map a pose needs")
    localize_max_rmse: float = Field(lcd_rgbd.confs["default"]["max_rmse"], gt=0.0, description="registration: the inlier RMSE (m) a pose may have at most")
    localize_max_free_space: float = Field(lcd_rgbd.confs["default"]["max_free_space"], gt=0.0, le=1.0,
                                           description="registration: the most of the map in view that may lie in front of the measured depth")
    localize_min_colour_correlation: float = Field(lcd_rgbd.confs["default"]["min_colour_correlation"], ge=-1.0, le=1.0,
                                                   description="registration: how well the paired points' intensities must correlate (Pearson's r)")
    localize_enough_fitness: float = Field(0.8, gt=0.0, le=1.0, description="retrieval: a registration this good ends the search")
    localize_registration_keypoints: int = Field(lcd_rgbd.confs["default"]["lcd_keypoints"], ge=3, le=4096,
                                                 description="registration: LCD 3D patches described of the query's depth cloud")
    registration_cache_mb: int = Field(256, ge=0, description="prepared submap clouds (normals, FPFH) kept in memory for registration")
    registration_warm: bool = Field(True, description="after start, prepare the stored submaps' clouds in the background, newest first, until the cache is full")
    localize_feature_ratio: float = Field(0.9, gt=0.0, le=1.0, description="Lowe's ratio of the feature matches (1.0: off)")
    # tracking (gRPC Track, the /track WebSocket; lcd.track): a pose for every frame of a camera stream
    track_max_sessions: int = Field(16, ge=1, description="tracking sessions open at once; more are refused (503 / UNAVAILABLE)")
    track_idle_timeout_s: float = Field(30.0, gt=0.0, description="a session that receives no frame for this long is ended")
    track_queue: int = Field(2, ge=1, description="frames of one session waiting to be processed; a newer frame drops the oldest")
    track_frame_timeout_s: float = Field(10.0, gt=0.0, description="deadline of one frame's work (a relocalization included)")
    live_page: bool = Field(True, description="serve /live: a page that streams this device's camera to /track and draws the pose on the map (static, open with keys on)")
    # depth completion (POST /depth/complete): sparse depth -> patches -> 2D encoder -> 3D decoder -> dense depth
    depth_grid: int = Field(50, ge=1, description="grid of depth patches unless the request says")
    depth_max_grid: int = Field(100, ge=1, description="the largest grid a request may ask for")
    depth_max_samples: int = Field(200_000, ge=1, description="sparse depth samples per request")

    @field_validator("search_patch_px", mode="before")
    @classmethod
    def _one_or_more(cls, value: Any) -> Any:
        return [value] if isinstance(value, (int, str)) and not str(value).strip().startswith("[") else value

    @model_validator(mode="after")
    def _check(self) -> "Settings":
        sides = self.search_patch_px
        if not 1 <= len(sides) <= 4 or len(set(sides)) != len(sides) or min(sides) < 4 or max(sides) > self.max_patch_px:
            raise ValueError(f"search_patch_px: 1-4 distinct sides in [4, max_patch_px {self.max_patch_px}], got {sides}")
        for field in ("max_batch_sizes", "chunk_sizes"):
            bad = {k: v for k, v in getattr(self, field).items() if k not in GRAPHS or v < 1}
            if bad:
                raise ValueError(f"{field}: {bad} — keys must be {', '.join(GRAPHS)} and sizes >= 1")
        try:
            check_scales(self.localize_scales)
        except ValueError as exc:  # lcd.errors.InvalidInput
            raise ValueError(f"localize_scales: {exc}") from None
        if self.max_timeout_s < self.default_timeout_s:
            raise ValueError(f"max_timeout_s ({self.max_timeout_s}) must be >= default_timeout_s ({self.default_timeout_s})")
        if self.submap_cloud_max_points < self.submap_cloud_points:
            raise ValueError(f"submap_cloud_max_points ({self.submap_cloud_max_points}) must be >= submap_cloud_points ({self.submap_cloud_points})")
        return self

    @classmethod
    def from_overrides(cls, **overrides) -> "Settings":
        """Settings from the environment, with the non-None ``overrides`` (CLI flags) on top."""
        return cls(**{k: v for k, v in overrides.items() if v is not None})

    @property
    def model_path(self) -> Path:
        """Resolved bundle folder (see :func:`resolve_model_path`)."""
        return resolve_model_path(self.model)

    @property
    def ort_threads(self) -> int:
        """ORT intra-op threads of each session: ``intra_op_threads``, else the cores shared by the workers.

        FAISS work runs on the same compute threads between executions, so ORT and FAISS
        never hold cores at the same instant.
        """
        return self.intra_op_threads or max(1, self.threads // self.inference_workers)

    def batch_size_for(self, graph: str) -> int:
        """max_batch_size of one graph (its override, else the global one)."""
        return self.max_batch_sizes.get(graph, self.max_batch_size)

    @property
    def max_queue_delay_s(self) -> float:
        return self.max_queue_delay_ms / 1000.0


def keys_of(settings: Settings):
    """The service's API keys (:class:`lcd.server.auth.Keys`) from ``api_keys`` and ``api_keys_file``."""
    from .auth import Keys

    return Keys.from_settings(settings.api_keys.get_secret_value(), settings.api_keys_file)
