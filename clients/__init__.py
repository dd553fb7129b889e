"""The Python SDK of the LCD descriptor service: numpy in, numpy out.

    from lcd.client import LCDClient, LCDGrpcClient, LCDError

    http = LCDClient("http://localhost:8000")      # REST
    rpc = LCDGrpcClient("localhost:50051")         # gRPC, same methods
    descriptors = rpc.describe_points(patches=patches)            # (N, 1024, 6) -> (N, D)
    matches, distances = http.match(descriptors_2d, descriptors)
    loc = rpc.localize(image, intrinsics, submap_id="room-1")   # Localization: success, pose (4, 4), inliers
    depth = http.complete_depth(image, uv, z, intrinsics)       # (H, W) float32, 0 = unknown
    lab = LCDClient("http://localhost:8000", site="lab")        # submaps in the site "lab" (site=: per call)

``AsyncLCDClient`` / ``AsyncLCDGrpcClient`` are the asyncio variants. Every failure
is an :class:`LCDError` with the HTTP ``status``, the gRPC ``code`` and the server's
``message``. Needs only numpy, httpx, grpcio and protobuf (no torch, no onnxruntime).
"""

from .errors import LCDError
from .grpc_client import AsyncLCDGrpcClient, LCDGrpcClient
from .http import AsyncLCDClient, LCDClient
from .results import Localization, TrackResult
from .retry import Retry

__all__ = ["AsyncLCDClient", "AsyncLCDGrpcClient", "LCDClient", "LCDError", "LCDGrpcClient", "Localization", "Retry", "TrackResult", "connect"]


def connect(server: str, **kwargs) -> LCDClient | LCDGrpcClient:
    """A client for ``server``: ``http(s)://host:port`` -> :class:`LCDClient`, ``grpc://`` / ``grpcs://`` (TLS) -> :class:`LCDGrpcClient`."""
    if server.startswith(("grpc://", "grpcs://")):
        return LCDGrpcClient(server, **kwargs)
    return LCDClient(server, **kwargs)
