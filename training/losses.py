"""LCD training losses: photometric MSE, Chamfer distance, hardest-negative triplet.

``total = alpha * mse(patches) + beta * chamfer(points) + gamma * triplet(z3d, z2d)``,
all weights 1 by default, as in hkust-vgd/lcd ``config.json``.

Chamfer: we use the official code's definition (``lcd/losses/chamfer.py``), the
*sum* of the two directional means of squared nearest-neighbour distances over
all 6 channels (xyz + rgb). The paper writes the *max* of the two means instead;
the released models were trained with the sum, so that is what we reproduce.

Triplet: as the official ``HardTripletLoss(margin=0.2, hardest=True)``, which
``train.py`` calls as ``triplet(z_pointnet, z_patchnet)``: the squared-L2 distance
matrix has the 3D descriptors as rows (anchors) and the 2D descriptors as
columns; the positive is the diagonal, the hardest negative is the closest
*other* 2D descriptor in the batch, and the loss is the batch mean of
``relu(d_pos - d_neg + margin)``.

Two departures, off in the official presets, on in ``release-d256`` (see
``training/train.py``): ``mining="all"`` averages ``relu(d_pos - d_neg + margin)``
over every in-batch negative whose term is positive ("batch all", Hermans et al.
2017) instead of taking the hardest one -- from a random start the hardest
negative pulls every descriptor to one point (the loss then sits at the margin);
``symmetric=True`` adds the same term with the 2D descriptors as anchors, the
direction that 2D->3D retrieval uses.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

DEFAULT_MARGIN = 0.2


def _check_same(name: str, x: torch.Tensor, y: torch.Tensor, dims: int) -> None:
    if x.dim() != dims or x.shape != y.shape:
        raise ValueError(f"{name}: expected two {dims}-D tensors of equal shape, got {tuple(x.shape)} and {tuple(y.shape)}")


def photometric_loss(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Mean squared error. ``x, y: (N, 64, 64, 3)`` -> scalar."""
    _check_same("photometric_loss", x, y, 4)
    return F.mse_loss(y, x)


@torch.no_grad()
def nearest_neighbours(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of nearest neighbours (squared L2) between two batched point sets.

    ``x: (B, N, C)``, ``y: (B, M, C)`` -> ``(x_to_y (B, N), y_to_x (B, M))`` int64:
    ``x_to_y[b, i] = argmin_j |x[b, i] - y[b, j]|^2`` and the reverse.

    Each direction is one ``baddbmm`` from the norms (the official expansion
    ``|x_i|^2 + |y_j|^2 - 2 x_i . y_j`` minus the term constant along the reduced
    axis, without the official expanded-diagonal copies) reduced along its
    contiguous last axis, which measured ~3x faster than one matrix reduced along
    both axes. No autograd graph ever holds a ``(B, N, M)`` matrix.
    """
    xx = x.square().sum(-1)
    yy = y.square().sum(-1)
    x_to_y = torch.baddbmm(yy.unsqueeze(1), x, y.transpose(1, 2), alpha=-2.0).min(2).indices
    y_to_x = torch.baddbmm(xx.unsqueeze(1), y, x.transpose(1, 2), alpha=-2.0).min(2).indices
    return x_to_y, y_to_x


def _gather_points(points: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    return torch.gather(points, 1, index.unsqueeze(-1).expand(-1, -1, points.shape[-1]))


def chamfer_loss(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Official LCD Chamfer distance (sum of both directional means). ``x, y: (B, P, C)`` -> scalar.

    ``mean_i min_j |x_i - y_j|^2 + mean_j min_i |x_i - y_j|^2`` per batch, averaged.
    The gradient of ``min`` is the gradient at the argmin, so computing the
    distances from the gathered nearest points gives the official loss and
    gradient while backward only touches ``(B, P, C)`` tensors.
    """
    if x.dim() != 3 or y.dim() != 3 or x.shape[0] != y.shape[0] or x.shape[2] != y.shape[2]:
        raise ValueError(f"chamfer_loss: expected (B, N, C) and (B, M, C), got {tuple(x.shape)} and {tuple(y.shape)}")
    x_to_y, y_to_x = nearest_neighbours(x.detach(), y.detach())
    forward = (x - _gather_points(y, x_to_y)).square().sum(-1).mean()
    backward = (y - _gather_points(x, y_to_x)).square().sum(-1).mean()
    return forward + backward


def pairwise_squared_distances(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``x: (N, D)``, ``y: (M, D)`` -> ``(N, M)`` with ``|x_i|^2 + |y_j|^2 - 2 x_i . y_j``."""
    xx = x.square().sum(1, keepdim=True)
    yy = y.square().sum(1).unsqueeze(0)
    return torch.addmm(xx + yy, x, y.t(), alpha=-2.0)


def hardest_triplet_loss(anchor: torch.Tensor, positive: torch.Tensor, margin: float = DEFAULT_MARGIN) -> torch.Tensor:
    """Triplet loss with the hardest in-batch negative. ``anchor, positive: (B, D)``, ``B >= 2``.

    Row ``i`` of ``anchor`` matches row ``i`` of ``positive``; the negative of anchor
    ``i`` is the nearest ``positive[j]``, ``j != i`` (the other domain). Squared L2.
    """
    _check_same("hardest_triplet_loss", anchor, positive, 2)
    if anchor.shape[0] < 2:
        raise ValueError(f"hardest_triplet_loss: need a batch of at least 2 pairs for negatives, got {anchor.shape[0]}")
    d = pairwise_squared_distances(anchor, positive)
    d_pos = d.diagonal()
    eye = torch.eye(d.shape[0], dtype=torch.bool, device=d.device)
    d_neg = d.masked_fill(eye, float("inf")).amin(1)
    return F.relu(d_pos - d_neg + margin).mean()


def batch_all_triplet_loss(anchor: torch.Tensor, positive: torch.Tensor, margin: float = DEFAULT_MARGIN) -> torch.Tensor:
    """Triplet loss over all in-batch negatives. ``anchor, positive: (B, D)``, ``B >= 2``.

    The mean of ``relu(d(a_i, p_i) - d(a_i, p_j) + margin)`` over the pairs
    ``j != i`` where it is positive (0 when none is), squared L2.
    """
    _check_same("batch_all_triplet_loss", anchor, positive, 2)
    if anchor.shape[0] < 2:
        raise ValueError(f"batch_all_triplet_loss: need a batch of at least 2 pairs for negatives, got {anchor.shape[0]}")
    d = pairwise_squared_distances(anchor, positive)
    terms = F.relu(d.diagonal().unsqueeze(1) - d + margin)
    terms = terms.masked_fill(torch.eye(d.shape[0], dtype=torch.bool, device=d.device), 0.0)
    active = (terms > 0).sum()
    return terms.sum() / active.clamp(min=1)


MINING = {"hardest": hardest_triplet_loss, "all": batch_all_triplet_loss}


def triplet_loss(
    z_point: torch.Tensor, z_patch: torch.Tensor, margin: float = DEFAULT_MARGIN, mining: str = "hardest", symmetric: bool = False
) -> torch.Tensor:
    """The LCD triplet term. ``z_point, z_patch: (B, D)``; 3D anchors, plus 2D anchors when ``symmetric`` (averaged)."""
    if mining not in MINING:
        raise ValueError(f"unknown triplet mining {mining!r}; choose one of {sorted(MINING)}")
    loss = MINING[mining](z_point, z_patch, margin)
    if symmetric:
        loss = 0.5 * (loss + MINING[mining](z_patch, z_point, margin))
    return loss


def lcd_loss(
    patches: torch.Tensor,
    patches_rec: torch.Tensor,
    z_patch: torch.Tensor,
    points: torch.Tensor,
    points_rec: torch.Tensor,
    z_point: torch.Tensor,
    alpha: float = 1.0,
    beta: float = 1.0,
    gamma: float = 1.0,
    margin: float = DEFAULT_MARGIN,
    chamfer=chamfer_loss,
    mining: str = "hardest",
    symmetric: bool = False,
) -> dict[str, torch.Tensor]:
    """The full LCD objective.

    ``patches, patches_rec: (B, 64, 64, 3)``; ``points, points_rec: (B, 1024, 6)``;
    ``z_patch, z_point: (B, D)``. ``chamfer`` is swappable so the benchmark can time
    a reference implementation of the same math.
    Returns ``{"loss", "mse", "chamfer", "triplet"}`` scalars (``loss`` weighted).
    """
    mse = photometric_loss(patches, patches_rec)
    cd = chamfer(points, points_rec)
    triplet = triplet_loss(z_point, z_patch, margin, mining, symmetric)
    return {"loss": alpha * mse + beta * cd + gamma * triplet, "mse": mse, "chamfer": cd, "triplet": triplet}
