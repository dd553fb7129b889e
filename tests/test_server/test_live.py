"""The ``/live`` page in a real headless Chromium whose camera is a file: poses of frames the map never saw.

The server and its map are the tracking tests' (:mod:`.test_track`: a synthetic room built with ``build_map`` without
frames 15-29, API keys on). The test writes those held-out frames as a Y4M video (forwards then backwards, so the
camera Chromium loops moves smoothly) and starts Chromium with its fake capture device reading it; the page then
streams what it captures to ``/track``, with the intrinsics and the key from its URL, and every request that does not
go to the loopback address is aborted. The page cannot know which file frame it captured, so each pose it reports is
compared with the nearest true pose of the held-out frames; the poses must also cover many distinct frames. A
screenshot goes to ``docs/assets/live-page.png`` (the one the track guide shows). Skipped where no Chromium is installed.
"""

from __future__ import annotations

import asyncio
import re
import time
from pathlib import Path
from urllib.parse import urlencode, urlparse

import httpx
import numpy as np
import pytest

from lcd.localize import pose_error

from .test_docs import CHROMIUM, FLAGS
from .test_track import READER, TRACKED, room, srv  # noqa: F401  (fixtures: the map without TRACKED, the keyed server)

SHOT = Path(__file__).resolve().parents[2] / "docs" / "assets" / "live-page.png"
LOOPBACK = ("127.0.0.1", "localhost")
WITHIN = (0.10, 5.0)  # metres, degrees


def write_y4m(path: Path, frames: np.ndarray, fps: int = 5) -> Path:
    """(F, H, W, 3) uint8 RGB -> a YUV4MPEG2 file, 4:2:0 (chroma averaged over 2x2), BT.601 studio range as Chromium reads it."""
    f, h, w, _ = frames.shape
    x = frames.astype(np.float64) / 255.0
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    y = 16 + 65.481 * r + 128.553 * g + 24.966 * b
    u = 128 - 37.797 * r - 74.203 * g + 112.0 * b
    v = 128 + 112.0 * r - 93.786 * g - 18.214 * b
    half = lambda c: c.reshape(f, h // 2, 2, w // 2, 2).mean(axis=(2, 4))  # noqa: E731
    byte = lambda c: np.clip(np.rint(c), 0, 255).astype(np.uint8)  # noqa: E731
    y, u, v = byte(y), byte(half(u)), byte(half(v))
    with open(path, "wb") as out:
        out.write(f"YUV4MPEG2 W{w} H{h} F{fps}:1 Ip A1:1 C420jpeg\n".encode())
        for k in range(f):
            out.write(b"FRAME\n" + y[k].tobytes() + u[k].tobytes() + v[k].tobytes())
    return path


def nearest(pose, truth: dict[int, np.ndarray]) -> tuple[int, float, float]:
    """(frame, rotation error in degrees, distance in metres) of the true pose nearest ``pose``, both errors scaled by WITHIN."""
    errors = {i: pose_error(np.array(pose), T) for i, T in truth.items()}
    i = min(errors, key=lambda i: max(errors[i][1] / WITHIN[0], errors[i][0] / WITHIN[1]))
    return i, *errors[i]


@pytest.fixture(scope="module")
def camera(room, tmp_path_factory):
    scene = room[0]
    order = [*TRACKED, *reversed(TRACKED[1:-1])]  # 15..29, 28..16: the loop has no jump
    return write_y4m(tmp_path_factory.mktemp("live") / "camera.y4m", scene.colors[order])


class TestLivePage:
    def test_static_and_open_with_keys_on(self, srv):
        r = httpx.get(srv.url + "/live", timeout=30)
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        assert "connect-src 'self'" in r.headers["content-security-policy"] and "getUserMedia" in r.text
        assert re.findall(r"\w+://[\w.-]+", r.text) == [] and "@import" not in r.text  # no address of anywhere: no CDN, no font
        assert httpx.get(srv.url + "/submaps", timeout=30).status_code == 401  # its data is not open

    def test_the_setting_removes_it(self, tmp_path):
        from lcd.server.rest import create_app
        from lcd.server.service import Service
        from lcd.server.settings import Settings

        async def get(app) -> int:
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app), base_url="http://test") as c:
                return (await c.get("/live")).status_code

        for on, status in ((True, 200), (False, 404)):
            settings = Settings(data_dir=tmp_path, live_page=on)
            assert asyncio.run(get(create_app(Service(settings), settings))) == status

    @pytest.mark.skipif(CHROMIUM is None, reason="no Chromium here (Debian's chromium package; .ci/run installs it)")
    def test_a_fake_camera_is_tracked_offline(self, srv, room, camera):
        from playwright.sync_api import sync_playwright

        scene = room[0]
        truth = {i: scene.poses[i] for i in TRACKED}
        K = scene.intrinsics.to_dict()
        query = urlencode({"fx": K["fx"], "fy": K["fy"], "cx": K["cx"], "cy": K["cy"], "key": READER})
        blocked: list[str] = []
        sockets: list[str] = []

        def only_loopback(route):
            if urlparse(route.request.url).hostname in LOOPBACK:
                return route.continue_()
            blocked.append(route.request.url)
            return route.abort()

        has_cloud = httpx.get(f"{srv.url}/submaps", headers={"Authorization": f"Bearer {READER}"}, timeout=30).json()["submaps"]
        has_cloud = httpx.get(f"{srv.url}/submaps/{has_cloud[0]['id']}/cloud?max_points=10", headers={"Authorization": f"Bearer {READER}"},
                              timeout=30).status_code == 200  # fmt: skip
        args = [*FLAGS, "--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream", f"--use-file-for-fake-video-capture={camera}"]
        t0 = time.monotonic()
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=args)
            try:
                page = browser.new_page(viewport={"width": 900, "height": 700})
                page.route("**/*", only_loopback)
                page.on("websocket", lambda ws: sockets.append(ws.url))
                page.goto(f"{srv.url}/live?{query}")
                page.wait_for_function("() => window.lcdLive && window.lcdLive.poses.length >= 40", timeout=120_000)
                live = page.evaluate("window.lcdLive")
                page.wait_for_timeout(300)  # the last pose drawn
                SHOT.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(SHOT))

                # no key in the URL: the page asks for one, and tracks once it is typed in
                other = browser.new_page(viewport={"width": 600, "height": 500})
                other.route("**/*", only_loopback)
                other.goto(f"{srv.url}/live?" + urlencode({k: K[k] for k in ("fx", "fy", "cx", "cy")}))
                other.wait_for_function("() => window.lcdLive && window.lcdLive.state === 'key needed'", timeout=30_000)
                other.fill("#key", READER)
                other.click("#keyform button")
                other.wait_for_function("() => window.lcdLive.poses.length >= 3", timeout=60_000)
                typed = other.evaluate("window.lcdLive.states")
            finally:
                browser.close()
        took = time.monotonic() - t0

        assert blocked == [] and sockets and all(urlparse(u).hostname in LOOPBACK for u in sockets)
        assert live["size"] == [320, 240] and live["intrinsics"]["fx"] == pytest.approx(K["fx"])  # the video at the file's size
        assert live["submaps"] == 4 and live["axes"]["up"] == "z"  # the synthetic room's world z is up
        assert not has_cloud or live["cloudPoints"] > 1000
        assert live["fps"] > 1 and live["serverMs"] > 0 and live["error"] is None
        assert live["states"][0] == "relocalized" and live["states"].count("tracking") >= 0.8 * len(live["states"])
        poses = live["poses"]
        near = [nearest(T, truth) for T in poses]
        good = [i for i, rot, trans in near if trans < WITHIN[0] and rot < WITHIN[1]]
        print(f"\nlive page: {len(good)} of {len(poses)} poses within {WITHIN[0]} m, {WITHIN[1]} deg; "
              f"worst {max(t for *_, t in near):.3f} m, {max(r for _, r, _ in near):.2f} deg; {len(set(good))} distinct frames; "
              f"{live['fps']:.1f} frames/s, {live['sent']} sent, {live['dropped']} dropped, {took:.0f} s")  # fmt: skip
        assert len(good) >= 0.9 * len(poses), [(i, round(rot, 2), round(trans, 3)) for i, rot, trans in near]
        assert len(set(good)) >= 8  # the page saw the camera move, not one frame again and again
        assert typed[0] == "relocalized"
        assert SHOT.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and SHOT.stat().st_size > 10_000
