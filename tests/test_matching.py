"""lcd.matching: nearest-neighbour matching against a brute-force reference."""

from __future__ import annotations

import numpy as np
import pytest

from lcd import matching
from lcd.matching import match_descriptors


def brute(a, b, mutual=True, ratio=None, max_distance=None):
    d = np.linalg.norm(a[:, None, :].astype(np.float64) - b[None, :, :], axis=2)
    out = []
    for i in range(len(a)):
        order = np.argsort(d[i])
        j = order[0]
        if mutual and np.argmin(d[:, j]) != i:
            continue
        if ratio is not None and len(b) > 1 and not d[i, j] < ratio * d[i, order[1]]:
            continue
        if max_distance is not None and d[i, j] > max_distance:
            continue
        out.append((i, j, d[i, j]))
    return np.array([(i, j) for i, j, _ in out], np.int64).reshape(-1, 2), np.array([x for *_, x in out])


def unit(rng, n, d=8):
    x = rng.standard_normal((n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


class TestMatchDescriptors:
    @pytest.mark.parametrize("opts", [{}, {"mutual": False}, {"ratio": 0.9}, {"max_distance": 0.8}, {"mutual": False, "ratio": 0.7, "max_distance": 1.0}])
    def test_equals_brute_force(self, opts):
        rng = np.random.default_rng(0)
        a, b = unit(rng, 60), unit(rng, 45)
        m, d = match_descriptors(a, b, **opts)
        m_ref, d_ref = brute(a, b, **opts)
        np.testing.assert_array_equal(m, m_ref)
        np.testing.assert_allclose(d, d_ref, atol=1e-5)

    def test_cardinality_and_dtypes(self):
        rng = np.random.default_rng(1)
        m, d = match_descriptors(unit(rng, 10), unit(rng, 20), mutual=False)
        assert m.shape == (10, 2) and m.dtype == np.int64 and d.shape == (10,) and d.dtype == np.float32

    def test_identity_matches_itself(self):
        a = unit(np.random.default_rng(2), 30)
        m, d = match_descriptors(a, a)
        np.testing.assert_array_equal(m, np.stack([np.arange(30)] * 2, axis=1))
        assert d.max() < 1e-3

    def test_chunking_does_not_change_results(self, monkeypatch):
        rng = np.random.default_rng(3)
        a, b = unit(rng, 50), unit(rng, 40)
        full = match_descriptors(a, b, ratio=0.95)
        monkeypatch.setattr(matching, "_CHUNK_ELEMENTS", 7)
        small = match_descriptors(a, b, ratio=0.95)
        np.testing.assert_array_equal(full[0], small[0])

    def test_single_candidate_passes_ratio(self):
        m, _ = match_descriptors(np.ones((1, 4)), np.ones((1, 4)), ratio=0.5)
        assert m.tolist() == [[0, 0]]

    def test_empty(self):
        m, d = match_descriptors(np.zeros((0, 4)), np.ones((3, 4)))
        assert m.shape == (0, 2) and d.shape == (0,)

    @pytest.mark.parametrize(
        "a,b,kw,phrase",
        [(np.ones(4), np.ones((2, 4)), {}, "shape"), (np.ones((2, 4)), np.ones((2, 5)), {}, "same descriptor size"),
         (np.full((1, 2), np.nan), np.ones((1, 2)), {}, "NaN"), (np.ones((1, 2)), np.ones((1, 2)), {"ratio": 1.5}, "ratio"),
         (np.ones((1, 2)), np.ones((1, 2)), {"max_distance": -1}, "max_distance")],
    )
    def test_exception(self, a, b, kw, phrase):
        with pytest.raises(ValueError, match=phrase):
            match_descriptors(a, b, **kw)
