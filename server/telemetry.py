"""Prometheus metrics of one service instance (its own registry, served at ``/metrics``).

Batching shows as ``lcd_inference_count_total`` (patches) over
``lcd_inference_exec_count_total`` (executions): their ratio is the mean batch
size, as with Triton's ``nv_inference_count`` / ``nv_inference_exec_count``.
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, disable_created_metrics, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

from lcd.bundle import GRAPHS

disable_created_metrics()  # no *_created series: they double the exposition for nothing we chart

# seconds; from well under the 2 ms queue delay up to multi-second batches
_TIME_BUCKETS = (0.0005, 0.001, 0.002, 0.004, 0.008, 0.016, 0.032, 0.064, 0.128, 0.256, 0.512, 1.0, 2.0, 4.0, 8.0, 16.0)
_BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)
REJECTIONS = ("queue_full", "draining", "deadline", "too_large")


class Metrics:
    """All collectors; labels: ``model`` is a graph name (patch_encoder, ...)."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = r = CollectorRegistry()
        self._children: dict[tuple[int, tuple[str, ...]], object] = {}  # (metric, labels) -> its child (:meth:`child`)
        self.http_requests = Counter("lcd_http_requests", "REST requests by route, method and status", ["route", "method", "status"], registry=r)
        self.http_latency = Histogram("lcd_http_request_duration_seconds", "REST request latency by route", ["route"], buckets=_TIME_BUCKETS, registry=r)
        self.grpc_requests = Counter("lcd_grpc_requests", "gRPC calls by method and status code", ["method", "code"], registry=r)
        self.inference_count = Counter("lcd_inference_count", "patches run through a graph", ["model"], registry=r)
        self.inference_requests = Counter("lcd_inference_request_count", "requests completed by a batcher", ["model", "outcome"], registry=r)
        self.inference_execs = Counter("lcd_inference_exec_count", "batch executions of a graph", ["model"], registry=r)
        self.batch_size = Histogram("lcd_batch_size", "patches per execution", ["model"], buckets=_BATCH_BUCKETS, registry=r)
        self.queue_time = Histogram("lcd_queue_duration_seconds", "time a request waited before its first patches ran", ["model"], buckets=_TIME_BUCKETS, registry=r)
        self.compute_time = Histogram("lcd_compute_duration_seconds", "time of one batch execution", ["model"], buckets=_TIME_BUCKETS, registry=r)
        self.queue_depth = Gauge("lcd_queue_depth", "patches waiting in a batcher's queue", ["model"], registry=r)
        self.rejections = Counter("lcd_rejected_requests", "requests refused or dropped by a batcher", ["model", "reason"], registry=r)
        self.ready = Gauge("lcd_ready", "1 once models are loaded and warmed up", registry=r)
        self.submaps = Gauge("lcd_submaps", "submaps stored, every site's", registry=r)
        self.sites_loaded = Gauge("lcd_sites_loaded", "sites whose search index this replica holds in memory", registry=r)
        self.index_memory = Gauge("lcd_index_memory_bytes", "what the loaded sites' indexes hold in memory (estimated; bounded by LCD_INDEX_MEMORY_MB)", registry=r)
        self.registration_cache = Gauge("lcd_registration_cache_submaps", "submap clouds prepared for RGB-D registration, held in memory", registry=r)
        self.prep_queue = Gauge("lcd_prep_queue_depth", "preparation jobs (patch extraction, decoding, matching) queued or running", registry=r)
        self.refusal_drained = Counter("lcd_refusal_drained_bytes", "request body bytes read and dropped before a 401 / 403 / 413 (LCD_REFUSAL_DRAIN_BYTES)", registry=r)
        self.limit_rejections = Counter("lcd_limit_rejections", "requests refused by a work limit before any work", ["limit"], registry=r)
        self.auth_requests = Counter("lcd_auth_requests", "API key checks by the key's role (none: no valid key) and outcome", ["role", "outcome"], registry=r)
        self.submap_writes = Counter("lcd_submap_writes", "submap writes and deletes (the audit trail) by route and outcome", ["route", "outcome"], registry=r)
        self.track_sessions = Gauge("lcd_track_sessions", "tracking sessions open (gRPC Track and the /track WebSocket)", registry=r)
        self.track_frames = Counter("lcd_track_frames", "tracked frames by state (relocalized, tracking, lost, error)", ["state"], registry=r)
        self.track_dropped = Counter("lcd_track_dropped_frames", "frames dropped unprocessed because a session's client sent faster than it was served", registry=r)
        self.track_latency = Histogram("lcd_track_frame_duration_seconds", "server time of one tracked frame, decoding included", buckets=_TIME_BUCKETS, registry=r)
        # every series exists (at 0) from the start, so dashboards and rate() see them before traffic
        for model in GRAPHS:
            for metric in (self.inference_count, self.inference_execs, self.batch_size, self.queue_time, self.compute_time, self.queue_depth):
                metric.labels(model)
            for outcome in ("ok", "error", "deadline", "cancelled"):
                self.inference_requests.labels(model, outcome)
            for reason in REJECTIONS:
                self.rejections.labels(model, reason)
        for state in ("relocalized", "tracking", "lost", "error"):
            self.track_frames.labels(state)
        for role, outcome in (("read", "allowed"), ("write", "allowed"), ("read", "permission_denied"), ("none", "unauthenticated")):
            self.auth_requests.labels(role, outcome)

    def child(self, metric, *labels):
        """``metric.labels(*labels)``, looked up once per label set: ``labels()`` takes a lock and a dict lookup on
        every call, and the batchers and the Open Inference Protocol count on every request."""
        key = (id(metric), labels)
        found = self._children.get(key)
        if found is None:
            found = self._children[key] = metric.labels(*labels)
        return found

    def render(self) -> bytes:
        """The text exposition format."""
        return generate_latest(self.registry)
