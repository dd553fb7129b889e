"""``/docs`` and ``/redoc`` with no network, in a real browser; an OpenAPI schema whose references resolve and that states the bounds.

The browser is Debian's Chromium (``.ci/run`` installs it), driven by Playwright with every
request that does not go to the loopback address aborted: the page must render the operation
list from the service's own assets, and "Try it out" on ``GET /healthz`` must come back 200.
A screenshot of the page is written to the test's folder (``docs/assets/swagger-offline.png`` in
the repository was taken the same way). Skipped, saying why, where no Chromium is installed.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from urllib.parse import urlparse

import httpx
import pytest

from lcd.server.rest.schema import BOUNDS, dangling

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def spec(server):
    return httpx.get(server.url + "/openapi.json", timeout=30).json()


class TestSchema:
    def test_every_reference_resolves(self, spec):
        from openapi_spec_validator import validate

        assert dangling(spec) == []
        validate(spec)  # the OpenAPI 3.1 meta-schema, every $ref followed

    def test_schemathesis_generates_every_body(self, spec):
        """The fuzzer reads every operation and builds a body for each that takes one. (A body schema behind a dangling
        $ref does not fail in schemathesis: it quietly generates requests without a body, so this asserts the bodies.)"""
        schemathesis = pytest.importorskip("schemathesis")
        from hypothesis import HealthCheck, given, settings
        from schemathesis.core.result import Err

        results = list(schemathesis.openapi.from_dict(spec).get_all_operations())
        assert [str(r.err()) for r in results if isinstance(r, Err)] == []
        missing = []
        for op in (r.ok() for r in results):
            if op.method.lower() != "post" or "application/json" not in (op.definition.raw.get("requestBody") or {}).get("content", {}):
                continue
            seen = []

            @settings(max_examples=3, database=None, derandomize=True, suppress_health_check=list(HealthCheck), deadline=None)
            @given(op.as_strategy())
            def draw(case):
                seen.append(case.media_type)  # None: no body was generated

            draw()
            if all(media is None for media in seen):
                missing.append(f"{op.method.upper()} {op.path}")
        assert missing == []

    def test_the_oip_bodies_have_their_definitions(self, spec):
        body = spec["paths"]["/v2/models/{name}/infer"]["post"]["requestBody"]["content"]["application/json"]["schema"]
        assert body["properties"]["inputs"]["items"]["$ref"] == "#/components/schemas/InferInput"
        assert "InferInput" in spec["components"]["schemas"] and "RequestedOutput" in spec["components"]["schemas"]

    def test_bounds_come_from_the_settings(self, spec, server):
        def prop(path, name):
            p = spec["paths"][path]["post"]["requestBody"]["content"]["application/json"]["schema"]["properties"][name]
            return next(b for b in p.get("anyOf", [p]) if b.get("type") != "null")

        assert prop("/submaps/search", "k") == {"type": "integer", "minimum": 1, "maximum": 1000}  # max_search_k
        assert prop("/localize", "max_keypoints")["maximum"] == 4096 and prop("/localize", "candidates")["maximum"] == 20
        assert prop("/localize", "ratio") == {"type": "number", "exclusiveMinimum": 0, "maximum": 1}
        assert prop("/depth/complete", "grid")["maximum"] == 100 and prop("/describe/image", "patch_size")["maximum"] == 4096
        assert prop("/describe/points", "radius")["maximum"] == pytest.approx(4 * 0.15)
        assert prop("/submaps", "id")["maxLength"] == 128 and prop("/submaps", "keyframes")["maxItems"] == 64
        param = spec["paths"]["/submaps/{submap_id}"]["get"]["parameters"][0]["schema"]
        assert param["maxLength"] == 128 and param["pattern"].startswith("^[A-Za-z0-9]")
        assert set(BOUNDS) <= set(spec["paths"])  # no bound names a route that does not exist

    def test_the_server_enforces_what_the_schema_says(self, server):
        img = {"dtype": "uint8", "shape": [64, 64, 3], "b64": "A" * (64 * 64 * 3 * 4 // 3)}
        r = httpx.post(server.url + "/submaps/search", json={"image": img, "k": 1001}, timeout=30)
        assert r.status_code == 400 and "k" in r.json()["error"]["message"]


class TestDocsPages:
    def test_pages_load_no_asset_from_a_cdn(self, server):
        for page in ("/docs", "/redoc"):
            html = httpx.get(server.url + page, timeout=30).text
            assert "cdn." not in html and "fonts.googleapis" not in html and "/static/docs/" in html
        for asset in ("swagger-ui-bundle.js", "swagger-ui.css", "redoc.standalone.js", "favicon.png"):
            r = httpx.get(f"{server.url}/static/docs/{asset}", timeout=30)
            assert r.status_code == 200 and len(r.content) > 1000, asset

    @pytest.mark.skipif(CHROMIUM is None, reason="no Chromium here (Debian's chromium package; .ci/run installs it)")
    def test_swagger_ui_renders_and_tries_healthz_offline(self, server, tmp_path):
        from playwright.sync_api import sync_playwright

        blocked: list[str] = []

        def only_loopback(route):
            host = urlparse(route.request.url).hostname
            if host in ("127.0.0.1", "localhost"):
                return route.continue_()
            blocked.append(route.request.url)
            return route.abort()

        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 1600})
                page.route("**/*", only_loopback)
                page.goto(server.url + "/docs", wait_until="networkidle")
                page.wait_for_selector(".opblock-summary-path", timeout=30000)
                paths = page.locator(".opblock-summary-path").all_inner_texts()
                assert "/localize" in paths and "/healthz" in paths and "/submaps" in paths and len(paths) > 20
                op = page.locator("#operations-health-healthz_healthz_get")
                op.locator(".opblock-summary").click()
                op.locator("button.try-out__btn").click()
                op.locator("button.execute").click()
                status = op.locator(".live-responses-table tbody .response-col_status").first
                status.wait_for(timeout=30000)
                assert status.inner_text().strip().startswith("200")
                page.screenshot(path=str(tmp_path / "swagger-offline.png"), full_page=False)
                page.goto(server.url + "/redoc", wait_until="networkidle")
                page.wait_for_selector("text=LCD descriptor service", timeout=30000)
                assert page.locator("text=/localize").count() > 0
            finally:
                browser.close()
        assert (tmp_path / "swagger-offline.png").stat().st_size > 10000
        assert all(urlparse(u).hostname not in ("127.0.0.1", "localhost") for u in blocked)


class TestDocsWithKeys:
    def test_open_with_keys_and_declares_bearer(self, bundle_dir, tmp_path):
        from lcdtest.servers import ServerProcess

        srv = ServerProcess(bundle_dir, tmp_path / "data", tmp_path / "serve.log", {"LCD_API_KEYS": "sekret"}).wait_ready()
        try:
            assert httpx.get(srv.url + "/docs", timeout=30).status_code == 200
            assert httpx.get(srv.url + "/static/docs/swagger-ui.css", timeout=30).status_code == 200
            spec = httpx.get(srv.url + "/openapi.json", timeout=30).json()
            assert spec["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer" and spec["security"] == [{"bearer": []}]
            assert httpx.get(srv.url + "/submaps", timeout=30).status_code == 401  # the API itself is not open
        finally:
            assert srv.stop() == 0

    def test_docs_off(self, bundle_dir, tmp_path):
        from lcdtest.servers import ServerProcess

        srv = ServerProcess(bundle_dir, tmp_path / "data", tmp_path / "serve.log", {"LCD_DOCS": "false"}).wait_ready()
        try:
            for path in ("/docs", "/redoc", "/openapi.json", "/static/docs/swagger-ui.css"):
                assert httpx.get(srv.url + path, timeout=30).status_code == 404, path
        finally:
            assert srv.stop() == 0


def test_screenshot_in_the_repository_is_a_png():
    shot = Path(__file__).resolve().parents[2] / "docs" / "assets" / "swagger-offline.png"
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
