"""Request plumbing of the REST routes: the body (JSON or multipart) as one model, the deadline, the service.

:func:`body` is a FastAPI dependency that reads a request model from either body type:
``application/json`` is validated as is; in ``multipart/form-data`` the model's ``files``
fields arrive as bytes, string fields as text and every other text part is parsed as
JSON first. :func:`openapi_body` writes both media types into the OpenAPI schema from the
same model, and :func:`error_responses` declares the error statuses a route can answer.
"""

from __future__ import annotations

import json
import math
import time
import types
import typing
from typing import Any, Callable

from fastapi import Depends, Request
from pydantic import BaseModel, ValidationError
from starlette.datastructures import UploadFile

from lcd.errors import InvalidInput

from .models import ErrorBody, Request as RequestModel

TIMEOUT_HEADER = "x-request-timeout"

ERROR_TEXT = {
    400: "bad input: shape, dtype, value or encoding (the message says which)",
    401: "missing or wrong API key",
    404: "unknown submap id (or, for a localization by retrieval, no submap stored)",
    413: "over a limit: body size, points, keypoints, pixels, match size (the message names the setting)",
    499: "the client went away",
    503: "not ready, draining, or a queue is full (Retry-After)",
    504: "deadline exceeded (the message says where the time went)",
}


def error_responses(*statuses: int) -> dict[int | str, dict]:
    """``responses=`` of a route: each status with the error body."""
    return {s: {"model": ErrorBody, "description": ERROR_TEXT[s]} for s in statuses}


def validation_message(errors: list[dict]) -> str:
    parts = []
    for e in errors:
        loc = ".".join(str(x) for x in e.get("loc", ()) if x not in ("body",)) or "body"
        msg = str(e.get("msg", "invalid")).removeprefix("Value error, ").removeprefix(f"{loc}: ")
        if e.get("type") == "json_invalid":
            msg = f"body is not valid JSON ({e.get('ctx', {}).get('error', msg)})"
            loc = "body"
        parts.append(f"{loc}: {msg}")
    return "; ".join(parts)


def _is_text(annotation: Any) -> bool:
    """Whether a field takes a plain string (then a multipart text part is not parsed as JSON)."""
    if annotation is str:
        return True
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        return str in typing.get_args(annotation)
    return False


async def _multipart(request: Request, model: type[RequestModel]) -> dict[str, Any]:
    fields = model.model_fields
    settings = request.app.state.settings
    limit = settings.max_request_bytes
    repeats = 2 * len(model.multi_files) * settings.submap_max_keyframes  # beyond the service's own limit, so that it answers (413)
    form = await request.form(max_files=len(model.files) + repeats + 1, max_fields=len(fields) + repeats + 1, max_part_size=limit)
    out: dict[str, Any] = {}
    for key, value in form.multi_items():
        if key not in fields:
            raise InvalidInput(f"unknown form field {key!r}; expected {sorted(fields)}")
        if key in model.multi_files:  # a repeated file part: one list item each, in order
            if not isinstance(value, UploadFile):
                raise InvalidInput(f"form field {key!r} must be file parts, not text")
            out.setdefault(key, []).append(await value.read())
            continue
        if key in out:
            raise InvalidInput(f"form field {key!r} is given twice")
        if isinstance(value, UploadFile):
            if key not in model.files:
                raise InvalidInput(f"form field {key!r} must be a text part, not a file")
            out[key] = await value.read()
        elif key in model.files and not value.lstrip().startswith(("{", "[")):
            out[key] = value.encode()  # a file part sent as text
        elif _is_text(fields[key].annotation):
            out[key] = value
        else:
            try:
                out[key] = json.loads(value)
            except json.JSONDecodeError as exc:
                if value.lstrip().startswith(("{", "[")):
                    raise InvalidInput(f"{key}: not valid JSON ({exc})") from None
                out[key] = value  # a number's text: the model says what is wrong with it
    return out


def body(model: type[RequestModel]) -> Any:
    """``Depends`` reading ``model`` from a JSON or multipart body."""

    async def read(request: Request) -> RequestModel:
        try:
            if request.headers.get("content-type", "").startswith("multipart/form-data"):
                return model.model_validate(await _multipart(request, model))
            return model.model_validate_json(await request.body())
        except ValidationError as exc:
            raise InvalidInput(validation_message(exc.errors(include_url=False))) from None

    read.__name__ = f"read_{model.__name__}"
    return Depends(read)


def openapi_body(model: type[RequestModel]) -> dict:
    """``openapi_extra`` of a route that reads ``model`` with :func:`body`: its JSON schema, and the
    multipart form derived from it (file parts binary, other parts JSON or text)."""
    content: dict[str, Any] = {"application/json": {"schema": model.model_json_schema(ref_template="#/components/schemas/{model}")}}
    if model.files:
        props = {}
        for name, field in model.model_fields.items():
            if name in model.multi_files:
                props[name] = {"type": "array", "items": {"type": "string", "format": "binary"}, "description": field.description or ""}
            elif name in model.files:
                props[name] = {"type": "string", "format": "binary", "description": field.description or ""}
            elif _is_text(field.annotation):
                props[name] = {"type": "string", "description": field.description or ""}
            else:
                props[name] = {"type": "string", "description": f"JSON: {field.description or ''}"}
        required = [n for n, f in model.model_fields.items() if f.is_required()]
        content["multipart/form-data"] = {"schema": {"type": "object", "properties": props, "required": required, "additionalProperties": False}}
    return {"requestBody": {"required": True, "content": content}}


def json_schema_defs(*models: type[BaseModel]) -> dict:
    """The ``$defs`` of the request models, for ``components.schemas`` (their JSON schemas refer to them)."""
    out: dict = {}
    for m in models:
        out.update(m.model_json_schema(ref_template="#/components/schemas/{model}").get("$defs", {}))
    return out


# The dependencies are coroutines: FastAPI runs a plain ``def`` dependency in its thread pool, a thread hand-off
# per dependency and request, where these only read the request.
async def get_service(request: Request):
    return request.app.state.service


async def get_deadline(request: Request) -> float | None:
    """The ``Deadline`` dependency: :func:`deadline_of` the request."""
    return deadline_of(request)


def deadline_of(request: Request) -> float | None:
    """Absolute monotonic deadline from ``X-Request-Timeout`` (seconds), counted from arrival."""
    value = request.headers.get(TIMEOUT_HEADER)
    if value is None:
        return None
    try:
        seconds = float(value)
    except ValueError:
        raise InvalidInput(f"X-Request-Timeout must be a number of seconds, got {value!r}") from None
    if not math.isfinite(seconds) or seconds <= 0:
        raise InvalidInput(f"X-Request-Timeout must be > 0 seconds, got {value!r}")
    return request.scope.get("state", {}).get("t0", time.monotonic()) + seconds


Service = Depends(get_service)
Deadline = Depends(get_deadline)
Handler = Callable[..., Any]
