"""The LCD dual auto-encoder: PatchNet (2D) and PointNet (3D), official architecture.

Module and parameter names follow hkust-vgd/lcd exactly, so the released
``LCD-D256/D128/D64`` ``model.pth`` files (``{"patchnet": sd, "pointnet": sd}``)
load with :func:`load_official`.

Shapes (``D`` = descriptor dimension)::

    patches: (N, 64, 64, 3) float32 NHWC, RGB in [0, 1]
    points:  (N, 1024, 6) float32, xyz = (p - center) / radius, rgb in [0, 1]
    z:       (N, D) float32, unit L2 norm (``encode``)

Both ``forward`` methods return ``(reconstruction, z)`` like the official code.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import torch
import torch.nn.functional as F
from torch import nn

from lcd import NUM_POINTS, PATCH_SIZE

POINT_CHANNELS = 6  # xyz + rgb, both the encoder input and the decoder output


class ShapeError(ValueError):
    """A tensor does not have the shape a network expects."""


class CheckpointError(ValueError):
    """A state dict does not match the official LCD layout."""


def _check_shape(name: str, x: torch.Tensor, expected: tuple[int | None, ...]) -> None:
    ok = x.dim() == len(expected) and all(e is None or s == e for s, e in zip(x.shape, expected))
    if not ok:
        want = "(" + ", ".join("N" if e is None else str(e) for e in expected) + ")"
        raise ShapeError(f"{name}: expected shape {want}, got {tuple(x.shape)}")


class PatchNetEncoder(nn.Module):
    """``(N, 64, 64, 3)`` NHWC patches -> ``(N, D)`` raw (unnormalised) codes."""

    def __init__(self, descriptor_dim: int):
        super().__init__()
        self.descriptor_dim = descriptor_dim
        self.conv1 = nn.Conv2d(3, 32, 4, 2, 1)
        self.conv2 = nn.Conv2d(32, 64, 4, 2, 1)
        self.conv3 = nn.Conv2d(64, 128, 4, 2, 1)
        self.conv4 = nn.Conv2d(128, 256, 4, 2, 1)
        self.conv5 = nn.Conv2d(256, descriptor_dim, 4, 4)
        self.bn1 = nn.BatchNorm2d(32)
        self.bn2 = nn.BatchNorm2d(64)
        self.bn3 = nn.BatchNorm2d(128)
        self.bn4 = nn.BatchNorm2d(256)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # A contiguous NHWC tensor permuted to NCHW *is* channels_last memory, which
        # is the layout oneDNN convolutions prefer: no copy is made here.
        x = x.permute(0, 3, 1, 2)
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.relu(self.bn2(self.conv2(x)))
        x = F.relu(self.bn3(self.conv3(x)))
        x = F.relu(self.bn4(self.conv4(x)))
        # flatten(1), not view(batch, -1): a traced graph must not record the batch size.
        return self.conv5(x).flatten(1)


class PatchNetDecoder(nn.Module):
    """``(N, D)`` codes -> ``(N, 64, 64, 3)`` NHWC patches in (0, 1)."""

    def __init__(self, descriptor_dim: int):
        super().__init__()
        self.descriptor_dim = descriptor_dim
        self.deconv1 = nn.ConvTranspose2d(descriptor_dim, 256, 4, 4)
        self.deconv2 = nn.ConvTranspose2d(256, 128, 4, 2, 1)
        self.deconv3 = nn.ConvTranspose2d(128, 64, 4, 2, 1)
        self.deconv4 = nn.ConvTranspose2d(64, 32, 4, 2, 1)
        self.deconv5 = nn.ConvTranspose2d(32, 3, 4, 2, 1)
        self.bn1 = nn.BatchNorm2d(256)
        self.bn2 = nn.BatchNorm2d(128)
        self.bn3 = nn.BatchNorm2d(64)
        self.bn4 = nn.BatchNorm2d(32)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = z.reshape(-1, self.descriptor_dim, 1, 1)
        x = F.relu(self.bn1(self.deconv1(x)))
        x = F.relu(self.bn2(self.deconv2(x)))
        x = F.relu(self.bn3(self.deconv3(x)))
        x = F.relu(self.bn4(self.deconv4(x)))
        return torch.sigmoid(self.deconv5(x)).permute(0, 2, 3, 1)


class PointNetEncoder(nn.Module):
    """``(N, P, 6)`` points -> ``(N, D)`` raw codes (shared per-point MLP + max-pool).

    The official ``stn1``/``stn2`` spatial transformers are never called in its
    forward pass and are not built here (:func:`load_official` drops them).
    """

    def __init__(self, descriptor_dim: int, input_channels: int = POINT_CHANNELS):
        super().__init__()
        self.descriptor_dim = descriptor_dim
        self.input_channels = input_channels
        self.mlp1 = nn.Sequential(
            nn.Conv1d(input_channels, 64, 1),
            nn.BatchNorm1d(64),
            nn.ReLU(),
            nn.Conv1d(64, 64, 1),
            nn.BatchNorm1d(64),
            nn.ReLU(),
        )
        self.mlp2 = nn.Sequential(
            nn.Conv1d(64, 64, 1),
            nn.BatchNorm1d(64),
            nn.ReLU(),
            nn.Conv1d(64, 128, 1),
            nn.BatchNorm1d(128),
            nn.ReLU(),
            nn.Conv1d(128, 1024, 1),
            nn.BatchNorm1d(1024),
            nn.ReLU(),
        )
        self.fc = nn.Linear(1024, descriptor_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x[..., : self.input_channels].transpose(1, 2)  # (N, C, P) for Conv1d
        layers = [(seq[i], seq[i + 1]) for seq in (self.mlp1, self.mlp2) for i in range(0, len(seq), 3)]
        for conv, bn in layers[:-1]:
            # In-place ReLU: BatchNorm's backward needs its input, not its output.
            h = F.relu(bn(conv(h)), inplace=True)
        conv, bn = layers[-1]
        # max_P relu(y) == relu(max_P y) (ReLU is monotonic), with the same gradient, so
        # the last ReLU runs on (N, 1024) instead of the (N, 1024, P) activation. max()
        # with indices, as the official max_pool1d: its backward scatters into the argmax,
        # where amax's backward would scan the whole tensor for ties.
        return self.fc(F.relu(bn(conv(h)).max(dim=2).values))


class PointNetDecoder(nn.Module):
    """``(N, D)`` codes -> ``(N, 1024, 6)`` points in (-1, 1) (three FC layers, tanh)."""

    def __init__(self, descriptor_dim: int, output_channels: int = POINT_CHANNELS, num_points: int = NUM_POINTS):
        super().__init__()
        self.descriptor_dim = descriptor_dim
        self.output_channels = output_channels
        self.num_points = num_points
        self.fc1 = nn.Linear(descriptor_dim, 1024)
        self.fc2 = nn.Linear(1024, 1024)
        self.bn1 = nn.BatchNorm1d(1024)
        self.bn2 = nn.BatchNorm1d(1024)
        self.fc3 = nn.Linear(1024, num_points * output_channels)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.bn1(self.fc1(z)))
        x = F.relu(self.bn2(self.fc2(x)))
        return torch.tanh(self.fc3(x)).reshape(-1, self.num_points, self.output_channels)


class _AutoEncoder(nn.Module):
    encoder: nn.Module
    decoder: nn.Module

    def __init__(self, descriptor_dim: int):
        super().__init__()
        if descriptor_dim < 1:
            raise ValueError(f"descriptor_dim must be positive, got {descriptor_dim}")
        self.descriptor_dim = descriptor_dim

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Unit-L2 descriptors ``(N, D)``."""
        return F.normalize(self.encoder(x), dim=1)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        _check_shape("descriptors", z, (None, self.descriptor_dim))
        return self.decoder(z)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns ``(reconstruction, z)``: the input's shape and ``(N, D)``."""
        z = self.encode(x)
        return self.decoder(z), z


class PatchNetAutoEncoder(_AutoEncoder):
    """2D branch. ``forward(patches (N, 64, 64, 3)) -> (recon (N, 64, 64, 3), z (N, D))``."""

    def __init__(self, descriptor_dim: int):
        super().__init__(descriptor_dim)
        self.encoder = PatchNetEncoder(descriptor_dim)
        self.decoder = PatchNetDecoder(descriptor_dim)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        _check_shape("patches", x, (None, PATCH_SIZE, PATCH_SIZE, 3))
        return super().encode(x)


class PointNetAutoEncoder(_AutoEncoder):
    """3D branch. ``forward(points (N, 1024, 6)) -> (recon (N, 1024, 6), z (N, D))``."""

    def __init__(self, descriptor_dim: int):
        super().__init__(descriptor_dim)
        self.encoder = PointNetEncoder(descriptor_dim)
        self.decoder = PointNetDecoder(descriptor_dim)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        _check_shape("points", x, (None, NUM_POINTS, POINT_CHANNELS))
        return super().encode(x)


def build(descriptor_dim: int) -> tuple[PatchNetAutoEncoder, PointNetAutoEncoder]:
    """A fresh (randomly initialised) ``(patchnet, pointnet)`` pair."""
    return PatchNetAutoEncoder(descriptor_dim), PointNetAutoEncoder(descriptor_dim)


# Tensors of the official PointNet encoder that its forward pass never uses.
_UNUSED_PREFIXES = ("encoder.stn1.", "encoder.stn2.")


def _strip_unused(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v for k, v in state.items() if not k.startswith(_UNUSED_PREFIXES)}


def _load_strict(model: nn.Module, state: Mapping[str, torch.Tensor], which: str) -> None:
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise CheckpointError(
            f"{which}: state dict does not match the LCD layout; "
            f"missing keys {missing[:8]}{'...' if len(missing) > 8 else ''}, "
            f"unexpected keys {unexpected[:8]}{'...' if len(unexpected) > 8 else ''}"
        )
    bad = [(k, tuple(state[k].shape), tuple(v.shape)) for k, v in own.items() if tuple(state[k].shape) != tuple(v.shape)]
    if bad:
        k, got, want = bad[0]
        raise CheckpointError(f"{which}: {k} has shape {got}, expected {want} ({len(bad)} mismatched tensors)")
    model.load_state_dict(state, strict=True)


def load_official(
    checkpoint: str | Path | Mapping[str, Any],
) -> tuple[PatchNetAutoEncoder, PointNetAutoEncoder, int]:
    """Load ``{"patchnet": sd, "pointnet": sd}`` (a path or the dict) into fresh networks.

    ``D`` is read from ``patchnet["encoder.conv5.weight"]`` (shape ``(D, 256, 4, 4)``).
    The unused ``encoder.stn1.*``/``encoder.stn2.*`` tensors of official PointNet dicts
    are dropped; any other missing or unexpected key raises :class:`CheckpointError`.
    Returns ``(patchnet, pointnet, D)`` in eval mode, on CPU.
    """
    if isinstance(checkpoint, (str, Path)):
        path = Path(checkpoint)
        if not path.is_file():
            raise FileNotFoundError(f"checkpoint not found: {path}")
        # weights_only: a checkpoint is data, never code to unpickle.
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(checkpoint, Mapping) or not {"patchnet", "pointnet"} <= set(checkpoint):
        keys = sorted(checkpoint) if isinstance(checkpoint, Mapping) else type(checkpoint).__name__
        raise CheckpointError(f'expected a dict with "patchnet" and "pointnet" state dicts, got {keys}')
    patch_sd, point_sd = checkpoint["patchnet"], checkpoint["pointnet"]
    conv5 = patch_sd.get("encoder.conv5.weight")
    if conv5 is None or conv5.dim() != 4:
        raise CheckpointError("patchnet: no 4-D encoder.conv5.weight to read the descriptor size from")
    dim = int(conv5.shape[0])
    patchnet, pointnet = build(dim)
    _load_strict(patchnet, patch_sd, "patchnet")
    _load_strict(pointnet, _strip_unused(point_sd), "pointnet")
    return patchnet.eval(), pointnet.eval(), dim


def state_dicts(patchnet: nn.Module, pointnet: nn.Module) -> dict[str, dict[str, torch.Tensor]]:
    """The official checkpoint format ``{"patchnet": sd, "pointnet": sd}`` (unwraps DDP)."""
    unwrap = lambda m: getattr(m, "module", m)  # noqa: E731
    return {"patchnet": unwrap(patchnet).state_dict(), "pointnet": unwrap(pointnet).state_dict()}
