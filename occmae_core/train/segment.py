"""``occmae segment train``: fine-tune a pretrained (or random) VoxelBackBone8x for 3D semantic segmentation on
labelled scans, as the downstream test of what pretraining gives.

Each step takes a batch of labelled frames in a seeded order, applies the label-free augmentation of pretraining
(flip, rotation, scaling: the labels move with their points), voxelizes, votes voxel labels and takes the
class-weighted cross-entropy. Everything random derives from (seed, step), so ``--resume`` continues exactly.
"""
from __future__ import annotations

import csv
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np
import torch
from tqdm import tqdm

from occmae_core.checkpoint import (CheckpointError, checkpoint_config, load_checkpoint, model_checkpoint,
                                    remove_stale_temporaries, save_atomic)
from occmae_core.config import OccMAEConfig, preset
from occmae_core.features import point_features
from occmae_core.segmentation import (SegmentationNet, class_weights, point_voxel_index, segmentation_loss,
                                      training_labels, voxel_labels)
from occmae_core.sources import expand_sources
from occmae_core.sources.kitti import KittiSequence, is_kitti_sequence
from occmae_core.train.dataset import augment
from occmae_core.voxelize import Voxelizer, Voxels

log = logging.getLogger(__name__)
TASK = "segmentation"


@dataclass
class LabelledFrame:
    """points: (N, C) float32 features; labels: (N,) int64 training ids or IGNORE; origin: 'SEQUENCE:INDEX'."""

    points: torch.Tensor
    labels: torch.Tensor
    origin: str


def labelled_frames(sources: list[str], config: OccMAEConfig, limit: int | None = None) -> list[LabelledFrame]:
    """The labelled scans of ``sources`` (KITTI odometry / SemanticKITTI sequence folders with ``labels/``), in
    order; the first ``limit`` only when given. Raises ValueError naming a source without labels."""
    out: list[LabelledFrame] = []
    for path in expand_sources(sources):
        if not is_kitti_sequence(path):
            raise ValueError(f"{path}: segmentation needs point labels: give KITTI odometry / SemanticKITTI sequence "
                             "folders (velodyne/, labels/, poses.txt, calib.txt)")
        seq = KittiSequence(path)
        for i in range(len(seq)):
            if limit is not None and len(out) >= limit:
                return out
            raw = seq.labels(i)
            if raw is None:
                raise ValueError(f"{path}: scan {seq.scans[i].name} has no labels/{seq.scans[i].stem}.label")
            frame = seq.frame(i)
            if len(raw) != len(frame.points):
                raise ValueError(f"{path}: labels/{seq.scans[i].stem}.label holds {len(raw)} labels for "
                                 f"{len(frame.points)} points")
            out.append(LabelledFrame(torch.from_numpy(point_features(frame, config.features)),
                                     torch.from_numpy(training_labels(raw)), f"{path}:{i}"))
    return out


def voxelized(net: SegmentationNet, frames: list[LabelledFrame], training: bool,
              generator: torch.Generator | None = None):
    """(voxels of the batch, (M,) voxel labels, per frame the (N_i,) voxel row of each point or -1)."""
    vox = Voxelizer(net.config.voxel, net.config.features.num_features)([f.points for f in frames], training,
                                                                          generator)
    labels, rows = [], []
    offset = 0
    for b, f in enumerate(frames):
        mine = vox.coords[:, 0] == b
        idx = point_voxel_index(f.points, vox.coords[mine], net.config.voxel)
        labels.append(voxel_labels(idx, f.labels, int(mine.sum())))
        rows.append(torch.where(idx >= 0, idx + offset, idx))
        offset += int(mine.sum())
    return vox, torch.cat(labels), rows


def encoder_weights(path: str) -> tuple[OccMAEConfig, dict[str, torch.Tensor]]:
    """The configuration and the ``encoder.*`` weights of an occmae checkpoint (pretraining, online or
    segmentation)."""
    ckpt = load_checkpoint(path)
    weights = {k[len("encoder."):]: v for k, v in ckpt["model"].items() if k.startswith("encoder.")}
    if not weights:
        raise CheckpointError(f"{path}: holds no encoder weights")
    return checkpoint_config(ckpt), weights


def build(init: str, preset_name: str | None) -> tuple[SegmentationNet, str]:
    """The network: the encoder of checkpoint ``init`` (its configuration), or ``"scratch"`` (``preset_name``)."""
    if init == "scratch":
        return SegmentationNet(preset(preset_name or "realtime")), "scratch"
    config, weights = encoder_weights(init)
    if preset_name is not None and preset_name != config.name:
        raise ValueError(f"--preset {preset_name}: {init} was trained with the {config.name} preset; its encoder "
                         "only fits that grid (leave --preset out)")
    net = SegmentationNet(config)
    net.encoder.load_state_dict(weights)
    return net, str(init)


@torch.no_grad()
def recalibrate_batchnorm(encoder: torch.nn.Module, batches: Iterable[Voxels]) -> None:
    """Re-estimate ``encoder``'s BatchNorm statistics on ``batches``: each layer's running mean and variance become
    the average over the batches of its input's mean and (unbiased) variance; no weight changes.

    Why: a pretraining checkpoint's statistics describe masked input (most voxels dropped), while fine-tuning and
    inference feed the whole scan, whose submanifold convolutions see more neighbours.
    """
    norms = [m for m in encoder.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    momenta = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average
    was_training = encoder.training
    encoder.train()
    try:
        for vox in batches:
            encoder(vox.features, vox.coords, vox.batch_size)
    finally:
        for m, momentum in zip(norms, momenta):
            m.momentum = momentum
        encoder.train(was_training)


def augmented_passes(net: SegmentationNet, frames: list[LabelledFrame], passes: int, seed: int) -> Iterator[Voxels]:
    """``passes`` rounds over ``frames``, each frame augmented and voxelized as in training, one frame a batch."""
    rng = np.random.default_rng([seed, 2])
    for _ in range(passes):
        for f in frames:
            gen = torch.Generator().manual_seed(int(rng.integers(2 ** 62)))
            yield Voxelizer(net.config.voxel, net.config.features.num_features)([augment(f.points, rng)], True, gen)


def train_segmentation(sources: list[str], out_dir: str | Path, init: str = "scratch", preset_name: str | None = None,
                       epochs: int = 10, seed: int = 0, frames: int | None = None, freeze: bool = False,
                       steps: int | None = None, batch_size: int = 1, lr: float = 3e-3, resume: bool = False,
                       progress: bool = True, backbone_lr_scale: float = 1.0, keep_bn_stats: bool = False,
                       probe_steps: int = 0, recalibrate_passes: int = 0) -> Path:
    """Fine-tune and write ``out_dir/final.pth`` (and ``last.pth`` after each epoch); returns the final path.

    ``steps`` fixes the number of optimizer steps (the same budget whatever the number of frames); by default it
    is ``epochs`` passes over the frames. ``freeze`` trains the decoder and classifier on a fixed backbone (its
    BatchNorm statistics too): the probe of what the published features alone hold. ``backbone_lr_scale``
    multiplies the encoder's learning rate (below 1: fine-tune a pretrained backbone gently). ``keep_bn_stats``
    fine-tunes the encoder's weights but keeps its BatchNorm statistics (eval mode), as detectors often fine-tune
    with frozen BatchNorm: at batch 1 the running statistics otherwise drift to single-scan estimates.
    ``probe_steps`` trains the decoder and classifier alone on the fixed backbone for the first steps, then the
    whole network (probe, then fine-tune: the new head stops sending random gradients into pretrained features).
    ``recalibrate_passes`` first re-estimates the encoder's BatchNorm statistics on that many augmented passes over
    the training frames (:func:`recalibrate_batchnorm`).
    """
    out = Path(out_dir)
    torch.manual_seed(seed)
    net, init_name = build(init, preset_name)
    config = net.config
    data = labelled_frames(sources, config, frames)
    if not data:
        raise ValueError(f"no labelled frames in {sources}")
    per_epoch = math.ceil(len(data) / batch_size)
    total = steps or epochs * per_epoch
    if not 0 <= probe_steps < total:
        raise ValueError(f"--probe-steps {probe_steps}: must lie in 0..{total - 1}, below the run's {total} steps")
    if probe_steps and freeze:
        raise ValueError("--probe-steps: with --freeze the backbone never trains; give one of the two")
    if recalibrate_passes and not resume:
        recalibrate_batchnorm(net.encoder, augmented_passes(net, data, recalibrate_passes, seed))
    _, all_labels, _ = voxelized(net, data, training=False)
    weights = class_weights(all_labels)
    if freeze:
        for p in net.encoder.parameters():
            p.requires_grad_(False)
    encoder = [p for p in net.encoder.parameters() if p.requires_grad]
    rest = [p for n, p in net.named_parameters() if not n.startswith("encoder.")]
    groups = [(rest, lr)] + ([(encoder, lr * backbone_lr_scale)] if encoder else [])
    opt = torch.optim.AdamW([{"params": ps} for ps, _ in groups], lr=lr, weight_decay=1e-2)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=[m for _, m in groups], total_steps=total, pct_start=0.1)
    run = {"task": TASK, "sources": [str(s) for s in sources], "frames": [f.origin for f in data], "init": init_name,
           "seed": seed, "freeze": freeze, "total_steps": total, "batch_size": batch_size, "lr": lr,
           "backbone_lr_scale": backbone_lr_scale, "keep_bn_stats": keep_bn_stats, "probe_steps": probe_steps,
           "recalibrate_passes": recalibrate_passes}
    start = 0
    last = out / "last.pth"
    if resume:
        ckpt = load_segmentation_checkpoint(last)
        # a key added after a checkpoint was written reads as its default
        written = {"keep_bn_stats": False, "probe_steps": 0, "recalibrate_passes": 0, **ckpt["run"]}
        mismatch = {k: (written.get(k), v) for k, v in run.items() if written.get(k) != v}
        if mismatch:
            raise ValueError(f"--resume: {last} was written by another run: {mismatch}")
        net.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        start = int(ckpt["step"])
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(out)
    (out / "config.yaml").write_text(config.to_yaml())
    metrics = open(out / "metrics.csv", "a" if resume else "w", newline="")
    writer = csv.writer(metrics)
    if not resume:
        writer.writerow(["step", "loss", "lr", "seconds"])

    def save(path: Path, step: int) -> None:
        save_atomic(model_checkpoint(net, optimizer=opt.state_dict(), scheduler=sched.state_dict(), step=step,
                                     run=run, class_weights=weights), path)

    bar = tqdm(total=total, initial=start, desc="segment train", unit="step", disable=not progress)
    for step in range(start, total):
        t0 = time.perf_counter()
        epoch, k = divmod(step, per_epoch)
        order = np.random.default_rng([seed, epoch]).permutation(len(data))
        batch = [data[i] for i in order[k * batch_size:(k + 1) * batch_size]]
        rng = np.random.default_rng([seed, epoch, k, 1])
        batch = [LabelledFrame(augment(f.points, rng), f.labels, f.origin) for f in batch]
        gen = torch.Generator().manual_seed(int(rng.integers(2 ** 62)))
        probing = step < probe_steps
        if probe_steps and step in (start, probe_steps):  # the run (or a resumed one) starts, or the phase ends
            for p in encoder:  # without a gradient AdamW leaves them, and their moments, untouched
                p.requires_grad_(not probing)
        net.train()
        if freeze or keep_bn_stats or probing:
            net.encoder.eval()
        vox, labels, _ = voxelized(net, batch, training=True, generator=gen)
        loss = segmentation_loss(net(vox.features, vox.coords, vox.batch_size), labels, weights)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        writer.writerow([step + 1, f"{loss.item():.6f}", f"{sched.get_last_lr()[0]:.3e}",
                         f"{time.perf_counter() - t0:.3f}"])
        bar.update(1)
        bar.set_postfix(loss=f"{loss.item():.3f}")
        if (step + 1) % per_epoch == 0 or step + 1 == total:
            metrics.flush()
            save(last, step + 1)
    bar.close()
    metrics.close()
    final = out / "final.pth"
    save(final, total)
    return final


def load_segmentation_checkpoint(path: str | Path) -> dict[str, Any]:
    """A segmentation checkpoint (weights only), checked to be one."""
    ckpt = load_checkpoint(path)
    if (ckpt.get("run") or {}).get("task") != TASK:
        raise CheckpointError(f"{path}: not a segmentation checkpoint (write one with occmae segment train)")
    return ckpt


def load_segmentation(path: str | Path) -> tuple[SegmentationNet, dict[str, Any]]:
    """(network in eval mode, checkpoint) of a segmentation checkpoint."""
    ckpt = load_segmentation_checkpoint(path)
    net = SegmentationNet(checkpoint_config(ckpt))
    net.load_state_dict(ckpt["model"])
    return net.eval(), ckpt

