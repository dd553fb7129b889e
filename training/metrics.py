"""Descriptor-matching metrics for validation: 2D->3D top-1 accuracy and FPR95.

Row ``i`` of ``z_2d`` and row ``i`` of ``z_3d`` describe the same surface patch.
Thin torch wrappers: the one implementation of each metric is :mod:`lcd.metrics`
(numpy), which ``lcd eval matching`` uses too.
"""

from __future__ import annotations

import torch

from lcd import metrics as _np_metrics


def _numpy(z_2d: torch.Tensor, z_3d: torch.Tensor):
    if z_2d.dim() != 2 or z_2d.shape != z_3d.shape or z_2d.shape[0] < 2:
        raise ValueError(f"expected two (N, D) descriptor sets with N >= 2, got {tuple(z_2d.shape)} and {tuple(z_3d.shape)}")
    return z_2d.detach().double().cpu().numpy(), z_3d.detach().double().cpu().numpy()


def top1_accuracy(z_2d: torch.Tensor, z_3d: torch.Tensor) -> float:
    """Fraction of 2D descriptors whose nearest 3D descriptor (L2) is their match.

    ``z_2d, z_3d: (N, D)`` -> float in [0, 1]; chance level is ``1 / N``.
    """
    return _np_metrics.top1_accuracy(*_numpy(z_2d, z_3d))


def fpr95(z_2d: torch.Tensor, z_3d: torch.Tensor) -> float:
    """False-positive rate at 95% recall over all 2D-3D pairs (see :func:`lcd.metrics.fpr95`).

    Lower is better; 0.95 for descriptors that carry no information.
    """
    return _np_metrics.fpr95(*_numpy(z_2d, z_3d))
