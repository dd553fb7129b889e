"""REST request and response models: one request model per endpoint, for JSON and multipart bodies alike.

Array fields are NDArrays in JSON (``{"dtype", "shape", "b64"}``, little-endian C order,
see :mod:`lcd.arrays`; nested lists for small arrays). Fields listed in a model's
``files`` may instead be uploaded as multipart file parts (an encoded image, a 16-bit
depth PNG, a PLY cloud): they arrive as bytes and the service decodes them. In a
multipart body every other field is a text part: JSON for arrays and objects, plain
text for strings and numbers. Every field left out takes the server's default.
"""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PlainSerializer, PlainValidator, ValidationInfo, WithJsonSchema

from lcd import arrays

_NDARRAY_SCHEMA = {
    "title": "NDArray",
    "description": 'An array: {"dtype": "float32", "shape": [N, D], "b64": base64 of the little-endian C-order bytes}, or nested lists (small arrays).',
    "anyOf": [
        {
            "type": "object",
            "properties": {
                "dtype": {"type": "string", "enum": list(arrays.DTYPES)},
                "shape": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 2**31}, "maxItems": 8},
                "b64": {"type": "string"},
            },
            "required": ["dtype", "shape", "b64"],
            "additionalProperties": False,
        },
        {"type": "array"},
    ],
}


def _to_array(value: Any, info: ValidationInfo) -> np.ndarray:
    if isinstance(value, np.ndarray):
        return value
    return arrays.decode(value, info.field_name or "array")  # ArrayFormatError is a ValueError: pydantic reports it


def _to_array_or_file(value: Any, info: ValidationInfo) -> np.ndarray | bytes:
    if isinstance(value, (bytes, bytearray)):  # a multipart file part
        return bytes(value)
    return _to_array(value, info)


NDArray = Annotated[np.ndarray, PlainValidator(_to_array), PlainSerializer(arrays.encode, when_used="json"), WithJsonSchema(_NDARRAY_SCHEMA)]
# An NDArray in JSON, or a file part in a multipart body (encoded image, 16-bit PNG, PLY).
ArrayOrFile = Annotated[np.ndarray | bytes, PlainValidator(_to_array_or_file), WithJsonSchema(_NDARRAY_SCHEMA)]
Intrinsics = dict[str, float] | list[float] | list[list[float]]


class Request(BaseModel):
    """A request body; ``files``: the fields a multipart body may send as file parts; ``multi_files``: those of
    them that may repeat (each part one item of a list, in order)."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)
    files: ClassVar[tuple[str, ...]] = ()
    multi_files: ClassVar[tuple[str, ...]] = ()


class Reply(BaseModel):
    model_config = ConfigDict(arbitrary_types_allowed=True)


# --------------------------------------------------------------------------- describe
class DescribeImageRequest(Request):
    """Either ``patches``, or ``image`` + ``keypoints`` + (``depth`` + ``intrinsics`` | ``patch_size``)."""

    files: ClassVar[tuple[str, ...]] = ("image", "depth")
    patches: NDArray | None = Field(None, description="(N, 64, 64, 3) uint8, or float32 in [0, 1]")
    image: ArrayOrFile | None = Field(None, description="(H, W, 3) uint8 RGB, or a PNG / JPEG file part")
    keypoints: NDArray | None = Field(None, description="(K, 2) pixel (x, y)")
    depth: ArrayOrFile | None = Field(None, description="(H, W) float32 metres or uint16 raw units, or a 16-bit PNG file part")
    intrinsics: Intrinsics | None = Field(None, description="{fx, fy, cx, cy}, [fx, fy, cx, cy] or 3x3")
    depth_scale: float | None = Field(None, description="raw depth units per metre (default 1000)")
    patch_size: int | None = Field(None, description="patch footprint in pixels, instead of depth")


class DescribeImageResponse(Reply):
    model: str
    descriptors: NDArray = Field(description="(N, D) float32 unit descriptors; one row per patch or keypoint (zeros where not valid)")
    valid: list[bool] | None = Field(None, description="(K,) with keypoints: False where no patch could be cut")


class DescribePointsRequest(Request):
    """Either ``patches``, or ``cloud`` + (``keypoints`` | ``voxel_size``)."""

    files: ClassVar[tuple[str, ...]] = ("cloud",)
    patches: NDArray | None = Field(None, description="(N, 1024, 6) float32: xyz / radius, rgb in [0, 1]")
    cloud: ArrayOrFile | None = Field(None, description="(M, 6) xyz metres + rgb in [0, 1], or a PLY file part")
    keypoints: NDArray | None = Field(None, description="(K, 3) patch centres, metres")
    voxel_size: float | None = Field(None, description="metres; one keypoint per occupied voxel, instead of keypoints")
    radius: float | None = Field(None, description="cube half side in metres (default: the model's, 0.15)")
    axes: NDArray | None = Field(None, description="the patch axes in the cloud's frame: a (3, 3) rotation or a (4, 4) camera-to-cloud pose (default: the cloud's own axes)")


class DescribePointsResponse(Reply):
    model: str
    descriptors: NDArray = Field(description="(K, D) float32 unit descriptors; one row per patch or keypoint (zeros where not valid)")
    keypoints: NDArray | None = Field(None, description="(K, 3) float32 patch centres (with a cloud)")
    valid: list[bool] | None = Field(None, description="(K,) with a cloud: False where the cube holds too few points")


class MatchRequest(Request):
    a: NDArray = Field(description="(N, D)")
    b: NDArray = Field(description="(M, D)")
    mutual: bool | None = Field(None, description="keep mutual nearest neighbours only (default true)")
    ratio: float | None = Field(None, description="Lowe's ratio in (0, 1]")
    max_distance: float | None = Field(None, description="L2 distance limit")


class MatchResponse(Reply):
    matches: list[list[int]] = Field(description="[[i, j], ...]")
    distances: list[float]


class ReconstructRequest(Request):
    descriptors: NDArray = Field(description="(N, D)")
    domain: Literal["image", "points"]


class ReconstructResponse(Reply):
    model: str
    patches: NDArray = Field(description="(N, 64, 64, 3) or (N, 1024, 6) float32")


# --------------------------------------------------------------------------- submaps
class Keyframe(BaseModel):
    """One RGB-D keyframe of a submap. In a JSON body ``color`` and ``depth`` are arrays; in a multipart body
    they are the k-th ``color`` and ``depth`` file parts of the request, and are left out here."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)
    pose: list[list[float]] = Field(description="4x4 camera-to-world (metres)")
    intrinsics: Intrinsics = Field(description="{fx, fy, cx, cy}, [fx, fy, cx, cy] or 3x3, of the colour image (depth registered to it)")
    depth_scale: float | None = Field(None, description="raw depth units per metre (default 1000)")
    color: NDArray | None = Field(None, description="(H, W, 3) uint8 RGB (JSON bodies)")
    depth: NDArray | None = Field(None, description="(H, W) float32 metres or uint16 raw units (JSON bodies)")


class AddSubmapRequest(Request):
    """``id`` + exactly one of ``cloud`` or ``keyframes`` (with their ``color`` and ``depth`` file parts in a multipart body)."""

    files: ClassVar[tuple[str, ...]] = ("cloud", "color", "depth")
    multi_files: ClassVar[tuple[str, ...]] = ("color", "depth")
    id: str = Field(description="1-128 of [A-Za-z0-9._-]; an existing id is replaced")
    cloud: ArrayOrFile | None = Field(None, description="(M, 6) xyz metres + rgb in [0, 1], or a PLY file part")
    keyframes: list[Keyframe] | None = Field(None, description="RGB-D keyframes: their depth is fused into the submap's cloud and their SIFT features are lifted to 3D and stored")
    color: list[bytes] | None = Field(None, description="multipart: one PNG / JPEG part per keyframe, in keyframe order")
    depth: list[bytes] | None = Field(None, description="multipart: one 16-bit PNG part per keyframe, in keyframe order")
    metadata: dict[str, Any] | None = Field(None, description="a JSON object, stored as given")
    axes: NDArray | None = Field(None, description="with cloud: the patch axes in the cloud's frame, (3, 3) rotation or (4, 4) pose")


class Submap(Reply):
    id: str
    site: str | None = Field(None, description="the site it belongs to (none: stored before sites, in default)")
    metadata: dict[str, Any]
    num_points: int
    num_descriptors: int
    voxel_size: float | None = None
    created: str | None = None
    keyframes: int | None = Field(None, description="keyframes the submap was built from (none for a cloud)")
    nominal_depth: float | None = Field(None, description="metres: the median depth of its keyframes (a query's LCD footprint)")
    features: dict[str, Any] | None = Field(None, description="the stored lifted features: kind, count, dim")
    cloud: dict[str, Any] | None = Field(None, description="the stored cloud an RGB-D query registers to: count (points, on LCD_SUBMAP_CLOUD_VOXEL)")
    written_by: str | None = Field(None, description="fingerprint (sha256:...) of the API key that wrote it last; none without keys")
    axes: list[list[float]] | None = Field(None, description="the patch axes its descriptors were cut in (3x3), when not the cloud's own")
    bounds: list[list[float]] | None = Field(None, description="[[min x, y, z], [max x, y, z]] metres: the box of its cloud")
    cameras: list[list[float]] | None = Field(None, description="keyframe submaps: [x, y, z, dx, dy, dz] of each keyframe, its centre and optical axis (tracking's local map takes the submaps that see what the camera sees)")
    views: dict[str, Any] | None = Field(None, description="keyframe submaps: the stored keyframe views (thumbnail, pose, intrinsics): count (GET /submaps/{id}/keyframes)")


class SubmapCloud(Reply):
    id: str
    total: int = Field(description="points stored (the reply holds at most max_points of them)")
    points: NDArray = Field(description="(N, 6) float32 xyz metres + rgb in [0, 1]: the stored cloud (LCD_SUBMAP_CLOUD_VOXEL), else the descriptor points in grey")


class KeyframeView(Reply):
    pose: list[list[float]] = Field(description="4x4 camera-to-world (metres; OpenCV camera axes: x right, y down, z forward)")
    intrinsics: dict[str, int | float] = Field(description="{fx, fy, cx, cy, width, height} of the thumbnail")
    thumbnail: str = Field(description="base64 of a JPEG of the keyframe's colour image, longest side LCD_SUBMAP_THUMBNAIL_PX")


class SubmapKeyframes(Reply):
    id: str
    keyframes: list[KeyframeView] = Field(description="in keyframe order; empty for a cloud submap or one stored before views were kept (its record's cameras still say where)")


class SubmapList(Reply):
    submaps: list[Submap]
    index: dict[str, Any] = Field(description="the search index the store chose from its size: kind flat (exact) or ivf (PCA + IVF)")


class Deleted(Reply):
    id: str
    deleted: bool = True


class Site(Reply):
    site: str = Field(description="its name")
    submaps: int = Field(description="submaps it holds")
    loaded: bool = Field(description="whether this replica holds its search index in memory now")


class SiteList(Reply):
    sites: list[Site] = Field(description="the sites that hold submaps and that the key may use, by name")


class SiteDeleted(Reply):
    site: str
    deleted: int = Field(description="submaps deleted")


class SearchRequest(Request):
    files: ClassVar[tuple[str, ...]] = ("image",)
    image: ArrayOrFile = Field(description="(H, W, 3) uint8 RGB, or a PNG / JPEG file part")
    k: int | None = Field(None, description="hits (default 5)")
    patch_size: int | None = Field(None, description="pixels of the grid patches, one side on grid_step (default: the server's sides, 96, 192 and 256, each on its own grid)")
    grid_step: int | None = Field(None, description="pixels between grid keypoints (default 32; a default side of s px uses max(grid_step, s / 4))")


class SearchHit(Reply):
    id: str
    score: float
    metadata: dict[str, Any]


# --------------------------------------------------------------------------- applications
class LocalizeRequest(Request):
    """``image`` + ``intrinsics``, and at most one of ``submap_id`` or ``cloud`` (neither: the best ``candidates`` submaps by retrieval)."""

    files: ClassVar[tuple[str, ...]] = ("image", "cloud", "depth")
    image: ArrayOrFile = Field(description="(H, W, 3) uint8 RGB, or a PNG / JPEG file part")
    intrinsics: Intrinsics = Field(description="{fx, fy, cx, cy}, [fx, fy, cx, cy] or 3x3")
    submap_id: str | None = Field(None, description="a stored submap to localize in (default: retrieval over the store)")
    cloud: ArrayOrFile | None = Field(None, description="(M, 6) xyz metres + rgb in [0, 1] or a PLY file part, instead of submap_id")
    method: Literal["auto", "features", "lcd", "registration"] | None = Field(
        None, description="auto (default): keyframe features where a submap has them; elsewhere registration of the depth cloud "
                          "when depth is given, LCD 2D-3D without")
    candidates: int | None = Field(None, description="retrieval: submaps tried (default 3)")
    retrieval: Literal["image", "cloud", "fused"] | None = Field(None, description="with depth: candidates by the image's VLAD, the depth cloud's, "
                                                                                 "or both fused (default LCD_LOCALIZE_RETRIEVAL, cloud)")
    axes: NDArray | None = Field(None, description="with cloud: the patch axes in the cloud's frame, (3, 3) rotation or (4, 4) pose")
    depth: ArrayOrFile | None = Field(None, description="(H, W) float32 metres or uint16 raw units, or a 16-bit PNG: the query's depth cloud "
                                                          "(registration) and the LCD 2D footprint")
    depth_scale: float | None = Field(None, description="raw depth units per metre (default 1000)")
    max_keypoints: int | None = Field(None, description="SIFT keypoints of the image (default 1024)")
    patch_size: int | None = Field(None, description="LCD 2D patch footprint in pixels (default: each submap's training footprint at its nominal depth, else 64); "
                                                         "each keypoint is described at LCD_LOCALIZE_SCALES times it")
    ratio: float | None = Field(None, description="Lowe's ratio of the LCD 2D-3D matches, (0, 1] (default 1.0: off)")
    reprojection_px: float | None = Field(None, description="RANSAC inlier threshold in pixels (default 8)")


class Candidate(Reply):
    submap_id: str
    score: float | None = Field(None, description="retrieval score (VLAD inner product); null when the submap was named")
    method: str
    success: bool
    reason: str
    num_matches: int
    num_inliers: int
    fitness: float | None = Field(None, description="registration: ICP fitness of the best hypothesis (share of the query cloud on the map)")
    inlier_rmse: float | None = Field(None, description="registration: metres")


class RegistrationThresholds(Reply):
    min_fitness: float
    max_rmse: float = Field(description="metres")
    max_free_space: float = Field(description="the most of the map in view that may lie in front of the measured depth")
    min_colour_correlation: float = Field(description="of the paired points' intensities (Pearson's r)")


class LocalizeResponse(Reply):
    """A localization that finds no pose is a 200 with ``success: false`` and a ``reason``."""

    model: str
    success: bool
    reason: str = Field(description='"ok", or why there is no pose')
    pose: list[list[float]] | None = Field(description="4x4 camera-to-world in the map's frame, or null")
    num_keypoints: int = Field(description="2D descriptors of the image")
    num_points: int = Field(description="3D descriptors of the map")
    num_matches: int
    num_inliers: int
    uv: NDArray = Field(description="(M, 2) float32 pixel (x, y) of each match")
    xyz: NDArray = Field(description="(M, 3) float32 map point of each match")
    inliers: list[bool] = Field(description="(M,) RANSAC inlier flag of each match")
    submap_id: str | None = Field(None, description="the submap the pose is in (the given one, or the best candidate)")
    method: str | None = Field(None, description="how that pose was found: features, lcd or registration")
    candidates: list[Candidate] = Field(default_factory=list, description="every submap tried, best first")
    fitness: float | None = Field(None, description="registration: the chosen pose's ICP fitness")
    inlier_rmse: float | None = Field(None, description="registration: its inlier RMSE (m)")
    thresholds: RegistrationThresholds | None = Field(None, description="registration: what a pose needs (LCD_LOCALIZE_MIN_FITNESS, _MAX_RMSE, _MAX_FREE_SPACE)")


class DepthCompleteRequest(Request):
    files: ClassVar[tuple[str, ...]] = ("image",)
    image: ArrayOrFile = Field(description="(H, W, 3) uint8 RGB, or a PNG / JPEG file part")
    sparse_uv: NDArray = Field(description="(S, 2) pixel (x, y) of the depth samples")
    sparse_z: NDArray = Field(description="(S,) metres > 0")
    intrinsics: Intrinsics = Field(description="{fx, fy, cx, cy}, [fx, fy, cx, cy] or 3x3")
    grid: int | None = Field(None, description="the patch grid (default 50, at most 100)")
    pose: NDArray | None = Field(None, description="(4, 4) camera-to-map; needed only by a world-axes model")


class DepthCompleteResponse(Reply):
    model: str
    depth: NDArray = Field(description="(H, W) float32 metres, 0 where unknown")


# --------------------------------------------------------------------------- health and errors
class Health(Reply):
    status: str


class Ready(Reply):
    ready: bool
    status: str
    model: str


class ErrorDetail(Reply):
    code: str = Field(description="the gRPC status code name, e.g. INVALID_ARGUMENT")
    message: str = Field(description="what was wrong")


class ErrorBody(Reply):
    error: ErrorDetail
