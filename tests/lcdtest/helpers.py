"""Helpers of the SDK and gRPC tests: metrics of a running server, polling, random patches."""

from __future__ import annotations

import re
import time

import httpx
import numpy as np


def metric(url: str, name: str, *, api_key: str | None = None, **labels) -> float:
    """Sum of the Prometheus samples ``name{labels...}`` of a server (0 when absent); ``api_key`` where keys are on."""
    headers = {"Authorization": f"Bearer {api_key}"} if api_key else None
    text = httpx.get(url + "/metrics", timeout=10.0, headers=headers).text
    total = 0.0
    for line in text.splitlines():
        m = re.match(r'^([a-zA-Z_:][\w:]*)(\{(?:[^}"]|"[^"]*")*\})?\s+(\S+)$', line)  # label values may hold braces
        if not m or m.group(1) != name:
            continue
        got = dict(re.findall(r'(\w+)="([^"]*)"', m.group(2) or ""))
        if all(got.get(k) == str(v) for k, v in labels.items()):
            total += float(m.group(3))
    return total


def wait_for(predicate, timeout: float = 10.0, what: str = "condition"):
    """Poll ``predicate`` until it is truthy (ordering in tests, not a timing assertion)."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        value = predicate()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def image_patches(n: int, seed: int = 0, dtype=np.uint8) -> np.ndarray:
    """(n, 64, 64, 3) random image patches, uint8 or float32 in [0, 1]."""
    rng = np.random.default_rng(seed)
    p = rng.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8)
    return p if dtype == np.uint8 else (p.astype(np.float32) / 255.0).astype(np.float32)


def point_patches(n: int, seed: int = 0) -> np.ndarray:
    """(n, 1024, 6) float32 random point patches: xyz in [-1, 1], rgb in [0, 1]."""
    rng = np.random.default_rng(seed)
    p = np.empty((n, 1024, 6), np.float32)
    p[..., :3] = rng.uniform(-1, 1, (n, 1024, 3))
    p[..., 3:] = rng.uniform(0, 1, (n, 1024, 3))
    return p


def crop(cloud: np.ndarray, radius: float) -> np.ndarray:
    """The points of a (M, 6) cloud within ``radius`` m of its middle point: a small, cheap submap.

    Point patches cost ~14 ms each on the shipped model, and a submap describes one
    patch per 0.15 m voxel; crop(clouds[1], 1.0) and crop(clouds[3], 1.0) give 70+
    descriptors (the first submap of a store needs 64 to fit the VLAD dictionary).
    """
    centre = cloud[len(cloud) // 2, :3]
    return np.ascontiguousarray(cloud[np.linalg.norm(cloud[:, :3] - centre, axis=1) < radius])


def fake_encode(graph: str, rows: np.ndarray) -> np.ndarray:
    """A deterministic stand-in 'model' for the pipeline tests: the mean of each row's channels, one-hot-ish, unit norm (N, 4)."""
    flat = rows.reshape(len(rows), -1, rows.shape[-1]).mean(axis=1)[:, :3]
    z = np.concatenate([flat, np.ones((len(rows), 1), np.float32)], axis=1)
    return (z / np.linalg.norm(z, axis=1, keepdims=True)).astype(np.float32)


def big_png(width: int, height: int) -> bytes:
    """A valid PNG of width x height black RGB pixels, compressed row by row (never held decoded)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    z = zlib.compressobj(9)
    row = bytes(1 + 3 * width)
    body = b"".join(z.compress(row) for _ in range(height)) + z.flush()
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", body) + chunk(b"IEND", b"")
