"""RGB-D scan readers: research layouts and the captures of phone apps and public datasets.

Every reader gives the same thing: a :class:`Scan` of frames with camera-to-world poses in metres
(OpenCV camera axes), colour and depth in one frame camera, read one frame at a time.

Layouts (auto-detected by :func:`open_scan`; ``layout=`` / ``--layout NAME`` forces one), one module each:

- ``3dmatch`` (:mod:`.threedmatch`): 3DMatch / 7-Scenes ``frame-XXXXXX.*`` files;
- ``redwood`` (:mod:`.redwood`): Open3D's ``image/``, ``depth/``, ``trajectory.log``;
- ``tum`` (:mod:`.tum`): TUM RGB-D's ``rgb.txt``, ``depth.txt``, ``groundtruth.txt``;
- ``stray`` (:mod:`.stray`): a Stray Scanner folder (``rgb.mp4``, ``depth/``, ``odometry.csv``);
- ``record3d`` (:mod:`.record3d`): a Record3D ``.r3d`` file or its EXR + JPG export;
- ``nerfstudio`` (:mod:`.nerfstudio`): a ``transforms.json`` (Polycam, Record3D, nerfstudio);
- ``scannet`` (:mod:`.scannet`): a ScanNet ``.sens`` file;
- ``arkitscenes`` (:mod:`.arkitscenes`): an ARKitScenes ``<video_id>_frames`` folder.

Each module's docstring states the conventions it maps. A file-per-frame layout opens with numpy alone
(file lists, poses, intrinsics, the image size from a PNG header): OpenCV is imported only to decode
pixels, so the SDK's map builder reads those without it. Depth values 0 and 65535 are invalid and read
as 0. Frames whose pose is not finite stay in the scan with ``Scan.valid[i] == False``.

Adding a format touches one new module (``NAME``, ``detect(path)``, ``read(path, **options)``) and one
line of ``READERS``.
"""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

from . import arkitscenes, nerfstudio, record3d, redwood, scannet, stray, threedmatch, tum
from .base import DEFAULT_MAX_WIDTH, Frame, Scan, ScanError, read_color, read_depth  # noqa: F401  (the package's API)
from .frames import frames_str, parse_frame_set, parse_frames, plan_submaps, video_frames  # noqa: F401
from .redwood import read_intrinsics_json, read_trajectory_log  # noqa: F401

# Detection order matters only where one folder could match two: the research layouts first, then the captures.
READERS: dict[str, ModuleType] = {m.NAME: m for m in (threedmatch, redwood, tum, stray, record3d, nerfstudio, scannet, arkitscenes)}
LAYOUTS = tuple(READERS)


def detect_layout(path: str | Path) -> str:
    """The layout of a scan folder or capture file (one of LAYOUTS); ScanError if none fits."""
    root = Path(path)
    if not root.exists():
        raise ScanError(f"scan {root} does not exist")
    for name, reader in READERS.items():
        if reader.detect(root):
            return name
    if root.is_file():
        raise ScanError(f"{root}: not a capture file this service reads (a Record3D .r3d, a ScanNet .sens or a nerfstudio transforms.json)")
    raise ScanError(
        f"{root}: unknown scan layout; expected camera-intrinsics.txt + frame-*.pose.txt (3DMatch), trajectory.log + image/ + depth/ "
        "(Redwood), rgb.txt + depth.txt + groundtruth.txt (TUM), rgb.mp4 + odometry.csv (Stray Scanner), metadata.json + rgb/ + depth/ "
        "(Record3D export), transforms.json (nerfstudio / Polycam) or lowres_wide/ + lowres_wide.traj (ARKitScenes); --layout names one"
    )


def open_scan(path: str | Path | Scan, layout: str | None = None, **options) -> Scan:
    """Open a scan folder or capture file, auto-detecting its layout unless given (one of LAYOUTS).

    A :class:`Scan` passes through as it is. options: ``max_width`` (the frame camera's largest width,
    default 640) and, for the captures that record depth confidence (stray, record3d), ``min_confidence``
    (0, 1 or 2: the least confidence a depth pixel keeps, default 1).
    """
    if isinstance(path, Scan):
        return path
    if layout is not None and layout not in READERS:
        raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    root = Path(path).expanduser().resolve()
    if not root.exists():
        raise ScanError(f"scan {root} does not exist")
    layout = layout or detect_layout(root)
    reader = READERS[layout]
    if root.is_file() and layout in ("3dmatch", "redwood", "tum", "stray", "arkitscenes"):
        raise ScanError(f"{root}: the {layout} layout is a folder, not a file")
    try:
        return reader.read(root, **options)
    except ScanError:
        raise
    except (OSError, KeyError, IndexError, TypeError, UnicodeDecodeError) as exc:
        # a malformed capture must read as one clear error naming it, never a traceback
        raise ScanError(f"{root}: cannot read it as a {layout} capture: {type(exc).__name__}: {exc}") from None
