"""lcd.runtime.Model: the one onnxruntime wrapper (evaluations and the service's engine)."""

from __future__ import annotations

import numpy as np
import pytest

from lcd.runtime import Model


@pytest.fixture(scope="module")
def model(bundle_dir):
    return Model(bundle_dir, chunk_sizes={"point_decoder": 3})


class TestModel:
    def test_shapes(self, model, card):
        d = card["descriptor_dim"]
        z = np.random.default_rng(0).normal(size=(7, d)).astype(np.float32)
        out = model.run("point_decoder", z)
        assert out.shape == (7, 1024, 6) and out.dtype == np.float32 and np.isfinite(out).all()
        assert model.run("point_decoder", np.zeros((0, d), np.float32)).shape == (0, 1024, 6)

    def test_chunks_do_not_change_rows(self, model, reference, card):
        z = np.random.default_rng(1).normal(size=(7, card["descriptor_dim"])).astype(np.float32)
        np.testing.assert_allclose(model.run("point_decoder", z), reference("point_decoder", z), atol=1e-5)

    def test_encode_is_the_pipelines_callable(self, model):
        x = np.random.default_rng(2).random((3, 64, 64, 3), dtype=np.float32)
        np.testing.assert_array_equal(model("patch_encoder", x), model.patches(x))
        np.testing.assert_array_equal(model.submit("patch_encoder", x).result(), model.patches(x))

    def test_exception(self, model):
        with pytest.raises(ValueError, match=r"\(N, 64, 64, 3\)"):
            model.run("patch_encoder", np.zeros((2, 32, 32, 3), np.float32))
        only = Model(model.bundle, graphs=("point_encoder",))
        with pytest.raises(ValueError, match="not loaded"):
            only.run("patch_encoder", np.zeros((1, 64, 64, 3), np.float32))


def test_the_mean_point_stand_in_describes_the_mean_point(tmp_path):
    """The near-free stand-in of benchmarks/bench_overhead.py: unit descriptors that depend on the mean point only."""
    from lcdtest.standin import make_standin_bundle

    m = Model(make_standin_bundle(tmp_path / "b", dim=256, point_encoder="mean"), graphs=("point_encoder",))
    x = np.random.default_rng(3).random((4, 1024, 6), dtype=np.float32)
    z = m.run("point_encoder", x)
    assert z.shape == (4, 256)
    np.testing.assert_allclose(np.linalg.norm(z, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(m.run("point_encoder", x[:, ::-1]), z, atol=1e-6)  # the order of the points does not matter
    assert not np.allclose(z[0], z[1])
    with pytest.raises(ValueError, match="'mlp' or 'mean'"):
        make_standin_bundle(tmp_path / "c", point_encoder="max")
