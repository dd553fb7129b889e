"""``lcd map view`` against a real ``lcd serve``, opened in a real headless Chromium with no network.

A synthetic room (16 frames, 320x240) is mapped with ``lcd map build``'s SDK call, tracked with ``lcd track --live``,
and the viewer (``python -m lcd.cli map view``, a subprocess on a free port) draws the map, its keyframes with their
thumbnails and the track. The page runs in Debian's Chromium (Playwright, WebGL on SwiftShader) with every request that
does not go to the loopback address aborted: it must render the cloud (many non-background pixels, many colours), and
poses appended to the ``--follow`` file must appear. The screenshot is the one the docs show (``docs/assets/map-view.png``).
Skipped, saying why, where Chromium, Playwright or viser is missing.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest

from lcd.cli import main
from lcd.client import LCDClient
from lcdtest.servers import ServerProcess, free_port

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = ["--no-sandbox", "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]  # fmt: skip
SHOT = ROOT / "docs" / "assets" / "map-view.png"


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    from lcd.synthetic import make_scene, write_scene

    scene = make_scene(seed=3, width=320, height=240, num_frames=16)
    return scene, write_scene(scene, tmp_path_factory.mktemp("view-scan") / "room", "3dmatch")


@pytest.fixture(scope="module")
def srv(bundle_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("view-server")
    s = ServerProcess(bundle_dir, root / "data", root / "serve.log", {"LCD_SUBMAP_VOXEL_SIZE": "0.3"}).wait_ready()
    yield s
    assert s.stop() == 0, s.log()


@pytest.fixture(scope="module")
def mapped(srv, room):
    with LCDClient(srv.url, timeout=120) as c:
        return c.build_map(room[1], "room", submap_frames=8, overlap=2, keyframe_stride=2, progress=False)


@pytest.fixture(scope="module")
def tracked(srv, mapped, room, tmp_path_factory):
    """``lcd track --live`` and ``--out`` of frames 0-7 of the room."""
    out = tmp_path_factory.mktemp("view-track")
    main(["track", "--scan", str(room[1]), "--frames", "0:8", "--live", str(out / "live.jsonl"), "--out", str(out / "track.json"), "--quiet",
          "--server", srv.url])  # fmt: skip
    return out / "live.jsonl", out / "track.json"


class TestReadPoses:
    def test_every_results_format(self, tmp_path):
        from lcd.client.view import read_poses

        T = [np.eye(4) for _ in range(3)]
        for i, t in enumerate(T):
            t[:3, 3] = [i, 0.5, 2.0]
        np.savez(tmp_path / "pose.npz", pose=T[0], uv=np.zeros((0, 2)))
        (tmp_path / "where.json").write_text(json.dumps({"success": True, "pose": T[1].tolist(), "submap_id": "room-000"}))
        (tmp_path / "failed.json").write_text(json.dumps({"success": False, "pose": None}))
        frames = [{"frame": i, "state": "tracking", "pose": t.tolist()} for i, t in enumerate(T)] + [{"frame": 3, "state": "lost", "pose": None}]
        (tmp_path / "track.json").write_text(json.dumps({"frames": frames, "summary": {}}))
        lines = "".join(json.dumps({"index": i, **f}) + "\n" for i, f in enumerate(frames))
        (tmp_path / "live.jsonl").write_text(lines + '{"index": 4, "pose": [[1, 0')  # a line still being written
        assert len(read_poses(tmp_path / "pose.npz")) == 1 and np.allclose(read_poses(tmp_path / "pose.npz")[0], T[0])
        assert np.allclose(read_poses(tmp_path / "where.json")[0], T[1]) and read_poses(tmp_path / "failed.json") == []
        for name in ("track.json", "live.jsonl"):
            got = read_poses(tmp_path / name)
            assert len(got) == 3 and all(np.allclose(a, b) for a, b in zip(got, T)), name

    def test_exception(self, tmp_path):
        from lcd.client.view import read_poses

        (tmp_path / "junk.json").write_text("not json\nat all\n")
        with pytest.raises(ValueError, match="not a results file"):
            read_poses(tmp_path / "junk.json")

    def test_split_budget(self):
        from lcd.client.view import split_budget

        assert split_budget([100, 300], 1000) == [100, 300]  # everything fits
        assert split_budget([1000, 3000], 400) == [100, 300]
        assert split_budget([0, 10**6], 10) == [1, 9]  # each at least one point

    def test_without_viser_says_what_to_install(self, monkeypatch):
        from lcd.client import view

        monkeypatch.setitem(sys.modules, "viser", None)
        with pytest.raises(SystemExit, match=r"pip install 'lcd-service\[viewer\]'"):
            view._viser()


class TestLive:
    def test_track_live_writes_a_line_per_result(self, tracked):
        from lcd.client.view import read_poses

        live, out = tracked
        rows = [json.loads(line) for line in live.read_text().splitlines()]
        frames = json.loads(out.read_text())["frames"]
        assert [r["index"] for r in rows] == list(range(8)) and [r["frame"] for r in rows] == [f["frame"] for f in frames]
        assert [r["state"] for r in rows] == [f["state"] for f in frames] and rows[0]["state"] == "relocalized"
        assert len(read_poses(live)) == len(read_poses(out)) >= 6


def _pixels(png: bytes) -> tuple[float, int]:
    """Share of the view's pixels that are coloured (not the white background, not the grey UI), and how many colours."""
    import imageio.v3 as iio

    img = iio.imread(png)[..., :3].astype(np.int16)
    view = img[:, : int(img.shape[1] * 0.72)]  # left of the control panel
    colourful = (view.max(-1) - view.min(-1)) > 40
    distinct = len(np.unique((view[colourful] // 8).astype(np.int32) @ np.array([1024, 32, 1]))) if colourful.any() else 0
    return float(colourful.mean()), distinct


@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium here (Debian's chromium package; .ci/run installs it)")
class TestPage:
    def test_renders_offline_and_follows(self, srv, mapped, tracked, tmp_path):
        pytest.importorskip("viser", reason="lcd map view needs the viewer extra (viser)")
        sync_api = pytest.importorskip("playwright.sync_api", reason="the page test drives Chromium with Playwright")
        live, out = tracked
        follow = tmp_path / "growing.jsonl"
        poses = [json.loads(line) for line in live.read_text().splitlines()]
        follow.write_text("".join(json.dumps(r) + "\n" for r in poses[:2]))
        (tmp_path / "where.json").write_text(json.dumps({"success": True, "pose": next(r["pose"] for r in poses if r["pose"])}))
        port = free_port()
        cmd = [sys.executable, "-m", "lcd.cli", "map", "view", "--server", srv.url, "--port", str(port), "--max-points", "120000",
               "--results", str(out), str(tmp_path / "where.json"), "--follow", str(follow), "--interval", "0.3"]  # fmt: skip
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        blocked: list[str] = []

        def only_loopback(route):
            if urlparse(route.request.url).hostname in ("127.0.0.1", "localhost"):
                return route.continue_()
            blocked.append(route.request.url)
            return route.abort()

        try:
            ready = json.loads(proc.stdout.readline() or "null")
            assert ready is not None, proc.stderr.read()
            assert ready["url"] == f"http://127.0.0.1:{port}" and ready["submaps"] == len(mapped) and ready["keyframes"] == sum(r["keyframes"] for r in mapped)
            assert ready["results"] == {"track": len([r for r in poses if r["pose"]]), "where": 1, "live-growing": 2}
            assert 0 < ready["points"] <= 120_000
            with sync_api.sync_playwright() as p:
                browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
                try:
                    page = browser.new_page(viewport={"width": 1280, "height": 800})
                    failed: list[str] = []
                    page.on("requestfailed", lambda r: failed.append(r.url))
                    page.route("**/*", only_loopback)
                    page.goto(ready["url"], wait_until="load")
                    page.wait_for_selector("canvas", timeout=30000)
                    page.get_by_text(f"{ready['submaps']} submaps").wait_for(timeout=30000)  # the scene's messages arrived
                    share, colours = 0.0, 0
                    for _ in range(60):  # WebGL on SwiftShader: the first frames take a while
                        share, colours = _pixels(page.screenshot())
                        if share > 0.08 and colours > 300:
                            break
                        time.sleep(1.0)
                    assert share > 0.08 and colours > 300, (share, colours)
                    with follow.open("a") as f:  # a running track: more results arrive
                        f.write("".join(json.dumps(r) + "\n" for r in poses[2:]))
                    n = len([r for r in poses if r["pose"]])
                    sync_api.expect(page.locator("li", has_text="live-growing")).to_contain_text(f"{n} poses", timeout=30000)
                    close = page.locator(".mantine-Notification-root button")  # "software WebGL" notice: not in the docs' picture
                    for k in range(close.count()):
                        close.nth(k).click()
                    time.sleep(1.0)
                    png = page.screenshot()
                finally:
                    browser.close()
        finally:
            proc.send_signal(signal.SIGINT)  # Ctrl-C: the view stops its server and exits
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        assert blocked == [] and failed == []  # every asset the page needed came from the viewer itself
        assert _pixels(png)[0] > 0.08
        SHOT.parent.mkdir(parents=True, exist_ok=True)
        SHOT.write_bytes(png)
