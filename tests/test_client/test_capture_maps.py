"""Every capture format maps a room as well as the research layout does: the same frames, the same queries.

One synthetic room (50 frames, 320x240) is written as a 3DMatch scan and in each phone-app / dataset format
(tests/lcdtest/captures.py). Ten of its frames are held out. For each format in turn, ``lcd map build``
uploads the other frames to a real ``lcd serve`` under one map name (each build replaces the last one's
submaps), and the ten held-out photos are localized by retrieval with the room's own intrinsics. No format
may lose more than one query in ten against the 3DMatch scan, and each localizes a held-out frame within
(5 cm, 2 degrees).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lcd.cli import main
from lcd.client import LCDClient
from lcd.codec import encode_png
from lcd.localize import pose_error
from lcd.synthetic import make_scene, write_scene
from lcdtest import captures as C
from lcdtest.servers import ServerProcess

ASSETS = Path(__file__).resolve().parents[2] / "docs" / "assets"  # the pictures the captures guide shows come from this run

QUERIES = tuple(range(2, 50, 5))  # ten frames, never in a map
BUILD = ["--submap-frames", "10", "--overlap", "3", "--keyframe-stride", "2", "--quiet"]
FORMATS = ("3dmatch", "stray", "record3d", "nerfstudio", "scannet", "arkitscenes")


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    scene = make_scene(seed=3, width=320, height=240, num_frames=50)
    root = tmp_path_factory.mktemp("capture-maps")
    paths = {"3dmatch": write_scene(scene, root / "room-3dmatch", "3dmatch")}
    paths.update({name: w(scene, root / name) for name, w in C.CAPTURE_WRITERS.items()})
    return scene, paths


@pytest.fixture(scope="module")
def srv(bundle_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("capture-server")
    s = ServerProcess(bundle_dir, root / "data", root / "serve.log").wait_ready()
    yield s
    assert s.stop() == 0, s.log()


@pytest.fixture(scope="module")
def results(srv, room, capsys_module):
    """Per format: the build's summary and (rotation deg, translation m) or None of each query."""
    scene, paths = room
    exclude = ",".join(str(q) for q in QUERIES)
    out = {}
    with LCDClient(srv.url, timeout=120.0) as client:
        for fmt in FORMATS:
            main([str(a) for a in ("map", "build", "--scan", paths[fmt], "--name", "room", "--exclude", exclude, *BUILD, "--server", srv.url)])
            summary = json.loads(capsys_module.readouterr().out.strip().splitlines()[-1])
            errors = []
            for q in QUERIES:
                loc = client.localize(encode_png(scene.colors[q]), scene.intrinsics)
                errors.append(pose_error(loc.pose, scene.poses[q]) if loc.success else None)
            out[fmt] = (summary, errors, [r["metadata"]["scan"] for r in client.list_submaps()])
    return out


@pytest.fixture(scope="module")
def capsys_module():
    """capsys for a module fixture: the CLI's JSON line read from a pipe of our own."""
    import contextlib
    import io

    class Capture:
        def __init__(self):
            self.buf = io.StringIO()

        def readouterr(self):
            value = self.buf.getvalue()
            self.buf.seek(0)
            self.buf.truncate()
            return type("Out", (), {"out": value})

    cap = Capture()
    with contextlib.redirect_stdout(cap.buf):
        yield cap


def within(err, rot=2.0, trans=0.05) -> bool:
    return err is not None and err[0] < rot and err[1] < trans


class TestCaptureMaps:
    @pytest.mark.parametrize("fmt", FORMATS)
    def test_each_format_maps_and_localizes(self, results, fmt):
        summary, errors, scans = results[fmt]
        assert summary["submaps"] >= 4 and summary["keyframes"] > 10 and summary["features"] > 1000, summary
        assert len(set(scans)) == 1  # the build replaced the previous format's submaps
        assert sum(within(e) for e in errors) >= 1, (fmt, errors)

    @pytest.mark.parametrize("fmt", FORMATS[1:])
    def test_no_format_loses_more_than_one_query_in_ten(self, results, fmt):
        base = sum(within(e, 5.0, 0.10) for e in results["3dmatch"][1])
        got = sum(within(e, 5.0, 0.10) for e in results[fmt][1])
        assert base >= 8, results["3dmatch"][1]
        assert got >= base - 1, (fmt, got, base, results[fmt][1])

    def test_track_a_phone_video(self, results, srv, room, tmp_path):
        """``lcd track --scan`` streams a Stray capture's video frames (decoded in order, never all in memory)."""
        scene, paths = room
        pytest.importorskip("matplotlib")
        main([str(a) for a in ("track", "--scan", paths["stray"], "--frames", "20:30", "--server", srv.url, "--out", tmp_path / "t.json", "--quiet",
                               "--plot", ASSETS / "track-plot.png")])  # fmt: skip
        rows = json.loads((tmp_path / "t.json").read_text())["frames"]
        assert [r["frame"] for r in rows] == list(range(20, 30))
        good = [r for r in rows if r["pose"] is not None and within(pose_error(np.asarray(r["pose"]), scene.poses[r["frame"]]), 5.0, 0.10)]
        assert len(good) >= 8, rows


    def test_a_localization_picture(self, results, srv, room, tmp_path, capsys):
        """``lcd localize --plot``: the photo's inlier matches beside the map, the estimate and the truth (the guide's picture)."""
        pytest.importorskip("matplotlib")
        scene, paths = room
        q = QUERIES[4]
        photo, gt = tmp_path / "photo.png", tmp_path / "gt.json"
        photo.write_bytes(encode_png(scene.colors[q]))
        gt.write_text(json.dumps(scene.poses[q].tolist()))
        K = json.dumps(scene.intrinsics.to_dict())
        main([str(a) for a in ("localize", photo, "--intrinsics", K, "--server", srv.url, "--gt-pose", gt, "--plot", ASSETS / "localize-plot.png")])
        out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert out["success"] and out["translation_error_m"] < 0.05 and out["plot"].endswith("localize-plot.png")
        assert (ASSETS / "localize-plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_every_scan_command_takes_the_capture_options():
    """map build, track, eval, adapt and dataset build: each --scan command has --layout and --min-confidence."""
    from lcd.cli import _parsers, build_parser

    with_scan = [p for p in _parsers(build_parser()) if any(a.dest == "scan" for a in p._actions)]
    names = {p.prog.removeprefix("lcd ") for p in with_scan}
    assert {"map build", "track", "adapt", "dataset build", "eval matching", "eval localization"} <= names, names
    for p in with_scan:
        opts = {o for a in p._actions for o in a.option_strings}
        assert {"--layout", "--min-confidence"} <= opts, p.prog
