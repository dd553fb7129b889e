"""The REST routes: thin translations of HTTP to :class:`~lcd.server.service.Service` calls.

Each handler takes its request model (JSON or multipart, :func:`~lcd.server.rest.body.body`),
calls one service method and wraps the reply. Errors are raised as
:class:`~lcd.errors.ServiceError` and answered by the app's handlers.
"""

from __future__ import annotations

import base64
from typing import Any

from fastapi import APIRouter, Depends, Path, Query, Request
from fastapi.responses import JSONResponse, Response

from lcd import arrays
from lcd.errors import InvalidInput

from ..submaps import DEFAULT_SITE, SITE_PATTERN

from . import models as m
from .body import Deadline, Service, body, error_responses, openapi_body

health = APIRouter(tags=["health"])
describe = APIRouter(tags=["descriptors"])
submaps = APIRouter(tags=["submaps"])
localization = APIRouter(tags=["applications"])  # with submaps: the routes of a site
applications = APIRouter(tags=["applications"])
sites = APIRouter(tags=["sites"])

COMMON = (400, 413, 503, 504)


def _post(router: APIRouter, path: str, request_model: type[m.Request], response_model: Any, statuses=COMMON, **kw):
    return router.post(path, response_model=response_model, responses=error_responses(*statuses), openapi_extra=openapi_body(request_model), **kw)


async def _site(request: Request) -> str:
    """The site of a site route: ``/sites/{site}/...``, or ``default`` unprefixed (the name is checked by the service)."""
    return request.path_params.get("site") or DEFAULT_SITE


async def site_path(site: str = Path(description="the site: 1-63 characters of [a-z0-9._-], starting with a letter or digit", pattern=SITE_PATTERN.pattern)) -> str:
    """The ``{site}`` of the ``/sites/{site}`` prefix, declared for the schema (and checked: 400 for a bad name)."""
    return site


Site = Depends(_site)


def _reply(body: dict[str, Any], keep_none: tuple[str, ...] = ()) -> Response:
    """The JSON reply, encoded here: arrays become NDArrays, None values are left out unless in
    ``keep_none`` (the same JSON as the response model, without walking it on the hot path)."""
    return Response(arrays.dumps({k: v for k, v in body.items() if v is not None or k in keep_none}), media_type="application/json")


# --------------------------------------------------------------------------- health and introspection
@health.get("/healthz", response_model=m.Health)
async def healthz():
    """Liveness: the process answers."""
    return {"status": "ok"}


@health.get("/readyz", response_model=m.Ready, responses={503: {"model": m.Ready, "description": "loading or draining"}})
async def readyz(service=Service):
    """Readiness: 200 once the models are loaded and warmed up, 503 before and while draining."""
    status = "draining" if service.draining else ("ready" if service.ready else "loading")
    body = {"ready": status == "ready", "status": status, "model": service.model_name}
    return JSONResponse(body, status_code=200 if status == "ready" else 503)


@health.get("/metrics", response_class=Response, responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text format"}})
async def metrics(service=Service):
    """Prometheus metrics (text exposition format)."""
    return Response(service.metrics.render(), media_type=service.metrics.content_type)


@health.get("/models", response_model=dict[str, Any], responses=error_responses(503))
async def models(service=Service):
    """The model card: model.json of the served bundle."""
    return service.card


# --------------------------------------------------------------------------- descriptors
@_post(describe, "/describe/image", m.DescribeImageRequest, m.DescribeImageResponse)
async def describe_image(req: m.DescribeImageRequest = body(m.DescribeImageRequest), service=Service, deadline=Deadline):
    """Descriptors of image patches, or of patches around keypoints of an image (JSON or multipart)."""
    if (req.patches is None) == (req.image is None):
        raise InvalidInput("give either 'patches' or 'image' (+ 'keypoints')")
    if req.patches is not None:
        extra = [k for k in ("keypoints", "depth", "intrinsics", "patch_size", "depth_scale") if getattr(req, k) is not None]
        if extra:
            raise InvalidInput(f"{extra} only go with 'image', not with 'patches'")
        return _reply({"model": service.model_name, "descriptors": await service.describe_image_patches(req.patches, deadline)})
    if req.keypoints is None:
        raise InvalidInput("'keypoints' [[x, y], ...] are required with an image")
    descriptors, valid = await service.describe_image(
        req.image, req.keypoints, req.depth, req.intrinsics, req.patch_size, req.depth_scale, deadline=deadline
    )
    return _reply({"model": service.model_name, "descriptors": descriptors, "valid": valid.tolist()})


@_post(describe, "/describe/points", m.DescribePointsRequest, m.DescribePointsResponse)
async def describe_points(req: m.DescribePointsRequest = body(m.DescribePointsRequest), service=Service, deadline=Deadline):
    """Descriptors of point patches, or of cube patches of a cloud (JSON, or a PLY upload): one row per keypoint."""
    if (req.patches is None) == (req.cloud is None):
        raise InvalidInput("give either 'patches' or 'cloud' (+ 'keypoints' or 'voxel_size')")
    if req.patches is not None:
        extra = [k for k in ("keypoints", "voxel_size", "radius", "axes") if getattr(req, k) is not None]
        if extra:
            raise InvalidInput(f"{extra} only go with 'cloud', not with 'patches'")
        return _reply({"model": service.model_name, "descriptors": await service.describe_point_patches(req.patches, deadline)})
    descriptors, keypoints, valid = await service.describe_cloud(req.cloud, req.keypoints, req.voxel_size, req.radius, req.axes, deadline)
    return _reply({"model": service.model_name, "descriptors": descriptors, "keypoints": keypoints, "valid": valid.tolist()})


@_post(describe, "/match", m.MatchRequest, m.MatchResponse)
async def match(req: m.MatchRequest = body(m.MatchRequest), service=Service, deadline=Deadline):
    """Nearest-neighbour matches of descriptors a in b (mutual check, ratio test, distance limit)."""
    matches, distances = await service.amatch(req.a, req.b, req.mutual, req.ratio, req.max_distance, deadline)
    return {"matches": matches.tolist(), "distances": distances.tolist()}


@_post(describe, "/reconstruct", m.ReconstructRequest, m.ReconstructResponse)
async def reconstruct(req: m.ReconstructRequest = body(m.ReconstructRequest), service=Service, deadline=Deadline):
    """Decode descriptors to image patches or point patches (either domain from any descriptor)."""
    return _reply({"model": service.model_name, "patches": await service.reconstruct(req.descriptors, req.domain, deadline)})


# --------------------------------------------------------------------------- submaps
@_post(submaps, "/submaps", m.AddSubmapRequest, m.Submap, response_model_exclude_none=True)
async def add_submap(request: Request, req: m.AddSubmapRequest = body(m.AddSubmapRequest), service=Service, deadline=Deadline, site=Site):
    """Store a 3D submap, of a cloud or of RGB-D keyframes: voxel-grid point descriptors -> VLAD -> FAISS index
    (+ the keyframes' SIFT features lifted to 3D), persisted."""
    request.state.audit_submap_id = req.id  # the audit line names it (lcd.server.auth)
    principal = getattr(request.state, "principal", None)
    return await service.add_submap(req.id, req.cloud, req.metadata, req.axes, deadline, keyframes=_keyframes(req),
                                    writer=principal.key if principal is not None else None, site=site)  # fmt: skip


def _keyframes(req: m.AddSubmapRequest) -> list[dict] | None:
    """The keyframes of an upload as the service takes them: the k-th ``color`` and ``depth`` parts joined to the k-th keyframe."""
    parts = {"color": req.color, "depth": req.depth}
    if req.keyframes is None:
        given = [k for k, v in parts.items() if v is not None]
        if given:
            raise InvalidInput(f"{' and '.join(given)} parts go with keyframes")
        return None
    out = [kf.model_dump(exclude_none=True) for kf in req.keyframes]
    for key, items in parts.items():
        if items is None:
            continue
        if len(items) != len(out):
            raise InvalidInput(f"{len(items)} {key} parts for {len(out)} keyframes: give one per keyframe, in keyframe order")
        for kf, data in zip(out, items):
            if key in kf:
                raise InvalidInput(f"a keyframe's {key} is given twice: as a file part and in the keyframes JSON")
            kf[key] = data
    for kf, src in zip(out, req.keyframes):  # model_dump turns arrays into lists: take the arrays themselves
        for key in ("color", "depth"):
            if getattr(src, key) is not None:
                kf[key] = getattr(src, key)
    return out


@submaps.get("/submaps", response_model=m.SubmapList, responses=error_responses(503), response_model_exclude_none=True)
async def list_submaps(service=Service, site=Site):
    """All submaps of the site, and its search index."""
    return {"submaps": await service.list_submaps(site), "index": await service.submap_index(site)}


@submaps.get("/submaps/{submap_id}", response_model=m.Submap, responses=error_responses(400, 404, 503), response_model_exclude_none=True)
async def get_submap(submap_id: str, service=Service, site=Site):
    """One stored submap."""
    return await service.get_submap(submap_id, site)


@submaps.get("/submaps/{submap_id}/cloud", response_model=m.SubmapCloud, responses=error_responses(400, 404, 503))
async def submap_cloud(submap_id: str, max_points: int | None = Query(None, description="at most this many points (default LCD_SUBMAP_CLOUD_POINTS)"),
                       service=Service, site=Site):  # fmt: skip
    """The stored coloured cloud of a submap, thinned to at most max_points (a uniform, seeded subset): what a viewer draws."""
    points, total = await service.submap_cloud(submap_id, max_points, site)
    return _reply({"id": submap_id, "total": total, "points": points})


@submaps.get("/submaps/{submap_id}/keyframes", response_model=m.SubmapKeyframes, responses=error_responses(400, 404, 503))
async def submap_keyframes(submap_id: str, service=Service, site=Site):
    """The keyframes of a submap as a viewer shows them: pose, intrinsics and a small JPEG thumbnail each."""
    views = await service.submap_keyframes(submap_id, site)
    return {"id": submap_id, "keyframes": [{"pose": v["pose"].tolist(), "intrinsics": v["intrinsics"], "thumbnail": base64.b64encode(v["thumbnail"]).decode("ascii")}
                                           for v in views]}  # fmt: skip


@submaps.delete("/submaps/{submap_id}", response_model=m.Deleted, responses=error_responses(400, 404, 503))
async def delete_submap(submap_id: str, service=Service, site=Site):
    """Delete a stored submap."""
    await service.delete_submap(submap_id, site)
    return {"id": submap_id, "deleted": True}


@_post(submaps, "/submaps/search", m.SearchRequest, list[m.SearchHit])
async def search_submaps(req: m.SearchRequest = body(m.SearchRequest), service=Service, deadline=Deadline, site=Site):
    """The site's submaps most similar to an image: grid descriptors -> VLAD -> inner-product search."""
    return await service.search_submaps(req.image, req.k, req.patch_size, req.grid_step, deadline, site)


# --------------------------------------------------------------------------- localization and depth
@_post(localization, "/localize", m.LocalizeRequest, m.LocalizeResponse, statuses=(400, 404, 413, 503, 504))
async def localize(req: m.LocalizeRequest = body(m.LocalizeRequest), service=Service, deadline=Deadline, site=Site):
    """Camera pose of an image: in a stored submap, a given cloud, or (neither) the best submaps by retrieval.
    Keyframe features or LCD 2D descriptors -> matches -> PnP + RANSAC; with depth against a bare cloud, the depth
    cloud registered (LCD 3D + FPFH, colored ICP, a verified fitness). No pose found is ``success: false`` with a
    reason and every candidate's outcome (200)."""
    loc = await service.localize(
        req.image, req.intrinsics, req.submap_id, req.cloud, req.axes, req.max_keypoints, req.patch_size, req.ratio,
        req.reprojection_px, req.depth, req.depth_scale, method=req.method, candidates=req.candidates, deadline=deadline,
        retrieval=req.retrieval, site=site,
    )  # fmt: skip
    body = {**vars(loc), "model": service.model_name, "pose": None if loc.pose is None else loc.pose.tolist(), "inliers": loc.inliers.tolist(),
            "candidates": [c.as_dict() for c in loc.candidates]}  # fmt: skip
    return _reply(body, keep_none=("pose", "submap_id", "method"))


@_post(applications, "/depth/complete", m.DepthCompleteRequest, m.DepthCompleteResponse)
async def complete_depth(req: m.DepthCompleteRequest = body(m.DepthCompleteRequest), service=Service, deadline=Deadline):
    """Dense depth of an image from sparse depth samples: image patches -> 2D encoder -> 3D decoder ->
    decoded point patches placed at their depth. Reply (H, W) float32 metres, 0 where unknown."""
    depth = await service.complete_depth(req.image, req.sparse_uv, req.sparse_z, req.intrinsics, req.grid, req.pose, deadline)
    return _reply({"model": service.model_name, "depth": depth})


# --------------------------------------------------------------------------- sites
@sites.get("/sites", response_model=m.SiteList, responses=error_responses(503))
async def list_sites(request: Request, service=Service):
    """The sites that hold submaps (those the key may use), with their submap counts."""
    principal = getattr(request.state, "principal", None)
    return {"sites": await service.list_sites(principal.sites if principal is not None else None)}


@sites.delete("/sites/{site}", response_model=m.SiteDeleted, responses=error_responses(400, 503))
async def delete_site(site: str = Depends(site_path), confirm: str | None = Query(None, description="the site's name again: deleting a site removes every submap of it"),
                      service=Service):  # fmt: skip
    """Delete a site and every submap of it (write role; ``confirm`` repeats its name)."""
    return {"site": site, "deleted": await service.delete_site(site, confirm)}


from .track import router as track  # noqa: E402 - the /track WebSocket

ROUTERS = (health, describe, submaps, localization, applications, track, sites)
SITE_ROUTERS = (submaps, localization, track)  # also under /sites/{site}
REQUEST_MODELS = (m.DescribeImageRequest, m.DescribePointsRequest, m.MatchRequest, m.ReconstructRequest, m.AddSubmapRequest,
                  m.SearchRequest, m.LocalizeRequest, m.DepthCompleteRequest)  # fmt: skip
