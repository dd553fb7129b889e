"""The documentation site: built with ``mkdocs build --strict``, and every block the guides mark runnable run for real.

A block is runnable when the line before its fence is ``<!-- runnable -->``; bash blocks run
with ``bash -euo pipefail``, python blocks with this interpreter, each page's blocks in order in
one working folder. They run against a real ``lcd serve`` (the tests' bundle) and a synthetic
RGB-D scan in the 3DMatch layout: ``$LCD_SERVER`` is its REST URL, ``$LCD_GRPC`` its gRPC
address, ``$SCAN`` the scan, ``$MODEL`` the server's bundle. A guide whose command no longer works fails here.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from lcdtest.servers import ServerProcess

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
BLOCK = re.compile(r"<!-- runnable -->[ \t]*\n```(bash|python)[^\n]*\n(.*?)\n```", re.S)
PAGES = sorted(p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md") if BLOCK.search(p.read_text()))


def blocks(page: str) -> list[tuple[str, str]]:
    return BLOCK.findall((DOCS / page).read_text())


@pytest.fixture(scope="module")
def docs_env(bundle_dir, tmp_path_factory):
    from lcd.synthetic import make_scene, write_scene

    root = tmp_path_factory.mktemp("docs-run")
    scan = write_scene(make_scene(seed=3, width=320, height=240, num_frames=24), root / "scan", "3dmatch")
    srv = ServerProcess(bundle_dir, root / "data", root / "serve.log").wait_ready()
    env = {k: v for k, v in os.environ.items() if not k.startswith("LCD_")}
    env.update(LCD_SERVER=srv.url, LCD_GRPC=f"127.0.0.1:{srv.grpc_port}", SCAN=str(scan), MODEL=str(bundle_dir))
    yield env
    assert srv.stop() == 0, srv.log()


def test_there_are_runnable_guides():
    guides = ("localize", "track", "registration", "place-recognition", "depth", "datasets", "training", "adapt", "deploy", "operate", "security")
    assert {"getting-started.md", *(f"guides/{g}.md" for g in guides)} <= set(PAGES)


@pytest.mark.parametrize("page", PAGES)
def test_runnable_blocks(page, docs_env, tmp_path):
    for n, (lang, code) in enumerate(blocks(page), 1):
        cmd = ["bash", "-euo", "pipefail", "-c", code] if lang == "bash" else [sys.executable, "-c", code]
        r = subprocess.run(cmd, cwd=tmp_path, env=docs_env, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, f"{page}, runnable block {n} ({lang}) failed with {r.returncode}:\n{code}\n--- stdout\n{r.stdout[-3000:]}\n--- stderr\n{r.stderr[-3000:]}"


def test_the_site_builds_strictly_with_generated_reference(tmp_path):
    site = tmp_path / "site"
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(site)], cwd=ROOT, capture_output=True, text=True, timeout=900,
                       env={**{k: v for k, v in os.environ.items() if not k.startswith("LCD_")}, "NO_MKDOCS_2_WARNING": "1"})  # fmt: skip
    assert r.returncode == 0, r.stderr[-4000:]
    assert "WARNING" not in r.stderr, r.stderr[-4000:]
    from lcd.server.settings import Settings

    settings = (site / "reference" / "settings.html").read_text()
    assert all(f"LCD_{name.upper()}" in settings for name in Settings.model_fields)  # every setting, from the one object
    cli = (site / "reference" / "cli.html").read_text()
    assert "lcd map build" in cli and "--keyframe-stride" in cli and "lcd eval localization" in cli
    grpc = (site / "reference" / "grpc.html").read_text()
    assert "LocalizeCandidate" in grpc and "AddSubmapRequest" in grpc and "retrieval score" in grpc
    schema = json.loads((site / "reference" / "openapi.json").read_text())
    assert "/localize" in schema["paths"] and "InferInput" in schema["components"]["schemas"]
    assert (site / "assets" / "redoc.standalone.js").stat().st_size > 100_000  # ReDoc offline
    sdk = (site / "reference" / "sdk.html").read_text()
    assert "build_map" in sdk and "localize" in sdk and "TrackResult" in sdk
    assert "lcd track" in cli and "lcd eval tracking" in cli and "TrackReply" in grpc
    assert "cdn.jsdelivr" not in (site / "reference" / "rest.html").read_text()
    assert (site / "model" / "card.html").is_file() and (site / "index.html").is_file()
