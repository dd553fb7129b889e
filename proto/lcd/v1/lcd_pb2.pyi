from google.protobuf import struct_pb2 as _struct_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Tensor(_message.Message):
    __slots__ = ("dtype", "shape", "data")
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    def __init__(self, dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ...) -> None: ...

class Intrinsics(_message.Message):
    __slots__ = ("fx", "fy", "cx", "cy", "width", "height")
    FX_FIELD_NUMBER: _ClassVar[int]
    FY_FIELD_NUMBER: _ClassVar[int]
    CX_FIELD_NUMBER: _ClassVar[int]
    CY_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    def __init__(self, fx: _Optional[float] = ..., fy: _Optional[float] = ..., cx: _Optional[float] = ..., cy: _Optional[float] = ..., width: _Optional[int] = ..., height: _Optional[int] = ...) -> None: ...

class DescribeImageRequest(_message.Message):
    __slots__ = ("patches", "image", "image_array", "keypoints", "depth_png", "depth", "intrinsics", "depth_scale", "patch_size")
    PATCHES_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    IMAGE_ARRAY_FIELD_NUMBER: _ClassVar[int]
    KEYPOINTS_FIELD_NUMBER: _ClassVar[int]
    DEPTH_PNG_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    DEPTH_SCALE_FIELD_NUMBER: _ClassVar[int]
    PATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    patches: Tensor
    image: bytes
    image_array: Tensor
    keypoints: Tensor
    depth_png: bytes
    depth: Tensor
    intrinsics: Intrinsics
    depth_scale: float
    patch_size: int
    def __init__(self, patches: _Optional[_Union[Tensor, _Mapping]] = ..., image: _Optional[bytes] = ..., image_array: _Optional[_Union[Tensor, _Mapping]] = ..., keypoints: _Optional[_Union[Tensor, _Mapping]] = ..., depth_png: _Optional[bytes] = ..., depth: _Optional[_Union[Tensor, _Mapping]] = ..., intrinsics: _Optional[_Union[Intrinsics, _Mapping]] = ..., depth_scale: _Optional[float] = ..., patch_size: _Optional[int] = ...) -> None: ...

class DescribeImageReply(_message.Message):
    __slots__ = ("model", "descriptors", "valid")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTORS_FIELD_NUMBER: _ClassVar[int]
    VALID_FIELD_NUMBER: _ClassVar[int]
    model: str
    descriptors: Tensor
    valid: _containers.RepeatedScalarFieldContainer[bool]
    def __init__(self, model: _Optional[str] = ..., descriptors: _Optional[_Union[Tensor, _Mapping]] = ..., valid: _Optional[_Iterable[bool]] = ...) -> None: ...

class DescribePointsRequest(_message.Message):
    __slots__ = ("patches", "cloud", "cloud_ply", "keypoints", "voxel_size", "radius", "axes")
    PATCHES_FIELD_NUMBER: _ClassVar[int]
    CLOUD_FIELD_NUMBER: _ClassVar[int]
    CLOUD_PLY_FIELD_NUMBER: _ClassVar[int]
    KEYPOINTS_FIELD_NUMBER: _ClassVar[int]
    VOXEL_SIZE_FIELD_NUMBER: _ClassVar[int]
    RADIUS_FIELD_NUMBER: _ClassVar[int]
    AXES_FIELD_NUMBER: _ClassVar[int]
    patches: Tensor
    cloud: Tensor
    cloud_ply: bytes
    keypoints: Tensor
    voxel_size: float
    radius: float
    axes: Tensor
    def __init__(self, patches: _Optional[_Union[Tensor, _Mapping]] = ..., cloud: _Optional[_Union[Tensor, _Mapping]] = ..., cloud_ply: _Optional[bytes] = ..., keypoints: _Optional[_Union[Tensor, _Mapping]] = ..., voxel_size: _Optional[float] = ..., radius: _Optional[float] = ..., axes: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class DescribePointsReply(_message.Message):
    __slots__ = ("model", "descriptors", "keypoints", "index", "valid")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTORS_FIELD_NUMBER: _ClassVar[int]
    KEYPOINTS_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    VALID_FIELD_NUMBER: _ClassVar[int]
    model: str
    descriptors: Tensor
    keypoints: Tensor
    index: int
    valid: _containers.RepeatedScalarFieldContainer[bool]
    def __init__(self, model: _Optional[str] = ..., descriptors: _Optional[_Union[Tensor, _Mapping]] = ..., keypoints: _Optional[_Union[Tensor, _Mapping]] = ..., index: _Optional[int] = ..., valid: _Optional[_Iterable[bool]] = ...) -> None: ...

class MatchRequest(_message.Message):
    __slots__ = ("a", "b", "mutual", "ratio", "max_distance")
    A_FIELD_NUMBER: _ClassVar[int]
    B_FIELD_NUMBER: _ClassVar[int]
    MUTUAL_FIELD_NUMBER: _ClassVar[int]
    RATIO_FIELD_NUMBER: _ClassVar[int]
    MAX_DISTANCE_FIELD_NUMBER: _ClassVar[int]
    a: Tensor
    b: Tensor
    mutual: bool
    ratio: float
    max_distance: float
    def __init__(self, a: _Optional[_Union[Tensor, _Mapping]] = ..., b: _Optional[_Union[Tensor, _Mapping]] = ..., mutual: _Optional[bool] = ..., ratio: _Optional[float] = ..., max_distance: _Optional[float] = ...) -> None: ...

class MatchReply(_message.Message):
    __slots__ = ("matches", "distances")
    MATCHES_FIELD_NUMBER: _ClassVar[int]
    DISTANCES_FIELD_NUMBER: _ClassVar[int]
    matches: Tensor
    distances: Tensor
    def __init__(self, matches: _Optional[_Union[Tensor, _Mapping]] = ..., distances: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class ReconstructRequest(_message.Message):
    __slots__ = ("descriptors", "domain")
    DESCRIPTORS_FIELD_NUMBER: _ClassVar[int]
    DOMAIN_FIELD_NUMBER: _ClassVar[int]
    descriptors: Tensor
    domain: str
    def __init__(self, descriptors: _Optional[_Union[Tensor, _Mapping]] = ..., domain: _Optional[str] = ...) -> None: ...

class ReconstructReply(_message.Message):
    __slots__ = ("model", "patches")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    PATCHES_FIELD_NUMBER: _ClassVar[int]
    model: str
    patches: Tensor
    def __init__(self, model: _Optional[str] = ..., patches: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class Keyframe(_message.Message):
    __slots__ = ("color", "color_array", "depth_png", "depth", "depth_scale", "pose", "intrinsics")
    COLOR_FIELD_NUMBER: _ClassVar[int]
    COLOR_ARRAY_FIELD_NUMBER: _ClassVar[int]
    DEPTH_PNG_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    DEPTH_SCALE_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    color: bytes
    color_array: Tensor
    depth_png: bytes
    depth: Tensor
    depth_scale: float
    pose: Tensor
    intrinsics: Intrinsics
    def __init__(self, color: _Optional[bytes] = ..., color_array: _Optional[_Union[Tensor, _Mapping]] = ..., depth_png: _Optional[bytes] = ..., depth: _Optional[_Union[Tensor, _Mapping]] = ..., depth_scale: _Optional[float] = ..., pose: _Optional[_Union[Tensor, _Mapping]] = ..., intrinsics: _Optional[_Union[Intrinsics, _Mapping]] = ...) -> None: ...

class AddSubmapRequest(_message.Message):
    __slots__ = ("id", "cloud", "metadata", "axes", "keyframes", "site")
    ID_FIELD_NUMBER: _ClassVar[int]
    CLOUD_FIELD_NUMBER: _ClassVar[int]
    METADATA_FIELD_NUMBER: _ClassVar[int]
    AXES_FIELD_NUMBER: _ClassVar[int]
    KEYFRAMES_FIELD_NUMBER: _ClassVar[int]
    SITE_FIELD_NUMBER: _ClassVar[int]
    id: str
    cloud: Tensor
    metadata: _struct_pb2.Struct
    axes: Tensor
    keyframes: _containers.RepeatedCompositeFieldContainer[Keyframe]
    site: str
    def __init__(self, id: _Optional[str] = ..., cloud: _Optional[_Union[Tensor, _Mapping]] = ..., metadata: _Optional[_Union[_struct_pb2.Struct, _Mapping]] = ..., axes: _Optional[_Union[Tensor, _Mapping]] = ..., keyframes: _Optional[_Iterable[_Union[Keyframe, _Mapping]]] = ..., site: _Optional[str] = ...) -> None: ...

class Submap(_message.Message):
    __slots__ = ("id", "num_points", "num_descriptors", "metadata", "info", "site")
    ID_FIELD_NUMBER: _ClassVar[int]
    NUM_POINTS_FIELD_NUMBER: _ClassVar[int]
    NUM_DESCRIPTORS_FIELD_NUMBER: _ClassVar[int]
    METADATA_FIELD_NUMBER: _ClassVar[int]
    INFO_FIELD_NUMBER: _ClassVar[int]
    SITE_FIELD_NUMBER: _ClassVar[int]
    id: str
    num_points: int
    num_descriptors: int
    metadata: _struct_pb2.Struct
    info: _struct_pb2.Struct
    site: str
    def __init__(self, id: _Optional[str] = ..., num_points: _Optional[int] = ..., num_descriptors: _Optional[int] = ..., metadata: _Optional[_Union[_struct_pb2.Struct, _Mapping]] = ..., info: _Optional[_Union[_struct_pb2.Struct, _Mapping]] = ..., site: _Optional[str] = ...) -> None: ...

class ListSubmapsRequest(_message.Message):
    __slots__ = ("site",)
    SITE_FIELD_NUMBER: _ClassVar[int]
    site: str
    def __init__(self, site: _Optional[str] = ...) -> None: ...

class ListSubmapsReply(_message.Message):
    __slots__ = ("submaps",)
    SUBMAPS_FIELD_NUMBER: _ClassVar[int]
    submaps: _containers.RepeatedCompositeFieldContainer[Submap]
    def __init__(self, submaps: _Optional[_Iterable[_Union[Submap, _Mapping]]] = ...) -> None: ...

class GetSubmapRequest(_message.Message):
    __slots__ = ("id", "site")
    ID_FIELD_NUMBER: _ClassVar[int]
    SITE_FIELD_NUMBER: _ClassVar[int]
    id: str
    site: str
    def __init__(self, id: _Optional[str] = ..., site: _Optional[str] = ...) -> None: ...

class DeleteSubmapRequest(_message.Message):
    __slots__ = ("id", "site")
    ID_FIELD_NUMBER: _ClassVar[int]
    SITE_FIELD_NUMBER: _ClassVar[int]
    id: str
    site: str
    def __init__(self, id: _Optional[str] = ..., site: _Optional[str] = ...) -> None: ...

class DeleteSubmapReply(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class SearchSubmapsRequest(_message.Message):
    __slots__ = ("image", "image_array", "k", "patch_size", "grid_step", "site")
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    IMAGE_ARRAY_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    PATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    GRID_STEP_FIELD_NUMBER: _ClassVar[int]
    SITE_FIELD_NUMBER: _ClassVar[int]
    image: bytes
    image_array: Tensor
    k: int
    patch_size: int
    grid_step: int
    site: str
    def __init__(self, image: _Optional[bytes] = ..., image_array: _Optional[_Union[Tensor, _Mapping]] = ..., k: _Optional[int] = ..., patch_size: _Optional[int] = ..., grid_step: _Optional[int] = ..., site: _Optional[str] = ...) -> None: ...

class SearchHit(_message.Message):
    __slots__ = ("id", "score", "metadata")
    ID_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    METADATA_FIELD_NUMBER: _ClassVar[int]
    id: str
    score: float
    metadata: _struct_pb2.Struct
    def __init__(self, id: _Optional[str] = ..., score: _Optional[float] = ..., metadata: _Optional[_Union[_struct_pb2.Struct, _Mapping]] = ...) -> None: ...

class SearchSubmapsReply(_message.Message):
    __slots__ = ("hits",)
    HITS_FIELD_NUMBER: _ClassVar[int]
    hits: _containers.RepeatedCompositeFieldContainer[SearchHit]
    def __init__(self, hits: _Optional[_Iterable[_Union[SearchHit, _Mapping]]] = ...) -> None: ...

class GetSubmapCloudRequest(_message.Message):
    __slots__ = ("id", "max_points", "site")
    ID_FIELD_NUMBER: _ClassVar[int]
    MAX_POINTS_FIELD_NUMBER: _ClassVar[int]
    SITE_FIELD_NUMBER: _ClassVar[int]
    id: str
    max_points: int
    site: str
    def __init__(self, id: _Optional[str] = ..., max_points: _Optional[int] = ..., site: _Optional[str] = ...) -> None: ...

class SubmapCloud(_message.Message):
    __slots__ = ("id", "total", "points")
    ID_FIELD_NUMBER: _ClassVar[int]
    TOTAL_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    id: str
    total: int
    points: Tensor
    def __init__(self, id: _Optional[str] = ..., total: _Optional[int] = ..., points: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class GetSubmapKeyframesRequest(_message.Message):
    __slots__ = ("id", "site")
    ID_FIELD_NUMBER: _ClassVar[int]
    SITE_FIELD_NUMBER: _ClassVar[int]
    id: str
    site: str
    def __init__(self, id: _Optional[str] = ..., site: _Optional[str] = ...) -> None: ...

class KeyframeView(_message.Message):
    __slots__ = ("pose", "intrinsics", "thumbnail")
    POSE_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    THUMBNAIL_FIELD_NUMBER: _ClassVar[int]
    pose: Tensor
    intrinsics: Intrinsics
    thumbnail: bytes
    def __init__(self, pose: _Optional[_Union[Tensor, _Mapping]] = ..., intrinsics: _Optional[_Union[Intrinsics, _Mapping]] = ..., thumbnail: _Optional[bytes] = ...) -> None: ...

class SubmapKeyframes(_message.Message):
    __slots__ = ("id", "keyframes")
    ID_FIELD_NUMBER: _ClassVar[int]
    KEYFRAMES_FIELD_NUMBER: _ClassVar[int]
    id: str
    keyframes: _containers.RepeatedCompositeFieldContainer[KeyframeView]
    def __init__(self, id: _Optional[str] = ..., keyframes: _Optional[_Iterable[_Union[KeyframeView, _Mapping]]] = ...) -> None: ...

class ListSitesRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class SiteInfo(_message.Message):
    __slots__ = ("site", "submaps", "loaded")
    SITE_FIELD_NUMBER: _ClassVar[int]
    SUBMAPS_FIELD_NUMBER: _ClassVar[int]
    LOADED_FIELD_NUMBER: _ClassVar[int]
    site: str
    submaps: int
    loaded: bool
    def __init__(self, site: _Optional[str] = ..., submaps: _Optional[int] = ..., loaded: _Optional[bool] = ...) -> None: ...

class ListSitesReply(_message.Message):
    __slots__ = ("sites",)
    SITES_FIELD_NUMBER: _ClassVar[int]
    sites: _containers.RepeatedCompositeFieldContainer[SiteInfo]
    def __init__(self, sites: _Optional[_Iterable[_Union[SiteInfo, _Mapping]]] = ...) -> None: ...

class DeleteSiteRequest(_message.Message):
    __slots__ = ("site", "confirm")
    SITE_FIELD_NUMBER: _ClassVar[int]
    CONFIRM_FIELD_NUMBER: _ClassVar[int]
    site: str
    confirm: str
    def __init__(self, site: _Optional[str] = ..., confirm: _Optional[str] = ...) -> None: ...

class DeleteSiteReply(_message.Message):
    __slots__ = ("site", "deleted")
    SITE_FIELD_NUMBER: _ClassVar[int]
    DELETED_FIELD_NUMBER: _ClassVar[int]
    site: str
    deleted: int
    def __init__(self, site: _Optional[str] = ..., deleted: _Optional[int] = ...) -> None: ...

class GetModelRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ModelCard(_message.Message):
    __slots__ = ("name", "descriptor_dim", "trained", "card")
    NAME_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTOR_DIM_FIELD_NUMBER: _ClassVar[int]
    TRAINED_FIELD_NUMBER: _ClassVar[int]
    CARD_FIELD_NUMBER: _ClassVar[int]
    name: str
    descriptor_dim: int
    trained: bool
    card: _struct_pb2.Struct
    def __init__(self, name: _Optional[str] = ..., descriptor_dim: _Optional[int] = ..., trained: _Optional[bool] = ..., card: _Optional[_Union[_struct_pb2.Struct, _Mapping]] = ...) -> None: ...

class LocalizeRequest(_message.Message):
    __slots__ = ("image", "image_array", "intrinsics", "submap_id", "cloud", "cloud_ply", "depth_png", "depth", "depth_scale", "max_keypoints", "patch_size", "ratio", "reprojection_px", "axes", "method", "candidates", "retrieval", "site")
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    IMAGE_ARRAY_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    SUBMAP_ID_FIELD_NUMBER: _ClassVar[int]
    CLOUD_FIELD_NUMBER: _ClassVar[int]
    CLOUD_PLY_FIELD_NUMBER: _ClassVar[int]
    DEPTH_PNG_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    DEPTH_SCALE_FIELD_NUMBER: _ClassVar[int]
    MAX_KEYPOINTS_FIELD_NUMBER: _ClassVar[int]
    PATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    RATIO_FIELD_NUMBER: _ClassVar[int]
    REPROJECTION_PX_FIELD_NUMBER: _ClassVar[int]
    AXES_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    RETRIEVAL_FIELD_NUMBER: _ClassVar[int]
    SITE_FIELD_NUMBER: _ClassVar[int]
    image: bytes
    image_array: Tensor
    intrinsics: Intrinsics
    submap_id: str
    cloud: Tensor
    cloud_ply: bytes
    depth_png: bytes
    depth: Tensor
    depth_scale: float
    max_keypoints: int
    patch_size: int
    ratio: float
    reprojection_px: float
    axes: Tensor
    method: str
    candidates: int
    retrieval: str
    site: str
    def __init__(self, image: _Optional[bytes] = ..., image_array: _Optional[_Union[Tensor, _Mapping]] = ..., intrinsics: _Optional[_Union[Intrinsics, _Mapping]] = ..., submap_id: _Optional[str] = ..., cloud: _Optional[_Union[Tensor, _Mapping]] = ..., cloud_ply: _Optional[bytes] = ..., depth_png: _Optional[bytes] = ..., depth: _Optional[_Union[Tensor, _Mapping]] = ..., depth_scale: _Optional[float] = ..., max_keypoints: _Optional[int] = ..., patch_size: _Optional[int] = ..., ratio: _Optional[float] = ..., reprojection_px: _Optional[float] = ..., axes: _Optional[_Union[Tensor, _Mapping]] = ..., method: _Optional[str] = ..., candidates: _Optional[int] = ..., retrieval: _Optional[str] = ..., site: _Optional[str] = ...) -> None: ...

class LocalizeCandidate(_message.Message):
    __slots__ = ("submap_id", "score", "method", "success", "reason", "num_matches", "num_inliers", "fitness", "inlier_rmse")
    SUBMAP_ID_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    SUCCESS_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    NUM_MATCHES_FIELD_NUMBER: _ClassVar[int]
    NUM_INLIERS_FIELD_NUMBER: _ClassVar[int]
    FITNESS_FIELD_NUMBER: _ClassVar[int]
    INLIER_RMSE_FIELD_NUMBER: _ClassVar[int]
    submap_id: str
    score: float
    method: str
    success: bool
    reason: str
    num_matches: int
    num_inliers: int
    fitness: float
    inlier_rmse: float
    def __init__(self, submap_id: _Optional[str] = ..., score: _Optional[float] = ..., method: _Optional[str] = ..., success: _Optional[bool] = ..., reason: _Optional[str] = ..., num_matches: _Optional[int] = ..., num_inliers: _Optional[int] = ..., fitness: _Optional[float] = ..., inlier_rmse: _Optional[float] = ...) -> None: ...

class RegistrationThresholds(_message.Message):
    __slots__ = ("min_fitness", "max_rmse", "max_free_space", "min_colour_correlation")
    MIN_FITNESS_FIELD_NUMBER: _ClassVar[int]
    MAX_RMSE_FIELD_NUMBER: _ClassVar[int]
    MAX_FREE_SPACE_FIELD_NUMBER: _ClassVar[int]
    MIN_COLOUR_CORRELATION_FIELD_NUMBER: _ClassVar[int]
    min_fitness: float
    max_rmse: float
    max_free_space: float
    min_colour_correlation: float
    def __init__(self, min_fitness: _Optional[float] = ..., max_rmse: _Optional[float] = ..., max_free_space: _Optional[float] = ..., min_colour_correlation: _Optional[float] = ...) -> None: ...

class LocalizeReply(_message.Message):
    __slots__ = ("model", "success", "reason", "pose", "num_keypoints", "num_points", "num_matches", "num_inliers", "uv", "xyz", "inliers", "submap_id", "method", "candidates", "fitness", "inlier_rmse", "thresholds")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    SUCCESS_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    NUM_KEYPOINTS_FIELD_NUMBER: _ClassVar[int]
    NUM_POINTS_FIELD_NUMBER: _ClassVar[int]
    NUM_MATCHES_FIELD_NUMBER: _ClassVar[int]
    NUM_INLIERS_FIELD_NUMBER: _ClassVar[int]
    UV_FIELD_NUMBER: _ClassVar[int]
    XYZ_FIELD_NUMBER: _ClassVar[int]
    INLIERS_FIELD_NUMBER: _ClassVar[int]
    SUBMAP_ID_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    FITNESS_FIELD_NUMBER: _ClassVar[int]
    INLIER_RMSE_FIELD_NUMBER: _ClassVar[int]
    THRESHOLDS_FIELD_NUMBER: _ClassVar[int]
    model: str
    success: bool
    reason: str
    pose: Tensor
    num_keypoints: int
    num_points: int
    num_matches: int
    num_inliers: int
    uv: Tensor
    xyz: Tensor
    inliers: Tensor
    submap_id: str
    method: str
    candidates: _containers.RepeatedCompositeFieldContainer[LocalizeCandidate]
    fitness: float
    inlier_rmse: float
    thresholds: RegistrationThresholds
    def __init__(self, model: _Optional[str] = ..., success: _Optional[bool] = ..., reason: _Optional[str] = ..., pose: _Optional[_Union[Tensor, _Mapping]] = ..., num_keypoints: _Optional[int] = ..., num_points: _Optional[int] = ..., num_matches: _Optional[int] = ..., num_inliers: _Optional[int] = ..., uv: _Optional[_Union[Tensor, _Mapping]] = ..., xyz: _Optional[_Union[Tensor, _Mapping]] = ..., inliers: _Optional[_Union[Tensor, _Mapping]] = ..., submap_id: _Optional[str] = ..., method: _Optional[str] = ..., candidates: _Optional[_Iterable[_Union[LocalizeCandidate, _Mapping]]] = ..., fitness: _Optional[float] = ..., inlier_rmse: _Optional[float] = ..., thresholds: _Optional[_Union[RegistrationThresholds, _Mapping]] = ...) -> None: ...

class CompleteDepthRequest(_message.Message):
    __slots__ = ("image", "image_array", "sparse_uv", "sparse_z", "intrinsics", "grid", "pose")
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    IMAGE_ARRAY_FIELD_NUMBER: _ClassVar[int]
    SPARSE_UV_FIELD_NUMBER: _ClassVar[int]
    SPARSE_Z_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    GRID_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    image: bytes
    image_array: Tensor
    sparse_uv: Tensor
    sparse_z: Tensor
    intrinsics: Intrinsics
    grid: int
    pose: Tensor
    def __init__(self, image: _Optional[bytes] = ..., image_array: _Optional[_Union[Tensor, _Mapping]] = ..., sparse_uv: _Optional[_Union[Tensor, _Mapping]] = ..., sparse_z: _Optional[_Union[Tensor, _Mapping]] = ..., intrinsics: _Optional[_Union[Intrinsics, _Mapping]] = ..., grid: _Optional[int] = ..., pose: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class CompleteDepthReply(_message.Message):
    __slots__ = ("model", "depth")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    model: str
    depth: Tensor
    def __init__(self, model: _Optional[str] = ..., depth: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...

class TrackConfig(_message.Message):
    __slots__ = ("intrinsics", "method", "submaps", "candidates", "site")
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    SUBMAPS_FIELD_NUMBER: _ClassVar[int]
    CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    SITE_FIELD_NUMBER: _ClassVar[int]
    intrinsics: Intrinsics
    method: str
    submaps: _containers.RepeatedScalarFieldContainer[str]
    candidates: int
    site: str
    def __init__(self, intrinsics: _Optional[_Union[Intrinsics, _Mapping]] = ..., method: _Optional[str] = ..., submaps: _Optional[_Iterable[str]] = ..., candidates: _Optional[int] = ..., site: _Optional[str] = ...) -> None: ...

class TrackFrame(_message.Message):
    __slots__ = ("image", "image_array", "timestamp", "intrinsics", "depth_png", "depth", "depth_scale")
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    IMAGE_ARRAY_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    DEPTH_PNG_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    DEPTH_SCALE_FIELD_NUMBER: _ClassVar[int]
    image: bytes
    image_array: Tensor
    timestamp: float
    intrinsics: Intrinsics
    depth_png: bytes
    depth: Tensor
    depth_scale: float
    def __init__(self, image: _Optional[bytes] = ..., image_array: _Optional[_Union[Tensor, _Mapping]] = ..., timestamp: _Optional[float] = ..., intrinsics: _Optional[_Union[Intrinsics, _Mapping]] = ..., depth_png: _Optional[bytes] = ..., depth: _Optional[_Union[Tensor, _Mapping]] = ..., depth_scale: _Optional[float] = ...) -> None: ...

class TrackRequest(_message.Message):
    __slots__ = ("config", "frame")
    CONFIG_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    config: TrackConfig
    frame: TrackFrame
    def __init__(self, config: _Optional[_Union[TrackConfig, _Mapping]] = ..., frame: _Optional[_Union[TrackFrame, _Mapping]] = ...) -> None: ...

class TrackReply(_message.Message):
    __slots__ = ("index", "state", "pose", "num_inliers", "num_matches", "reason", "submap_id", "server_ms", "timestamp", "dropped", "dropped_total", "error_code", "session", "fitness")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    NUM_INLIERS_FIELD_NUMBER: _ClassVar[int]
    NUM_MATCHES_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    SUBMAP_ID_FIELD_NUMBER: _ClassVar[int]
    SERVER_MS_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    DROPPED_FIELD_NUMBER: _ClassVar[int]
    DROPPED_TOTAL_FIELD_NUMBER: _ClassVar[int]
    ERROR_CODE_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    FITNESS_FIELD_NUMBER: _ClassVar[int]
    index: int
    state: str
    pose: Tensor
    num_inliers: int
    num_matches: int
    reason: str
    submap_id: str
    server_ms: float
    timestamp: float
    dropped: _containers.RepeatedScalarFieldContainer[int]
    dropped_total: int
    error_code: str
    session: str
    fitness: float
    def __init__(self, index: _Optional[int] = ..., state: _Optional[str] = ..., pose: _Optional[_Union[Tensor, _Mapping]] = ..., num_inliers: _Optional[int] = ..., num_matches: _Optional[int] = ..., reason: _Optional[str] = ..., submap_id: _Optional[str] = ..., server_ms: _Optional[float] = ..., timestamp: _Optional[float] = ..., dropped: _Optional[_Iterable[int]] = ..., dropped_total: _Optional[int] = ..., error_code: _Optional[str] = ..., session: _Optional[str] = ..., fitness: _Optional[float] = ...) -> None: ...
