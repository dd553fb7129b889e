"""REST transport (FastAPI): translates HTTP <-> :class:`~lcd.server.service.Service` calls.

- :mod:`.models`: one request model per endpoint (JSON or multipart) and the replies;
- :mod:`.body`: the dependencies (the body as its model, the deadline, the service)
  and the OpenAPI request bodies derived from the models;
- :mod:`.routes`: module-level routers with thin handlers;
- :mod:`.middleware`: body limit, disconnects, metrics;
- :mod:`.live`: the ``/live`` page (a phone's camera streamed to ``/track``, the pose on a top view of the map).

Errors: every :class:`~lcd.errors.ServiceError` becomes its HTTP status with the body
``{"error": {"code": <gRPC code name>, "message": ...}}`` (``{"error": <message>}`` on the
Open Inference Protocol's ``/v2`` paths, :mod:`lcd.server.oip.rest`); request validation
errors (bad JSON, unknown fields, bad NDArray) become 400 INVALID_ARGUMENT the same way. A
client deadline travels in the ``X-Request-Timeout`` header (seconds).
"""

from __future__ import annotations

import logging

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from lcd.errors import Internal, InvalidInput, ServiceError
from lcd.status import grpc_code_for_status

from ..auth import RestAuth
from ..service import Service
from ..settings import Settings
from ..oip.rest import REQUEST_MODELS as OIP_REQUEST_MODELS, router as oip_router
import lcd

from . import docs, live, schema
from .body import TIMEOUT_HEADER, error_responses, json_schema_defs, validation_message  # noqa: F401  (TIMEOUT_HEADER re-exported)
from .middleware import BodyLimitAndMetrics
from ..http_errors import Drain, error_body, error_headers, is_oip
from .routes import REQUEST_MODELS, ROUTERS, SITE_ROUTERS, site_path

log = logging.getLogger("lcd.server")


def error_response(err: ServiceError, path: str = "") -> JSONResponse:
    """The error as JSON: the LCD body, or the Open Inference Protocol's on /v2 paths (:mod:`lcd.server.http_errors`)."""
    headers = {k.decode(): v.decode() for k, v in error_headers(err)}
    return JSONResponse(error_body(err, path), status_code=err.http_status, headers=headers)


def create_app(service: Service, settings: Settings) -> FastAPI:
    """The FastAPI app over ``service`` (which may still be loading: /readyz says so)."""
    title = "LCD descriptor service"
    app = FastAPI(
        title=title,
        version="1",
        description="Learned cross-domain descriptors for 2D image patches and 3D point patches. "
        "Data flow: image or cloud -> patch extraction -> micro-batcher -> ONNX session -> unit descriptors -> matching / FAISS -> response.",
        docs_url=None, redoc_url=None, openapi_url="/openapi.json" if settings.docs else None,
    )  # fmt: skip
    app.state.service = service
    app.state.settings = settings
    keys = service.keys
    drain = Drain(settings.refusal_drain_bytes, settings.refusal_drain_s, service.metrics.refusal_drained) if settings.refusal_drain_bytes else None
    app.add_middleware(BodyLimitAndMetrics, max_bytes=settings.max_request_bytes, metrics=service.metrics, service=service, drain=drain)
    # outermost: no body is read for a caller without a key; the API's description (docs, schema) stays open
    open_paths = (docs.PATHS if settings.docs else ()) + ((live.PATH,) if settings.live_page else ())  # the live page is static: its data needs the key
    app.add_middleware(RestAuth, keys=keys, metrics=service.metrics, open_paths=open_paths,
                       open_prefixes=(docs.STATIC + "/",) if settings.docs else (), drain=drain)  # fmt: skip
    if settings.docs:
        docs.add_docs(app, title)
    if settings.live_page:
        app.include_router(live.router)
    for router in (*ROUTERS, oip_router):
        app.include_router(router)
    for router in SITE_ROUTERS:  # the same routes for one site; unprefixed they are the site "default"
        app.include_router(router, prefix="/sites/{site}", dependencies=[Depends(site_path)], responses=error_responses(400))

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError):
        return error_response(exc, request.url.path)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        return error_response(InvalidInput(validation_message(list(exc.errors()))), request.url.path)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        body = {"error": {"code": grpc_code_for_status(exc.status_code), "message": str(exc.detail)}}
        if is_oip(request.url.path):
            body = {"error": str(exc.detail)}
        return JSONResponse(body, status_code=exc.status_code, headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        log.exception("unhandled error on %s", request.url.path, exc_info=exc)
        return error_response(Internal(f"internal error: {type(exc).__name__}"), request.url.path)

    base_openapi = app.openapi

    def openapi():
        if app.openapi_schema is None:
            radius = service.spec.radius if service.spec is not None else lcd.RADIUS
            defs = json_schema_defs(*REQUEST_MODELS, *OIP_REQUEST_MODELS)
            app.openapi_schema = schema.finish(base_openapi(), settings, defs, radius=radius, keys=keys.enabled)
        return app.openapi_schema

    app.openapi = openapi
    return app
