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
