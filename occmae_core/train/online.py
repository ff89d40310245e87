"""The online objective: a second stage after masked pretraining that trains the decoder for what the node does.

The node encodes the whole sweep (nothing masked) and publishes the input's own voxels plus the decoder's
completion. Masked pretraining never shows the decoder an unmasked sweep, so run online its "fill in what was
hidden" fires everywhere (3-10x the true count on real drives). This stage keeps the masked-pretrained encoder
frozen (its BatchNorm statistics too) and trains the decoder and its shortcut (at ``train.shortcut_lr_scale``
times the learning rate, as in pretraining) on:

    input   the whole sweep; optionally a random 0-``dropout`` share of its points removed (default none:
            measured on held-out real drives, dropout 0.3 changed IoU by 0.001, and it teaches that the
            neighbours of returns are occupied, which an unmasked sweep never shows)
    target  the multi-sweep ground truth (:func:`~occmae_core.truth.fused_truth`): occupied and known free;
            or, with ``target="scene"`` on simulated drives, the scene's exact occupancy over the voxels that
            truth makes known (:func:`~occmae_core.truth.scene_target`)
    loss    binary cross-entropy, mean over the known voxels that are not input voxels (those are published as
            observed whatever the decoder says; unknown voxels are left out). Plain cross-entropy, not focal:
            its minimum is the calibrated probability, which is what a planner reads.

At the end the node's threshold (``train.online_threshold``) is set IoU-optimal on the training drives, and then
the range beyond which the node carves its own sweep's free space (``train.online_carve_beyond``): the lower edge
of the nearest range band from which carving raises IoU in that band and in every band beyond it, on the same
drives (:func:`choose_carve_beyond`).
"""
from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from occmae_core.checkpoint import load_model, model_checkpoint, save_atomic
from occmae_core.evaluation.masked import BANDS, band_grid
from occmae_core.evaluation.online import Counts, best_iou_threshold
from occmae_core.features import point_features
from occmae_core.model.occmae import cumulative_batchnorm
from occmae_core.simulate import simulation_of
from occmae_core.sources import expand_sources, frames_by_drive
from occmae_core.sources.health import usable_sources
from occmae_core.truth import OccupancyTruth, fused_truth, scene_target, scene_truth, voxel_hits

log = logging.getLogger(__name__)
#: What ``train_online(target=...)`` accepts.
TARGETS = ("sweeps", "scene")


def _drop_points(points: torch.Tensor, rng: np.random.Generator, dropout: float) -> torch.Tensor:
    if dropout <= 0:
        return points
    share = rng.uniform(0.0, dropout)
    keep = torch.from_numpy(rng.random(len(points)) >= share)
    return points[keep]


def train_online(checkpoint: str, sources: list[str], out_dir: str | Path, epochs: int = 4, lr: float = 1e-3,
                 window: int = 5, min_sweeps: int = 2, dropout: float = 0.0, seed: int = 0, topic: str | None = None,
                 poses: str = "given", progress: bool = True, skip_bad: bool = False, target: str = "sweeps",
                 carve_beyond: float | None = None) -> Path:
    """Train ``checkpoint``'s decoder for the online task on ``sources`` (drives with poses); writes
    ``out_dir/online.pth`` (atomically) and returns its path. ``target``: "sweeps" (the multi-sweep truth) or
    "scene" (simulated drives only: the scene's exact occupancy where the sweeps made space known).
    ``carve_beyond``: the node's default carving range in metres (infinity: never); None: chosen on ``sources``
    (:func:`calibrate_carving`). A damaged bag stops it before any training unless ``skip_bad`` (then its readable
    frames are used)."""
    if target not in TARGETS:
        raise ValueError(f"target {target!r}; choose one of {', '.join(TARGETS)}")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model, ckpt = load_model(checkpoint)
    config = model.config
    voxel = config.voxel
    usable = usable_sources(expand_sources(sources), topic, skip_bad, announce=True)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    groups = frames_by_drive(usable.paths, topic, list(config.features.extra), poses, usable.salvage)
    t0 = time.perf_counter()
    samples = online_samples(groups, config, window, min_sweeps, target, progress)
    log.info("ground truth of %d frames in %.1f s", len(samples), time.perf_counter() - t0)
    if not samples:
        raise ValueError(f"no frames in {sources}")
    for p in model.encoder.parameters():
        p.requires_grad_(False)
    params = [p for n, p in model.named_parameters() if not n.startswith("encoder.")]
    # the shortcut's 27 weights per band start at 2 logits per visible neighbour: at the decoder's rate Adam moves
    # them by about lr per step, far too little to undo "every neighbour of a return is occupied" (pretraining's
    # reason for train.shortcut_lr_scale, used here too)
    shortcut = [p for n, p in model.named_parameters() if n.startswith("shortcut.")]
    rest = [p for n, p in model.named_parameters() if n.startswith("decoder.")]
    groups = [{"params": rest, "lr": lr}] + ([{"params": shortcut, "lr": lr * config.train.shortcut_lr_scale}]
                                            if shortcut else [])
    opt = torch.optim.AdamW(groups, weight_decay=0.01)
    steps = epochs * len(samples)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(steps, 1))
    nz = voxel.grid_size[2]
    bar = tqdm(total=steps, desc="online stage", unit="step", disable=not progress)
    for epoch in range(epochs):
        for i in rng.permutation(len(samples)):
            points, truth, origin = samples[i]
            pts = _drop_points(points, rng, dropout)
            model.train()
            model.encoder.eval()  # frozen: BatchNorm keeps the pretrained statistics
            with torch.no_grad():
                voxels = model.visible_voxels([pts], training=False, ratios=(0.0,))
                if len(voxels.coords) == 0:
                    continue
                encoded, multi = model.encode(voxels)
            observed = voxel_hits(pts, voxel)
            if model.sparse:
                loss = sparse_online_loss(model, encoded, multi, truth, observed)
            else:
                logits = model.decode(encoded, multi)[0, :nz]
                weight = (truth.known & ~observed).float()
                loss = (F.binary_cross_entropy_with_logits(logits, truth.occupied.float(), reduction="none")
                        * weight).sum() / weight.sum().clamp(min=1.0)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"online stage: loss {float(loss.detach())} at epoch {epoch + 1}, "
                                         f"frame {origin}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, config.train.grad_clip)
            opt.step()
            sched.step()
            bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
            bar.update(1)
    bar.close()
    if model.sparse:
        recalibrate_decoder(model, samples)
    model.eval()
    probs = node_probabilities(model, samples)
    threshold = best_iou_threshold(probs, [truth for _, truth, _ in samples])
    if carve_beyond is None:
        carve = calibrate_carving(model, samples, probs, threshold)
    else:
        carve = None if math.isinf(carve_beyond) else float(carve_beyond)
    model.config = config.merged({"train": {"online_threshold": threshold, "online_carve_beyond": carve}})
    log.info("online threshold %.3f (IoU-optimal on %d training frames); own free space carved beyond %s",
             threshold, len(samples), "no range" if carve is None else f"{carve:g} m")
    path = out / "online.pth"
    save_atomic(model_checkpoint(model, online={"init": str(checkpoint), "sources": [str(s) for s in sources],
                                                "epochs": epochs, "lr": lr, "window": window,
                                                "min_sweeps": min_sweeps, "dropout": dropout, "seed": seed,
                                                "target": target, "carve_beyond": carve_beyond,
                                                "frames": len(samples)},
                                 sources=ckpt.get("sources")), path)
    (out / "config.yaml").write_text(model.config.to_yaml())
    return path


def online_samples(groups: dict[str, list], config, window: int, min_sweeps: int, target: str = "sweeps",
                   progress: bool = False) -> list[tuple[torch.Tensor, "OccupancyTruth", str]]:
    """(point features (N, C), ground truth, frame name) of every frame of ``groups`` (drive -> its frames,
    as :func:`~occmae_core.sources.frames_by_drive` gives them): the multi-sweep truth, or for ``target="scene"``
    the simulated scene's exact occupancy over the voxels it makes known (ValueError for a recorded drive)."""
    voxel = config.voxel
    samples = []
    for path, frames in tqdm(groups.items(), desc="ground truth", unit="drive", disable=not progress):
        sim = simulation_of(path) if target == "scene" else None
        if target == "scene" and sim is None:
            raise ValueError(f"target scene: {path} is not a simulated drive (its metadata.yaml names no "
                             "simulation); use target sweeps for recorded drives")
        for t, f in enumerate(frames):
            truth = fused_truth(frames, t, voxel, window, min_sweeps)
            if sim is not None:
                truth = scene_target(scene_truth(sim, f.origin.index, voxel), truth)
            samples.append((torch.from_numpy(point_features(f, config.features)), truth, str(f.origin)))
    return samples


@torch.no_grad()
def recalibrate_decoder(model, samples: list) -> None:
    """The sparse decoder's BatchNorm statistics as the plain average over the training frames, with the final
    weights (a few hundred steps leave momentum-averaged statistics behind the weights); the encoder stays in
    eval mode, as in the online stage."""
    model.eval()
    with cumulative_batchnorm(model.decoder):
        for points, truth, _ in samples:
            voxels = model.visible_voxels([points], training=False, ratios=(0.0,))
            if len(voxels.coords):
                model.sparse_stages(*model.encode(voxels), F.pad(torch.nonzero(truth.occupied), (1, 0)))
    model.eval()


def sparse_online_loss(model, encoded, multi, truth, observed: torch.Tensor) -> torch.Tensor:
    """The online loss for the sparse decoder, at every level: binary cross-entropy of each level's proposals
    against the truth's occupied voxels pooled to the level (true occupied cells always kept, as in
    pretraining), over the known cells (a cell is known when any of its voxels is); at full resolution over the
    known voxels that are not input voxels, as for the dense decoder."""
    stages, _ = model.sparse_stages(encoded, multi, F.pad(torch.nonzero(truth.occupied), (1, 0)))
    known = F.pad(truth.known, (0, 0, 0, 0, 0, model.config.voxel.sparse_shape[0] - truth.known.shape[0]))
    support = (known & ~F.pad(observed, (0, 0, 0, 0, 0, known.shape[0] - observed.shape[0]))).float()
    grids = [known.float()]
    for _ in range(3):  # the encoder's levels halve every axis, rounding up
        grids.append(F.max_pool3d(grids[-1][None, None], 2, stride=2, ceil_mode=True)[0, 0])
    total = torch.zeros(())
    for s in stages:
        c = s.coords
        grid = support if s.level == 0 else grids[s.level]
        weight = grid[c[:, 1], c[:, 2], c[:, 3]]
        bce = F.binary_cross_entropy_with_logits(s.logits, s.true.float(), reduction="none")
        total = total + (bce * weight).sum() / weight.sum().clamp(min=1.0)
    return total


@torch.no_grad()
def node_probabilities(model, samples: list) -> list[torch.Tensor]:
    """[nz, ny, nx] probabilities of the node's output (input voxels kept, nothing carved) for each of
    ``samples``: what the threshold and the carving range are calibrated on."""
    from occmae_core.online import OnlinePredictor

    predictor = OnlinePredictor(model)
    return [torch.sigmoid(predictor.occupancy_logits(points.numpy())) for points, _, _ in samples]


@torch.no_grad()
def calibrate_carving(model, samples: list, probs: list[torch.Tensor], threshold: float) -> float | None:
    """``train.online_carve_beyond`` from ``samples`` and the node's probabilities for them
    (:func:`node_probabilities`) at ``threshold``: see :func:`choose_carve_beyond`. Each band is scored with the
    node's output as it is and with every voxel of the band that its own sweep's rays crossed carved
    (:meth:`~occmae_core.online.OnlinePredictor.carved`)."""
    from occmae_core.online import OnlinePredictor

    voxel = model.config.voxel
    nx, ny, nz = voxel.grid_size
    bands = band_grid(voxel, (nz, ny, nx))
    carving = OnlinePredictor(model, threshold=threshold, carve_beyond=0.0)
    kept = [Counts() for _ in BANDS]
    carved = [Counts() for _ in BANDS]
    for (points, truth, _), prob in zip(samples, probs):
        pred = prob >= threshold
        free = carving.carved(carving.in_range(points.numpy()))
        after = pred & ~free if free is not None else pred
        for k in range(len(BANDS)):
            sel = truth.known & (bands == k)
            kept[k].add(pred[sel], truth.occupied[sel])
            carved[k].add(after[sel], truth.occupied[sel])
    return choose_carve_beyond([c.metrics()["iou"] for c in kept], [c.metrics()["iou"] for c in carved])


def choose_carve_beyond(iou_kept: list[float], iou_carved: list[float]) -> float | None:
    """The lower edge (m) of the nearest of ``BANDS`` from which carving raises IoU in that band and in every
    band beyond it (``iou_kept`` / ``iou_carved``: per band, without and with carving); None when carving does
    not raise the farthest band's. One range rather than a choice per band: the node carves everything beyond it,
    and a band nearer than a band that carving harms is left alone too."""
    start = None
    for k in reversed(range(len(BANDS))):
        if iou_carved[k] <= iou_kept[k]:
            break
        start = BANDS[k][1]
    return start
