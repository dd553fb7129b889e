"""HTTP transport of the SDK (the REST API): how a :class:`~lcd.client.calls.Call` goes on the wire and comes back.

    from lcd.client import LCDClient
    with LCDClient("http://localhost:8000") as client:
        d = client.describe_image(patches=patches)                 # (N, 64, 64, 3) -> (N, D)
        d, valid = client.describe_image(image="scene.png", keypoints=kp, patch_size=32)
        loc = client.localize("query.png", intrinsics, submap_id="room-1")   # loc.success, loc.pose (4, 4)

A call's arguments become one JSON body (arrays as NDArrays, :mod:`lcd.arrays`), or a
multipart body when one of them is encoded bytes (an image file, a depth PNG, a PLY): the
bytes as file parts, the rest as JSON text parts; the server reads both into the same
request model. A call with a ``site`` goes to the same route under ``/sites/{site}`` (none: the unprefixed route, the
site ``default``). Each call's ``timeout`` is sent as ``X-Request-Timeout`` (the server's
deadline) and the client waits a little longer, so an expired request comes back as the
server's 504. 503s and refused connections are retried with bounded exponential backoff.
"""

from __future__ import annotations

import base64
import json
from typing import Any, AsyncIterable, AsyncIterator, Iterable, Iterator
from urllib.parse import quote

import httpx
import numpy as np

from lcd import arrays

from . import retry, track
from .calls import AsyncAPI, Call, SyncAPI, site_name, stream_chunk
from .errors import LCDError
from .results import localization

TIMEOUT_HEADER = "X-Request-Timeout"
TIMEOUT_GRACE = 1.0  # seconds the client waits beyond the server-side deadline

ROUTES = {
    "describe_image": ("POST", "/describe/image"),
    "describe_points": ("POST", "/describe/points"),
    "match": ("POST", "/match"),
    "reconstruct": ("POST", "/reconstruct"),
    "add_submap": ("POST", "/submaps"),
    "list_submaps": ("GET", "/submaps"),
    "get_submap": ("GET", "/submaps/{id}"),
    "submap_cloud": ("GET", "/submaps/{id}/cloud"),
    "submap_keyframes": ("GET", "/submaps/{id}/keyframes"),
    "delete_submap": ("DELETE", "/submaps/{id}"),
    "search_submaps": ("POST", "/submaps/search"),
    "localize": ("POST", "/localize"),
    "complete_depth": ("POST", "/depth/complete"),
    "model_card": ("GET", "/models"),
    "list_sites": ("GET", "/sites"),
    "delete_site": ("DELETE", "/sites/{site}"),
}
SITE_PREFIX = "/sites/{site}"  # a site-scoped call's route with a site: under this prefix


def segment(value: str) -> str:
    """A value as one URL path segment: percent-quoted, and a ``.`` / ``..`` quoted too (httpx would resolve them away)."""
    quoted = quote(value, safe="")
    return quoted.replace(".", "%2E") if quoted in (".", "..") else quoted


def _json_value(value: Any) -> Any:
    return arrays.encode(value) if isinstance(value, np.ndarray) else value


def _text_value(value: Any) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, float):
        return repr(value)
    return json.dumps(_json_value(value))


def encode(call: Call, timeout: float | None) -> dict[str, Any]:
    """``httpx.request`` keyword arguments (method, url, body, headers) of a call."""
    method, path = ROUTES[call.op]
    args = call.given()
    if "{id}" in path:
        path = path.replace("{id}", segment(args.pop("id")))
    site = args.pop("site", None)
    if site is not None:
        path = path.replace("{site}", segment(site)) if "{site}" in path else SITE_PREFIX.replace("{site}", segment(site)) + path
    headers: dict[str, str] = {}
    out: dict[str, Any] = {"method": method, "url": path, "headers": headers, "timeout": None if timeout is None else timeout + TIMEOUT_GRACE}
    if timeout is not None:
        headers[TIMEOUT_HEADER] = repr(float(timeout))
    if method == "POST":
        keyframes = args.pop("keyframes", None)
        if keyframes is not None:  # multipart: the k-th color and depth parts belong to the k-th keyframe
            out["files"] = [(key, (f"{key}-{k}", kf[key], "application/octet-stream")) for k, kf in enumerate(keyframes) for key in ("color", "depth")]
            out["files"] += [(k, (k, v, "application/octet-stream")) for k, v in args.items() if isinstance(v, bytes)]
            meta = [{"pose": kf["pose"].tolist(), "intrinsics": kf["intrinsics"], **({} if kf["depth_scale"] is None else {"depth_scale": kf["depth_scale"]})}
                    for kf in keyframes]  # fmt: skip
            out["data"] = {"keyframes": json.dumps(meta), **{k: _text_value(v) for k, v in args.items() if not isinstance(v, bytes)}}
        elif any(isinstance(v, bytes) for v in args.values()):
            out["files"] = {k: (k, v, "application/octet-stream") for k, v in args.items() if isinstance(v, bytes)}
            out["data"] = {k: _text_value(v) for k, v in args.items() if not isinstance(v, bytes)}
        else:
            out["content"] = arrays.dumps(args)
            headers["Content-Type"] = "application/json"
    elif args:  # a GET's arguments: the query string
        out["params"] = args
    return out


def _array(payload: Any) -> np.ndarray:
    return arrays.decode(payload, "reply")


def decode(call: Call, body: Any) -> Any:
    """The result of a call from its JSON reply."""
    op = call.op
    if op in ("describe_image", "describe_points"):
        descriptors = _array(body["descriptors"])
        if "patches" in call.args:
            return descriptors
        valid = np.asarray(body["valid"], dtype=bool)
        return (descriptors, valid) if op == "describe_image" else (descriptors, _array(body["keypoints"]), valid)
    if op == "match":
        return np.asarray(body["matches"], dtype=np.int64).reshape(-1, 2), np.asarray(body["distances"], dtype=np.float32)
    if op == "reconstruct":
        return _array(body["patches"])
    if op == "list_submaps":
        return body["submaps"]
    if op == "delete_submap":
        return None
    if op == "list_sites":
        return [{"site": str(s["site"]), "submaps": int(s["submaps"]), "loaded": bool(s["loaded"])} for s in body["sites"]]
    if op == "delete_site":
        return int(body["deleted"])
    if op == "localize":
        return localization(body, _array)
    if op == "complete_depth":
        return _array(body["depth"])
    if op == "submap_cloud":
        return _array(body["points"])
    if op == "submap_keyframes":
        return [{"pose": np.asarray(k["pose"], np.float64), "thumbnail": base64.b64decode(k["thumbnail"]),
                 "intrinsics": {**{n: float(k["intrinsics"][n]) for n in ("fx", "fy", "cx", "cy")}, "width": int(k["intrinsics"]["width"]),
                                "height": int(k["intrinsics"]["height"])}} for k in body["keyframes"]]  # fmt: skip
    return body  # add_submap, get_submap, search_submaps, model_card: JSON as it is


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


def _reply(response: httpx.Response) -> Any:
    if response.status_code != 200:
        raise _error(response)
    return response.json()


class _Http:
    """What both HTTP clients share: the base URL, defaults and headers (an API key as a bearer token)."""

    def _setup(self, url: str, timeout: float | None, retries: int | retry.Retry, headers: dict | None, api_key: str | None,
               ca=None, cert=None, key=None, site: str | None = None) -> dict:  # fmt: skip
        if not url.startswith(("http://", "https://")):
            url = ("https://" if ca is not None or cert is not None else "http://") + url
        self.url = url.rstrip("/")
        self.site = site_name(site)
        self.timeout = timeout
        self.retry = retry.as_retry(retries)
        self.headers = dict(headers or {})
        if api_key:
            self.headers["Authorization"] = f"Bearer {api_key}"
        out = {"base_url": self.url, "headers": self.headers}
        self.ssl_context = None
        if self.url.startswith("https://"):
            out["verify"] = self.ssl_context = tls_context(ca, cert, key)
        return out

    def _request(self, call: Call, timeout: float | None) -> dict[str, Any]:
        return encode(call, self.timeout if timeout is None else timeout)

    def _probe_timeout(self, timeout: float | None) -> float:
        return (self.timeout if timeout is None else timeout) or 5.0


def tls_context(ca=None, cert=None, key=None):
    """The ``ssl.SSLContext`` of an https client: the system's CAs or ``ca`` (a PEM file), and a client certificate
    ``cert`` + ``key`` (PEM files) for mutual TLS."""
    import ssl

    ctx = ssl.create_default_context(cafile=str(ca) if ca is not None else None)
    if cert is not None:
        ctx.load_cert_chain(str(cert), str(key) if key is not None else None)
    return ctx


class LCDClient(_Http, SyncAPI):
    """Blocking HTTP client.

    Args:
        url: ``"http://host:8000"`` or ``"https://host:8000"`` (a server with ``LCD_TLS_CERT``).
        timeout: default seconds per call (also the server-side deadline); None for none.
        retries: extra attempts on 503 / unreachable (int), or a :class:`~lcd.client.retry.Retry`.
        headers: extra headers for every request; api_key: sent as ``Authorization: Bearer``.
        transport: an ``httpx`` transport (tests, proxies).
        ca: PEM file of the CA that signed the server's certificate (default: the system's);
        cert, key: PEM files of a client certificate and its key, for mutual TLS.
        site: the default site of the calls that address submaps (each takes ``site=`` too); None: the server's ``default``.
    """

    def __init__(self, url: str = "http://localhost:8000", timeout: float | None = 30.0, retries: int | retry.Retry = 3,
                 headers: dict | None = None, transport: httpx.BaseTransport | None = None, api_key: str | None = None,
                 ca=None, cert=None, key=None, site: str | None = None):  # fmt: skip
        self.http = httpx.Client(transport=transport, **self._setup(url, timeout, retries, headers, api_key, ca, cert, key, site))

    def _send(self, call: Call, timeout: float | None) -> Any:
        kwargs = self._request(call, timeout)
        try:
            response = self.http.request(**kwargs)
        except httpx.HTTPError as exc:
            raise _transport_error(exc, self.url + kwargs["url"]) from None
        return decode(call, _reply(response))

    def describe_points_stream(self, chunks: Iterable[Any], timeout: float | None = None) -> Iterator[Any]:
        """One request per chunk, in order (REST has no stream); the same items as
        :meth:`LCDGrpcClient.describe_points_stream`. ``timeout`` applies per chunk."""
        for chunk in chunks:
            yield self._call(stream_chunk(chunk), timeout)

    def _track(self, conf, frames, window, timeout):
        return track.ws_track(self, conf, frames, window, timeout)

    def _probe(self, path: str, timeout: float | None) -> bool:
        try:
            return self.http.get(path, timeout=self._probe_timeout(timeout)).status_code == 200
        except httpx.HTTPError:
            return False

    def health(self, timeout=None) -> bool:
        """True when the server answers /healthz (alive, ready or not)."""
        return self._probe("/healthz", timeout)

    def ready(self, timeout=None) -> bool:
        """True when /readyz is 200 (models loaded and warmed up, not draining)."""
        return self._probe("/readyz", timeout)

    def close(self) -> None:
        self.http.close()



class AsyncLCDClient(_Http, AsyncAPI):
    """asyncio HTTP client (``httpx.AsyncClient``); the methods of :class:`LCDClient`, awaitable."""

    def __init__(self, url: str = "http://localhost:8000", timeout: float | None = 30.0, retries: int | retry.Retry = 3,
                 headers: dict | None = None, transport: httpx.AsyncBaseTransport | None = None, api_key: str | None = None,
                 ca=None, cert=None, key=None, site: str | None = None):  # fmt: skip
        self.http = httpx.AsyncClient(transport=transport, **self._setup(url, timeout, retries, headers, api_key, ca, cert, key, site))

    async def _send(self, call: Call, timeout: float | None) -> Any:
        kwargs = self._request(call, timeout)
        try:
            response = await self.http.request(**kwargs)
        except httpx.HTTPError as exc:
            raise _transport_error(exc, self.url + kwargs["url"]) from None
        return decode(call, _reply(response))

    async def describe_points_stream(self, chunks: Iterable[Any] | AsyncIterable[Any], timeout: float | None = None) -> AsyncIterator[Any]:
        """See :meth:`LCDClient.describe_points_stream`; ``chunks`` may be an async iterable."""
        async for chunk in _aiter(chunks):
            yield await self._call(stream_chunk(chunk), timeout)

    def _track(self, conf, frames, window, timeout):
        return track.aws_track(self, conf, frames, window, timeout)

    async def _probe(self, path: str, timeout: float | None) -> bool:
        try:
            return (await self.http.get(path, timeout=self._probe_timeout(timeout))).status_code == 200
        except httpx.HTTPError:
            return False

    async def health(self, timeout=None) -> bool:
        return await self._probe("/healthz", timeout)

    async def ready(self, timeout=None) -> bool:
        return await self._probe("/readyz", timeout)

    async def close(self) -> None:
        await self.http.aclose()



async def _aiter(items: Iterable[Any] | AsyncIterable[Any]) -> AsyncIterator[Any]:
    """Iterate a plain or an async iterable."""
    if hasattr(items, "__aiter__"):
        async for item in items:
            yield item
    else:
        for item in items:
            yield item
