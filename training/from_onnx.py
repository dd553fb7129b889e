"""Torch networks back from an exported ONNX bundle, to fine-tune a shipped model.

``lcd train --init models/lcd-d256`` starts from a bundle's weights: a user's own room
on top of the release, or a run continued after its checkpoints are gone.

The decoders' graphs keep every tensor under its torch name. The encoders' do not:
the exporter folds each BatchNorm into the convolution before it (eval mode), so a
folded pair comes back as that convolution's folded weight and bias, followed by a
BatchNorm set to the identity::

    conv'(x) = a * conv(x) + b        a = gamma / sqrt(var + eps), b = beta - a * mean
    bn'(y)   = (y - m) / sqrt(v + eps) * sqrt(v + eps) + m  =  y   (eval, any m, v)

In eval mode the networks are then exactly the bundle's. In training mode a BatchNorm
normalises by the batch, so ``m`` and ``v`` must be the statistics of ``conv'``'s
output on the data for ``bn'`` to stay close to the identity there too:
:func:`calibrate_batchnorm` measures them on a few training batches before the first
step. (``gamma`` and ``beta`` themselves are not recoverable from the folded graph.)
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np
import torch
from torch import nn

from lcd.bundle import GRAPHS, Bundle, load_bundle as read_bundle
from lcd.training.models import CheckpointError, PatchNetAutoEncoder, PointNetAutoEncoder, build


def is_bundle(path: str | Path) -> bool:
    """A folder with ``model.json`` (an ``lcd export`` bundle), not a ``.pth`` checkpoint."""
    return Path(path).is_dir() and (Path(path) / "model.json").is_file()


def folded_pairs(autoencoder: nn.Module) -> list[tuple[nn.Module, nn.Module]]:
    """The encoder's ``(conv, batchnorm)`` pairs, in forward order: those the exporter folds."""
    enc = autoencoder.encoder
    if isinstance(autoencoder, PatchNetAutoEncoder):
        return [(enc.conv1, enc.bn1), (enc.conv2, enc.bn2), (enc.conv3, enc.bn3), (enc.conv4, enc.bn4)]
    return [(seq[i], seq[i + 1]) for seq in (enc.mlp1, enc.mlp2) for i in range(0, len(seq), 3)]


def _initializers(path: Path) -> tuple[dict[str, np.ndarray], list[tuple[str, str | None]]]:
    """``(name -> array, [(weight, bias) of each Conv node in graph order]``."""
    import onnx
    from onnx import numpy_helper

    graph = onnx.load(str(path)).graph
    arrays = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    # the exporter stores equal tensors once and names the others by Identity nodes (an untrained model's
    # BatchNorm statistics equal its weights and biases: ones and zeros)
    for n in graph.node:
        if n.op_type == "Identity" and n.input[0] in arrays:
            arrays.setdefault(n.output[0], arrays[n.input[0]])
    convs = [(n.input[1], n.input[2] if len(n.input) > 2 else None) for n in graph.node if n.op_type == "Conv"]
    return arrays, convs


def _load_graph(autoencoder: nn.Module, part: str, path: Path) -> None:
    """Copy one graph's tensors into ``autoencoder.<part>`` (``part``: encoder or decoder)."""
    arrays, convs = _initializers(path)
    own = autoencoder.state_dict()
    prefix = "" if part == "encoder" else "decoder."  # decoder graphs are the bare decoder module
    loaded: set[str] = set()
    for name, array in arrays.items():
        key = prefix + name
        if key in own:
            if tuple(own[key].shape) != array.shape:
                raise CheckpointError(f"{path.name}: {name} has shape {array.shape}, expected {tuple(own[key].shape)}")
            own[key].copy_(torch.from_numpy(array.copy()))
            loaded.add(key)
    if part == "encoder":
        # Folded convolutions carry exporter names; they are the Conv nodes left, in order.
        unnamed = [(w, b) for w, b in convs if w not in own]
        pairs = folded_pairs(autoencoder)
        if len(unnamed) != len(pairs):
            raise CheckpointError(f"{path.name}: {len(unnamed)} folded convolutions, the LCD encoder has {len(pairs)}")
        names = {id(m): k for k, m in autoencoder.named_modules()}
        for (w, b), (conv, bn) in zip(unnamed, pairs):
            if b is None or tuple(conv.weight.shape) != arrays[w].shape:
                raise CheckpointError(f"{path.name}: folded convolution {w} has shape {arrays[w].shape}, expected {tuple(conv.weight.shape)}")
            with torch.no_grad():
                conv.weight.copy_(torch.from_numpy(arrays[w].copy()))
                conv.bias.copy_(torch.from_numpy(arrays[b].copy()))
                set_identity(bn, torch.zeros(bn.num_features), torch.ones(bn.num_features))
            conv_name, bn_name = names[id(conv)], names[id(bn)]
            loaded |= {f"{conv_name}.weight", f"{conv_name}.bias"}
            loaded |= {f"{bn_name}.{t}" for t in ("weight", "bias", "running_mean", "running_var")}
    wanted = {k for k in own if k.startswith(prefix or "encoder.") and not k.endswith("num_batches_tracked")}
    missing = sorted(wanted - loaded)
    if missing:
        raise CheckpointError(f"{path.name}: no tensors for {missing[:6]}{'...' if len(missing) > 6 else ''}")


def set_identity(bn: nn.Module, mean: torch.Tensor, var: torch.Tensor) -> None:
    """Make ``bn`` the identity in eval mode, with running statistics ``mean``/``var``."""
    with torch.no_grad():
        bn.running_mean.copy_(mean)
        bn.running_var.copy_(var)
        bn.weight.copy_(torch.sqrt(var + bn.eps))
        bn.bias.copy_(mean)


def load_bundle(path: str | Path | Bundle) -> tuple[PatchNetAutoEncoder, PointNetAutoEncoder, int]:
    """``(patchnet, pointnet, D)`` in eval mode from an ``lcd export`` bundle folder (or a read :class:`Bundle`).

    The folder is read and sha256-checked by :func:`lcd.bundle.load_bundle`. Raises
    :class:`CheckpointError` if a graph is not the LCD architecture (e.g. an int8
    bundle: its weights are quantized and cannot be trained from).
    """
    if isinstance(path, Bundle):
        bundle = path
    elif is_bundle(path):
        bundle = read_bundle(path)
    else:
        raise FileNotFoundError(f"not a model bundle (no model.json): {path}")
    if bundle.card.get("quantization"):
        raise CheckpointError(f"{bundle.root}: a quantized bundle cannot be trained from; use the float bundle it came from")
    patchnet, pointnet = build(bundle.descriptor_dim)
    with torch.no_grad():
        for graph in GRAPHS:
            net = patchnet if graph.startswith("patch") else pointnet
            _load_graph(net, graph.split("_")[1], bundle.graphs[graph].path)
    return patchnet.eval(), pointnet.eval(), bundle.descriptor_dim


@torch.no_grad()
def calibrate_batchnorm(patchnet: nn.Module, pointnet: nn.Module, batches: Iterable[tuple[torch.Tensor, torch.Tensor]]) -> int:
    """Set each folded BatchNorm's statistics to its input's on ``batches`` of ``(points, patches)``.

    Eval-mode outputs do not change (each stays the identity); training-mode ones come
    close to them. Returns the number of samples measured.
    """
    stats: dict[nn.Module, list[torch.Tensor]] = {}

    def hook(bn, inputs):
        x = inputs[0].transpose(0, 1).reshape(bn.num_features, -1).double()
        s = stats.setdefault(bn, [torch.zeros(bn.num_features, dtype=torch.float64), torch.zeros_like(x[:, 0]), 0])
        s[0] += x.sum(1)
        s[1] += (x * x).sum(1)
        s[2] += x.shape[1]

    bns = [bn for net in (patchnet, pointnet) for _, bn in folded_pairs(net)]
    handles = [bn.register_forward_pre_hook(hook) for bn in bns]
    modes = patchnet.training, pointnet.training
    patchnet.eval(), pointnet.eval()
    seen = 0
    try:
        for points, patches in batches:
            pointnet.encoder(points), patchnet.encoder(patches)
            seen += len(points)
    finally:
        for h in handles:
            h.remove()
        patchnet.train(modes[0]), pointnet.train(modes[1])
    if not seen:
        raise ValueError("calibrate_batchnorm: no batches")
    for bn, (total, squares, count) in stats.items():
        mean = total / count
        var = (squares / count - mean * mean).clamp_min(0)
        set_identity(bn, mean.float(), var.float())
    return seen
