"""Frame ranges and submap plans over a scan's frame indices, and video decoding (numpy; OpenCV only for video)."""

from __future__ import annotations

from typing import Iterator

import numpy as np


def parse_frames(spec: str | None) -> slice | None:
    """'a:b' or 'a:b:c' (a Python slice over frame indices) -> slice; None or '' -> None."""
    if spec is None or spec == "":
        return None
    if isinstance(spec, slice):
        return spec
    parts = spec.split(":")
    if len(parts) not in (2, 3):
        raise ValueError(f"--frames must look like a:b or a:b:c, got {spec!r}")
    try:
        return slice(*(int(p) if p.strip() else None for p in parts))
    except ValueError:
        raise ValueError(f"--frames must hold integers, got {spec!r}") from None


def frames_str(frames) -> str | None:
    """A frame slice as the 'a:b' text of ``--frames``, or a set of frame indices as its runs ``"0:12,20:31,40"``
    (the text of :func:`parse_frame_set`); None stays None."""
    if frames is None:
        return None
    if not isinstance(frames, slice):
        idx = sorted({int(i) for i in frames})
        runs, start = [], None
        for k, i in enumerate(idx):
            if start is None:
                start = i
            if k + 1 == len(idx) or idx[k + 1] != i + 1:
                runs.append(str(i) if i == start else f"{start}:{i + 1}")
                start = None
        return ",".join(runs)
    parts = [frames.start, frames.stop] + ([frames.step] if frames.step is not None else [])
    return ":".join("" if x is None else str(x) for x in parts)


def parse_frame_set(spec: str | None, count: int) -> set[int]:
    """Frame indices of a comma-separated list of slices and indices (``"90:111,200,300:321"``) of a scan of ``count`` frames."""
    out: set[int] = set()
    if not spec:
        return out
    idx = np.arange(count)
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        if ":" in part:
            out.update(int(i) for i in idx[parse_frames(part)])
        else:
            try:
                i = int(part)
            except ValueError:
                raise ValueError(f"not a frame index or range: {part!r} (use e.g. 90:111,200)") from None
            if not -count <= i < count:
                raise ValueError(f"frame {i} out of range for a scan of {count} frames")
            out.add(i % count)
    return out


def plan_submaps(frames: list[int] | np.ndarray, submap_frames: int = 30, overlap: int = 10, keyframe_stride: int = 3) -> list[list[int]]:
    """Cut a scan's usable frames (sorted indices) into submaps of consecutive frames; returns each one's keyframes.

    Runs of ``submap_frames`` usable frames, each starting ``submap_frames - overlap`` frames
    after the last, the last run ending at the last frame (so every frame is in a submap);
    every ``keyframe_stride``-th frame of a run is one of its keyframes (the run's last
    frame too, so a submap spans its whole run). A scan shorter than one run is one submap.
    """
    if submap_frames < 1 or not 0 <= overlap < submap_frames or keyframe_stride < 1:
        raise ValueError(f"need submap_frames >= 1, 0 <= overlap < submap_frames and keyframe_stride >= 1; got {submap_frames}, {overlap}, {keyframe_stride}")
    frames = [int(i) for i in frames]
    if not frames:
        return []
    step = submap_frames - overlap
    starts = list(range(0, max(len(frames) - submap_frames, 0) + 1, step))
    if starts[-1] + submap_frames < len(frames):
        starts.append(len(frames) - submap_frames)
    out = []
    for s in starts:
        run = frames[s : s + submap_frames]
        keys = run[::keyframe_stride]
        if keys[-1] != run[-1]:
            keys.append(run[-1])
        out.append(keys)
    return out


def video_frames(path, frames: slice | None = None) -> Iterator[tuple[int, np.ndarray, float | None]]:
    """(frame number, (H, W, 3) uint8 RGB, timestamp s from the container's frame rate) of a video file, decoded
    with OpenCV one at a time; ``frames`` picks a slice of the frame numbers."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ValueError(f"{path}: OpenCV cannot open it as a video")
    fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    start, stop, step = (frames.start or 0, frames.stop, frames.step or 1) if frames is not None else (0, None, 1)
    i = 0
    try:
        while stop is None or i < stop:
            ok, bgr = cap.read()
            if not ok:
                break
            if i >= start and (i - start) % step == 0:
                yield i, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), (i / fps if fps > 0 else None)
            i += 1
    finally:
        cap.release()
