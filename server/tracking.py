"""Tracking sessions of the service: the connection side of :class:`lcd.track.Tracker`.

Both transports (gRPC ``Track``, the ``/track`` WebSocket) open a session with the
stream's first message and then only translate: they :meth:`TrackSession.put` each frame
as it arrives and send what :meth:`TrackSession.replies` yields. A session owns

- the **inbox**: at most ``track_queue`` frames waiting; a frame arriving when it is full
  drops the oldest waiting one (its index is listed in the next reply, ``dropped``), so a
  client that sends faster than it is served gets the newest frames, never a growing queue;
- one **worker** (the ``replies`` generator): frames in order, each decoded and stepped on
  a prep thread with its own deadline (``track_frame_timeout_s``), the relocalizations'
  patches through the batchers like any request's;
- the **limits**: ``track_max_sessions`` at once (503 / UNAVAILABLE beyond), and no frame for
  ``track_idle_timeout_s`` ends it (DEADLINE_EXCEEDED). A frame that cannot be read (not an
  image, the wrong size, bad intrinsics) gets a reply of state ``error`` and the session goes
  on; the tracker is untouched by it.

The tracker's relocalization is the service's localization by retrieval
(:func:`lcd.relocalize.relocalize` with the ``localize_*`` settings); its local map comes from
the store: the lifted features of the relocalized submap and of the submaps of the same map
(``metadata.map``, which ``lcd map build`` writes) that see what the camera sees (:func:`lcd.track.near`
on their keyframe ``cameras``, or ``bounds``). A frame may carry its depth (registered to the colour camera): it is
then tracked by colored ICP against those submaps' stored clouds and relocalized by registration (:mod:`lcd.rgbd`).
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import time
import uuid
from collections import deque
from functools import partial
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, AsyncIterator

import numpy as np

from lcd import checks, codec
from lcd.errors import DeadlineExceeded, Internal, InvalidInput, NotFound, ServiceError, Unavailable
from lcd.relocalize import relocalize
from lcd.track import Tracker, near

from . import defaults
from .submaps import DEFAULT_SITE

if TYPE_CHECKING:
    from .service import Service
    from .submaps import SubmapStore

log = logging.getLogger("lcd.server")


@dataclass
class FrameIn:
    """One frame as a transport read it: ``image`` (encoded bytes or (H, W, 3) uint8), ``timestamp`` (s) and
    ``intrinsics`` (a dict) or None; ``error``: what made the message unreadable (replied to, not tracked)."""

    image: Any = None
    timestamp: float | None = None
    intrinsics: Any = None
    error: ServiceError | None = None
    depth: Any = None  # encoded 16-bit PNG bytes, (H, W) uint16 raw or float32 metres; None: no depth
    depth_scale: float | None = None


class TrackSession:
    """One stream's session; see the module docstring. Made by :func:`open_session`."""

    def __init__(self, service: "Service", tracker: Tracker, allowed: set[str] | None, intrinsics: Any, store: "SubmapStore | None" = None):
        self.service, self.tracker, self.allowed, self.intrinsics, self.store = service, tracker, allowed, intrinsics, store
        self.id = uuid.uuid4().hex[:12]
        s = service.settings
        self.queue, self.idle_s, self.frame_s = s.track_queue, s.track_idle_timeout_s, s.track_frame_timeout_s
        self.inbox: deque[tuple[int, FrameIn]] = deque()
        self.dropped: list[int] = []
        self.dropped_total = 0
        self.received = 0
        self.ended = False
        self._wake = asyncio.Event()
        self._closed = False
        self._draining = False

    # -- the transport's side -----------------------------------------------------------
    def put(self, frame: FrameIn) -> int:
        """Queue a frame (never blocks); the oldest waiting one is dropped when ``track_queue`` wait. Returns its index."""
        index = self.received
        self.received += 1
        if len(self.inbox) >= self.queue:
            old, _ = self.inbox.popleft()
            self.dropped.append(old)
            self.dropped_total += 1
            self.service.metrics.track_dropped.inc()
        self.inbox.append((index, frame))
        self._wake.set()
        return index

    def end(self) -> None:
        """No more frames will come: the waiting ones are still answered."""
        self.ended = True
        self._wake.set()

    def drain(self) -> None:
        """The server is shutting down: end the stream after the frame in progress (UNAVAILABLE: reconnect elsewhere)."""
        self._draining = True
        self._wake.set()

    def close(self) -> None:
        """Free the session's slot (idempotent); the transports call it when the stream ends, however it ends."""
        if not self._closed:
            self._closed = True
            self.service.track_sessions.discard(self)
            self.service.metrics.track_sessions.set(len(self.service.track_sessions))

    async def replies(self) -> AsyncIterator[dict]:
        """One reply per processed frame, in order, until the input ends and the inbox is empty.

        Raises DeadlineExceeded when no frame arrives for ``track_idle_timeout_s``."""
        while True:
            while not self.inbox or self._draining:
                if self._draining:
                    raise Unavailable("the server is shutting down: open the stream again (on another replica)", self.service.settings.retry_after_s)
                if self.ended:
                    return
                self._wake.clear()
                try:
                    await asyncio.wait_for(self._wake.wait(), self.idle_s)
                except TimeoutError:
                    raise DeadlineExceeded(f"no frame for {self.idle_s:g} s: the tracking session ended (setting track_idle_timeout_s)") from None
            index, frame = self.inbox.popleft()
            reply = await self._frame(index, frame)
            reply["dropped"], self.dropped = self.dropped, []
            reply["dropped_total"] = self.dropped_total
            reply["session"] = self.id
            yield reply

    # -- one frame --------------------------------------------------------------------------
    async def _frame(self, index: int, frame: FrameIn) -> dict:
        t0 = time.monotonic()
        metrics = self.service.metrics
        try:
            if frame.error is not None:
                raise frame.error
            result = await self.service._pipeline(time.monotonic() + self.frame_s, self._step, index, frame)
        except Exception as exc:  # noqa: BLE001 - a frame's failure is that frame's reply; the stream goes on
            if isinstance(exc, Unavailable) and self.service.draining:
                raise
            if isinstance(exc, ServiceError):
                err = exc
            else:
                log.exception("tracking session %s: frame %d failed", self.id, index, exc_info=exc)
                err = Internal(f"internal error: {type(exc).__name__}")
            metrics.track_frames.labels("error").inc()
            return {"index": index, "state": "error", "pose": None, "num_inliers": 0, "num_matches": 0, "reason": err.message,
                    "error_code": err.grpc_code, "submap_id": self.tracker.submap_id, "server_ms": 1000.0 * (time.monotonic() - t0),
                    "timestamp": frame.timestamp, "fitness": None}  # fmt: skip
        ms = 1000.0 * (time.monotonic() - t0)
        metrics.track_frames.labels(result.state).inc()
        metrics.track_latency.observe(ms / 1000.0)
        return {"index": index, "state": result.state, "pose": result.pose, "num_inliers": result.num_inliers, "num_matches": result.num_matches,
                "reason": result.reason, "error_code": "", "submap_id": result.submap_id, "server_ms": ms, "timestamp": frame.timestamp,
                "fitness": result.fitness}  # fmt: skip

    def _step(self, job, spec, index: int, frame: FrameIn):
        """On a prep thread: decode the frame, check its camera, step the tracker."""
        s = self.service.settings
        image = codec.image_input(frame.image, "image", s.max_image_pixels, self.service.limit)
        h, w = image.shape[:2]
        intr = codec.image_intrinsics(self.intrinsics if frame.intrinsics is None else frame.intrinsics, w, h)
        if frame.timestamp is not None:
            checks.number(frame.timestamp, "timestamp")
        depth = None
        if frame.depth is not None:
            depth = codec.depth_input(frame.depth, h, w, frame.depth_scale, s.max_image_pixels)
        job.check("before tracking the frame")
        return self.tracker.step(image, frame.timestamp, encode=job, intrinsics=intr, index=index, depth=depth)

    # -- the store's side -------------------------------------------------------------------
    def nearby(self, submap_id: str, T_wc: np.ndarray) -> list[str]:
        """Submaps of ``submap_id``'s map (``metadata.map``) that see what the camera sees (:func:`lcd.track.near` on their
        keyframe ``cameras`` and ``bounds``), best first."""
        store = self.store
        try:
            name = store.get(submap_id)["metadata"].get("map")
        except NotFound:
            return []
        if name is None:
            return []
        records = {r["id"]: r for r in store.list() if r["metadata"].get("map") == name and (self.allowed is None or r["id"] in self.allowed)}
        return near(records, T_wc, self.tracker.conf["near_m"])


CONFIG_FIELDS = ("intrinsics", "method", "submaps", "candidates", "site")


async def open_session(service: "Service", config: dict) -> TrackSession:
    """A session for a stream's first message: ``config`` = {intrinsics (dict, required), method, submaps (ids),
    candidates, site (whose submaps; ``default``)}. Raises InvalidInput on a bad config, NotFound when the site holds no
    submap (or a named one is not there), and Unavailable when ``track_max_sessions`` are open. The caller has checked
    that its key may use the site."""
    service._check_ready()
    s = service.settings
    unknown = set(config) - set(CONFIG_FIELDS)
    if unknown:
        raise InvalidInput(f"unknown tracking config fields {sorted(unknown)}; known: {', '.join(CONFIG_FIELDS)}")
    store = await service.site(config.get("site"))
    if config.get("intrinsics") is None:
        raise InvalidInput("the tracking config needs the camera's intrinsics (fx, fy, cx, cy, width, height)")
    codec.intrinsics(config["intrinsics"], 1, 1)  # fx, fy, cx, cy checked now; the size is each frame's (or the config's, which must match)
    options = defaults.localize(s, method=config.get("method"))
    k = defaults.candidates(s, config.get("candidates"))
    submaps = config.get("submaps") or None
    allowed = None
    if submaps is not None:
        if not isinstance(submaps, (list, tuple)) or not all(isinstance(x, str) for x in submaps):
            raise InvalidInput("submaps must be a list of submap ids")
        service.limit(len(submaps), s.max_submaps, f"{len(submaps)} submaps", "max_submaps")
        missing = [x for x in submaps if x not in store]
        if missing:
            err = store.not_found(missing[0])
            raise NotFound(err.message + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))
        allowed = set(submaps)
    if len(store) == 0:
        where = "" if store.site == DEFAULT_SITE else f" in site {store.site!r}"
        raise NotFound(f"no submaps are stored to track in{where}: add some (POST /submaps, lcd map build)")
    if len(service.track_sessions) >= s.track_max_sessions:
        service.metrics.limit_rejections.labels("track_max_sessions").inc()
        raise Unavailable(f"{len(service.track_sessions)} tracking sessions are open, the most this server takes (setting track_max_sessions); retry later",
                          s.retry_after_s)  # fmt: skip
    engine, spec = service.engine, service.spec

    def search(descriptors: np.ndarray, count: int) -> list[dict]:
        if allowed is None:
            return engine.executor.submit(store.search, descriptors, count).result()
        hits = engine.executor.submit(store.search, descriptors, min(len(store), max(10 * count, 50))).result()
        hits = [h for h in hits if h["id"] in allowed][:count]
        return hits or [{"id": sid, "score": 0.0} for sid in itertools.islice(sorted(allowed), count)]

    retrieval = defaults.retrieval(s)
    options["map_cache"] = service.map_cache
    with_cloud = partial(store.map_data, with_cloud=True)

    def reloc(encode, image, intrinsics, depth=None):
        load = store.map_data if depth is None else with_cloud
        return relocalize(encode, spec, image, intrinsics, search, load, k, grid_step=s.search_grid_step_px,
                          search_patch=tuple(s.search_patch_px), depth=depth, retrieval=retrieval, **options)  # fmt: skip

    session = TrackSession(service, None, allowed, config["intrinsics"], store)  # type: ignore[arg-type]
    session.tracker = Tracker(None, reloc, with_cloud, session.nearby, map_cache=service.map_cache)
    service.track_sessions.add(session)
    service.metrics.track_sessions.set(len(service.track_sessions))
    return session
