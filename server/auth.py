"""API keys with roles, on REST (a bearer token) and gRPC (the ``authorization`` metadata); the audit trail of writes.

Keys: ``LCD_API_KEYS`` (comma-separated) and / or ``LCD_API_KEYS_FILE`` (one a line, ``#``
comments) turn authentication on; with neither, every call is open (the default, for a
service on loopback). Each entry is ``key``, ``key:role`` or ``key:role:sites``:

- ``read``: every call but the writes: describe, match, reconstruct, submap list / get / search / cloud / keyframes,
  localize, depth, model metadata, the Open Inference Protocol;
- ``write``: those and the writes (:data:`WRITE_ROUTES`, :data:`WRITE_METHODS`: submap add,
  replace and delete, and deleting a site). A bare key is ``write``, as keys were before roles;
- ``sites``: the sites (:mod:`lcd.server.submaps.sites`) the key may use, ``+``-separated (``lab+hall-2``), or ``*``
  for every site (what ``key`` and ``key:role`` mean). A key used on a site it does not hold is 403 /
  PERMISSION_DENIED naming the site, on every site route of both transports; ``GET /sites`` lists only its sites.

A call without a valid key is 401 / UNAUTHENTICATED; a ``read`` key on a write is 403 /
PERMISSION_DENIED, naming the role it needs. Keys are compared in constant time (every key,
``hmac.compare_digest``) and never logged: logs and the store carry a fingerprint
(``sha256:`` + 12 hex digits of the key's SHA-256). Liveness and readiness stay open
(``/healthz``, ``/readyz``, ``/v2/health/*``, ``grpc.health.v1.Health``), so orchestrators can
probe without a key. :meth:`Keys.reload` swaps the whole set at once (``lcd serve`` calls it on
SIGHUP): a call checks the set it read when it arrived, so none in flight is dropped.

Audit: every submap write and delete, allowed or not, writes one JSON line to the
``lcd.audit`` logger (:func:`audit`): time, transport, route, site, submap id, key fingerprint
(null without keys), client address and outcome (the HTTP status / gRPC code).
``lcd_auth_requests_total{role, outcome}`` counts the checks.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import grpc

from lcd.errors import InvalidInput, PermissionDenied, Unauthenticated

from .http_errors import Drain, refuse
from .submaps.store import DEFAULT_SITE, SITE_PATTERN, check_site

OPEN_PATHS = ("/healthz", "/readyz", "/v2/health/live", "/v2/health/ready")
OPEN_GRPC_PREFIXES = ("/grpc.health.v1.Health/", "/inference.GRPCInferenceService/ServerLive", "/inference.GRPCInferenceService/ServerReady")
ROLES = ("read", "write")
WRITE_METHODS = ("/lcd.v1.LCD/AddSubmap", "/lcd.v1.LCD/DeleteSubmap", "/lcd.v1.LCD/DeleteSite")
SITE_PREFIX = "/sites/"
SITE_ROUTES = ("/submaps", "/localize", "/track")  # unprefixed, these are the site "default"

audit_log = logging.getLogger("lcd.audit")


def split_site(path: str) -> tuple[str | None, str]:
    """(the site a REST path addresses, the path below it): ``/sites/lab/submaps`` -> ("lab", "/submaps"); an
    unprefixed site route (:data:`SITE_ROUTES`) is the site ``default``; any other path has no site (None). The name is
    as given: :func:`~lcd.server.submaps.store.check_site` judges it."""
    from urllib.parse import unquote

    if path.startswith(SITE_PREFIX):
        name, _, rest = path[len(SITE_PREFIX):].partition("/")
        return unquote(name), "/" + rest if rest else ""
    if any(path == r or path.startswith(r + "/") for r in SITE_ROUTES):
        return DEFAULT_SITE, path
    return None, path


def write_route(method: str, path: str) -> str | None:
    """The audit name of a REST write (``POST /submaps``, ``DELETE /submaps/{id}``, ``DELETE /sites/{site}``, with or
    without the site prefix), None for any other call."""
    site, rest = split_site(path)
    prefix = "/sites/{site}" if path.startswith(SITE_PREFIX) else ""
    if method == "POST" and rest == "/submaps":
        return "POST /sites/{site}/submaps" if prefix else "POST /submaps"
    if method == "DELETE" and rest.startswith("/submaps/") and len(rest) > len("/submaps/"):
        return "DELETE /sites/{site}/submaps/{id}" if prefix else "DELETE /submaps/{id}"
    if method == "DELETE" and prefix and rest in ("", "/"):
        return "DELETE /sites/{site}"
    return None


WRITE_ROUTES = ("POST /submaps", "DELETE /submaps/{id}", "POST /sites/{site}/submaps", "DELETE /sites/{site}/submaps/{id}", "DELETE /sites/{site}")


def fingerprint(key: str | bytes | None) -> str | None:
    """``sha256:<12 hex>`` of a key: who it was, never what it is. None for no key."""
    if not key:
        return None
    return "sha256:" + hashlib.sha256(key.encode() if isinstance(key, str) else key).hexdigest()[:12]


@dataclass(frozen=True)
class Principal:
    """Who made a call: the key's role, fingerprint and sites (None, None, None when authentication is off; sites None:
    every site)."""

    role: str | None
    key: str | None
    sites: frozenset[str] | None = None

    def may_use(self, site: str) -> bool:
        return self.sites is None or site in self.sites


ANONYMOUS = Principal(None, None)


def parse_sites(spec: str, where: str) -> frozenset[str] | None:
    """``*`` -> None (every site); ``a+b`` -> {"a", "b"}; ValueError naming ``where`` for a bad name."""
    if spec == "*":
        return None
    names = spec.split("+")
    bad = [n for n in names if not SITE_PATTERN.fullmatch(n)]
    if bad:
        raise ValueError(f"{where}: the sites of a key are '*' or site names joined by '+' ([a-z0-9][a-z0-9._-]{{0,62}} each); got {bad[0]!r}")
    return frozenset(names)


def parse_entry(entry: str, where: str) -> tuple[str, str, frozenset[str] | None]:
    """``key``, ``key:role`` or ``key:role:sites`` -> (key, role, sites); a suffix that is not a role (or a role and
    sites) is part of the key (role write, every site)."""
    head, sep, last = entry.rpartition(":")
    if sep and head:
        key, sep2, role = head.rpartition(":")
        if sep2 and key and role in ROLES:
            return key, role, parse_sites(last, where)
        if sep2 and key and role.lower() in ROLES:
            raise ValueError(f"{where}: the role must be lower case, {' or '.join(ROLES)}; got {role!r}")
    key, sep, role = entry.rpartition(":")
    if sep and role in ROLES and key:
        return key, role, None
    if sep and role.lower() in ROLES:
        raise ValueError(f"{where}: the role must be lower case, {' or '.join(ROLES)}; got {role!r}")
    return entry, "write", None


class Keys:
    """The accepted keys and their roles (empty: authentication is off)."""

    def __init__(self, entries: Iterable[tuple] = (), inline: str = "", path: Path | None = None):
        self._entries = self._principals(entries)
        self._inline, self._path = inline, path

    @staticmethod
    def _principals(entries: Iterable[tuple]) -> tuple:
        """(key bytes, Principal) for (key, role) or (key, role, sites) entries."""
        return tuple((e[0].encode(), Principal(e[1], fingerprint(e[0]), e[2] if len(e) > 2 else None)) for e in entries if e[0])

    @staticmethod
    def _entries_of(inline: str, path: Path | None) -> list[tuple[str, str, frozenset[str] | None]]:
        entries = [parse_entry(k.strip(), "LCD_API_KEYS") for k in inline.split(",") if k.strip()] if inline else []
        if path is not None:
            for n, line in enumerate(Path(path).read_text().splitlines(), 1):
                if line.strip() and not line.lstrip().startswith("#"):
                    entries.append(parse_entry(line.strip(), f"{path}:{n}"))
        return entries

    @classmethod
    def from_settings(cls, inline: str, path: Path | None) -> "Keys":
        return cls(cls._entries_of(inline, path), inline, path)

    def reload(self) -> int:
        """Read the keys file (and the inline keys) again and swap the whole set at once; returns how many keys.

        Raises OSError / ValueError (the old set stays) when the file cannot be read or parsed.
        """
        self._entries = self._principals(self._entries_of(self._inline, self._path))
        return len(self._entries)

    @property
    def enabled(self) -> bool:
        return bool(self._entries)

    @property
    def configured(self) -> bool:
        """Keys were given (inline or a file): only then can a reload (SIGHUP) enable them."""
        return bool(self._inline) or self._path is not None

    def __len__(self) -> int:
        return len(self._entries)

    def identify(self, token: str | None) -> Principal | None:
        """The principal of ``token``, None when it is no key; every key is compared, so the time does not tell which matched."""
        entries = self._entries
        if not entries:
            return ANONYMOUS
        given = (token or "").encode()
        found = None
        for key, principal in entries:
            if hmac.compare_digest(given, key) and found is None:
                found = principal
        return found

    def accepts(self, token: str | None) -> bool:
        return self.identify(token) is not None

    @staticmethod
    def bearer(header: str | None) -> str | None:
        """The token of an ``Authorization: Bearer <token>`` value."""
        if not header:
            return None
        scheme, _, token = header.partition(" ")
        return token.strip() if scheme.lower() == "bearer" else None


def check(keys: Keys, token: str | None, write: bool, metrics=None) -> Principal:
    """The caller's principal, or Unauthenticated / PermissionDenied; counted in ``lcd_auth_requests_total``."""
    principal = keys.identify(token)
    if principal is None:
        _count(metrics, "none", "unauthenticated")
        raise Unauthenticated("a valid API key is required: send 'Authorization: Bearer <key>' (gRPC: the 'authorization' metadata)")
    if write and principal.role not in (None, "write"):
        _count(metrics, principal.role, "permission_denied")
        raise PermissionDenied(f"this call writes submaps and needs a key with the 'write' role; the key {principal.key} has the '{principal.role}' role")
    _count(metrics, principal.role or "open", "allowed")
    return principal


def check_site_use(principal: Principal, site: str, metrics=None) -> str:
    """The site (checked, ``default`` for None / ""), or PermissionDenied naming it when the principal's key does not hold it."""
    site = check_site(site)
    if not principal.may_use(site):
        _count(metrics, principal.role or "open", "permission_denied")
        held = "+".join(sorted(principal.sites or ()))
        raise PermissionDenied(f"the key {principal.key} may not use site {site!r} (its sites: {held})")
    return site


def _count(metrics, role: str, outcome: str) -> None:
    if metrics is not None:
        metrics.auth_requests.labels(role, outcome).inc()


def audit(transport: str, route: str, submap_id: str | None, key: str | None, client: str | None, outcome: str | int, site: str | None = None) -> None:
    """One JSON line on the ``lcd.audit`` logger for a submap write or delete."""
    line = {"time": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime()) + f".{int(time.time() * 1000) % 1000:03d}Z", "transport": transport,
            "route": route, "site": site, "submap_id": submap_id, "key": key, "client": client, "outcome": outcome}  # fmt: skip
    audit_log.info(json.dumps(line, separators=(",", ":")))


class RestAuth:
    """ASGI middleware: the key check (401; a bad site name 400; 403 for the role or the site, with the error body) and,
    for submap writes, the audit line.

    The principal goes into ``scope["state"]["principal"]`` (``request.state.principal``); a write route
    may put the submap id it wrote into ``scope["state"]["audit_submap_id"]``.
    """

    def __init__(self, app, keys: Keys, metrics=None, open_paths: tuple[str, ...] = (), open_prefixes: tuple[str, ...] = (), drain: Drain | None = None):
        self.app, self.keys, self.metrics, self.drain = app, keys, metrics, drain
        self.open_paths = frozenset(OPEN_PATHS + tuple(open_paths))
        self.open_prefixes = tuple(open_prefixes)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        path = scope.get("path", "")
        route = write_route(scope.get("method", ""), path)
        if route is None and (path in self.open_paths or (self.open_prefixes and path.startswith(self.open_prefixes))):
            return await self.app(scope, receive, send)
        header = next((v.decode("latin-1") for k, v in scope.get("headers", ()) if k == b"authorization"), None)
        token = Keys.bearer(header)
        client = scope.get("client")
        client = f"{client[0]}:{client[1]}" if client else None
        state = scope.setdefault("state", {})
        raw = scope.get("raw_path") or b""  # the path as sent: a site name with an encoded "/" is judged whole, not routed
        site = split_site(raw.decode("latin-1"))[0] if raw.startswith(SITE_PREFIX.encode()) else split_site(path)[0]
        try:
            metrics = self.metrics if self.keys.enabled else None
            state["principal"] = check(self.keys, token, write=route is not None, metrics=metrics)
            if site is not None:
                check_site_use(state["principal"], site, metrics)
        except (Unauthenticated, PermissionDenied, InvalidInput) as err:
            if route is not None:
                audit("rest", route, _path_id(path), fingerprint(token), client, err.http_status, site)
                if self.metrics is not None:
                    self.metrics.submap_writes.labels(route, str(err.http_status)).inc()
            return await refuse(scope, receive, send, err, self.drain, [(b"www-authenticate", b"Bearer")] if err.http_status == 401 else [])
        if route is None:
            return await self.app(scope, receive, send)
        status = {"code": 500}

        async def send_status(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            audit("rest", route, state.get("audit_submap_id") or _path_id(path), state["principal"].key, client, status["code"], site)
            if self.metrics is not None:
                self.metrics.submap_writes.labels(route, str(status["code"])).inc()


def _path_id(path: str) -> str | None:
    from urllib.parse import unquote

    _, rest = split_site(path)
    return unquote(rest[len("/submaps/"):]) if rest.startswith("/submaps/") else None


class GrpcAuth(grpc.aio.ServerInterceptor):
    """UNAUTHENTICATED without a valid ``authorization: Bearer <key>``, PERMISSION_DENIED for a read key on a write (health stays open)."""

    def __init__(self, keys: Keys, metrics=None):
        self.keys, self.metrics = keys, metrics

    async def intercept_service(self, continuation, details):
        handler = await continuation(details)
        write = details.method in WRITE_METHODS
        if handler is None or not self.keys.enabled or details.method.startswith(OPEN_GRPC_PREFIXES):
            return handler
        metadata = dict(details.invocation_metadata or ())
        token = Keys.bearer(metadata.get("authorization"))
        try:
            check(self.keys, token, write=write, metrics=self.metrics)
            return handler
        except (Unauthenticated, PermissionDenied) as err:
            code, message = getattr(grpc.StatusCode, err.grpc_code), err.message

        metrics = self.metrics

        async def deny(request, context):
            if write:
                audit("grpc", details.method, getattr(request, "id", None) or None, fingerprint(token), context.peer(), code.name,
                      getattr(request, "site", None) or "default")  # fmt: skip
                if metrics is not None:
                    metrics.submap_writes.labels(details.method, code.name).inc()
            await context.abort(code, message)

        async def deny_stream(request_iterator, context):
            await context.abort(code, message)
            yield  # pragma: no cover - abort raises

        make = {
            (False, False): grpc.unary_unary_rpc_method_handler,
            (True, False): grpc.stream_unary_rpc_method_handler,
            (False, True): grpc.unary_stream_rpc_method_handler,
            (True, True): grpc.stream_stream_rpc_method_handler,
        }[(handler.request_streaming, handler.response_streaming)]
        fn = deny_stream if handler.response_streaming else deny
        return make(fn, request_deserializer=handler.request_deserializer, response_serializer=handler.response_serializer)


def grpc_caller(context) -> str | None:
    """The key fingerprint of a gRPC call (its ``authorization`` metadata), for the audit line and the store."""
    metadata = dict(context.invocation_metadata() or ())
    return fingerprint(Keys.bearer(metadata.get("authorization")))


def grpc_site(keys: Keys, context, site: str, metrics=None) -> str:
    """The site a gRPC call names (empty: ``default``), checked against its key (:func:`check_site_use`); the
    interceptor (:class:`GrpcAuth`) has already let the key in."""
    metadata = dict(context.invocation_metadata() or ())
    principal = keys.identify(Keys.bearer(metadata.get("authorization"))) or ANONYMOUS
    return check_site_use(principal, site, metrics if keys.enabled else None)
