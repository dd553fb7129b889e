"""Tests for lcd.training.metrics against brute-force loops."""

from __future__ import annotations

import pytest
import torch

from lcd.training.metrics import fpr95, top1_accuracy


def _d(a, b):
    return float(((a - b) ** 2).sum()) ** 0.5


class TestTop1Accuracy:
    def test_brute_force(self):
        torch.manual_seed(0)
        z2 = torch.randn(20, 8)
        z3 = z2 + 0.8 * torch.randn(20, 8)
        hits = [min(range(20), key=lambda j: _d(z2[i], z3[j])) == i for i in range(20)]
        assert top1_accuracy(z2, z3) == pytest.approx(sum(hits) / 20)
        assert 0 < sum(hits) < 20

    def test_perfect_and_shifted(self):
        z = torch.eye(5)
        assert top1_accuracy(z, z) == 1.0
        assert top1_accuracy(z, z.roll(1, dims=0)) == 0.0

    def test_exception(self):
        with pytest.raises(ValueError, match=r"\(N, D\)"):
            top1_accuracy(torch.rand(4, 8), torch.rand(4, 7))


class TestFpr95:
    def test_brute_force(self):
        torch.manual_seed(1)
        z2 = torch.randn(30, 4)
        z3 = z2 + 0.7 * torch.randn(30, 4)
        pos = sorted(_d(z2[i], z3[i]) for i in range(30))
        threshold = torch.quantile(torch.tensor(pos, dtype=torch.float64), 0.95).item()
        neg = [_d(z2[i], z3[j]) for i in range(30) for j in range(30) if i != j]
        expected = sum(d <= threshold + 1e-12 for d in neg) / len(neg)
        assert fpr95(z2, z3) == pytest.approx(expected, abs=1e-9)
        assert 0 < expected < 1

    def test_separated_is_zero(self):
        z = torch.eye(6)
        assert fpr95(z, z) == 0.0
