"""lcd.vlad: assignment and normalised residual aggregation."""

from __future__ import annotations

import numpy as np
import pytest

from lcd.vlad import assign, vlad


def reference_vlad(x, c):
    words = np.argmin(((x[:, None] - c[None]) ** 2).sum(-1), axis=1)
    v = np.zeros_like(c, dtype=np.float64)
    for k in range(len(c)):
        if (words == k).any():
            v[k] = (x[words == k] - c[k]).sum(0)
    v = np.sign(v) * np.sqrt(np.abs(v))
    n = np.linalg.norm(v, axis=1, keepdims=True)
    v = np.where(n > 0, v / np.where(n > 0, n, 1), 0).ravel()
    return v / np.linalg.norm(v)


class TestAssign:
    def test_nearest_centre(self):
        c = np.array([[0.0, 0.0], [10.0, 0.0]], np.float32)
        assert assign(np.array([[1.0, 0.0], [9.0, 1.0], [4.9, 0.0]]), c).tolist() == [0, 1, 0]


class TestVlad:
    def test_equals_reference(self):
        rng = np.random.default_rng(0)
        x, c = rng.standard_normal((200, 6)).astype(np.float32), rng.standard_normal((5, 6)).astype(np.float32)
        np.testing.assert_allclose(vlad(x, c), reference_vlad(x, c), atol=1e-6)

    def test_shape_and_norm(self):
        rng = np.random.default_rng(1)
        v = vlad(rng.standard_normal((50, 4)), rng.standard_normal((8, 4)))
        assert v.shape == (32,) and v.dtype == np.float32 and np.linalg.norm(v) == pytest.approx(1.0, abs=1e-6)

    def test_intra_normalisation_balances_words(self):
        """Each used word's block has the same norm, however many descriptors chose it."""
        c = np.array([[0.0, 0.0], [10.0, 0.0]], np.float32)
        x = np.concatenate([np.tile([[1.0, 0.5]], (100, 1)), [[10.0, 2.0]]]).astype(np.float32)
        blocks = np.linalg.norm(vlad(x, c).reshape(2, 2), axis=1)
        np.testing.assert_allclose(blocks, [2 ** -0.5] * 2, atol=1e-6)

    def test_order_invariant(self):
        rng = np.random.default_rng(2)
        x, c = rng.standard_normal((30, 3)), rng.standard_normal((4, 3))
        np.testing.assert_allclose(vlad(x, c), vlad(x[::-1], c), atol=1e-6)

    @pytest.mark.parametrize("x,c,phrase", [(np.ones((3, 2)), np.ones((2, 3)), "descriptors must have shape"), (np.ones((0, 2)), np.ones((2, 2)), "at least one"),
                                            (np.ones((1, 2)), np.ones((0, 2)), "centers is empty"), (np.full((1, 2), np.inf), np.ones((1, 2)), "NaN or Inf")])
    def test_exception(self, x, c, phrase):
        with pytest.raises(ValueError, match=phrase):
            vlad(x, c)
