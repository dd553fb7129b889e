"""The SDK surface, written once: every method of every client builds a :class:`Call` here.

A :class:`Call` is a transport-neutral request: the operation name and its arguments,
checked and normalised (numpy arrays, encoded bytes, plain values; None = the server's
default). A call that addresses stored submaps carries its ``site`` (None: the server's ``default`` site, and
nothing is sent, so servers from before sites take it as they did). Each transport (:mod:`lcd.client.http`, :mod:`lcd.client.grpc_client`) writes
once how a call goes on its wire and how the reply comes back; :class:`SyncAPI` and
:class:`AsyncAPI` run it blocking or awaitable, with the retry policy. So the four
clients share one list of methods, signatures and docstrings.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Awaitable, Callable

import numpy as np

from lcd.codec import intrinsics_dict

from . import inputs, retry
from .results import Localization  # noqa: F401  (the documented result type)


@dataclass(frozen=True)
class Call:
    """One request: ``op`` (the method name) and ``args`` (normalised; None values are left to the server)."""

    op: str
    args: dict[str, Any] = field(default_factory=dict)

    def given(self) -> dict[str, Any]:
        return {k: v for k, v in self.args.items() if v is not None}


def _opt(value: Any, kind: type) -> Any:
    return None if value is None else kind(value)


def site_name(site: Any) -> str | None:
    """The site a call sends: its name as given (the server judges it), None for None or "" (the server's ``default``)."""
    return str(site) if site is not None and str(site) != "" else None


def delete_site(site: Any, confirm: Any) -> Call:
    if site_name(site) is None:
        raise ValueError("delete_site needs the name of the site to delete (the default site is deleted by name too: 'default')")
    return Call("delete_site", {"site": str(site), "confirm": _opt(confirm, str)})


def _image(image: Any) -> np.ndarray | bytes:
    data = inputs.read_bytes(image, "image")
    return data if data is not None else inputs.image_array(image)


def _array_or_bytes(value: Any, name: str) -> np.ndarray | bytes | None:
    if value is None:
        return None
    data = inputs.read_bytes(value, name) if inputs.is_encoded(value) else None
    return data if data is not None else inputs.as_array(value, name)


def describe_image(patches, image, keypoints, depth, intrinsics, depth_scale, patch_size) -> Call:
    if (patches is None) == (image is None):
        raise ValueError("describe_image needs either patches=(N, 64, 64, 3) or image= with keypoints=")
    if patches is not None:
        return Call("describe_image", {"patches": inputs.as_array(patches, "patches")})
    if keypoints is None:
        raise ValueError("describe_image(image=...) needs keypoints=(K, 2) pixel (x, y)")
    return Call("describe_image", {
        "image": _image(image), "keypoints": inputs.as_array(keypoints, "keypoints"), "depth": _array_or_bytes(depth, "depth"),
        "intrinsics": None if intrinsics is None else intrinsics_dict(intrinsics), "depth_scale": _opt(depth_scale, float),
        "patch_size": _opt(patch_size, int),
    })  # fmt: skip


def describe_points(patches=None, cloud=None, keypoints=None, voxel_size=None, radius=None, axes=None) -> Call:
    if (patches is None) == (cloud is None):
        raise ValueError("describe_points needs either patches=(N, 1024, 6) or cloud=(M, 6) with keypoints= or voxel_size=")
    if patches is not None:
        return Call("describe_points", {"patches": inputs.as_array(patches, "patches")})
    return Call("describe_points", {
        "cloud": _array_or_bytes(cloud, "cloud"), "keypoints": None if keypoints is None else inputs.as_array(keypoints, "keypoints"),
        "voxel_size": _opt(voxel_size, float), "radius": _opt(radius, float), "axes": None if axes is None else np.asarray(axes, np.float64),
    })  # fmt: skip


def stream_chunk(chunk: Any) -> Call:
    """A stream item: an array of point patches, or a dict {"cloud", "keypoints" | "voxel_size", "radius", "axes"}."""
    if isinstance(chunk, dict):
        unknown = set(chunk) - {"cloud", "keypoints", "voxel_size", "radius", "axes"}
        if unknown:
            raise ValueError(f"stream chunk: unknown keys {sorted(unknown)}; use cloud, keypoints, voxel_size, radius, axes")
        return describe_points(**chunk)
    return describe_points(patches=chunk)


def match(a, b, mutual, ratio, max_distance) -> Call:
    return Call("match", {"a": inputs.as_array(a, "a"), "b": inputs.as_array(b, "b"), "mutual": _opt(mutual, bool),
                          "ratio": _opt(ratio, float), "max_distance": _opt(max_distance, float)})  # fmt: skip


def localize(image, intrinsics, submap_id, cloud, axes, depth, depth_scale, max_keypoints, patch_size, ratio, reprojection_px, method=None,
             candidates=None, retrieval=None, site=None) -> Call:  # fmt: skip
    if submap_id is not None and cloud is not None:
        raise ValueError("localize takes at most one of submap_id= (a stored submap) or cloud= ((M, 6) array, PLY bytes or path); neither: retrieval")
    if intrinsics is None:
        raise ValueError("localize needs the image's intrinsics= (fx, fy, cx, cy)")
    return Call("localize", {
        "image": _image(image), "intrinsics": intrinsics_dict(intrinsics), "submap_id": _opt(submap_id, str), "cloud": _array_or_bytes(cloud, "cloud"),
        "axes": None if axes is None else np.asarray(axes, np.float64), "depth": _array_or_bytes(depth, "depth"), "depth_scale": _opt(depth_scale, float),
        "max_keypoints": _opt(max_keypoints, int), "patch_size": _opt(patch_size, int), "ratio": _opt(ratio, float),
        "reprojection_px": _opt(reprojection_px, float), "method": _opt(method, str), "candidates": _opt(candidates, int),
        "retrieval": _opt(retrieval, str), "site": site_name(site),
    })  # fmt: skip


def keyframe(kf: dict, index: int = 0) -> dict:
    """A keyframe as the transports send it: colour and depth as encoded bytes (arrays become PNG), pose (4, 4), intrinsics dict."""
    if not isinstance(kf, dict):
        raise ValueError(f"keyframes[{index}] must be a dict with color, depth, pose and intrinsics")
    unknown = set(kf) - {"color", "depth", "pose", "intrinsics", "depth_scale"}
    missing = [k for k in ("color", "depth", "pose", "intrinsics") if kf.get(k) is None]
    if unknown or missing:
        raise ValueError(f"keyframes[{index}]: missing {missing}, unknown {sorted(unknown)}; give color, depth, pose, intrinsics[, depth_scale]")
    depth, scale = inputs.depth_png(kf["depth"], _opt(kf.get("depth_scale"), float))
    pose = np.asarray(kf["pose"], np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"keyframes[{index}].pose must be (4, 4) camera-to-world, got {pose.shape}")
    return {"color": inputs.image_png(kf["color"], f"keyframes[{index}].color"), "depth": depth, "pose": pose,
            "intrinsics": intrinsics_dict(kf["intrinsics"]), "depth_scale": scale}  # fmt: skip


def add_submap(id, cloud, metadata, axes, keyframes=None, site=None) -> Call:
    if (cloud is None) == (keyframes is None):
        raise ValueError("add_submap needs exactly one of cloud= ((M, 6) array, PLY bytes or path) or keyframes= (RGB-D keyframes)")
    if keyframes is not None and not len(keyframes):
        raise ValueError("add_submap(keyframes=...) needs at least one keyframe")
    return Call("add_submap", {
        "id": str(id), "cloud": _array_or_bytes(cloud, "cloud"), "metadata": dict(metadata or {}),
        "axes": None if axes is None else np.asarray(axes, np.float64),
        "keyframes": None if keyframes is None else [keyframe(kf, i) for i, kf in enumerate(keyframes)], "site": site_name(site),
    })  # fmt: skip


def complete_depth(image, sparse_uv, sparse_z, intrinsics, grid, pose) -> Call:
    if intrinsics is None:
        raise ValueError("complete_depth needs the image's intrinsics= (fx, fy, cx, cy)")
    return Call("complete_depth", {
        "image": _image(image), "sparse_uv": inputs.as_array(sparse_uv, "sparse_uv"), "sparse_z": inputs.as_array(sparse_z, "sparse_z"),
        "intrinsics": intrinsics_dict(intrinsics), "grid": _opt(grid, int), "pose": None if pose is None else np.asarray(pose, np.float64),
    })  # fmt: skip


class API:
    """The methods of every client; ``self._call(call, timeout)`` runs one (blocking, or as an awaitable).

    Submaps live in sites, named namespaces (``lab``, ``hall-2``): every call that addresses stored submaps takes
    ``site=``, else the client's ``site`` (its constructor's), else the server's ``default`` site.
    """

    site: str | None = None  # the client's default site (None: the server's default)

    def _call(self, call: Call, timeout: float | None) -> Any:  # pragma: no cover - provided by SyncAPI / AsyncAPI
        raise NotImplementedError

    def _site(self, site: str | None) -> str | None:
        """The site of a call: ``site``, else the client's default; None (send none) for the server's ``default``."""
        return site_name(self.site if site is None else site)

    def describe_image(self, patches=None, *, image=None, keypoints=None, depth=None, intrinsics=None, depth_scale=None, patch_size=None, timeout=None):
        """Descriptors of image patches, or of patches around image keypoints.

        Args:
            patches: (N, 64, 64, 3) uint8, or float32 in [0, 1].
            image: (H, W, 3) uint8 RGB, encoded PNG/JPEG bytes, or a file path; with keypoints.
            keypoints: (K, 2) pixel (x, y).
            depth: (H, W) float32 metres or uint16 raw units, or 16-bit PNG bytes / path; with intrinsics.
            intrinsics: dict or object with fx, fy, cx, cy (width, height).
            depth_scale: raw depth units per metre (server default 1000).
            patch_size: patch footprint in pixels, instead of depth.
        Returns:
            (N, D) float32 for patches; (descriptors (K, D) float32, valid (K,) bool) for an image:
            one row per keypoint, zeros where no patch could be cut.
        """
        return self._call(describe_image(patches, image, keypoints, depth, intrinsics, depth_scale, patch_size), timeout)

    def describe_points(self, patches=None, *, cloud=None, keypoints=None, voxel_size=None, radius=None, axes=None, timeout=None):
        """Descriptors of point patches, or of cube patches of a cloud.

        Args:
            patches: (N, 1024, 6) float32, xyz normalised by the radius, rgb in [0, 1].
            cloud: (M, 6) float32 xyz metres + rgb in [0, 1] (or PLY bytes / path); with
                keypoints (K, 3) or voxel_size (m).
            radius: cube half side in metres (server default: the model's, 0.15).
            axes: the patch axes in the cloud's frame, a (3, 3) rotation or (4, 4) camera-to-cloud
                pose (default: the cloud's own axes; see the model card's ``point_axes``).
        Returns:
            (N, D) float32 for patches; for a cloud (descriptors (K, D), keypoints (K, 3), valid (K,)
            bool): one row per keypoint, zeros where the cube holds too few points.
        """
        return self._call(describe_points(patches, cloud, keypoints, voxel_size, radius, axes), timeout)

    def match(self, a, b, mutual: bool = True, ratio: float | None = None, max_distance: float | None = None, timeout=None):
        """Nearest-neighbour matches of a (N, D) in b (M, D): matches (L, 2) int64 [i, j], distances (L,) float32."""
        return self._call(match(a, b, mutual, ratio, max_distance), timeout)

    def reconstruct(self, descriptors, domain: str, timeout=None):
        """Decode (N, D) descriptors to "image" patches (N, 64, 64, 3) or "points" patches (N, 1024, 6) float32."""
        return self._call(Call("reconstruct", {"descriptors": inputs.as_array(descriptors, "descriptors"), "domain": str(domain)}), timeout)

    def add_submap(self, id: str, cloud=None, metadata: dict | None = None, axes=None, timeout=None, *, keyframes=None, site: str | None = None):
        """Store a submap in a site (default: the client's); returns its record (id, site, metadata, num_points, num_descriptors, ...).

        Args:
            cloud: (M, 6) float32 xyz metres + rgb in [0, 1], PLY bytes or a path (patches cut in ``axes``); or
            keyframes: RGB-D keyframes, dicts {color: (H, W, 3) uint8 / PNG-JPEG bytes / path, depth: (H, W)
                uint16 raw / float metres / 16-bit PNG bytes / path, pose: (4, 4) camera-to-world, intrinsics,
                depth_scale}: the server fuses their depth into the cloud and stores their SIFT features
                lifted to 3D, for feature localization.
            site: the site it goes to (default: the client's ``site``, else the server's ``default``); the same id
                in two sites is two submaps.
        """
        return self._call(add_submap(id, cloud, metadata, axes, keyframes, self._site(site)), timeout)

    def list_submaps(self, timeout=None, *, site: str | None = None):
        """Records of every submap of a site (default: the client's), sorted by id."""
        return self._call(Call("list_submaps", {"site": self._site(site)}), timeout)

    def get_submap(self, id: str, timeout=None, *, site: str | None = None):
        """The record of one submap of a site (default: the client's)."""
        return self._call(Call("get_submap", {"id": str(id), "site": self._site(site)}), timeout)

    def list_sites(self, timeout=None) -> list[dict]:
        """The sites that hold submaps, by name: [{"site", "submaps" (how many), "loaded" (its index is in the server's
        memory)}]; with API keys, only the sites the key may use."""
        return self._call(Call("list_sites"), timeout)

    def delete_site(self, site: str, *, confirm: str, timeout=None) -> int:
        """Delete a site and every submap of it (a write key that holds the site); ``confirm`` must repeat its name, as the
        server asks. Returns how many submaps were deleted."""
        return self._call(delete_site(site, confirm), timeout)

    def submap_cloud(self, id: str, max_points: int | None = None, timeout=None, *, site: str | None = None):
        """The stored coloured cloud of a submap, what a viewer draws: (N, 6) float32 xyz metres + rgb in [0, 1], at most
        ``max_points`` (server default ``LCD_SUBMAP_CLOUD_POINTS``, at most ``LCD_SUBMAP_CLOUD_MAX_POINTS``), a uniform seeded
        subset of the points stored (the descriptor points in grey for a submap stored without its cloud)."""
        return self._call(Call("submap_cloud", {"id": str(id), "max_points": _opt(max_points, int), "site": self._site(site)}), timeout)

    def submap_keyframes(self, id: str, timeout=None, *, site: str | None = None):
        """The keyframes of a submap as a viewer shows them, in order: [{"pose": (4, 4) float64 camera-to-world (OpenCV camera
        axes), "intrinsics": {fx, fy, cx, cy, width, height} of the thumbnail, "thumbnail": JPEG bytes}]; [] for a cloud submap
        or one stored before thumbnails were kept (its record's ``cameras`` still say where its keyframes were)."""
        return self._call(Call("submap_keyframes", {"id": str(id), "site": self._site(site)}), timeout)

    def delete_submap(self, id: str, timeout=None, *, site: str | None = None):
        """Delete a submap of a site (default: the client's); the same id in other sites stays."""
        return self._call(Call("delete_submap", {"id": str(id), "site": self._site(site)}), timeout)

    def search_submaps(self, image, k: int | None = None, patch_size: int | None = None, grid_step: int | None = None, timeout=None, *,
                       site: str | None = None):  # fmt: skip
        """The submaps of a site (default: the client's) most similar to an image ((H, W, 3) uint8, bytes or path), best
        first: [{"id", "score", "metadata"}]; never another site's. k, patch_size, grid_step: server defaults when None."""
        return self._call(Call("search_submaps", {"image": _image(image), "k": _opt(k, int), "patch_size": _opt(patch_size, int),
                                                  "grid_step": _opt(grid_step, int), "site": self._site(site)}), timeout)  # fmt: skip

    def localize(self, image, intrinsics, *, submap_id: str | None = None, cloud=None, axes=None, depth=None, depth_scale: float | None = None,
                 max_keypoints: int | None = None, patch_size: int | None = None, ratio: float | None = None,
                 reprojection_px: float | None = None, method: str | None = None, candidates: int | None = None, retrieval: str | None = None,
                 timeout=None, site: str | None = None):  # fmt: skip
        """The camera pose of an image: in a stored submap, a given cloud, or (neither) the best submaps of a site.

        Args:
            image: (H, W, 3) uint8 RGB, encoded PNG/JPEG bytes, or a file path.
            intrinsics: dict or object with fx, fy, cx, cy (width, height).
            submap_id: a stored submap; or
            cloud: (M, 6) float32 xyz metres + rgb in [0, 1], PLY bytes or a path, with its patch ``axes``;
                neither: the ``candidates`` best submaps by retrieval are tried, the most inliers wins.
            method: "auto" (server default: keyframe features where a submap has them; elsewhere registration
                when ``depth`` is given, LCD 2D-3D without), "features", "lcd" or "registration".
            depth: optional (H, W) depth of the image, registered to it (float metres / uint16 raw with
                ``depth_scale``, or 16-bit PNG): registration of the frame's depth cloud to submaps stored as clouds
                (LCD 3D + FPFH hypotheses, colored ICP; the result's ``fitness``, ``inlier_rmse`` and
                ``thresholds``), and the LCD 2D footprint instead of a fixed patch_size.
            retrieval: with depth, candidates by "image", "cloud" (the depth cloud's LCD descriptors) or "fused"
                (server default: cloud).
            max_keypoints, patch_size, ratio, reprojection_px, candidates: server defaults when None.
            site: whose submaps (default: the client's ``site``, else the server's ``default``); sent with a ``cloud``
                too, where it only decides which key may make the call.
        Returns:
            :class:`~lcd.client.results.Localization` (``success=False`` with a ``reason`` when no pose is found;
            ``submap_id``, ``method`` and every ``candidates`` outcome).
        """
        call = localize(image, intrinsics, submap_id, cloud, axes, depth, depth_scale, max_keypoints, patch_size, ratio, reprojection_px, method, candidates,
                        retrieval, self._site(site))  # fmt: skip
        return self._call(call, timeout)

    def complete_depth(self, image, sparse_uv, sparse_z, intrinsics, *, grid: int | None = None, pose=None, timeout=None):
        """Dense depth of an image from sparse samples, through the model's 3D decoder.

        Args:
            image: (H, W, 3) uint8 RGB, encoded PNG/JPEG bytes, or a file path.
            sparse_uv: (S, 2) pixel (x, y); sparse_z: (S,) metres > 0.
            intrinsics: dict or object with fx, fy, cx, cy.
            grid: the patch grid (server default); pose: (4, 4) camera-to-map, only for a world-axes model.
        Returns:
            (H, W) float32 metres, 0 where unknown.
        """
        return self._call(complete_depth(image, sparse_uv, sparse_z, intrinsics, grid, pose), timeout)

    def model_card(self, timeout=None):
        """The served model's card (model.json)."""
        return self._call(Call("model_card"), timeout)

    def track(self, frames, intrinsics, *, method: str | None = None, submaps=None, candidates: int | None = None, window: int | None = 2,
              timeout: float | None = None, site: str | None = None):  # fmt: skip
        """Track a camera against the stored map: one pose per frame, as a stream (gRPC ``Track``; the HTTP
        clients use the ``/track`` WebSocket).

        Args:
            frames: an iterable (async clients: also an async iterable) of images ((H, W, 3) uint8 RGB, encoded
                JPEG / PNG bytes, or paths), (image, timestamp) pairs, or dicts {image, timestamp, intrinsics, depth,
                depth_scale} (timestamps in seconds scale the motion prior; a frame's intrinsics replace the session's;
                a frame's depth, registered to its image, makes it tracked by colored ICP against the submaps' clouds).
            intrinsics: the camera's {fx, fy, cx, cy, width, height} (or an object with those attributes).
            method: how frames are relocalized: "auto" (default), "features", "lcd" or "registration";
            submaps: track only in these submap ids; candidates: submaps tried at each relocalization.
            site: whose submaps (default: the client's ``site``, else the server's ``default``).
            window: frames sent and not yet answered, at most (2: the server always has the next frame and drops
                none); None: send as fast as ``frames`` yields (a live camera; the server drops the oldest waiting
                frames when behind and says so in ``TrackResult.dropped``).
            timeout: seconds to wait for any one result (default: no limit). Not retried.
        Returns:
            an iterator (async clients: an async iterator) of :class:`~lcd.client.results.TrackResult`, one per
            processed frame, in order. A stream the server refuses (no key, a bad config, too many sessions, an
            idle stream) raises :class:`~lcd.client.errors.LCDError`.
        """
        from . import track

        return self._track(track.config(intrinsics, method, submaps, candidates, self._site(site)), frames, window, timeout)


class SyncAPI(API):
    """Runs each call blocking: ``self._send(call, timeout)`` (the transport's) with the retry policy."""

    retry: retry.Retry

    def build_map(self, scan, name: str | None = None, *, frames=None, exclude: str | None = None, submap_frames: int = 30, overlap: int = 10,
                  keyframe_stride: int = 3, metadata: dict | None = None, progress: bool = True, on_submap=None, timeout=None,
                  site: str | None = None) -> list[dict]:  # fmt: skip
        """Build a map of an RGB-D scan: its submaps of consecutive frames, uploaded with their keyframes.

        Args:
            scan: a scan folder or capture file in any format of :mod:`lcd.scans` (or an opened Scan) with depth and poses.
            name: the submaps' id prefix and ``metadata.map`` (default: the folder's name); a map
                built again under its name replaces its submaps (stale ones are deleted at the end).
            frames: a frame range 'a:b'; exclude: frames left out ('90:111,200'), e.g. held-out queries.
            submap_frames, overlap: frames per submap and frames neighbours share; keyframe_stride:
                every n-th frame of a submap is uploaded.
            progress: a progress bar on stderr; on_submap(record): called after each stored submap.
            site: the site the map goes to (default: the client's ``site``, else the server's ``default``); a
                rebuild replaces the map's submaps in that site only.
        Returns:
            the stored records, in order. A scan without depth or poses fails before any upload.
        """
        from .maps import plan, progress as bar, stale

        p = plan(scan, name, frames=frames, exclude=exclude, submap_frames=submap_frames, overlap=overlap, keyframe_stride=keyframe_stride, metadata=metadata)
        site, records = self._site(site), []
        with bar(len(p.submaps), progress) as b:
            for sub in p.submaps:
                records.append(self._call(add_submap(sub.id, None, sub.metadata, None, sub.keyframes(), site), timeout))
                b.update(1)
                if on_submap is not None:
                    on_submap(records[-1])
        for sid in stale(p, self.list_submaps(timeout=timeout, site=site or "")):
            self.delete_submap(sid, timeout=timeout, site=site or "")
        return records

    def _send(self, call: Call, timeout: float | None) -> Any:  # pragma: no cover - the transport's
        raise NotImplementedError

    def _call(self, call: Call, timeout: float | None) -> Any:
        return retry.call(self.retry, lambda: self._send(call, timeout))

    def close(self) -> None:  # pragma: no cover - the transport's
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class AsyncAPI(API):
    """Runs each call as an awaitable: ``await self._send(call, timeout)`` with the retry policy."""

    retry: retry.Retry

    async def build_map(self, scan, name: str | None = None, *, frames=None, exclude: str | None = None, submap_frames: int = 30, overlap: int = 10,
                        keyframe_stride: int = 3, metadata: dict | None = None, progress: bool = True, on_submap=None, timeout=None,
                        site: str | None = None) -> list[dict]:  # fmt: skip
        """See :meth:`SyncAPI.build_map`; awaitable."""
        from .maps import plan, progress as bar, stale

        p = plan(scan, name, frames=frames, exclude=exclude, submap_frames=submap_frames, overlap=overlap, keyframe_stride=keyframe_stride, metadata=metadata)
        site, records = self._site(site), []
        with bar(len(p.submaps), progress) as b:
            for sub in p.submaps:
                records.append(await self._call(add_submap(sub.id, None, sub.metadata, None, sub.keyframes(), site), timeout))
                b.update(1)
                if on_submap is not None:
                    on_submap(records[-1])
        for sid in stale(p, await self.list_submaps(timeout=timeout, site=site or "")):
            await self.delete_submap(sid, timeout=timeout, site=site or "")
        return records

    async def _send(self, call: Call, timeout: float | None) -> Any:  # pragma: no cover - the transport's
        raise NotImplementedError

    def _call(self, call: Call, timeout: float | None) -> Awaitable[Any]:
        send: Callable[[], Awaitable[Any]] = lambda: self._send(call, timeout)  # noqa: E731
        return retry.acall(self.retry, send)

    async def close(self) -> None:  # pragma: no cover - the transport's
        raise NotImplementedError

    async def __aenter__(self):
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()
