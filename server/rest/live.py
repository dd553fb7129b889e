"""``/live``: a page that tracks the camera of the phone (or laptop) it is opened on, against the service's map.

The page is one static file, ``static/live.html`` (HTML, CSS and JavaScript inline: no CDN, no font, nothing
loaded from anywhere but this server, which its Content-Security-Policy enforces). In the browser it

1. opens the back camera (``getUserMedia({video: {facingMode: "environment"}})``: a secure context, so
   ``https://`` or ``http://localhost``);
2. reads the intrinsics from its URL (``fx, fy, cx, cy`` at ``w x h``, default the video's size; else ``hfov``
   degrees, default 60) and scales them to the frames it sends (the video's, longest side at most ``max``, 640);
3. streams the frames as JPEG to the ``/track`` WebSocket (:mod:`.track`), the API key (``key`` parameter or the
   page's field) in the config message, at most ``window`` (2) frames in flight: the next is sent when a reply
   comes, so it runs at the rate the server sustains;
4. draws a top view of the map: ``GET /submaps`` (``bounds``, ``cameras``), the points of
   ``GET /submaps/{id}/cloud?max_points=N`` where that route exists, the trajectory and the camera, with the
   state, frames/s and server milliseconds; ``window.lcdLive`` holds what it received, for tests.

The page holds no data, so it loads without a key (the WebSocket and ``/submaps`` still need one when keys are
on); ``LCD_LIVE_PAGE=false`` removes it.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import HTMLResponse

PATH = "/live"
PAGE = Path(__file__).parent / "static" / "live.html"
# the page may talk to its own origin only (the WebSocket included); the camera stream is a mediastream/blob URL
HEADERS = {
    "Content-Security-Policy": "default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; img-src 'self' data: blob:; "
    "media-src 'self' blob: mediastream:; connect-src 'self' ws: wss:; base-uri 'none'; form-action 'none'",
    "Permissions-Policy": "camera=(self)",
    "Cache-Control": "no-cache",
}

router = APIRouter()


@lru_cache(maxsize=1)
def page() -> str:
    """The page's HTML (read once)."""
    return PAGE.read_text(encoding="utf-8")


@router.get(PATH, include_in_schema=False, response_class=HTMLResponse)
async def live() -> HTMLResponse:
    """The live tracking page (static; open with API keys on)."""
    return HTMLResponse(page(), headers=HEADERS)
