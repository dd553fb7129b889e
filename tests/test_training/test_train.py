"""Tests for lcd.training.train: a tiny run learns, checkpoints, resumes, runs under torchrun."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from lcd.training.data import DataError
from lcd.training.models import load_official
from lcd.training.train import confs, parse_overrides, resolve_conf, train


def make_pairs_h5(path: Path, n: int, seed: int, codes: int = 4) -> Path:
    """Official-format pairs whose image and point patch are both smooth functions of one latent code."""
    world = np.random.default_rng(1234)  # the same "scene" for every file
    basis = np.kron(world.normal(size=(codes, 8, 8, 3)), np.ones((1, 8, 8, 1)))  # (codes, 64, 64, 3)
    template = world.uniform(-1, 1, size=(1024, 3))
    displacement = world.normal(size=(codes, 1024, 3)) * 0.1
    colour = world.normal(size=(codes, 3))
    c = np.random.default_rng(seed).normal(size=(n, codes))
    images = 1 / (1 + np.exp(-np.einsum("nk,khwc->nhwc", c, basis)))
    xyz = np.clip(template + np.einsum("nk,kpc->npc", c, displacement), -1, 1)
    rgb = 1 / (1 + np.exp(-(c @ colour)[:, None, :] - 0.5 * xyz))
    with h5py.File(path, "w") as h5:
        h5.create_dataset("points", data=np.concatenate([xyz, rgb], axis=2).astype(np.float32))
        h5.create_dataset("images", data=images.astype(np.float32))
    return path


@pytest.fixture(scope="module")
def pairs(tmp_path_factory) -> Path:
    return make_pairs_h5(tmp_path_factory.mktemp("data") / "pairs.h5", 120, seed=0)


@pytest.fixture(scope="module")
def tiny_run(pairs, tmp_path_factory) -> Path:
    return train("tiny", [pairs], tmp_path_factory.mktemp("run"), max_steps=30, seed=0)


class TestTrain:
    def test_loss_falls(self, tiny_run):
        curve = [c["loss"] for c in json.loads((tiny_run / "run.json").read_text())["train_curve"]]
        assert len(curve) == 30 // confs["tiny"]["log_every"]
        assert np.mean(curve[-2:]) < 0.75 * np.mean(curve[:2]), curve

    def test_checkpoints_are_official_format(self, tiny_run):
        for name in ("last.pth", "best.pth"):
            ckpt = torch.load(tiny_run / name, weights_only=True)
            assert set(ckpt) == {"patchnet", "pointnet"}
            _, pointnet, dim = load_official(ckpt)
            assert dim == confs["tiny"]["descriptor_dim"]

    def test_run_record(self, tiny_run):
        run = json.loads((tiny_run / "run.json").read_text())
        assert run["steps"] == 30 and run["config"] == "tiny" and run["world_size"] == 1
        assert run["train_pairs"] == 108 and run["val_pairs"] == 12  # seeded 10% split
        metrics = run["metrics"]
        assert 0.0 <= metrics["top1_2d3d"] <= 1.0 and 0.0 <= metrics["fpr95"] <= 1.0
        assert metrics["pool"] == 12 and metrics["loss"] > 0
        assert run["wall_time_s"] > 0 and run["best_metrics"]["step"] in {h["step"] for h in run["history"]}

    def test_tensorboard_scalars(self, tiny_run):
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        events = EventAccumulator(str(tiny_run / "tb"))
        events.Reload()
        tags = set(events.Tags()["scalars"])
        assert {"train/loss", "train/chamfer", "train/mse", "train/triplet", "val/top1_2d3d", "val/fpr95"} <= tags
        assert [e.step for e in events.Scalars("train/loss")] == list(range(5, 31, 5))

    def test_resume_matches_uninterrupted(self, pairs, tmp_path):
        straight = train("tiny", [pairs], tmp_path / "straight", max_steps=4, seed=3)
        resumed = tmp_path / "resumed"
        train("tiny", [pairs], resumed, max_steps=2, seed=3)
        train("tiny", [pairs], resumed, max_steps=4, seed=3, resume=True)
        a = torch.load(straight / "last.pth", weights_only=True)
        b = torch.load(resumed / "last.pth", weights_only=True)
        for net in ("patchnet", "pointnet"):
            for k in a[net]:
                torch.testing.assert_close(a[net][k], b[net][k], atol=1e-6, rtol=1e-5, msg=f"{net}.{k}")
        assert json.loads((resumed / "run.json").read_text())["steps"] == 4

    def test_val_data_files(self, pairs, tmp_path):
        val = make_pairs_h5(tmp_path / "val.h5", 20, seed=1)
        out = train("tiny", [pairs], tmp_path / "run", max_steps=2, val_data=[val])
        run = json.loads((out / "run.json").read_text())
        assert run["train_pairs"] == 120 and run["val_pairs"] == 20 and run["metrics"]["pool"] == 20

    def test_exception(self, tmp_path):
        with pytest.raises(ValueError, match="unknown config 'd999'"):
            train("d999", [], tmp_path)
        bad = tmp_path / "bad.h5"
        with h5py.File(bad, "w") as h5:
            h5.create_dataset("points", data=np.zeros((4, 512, 6), np.float32))
            h5.create_dataset("images", data=np.zeros((4, 64, 64, 3), np.float32))
        with pytest.raises(DataError, match=r"points has shape \(4, 512, 6\), expected \(N, 1024, 6\)"):
            train("tiny", [bad], tmp_path / "run")


class TestResolveConf:
    def test_official_presets_keep_the_official_recipe(self):
        for name in ("lcd-d256", "lcd-d128", "lcd-d64"):
            _, conf = resolve_conf(name)
            assert (conf["optimizer"], conf["lr"], conf["mining"], conf["symmetric"]) == ("sgd", 1e-3, "hardest", False)

    def test_release_preset_departures(self):
        _, conf = resolve_conf("release-d256")
        assert (conf["optimizer"], conf["mining"], conf["symmetric"], conf["descriptor_dim"]) == ("adam", "all", True, 256)
        assert (conf["batch_size"], conf["margin"]) == (64, 0.2)  # the official batch and margin

    def test_overrides(self):
        _, conf = resolve_conf("tiny", parse_overrides(["lr=0.05", "mining=all", "symmetric=true"]))
        assert (conf["lr"], conf["mining"], conf["symmetric"]) == (0.05, "all", True)

    def test_other_recipe_trains(self, pairs, tmp_path):
        out = train("tiny", [pairs], tmp_path / "adam", max_steps=3, overrides={"optimizer": "adam", "mining": "all", "symmetric": True})
        assert json.loads((out / "run.json").read_text())["steps"] == 3

    def test_resume_takes_this_runs_lr(self, pairs, tmp_path):
        train("tiny", [pairs], tmp_path / "d", max_steps=1)
        train("tiny", [pairs], tmp_path / "d", max_steps=2, resume=True, overrides={"lr": 1e-4})
        state = torch.load(tmp_path / "d" / "last.state.pth", weights_only=False)
        assert state["optimizer"]["param_groups"][0]["lr"] == 1e-4 and state["step"] == 2

    def test_max_seconds_stops_then_validates_and_saves(self, pairs, tmp_path):
        """A wall-clock budget: the run stops at the first step past it, validated and saved as at max_steps."""
        out = train("tiny", [pairs], tmp_path / "timed", max_steps=10_000, seed=0, max_seconds=0.0)
        run = json.loads((out / "run.json").read_text())
        assert run["steps"] == 1 and run["history"][-1]["step"] == 1 and (out / "best.pth").is_file()

    def test_init_starts_from_another_runs_weights(self, tiny_run, pairs, tmp_path):
        """--init: the first step's weights are the other run's (not a fresh seed's); the step count starts at 0."""
        out = train("tiny", [pairs], tmp_path / "warm", max_steps=1, overrides={"init": str(tiny_run / "last.pth"), "lr": 0.0, "weight_decay": 0.0, "momentum": 0.0})
        before, after = torch.load(tiny_run / "last.pth", weights_only=True), torch.load(out / "last.pth", weights_only=True)
        for net in ("patchnet", "pointnet"):
            for k, v in before[net].items():
                if v.dtype.is_floating_point and "running" not in k and "num_batches" not in k:
                    torch.testing.assert_close(after[net][k], v, msg=f"{net}.{k}")
        run = json.loads((out / "run.json").read_text())
        assert run["steps"] == 1 and run["conf"]["init"] == str(tiny_run / "last.pth")
        with pytest.raises(ValueError, match="D=16"):
            train("tiny", [pairs], tmp_path / "bad", max_steps=1, overrides={"init": str(tiny_run / "last.pth"), "descriptor_dim": 32})

    def test_resume_refuses_another_optimizer(self, pairs, tmp_path):
        train("tiny", [pairs], tmp_path / "r", max_steps=1)
        with pytest.raises(ValueError, match="optimizer=sgd, this run asks for adam"):
            train("tiny", [pairs], tmp_path / "r", max_steps=2, resume=True, overrides={"optimizer": "adam"})

    def test_exception(self):
        with pytest.raises(ValueError, match="unknown setting 'lrr'"):
            resolve_conf("tiny", {"lrr": 1})
        with pytest.raises(ValueError, match="unknown optimizer 'rmsprop'"):
            resolve_conf("tiny", {"optimizer": "rmsprop"})
        with pytest.raises(ValueError, match="unknown triplet mining 'semi'"):
            resolve_conf("tiny", {"mining": "semi"})
        with pytest.raises(ValueError, match="KEY=VALUE"):
            parse_overrides(["lr"])


@pytest.mark.slow
class TestTorchrun:
    def test_two_processes(self, pairs, tmp_path):
        out = tmp_path / "ddp"
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "lcd.cli", "train"]
        cmd += ["--data", str(pairs), "--config", "tiny", "--out", str(out), "--max-steps", "3"]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
        assert proc.returncode == 0, proc.stderr[-3000:]
        for rank in (0, 1):
            assert f"[rank {rank}/2] training tiny" in proc.stderr and f"[rank {rank}/2] finished at step 3" in proc.stderr
        run = json.loads((out / "run.json").read_text())
        assert run["world_size"] == 2 and run["steps"] == 3
        load_official(out / "last.pth")


class TestAugmentations:
    """The 2D augmentations of the cross-view study (issue 24): perspective warps, roll, white balance and exposure."""

    def test_warp_identity_and_bounds(self):
        from lcd.training.train import warp_patches

        x = torch.rand(3, 64, 64, 3, generator=torch.Generator().manual_seed(0))
        assert torch.equal(warp_patches(x, 0.0, 0.0), x)  # no warp: the same pixels exactly
        y = warp_patches(x, 0.3, 20.0, torch.Generator().manual_seed(1))
        assert y.shape == x.shape and float(y.min()) >= 0.0 and float(y.max()) <= 1.0

    def test_warp_keeps_the_centre_and_moves_the_rest(self):
        from lcd.training.train import warp_patches

        x = torch.zeros(1, 64, 64, 3)
        x[0, 30:34, 30:34] = 1.0  # a blob at the centre
        x[0, 2:6, 2:6, 1] = 1.0  # a corner mark
        y = warp_patches(x, 0.3, 30.0, torch.Generator().manual_seed(3))
        assert float(y[0, 31:33, 31:33, 0].mean()) > 0.9  # the keypoint stays the patch centre
        assert not torch.allclose(y[0, :, :, 1], x[0, :, :, 1])

    def test_roll_alone_turns_the_patch(self):
        from lcd.training.train import warp_patches

        x = torch.rand(1, 64, 64, 3, generator=torch.Generator().manual_seed(4))
        # with amount 0 only the roll moves pixels; a rotation (reflected at the border) keeps the colours
        y = warp_patches(x, 0.0, 45.0, torch.Generator().manual_seed(6))
        assert abs(float(y.mean()) - float(x.mean())) < 0.02 and not torch.allclose(y, x)

    def test_occlusion_drops_one_side(self):
        from lcd.training.train import occlude_points

        x = torch.rand(3, 256, 6, generator=torch.Generator().manual_seed(9)) * 2 - 1
        assert torch.equal(occlude_points(x, 0.0, torch.Generator().manual_seed(1)), x)
        y = occlude_points(x, 0.5, torch.Generator().manual_seed(2))
        assert y.shape == x.shape
        for b in range(3):
            rows = {tuple(r) for r in x[b].tolist()}
            assert all(tuple(r) in rows for r in y[b].tolist())  # only the patch's own points (xyz with their rgb)
            kept = len({tuple(r) for r in y[b].tolist()})
            assert 128 <= kept <= 256  # at most half of them gone
        # the lost points lie on one side: the kept set is a half-space cut of the patch
        g = torch.Generator().manual_seed(3)
        y = occlude_points(x[:1], 0.5, g)
        lost = torch.tensor([r for r in x[0].tolist() if tuple(r) not in {tuple(q) for q in y[0].tolist()}])
        if len(lost):
            g = torch.Generator().manual_seed(3)
            d = torch.randn(1, 3, generator=g)[0]
            s_kept, s_lost = y[0, :, :3] @ d, lost[:, :3] @ d
            assert float(s_lost.min()) >= float(s_kept.max())

    def test_white_balance(self):
        from lcd.training.train import balance_colors

        x = torch.rand(4, 8, 8, 3, generator=torch.Generator().manual_seed(7))
        assert torch.allclose(balance_colors(x, 0.0), x)
        y = balance_colors(x, 0.2, torch.Generator().manual_seed(8))
        ratio = (y / x.clamp_min(1e-3)).mean(dim=(1, 2))  # per-patch, per-channel change
        assert float(y.min()) >= 0 and float(y.max()) <= 1 and float(ratio.std(dim=1).mean()) > 0.01  # channels change differently
