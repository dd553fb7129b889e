"""Tests for ``lcd adapt`` (lcd.training.adapt): a few fine-tuning steps on a synthetic scan, end to end.

The command runs once (a subprocess, as a user runs it) on the session's synthetic 20-frame scan from a
D=16 base bundle with a vocabulary; the tests read what it wrote, serve it, and check the bad-scan errors
(each raised before any training).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lcd.bundle import load_bundle, sha256_file
from lcd.training.adapt import AdaptConf, AdaptError, _figures, adapt, compare, decide, split_frames
from lcd.scans import open_scan
from lcdtest.servers import REPO, ServerProcess

from .test_from_onnx import _randomised

STEPS = 4


@pytest.fixture(scope="module")
def base(tmp_path_factory, synthetic_h5) -> Path:
    """A D=16 bundle (BatchNorms away from their defaults, so it loads back as the trainer's init) with a 4-word vocabulary."""
    from lcd.training.export import export_models
    from lcd.vocabulary import fit_vocabulary, write_vocabulary

    root = tmp_path_factory.mktemp("base") / "base-model"
    export_models(*_randomised(3), root, name="base-model", trained=False)
    centers, info = fit_vocabulary(root, [synthetic_h5], words=4, domains="points", rows=32, seed=0)
    write_vocabulary(root, centers, info)
    return root


@pytest.fixture(scope="module")
def adapted(base, synthetic_scan, tmp_path_factory):
    """``lcd adapt`` run as a user runs it: ``(out folder, completed process)``."""
    out = tmp_path_factory.mktemp("adapted") / "my-room"
    cmd = [sys.executable, "-m", "lcd.cli", "adapt", "--scan", str(synthetic_scan), "--model", str(base), "--out", str(out),
           "--max-steps", str(STEPS), "--pairs", "64", "--val-pairs", "32", "--queries", "0", "--workers", "1", "--set", "batch_size=8"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=600)
    assert done.returncode == 0, done.stderr[-4000:]
    return out, done


class TestAdapt:
    def test_writes_a_complete_bundle(self, adapted, base):
        out, _ = adapted
        bundle = load_bundle(out)  # every graph's sha256 checked
        assert bundle.name == "my-room" and bundle.descriptor_dim == 16
        assert {p.name for p in out.iterdir()} == {"model.json", "README.md", "adaptation.json", "vocabulary.npy", *(f"{g}.onnx" for g in bundle.graphs)}
        assert bundle.vocabulary.shape == (4, 16)
        assert bundle.point_axes == load_bundle(base).point_axes

    def test_record_names_the_base_the_scan_the_frames_and_the_steps(self, adapted, base, synthetic_scan):
        out, _ = adapted
        record = json.loads((out / "model.json").read_text())["adaptation"]
        assert record == json.loads((out / "adaptation.json").read_text())
        assert record["base"]["name"] == "base-model" and record["base"]["sha256"] == sha256_file(base / "model.json")
        assert record["scan"]["path"] == str(synthetic_scan.resolve()) and record["scan"]["frames"] == 20
        # 20 usable frames: 4 held out in 4 runs spread over the scan, 1 unused on each side of each, 8 train
        assert record["split"] == {"train": "0,4:6,9:11,14:16,19", "held_out": "2,7,12,17", "train_frames": 8, "held_out_frames": 4, "unused": 8,
                                   "blocks": 4}  # fmt: skip
        assert record["steps"] == STEPS and record["recipe"]["lr"] == 1e-4 and record["recipe"]["batch_size"] == 8
        assert record["judged"] == "cross-view" and record["pairs"]["held_out"] == {"cross-view": 32, "same-frame": 32}
        for when in ("before", "after"):
            for pairing in ("cross-view", "same-frame"):
                f = record[when][pairing]
                assert 0.0 <= f["top1"] <= 1.0 and 0.0 <= f["fpr95"] <= 1.0 and f["pool"] == 32
            assert "localization" not in record[when]  # --queries 0

    def test_keeps_the_better_and_its_graphs(self, adapted, base):
        out, _ = adapted
        record = json.loads((out / "model.json").read_text())["adaptation"]
        assert set(record["comparison"]) == {"cross-view", "same-frame"}
        for c in record["comparison"].values():
            assert c["interval"][0] <= c["change"] <= c["interval"][1] and c["frames"] >= 2 and c["queries"] == 10 * 32
        keep, why = decide(record["comparison"])
        assert record["kept"] == ("adapted" if keep else "base") and record["decision"] == why
        same = {g: sha256_file(out / f"{g}.onnx") == record["base"]["graphs_sha256"][g] for g in record["base"]["graphs_sha256"]}
        if record["kept"] == "base":
            assert all(same.values()), same
            assert np.array_equal(np.load(out / "vocabulary.npy"), np.load(base / "vocabulary.npy"))
        else:
            assert not same["patch_encoder"] and not same["point_encoder"]

    def test_card_and_progress(self, adapted, base):
        out, done = adapted
        card = (out / "README.md").read_text()
        record = json.loads((out / "adaptation.json").read_text())
        for text in ("base-model", record["base"]["sha256"], "training 0,4:6,9:11,14:16,19", "held out 2,7,12,17", f"{STEPS} steps", "colour histogram",
                     "95% interval", record["decision"]):  # fmt: skip
            assert text in card, text
        err = done.stderr
        assert "before: cross-view top-1" in err and f"after {STEPS} steps" in err
        assert "loss=" in err and "val=" in err  # the bar: step, loss and the last validation
        assert "wrote" in done.stdout and "kept the" in done.stdout

    def test_the_service_serves_it(self, adapted, tmp_path):
        from lcd.client import LCDClient

        out, _ = adapted
        srv = ServerProcess(out, tmp_path / "data", tmp_path / "serve.log").wait_ready()
        try:
            with LCDClient(srv.url, timeout=60.0) as c:
                assert c.model_card()["name"] == "my-room"
                z = c.describe_image(np.random.default_rng(0).random((2, 64, 64, 3), dtype=np.float32))
                assert np.asarray(z).shape == (2, 16)
        finally:
            srv.stop()


def test_localization_figures_on_the_held_out_frames(base, synthetic_scan, synthetic_h5):
    """With --queries the before/after figures carry the localization of held-out frames (maps from the whole scan)."""
    from lcd.evaluation.matching import load_correspondences

    scan = open_scan(synthetic_scan)
    split = split_frames(scan, None, 0.2, 0.05, 8)
    conf = AdaptConf(queries=1, localization={"map_frames": 10, "exclude": 2, "keypoint_voxel": 0.15})
    rows = load_correspondences(synthetic_h5)
    figures = _figures(base, {"same-frame": rows}, synthetic_scan, split, conf)
    assert figures["same-frame"]["pairs"] == len(rows["images"])
    loc = figures["localization"]
    assert loc["queries"] == 1 and loc["localized"] in (0, 1)


@pytest.mark.parametrize("layout", ["redwood", "tum"])
def test_every_scan_layout(layout, base, synthetic_scene, tmp_path):
    """The other two layouts (the CLI run above reads the 3DMatch one): one step, a bundle out."""
    from lcd.synthetic import write_scene

    scan = write_scene(synthetic_scene, tmp_path / f"{layout}-room", layout=layout)
    # TUM: held-out cameras closer than the cross-view baseline asked for, so same-frame judges
    far = 5.0 if layout == "tum" else 0.2
    conf = AdaptConf(max_steps=1, pairs=16, val_pairs=8, queries=0, workers=1, overrides={"batch_size": 8}, min_distance=far)
    record = adapt(scan, base, tmp_path / "out", conf)
    assert record["scan"]["layout"] == layout and record["steps"] == 1 and record["split"]["held_out_frames"] == 4
    assert load_bundle(tmp_path / "out").name == "out"
    if layout == "tum":
        assert record["judged"] == "same-frame" and list(record["after"]) == ["same-frame"]
        assert "held-out cameras are at most" in record["pairs"]["missing"]["cross-view"]
        assert "No held-out cross-view pairs" in (tmp_path / "out" / "README.md").read_text()
    else:
        assert record["judged"] == "cross-view"


def test_the_commands_defaults_are_the_confs():
    """``lcd adapt``'s flags (parsed without importing torch) default to AdaptConf's values."""
    import dataclasses

    from lcd.cli import build_parser

    args = build_parser().parse_args(["adapt", "--scan", "s", "--model", "m", "--out", "o"])
    conf = AdaptConf()
    shared = [f.name for f in dataclasses.fields(AdaptConf) if hasattr(args, f.name)]
    assert len(shared) >= 10, shared
    for name in shared:
        assert getattr(args, name) == getattr(conf, name), name


class TestSplit:
    def test_held_out_runs_spread_over_the_scan_past_a_gap(self, synthetic_scan):
        scan = open_scan(synthetic_scan)
        s = split_frames(scan, slice(0, 20, 2), 0.4, 0.05, 8, blocks=2)  # 10 usable frames: 2 runs of 2 held out, 1 unused beside each
        assert s.held_out_frames == [4, 6, 12, 14] and s.train_frames == [0, 18] and s.unused == 4 and s.blocks == 2
        s = split_frames(scan, None, 0.2, 0.05, 8, blocks=1)  # one run: the middle of the scan, not its tail
        assert s.held_out_frames == [8, 9, 10, 11] and 0 in s.train_frames and 19 in s.train_frames

    def test_too_many_runs_for_the_frames(self, synthetic_scan):
        with pytest.raises(AdaptError, match="lower --holdout or --blocks"):
            split_frames(open_scan(synthetic_scan), slice(0, 10), 0.4, 0.1, 8, blocks=4)


class TestDecision:
    """Keep the fine-tuned graphs only when no figure is worse beyond its interval and one is better beyond it."""

    frames = np.repeat(np.arange(20), 16)

    def hits(self, rate, seed):
        return np.random.default_rng(seed).random(len(self.frames)) < rate

    def test_better_and_not_worse_keeps(self):
        keep, why = decide({"cross-view": compare(self.hits(0.2, 0), self.hits(0.5, 1), self.frames),
                            "same-frame": compare(self.hits(0.5, 2), self.hits(0.5, 2), self.frames)})  # fmt: skip
        assert keep and why.startswith("better: cross-view") and "not worse: same-frame" in why

    def test_one_worse_refuses_even_when_the_other_is_better(self):
        keep, why = decide({"cross-view": compare(self.hits(0.2, 0), self.hits(0.6, 1), self.frames),
                            "same-frame": compare(self.hits(0.6, 2), self.hits(0.2, 3), self.frames)})  # fmt: skip
        assert not keep and why.startswith("worse beyond its interval: same-frame")

    def test_a_change_inside_the_interval_refuses(self):
        before = self.hits(0.3, 0)
        after = before.copy()
        up, down = np.flatnonzero(~before)[::40][:3], np.flatnonzero(before)[::40][:3]
        after[up], after[down] = True, False  # three queries of different frames flip each way: no change, within the noise
        c = compare(before, after, self.frames)
        assert c["interval"][0] < 0 < c["interval"][1]
        keep, why = decide({"same-frame": c})
        assert not keep and why.startswith("no figure better beyond its interval")


def test_a_scan_where_adaptation_does_not_help_keeps_the_base(base, synthetic_scan, tmp_path):
    """A learning rate too small to move anything: the candidate is the base within noise, so the base is kept and the card says why."""
    conf = AdaptConf(max_steps=2, pairs=32, val_pairs=32, queries=0, workers=1, overrides={"batch_size": 8, "lr": 1e-12})
    record = adapt(synthetic_scan, base, tmp_path / "out", conf)
    assert record["kept"] == "base" and record["decision"].startswith("no figure better beyond its interval")
    for c in record["comparison"].values():
        assert abs(c["change"]) <= 0.05 and c["interval"][0] <= 0 <= c["interval"][1]
    assert all(sha256_file(tmp_path / "out" / f"{g}.onnx") == h for g, h in record["base"]["graphs_sha256"].items())
    assert "Kept: the base graphs (no figure better beyond its interval" in (tmp_path / "out" / "README.md").read_text()


class TestBadInput:
    """Each raised before any pair is built or step is trained."""

    def _copy(self, scan: Path, tmp_path: Path) -> Path:
        return Path(shutil.copytree(scan, tmp_path / "scan"))

    def test_too_few_frames(self, base, synthetic_scan, tmp_path):
        with pytest.raises(AdaptError, match="6 usable frames .* in frames 0:6; adapt needs at least 8"):
            adapt(synthetic_scan, base, tmp_path / "out", AdaptConf(frames="0:6"))
        assert not (tmp_path / "out").exists()

    def test_no_depth(self, base, synthetic_scan, tmp_path):
        scan = self._copy(synthetic_scan, tmp_path)
        for p in sorted(scan.glob("*.depth.png"))[1:]:
            p.unlink()
        with pytest.raises(AdaptError, match=r"frame \d+ has no usable depth \(missing depth image .*adapt needs an RGB-D scan"):
            adapt(scan, base, tmp_path / "out")
        (scan / "frame-000000.depth.png").unlink()
        with pytest.raises(AdaptError, match="cannot read depth image .*adapt needs an RGB-D scan with depth and camera poses"):
            adapt(scan, base, tmp_path / "out")

    def test_empty_depth(self, base, synthetic_scan, tmp_path):
        import cv2

        scan = self._copy(synthetic_scan, tmp_path)
        for p in scan.glob("*.depth.png"):
            cv2.imwrite(str(p), np.zeros((240, 320), np.uint16))
        with pytest.raises(AdaptError, match="depth images are empty"):
            adapt(scan, base, tmp_path / "out")

    def test_no_poses(self, base, synthetic_scan, tmp_path):
        scan = self._copy(synthetic_scan, tmp_path)
        for p in scan.glob("*.pose.txt"):
            p.write_text("\n".join(["nan nan nan nan"] * 4))
        with pytest.raises(AdaptError, match="no frame has a pose"):
            adapt(scan, base, tmp_path / "out")
        next(scan.glob("*.pose.txt")).unlink()
        with pytest.raises(AdaptError, match="missing pose file"):
            adapt(scan, base, tmp_path / "out")

    def test_bad_model_and_out(self, base, synthetic_scan, tmp_path):
        with pytest.raises(AdaptError, match="--model .*no model.json"):
            adapt(synthetic_scan, tmp_path / "nothing", tmp_path / "out")
        with pytest.raises(AdaptError, match="cannot be fine-tuned: .*quantized"):
            adapt(synthetic_scan, REPO / "models" / "lcd-d256-int8", tmp_path / "out")
        with pytest.raises(AdaptError, match="is the base bundle itself"):
            adapt(synthetic_scan, base, base)
        (tmp_path / "full").mkdir()
        (tmp_path / "full" / "keep.txt").write_text("mine")
        with pytest.raises(AdaptError, match="exists and is not empty; give --overwrite"):
            adapt(synthetic_scan, base, tmp_path / "full")
        assert (tmp_path / "full" / "keep.txt").read_text() == "mine"

    @pytest.mark.parametrize("change, message", [
        ({"minutes": 0}, "--minutes must be > 0"),
        ({"holdout": 1.5}, "holdout"),
        ({"queries": -1}, "--queries must be >= 0"),
        ({"overrides": {"no_such": 1}}, "unknown setting 'no_such'"),
        ({"frames": "a:b"}, "--frames must hold integers"),
    ])  # fmt: skip
    def test_bad_settings(self, base, synthetic_scan, tmp_path, change, message):
        with pytest.raises(AdaptError, match=message):
            adapt(synthetic_scan, base, tmp_path / "out", AdaptConf(**change))

    def test_a_device_this_machine_lacks(self, base, synthetic_scan, tmp_path):
        import torch

        if torch.cuda.is_available():
            pytest.skip("this machine has CUDA")
        with pytest.raises(AdaptError, match="CUDA is not available"):
            adapt(synthetic_scan, base, tmp_path / "out", AdaptConf(device="cuda"))

    def test_cli_says_what_is_wrong(self, base, synthetic_scan, tmp_path):
        cmd = [sys.executable, "-m", "lcd.cli", "adapt", "--scan", str(synthetic_scan), "--model", str(base), "--out", str(tmp_path / "o"), "--frames", "0:5"]
        done = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=120)
        assert done.returncode != 0 and "lcd adapt: " in done.stderr and "adapt needs at least 8" in done.stderr
        assert "Traceback" not in done.stderr

    def test_without_torch_it_names_the_train_extra(self, monkeypatch, base, synthetic_scan, tmp_path):
        from lcd.cli import main

        monkeypatch.setitem(sys.modules, "torch", None)  # import torch raises ImportError
        for name in [m for m in sys.modules if m.startswith("lcd.training.") and m != "lcd.training.cli"]:
            monkeypatch.delitem(sys.modules, name)
        with pytest.raises(SystemExit, match=r"needs the train extra \(pip install 'lcd-service\[train\]'\)"):
            main(["adapt", "--scan", str(synthetic_scan), "--model", str(base), "--out", str(tmp_path / "o")])
