"""``lcd map view``: a stored map and the poses of results in a 3D web view (viser), read through the SDK.

    lcd map view --server http://127.0.0.1:8000                 # then open http://127.0.0.1:8080
    lcd map view --results where.json track.json               # the poses of lcd localize / lcd track results
    lcd track --scan scans/my-walk --live live.jsonl & lcd map view --follow live.jsonl   # a running track, live

What it draws, every part read through the SDK (so it works against any server, REST or gRPC):

- each submap's stored coloured cloud (:meth:`~lcd.client.calls.API.submap_cloud`), the ``max_points`` budget split
  over the submaps by their stored sizes (:func:`split_budget`);
- each keyframe as a camera frustum showing its thumbnail (:meth:`~lcd.client.calls.API.submap_keyframes`); a submap
  stored before thumbnails were kept draws its record's ``cameras`` (centre and optical axis) as bare frusta;
- the poses of results files (:func:`read_poses`) as frusta, and their trajectory as a line; ``--follow FILE`` re-reads
  a growing file every ``interval`` seconds and draws what is new (``lcd track --live`` writes one JSON line per result as
  it arrives; ``lcd track --out`` writes its JSON at the end).

Poses are camera-to-world with OpenCV camera axes (x right, y down, z forward), which is viser's camera convention too;
the scene's up direction is the keyframe cameras' mean up (their -y). viser (the ``viewer`` extra) serves its own bundled
web client, so the page needs no network. No OpenCV: thumbnails are decoded with imageio (a viser dependency).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np

KEYFRAME_COLOR = (90, 90, 90)
RESULT_COLOR = (20, 160, 60)
LATEST_COLOR = (230, 40, 40)
FOLLOW_COLOR = (30, 90, 220)


def _viser():
    try:
        import viser
    except ImportError:
        raise SystemExit("lcd map view needs viser: pip install 'lcd-service[viewer]'") from None
    return viser


def split_budget(sizes: list[int], budget: int) -> list[int]:
    """Points asked of each submap: ``budget`` split in proportion to their stored ``sizes``, each at least 1 (a submap
    smaller than its share gets all of it)."""
    sizes = np.maximum(np.asarray(sizes, np.int64), 1)
    if sizes.sum() <= budget:
        return sizes.tolist()
    return np.maximum(1, np.floor(budget * sizes / sizes.sum())).astype(np.int64).tolist()


def _pose(value: Any) -> np.ndarray | None:
    if value is None:
        return None
    pose = np.asarray(value, np.float64)
    return pose if pose.shape == (4, 4) and np.isfinite(pose).all() else None


def _rows(doc: Any) -> list[Any]:
    if isinstance(doc, dict):
        if "frames" in doc:  # lcd track --out
            return [r.get("pose") if isinstance(r, dict) else None for r in doc["frames"]]
        return [doc.get("pose")]  # lcd localize's JSON summary, a track --live line, {"pose": 4x4}
    if isinstance(doc, list):  # a list of poses, or of rows
        return [r.get("pose") if isinstance(r, dict) else r for r in doc]
    return []


def read_poses(path: str | Path) -> list[np.ndarray]:
    """Camera-to-world poses (4, 4) of a results file, in order, frames without a pose left out:

    - ``lcd localize --out pose.npz`` (its ``pose``), or its JSON summary on stdout (``{"pose": 4x4 | null, ...}``);
    - ``lcd track --out track.json`` (``{"frames": [{"pose": 4x4 | null, "state", ...}], "summary"}``);
    - ``lcd track --live live.jsonl``: one JSON object a line (a line still being written is skipped).

    Raises ValueError when the file is none of these.
    """
    path = Path(path)
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            pose = _pose(z["pose"]) if "pose" in z.files else None
        return [] if pose is None else [pose]
    text = path.read_text()
    try:
        rows = _rows(json.loads(text))
    except json.JSONDecodeError:
        rows = []
        for line in text.splitlines():
            try:
                rows += _rows(json.loads(line))
            except json.JSONDecodeError:
                continue  # the torn last line of a file being written
        if not rows and text.strip():
            raise ValueError(f"{path} is not a results file of lcd localize or lcd track (JSON, JSON lines or .npz)") from None
    return [p for p in map(_pose, rows) if p is not None]


def _camera_of(center_axis: list[float]) -> np.ndarray:
    """A camera-to-world pose from a record's ``cameras`` entry [x, y, z, dx, dy, dz] (its roll is unknown: x is kept level)."""
    c, z = np.asarray(center_axis[:3], np.float64), np.asarray(center_axis[3:6], np.float64)
    z = z / (np.linalg.norm(z) or 1.0)
    a = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    pose[:3, 3] = c
    return pose


def _decode_jpeg(data: bytes) -> np.ndarray | None:
    try:
        import imageio.v3 as iio

        return np.asarray(iio.imread(io.BytesIO(data), extension=".jpg"))[..., :3]
    except Exception:  # noqa: BLE001 - a frustum without its picture is still a frustum
        return None


class MapView:
    """A viser server showing a map and results.

    Args:
        client: any SDK client (:func:`lcd.client.connect`), used from this thread only; the map shown is its site's
            (its ``site``, else the server's ``default``).
        host, port: where the web view listens (0: a free port; see :attr:`url`).
        max_points: the point budget of all submaps' clouds together.
        map_name: only the submaps of this map (their ``metadata.map``, as ``lcd map build --name`` sets it).
    """

    def __init__(self, client, host: str = "127.0.0.1", port: int = 8080, max_points: int = 200_000, map_name: str | None = None):
        viser = _viser()
        self.client, self.max_points, self.map_name = client, int(max_points), map_name
        with contextlib.redirect_stdout(sys.stderr):  # its banner: stdout is the command's JSON
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.gui.configure_theme(control_layout="collapsible", show_share_button=False, show_logo=False)
        self._so3 = viser.transforms.SO3
        self.scale, self.extent = 0.1, 1.0  # frustum size and scene diagonal (m), set from the map
        self.stats: dict[str, Any] = {"site": getattr(client, "site", None) or "default", "submaps": 0, "points": 0, "keyframes": 0, "results": {}}
        self._follow: dict[str, int] = {}
        self._info = self.server.gui.add_markdown("loading the map ...")

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    # -- the map ------------------------------------------------------------------------
    def load_map(self) -> dict:
        """Every submap's cloud (within the budget) and keyframes; sets the up direction and the initial camera."""
        records = [r for r in self.client.list_submaps() if self.map_name is None or (r.get("metadata") or {}).get("map") == self.map_name]
        sizes = [int((r.get("cloud") or {}).get("count") or r.get("num_descriptors") or 1) for r in records]
        clouds, cameras = [], []
        for record, n in zip(records, split_budget(sizes, self.max_points)):
            sid = record["id"]
            clouds.append(self._cloud(sid, n))
            views = self.client.submap_keyframes(sid) if record.get("views") else []
            cams = [(v["pose"], v["intrinsics"], _decode_jpeg(v["thumbnail"])) for v in views]
            if not cams:  # stored before thumbnails were kept, or a cloud: where its keyframes were, if it says
                cams = [(_camera_of(c), None, None) for c in record.get("cameras") or []]
            cameras.append(cams)
        xyz = np.concatenate([c[:, :3] for c in clouds]) if clouds else np.zeros((0, 3))
        all_poses = [pose for cams in cameras for pose, _, _ in cams]
        self._frame_scene(xyz, all_poses)
        size = float(np.clip(0.003 * self.extent, 0.004, 0.05))
        for record, cloud, cams in zip(records, clouds, cameras):
            self.server.scene.add_point_cloud(f"/map/{record['id']}/cloud", cloud[:, :3], cloud[:, 3:], point_size=size, point_shape="rounded")
            for k, (pose, intr, image) in enumerate(cams):
                self._frustum(f"/map/{record['id']}/keyframe-{k:03d}", pose, intr, image, KEYFRAME_COLOR)
        self.stats.update(submaps=len(records), points=int(len(xyz)), keyframes=len(all_poses))
        self._show_info()
        return dict(self.stats)

    def _cloud(self, sid: str, n: int) -> np.ndarray:
        from .errors import LCDError

        try:
            return self.client.submap_cloud(sid, max_points=n)
        except LCDError as err:
            if err.status != 400:
                raise
            return self.client.submap_cloud(sid)  # over the server's cap: its default

    def _frame_scene(self, xyz: np.ndarray, poses: list[np.ndarray]) -> None:
        """Up direction (the cameras' mean -y), frustum size and the initial camera from the map's points and cameras."""
        if len(xyz):
            lo, hi = np.percentile(xyz, 2, axis=0), np.percentile(xyz, 98, axis=0)
        elif poses:
            ts = np.stack([p[:3, 3] for p in poses])
            lo, hi = ts.min(0) - 1.0, ts.max(0) + 1.0
        else:
            lo, hi = -np.ones(3), np.ones(3)
        center, self.extent = (lo + hi) / 2.0, float(np.linalg.norm(hi - lo)) or 1.0
        self.scale = float(np.clip(0.04 * self.extent, 0.03, 0.3))
        up = -np.mean([p[:3, 1] for p in poses], axis=0) if poses else np.array([0.0, -1.0, 0.0])
        up = up / (np.linalg.norm(up) or 1.0)
        self.server.scene.set_up_direction(tuple(float(v) for v in up))
        if poses:  # behind and above the cameras, looking at the middle of the map
            forward = np.mean([p[:3, 2] for p in poses], axis=0)
            forward = forward / (np.linalg.norm(forward) or 1.0)
            eye = np.mean([p[:3, 3] for p in poses], axis=0) - 0.35 * self.extent * forward + 0.3 * self.extent * up
        else:
            eye = center + 0.8 * self.extent * up + 0.5 * self.extent * np.array([1.0, 0.0, 0.0])
        self.server.initial_camera.position = tuple(float(v) for v in eye)
        self.server.initial_camera.look_at = tuple(float(v) for v in center)
        self.server.initial_camera.up = tuple(float(v) for v in up)

    def _frustum(self, name: str, pose: np.ndarray, intrinsics: dict | None, image: np.ndarray | None, color, scale: float | None = None) -> None:
        if intrinsics is not None:
            w, h, fy = float(intrinsics["width"]), float(intrinsics["height"]), float(intrinsics["fy"])
        else:  # a 60-degree 4:3 camera where nothing says better
            w, h, fy = 4.0, 3.0, 1.5 / math.tan(math.radians(30))
        self.server.scene.add_camera_frustum(
            name, fov=2.0 * math.atan2(h / 2.0, fy), aspect=w / h, scale=scale or self.scale, color=color, image=image,
            wxyz=self._so3.from_matrix(pose[:3, :3]).wxyz, position=pose[:3, 3], thickness=0.004 * (scale or self.scale) / 0.1,
        )  # fmt: skip

    # -- results ------------------------------------------------------------------------
    def show_poses(self, name: str, poses: list[np.ndarray], color=RESULT_COLOR, start: int = 0) -> None:
        """Draw ``poses[start:]`` as frusta under ``/results/<name>``, the whole trajectory as a line, the last pose larger."""
        for k in range(max(0, start - 1), len(poses) - 1):  # the last one is drawn larger below (and drawn small once a newer one comes)
            self._frustum(f"/results/{name}/pose-{k:05d}", poses[k], None, None, color, scale=0.6 * self.scale)
        if len(poses) >= 2:
            ts = np.stack([p[:3, 3] for p in poses]).astype(np.float32)
            self.server.scene.add_line_segments(f"/results/{name}/trajectory", np.stack([ts[:-1], ts[1:]], axis=1), color,
                                                thickness=0.01 * self.scale / 0.1)  # fmt: skip
        if poses:
            self._frustum(f"/results/{name}/latest", poses[-1], None, None, LATEST_COLOR, scale=1.2 * self.scale)
        self.stats["results"][name] = len(poses)
        self._show_info()

    def show_results(self, path: str | Path, color=RESULT_COLOR) -> int:
        """The poses of one results file (:func:`read_poses`); returns how many."""
        poses = read_poses(path)
        self.show_poses(Path(path).stem, poses, color)
        return len(poses)

    def follow_once(self, path: str | Path) -> int:
        """Re-read a growing results file and draw its new poses; returns how many it holds now."""
        path = Path(path)
        try:
            poses = read_poses(path)
        except (FileNotFoundError, ValueError):
            return self._follow.get(str(path), 0)
        done = self._follow.get(str(path), 0)
        if len(poses) != done:
            self.show_poses(f"live-{path.stem}", poses, FOLLOW_COLOR, start=done if len(poses) > done else 0)
            self._follow[str(path)] = len(poses)
        return len(poses)

    def _show_info(self) -> None:
        s = self.stats
        lines = [f"**{s['submaps']} submaps** of site `{s['site']}`, {s['points']:,} points, {s['keyframes']} keyframes"]
        lines += [f"- `{name}`: {n} poses" for name, n in s["results"].items()]
        self._info.content = "\n".join(lines)

    def close(self) -> None:
        self.server.stop()


def run(client, host: str, port: int, max_points: int, results: list[Path], follow: Path | None, map_name: str | None = None,
        interval: float = 1.0, stop: threading.Event | None = None) -> dict:  # fmt: skip
    """``lcd map view``: serve the view until ``stop`` is set (or Ctrl-C); prints one JSON line once it is up."""
    view = MapView(client, host, port, max_points, map_name)
    try:
        stats = view.load_map()
        for path in results:
            view.show_results(path)
        if follow is not None:
            view.follow_once(follow)
        print(json.dumps({"url": view.url, **{k: v for k, v in view.stats.items()}}), flush=True)
        stop = stop or threading.Event()
        try:
            while not stop.wait(interval):
                if follow is not None:
                    view.follow_once(follow)
        except KeyboardInterrupt:
            pass
        return stats
    finally:
        view.close()
