"""Tests for lcd.training.losses against brute-force loops (values and gradients)."""

from __future__ import annotations

import pytest
import torch

from lcd.training.bench import reference_chamfer_loss, reference_triplet_loss
from lcd.training.losses import (
    batch_all_triplet_loss,
    chamfer_loss,
    hardest_triplet_loss,
    lcd_loss,
    nearest_neighbours,
    photometric_loss,
    triplet_loss,
)


def brute_chamfer(x, y):
    """Sum of the two directional means of squared nearest distances, by explicit loops."""
    total = 0.0
    for b in range(x.shape[0]):
        forward = torch.stack([torch.stack([((x[b, i] - y[b, j]) ** 2).sum() for j in range(y.shape[1])]).min() for i in range(x.shape[1])])
        backward = torch.stack([torch.stack([((x[b, i] - y[b, j]) ** 2).sum() for i in range(x.shape[1])]).min() for j in range(y.shape[1])])
        total = total + forward.mean() + backward.mean()
    return total / x.shape[0]


def brute_triplet(a, p, margin):
    terms = []
    for i in range(a.shape[0]):
        d_pos = ((a[i] - p[i]) ** 2).sum()
        d_neg = torch.stack([((a[i] - p[j]) ** 2).sum() for j in range(a.shape[0]) if j != i]).min()
        terms.append(torch.clamp(d_pos - d_neg + margin, min=0))
    return torch.stack(terms).mean()


def _grads(fn, *tensors):
    tensors = [t.detach().clone().requires_grad_() for t in tensors]
    value = fn(*tensors)
    value.backward()
    return value.detach(), [t.grad for t in tensors]


class TestPhotometricLoss:
    def test_brute_force(self):
        x, y = torch.rand(2, 3, 4, 3, dtype=torch.float64), torch.rand(2, 3, 4, 3, dtype=torch.float64)
        squares = [float(a - b) ** 2 for a, b in zip(x.flatten().tolist(), y.flatten().tolist())]
        assert photometric_loss(x, y).item() == pytest.approx(sum(squares) / len(squares))

    def test_exception(self):
        with pytest.raises(ValueError, match=r"\(2, 64, 64, 3\) and \(2, 64, 64, 1\)"):
            photometric_loss(torch.rand(2, 64, 64, 3), torch.rand(2, 64, 64, 1))


class TestNearestNeighbours:
    def test_brute_force(self):
        torch.manual_seed(0)
        x, y = torch.rand(2, 40, 6, dtype=torch.float64), torch.rand(2, 30, 6, dtype=torch.float64)
        x_to_y, y_to_x = nearest_neighbours(x, y)
        d = ((x[:, :, None] - y[:, None]) ** 2).sum(-1)
        assert torch.equal(x_to_y, d.argmin(2)) and torch.equal(y_to_x, d.argmin(1))


class TestChamferLoss:
    @pytest.mark.parametrize("n,m", [(24, 24), (17, 29)])
    def test_brute_force_value_and_gradient(self, n, m):
        torch.manual_seed(n + m)
        x = torch.rand(2, n, 6, dtype=torch.float64) * 2 - 1
        y = torch.rand(2, m, 6, dtype=torch.float64) * 2 - 1
        value, (gx, gy) = _grads(chamfer_loss, x, y)
        ref_value, (rx, ry) = _grads(brute_chamfer, x, y)
        torch.testing.assert_close(value, ref_value)
        torch.testing.assert_close(gx, rx)
        torch.testing.assert_close(gy, ry)

    def test_matches_official_expansion_at_full_size(self):
        torch.manual_seed(0)
        x = torch.rand(4, 1024, 6) * 2 - 1
        y = torch.rand(4, 1024, 6) * 2 - 1
        value, (gx, gy) = _grads(chamfer_loss, x, y)
        ref_value, (rx, ry) = _grads(reference_chamfer_loss, x, y)
        torch.testing.assert_close(value, ref_value, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(gy, ry, atol=1e-7, rtol=1e-3)
        torch.testing.assert_close(gx, rx, atol=1e-7, rtol=1e-3)

    def test_sum_not_max_of_directions(self):
        # x has one far outlier: only the x->y direction sees it.
        x = torch.tensor([[[0.0] * 6, [1.0] + [0.0] * 5]], dtype=torch.float64)
        y = torch.tensor([[[0.0] * 6]], dtype=torch.float64)
        assert chamfer_loss(x, y).item() == pytest.approx(0.5 + 0.0)
        assert chamfer_loss(y, x).item() == pytest.approx(0.5)

    def test_zero_for_permuted_copy(self):
        x = torch.rand(3, 50, 6, dtype=torch.float64)
        assert chamfer_loss(x, x[:, torch.randperm(50)]).item() == pytest.approx(0.0, abs=1e-12)

    def test_exception(self):
        with pytest.raises(ValueError, match=r"\(B, N, C\) and \(B, M, C\)"):
            chamfer_loss(torch.rand(2, 10, 6), torch.rand(2, 10, 3))


class TestHardestTripletLoss:
    def test_brute_force_value_and_gradient(self):
        torch.manual_seed(0)
        a = torch.nn.functional.normalize(torch.randn(9, 8, dtype=torch.float64), dim=1)
        p = torch.nn.functional.normalize(a + 0.5 * torch.randn(9, 8, dtype=torch.float64), dim=1)
        value, (ga, gp) = _grads(lambda x, y: hardest_triplet_loss(x, y, 0.2), a, p)
        ref_value, (ra, rp) = _grads(lambda x, y: brute_triplet(x, y, 0.2), a, p)
        assert value > 0
        torch.testing.assert_close(value, ref_value)
        torch.testing.assert_close(ga, ra)
        torch.testing.assert_close(gp, rp)

    def test_matches_official(self):
        torch.manual_seed(1)
        a, p = torch.randn(64, 32), torch.randn(64, 32)
        torch.testing.assert_close(hardest_triplet_loss(a, p), reference_triplet_loss(a, p, 0.2))

    def test_zero_when_separated_and_margin_when_collapsed(self):
        eye = torch.eye(4)
        assert hardest_triplet_loss(eye, eye).item() == 0.0  # d_pos 0, d_neg 2
        same = torch.ones(4, 3)
        assert hardest_triplet_loss(same, same, margin=0.3).item() == pytest.approx(0.3)

    def test_exception(self):
        with pytest.raises(ValueError, match="at least 2"):
            hardest_triplet_loss(torch.rand(1, 8), torch.rand(1, 8))
        with pytest.raises(ValueError, match=r"\(4, 8\) and \(4, 7\)"):
            hardest_triplet_loss(torch.rand(4, 8), torch.rand(4, 7))


def brute_batch_all(a, p, margin):
    terms = []
    for i in range(a.shape[0]):
        d_pos = ((a[i] - p[i]) ** 2).sum()
        for j in range(a.shape[0]):
            if j != i:
                t = torch.clamp(d_pos - ((a[i] - p[j]) ** 2).sum() + margin, min=0)
                if t > 0:
                    terms.append(t)
    return torch.stack(terms).mean() if terms else torch.zeros((), dtype=a.dtype)


class TestBatchAllTripletLoss:
    def test_brute_force_value_and_gradient(self):
        torch.manual_seed(2)
        a = torch.nn.functional.normalize(torch.randn(9, 8, dtype=torch.float64), dim=1)
        p = torch.nn.functional.normalize(a + 0.7 * torch.randn(9, 8, dtype=torch.float64), dim=1)
        value, (ga, gp) = _grads(lambda x, y: batch_all_triplet_loss(x, y, 0.2), a, p)
        ref_value, (ra, rp) = _grads(lambda x, y: brute_batch_all(x, y, 0.2), a, p)
        assert value > 0
        torch.testing.assert_close(value, ref_value)
        torch.testing.assert_close(ga, ra)
        torch.testing.assert_close(gp, rp)

    def test_zero_when_separated_and_margin_when_collapsed(self):
        eye = torch.eye(4)
        assert batch_all_triplet_loss(eye, eye).item() == 0.0
        same = torch.ones(4, 3)
        assert batch_all_triplet_loss(same, same, margin=0.3).item() == pytest.approx(0.3)

    def test_collapsed_start_gets_a_spreading_gradient(self):
        # Near-collapsed descriptors: the hardest negative's gradient is dominated by one
        # neighbour, batch-all averages over every violating negative.
        torch.manual_seed(3)
        base = torch.nn.functional.normalize(torch.ones(16, 8) + 0.01 * torch.randn(16, 8), dim=1)
        value, (ga, _) = _grads(lambda x, y: batch_all_triplet_loss(x, y, 0.2), base, base.clone())
        assert value > 0.19 and ga.abs().sum() > 0

    def test_exception(self):
        with pytest.raises(ValueError, match="at least 2"):
            batch_all_triplet_loss(torch.rand(1, 8), torch.rand(1, 8))


class TestTripletLoss:
    def test_official_default_is_hardest_3d_anchors(self):
        torch.manual_seed(4)
        z3, z2 = torch.randn(8, 16), torch.randn(8, 16)
        assert triplet_loss(z3, z2) == hardest_triplet_loss(z3, z2)

    def test_symmetric_averages_both_anchor_domains(self):
        torch.manual_seed(5)
        z3, z2 = torch.randn(8, 16), torch.randn(8, 16)
        both = triplet_loss(z3, z2, 0.2, "all", symmetric=True)
        torch.testing.assert_close(both, 0.5 * (batch_all_triplet_loss(z3, z2) + batch_all_triplet_loss(z2, z3)))
        assert triplet_loss(z3, z2, 0.2, "hardest", True) != hardest_triplet_loss(z3, z2)

    def test_exception(self):
        with pytest.raises(ValueError, match="unknown triplet mining 'semi'"):
            triplet_loss(torch.rand(4, 8), torch.rand(4, 8), mining="semi")


class TestLcdLoss:
    def test_weighted_sum(self):
        torch.manual_seed(0)
        im, im_rec = torch.rand(4, 64, 64, 3), torch.rand(4, 64, 64, 3)
        pt, pt_rec = torch.rand(4, 1024, 6), torch.rand(4, 1024, 6)
        z2, z3 = torch.randn(4, 16), torch.randn(4, 16)
        out = lcd_loss(im, im_rec, z2, pt, pt_rec, z3, alpha=0.5, beta=2.0, gamma=3.0, margin=0.1)
        assert out["mse"] == photometric_loss(im, im_rec)
        assert out["chamfer"] == chamfer_loss(pt, pt_rec)
        assert out["triplet"] == hardest_triplet_loss(z3, z2, 0.1)  # anchors: 3D, as official train.py
        torch.testing.assert_close(out["loss"], 0.5 * out["mse"] + 2.0 * out["chamfer"] + 3.0 * out["triplet"])
