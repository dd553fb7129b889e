"""Maps from RGB-D scans, on the client side: plan a scan's submaps and upload their keyframes.

    from lcd.client import LCDClient
    with LCDClient("http://127.0.0.1:8000") as client:
        records = client.build_map("scans/my-room")        # one submap per 30 frames, 10 shared
        loc = client.localize("photo.jpg", intrinsics)    # where was it taken? (retrieval, then pose)

:func:`plan` reads a scan in any layout :func:`lcd.scans.open_scan` knows (for the
file-per-frame layouts, 3DMatch, Redwood, TUM, nerfstudio, ARKitScenes: file lists, poses and
intrinsics only, no pixel is decoded, so the SDK needs no OpenCV), keeps its frames with finite
poses (minus ``exclude``), and cuts them into submaps of consecutive frames
(:func:`lcd.scans.plan_submaps`). Every keyframe's colour and depth file must exist and its
upload fit ``max_request_bytes``: a scan without depth or poses fails here, before anything is
sent. Each submap is then one ``add_submap`` call with its keyframes as the scan's own encoded
files (JPEG / PNG colour, 16-bit PNG depth) and the scan's depth scale. Captures whose frames
are not such files (a video, an archive, a ``.sens``, colour and depth of different sizes) send
each keyframe decoded into the frame camera: colour as JPEG, depth as a
16-bit PNG in millimetres. Ids are ``<name>-NNN``: building the same scan again under the same
name replaces its submaps, and submaps of that name that the new plan no longer has are
deleted at the end, so a map is never duplicated, even after an interrupted build.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lcd.scans import ScanError, open_scan, parse_frame_set, parse_frames, plan_submaps

from .inputs import depth_png

DEFAULT_MAX_REQUEST_BYTES = 60 * 2**20  # under the server's default 64 MiB body limit


@dataclass
class SubmapPlan:
    """One submap of a plan: its id, the scan frames of its keyframes, their files and metadata; :meth:`keyframes` reads
    the files for the add_submap call that uploads them (one submap's images in memory at a time)."""

    id: str
    frames: list[int]
    files: list[tuple[Path | None, Path | None]] = field(repr=False)
    poses: np.ndarray = field(repr=False)
    intrinsics: dict = field(repr=False)
    depth_scale: float
    metadata: dict = field(repr=False)
    bytes: int = 0
    scan: Any = field(default=None, repr=False)  # decodes the keyframes that are not files of the frame's own
    max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES

    def keyframes(self) -> list[dict]:
        """The keyframes as ``add_submap(keyframes=...)`` takes them: encoded colour and depth, poses, intrinsics, depth scale."""
        out, size = [], 0
        for i, (c, d), pose in zip(self.frames, self.files, self.poses):
            color = _read(c, "colour") if c is not None else self.scan.color_jpeg(i)
            depth, scale = (_read(d, "depth"), self.depth_scale) if d is not None else depth_png(self.scan.depth(i), 1000.0)
            size += len(color) + len(depth)
            out.append({"color": color, "depth": depth, "pose": pose, "intrinsics": self.intrinsics, "depth_scale": scale})
        if size > self.max_request_bytes:
            raise ValueError(f"submap {self.id} ({len(self.frames)} keyframes) is {size / 2**20:.1f} MiB of images, over {self.max_request_bytes / 2**20:.0f} "
                             "MiB a request: use fewer --submap-frames or a larger --keyframe-stride")  # fmt: skip
        return out


@dataclass
class MapPlan:
    """A scan cut into submaps: ``name`` (the id prefix), the scan's root, and the submaps in order."""

    name: str
    scan: str
    submaps: list[SubmapPlan]

    @property
    def ids(self) -> list[str]:
        return [s.id for s in self.submaps]


def map_name(scan: str | Path) -> str:
    """A submap id prefix from a scan folder's name (letters, digits, '.', '_', '-')."""
    name = re.sub(r"[^A-Za-z0-9._-]+", "-", Path(scan).resolve().name).strip("-._") or "map"
    return name[:100]


def plan(
    scan: str | Path, name: str | None = None, *, frames: str | slice | None = None, exclude: str | None = None, submap_frames: int = 30,
    overlap: int = 10, keyframe_stride: int = 3, metadata: dict | None = None, max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES,
) -> MapPlan:  # fmt: skip
    """The submaps of a scan and their upload calls (see the module docstring); raises ValueError before any upload.

    frames: a range of frame indices to use ('a:b'); exclude: frames to leave out ('90:111,200'),
    e.g. held-out query frames; submap_frames / overlap: frames per submap and frames two
    neighbouring submaps share; keyframe_stride: every n-th frame of a submap is uploaded.
    """
    try:
        s = open_scan(scan)
    except ScanError as exc:
        raise ValueError(f"cannot read the scan {scan}: {exc}") from None
    name = map_name(s.name) if name is None else str(name)
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]{0,119}", name):
        raise ValueError(f"map name must be 1-120 characters of letters, digits, '.', '_' or '-', starting with a letter or digit; got {name!r}")
    idx = np.arange(len(s))
    if frames is not None:
        idx = idx[parse_frames(frames) if isinstance(frames, str) else frames]
    try:
        skip = parse_frame_set(exclude, len(s))
    except ValueError as exc:
        raise ValueError(f"exclude: {exc}") from None
    usable = [int(i) for i in idx if s.valid[i] and int(i) not in skip]
    if not usable:
        why = "no frame has a finite pose" if not s.valid.any() else "every frame of the range is excluded or has no finite pose"
        raise ValueError(f"{s.root}: nothing to map ({why})")
    runs = plan_submaps(usable, submap_frames, overlap, keyframe_stride)
    intr = s.intrinsics
    intrinsics = {"fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy, "width": intr.width, "height": intr.height}
    out = []
    for k, keys in enumerate(runs):
        files = [(s.color_file(i), s.depth_file(i)) for i in keys]
        size = sum((_size(c, "colour") if c is not None else 0) + (_size(d, "depth") if d is not None else 0) for c, d in files)
        sid = f"{name}-{k:03d}"
        if size > max_request_bytes:
            raise ValueError(
                f"submap {sid} (frames {keys[0]}..{keys[-1]}, {len(keys)} keyframes) is {size / 2**20:.1f} MiB of images, over "
                f"{max_request_bytes / 2**20:.0f} MiB a request: use fewer --submap-frames or a larger --keyframe-stride"
            )
        meta = {**(metadata or {}), "map": name, "scan": s.name, "frames": [keys[0], keys[-1]], "keyframes": keys}
        out.append(SubmapPlan(sid, keys, files, s.poses[keys], intrinsics, s.depth_scale, meta, size, s, max_request_bytes))
    return MapPlan(name, str(s.root), out)


def _size(path: Path, what: str) -> int:
    try:
        return path.stat().st_size
    except FileNotFoundError:
        raise ValueError(f"missing {what} image {path}: every keyframe needs colour and depth") from None
    except OSError as exc:
        raise ValueError(f"cannot read {what} image {path}: {exc.strerror or exc}") from None


def _read(path: Path, what: str) -> bytes:
    path = Path(path)
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise ValueError(f"missing {what} image {path}: every keyframe needs colour and depth") from None
    except OSError as exc:
        raise ValueError(f"cannot read {what} image {path}: {exc.strerror or exc}") from None


def stale(plan_: MapPlan, records: list[dict]) -> list[str]:
    """Ids of stored submaps of this map's name that the plan no longer has (a rebuild with other settings)."""
    keep = set(plan_.ids)
    return sorted(r["id"] for r in records if (r.get("metadata") or {}).get("map") == plan_.name and r["id"] not in keep)


def progress(total: int, enabled: bool, unit: str = "submap") -> Any:
    """A tqdm bar on stderr (a no-op object when disabled)."""
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, desc="lcd map build", disable=not enabled, dynamic_ncols=True)

