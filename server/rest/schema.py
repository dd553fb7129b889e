"""The OpenAPI schema as served: every reference resolved, the limits the server enforces stated, from the one settings object.

FastAPI writes the schema from the routes and models; :func:`finish` adds what it cannot know:

- the ``$defs`` of the request models (REST and the Open Inference Protocol's ``InferRequest``) as
  ``components.schemas``, since the request bodies are written from the models by
  :func:`lcd.server.rest.body.openapi_body` and refer to them; :func:`dangling` finds any
  reference that still does not resolve, and :func:`finish` refuses to serve such a schema;
- the bounds of the request fields (``minimum`` / ``maximum`` / ``exclusiveMinimum``,
  ``maxItems``, ``maxLength``, ``pattern``) from :class:`~lcd.server.settings.Settings`, the same
  numbers the service checks (:data:`BOUNDS`), so generated clients and fuzzers see them;
- the bearer security scheme when API keys are on.
"""

from __future__ import annotations

from typing import Any, Callable, Iterator

from lcd import RADIUS

from ..settings import Settings

Bound = Callable[[Settings, float], dict[str, Any]]


def _int(lo: int, hi: Callable[[Settings], int]) -> Bound:
    return lambda s, r: {"minimum": lo, "maximum": int(hi(s))}


_POSITIVE: Bound = lambda s, r: {"exclusiveMinimum": 0}  # noqa: E731
_RATIO: Bound = lambda s, r: {"exclusiveMinimum": 0, "maximum": 1}  # noqa: E731
_PATCH = _int(1, lambda s: s.max_patch_px)

# path -> request field -> its bounds (Settings, the model's cube radius)
BOUNDS: dict[str, dict[str, Bound]] = {
    "/describe/image": {"patch_size": _PATCH, "depth_scale": _POSITIVE},
    "/describe/points": {"voxel_size": _POSITIVE, "radius": lambda s, r: {"exclusiveMinimum": 0, "maximum": s.max_radius_factor * r}},
    "/match": {"ratio": _RATIO, "max_distance": lambda s, r: {"minimum": 0}},
    "/submaps": {
        "id": lambda s, r: {"minLength": 1, "maxLength": 128, "pattern": "^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$"},
        "keyframes": lambda s, r: {"minItems": 1, "maxItems": s.submap_max_keyframes},
        "color": lambda s, r: {"maxItems": s.submap_max_keyframes},
        "depth": lambda s, r: {"maxItems": s.submap_max_keyframes},
    },
    "/submaps/search": {"k": _int(1, lambda s: s.max_search_k), "patch_size": _PATCH, "grid_step": _PATCH},
    "/localize": {
        "max_keypoints": _int(1, lambda s: s.localize_max_keypoints), "patch_size": _PATCH, "ratio": _RATIO, "reprojection_px": _POSITIVE,
        "candidates": _int(1, lambda s: s.localize_max_candidates), "depth_scale": _POSITIVE,
    },
    "/depth/complete": {"grid": _int(1, lambda s: s.depth_max_grid)},
}
PATH_PARAMS: dict[str, Bound] = {"submap_id": BOUNDS["/submaps"]["id"]}
# path -> query parameter -> its bounds
QUERY_PARAMS: dict[str, dict[str, Bound]] = {"/submaps/{submap_id}/cloud": {"max_points": _int(1, lambda s: s.submap_cloud_max_points)}}


def _constrain(prop: dict, bounds: dict[str, Any]) -> None:
    """Put ``bounds`` on a property, inside the non-null branches of an optional (``anyOf [..., null]``)."""
    branches = [b for b in prop.get("anyOf", []) if b.get("type") != "null"]
    for target in branches or [prop]:
        if "maxItems" in bounds and target.get("type") not in (None, "array"):
            continue  # an NDArray branch given as an object
        target.update(bounds)


def refs(node: Any) -> Iterator[str]:
    """Every ``$ref`` value under ``node``."""
    if isinstance(node, dict):
        for k, v in node.items():
            if k == "$ref" and isinstance(v, str):
                yield v
            else:
                yield from refs(v)
    elif isinstance(node, list):
        for v in node:
            yield from refs(v)


def dangling(schema: dict) -> list[str]:
    """The ``$ref`` s of ``schema`` that do not resolve inside it (local refs only), sorted."""
    bad = set()
    for ref in refs(schema):
        node: Any = schema
        for part in ref.removeprefix("#/").split("/") if ref.startswith("#/") else [None]:
            if part is None or not isinstance(node, dict) or part.replace("~1", "/").replace("~0", "~") not in node:
                bad.add(ref)
                break
            node = node[part.replace("~1", "/").replace("~0", "~")]
    return sorted(bad)


def finish(schema: dict, settings: Settings, defs: dict, radius: float = RADIUS, keys: bool = False) -> dict:
    """The served schema: ``defs`` added, bounds stated, security declared; ValueError if a reference dangles."""
    components = schema.setdefault("components", {})
    components.setdefault("schemas", {}).update(defs)
    for path, ops in schema.get("paths", {}).items():
        for op in ops.values():
            for p in op.get("parameters", []):
                if p.get("in") == "path" and p.get("name") in PATH_PARAMS:
                    _constrain(p.setdefault("schema", {}), PATH_PARAMS[p["name"]](settings, radius))
                elif p.get("in") == "query" and p.get("name") in QUERY_PARAMS.get(path, {}):
                    _constrain(p.setdefault("schema", {}), QUERY_PARAMS[path][p["name"]](settings, radius))
            body = op.get("requestBody", {}).get("content", {}).get("application/json", {}).get("schema", {})
            for name, bound in BOUNDS.get(path, {}).items():
                if name in body.get("properties", {}):
                    _constrain(body["properties"][name], bound(settings, radius))
    if keys:  # Swagger UI's "Authorize" then sends the key
        components["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer", "description": "an API key (LCD_API_KEYS)"}}
        schema["security"] = [{"bearer": []}]
    bad = dangling(schema)
    if bad:
        raise ValueError(f"the OpenAPI schema refers to {bad}, which it does not define")
    return schema
