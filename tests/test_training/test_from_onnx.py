"""Tests for lcd.training.from_onnx: torch networks back from an exported bundle (lcd train --init BUNDLE)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from lcd.training.export import export_models, sample_inputs
from lcd.training.from_onnx import calibrate_batchnorm, folded_pairs, is_bundle, load_bundle
from lcd.training.models import CheckpointError, build
from lcd.training.train import train

from .test_train import make_pairs_h5

DIM = 16


def _randomised(seed: int):
    """A D=16 pair whose BatchNorms are far from their initial values, so folding changes every weight."""
    torch.manual_seed(seed)
    patchnet, pointnet = build(DIM)
    with torch.no_grad():
        for net in (patchnet, pointnet):
            for m in net.modules():
                if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                    m.weight.uniform_(0.5, 2.0), m.bias.uniform_(-0.5, 0.5)
                    m.running_mean.uniform_(-1, 1), m.running_var.uniform_(0.2, 3.0)
    return patchnet.eval(), pointnet.eval()


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    patchnet, pointnet = _randomised(0)
    meta = export_models(patchnet, pointnet, tmp_path_factory.mktemp("bundle") / "b", name="b", trained=False)
    return patchnet, pointnet, meta.parent


def _outputs(patchnet, pointnet, seed=1):
    g = torch.Generator().manual_seed(seed)
    patches, points = sample_inputs("patches", 9, (64, 64, 3), g), sample_inputs("points", 9, (1024, 6), g)
    z = torch.nn.functional.normalize(torch.randn(9, DIM, generator=g), dim=1)
    with torch.no_grad():
        return {"patch_encoder": patchnet.encode(patches), "point_encoder": pointnet.encode(points), "patch_decoder": patchnet.decode(z), "point_decoder": pointnet.decode(z)}


class TestLoadBundle:
    def test_networks_compute_the_bundles_functions(self, exported):
        patchnet, pointnet, bundle = exported
        assert is_bundle(bundle) and not is_bundle(bundle / "model.json")
        p, q, dim = load_bundle(bundle)
        assert dim == DIM and not p.training and not q.training
        want, got = _outputs(patchnet, pointnet), _outputs(p, q)
        for name in want:
            torch.testing.assert_close(got[name], want[name], atol=2e-5, rtol=1e-4, msg=name)
        # The folded convolutions are not the originals (folding scaled them); the decoders are copied as they are.
        assert not torch.allclose(p.encoder.conv1.weight, patchnet.encoder.conv1.weight)
        torch.testing.assert_close(p.decoder.bn2.running_var, patchnet.decoder.bn2.running_var)
        torch.testing.assert_close(q.encoder.fc.weight, pointnet.encoder.fc.weight)

    def test_calibration_keeps_eval_and_brings_training_mode_close(self, exported):
        _, _, bundle = exported
        p, q, _ = load_bundle(bundle)
        before = _outputs(p, q)
        g = torch.Generator().manual_seed(5)
        batches = [(sample_inputs("points", 32, (1024, 6), g), sample_inputs("patches", 32, (64, 64, 3), g)) for _ in range(4)]
        assert calibrate_batchnorm(p, q, batches) == 128
        after = _outputs(p, q)
        for name in before:
            torch.testing.assert_close(after[name], before[name], atol=2e-5, rtol=1e-4, msg=name)
        for net in (p, q):
            for _, bn in folded_pairs(net):
                assert bn.running_var.max() > 0 and not torch.allclose(bn.running_mean, torch.zeros_like(bn.running_mean))
        # Training-mode BatchNorm on a batch like the calibration data: close to the eval-mode encoder.
        points, patches = sample_inputs("points", 64, (1024, 6), g), sample_inputs("patches", 64, (64, 64, 3), g)
        with torch.no_grad():
            ev = p.encode(patches), q.encode(points)
            p.train(), q.train()
            tr = p.encode(patches), q.encode(points)
        for e, t in zip(ev, tr):
            assert (e * t).sum(1).mean() > 0.95  # unit descriptors: mean cosine
        # Without calibration the identity BatchNorms normalise the batch and the codes move much further.
        p2, q2, _ = load_bundle(bundle)
        with torch.no_grad():
            p2.train(), q2.train()
            raw = p2.encode(patches), q2.encode(points)
        assert min((e * t).sum(1).mean() for e, t in zip(ev, tr)) > max((e * r).sum(1).mean() for e, r in zip(ev, raw))

    def test_an_untrained_bundle_whose_tensors_the_exporter_shared(self, tmp_path):
        """A fresh model's BatchNorm statistics equal its weights and biases (ones, zeros): the exporter stores them
        once and names the copies by Identity nodes, which the loader follows."""
        from lcd.training.export import export_untrained

        export_untrained(tmp_path / "u", descriptor_dim=DIM, seed=0)
        torch.manual_seed(0)  # export_untrained's networks, again
        patchnet, pointnet = build(DIM)
        p, q, dim = load_bundle(tmp_path / "u")
        assert dim == DIM
        want, got = _outputs(patchnet.eval(), pointnet.eval()), _outputs(p, q)
        for name in want:
            torch.testing.assert_close(got[name], want[name], atol=2e-5, rtol=1e-4, msg=name)

    def test_exception(self, exported, tmp_path):
        _, _, bundle = exported
        with pytest.raises(FileNotFoundError, match="not a model bundle"):
            load_bundle(tmp_path)
        quantized = tmp_path / "q"
        shutil.copytree(bundle, quantized)
        meta = json.loads((quantized / "model.json").read_text())
        (quantized / "model.json").write_text(json.dumps({**meta, "quantization": {"method": "int8"}}))
        with pytest.raises(CheckpointError, match="quantized bundle"):
            load_bundle(quantized)
        (quantized / "model.json").write_text(json.dumps({**meta, "descriptor_dim": 32}))
        with pytest.raises(CheckpointError, match="shape"):
            load_bundle(quantized)
        with pytest.raises(ValueError):
            calibrate_batchnorm(*build(DIM), [])


def test_train_init_from_bundle(exported, tmp_path):
    """lcd train --init BUNDLE: the run starts from the bundle's functions (lr 0 keeps them) and records where from."""
    patchnet, pointnet, bundle = exported
    pairs = make_pairs_h5(tmp_path / "pairs.h5", 64, seed=0)
    out = train("tiny", [pairs], tmp_path / "run", max_steps=1, overrides={"init": str(bundle), "lr": 0.0, "weight_decay": 0.0, "momentum": 0.0})
    sd = torch.load(out / "last.pth", weights_only=True)
    p, q = build(DIM)
    p.load_state_dict(sd["patchnet"]), q.load_state_dict(sd["pointnet"])
    # One training step moves the BatchNorm running statistics (momentum 0.1), nothing else: the encoders stay near.
    want, got = _outputs(patchnet, pointnet), _outputs(p.eval(), q.eval())
    for name in ("patch_encoder", "point_encoder"):
        assert (want[name] * got[name]).sum(1).mean() > 0.9, name
    torch.testing.assert_close(p.decoder.deconv3.weight, patchnet.decoder.deconv3.weight)
    assert json.loads((out / "run.json").read_text())["conf"]["init"] == str(bundle)
    world = json.loads((bundle / "model.json").read_text())["point_axes"]
    camera = tmp_path / "camera"
    shutil.copytree(bundle, camera)
    (camera / "model.json").write_text(json.dumps({**json.loads((bundle / "model.json").read_text()), "point_axes": "camera"}))
    with pytest.raises(ValueError, match=f"cut in camera axes, this run's data in {world} axes"):
        train("tiny", [pairs], tmp_path / "bad", max_steps=1, overrides={"init": str(camera)})
    np.testing.assert_equal(world, "world")
