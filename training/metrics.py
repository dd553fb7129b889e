"""Descriptor-matching metrics for validation: 2D->3D top-1 accuracy and FPR95.

Row ``i`` of ``z_2d`` and row ``i`` of ``z_3d`` describe the same surface patch.
"""

from __future__ import annotations

import torch


def _check(z_2d: torch.Tensor, z_3d: torch.Tensor) -> None:
    if z_2d.dim() != 2 or z_2d.shape != z_3d.shape or z_2d.shape[0] < 2:
        raise ValueError(f"expected two (N, D) descriptor sets with N >= 2, got {tuple(z_2d.shape)} and {tuple(z_3d.shape)}")


def top1_accuracy(z_2d: torch.Tensor, z_3d: torch.Tensor) -> float:
    """Fraction of 2D descriptors whose nearest 3D descriptor (L2) is their match.

    ``z_2d, z_3d: (N, D)`` -> float in [0, 1]; chance level is ``1 / N``.
    """
    _check(z_2d, z_3d)
    nearest = torch.cdist(z_2d.double(), z_3d.double()).argmin(1)
    return float((nearest == torch.arange(len(z_2d))).double().mean())


def fpr95(z_2d: torch.Tensor, z_3d: torch.Tensor) -> float:
    """False-positive rate at 95% recall over all 2D-3D pairs.

    The distance threshold accepts 95% of the ``N`` matching pairs; the result is
    the fraction of the ``N * (N - 1)`` non-matching pairs it also accepts
    (lower is better; 0.95 for descriptors that carry no information).
    """
    _check(z_2d, z_3d)
    d = torch.cdist(z_2d.double(), z_3d.double())
    positives = d.diagonal()
    threshold = torch.quantile(positives, 0.95)
    negatives = d[~torch.eye(len(d), dtype=torch.bool)]
    return float((negatives <= threshold).double().mean())
