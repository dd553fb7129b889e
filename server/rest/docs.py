"""``/docs`` (Swagger UI) and ``/redoc`` (ReDoc) that work with no network: the service serves their assets itself.

FastAPI's own pages load their JavaScript and CSS from a public CDN, so on a robot, an
air-gapped site or a laptop in the field they render blank. Here the assets come from the
``fastapi-offline`` package (the ``server`` extra installs it: ``swagger-ui-bundle.js``,
``swagger-ui.css``, ``redoc.standalone.js``, ``favicon.png``), mounted at :data:`STATIC`, and the
pages are FastAPI's own HTML pointing at them (ReDoc without Google Fonts).

The pages, the assets and ``/openapi.json`` describe the API and hold no data, so they stay
open when API keys are on (like the health checks); the schema then declares the bearer scheme,
so Swagger UI's "Authorize" button takes a key for "Try it out". ``LCD_DOCS=false`` removes all
of them.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

STATIC = "/static/docs"
PATHS = ("/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json")  # open with API keys on, with everything under STATIC


def assets() -> Path:
    """The folder of the Swagger UI and ReDoc assets (the fastapi-offline package's)."""
    import fastapi_offline

    return Path(fastapi_offline.__file__).parent / "static"


def add_docs(app: FastAPI, title: str) -> None:
    """Mount the assets and add ``/docs``, ``/docs/oauth2-redirect`` and ``/redoc`` to ``app`` (created with docs_url=None, redoc_url=None)."""
    app.mount(STATIC, StaticFiles(directory=assets()), name="docs-assets")
    openapi_url = app.openapi_url or "/openapi.json"

    @app.get("/docs", include_in_schema=False, response_class=HTMLResponse)
    async def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=openapi_url, title=f"{title} - Swagger UI", oauth2_redirect_url="/docs/oauth2-redirect",
            swagger_js_url=f"{STATIC}/swagger-ui-bundle.js", swagger_css_url=f"{STATIC}/swagger-ui.css", swagger_favicon_url=f"{STATIC}/favicon.png",
        )  # fmt: skip

    @app.get("/docs/oauth2-redirect", include_in_schema=False, response_class=HTMLResponse)
    async def swagger_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False, response_class=HTMLResponse)
    async def redoc() -> HTMLResponse:
        return get_redoc_html(openapi_url=openapi_url, title=f"{title} - ReDoc", redoc_js_url=f"{STATIC}/redoc.standalone.js",
                              redoc_favicon_url=f"{STATIC}/favicon.png", with_google_fonts=False)  # fmt: skip
