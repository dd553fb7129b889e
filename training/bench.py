"""Training-step throughput: ``lcd bench train-step --batch 64 --steps N [--reference]``.

Times full SGD steps (both networks forward and backward, all three losses,
optimizer step) on random inputs after a warm-up, and prints ``samples/s: X`` as
its last line. ``--reference`` first times the same step written the way
hkust-vgd/lcd writes it (its expand/diagonal Chamfer, in-place triplet masking,
``nn.Sequential`` PointNet with ``max_pool1d``) with the default allocator, then
prints the speed-up of ours.

What makes ours faster, with the same math (see ``losses.chamfer_loss``):
the Chamfer nearest neighbours come from one ``baddbmm`` under ``no_grad`` and the
loss from the gathered points, so autograd never stores or back-propagates the
``(B, 1024, 1024)`` distance matrix; in-place ReLUs and an index-returning max in
the PointNet; and glibc malloc kept from ``mmap``-ing and unmapping the
multi-hundred-MB activations every step (``train.configure_cpu``).
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Callable

import torch
import torch.nn.functional as F

from lcd import NUM_POINTS, PATCH_SIZE
from lcd.training.losses import lcd_loss
from lcd.training.models import POINT_CHANNELS, PointNetAutoEncoder, build
from lcd.training.train import configure_cpu, resolve_conf


def reference_chamfer_loss(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """The official ``ChamferLoss`` math, as written there. ``x, y: (B, P, C)`` -> scalar."""
    num_points = x.shape[1]
    xx = torch.bmm(x, x.transpose(2, 1))
    yy = torch.bmm(y, y.transpose(2, 1))
    zz = torch.bmm(x, y.transpose(2, 1))
    diag = torch.arange(0, num_points)
    rx = xx[:, diag, diag].unsqueeze(1).expand(xx.size())
    ry = yy[:, diag, diag].unsqueeze(1).expand(yy.size())
    pdist = rx.transpose(2, 1) + ry - 2 * zz
    return torch.mean(pdist.min(1)[0]) + torch.mean(pdist.min(2)[0])


def reference_triplet_loss(x: torch.Tensor, y: torch.Tensor, margin: float) -> torch.Tensor:
    """The official ``HardTripletLoss(hardest=True)``. ``x, y: (B, D)`` -> scalar."""
    xx = torch.sum(torch.pow(x, 2), 1).view(-1, 1)
    yy = torch.sum(torch.pow(y, 2), 1).view(1, -1)
    pdist = xx + yy - 2.0 * torch.mm(x, torch.t(y))
    diag = torch.arange(0, x.shape[0])
    d_pos = pdist[diag, diag]
    pdist[diag, diag] = float("inf")
    d_neg, _ = torch.min(pdist, 1)
    return torch.mean(torch.clamp(d_pos - d_neg + margin, min=0.0))


def reference_point_forward(pointnet: PointNetAutoEncoder, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The official PointNet forward (Sequential, out-of-place ReLU, max_pool1d) on our weights."""
    enc = pointnet.encoder
    h = x[:, :, : enc.input_channels].transpose(2, 1)
    h = enc.mlp2(enc.mlp1(h))
    h = F.max_pool1d(h, x.shape[1]).squeeze(2)
    z = F.normalize(enc.fc(h))
    return pointnet.decoder(z), z


def make_step(
    descriptor_dim: int, batch: int, conf: dict, reference: bool = False, seed: int = 0, bf16: bool = False, channels_last: bool = False
) -> Callable[[], float]:
    """A closure running one full training step on fixed random inputs; returns the loss.

    bf16: the forward pass under bf16 autocast (losses in fp32, as ``lcd train --set bf16=true``);
    channels_last: the 2D network's weights in NHWC memory format.
    """
    torch.manual_seed(seed)
    patchnet, pointnet = build(descriptor_dim)
    if channels_last:
        patchnet.to(memory_format=torch.channels_last)
    patchnet.train(), pointnet.train()
    optimizer = torch.optim.SGD(
        list(patchnet.parameters()) + list(pointnet.parameters()), lr=conf["lr"], momentum=conf["momentum"], weight_decay=conf["weight_decay"]
    )
    images = torch.rand(batch, PATCH_SIZE, PATCH_SIZE, 3)
    points = torch.rand(batch, NUM_POINTS, POINT_CHANNELS) * 2 - 1

    def step() -> float:
        if reference:
            rec_im, z_im = patchnet(images)
            rec_pt, z_pt = reference_point_forward(pointnet, points)
            loss = (
                conf["alpha"] * torch.pow(images - rec_im, 2).mean()
                + conf["beta"] * reference_chamfer_loss(points, rec_pt)
                + conf["gamma"] * reference_triplet_loss(z_pt, z_im, conf["margin"])
            )
        else:
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                rec_im, z_im = patchnet(images)
                rec_pt, z_pt = pointnet(points)
            rec_im, z_im, rec_pt, z_pt = rec_im.float(), z_im.float(), rec_pt.float(), z_pt.float()
            loss = lcd_loss(images, rec_im, z_im, points, rec_pt, z_pt, conf["alpha"], conf["beta"], conf["gamma"], conf["margin"])["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return loss.item()

    return step


def throughput(step: Callable[[], float], batch: int, steps: int, warmup: int = 2) -> float:
    """Samples per second over ``steps`` timed steps after ``warmup`` untimed ones."""
    for _ in range(warmup):
        step()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    return batch * steps / (time.perf_counter() - start)


def main(args: argparse.Namespace) -> None:
    """CLI entry: ``lcd bench train-step``; the last line printed is ``samples/s: X``."""
    if args.batch < 2 or args.steps < 1:
        raise SystemExit(f"lcd bench: need --batch >= 2 and --steps >= 1, got {args.batch} and {args.steps}")
    _, conf = resolve_conf(args.config)
    threads = len(os.sched_getaffinity(0))
    torch.set_num_threads(threads)
    print(f"batch {args.batch}, {args.steps} timed steps, D={conf['descriptor_dim']}, {threads} threads")
    reference = None
    if args.reference:
        # Before configure_cpu: the official code runs with glibc's default allocator.
        reference = throughput(make_step(conf["descriptor_dim"], args.batch, conf, reference=True), args.batch, args.steps)
        print(f"reference (official-style) samples/s: {reference:.1f}")
    configure_cpu(threads)
    for flag in ("bf16", "channels_last"):
        if getattr(args, flag, False):
            other = throughput(make_step(conf["descriptor_dim"], args.batch, conf, **{flag: True}), args.batch, args.steps)
            print(f"{flag} samples/s: {other:.1f}")
    ours = throughput(make_step(conf["descriptor_dim"], args.batch, conf), args.batch, args.steps)
    if reference is not None:
        print(f"speed-up: {ours / reference:.2f}x")
    print(f"samples/s: {ours:.1f}")
