"""``lcd serve``: REST (uvicorn) and gRPC in ONE process and event loop, over one Service.

Start-up: bind REST and gRPC first (``/healthz`` answers, ``/readyz`` and gRPC
health say not ready), then load + verify the bundle, create the sessions and
warm up off the event loop, then report ready (``/readyz`` 200, gRPC health
SERVING, a "ready" log line).

Shutdown on SIGTERM / SIGINT drains: readiness goes off, new requests get 503 /
UNAVAILABLE, both servers stop accepting and let in-flight calls finish (up to
``drain_timeout_s``), the batchers finish what is queued, then the process exits.
A second signal stops at once. SIGHUP re-reads ``LCD_API_KEYS_FILE`` (:meth:`lcd.server.auth.Keys.reload`)
without dropping a call; a file that cannot be read keeps the old keys and logs why.

TLS (``LCD_TLS_CERT`` / ``LCD_TLS_KEY`` / ``LCD_TLS_CLIENT_CA``, :mod:`lcd.server.tls`) is checked before
anything binds; ``LCD_HEALTH_PORT`` adds a plain-HTTP port with ``/healthz`` and ``/readyz`` only.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import sys

import uvicorn

from .grpc_api import create_grpc_server
from .rest import create_app
from .service import Service
from .settings import Settings
from .tls import TLSError, load as load_tls

log = logging.getLogger("lcd.server")


class _Uvicorn(uvicorn.Server):
    """uvicorn without its own signal handling: :func:`serve` owns SIGTERM/SIGINT (drain order)."""

    @contextlib.contextmanager
    def capture_signals(self):
        yield


def _grpc_server(service: Service, settings: Settings, tls=None):
    return create_grpc_server(service, settings, tls) if settings.grpc_enabled else None


async def _run_http(http: _Uvicorn) -> int:
    """uvicorn exits with SystemExit when it cannot bind; keep that inside this task."""
    try:
        await http.serve()
    except SystemExit as exc:
        return int(exc.code or 1)
    return 0


def health_app(service: Service):
    """The plain-HTTP health port (``LCD_HEALTH_PORT``): ``/healthz`` and ``/readyz`` only, as on the main port."""
    from starlette.applications import Starlette
    from starlette.responses import JSONResponse
    from starlette.routing import Route

    async def healthz(request):
        return JSONResponse({"status": "ok"})

    async def readyz(request):
        status = "draining" if service.draining else ("ready" if service.ready else "loading")
        return JSONResponse({"ready": status == "ready", "status": status, "model": service.model_name}, status_code=200 if status == "ready" else 503)

    return Starlette(routes=[Route("/healthz", healthz), Route("/readyz", readyz)])


async def serve(settings: Settings) -> None:
    """Run the service until SIGTERM/SIGINT (SIGHUP re-reads the API keys); raises SystemExit(1) if it cannot start."""
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    log.setLevel(settings.log_level.upper())
    logging.getLogger("lcd.audit").setLevel(logging.INFO)  # the audit trail of submap writes is written whatever the log level
    loop = asyncio.get_running_loop()
    try:
        tls = load_tls(settings)
    except TLSError as exc:
        log.error("cannot start: %s", exc)
        raise SystemExit(1) from None
    try:
        service = Service(settings)
    except (OSError, ValueError) as exc:  # an unreadable or malformed keys file
        log.error("cannot start: API keys: %s", exc)
        raise SystemExit(1) from None
    app = create_app(service, settings)
    config = uvicorn.Config(
        app, host=settings.host, port=settings.port, log_level=settings.log_level, lifespan="off",
        access_log=settings.access_log, timeout_graceful_shutdown=max(settings.drain_timeout_s, 0.1), ws="websockets-sansio",
        ws_max_size=2 * settings.max_request_bytes,  # /track answers a frame over max_request_bytes itself (that frame's error)
        **(tls.uvicorn() if tls else {}),
    )  # fmt: skip
    http = _Uvicorn(config)
    health = None
    if settings.health_port is not None:
        health = _Uvicorn(uvicorn.Config(health_app(service), host=settings.host, port=settings.health_port, log_level="warning", lifespan="off",
                                         access_log=False))  # fmt: skip

    stop = asyncio.Event()
    signals = {"count": 0}

    def on_signal(sig: signal.Signals) -> None:
        signals["count"] += 1
        log.info("received %s, draining", sig.name)
        if signals["count"] > 1:
            http.force_exit = True
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, on_signal, sig)

    def on_hup() -> None:
        # the new set replaces the old one at once: a call checks the set it read when it arrived
        try:
            count = service.keys.reload()
            log.warning("SIGHUP: API keys reloaded (%d keys)", count)  # a security event: logged whatever the level
        except (OSError, ValueError) as exc:
            log.error("SIGHUP: API keys not reloaded, the old ones stay: %s", exc)

    loop.add_signal_handler(signal.SIGHUP, on_hup)

    try:
        grpc_server = _grpc_server(service, settings, tls)
    except RuntimeError as exc:  # e.g. the gRPC port is taken
        log.error("%s", exc)
        raise SystemExit(1) from None
    if grpc_server is not None:
        await grpc_server.start()
    http_task = asyncio.create_task(_run_http(http), name="uvicorn")
    health_task = asyncio.create_task(_run_http(health), name="uvicorn-health") if health is not None else None
    while not (http.started and (health is None or health.started)) and not http_task.done() and not (health_task and health_task.done()):
        await asyncio.sleep(0.01)
    if http_task.done() or (health_task is not None and health_task.done()):  # could not bind; uvicorn logged why
        http.should_exit = True
        if health is not None:
            health.should_exit = True
        if grpc_server is not None:
            await grpc_server.stop(0)
        await asyncio.gather(http_task, *([health_task] if health_task else []), return_exceptions=True)
        raise SystemExit(1)

    starting = asyncio.create_task(service.start())
    stopping = asyncio.create_task(stop.wait())
    await asyncio.wait([starting, stopping], return_when=asyncio.FIRST_COMPLETED)
    failed = starting.done() and starting.exception() is not None
    if failed or not starting.done():  # could not load, or told to stop while loading
        if failed:
            log.error("cannot start the service: %s", starting.exception())
        http.should_exit = True
        if health is not None:
            health.should_exit = True
            await health_task
        if grpc_server is not None:
            await grpc_server.stop(0)
        await http_task
        if failed:
            raise SystemExit(1)
        return
    if grpc_server is not None:
        await grpc_server.set_serving(True)
    grpc_where = f", gRPC {settings.host}:{grpc_server.port}" if grpc_server is not None else ""
    trained = "" if service.card.get("trained") else " (untrained)"
    scheme = "https" if tls else "http"
    where = f"REST {scheme}://{settings.host}:{settings.port}{grpc_where}" + (" (TLS" + (", client certificates required)" if tls.mutual else ")") if tls else "")
    if health is not None:
        where += f", health http://{settings.host}:{settings.health_port}"
    log.info("ready: %s, model %s%s", where, service.model_name, trained)

    await asyncio.wait([http_task, stopping], return_when=asyncio.FIRST_COMPLETED)
    # drain: readiness off first; new requests get 503 / UNAVAILABLE from the service while the
    # transports still accept them; the requests in flight finish; only then do the transports close
    t0 = loop.time()
    service.begin_drain()
    if grpc_server is not None:
        await grpc_server.set_serving(False)
    in_flight = service.in_flight
    done = await service.wait_idle(settings.drain_timeout_s)
    log.info("drain: %d requests in flight at the signal; %s", in_flight,
             "all completed" if done else f"{service.in_flight} still running after {settings.drain_timeout_s} s")  # fmt: skip
    # a moment more of 503 / UNAVAILABLE answers, so clients that sent right now hear "retry elsewhere"
    # rather than find a closed port or a call cut by the transport's own stop
    await asyncio.sleep(min(0.5, max(0.0, settings.drain_timeout_s - (loop.time() - t0))))
    # what is still open now is not ours to wait for (health Watch streams); our calls are done or timed out
    grace = 1.0 if done else max(0.1, settings.drain_timeout_s - (loop.time() - t0))
    http.should_exit = True
    stops = [http_task]
    if health is not None:
        health.should_exit = True
        stops.append(health_task)
    if grpc_server is not None:
        stops.append(asyncio.create_task(grpc_server.stop(grace)))
    await asyncio.gather(*stops, return_exceptions=True)
    await service.stop()
    log.info("stopped")


def main(settings: Settings | None = None) -> None:
    """Blocking entry point (``lcd serve``)."""
    settings = settings or Settings()
    try:
        asyncio.run(serve(settings))
    except KeyboardInterrupt:
        pass
