"""Tests for lcd.metrics (numpy) against brute-force loops and chance levels."""

from __future__ import annotations

import numpy as np
import pytest

from lcd.metrics import distances, fpr95, pooled_top1, precision_recall, top1_accuracy


def _d(a, b):
    return float(np.sqrt(((a - b) ** 2).sum()))


class TestDistances:
    def test_brute_force(self):
        rng = np.random.default_rng(0)
        a, b = rng.normal(size=(5, 3)), rng.normal(size=(4, 3))
        expected = [[_d(x, y) for y in b] for x in a]
        np.testing.assert_allclose(distances(a, b), expected, atol=1e-12)

    def test_exception(self):
        with pytest.raises(ValueError, match=r"\(N, D\) and \(M, D\)"):
            distances(np.zeros((3, 2)), np.zeros((3, 4)))


class TestTop1Accuracy:
    def test_brute_force(self):
        rng = np.random.default_rng(0)
        z2 = rng.normal(size=(20, 8))
        z3 = z2 + 0.8 * rng.normal(size=(20, 8))
        hits = [min(range(20), key=lambda j: _d(z2[i], z3[j])) == i for i in range(20)]
        assert top1_accuracy(z2, z3) == pytest.approx(sum(hits) / 20)
        assert 0 < sum(hits) < 20

    def test_perfect_and_shifted(self):
        z = np.eye(5)
        assert top1_accuracy(z, z) == 1.0
        assert top1_accuracy(z, np.roll(z, 1, axis=0)) == 0.0

    def test_exception(self):
        with pytest.raises(ValueError, match=r"\(N, D\)"):
            top1_accuracy(np.zeros((4, 8)), np.zeros((4, 7)))
        with pytest.raises(ValueError, match="NaN"):
            top1_accuracy(np.full((4, 2), np.nan), np.zeros((4, 2)))


class TestFpr95:
    def test_brute_force(self):
        rng = np.random.default_rng(1)
        z2 = rng.normal(size=(30, 4))
        z3 = z2 + 0.7 * rng.normal(size=(30, 4))
        threshold = np.quantile([_d(z2[i], z3[i]) for i in range(30)], 0.95)
        neg = [_d(z2[i], z3[j]) for i in range(30) for j in range(30) if i != j]
        expected = sum(d <= threshold + 1e-12 for d in neg) / len(neg)
        assert fpr95(z2, z3) == pytest.approx(expected, abs=1e-9)
        assert 0 < expected < 1

    def test_perfect_is_zero(self):
        assert fpr95(np.eye(6), np.eye(6)) == 0.0

    def test_random_is_chance(self):
        rng = np.random.default_rng(2)
        assert fpr95(rng.normal(size=(400, 16)), rng.normal(size=(400, 16))) == pytest.approx(0.95, abs=0.02)


class TestPooledTop1:
    def test_perfect(self):
        r = pooled_top1(np.eye(64), np.eye(64), pool_size=16, pools=5)
        assert (r["2d3d"], r["3d2d"], r["pools"], r["pool_size"]) == (1.0, 1.0, 5, 16)
        assert len(r["nn"][0]) == 5 * 16 and r["nn"][1].all()

    def test_random_is_chance(self):
        rng = np.random.default_rng(3)
        z2, z3 = rng.normal(size=(2048, 32)), rng.normal(size=(2048, 32))
        for pool in (256, 1024):
            r = pooled_top1(z2, z3, pool, pools=10, seed=0)
            # 10 pools of 256 give 2560 queries: 1/256 +- 0.0012 (1 sd); a 2/pool band is several sd wide.
            assert abs(r["2d3d"] - 1 / pool) < 2 / pool and abs(r["3d2d"] - 1 / pool) < 2 / pool

    def test_seeded(self):
        rng = np.random.default_rng(4)
        z2, z3 = rng.normal(size=(100, 4)), rng.normal(size=(100, 4))
        a, b = pooled_top1(z2, z3, 20, 4, seed=7), pooled_top1(z2, z3, 20, 4, seed=7)
        assert a["2d3d"] == b["2d3d"] and a["3d2d"] == b["3d2d"]

    def test_exception(self):
        with pytest.raises(ValueError, match=r"pool_size must be in \[2, 10\]"):
            pooled_top1(np.eye(10), np.eye(10), 11, 1)
        with pytest.raises(ValueError, match="pools"):
            pooled_top1(np.eye(10), np.eye(10), 5, 0)


class TestPrecisionRecall:
    def test_brute_force(self):
        d = np.array([0.3, 0.1, 0.2, 0.4])
        ok = np.array([False, True, True, False])
        recall, precision, ap = precision_recall(d, ok)
        # sorted: 0.1 T, 0.2 T, 0.3 F, 0.4 F
        np.testing.assert_allclose(precision, [1, 1, 2 / 3, 0.5])
        np.testing.assert_allclose(recall, [0.25, 0.5, 0.5, 0.5])
        assert ap == pytest.approx(0.5)

    def test_perfect(self):
        _, precision, ap = precision_recall(np.arange(5.0), np.ones(5, bool))
        assert ap == 1.0 and (precision == 1).all()

    def test_exception(self):
        with pytest.raises(ValueError, match=r"\(Q,\)"):
            precision_recall(np.zeros(3), np.zeros(4, bool))
