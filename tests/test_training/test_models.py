"""Tests for lcd.training.models: shapes, official layout, official checkpoints."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from lcd.training.models import (
    CheckpointError,
    PatchNetAutoEncoder,
    PointNetAutoEncoder,
    ShapeError,
    build,
    load_official,
    state_dicts,
)


class _OfficialSTN3D(nn.Module):
    """The layout of hkust-vgd/lcd's STN3D: present in its checkpoints, unused by its forward."""

    def __init__(self, c: int):
        super().__init__()
        self.mlp1 = nn.Sequential(
            nn.Conv1d(c, 64, 1), nn.BatchNorm1d(64), nn.ReLU(),
            nn.Conv1d(64, 128, 1), nn.BatchNorm1d(128), nn.ReLU(),
            nn.Conv1d(128, 1024, 1), nn.BatchNorm1d(1024), nn.ReLU(),
        )  # fmt: skip
        self.mlp2 = nn.Sequential(
            nn.Linear(1024, 512), nn.BatchNorm1d(512), nn.ReLU(),
            nn.Linear(512, 256), nn.BatchNorm1d(256), nn.ReLU(),
            nn.Linear(256, c * c),
        )  # fmt: skip


def official_checkpoint(dim: int, seed: int = 0) -> dict:
    """A checkpoint with the official key set (stn tensors included) and non-trivial BN stats."""
    torch.manual_seed(seed)
    patchnet, pointnet = build(dim)
    patchnet.train(), pointnet.train()
    with torch.no_grad():  # move running statistics away from their init values
        patchnet(torch.rand(4, 64, 64, 3))
        pointnet(torch.rand(4, 1024, 6) * 2 - 1)
    ckpt = state_dicts(patchnet, pointnet)
    for name, c in (("stn1", 6), ("stn2", 64)):
        for k, v in _OfficialSTN3D(c).state_dict().items():
            ckpt["pointnet"][f"encoder.{name}.{k}"] = v
    return ckpt


def _official_point_encoder(enc, x):
    """hkust-vgd/lcd PointNetEncoder.forward, written against our module's weights."""
    h = x[:, :, :6].transpose(2, 1)
    h = enc.mlp2(enc.mlp1(h))
    return enc.fc(F.max_pool1d(h, x.shape[1]).squeeze(2))


class TestPatchNetAutoEncoder:
    def test_shapes(self):
        model = PatchNetAutoEncoder(32).eval()
        rec, z = model(torch.rand(3, 64, 64, 3))
        assert rec.shape == (3, 64, 64, 3) and z.shape == (3, 32)
        assert model.decode(z).shape == (3, 64, 64, 3)

    def test_unit_descriptors_and_sigmoid_range(self):
        model = PatchNetAutoEncoder(32).eval()
        rec, z = model(torch.rand(5, 64, 64, 3))
        torch.testing.assert_close(z.norm(dim=1), torch.ones(5))
        assert rec.min() > 0 and rec.max() < 1

    def test_batch_independent_in_eval(self):
        model = PatchNetAutoEncoder(16).eval()
        x = torch.rand(6, 64, 64, 3)
        torch.testing.assert_close(model.encode(x)[2:3], model.encode(x[2:3]), atol=1e-6, rtol=1e-5)

    def test_exception(self):
        with pytest.raises(ShapeError, match=r"expected shape \(N, 64, 64, 3\), got \(2, 3, 64, 64\)"):
            PatchNetAutoEncoder(16).encode(torch.rand(2, 3, 64, 64))
        with pytest.raises(ShapeError, match="descriptors"):
            PatchNetAutoEncoder(16).decode(torch.rand(2, 8))


class TestPointNetAutoEncoder:
    def test_shapes(self):
        model = PointNetAutoEncoder(32).eval()
        rec, z = model(torch.rand(3, 1024, 6))
        assert rec.shape == (3, 1024, 6) and z.shape == (3, 32)

    def test_unit_descriptors_and_tanh_range(self):
        model = PointNetAutoEncoder(32).eval()
        rec, z = model(torch.rand(4, 1024, 6))
        torch.testing.assert_close(z.norm(dim=1), torch.ones(4))
        assert rec.min() > -1 and rec.max() < 1

    @pytest.mark.parametrize("training", [True, False])
    def test_matches_official_forward(self, training):
        torch.manual_seed(1)
        model = PointNetAutoEncoder(16).train(training)
        x = torch.rand(4, 1024, 6) * 2 - 1
        weights = torch.randn(4, 16)
        ours, official = model.encoder(x), _official_point_encoder(model.encoder, x)
        torch.testing.assert_close(ours, official)
        grads = [torch.autograd.grad((z * weights).sum(), list(model.encoder.parameters())) for z in (ours, official)]
        for name, a, b in zip([n for n, _ in model.encoder.named_parameters()], *grads):
            torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4, msg=name)

    def test_exception(self):
        with pytest.raises(ShapeError, match=r"expected shape \(N, 1024, 6\), got \(2, 1024, 3\)"):
            PointNetAutoEncoder(16).encode(torch.rand(2, 1024, 3))


class TestOfficialLayout:
    def test_key_names(self):
        patchnet, pointnet = build(256)
        patch_keys = {k.rsplit(".", 1)[0] for k in patchnet.state_dict()}
        assert patch_keys == {f"encoder.conv{i}" for i in range(1, 6)} | {f"encoder.bn{i}" for i in range(1, 5)} | {
            f"decoder.deconv{i}" for i in range(1, 6)
        } | {f"decoder.bn{i}" for i in range(1, 5)}
        point_keys = {k.rsplit(".", 1)[0] for k in pointnet.state_dict()}
        assert point_keys == {f"encoder.mlp1.{i}" for i in (0, 1, 3, 4)} | {f"encoder.mlp2.{i}" for i in (0, 1, 3, 4, 6, 7)} | {
            "encoder.fc", "decoder.fc1", "decoder.fc2", "decoder.fc3", "decoder.bn1", "decoder.bn2"
        }  # fmt: skip

    def test_layer_sizes(self):
        patchnet, pointnet = build(128)
        sd = patchnet.state_dict()
        assert sd["encoder.conv5.weight"].shape == (128, 256, 4, 4)
        assert sd["decoder.deconv1.weight"].shape == (128, 256, 4, 4)
        assert sd["decoder.deconv5.weight"].shape == (32, 3, 4, 4)
        sd = pointnet.state_dict()
        assert sd["encoder.mlp1.0.weight"].shape == (64, 6, 1)
        assert sd["encoder.mlp2.6.weight"].shape == (1024, 128, 1)
        assert sd["encoder.fc.weight"].shape == (128, 1024)
        assert sd["decoder.fc3.weight"].shape == (1024 * 6, 1024)


class TestLoadOfficial:
    def test_loads_official_dict_with_stn(self):
        ckpt = official_checkpoint(64)
        assert any(k.startswith("encoder.stn1.") for k in ckpt["pointnet"])
        patchnet, pointnet, dim = load_official(ckpt)
        assert dim == 64 and not patchnet.training and not pointnet.training
        for k, v in pointnet.state_dict().items():
            assert torch.equal(v, ckpt["pointnet"][k]), k
        for k, v in patchnet.state_dict().items():
            assert torch.equal(v, ckpt["patchnet"][k]), k

    def test_loads_from_path(self, tmp_path):
        ckpt = official_checkpoint(16)
        torch.save(ckpt, tmp_path / "model.pth")
        patchnet, pointnet, dim = load_official(tmp_path / "model.pth")
        assert dim == 16
        x = torch.rand(2, 1024, 6)
        torch.testing.assert_close(pointnet.encode(x), load_official(ckpt)[1].encode(x))

    def test_unexpected_key(self):
        ckpt = official_checkpoint(16)
        ckpt["pointnet"]["encoder.stn3.weight"] = torch.zeros(1)
        with pytest.raises(CheckpointError, match=r"pointnet: .*unexpected keys \['encoder.stn3.weight'\]"):
            load_official(ckpt)

    def test_missing_key(self):
        ckpt = official_checkpoint(16)
        del ckpt["patchnet"]["decoder.bn4.running_var"]
        with pytest.raises(CheckpointError, match=r"patchnet: .*missing keys \['decoder.bn4.running_var'\]"):
            load_official(ckpt)

    def test_shape_mismatch(self):
        ckpt = official_checkpoint(16)
        ckpt["pointnet"]["encoder.fc.weight"] = torch.zeros(32, 1024)
        with pytest.raises(CheckpointError, match=r"encoder.fc.weight has shape \(32, 1024\), expected \(16, 1024\)"):
            load_official(ckpt)

    def test_exception(self, tmp_path):
        with pytest.raises(CheckpointError, match='"patchnet" and "pointnet"'):
            load_official({"model": {}})
        with pytest.raises(FileNotFoundError):
            load_official(tmp_path / "nope.pth")
