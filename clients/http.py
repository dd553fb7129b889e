"""HTTP client of the LCD service (the REST API): numpy in, numpy out.

Mirrors :mod:`lcd.client.grpc_client` method for method; both raise :class:`LCDError`.

    from lcd.client import LCDClient
    with LCDClient("http://localhost:8000") as client:
        d = client.describe_image(patches=patches)                 # (N, 64, 64, 3) -> (N, D)
        d, valid = client.describe_image(image="scene.png", keypoints=kp, patch_size=32)
        loc = client.localize("query.png", intrinsics, submap_id="room-1")   # loc.success, loc.pose (4, 4)
        depth = client.complete_depth("query.png", uv, z, intrinsics)        # (H, W) float32

Arrays travel as JSON NDArrays (:mod:`lcd.arrays`); encoded images and PLY files as
multipart uploads. Each call's ``timeout`` is sent as ``X-Request-Timeout`` (the
server's deadline for the request) and the client waits a little longer, so an
expired request comes back as the server's 504. 503s (queue full, draining) and
refused connections are retried with bounded exponential backoff.
"""

from __future__ import annotations

import json
from urllib.parse import quote
from typing import Any, AsyncIterable, AsyncIterator, Iterable, Iterator

import httpx
import numpy as np

from lcd import arrays

from . import inputs, retry
from .errors import LCDError
from .results import Localization

TIMEOUT_HEADER = "X-Request-Timeout"
TIMEOUT_GRACE = 1.0  # seconds the client waits beyond the server-side deadline


def _encode(value: Any) -> Any:
    return arrays.encode(inputs.as_array(value, "array"))


def _decode(payload: Any) -> np.ndarray:
    return arrays.decode(payload, "reply")


def _error(response: httpx.Response) -> LCDError:
    code, message = None, response.text or response.reason_phrase
    try:
        body = response.json()
        code, message = body["error"].get("code"), body["error"].get("message", message)
    except (ValueError, KeyError, TypeError, AttributeError):
        pass
    retry_after = response.headers.get("retry-after")
    try:
        retry_after = float(retry_after) if retry_after is not None else None
    except ValueError:
        retry_after = None
    return LCDError.from_http(response.status_code, message, code, retry_after)


def _transport_error(exc: httpx.HTTPError, url: str) -> LCDError:
    if isinstance(exc, httpx.TimeoutException):
        return LCDError(504, "DEADLINE_EXCEEDED", f"no reply from {url} in time ({type(exc).__name__})")
    # like gRPC: an unreachable server is UNAVAILABLE, and worth retrying
    return LCDError(503, "UNAVAILABLE", f"cannot reach {url}: {type(exc).__name__}: {exc}")


# -- requests and replies (shared by the sync and async clients) ------------------------
class _Req:
    """One HTTP request: method, path, and a JSON body or multipart files + fields."""

    __slots__ = ("method", "path", "json", "files", "data")

    def __init__(self, method: str, path: str, json: Any = None, files: dict | None = None, data: dict | None = None):
        self.method, self.path, self.json, self.files, self.data = method, path, json, files, data


def _image_req(patches, image, keypoints, depth, intrinsics, depth_scale, patch_size) -> _Req:
    if (patches is None) == (image is None):
        raise ValueError("describe_image needs either patches=(N, 64, 64, 3) or image= with keypoints=")
    if patches is not None:
        return _Req("POST", "/describe/image", {"patches": _encode(patches)})
    if keypoints is None:
        raise ValueError("describe_image(image=...) needs keypoints=(K, 2) pixel (x, y)")
    keypoints = inputs.as_array(keypoints, "keypoints")
    encoded = inputs.read_bytes(image, "image")
    if encoded is None:  # an array: everything as JSON
        body: dict[str, Any] = {"image": _encode(inputs.image_array(image)), "keypoints": _encode(keypoints)}
        if depth is not None:
            depth_bytes = inputs.read_bytes(depth, "depth")
            if depth_bytes is not None:
                raise ValueError("with an image array, give depth as an array too (PNG bytes go with image bytes)")
            body["depth"] = _encode(depth)
        if intrinsics is not None:
            body["intrinsics"] = inputs.intrinsics_dict(intrinsics)
        if depth_scale is not None:
            body["depth_scale"] = float(depth_scale)
        if patch_size is not None:
            body["patch_size"] = int(patch_size)
        return _Req("POST", "/describe/image", body)
    files = {"image": ("image", encoded, "application/octet-stream")}
    data = {"keypoints": json.dumps(np.asarray(keypoints, np.float64).tolist())}
    if depth is not None:
        depth_bytes, depth_scale = inputs.depth_png(depth, depth_scale)
        files["depth"] = ("depth.png", depth_bytes, "image/png")
    if intrinsics is not None:
        data["intrinsics"] = json.dumps(inputs.intrinsics_dict(intrinsics))
    if depth_scale is not None:
        data["depth_scale"] = repr(float(depth_scale))
    if patch_size is not None:
        data["patch_size"] = str(int(patch_size))
    return _Req("POST", "/describe/image", files=files, data=data)


def _image_reply(body: dict, with_keypoints: bool):
    descriptors = _decode(body["descriptors"])
    if with_keypoints:
        return descriptors, np.asarray(body["valid"], dtype=bool)
    return descriptors


def _points_req(patches=None, cloud=None, keypoints=None, voxel_size=None, radius=None) -> _Req:
    if (patches is None) == (cloud is None):
        raise ValueError("describe_points needs either patches=(N, 1024, 6) or cloud=(M, 6) with keypoints= or voxel_size=")
    if patches is not None:
        return _Req("POST", "/describe/points", {"patches": _encode(patches)})
    ply = inputs.read_bytes(cloud, "cloud")
    if ply is not None:  # a PLY file
        data = {}
        if keypoints is not None:
            data["keypoints"] = json.dumps(np.asarray(keypoints, np.float64).tolist())
        if voxel_size is not None:
            data["voxel_size"] = repr(float(voxel_size))
        if radius is not None:
            data["radius"] = repr(float(radius))
        return _Req("POST", "/describe/points", files={"cloud": ("cloud.ply", ply, "application/octet-stream")}, data=data)
    body: dict[str, Any] = {"cloud": _encode(cloud)}
    if keypoints is not None:
        body["keypoints"] = _encode(keypoints)
    if voxel_size is not None:
        body["voxel_size"] = float(voxel_size)
    if radius is not None:
        body["radius"] = float(radius)
    return _Req("POST", "/describe/points", body)


def _chunk_req(chunk: Any) -> tuple[_Req, bool]:
    if isinstance(chunk, dict):
        unknown = set(chunk) - {"cloud", "keypoints", "voxel_size", "radius"}
        if unknown:
            raise ValueError(f"stream chunk: unknown keys {sorted(unknown)}; use cloud, keypoints, voxel_size, radius")
        return _points_req(**chunk), True
    return _points_req(patches=chunk), False


def _points_reply(body: dict, is_cloud: bool):
    descriptors = _decode(body["descriptors"])
    if is_cloud:
        return descriptors, _decode(body["keypoints"])
    return descriptors


def _match_req(a, b, mutual, ratio, max_distance) -> _Req:
    return _Req("POST", "/match", {"a": _encode(a), "b": _encode(b), "mutual": bool(mutual),
                                   "ratio": None if ratio is None else float(ratio),
                                   "max_distance": None if max_distance is None else float(max_distance)})


def _match_reply(body: dict) -> tuple[np.ndarray, np.ndarray]:
    matches = np.asarray(body["matches"], dtype=np.int64).reshape(-1, 2)
    return matches, np.asarray(body["distances"], dtype=np.float32)


def _search_req(image, k: int, patch_size: int | None, grid_step: int | None) -> _Req:
    grid = {name: int(v) for name, v in (("patch_size", patch_size), ("grid_step", grid_step)) if v is not None}
    encoded = inputs.read_bytes(image, "image")
    if encoded is None:
        return _Req("POST", "/submaps/search", {"image": _encode(inputs.image_array(image)), "k": int(k), **grid})
    data = {"k": str(int(k)), **{name: str(v) for name, v in grid.items()}}
    return _Req("POST", "/submaps/search", files={"image": ("image", encoded, "application/octet-stream")}, data=data)


def _localize_req(image, intrinsics, submap_id, cloud, depth, depth_scale, max_keypoints, patch_size, ratio, reprojection_px) -> _Req:
    if (submap_id is None) == (cloud is None):
        raise ValueError("localize needs exactly one of submap_id= (a stored submap) or cloud= ((M, 6) array, PLY bytes or path)")
    if intrinsics is None:
        raise ValueError("localize needs the image's intrinsics= (fx, fy, cx, cy)")
    options = {name: v for name, v in (("max_keypoints", max_keypoints), ("patch_size", patch_size), ("ratio", ratio),
                                       ("reprojection_px", reprojection_px), ("depth_scale", depth_scale)) if v is not None}
    options = {k: (int(v) if k in ("max_keypoints", "patch_size") else float(v)) for k, v in options.items()}
    if not any(inputs.is_encoded(v) for v in (image, cloud, depth)):  # arrays only: one JSON body
        body: dict[str, Any] = {"image": _encode(inputs.image_array(image)), "intrinsics": inputs.intrinsics_dict(intrinsics), **options}
        if submap_id is not None:
            body["submap_id"] = str(submap_id)
        else:
            body["cloud"] = _encode(cloud)
        if depth is not None:
            body["depth"] = _encode(depth)
        return _Req("POST", "/localize", body)
    # a file somewhere: multipart, the arrays encoded as files too (PNG, PLY, 16-bit PNG)
    files = {"image": ("image", inputs.image_png(image), "application/octet-stream")}
    data = {"intrinsics": json.dumps(inputs.intrinsics_dict(intrinsics))}
    if submap_id is not None:
        data["submap_id"] = str(submap_id)
    else:
        ply = inputs.read_bytes(cloud, "cloud") if inputs.is_encoded(cloud) else inputs.encode_ply(inputs.as_array(cloud, "cloud"))
        files["cloud"] = ("cloud.ply", ply, "application/octet-stream")
    if depth is not None:
        depth_bytes, scale = inputs.depth_png(depth, options.get("depth_scale"))
        files["depth"] = ("depth.png", depth_bytes, "image/png")
        if scale is not None:
            options["depth_scale"] = scale
    data.update({k: repr(v) if isinstance(v, float) else str(v) for k, v in options.items()})
    return _Req("POST", "/localize", files=files, data=data)


def _localization(body: dict) -> Localization:
    pose = body.get("pose")
    return Localization(
        success=bool(body["success"]), reason=str(body["reason"]), pose=None if pose is None else np.asarray(pose, np.float64),
        num_inliers=int(body["num_inliers"]), num_matches=int(body["num_matches"]), num_keypoints=int(body["num_keypoints"]),
        num_points=int(body["num_points"]), uv=_decode(body["uv"]), xyz=_decode(body["xyz"]),
        inliers=np.asarray(body["inliers"], dtype=bool).reshape(-1), model=str(body.get("model", "")),
    )


def _depth_req(image, sparse_uv, sparse_z, intrinsics, grid, pose) -> _Req:
    if intrinsics is None:
        raise ValueError("complete_depth needs the image's intrinsics= (fx, fy, cx, cy)")
    uv, z = inputs.as_array(sparse_uv, "sparse_uv"), inputs.as_array(sparse_z, "sparse_z")
    if not inputs.is_encoded(image):
        body: dict[str, Any] = {"image": _encode(inputs.image_array(image)), "sparse_uv": _encode(uv), "sparse_z": _encode(z),
                                "intrinsics": inputs.intrinsics_dict(intrinsics)}
        if grid is not None:
            body["grid"] = int(grid)
        if pose is not None:
            body["pose"] = _encode(np.asarray(pose, np.float64))
        return _Req("POST", "/depth/complete", body)
    data = {"sparse_uv": json.dumps(np.asarray(uv, np.float64).tolist()), "sparse_z": json.dumps(np.asarray(z, np.float64).tolist()),
            "intrinsics": json.dumps(inputs.intrinsics_dict(intrinsics))}
    if grid is not None:
        data["grid"] = str(int(grid))
    if pose is not None:
        data["pose"] = json.dumps(np.asarray(pose, np.float64).tolist())
    return _Req("POST", "/depth/complete", files={"image": ("image", inputs.read_bytes(image, "image"), "application/octet-stream")}, data=data)


class _Base:
    def __init__(self, url: str, timeout: float | None, retries: int | retry.Retry, headers: dict | None):
        if not url.startswith(("http://", "https://")):
            url = "http://" + url
        self.url = url.rstrip("/")
        self.timeout = timeout
        self.retry = retry.as_retry(retries)
        self.headers = dict(headers or {})

    def _kwargs(self, req: _Req, timeout: float | None) -> dict:
        timeout = self.timeout if timeout is None else timeout
        headers = {}
        if timeout is not None:
            headers[TIMEOUT_HEADER] = repr(float(timeout))
        kwargs: dict[str, Any] = {"headers": headers, "timeout": None if timeout is None else timeout + TIMEOUT_GRACE}
        if req.json is not None:
            kwargs["content"] = json.dumps(req.json).encode()
            headers["Content-Type"] = "application/json"
        if req.files is not None:
            kwargs["files"] = req.files
            kwargs["data"] = req.data or {}
        return kwargs


# -- sync -------------------------------------------------------------------------------
class LCDClient(_Base):
    """Blocking HTTP client.

    Args:
        url: ``"http://host:8000"``.
        timeout: default seconds per call (also the server-side deadline); None for none.
        retries: extra attempts on 503 / unreachable (int), or a :class:`~lcd.client.retry.Retry`.
        headers: extra headers for every request.
        transport: an ``httpx`` transport (tests, proxies).
    """

    def __init__(self, url: str = "http://localhost:8000", timeout: float | None = 30.0, retries: int | retry.Retry = 3,
                 headers: dict | None = None, transport: httpx.BaseTransport | None = None):
        super().__init__(url, timeout, retries, headers)
        self.http = httpx.Client(base_url=self.url, headers=self.headers, transport=transport)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> "LCDClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _send(self, req: _Req, timeout: float | None = None, ok: tuple[int, ...] = (200,)) -> httpx.Response:
        kwargs = self._kwargs(req, timeout)

        def once() -> httpx.Response:
            try:
                response = self.http.request(req.method, req.path, **kwargs)
            except httpx.HTTPError as exc:
                raise _transport_error(exc, self.url + req.path) from None
            if response.status_code not in ok:
                raise _error(response)
            return response

        return retry.call(self.retry, once)

    def _json(self, req: _Req, timeout: float | None = None) -> Any:
        return self._send(req, timeout).json()

    def describe_image(self, patches=None, *, image=None, keypoints=None, depth=None, intrinsics=None, depth_scale=None, patch_size=None, timeout=None):
        """Descriptors of image patches, or of patches around image keypoints.

        Args:
            patches: (N, 64, 64, 3) uint8, or float32 in [0, 1].
            image: (H, W, 3) uint8 RGB, encoded PNG/JPEG bytes, or a file path; with keypoints.
            keypoints: (K, 2) pixel (x, y).
            depth: (H, W) float32 metres or uint16 raw units, or 16-bit PNG bytes / path; with intrinsics.
            intrinsics: dict or object with fx, fy, cx, cy, width, height.
            depth_scale: raw depth units per metre (server default 1000).
            patch_size: patch footprint in pixels, instead of depth.
        Returns:
            (N, D) float32 for patches; (descriptors (K, D) float32, valid (K,) bool) for an image.
        """
        req = _image_req(patches, image, keypoints, depth, intrinsics, depth_scale, patch_size)
        return _image_reply(self._json(req, timeout), patches is None)

    def describe_points(self, patches=None, *, cloud=None, keypoints=None, voxel_size=None, radius=None, timeout=None):
        """Descriptors of point patches, or of cube patches of a cloud.

        Args:
            patches: (N, 1024, 6) float32, xyz normalised by the radius, rgb in [0, 1].
            cloud: (M, 6) float32 xyz metres + rgb in [0, 1] (or PLY bytes / path); with
                keypoints (K, 3) or voxel_size (m).
            radius: cube half side in metres (server default 0.15).
        Returns:
            (N, D) float32 for patches; (descriptors (L, D), keypoints (L, 3)) for a cloud.
        """
        return _points_reply(self._json(_points_req(patches, cloud, keypoints, voxel_size, radius), timeout), cloud is not None)

    def describe_points_stream(self, chunks: Iterable[Any], timeout: float | None = None) -> Iterator[Any]:
        """One request per chunk, in order (REST has no stream); same items as
        :meth:`LCDGrpcClient.describe_points_stream`. ``timeout`` applies per chunk."""
        for chunk in chunks:
            req, is_cloud = _chunk_req(chunk)
            yield _points_reply(self._json(req, timeout), is_cloud)

    def match(self, a, b, mutual: bool = True, ratio: float | None = None, max_distance: float | None = None, timeout=None) -> tuple[np.ndarray, np.ndarray]:
        """Nearest-neighbour matches of a (N, D) in b (M, D): matches (L, 2) int64, distances (L,) float32."""
        return _match_reply(self._json(_match_req(a, b, mutual, ratio, max_distance), timeout))

    def reconstruct(self, descriptors, domain: str, timeout=None) -> np.ndarray:
        """Decode (N, D) descriptors to "image" patches (N, 64, 64, 3) or "points" patches (N, 1024, 6)."""
        return _decode(self._json(_Req("POST", "/reconstruct", {"descriptors": _encode(descriptors), "domain": domain}), timeout)["patches"])

    def add_submap(self, id: str, cloud, metadata: dict | None = None, timeout=None) -> dict:
        """Store a submap of a (M, 6) cloud; returns its record (id, metadata, num_points, num_descriptors, ...)."""
        return self._json(_Req("POST", "/submaps", {"id": str(id), "cloud": _encode(cloud), "metadata": metadata or {}}), timeout)

    def list_submaps(self, timeout=None) -> list[dict]:
        return self._json(_Req("GET", "/submaps"), timeout)["submaps"]

    def get_submap(self, id: str, timeout=None) -> dict:
        return self._json(_Req("GET", f"/submaps/{quote(str(id), safe='')}"), timeout)

    def delete_submap(self, id: str, timeout=None) -> None:
        self._send(_Req("DELETE", f"/submaps/{quote(str(id), safe='')}"), timeout)

    def search_submaps(self, image, k: int = 5, patch_size: int | None = None, grid_step: int | None = None, timeout=None) -> list[dict]:
        """Submaps most similar to an image ((H, W, 3) uint8, bytes or path), best first:
        [{"id", "score", "metadata"}]. patch_size / grid_step: the image grid (server defaults)."""
        return self._json(_search_req(image, k, patch_size, grid_step), timeout)

    def localize(self, image, intrinsics, *, submap_id: str | None = None, cloud=None, depth=None, depth_scale: float | None = None,
                 max_keypoints: int | None = None, patch_size: int | None = None, ratio: float | None = None,
                 reprojection_px: float | None = None, timeout=None) -> Localization:
        """The camera pose of an image in a stored submap or a given cloud (2D-3D matches + PnP RANSAC).

        Args:
            image: (H, W, 3) uint8 RGB, encoded PNG/JPEG bytes, or a file path.
            intrinsics: dict or object with fx, fy, cx, cy (width, height).
            submap_id: a stored submap; or
            cloud: (M, 6) float32 xyz metres + rgb in [0, 1], PLY bytes or a path.
            depth: optional (H, W) depth of the image (float metres / uint16 raw, or 16-bit PNG):
                the 2D patch footprint from depth instead of a fixed patch_size.
            max_keypoints, patch_size, ratio, reprojection_px: server defaults when None.
        Returns:
            :class:`~lcd.client.results.Localization` (``success=False`` with a ``reason`` when no pose is found).
        """
        req = _localize_req(image, intrinsics, submap_id, cloud, depth, depth_scale, max_keypoints, patch_size, ratio, reprojection_px)
        return _localization(self._json(req, timeout))

    def complete_depth(self, image, sparse_uv, sparse_z, intrinsics, *, grid: int | None = None, pose=None, timeout=None) -> np.ndarray:
        """Dense depth of an image from sparse samples, through the model's 3D decoder.

        Args:
            image: (H, W, 3) uint8 RGB, encoded PNG/JPEG bytes, or a file path.
            sparse_uv: (S, 2) pixel (x, y); sparse_z: (S,) metres > 0.
            intrinsics: dict or object with fx, fy, cx, cy.
            grid: the patch grid (server default); pose: optional (4, 4) camera-to-world.
        Returns:
            (H, W) float32 metres, 0 where unknown.
        """
        return _decode(self._json(_depth_req(image, sparse_uv, sparse_z, intrinsics, grid, pose), timeout)["depth"])

    def model_card(self, timeout=None) -> dict:
        """The served model's card (model.json)."""
        return self._json(_Req("GET", "/models"), timeout)

    def _probe(self, path: str, timeout: float | None) -> bool:
        try:
            response = self.http.get(path, timeout=(self.timeout if timeout is None else timeout) or 5.0)
        except httpx.HTTPError:
            return False
        return response.status_code == 200

    def health(self, timeout=None) -> bool:
        """True when the server answers /healthz (alive, ready or not)."""
        return self._probe("/healthz", timeout)

    def ready(self, timeout=None) -> bool:
        """True when /readyz is 200 (models loaded and warmed up, not draining)."""
        return self._probe("/readyz", timeout)


# -- async ------------------------------------------------------------------------------
class AsyncLCDClient(_Base):
    """asyncio HTTP client (``httpx.AsyncClient``); same methods as :class:`LCDClient`, awaitable."""

    def __init__(self, url: str = "http://localhost:8000", timeout: float | None = 30.0, retries: int | retry.Retry = 3,
                 headers: dict | None = None, transport: httpx.AsyncBaseTransport | None = None):
        super().__init__(url, timeout, retries, headers)
        self.http = httpx.AsyncClient(base_url=self.url, headers=self.headers, transport=transport)

    async def close(self) -> None:
        await self.http.aclose()

    async def __aenter__(self) -> "AsyncLCDClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def _send(self, req: _Req, timeout: float | None = None, ok: tuple[int, ...] = (200,)) -> httpx.Response:
        kwargs = self._kwargs(req, timeout)

        async def once() -> httpx.Response:
            try:
                response = await self.http.request(req.method, req.path, **kwargs)
            except httpx.HTTPError as exc:
                raise _transport_error(exc, self.url + req.path) from None
            if response.status_code not in ok:
                raise _error(response)
            return response

        return await retry.acall(self.retry, once)

    async def _json(self, req: _Req, timeout: float | None = None) -> Any:
        return (await self._send(req, timeout)).json()

    async def describe_image(self, patches=None, *, image=None, keypoints=None, depth=None, intrinsics=None, depth_scale=None, patch_size=None, timeout=None):
        """See :meth:`LCDClient.describe_image`."""
        req = _image_req(patches, image, keypoints, depth, intrinsics, depth_scale, patch_size)
        return _image_reply(await self._json(req, timeout), patches is None)

    async def describe_points(self, patches=None, *, cloud=None, keypoints=None, voxel_size=None, radius=None, timeout=None):
        """See :meth:`LCDClient.describe_points`."""
        return _points_reply(await self._json(_points_req(patches, cloud, keypoints, voxel_size, radius), timeout), cloud is not None)

    async def describe_points_stream(self, chunks: Iterable[Any] | AsyncIterable[Any], timeout: float | None = None) -> AsyncIterator[Any]:
        """See :meth:`LCDClient.describe_points_stream`; ``chunks`` may be an async iterable."""
        if hasattr(chunks, "__aiter__"):
            async for chunk in chunks:
                req, is_cloud = _chunk_req(chunk)
                yield _points_reply(await self._json(req, timeout), is_cloud)
        else:
            for chunk in chunks:
                req, is_cloud = _chunk_req(chunk)
                yield _points_reply(await self._json(req, timeout), is_cloud)

    async def match(self, a, b, mutual: bool = True, ratio: float | None = None, max_distance: float | None = None, timeout=None):
        return _match_reply(await self._json(_match_req(a, b, mutual, ratio, max_distance), timeout))

    async def reconstruct(self, descriptors, domain: str, timeout=None) -> np.ndarray:
        return _decode((await self._json(_Req("POST", "/reconstruct", {"descriptors": _encode(descriptors), "domain": domain}), timeout))["patches"])

    async def add_submap(self, id: str, cloud, metadata: dict | None = None, timeout=None) -> dict:
        return await self._json(_Req("POST", "/submaps", {"id": str(id), "cloud": _encode(cloud), "metadata": metadata or {}}), timeout)

    async def list_submaps(self, timeout=None) -> list[dict]:
        return (await self._json(_Req("GET", "/submaps"), timeout))["submaps"]

    async def get_submap(self, id: str, timeout=None) -> dict:
        return await self._json(_Req("GET", f"/submaps/{quote(str(id), safe='')}"), timeout)

    async def delete_submap(self, id: str, timeout=None) -> None:
        await self._send(_Req("DELETE", f"/submaps/{quote(str(id), safe='')}"), timeout)

    async def search_submaps(self, image, k: int = 5, patch_size: int | None = None, grid_step: int | None = None, timeout=None) -> list[dict]:
        return await self._json(_search_req(image, k, patch_size, grid_step), timeout)

    async def localize(self, image, intrinsics, *, submap_id: str | None = None, cloud=None, depth=None, depth_scale: float | None = None,
                       max_keypoints: int | None = None, patch_size: int | None = None, ratio: float | None = None,
                       reprojection_px: float | None = None, timeout=None) -> Localization:
        """See :meth:`LCDClient.localize`."""
        req = _localize_req(image, intrinsics, submap_id, cloud, depth, depth_scale, max_keypoints, patch_size, ratio, reprojection_px)
        return _localization(await self._json(req, timeout))

    async def complete_depth(self, image, sparse_uv, sparse_z, intrinsics, *, grid: int | None = None, pose=None, timeout=None) -> np.ndarray:
        """See :meth:`LCDClient.complete_depth`."""
        return _decode((await self._json(_depth_req(image, sparse_uv, sparse_z, intrinsics, grid, pose), timeout))["depth"])

    async def model_card(self, timeout=None) -> dict:
        return await self._json(_Req("GET", "/models"), timeout)

    async def _probe(self, path: str, timeout: float | None) -> bool:
        try:
            response = await self.http.get(path, timeout=(self.timeout if timeout is None else timeout) or 5.0)
        except httpx.HTTPError:
            return False
        return response.status_code == 200

    async def health(self, timeout=None) -> bool:
        return await self._probe("/healthz", timeout)

    async def ready(self, timeout=None) -> bool:
        return await self._probe("/readyz", timeout)
