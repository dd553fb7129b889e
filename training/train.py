"""Train the LCD dual auto-encoder on official-format h5 pair files.

``lcd train --data A.h5 [B.h5 ...] --config lcd-d256 --out runs/d256 [--max-steps K] [--resume]``

The presets in :data:`confs` reproduce the official hkust-vgd/lcd settings (SGD,
lr 1e-3, momentum 0.9, weight decay 5e-4, batch 64, margin 0.2, loss weights 1,
100 epochs as in the released ``logs/LCD-D*/config.json``); ``tiny`` is for tests.

The run folder receives::

    last.pth, best.pth   {"patchnet": sd, "pointnet": sd}, the official format
    last.state.pth       optimizer, step, epoch, RNG state (for --resume)
    run.json             preset, data, steps, wall time, validation metrics
    tb/                  TensorBoard scalars

Validation (each epoch and at the last step): 2D->3D top-1 accuracy and FPR95 on
a pool of at most ``val_pool`` held-out pairs (a seeded ``val_fraction`` split of
``--data`` unless ``--val-data`` is given); ``best.pth`` has the best top-1.

Launched by ``torchrun --nproc_per_node=K`` it trains with DistributedDataParallel
(gloo): each rank takes ``batch_size / K`` pairs per step, so the global batch is
the preset's; hardest negatives and BatchNorm statistics come from each rank's
own sub-batch. Only rank 0 validates and writes.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import random
import sys
import time
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Sampler, Subset
from tqdm import tqdm

from lcd.training.data import PairDataset, split_indices
from lcd.training.losses import MINING, lcd_loss
from lcd.metrics import fpr95 as np_fpr95, pooled_top1
from lcd.bundle import load_bundle as read_bundle
from lcd.training.from_onnx import calibrate_batchnorm, is_bundle, load_bundle
from lcd.training.models import build, load_official, state_dicts

_official = {
    "batch_size": 64,
    "lr": 1e-3,
    "momentum": 0.9,
    "weight_decay": 5e-4,
    "margin": 0.2,
    "alpha": 1.0,  # photometric MSE
    "beta": 1.0,  # Chamfer
    "gamma": 1.0,  # triplet
    "optimizer": "sgd",
    "mining": "hardest",  # lcd.training.losses.MINING
    "symmetric": False,  # also 2D anchors in the triplet term
    "epochs": 100,
    "val_fraction": 0.1,
    "val_pool": 1024,  # pairs per validation pool (top-1 accuracy)
    "val_pools": 10,  # pools averaged
    "val_rows": 2048,  # pairs of each validation set described
    "log_every": 10,
    "checkpoint_every": 1000,  # steps; also at every epoch end
    # Departures from the paper, off by default (the model study of models/lcd-d256/README.md):
    "rotate_3d": 0.0,  # degrees: each 3D patch turned about a random axis by up to this much
    "color_jitter": 0.0,  # 2D patches: brightness, contrast and saturation scaled by 1 +- this
    "warp_2d": 0.0,  # 2D patches: a random perspective warp about the centre (a change of viewpoint), up to this much (warp_patches)
    "roll_2d": 0.0,  # degrees: the warp also turns the 2D patch in its plane by up to this much
    "white_balance": 0.0,  # 2D patches: per-channel gains 1 +- this and a gamma exp(+-this) (exposure and white balance between frames)
    "occlude_3d": 0.0,  # 3D patches: up to this fraction of the points, those beyond a random plane, replaced by copies of the rest (occlude_points)
    "mining_after": None,  # switch triplet mining to this ...
    "mining_switch_step": 0,  # ... from this step on (a curriculum: batch-all first, then hardest)
    "bf16": False,  # bf16 autocast of the forward pass (CPU or CUDA)
    "channels_last": False,  # NHWC memory format for the 2D network
    "init": None,  # a checkpoint (.pth) to start from: its weights, a fresh optimizer (lcd train --init)
}

confs: dict[str, dict[str, Any]] = {
    "lcd-d256": {**_official, "descriptor_dim": 256},
    "lcd-d128": {**_official, "descriptor_dim": 128},
    "lcd-d64": {**_official, "descriptor_dim": 64},
    # The shipped model's recipe (models/lcd-d256/README.md): the official networks,
    # losses and batch, but Adam and batch-all symmetric triplets, which leave the
    # collapse that the official hardest-negative SGD start falls into on our data
    # within the steps a CPU gets. A documented departure from the paper.
    "release-d256": {
        **_official,
        "descriptor_dim": 256,
        "optimizer": "adam",
        "lr": 1e-3,
        "weight_decay": 0.0,
        "mining": "all",
        "symmetric": True,
        "val_pool": 512,
    },
    # Same networks and losses, small batches and a larger step: for tests and smoke runs.
    "tiny": {
        **_official,
        "descriptor_dim": 16,
        "batch_size": 8,
        "lr": 1e-2,
        "epochs": 1000,
        "val_pool": 64,
        "log_every": 5,
        "checkpoint_every": 50,
    },
}

CHECKPOINT_LAST, CHECKPOINT_BEST, STATE, RUN = "last.pth", "best.pth", "last.state.pth", "run.json"


def configure_cpu(threads: int | None = None) -> int:
    """CPU levers for training: thread count and the glibc allocator. Returns the thread count.

    glibc serves the large (>32 MB) activation buffers of a training step with
    fresh ``mmap`` pages and unmaps them on free, so every step pays page faults on
    gigabytes; keeping them on the heap (no mmap, no trimming) measured about
    twice as fast here. The memory is kept for reuse, not returned to the OS.
    """
    threads = threads or len(os.sched_getaffinity(0))
    torch.set_num_threads(threads)
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-4, 0)  # M_MMAP_MAX: no mmap'd chunks
        libc.mallopt(-1, 2**31 - 1)  # M_TRIM_THRESHOLD: never give the heap top back
    except (OSError, AttributeError):  # not glibc: nothing to tune
        pass
    return threads


def resolve_conf(conf: str | dict[str, Any], overrides: dict[str, Any] | None = None) -> tuple[str, dict[str, Any]]:
    """``(name, settings)`` of a preset name or a dict over the official settings, then ``overrides``."""
    if isinstance(conf, dict):
        name, merged = conf.get("name", "custom"), {**_official, **conf}
    elif conf not in confs:
        raise ValueError(f"unknown config {conf!r}; choose one of {sorted(confs)}")
    else:
        name, merged = conf, dict(confs[conf])
    for key, value in (overrides or {}).items():
        if key not in _official and key != "descriptor_dim":
            raise ValueError(f"unknown setting {key!r}; settings are {sorted(set(_official) | {'descriptor_dim'})}")
        merged[key] = value
    if merged["optimizer"] not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {merged['optimizer']!r}; choose one of {sorted(OPTIMIZERS)}")
    for key in ("mining", "mining_after"):
        if merged[key] is not None and merged[key] not in MINING:
            raise ValueError(f"unknown triplet mining {merged[key]!r}; choose one of {sorted(MINING)}")
    return name, merged


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``["lr=0.01", "mining=all"]`` -> ``{"lr": 0.01, "mining": "all"}`` (values read as JSON when they parse)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


def _sgd(params, conf):
    return torch.optim.SGD(params, lr=conf["lr"], momentum=conf["momentum"], weight_decay=conf["weight_decay"])


def _adam(params, conf):
    return torch.optim.Adam(params, lr=conf["lr"], weight_decay=conf["weight_decay"])


OPTIMIZERS = {"sgd": _sgd, "adam": _adam}


class _Distributed:
    """Rank and world size, from torchrun's environment (one process otherwise)."""

    def __init__(self):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.enabled = self.world > 1
        if self.enabled and not dist.is_initialized():
            dist.init_process_group("gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def close(self) -> None:
        if self.enabled and dist.is_initialized():
            dist.destroy_process_group()


class _EpochSampler(Sampler[int]):
    """A seeded permutation per epoch, sharded over ranks, optionally skipping a prefix (resume)."""

    def __init__(self, n: int, rank: int, world: int, seed: int):
        self.n, self.rank, self.world, self.seed = n, rank, world, seed
        self.epoch, self.skip = 0, 0
        self.per_rank = n // world

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.epoch, self.skip = epoch, skip

    def __iter__(self) -> Iterator[int]:
        order = torch.randperm(self.n, generator=torch.Generator().manual_seed(self.seed + self.epoch)).tolist()
        mine = order[self.rank : self.per_rank * self.world : self.world]
        return iter(mine[self.skip :])

    def __len__(self) -> int:
        return self.per_rank - self.skip


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _rng_state() -> dict[str, Any]:
    """Every RNG's state as tensors and plain Python values, so ``torch.load(weights_only=True)`` reads it back."""
    name, keys, pos, has_gauss, gauss = np.random.get_state()
    return {"python": random.getstate(), "numpy": [name, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(gauss)],
            "torch": torch.get_rng_state()}  # fmt: skip


def _set_rng_state(state: dict[str, Any]) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    name, keys, pos, has_gauss, gauss_np = state["numpy"]
    np.random.set_state((name, np.asarray(keys, np.int64).astype(np.uint32), pos, has_gauss, gauss_np))
    torch.set_rng_state(state["torch"])


@torch.no_grad()
def evaluate(patchnet, pointnet, dataset, conf: dict[str, Any], seed: int = 0, batch_size: int = 128, device: torch.device | None = None) -> dict[str, float]:
    """Validation metrics on at most ``conf["val_rows"]`` pairs of ``dataset`` (a seeded subset).

    top1_2d3d: the mean 2D->3D top-1 accuracy over ``conf["val_pools"]`` random pools of
    ``pool = min(rows, conf["val_pool"])`` pairs (:func:`lcd.metrics.pooled_top1`); fpr95
    over all the rows. Returns ``{"top1_2d3d", "top1_3d2d", "fpr95", "loss", "mse",
    "chamfer", "triplet", "pool", "rows"}``.
    """
    n = len(dataset)
    rows = min(n, int(conf.get("val_rows", 2048)))
    if rows < 2:
        raise ValueError(f"validation needs at least 2 pairs, got {n}")
    pool = min(rows, int(conf["val_pool"]))
    index = np.sort(np.random.default_rng(seed).permutation(n)[:rows])
    was = patchnet.training, pointnet.training
    patchnet.eval(), pointnet.eval()
    z2, z3, sums, count = [], [], {}, 0
    for start in range(0, rows, batch_size):
        items = [dataset[int(i)] for i in index[start : start + batch_size]]
        points = torch.stack([p for p, _ in items]).to(device or "cpu")
        images = torch.stack([im for _, im in items]).to(device or "cpu")
        rec_im, z_im = patchnet(images)
        rec_pt, z_pt = pointnet(points)
        z2.append(z_im.cpu()), z3.append(z_pt.cpu())
        if len(items) >= 2:
            losses = _losses(conf, images, rec_im, z_im, points, rec_pt, z_pt)
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v) * len(items)
            count += len(items)
    patchnet.train(was[0]), pointnet.train(was[1])
    z2, z3 = torch.cat(z2).double().numpy(), torch.cat(z3).double().numpy()
    top = pooled_top1(z2, z3, pool, int(conf.get("val_pools", 10)), seed)
    metrics = {"top1_2d3d": top["2d3d"], "top1_3d2d": top["3d2d"], "fpr95": np_fpr95(z2, z3), "pool": pool, "rows": rows}
    metrics.update({k: v / count for k, v in sums.items()})
    return metrics


def _losses(conf: dict[str, Any], images, rec_im, z_im, points, rec_pt, z_pt, step: int | None = None) -> dict[str, torch.Tensor]:
    mining = conf["mining"]
    if step is not None and conf.get("mining_after") and step >= int(conf.get("mining_switch_step", 0)):
        mining = conf["mining_after"]
    return lcd_loss(
        images, rec_im.float(), z_im.float(), points, rec_pt.float(), z_pt.float(),
        conf["alpha"], conf["beta"], conf["gamma"], conf["margin"],
        mining=mining, symmetric=conf["symmetric"],
    )  # fmt: skip


def rotate_points(points: torch.Tensor, max_deg: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Turn each patch's xyz about a uniformly random axis by an angle uniform in [0, max_deg].

    points: (B, P, 6) -> (B, P, 6); rgb is unchanged.
    """
    B = points.shape[0]
    axis = torch.randn(B, 3, generator=generator, dtype=torch.float64)
    axis = axis / axis.norm(dim=1, keepdim=True).clamp_min(1e-12)
    angle = torch.rand(B, generator=generator, dtype=torch.float64) * np.deg2rad(max_deg)
    K = torch.zeros(B, 3, 3, dtype=torch.float64)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    K = K - K.transpose(1, 2)
    R = torch.eye(3, dtype=torch.float64) + angle.sin()[:, None, None] * K + (1 - angle.cos())[:, None, None] * (K @ K)
    out = points.clone()
    out[..., :3] = points[..., :3] @ R.transpose(1, 2).to(points.dtype).to(points.device)
    return out


def occlude_points(points: torch.Tensor, amount: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Each 3D patch loses the points on one side of a random plane: the part of a surface another view would not see.

    Per patch a direction d uniform on the sphere and a fraction f uniform in [0, amount]: the f P points
    with the largest x . d are replaced by copies of points drawn from the rest, so P stays (PointNet's max
    pool and the Chamfer term do not see duplicates); rgb travels with its point.

    points: (B, P, 6) -> (B, P, 6).
    """
    B, P, C = points.shape
    d = torch.randn(B, 3, generator=generator)
    d = d / d.norm(dim=1, keepdim=True).clamp_min(1e-12)
    dropped = (torch.rand(B, generator=generator) * amount * P).long().clamp(0, P - 1)  # (B,)
    order = torch.argsort((points[..., :3].cpu().float() @ d[:, :, None]).squeeze(-1), dim=1, descending=True)  # (B, P)
    pick = dropped[:, None] + (torch.rand(B, P, generator=generator) * (P - dropped)[:, None]).long().clamp_max(P - 1 - dropped[:, None])
    rank = torch.argsort(order, dim=1)  # each point's place in the order, largest x . d first
    src = torch.where(rank < dropped[:, None], torch.gather(order, 1, pick), torch.arange(P)[None, :])  # kept points stay in place
    return torch.gather(points, 1, src.to(points.device)[..., None].expand(B, P, C))


def jitter_colors(images: torch.Tensor, amount: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Brightness, contrast and saturation of each 2D patch scaled by factors uniform in [1 - amount, 1 + amount].

    images: (B, H, W, 3) in [0, 1] -> (B, H, W, 3) in [0, 1].
    """
    B = images.shape[0]
    f = (1 + (torch.rand(B, 3, generator=generator) * 2 - 1) * amount).to(images.device, images.dtype)
    x = images * f[:, 0, None, None, None]
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * f[:, 1, None, None, None] + mean
    gray = x.mean(dim=3, keepdim=True)
    x = (x - gray) * f[:, 2, None, None, None] + gray
    return x.clamp(0.0, 1.0)


def warp_patches(images: torch.Tensor, amount: float, roll_deg: float = 0.0, generator: torch.Generator | None = None) -> torch.Tensor:
    """Random perspective warps of each 2D patch about its centre: the patch of a tilted view of the surface.

    In the patch's normalised coordinates x in [-1, 1]^2 (centre 0) the output samples the
    input at ``H x``, H = R(roll) diag(s, s, 1) [[1, 0, 0], [0, 1, 0], [px, py, 1]] with
    px, py uniform in [-amount, amount] (foreshortening: a plane tilted by up to about
    atan(amount * 2)), s uniform in [1 - amount / 2, 1 + amount / 2] (the footprint's scale
    error) and roll uniform in [-roll_deg, roll_deg]. The centre maps to itself, so the
    keypoint stays the patch centre; samples leaving the patch are reflected back in.

    images: (B, H, W, 3) in [0, 1] -> (B, H, W, 3) in [0, 1].
    """
    B, h, w, _ = images.shape
    g = lambda *shape: (torch.rand(*shape, generator=generator, dtype=torch.float64) * 2 - 1)  # noqa: E731
    p = g(B, 2) * amount
    s = 1 + g(B) * amount / 2
    a = g(B) * np.deg2rad(roll_deg)
    H = torch.zeros(B, 3, 3, dtype=torch.float64)
    c, n = a.cos() * s, a.sin() * s
    H[:, 0, 0], H[:, 0, 1], H[:, 1, 0], H[:, 1, 1] = c, -n, n, c
    H[:, 2, 0], H[:, 2, 1], H[:, 2, 2] = p[:, 0], p[:, 1], 1.0
    ys = (torch.arange(h, dtype=torch.float64) + 0.5) / h * 2 - 1
    xs = (torch.arange(w, dtype=torch.float64) + 0.5) / w * 2 - 1
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    xy1 = torch.stack([gx, gy, torch.ones_like(gx)], dim=-1).reshape(1, -1, 3)  # (1, HW, 3)
    q = xy1 @ H.transpose(1, 2)  # (B, HW, 3)
    grid = (q[..., :2] / q[..., 2:].clamp_min(1e-6)).reshape(B, h, w, 2).to(images.dtype).to(images.device)
    out = torch.nn.functional.grid_sample(images.permute(0, 3, 1, 2), grid, mode="bilinear", padding_mode="reflection", align_corners=False)
    return out.permute(0, 2, 3, 1).clamp(0.0, 1.0).contiguous()


def balance_colors(images: torch.Tensor, amount: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Per-channel gains uniform in [1 - amount, 1 + amount] and a gamma exp(U(-amount, amount)) per 2D patch.

    The changes of white balance and exposure between two frames of a hand-held camera.
    images: (B, H, W, 3) in [0, 1] -> (B, H, W, 3) in [0, 1].
    """
    B = images.shape[0]
    r = torch.rand(B, 4, generator=generator) * 2 - 1
    gains = (1 + r[:, :3] * amount).to(images.device, images.dtype)
    gamma = torch.exp(r[:, 3] * amount).to(images.device, images.dtype)
    x = images.clamp_min(0.0) ** gamma[:, None, None, None]
    return (x * gains[:, None, None, :]).clamp(0.0, 1.0)


def resolve_device(device: str | None) -> torch.device:
    """``cpu``, ``cuda``, ``cuda:N`` or ``auto`` (CUDA when available) -> torch.device."""
    if device in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {device}: CUDA is not available on this machine")
    return dev


def data_axes(files: Sequence[str | Path]) -> str:
    """The 3D patch axes (``lcd.training.build.AXES``) the h5 files share; files without the attribute are world axes."""
    import h5py

    found = {}
    for f in files:
        with h5py.File(f, "r") as h5:
            found[str(f)] = str(h5.attrs.get("axes", "world"))
    kinds = set(found.values())
    if len(kinds) > 1:
        raise ValueError(f"training files mix 3D patch axes: {found}")
    return kinds.pop()


def _set_name(path: str | Path, index: int) -> str:
    return f"{index}:{Path(path).stem}"


def _better(new: dict[str, float], best: dict[str, float] | None) -> bool:
    if best is None:
        return True
    return (new["top1_2d3d"], -new["loss"]) > (best["top1_2d3d"], -best["loss"])


def train(
    conf: str | dict[str, Any],
    data: Sequence[str | Path],
    out: str | Path,
    max_steps: int | None = None,
    resume: bool = False,
    seed: int = 0,
    workers: int | None = None,
    val_data: Sequence[str | Path] | None = None,
    epochs: int | None = None,
    overrides: dict[str, Any] | None = None,
    device: str | None = "cpu",
    max_seconds: float | None = None,
) -> Path:
    """Train, checkpointing into ``out``; returns ``out``.

    ``conf``: a name in :data:`confs` or a dict overriding the official values;
    ``overrides``: settings on top of it (``lcd train --set lr=0.01``).
    ``data``/``val_data``: official-format h5 files. ``max_steps`` stops early (after
    validating and saving); ``resume`` continues from ``out/last.state.pth``.
    ``device``: ``cpu`` (default), ``cuda`` or ``auto``; checkpoints are always written
    with CPU tensors, so a run can move between machines with ``--resume``.
    ``max_seconds``: a wall-clock budget from the first step (validation included): the run
    stops after the first step past it, then validates and saves as at ``max_steps``.
    """
    name, conf = resolve_conf(conf, overrides)
    if epochs is not None:
        conf["epochs"] = int(epochs)
    out = Path(out)
    ddp = _Distributed()
    if max_seconds is not None and ddp.enabled:  # each rank's clock would stop it at another step
        ddp.close()
        raise ValueError("max_seconds needs a single process; under torchrun give max_steps")
    try:
        return _train(name, conf, [Path(d) for d in data], out, max_steps, resume, seed, workers, val_data, ddp, resolve_device(device), max_seconds)
    finally:
        ddp.close()


CALIBRATION_BATCHES = 8  # batches of training pairs that re-measure a bundle's folded BatchNorms (--init BUNDLE)


def _load_init(init: str, point_axes: str | None):
    """``(patchnet, pointnet, D)`` from a ``.pth`` checkpoint or an ``lcd export`` bundle folder."""
    if not is_bundle(init):
        return load_official(init)
    bundle = read_bundle(init)
    if point_axes is not None and bundle.point_axes != point_axes:
        raise ValueError(f"--init {init}: its 3D patches are cut in {bundle.point_axes} axes, this run's data in {point_axes} axes")
    return load_bundle(bundle)


def _calibration_batches(dataset, batch: int, seed: int):
    """A few seeded random batches of ``(points, patches)``, drawn apart from the training sampler."""
    rows = np.random.default_rng(seed + 104729).permutation(len(dataset))[: CALIBRATION_BATCHES * batch]
    for chunk in np.array_split(rows, max(1, len(rows) // batch)):
        items = [dataset[int(i)] for i in chunk]
        yield torch.stack([it[0] for it in items]), torch.stack([it[1] for it in items])


def _train(name, conf, data, out, max_steps, resume, seed, workers, val_data, ddp: _Distributed, device: torch.device,
           max_seconds: float | None = None) -> Path:  # fmt: skip
    configure_cpu(max(1, len(os.sched_getaffinity(0)) // ddp.world))
    if device.type == "cuda" and ddp.enabled:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    _seed_everything(seed)
    log = (lambda *a: print(*a, file=sys.stderr, flush=True)) if ddp.main else (lambda *a: None)
    print(f"[rank {ddp.rank}/{ddp.world}] training {name} on {len(data)} file(s)", file=sys.stderr, flush=True)

    full = PairDataset(data)
    point_axes = data_axes(data)
    if val_data:  # each file its own validation set; the first one picks best.pth
        train_set = full
        val_sets = {_set_name(f, i): PairDataset([f]) for i, f in enumerate(val_data)}
    else:
        train_idx, val_idx = split_indices(len(full), conf["val_fraction"], seed)
        train_set, val_sets = Subset(full, train_idx.tolist()), {"split": Subset(full, val_idx.tolist())}
    val_set = next(iter(val_sets.values()))
    batch = conf["batch_size"] // ddp.world
    if batch < 2:
        raise ValueError(f"batch_size {conf['batch_size']} over {ddp.world} ranks leaves {batch} pairs per rank; need >= 2")
    if len(train_set) < batch * ddp.world:
        raise ValueError(f"{len(train_set)} training pairs is fewer than one global batch of {batch * ddp.world}")
    if workers is None:
        workers = 0 if full.in_memory else min(4, len(os.sched_getaffinity(0)))
    sampler = _EpochSampler(len(train_set), ddp.rank, ddp.world, seed)
    loader = DataLoader(
        train_set,
        batch_size=batch,
        sampler=sampler,
        drop_last=True,  # BatchNorm and the in-batch negatives need full batches
        num_workers=workers,
        persistent_workers=False,
        pin_memory=device.type == "cuda",
    )
    steps_per_epoch = len(sampler) // batch

    patchnet, pointnet = build(conf["descriptor_dim"])
    optimizer = OPTIMIZERS[conf["optimizer"]](list(patchnet.parameters()) + list(pointnet.parameters()), conf)
    step, epoch, skip, best, history, wall = 0, 0, 0, None, [], 0.0
    curve, window = [], []  # curve: mean training loss per log_every steps
    if resume and (out / STATE).is_file():
        # weights_only: a state file is never unpickled into arbitrary objects (RNG states are stored as tensors and lists)
        state = torch.load(out / STATE, map_location="cpu", weights_only=True)
        for key in ("descriptor_dim", "batch_size", "optimizer"):
            if state["conf"].get(key, _official.get(key)) != conf[key]:
                raise ValueError(f"--resume: {out} was trained with {key}={state['conf'].get(key)}, this run asks for {conf[key]}")
        p, q, _ = load_official(out / CHECKPOINT_LAST)
        patchnet.load_state_dict(p.state_dict()), pointnet.load_state_dict(q.state_dict())
        optimizer.load_state_dict(state["optimizer"])
        for group in optimizer.param_groups:  # this run's lr (e.g. --set lr=1e-4 to decay a resumed run)
            group["lr"] = conf["lr"]
        step, epoch, skip = state["step"], state["epoch"], state["batch_in_epoch"]
        best, history, wall, curve = state["best"], state["history"], state["wall_time_s"], state["curve"]
        _set_rng_state(state["rng"])
        log(f"resumed from {out / STATE}: step {step}, epoch {epoch}, batch {skip}")
    elif resume and not conf.get("init"):
        log(f"--resume: no {out / STATE} yet, starting fresh")
    if conf.get("init") and not (resume and (out / STATE).is_file()):
        # warm start: another run's weights, a fresh optimizer and step count (the run's conf records where from)
        p, q, d = _load_init(conf["init"], point_axes)
        if d != conf["descriptor_dim"]:
            raise ValueError(f"--init {conf['init']}: D={d}, this run asks for descriptor_dim={conf['descriptor_dim']}")
        patchnet.load_state_dict(p.state_dict()), pointnet.load_state_dict(q.state_dict())
        if is_bundle(conf["init"]):  # its encoders' BatchNorms were folded: measure their statistics
            n = calibrate_batchnorm(patchnet, pointnet, _calibration_batches(train_set, batch, seed))
            log(f"initialised from bundle {conf['init']} (folded BatchNorm statistics measured on {n} training pairs)")
        else:
            log(f"initialised from {conf['init']}")
    patchnet.to(device), pointnet.to(device)
    if device.type == "cuda":  # Adam/SGD moments loaded on the CPU follow the parameters
        optimizer.load_state_dict(optimizer.state_dict())
    if conf.get("channels_last"):
        patchnet.to(memory_format=torch.channels_last)
    patchnet.train(), pointnet.train()
    aug = torch.Generator().manual_seed(seed + 7919 * (step + 1) + ddp.rank)
    if ddp.enabled:
        from torch.nn.parallel import DistributedDataParallel as DDP

        patchnet_t, pointnet_t = DDP(patchnet), DDP(pointnet)
    else:
        patchnet_t, pointnet_t = patchnet, pointnet

    total = conf["epochs"] * steps_per_epoch
    if max_steps is not None:
        total = min(total, max_steps)
    writer = None
    if ddp.main:
        out.mkdir(parents=True, exist_ok=True)
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tb"), purge_step=step if step else None)

    def save(metrics: dict[str, float] | None, batch_in_epoch: int) -> None:
        nonlocal best
        if not ddp.main:
            return
        weights = {k: {n: t.detach().cpu() for n, t in sd.items()} for k, sd in state_dicts(patchnet, pointnet).items()}
        torch.save(weights, out / CHECKPOINT_LAST)
        if metrics is not None and _better(metrics, best):
            best = {**metrics, "step": step, "epoch": epoch}
            torch.save(weights, out / CHECKPOINT_BEST)
        torch.save(
            {
                "optimizer": optimizer.state_dict(),
                "step": step,
                "epoch": epoch,
                "batch_in_epoch": batch_in_epoch,
                "best": best,
                "history": history,
                "curve": curve,
                "wall_time_s": wall,
                "rng": _rng_state(),
                "conf": conf,
            },
            out / STATE,
        )
        run = {
            "config": name,
            "conf": conf,
            "data": [str(d) for d in data],
            "val_data": [str(d) for d in val_data] if val_data else None,
            "point_axes": point_axes,
            "train_pairs": len(train_set),
            "val_pairs": len(val_set),
            "seed": seed,
            "world_size": ddp.world,
            "steps": step,
            "epochs": epoch + batch_in_epoch / max(steps_per_epoch, 1),
            "wall_time_s": round(wall, 3),
            "metrics": history[-1] if history else {},
            "best_metrics": best or {},
            "history": history,
            "train_curve": curve,
        }
        (out / RUN).write_text(json.dumps(run, indent=2) + "\n")

    def validate_and_save(batch_in_epoch: int) -> None:
        metrics = None
        if ddp.main:
            sets = {key: evaluate(patchnet, pointnet, ds, conf, seed, device=device) for key, ds in val_sets.items()}
            metrics = {**next(iter(sets.values())), "step": step, "epoch": epoch}
            if len(sets) > 1:
                metrics["sets"] = sets
            history.append(metrics)
            for k in ("top1_2d3d", "fpr95", "loss", "mse", "chamfer", "triplet"):
                writer.add_scalar(f"val/{k}", metrics[k], step)
            for key, m in sets.items():
                writer.add_scalar(f"val_{key}/top1_2d3d", m["top1_2d3d"], step)
                writer.add_scalar(f"val_{key}/fpr95", m["fpr95"], step)
                log(f"step {step} epoch {epoch}: val {key} top1_2d3d@{m['pool']} {m['top1_2d3d']:.3f} fpr95 {m['fpr95']:.3f} loss {m['loss']:.4f}")
            shown["val"] = f"{metrics['top1_2d3d']:.3f}"
            bar.set_postfix(shown)
        save(metrics, batch_in_epoch)
        ddp.barrier()

    # under a time budget alone the step count is open: the bar counts steps and shows their rate
    bar_total = None if max_seconds is not None and max_steps is None else total
    bar = tqdm(total=bar_total, initial=min(step, total), disable=not ddp.main, desc=name, unit="step", dynamic_ncols=True)
    shown: dict[str, str] = {}  # the bar's postfix: the last step's loss and the last validation top-1
    deadline = None if max_seconds is None else time.perf_counter() + float(max_seconds)
    done = step >= total
    while not done and epoch < conf["epochs"]:
        sampler.set_epoch(epoch, skip * batch)
        batch_in_epoch = skip
        skip = 0
        started = time.perf_counter()
        for points, images in loader:
            t0 = time.perf_counter()
            if conf.get("rotate_3d"):
                points = rotate_points(points, float(conf["rotate_3d"]), aug)
            if conf.get("occlude_3d"):
                points = occlude_points(points, float(conf["occlude_3d"]), aug)
            if conf.get("color_jitter"):
                images = jitter_colors(images, float(conf["color_jitter"]), aug)
            if conf.get("white_balance"):
                images = balance_colors(images, float(conf["white_balance"]), aug)
            if conf.get("warp_2d") or conf.get("roll_2d"):
                images = warp_patches(images, float(conf.get("warp_2d") or 0.0), float(conf.get("roll_2d") or 0.0), aug)
            points = points.to(device, non_blocking=True)
            images = images.to(device, non_blocking=True)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bool(conf.get("bf16"))):
                rec_im, z_im = patchnet_t(images)
                rec_pt, z_pt = pointnet_t(points)
            losses = _losses(conf, images, rec_im, z_im, points, rec_pt, z_pt, step)
            optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            optimizer.step()
            step += 1
            batch_in_epoch += 1
            now = time.perf_counter()
            wall += now - started
            started = now
            if ddp.main:
                window.append(losses["loss"].item())
                bar.update(1)
                shown["loss"] = f"{window[-1]:.4f}"
                bar.set_postfix(shown, refresh=False)
                if step % conf["log_every"] == 0:
                    curve.append({"step": step, "loss": sum(window) / len(window)})
                    window = []
                    for k, v in losses.items():
                        writer.add_scalar(f"train/{k}", v.item(), step)
                    writer.add_scalar("train/samples_per_s", batch * ddp.world / max(now - t0, 1e-9), step)
                    writer.add_scalar("train/lr", optimizer.param_groups[0]["lr"], step)
            if step >= total or (deadline is not None and now >= deadline):
                done = True
                break
            if step % conf["checkpoint_every"] == 0:
                save(None, batch_in_epoch)
        if done and batch_in_epoch < steps_per_epoch:
            validate_and_save(batch_in_epoch)
            break
        epoch += 1
        validate_and_save(0)
        done = done or step >= total
    bar.close()
    if writer is not None:
        writer.close()
    print(f"[rank {ddp.rank}/{ddp.world}] finished at step {step}", file=sys.stderr, flush=True)
    return out


def main(args: argparse.Namespace) -> None:
    """CLI entry: ``lcd train``."""
    out = train(
        args.config,
        args.data,
        args.out,
        max_steps=args.max_steps,
        resume=args.resume,
        seed=args.seed,
        workers=args.workers,
        val_data=args.val_data or None,
        epochs=args.epochs,
        overrides={**parse_overrides(args.set), **({"init": str(args.init)} if getattr(args, "init", None) else {})},
        device=getattr(args, "device", "cpu"),
    )
    if int(os.environ.get("RANK", "0")) == 0:
        run = json.loads((out / RUN).read_text())
        print(f"wrote {out}: {run['steps']} steps, best top1_2d3d {run['best_metrics'].get('top1_2d3d', float('nan')):.3f}")
