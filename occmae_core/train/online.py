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
import signal
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from occmae_core.checkpoint import load_model, model_checkpoint, save_atomic
from occmae_core.evaluation.masked import BANDS, band_grid
from occmae_core.evaluation.masked import threshold_counts
from occmae_core.evaluation.online import Counts
from occmae_core.model.occmae import cumulative_batchnorm
from occmae_core.sources import expand_sources
from occmae_core.sources.dedup import DedupParams
from occmae_core.sources.health import usable_sources
from occmae_core.train.loop import StopOnSignal, TrainingInterrupted, deterministic_algorithms
from occmae_core.train.online_store import SampleSettings, build_store, drive_samples, store_summary
from occmae_core.truth import OccupancyTruth, voxel_hits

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
                 carve_beyond: float | None = None, dedup: DedupParams | None = None, workers: int = 1,
                 calibration_frames: int = 400, checkpoint_every: int = 500, resume: bool = False) -> Path:
    """Train ``checkpoint``'s decoder for the online task on ``sources`` (drives with poses); writes
    ``out_dir/online.pth`` (atomically) and returns its path. ``target``: "sweeps" (the multi-sweep truth) or
    "scene" (simulated drives only: the scene's exact occupancy where the sweeps made space known).
    ``carve_beyond``: the node's default carving range in metres (infinity: never); None: chosen on ``sources``
    (:func:`calibrate_carving`). A damaged bag stops it before any training unless ``skip_bad`` (then its readable
    frames are used).

    At a fleet's scale: the samples (each kept frame's points and truth) are built once under ``out_dir/samples``
    by ``workers`` processes (:mod:`~occmae_core.train.online_store`); near-duplicate frames are left out
    (``dedup``, default on); the threshold and carving range are calibrated on at most ``calibration_frames``
    frames (drawn with ``seed``); every ``checkpoint_every`` steps and on SIGINT / SIGTERM the run's state goes to
    ``out_dir/last_online.pth`` (then :class:`~occmae_core.train.loop.TrainingInterrupted`); ``resume``
    continues from it with the same arguments, to the same weights as a run never stopped."""
    if target not in TARGETS:
        raise ValueError(f"target {target!r}; choose one of {', '.join(TARGETS)}")
    dedup = dedup or DedupParams()
    torch.manual_seed(seed)
    model, ckpt = load_model(checkpoint)
    config = model.config
    voxel = config.voxel
    out = Path(out_dir)
    last = out / "last_online.pth"
    run = {"init": str(checkpoint), "sources": [str(s) for s in sources], "epochs": epochs, "lr": lr,
           "window": window, "min_sweeps": min_sweeps, "dropout": dropout, "seed": seed, "target": target,
           "carve_beyond": carve_beyond, "dedup": dedup.to_dict(), "calibration_frames": calibration_frames,
           "poses": poses, "topic": topic}
    state = _resume_state(last, run) if resume else None
    usable = usable_sources(expand_sources(sources), topic, skip_bad, announce=True)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    settings = SampleSettings(window, min_sweeps, target, poses, topic, dedup)
    samples = build_store(out / "samples", usable.paths, config, settings, usable.salvage, workers, progress)
    log.info("samples of %d frames ready in %.1f s", len(samples), time.perf_counter() - t0)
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
    start = 0  # steps done: epoch = start // len(samples), position in its order = start % len(samples)
    if state is not None:
        if state["samples"] != len(samples):
            raise ValueError(f"--resume: {last} was written over {state['samples']} samples; these sources give "
                             f"{len(samples)}")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        start = int(state["step"])
        log.info("resumed %s at step %d of %d", last, start, steps)
    nz = voxel.grid_size[2]
    bar = tqdm(total=steps, initial=start, desc="online stage", unit="step", disable=not progress)

    def save_state(step: int) -> None:
        save_atomic({"format": "occmae-online-state", "run": run, "samples": len(samples), "step": step,
                     "model": model.state_dict(), "optimizer": opt.state_dict(),
                     "scheduler": sched.state_dict()}, last)

    with StopOnSignal() as stop, deterministic_algorithms():
        for step in range(start, steps):
            if stop.signal is not None:
                save_state(step)
                bar.close()
                name = signal.Signals(stop.signal).name
                print(f"interrupted by {name} at step {step}: state saved to {last}; continue with --resume")
                raise TrainingInterrupted(name, step, last)
            epoch, position = divmod(step, len(samples))
            # each epoch's order and each step's dropout follow from (seed, epoch[, position]) alone: a resumed
            # run draws what the unbroken one drew
            order = _epoch_order(seed, epoch, len(samples))
            points, truth, origin = samples[int(order[position])]
            pts = _drop_points(points, np.random.default_rng([seed, epoch, position]), dropout)
            if step > start and checkpoint_every > 0 and step % checkpoint_every == 0:
                save_state(step)
            model.train()
            model.encoder.eval()  # frozen: BatchNorm keeps the pretrained statistics
            with torch.no_grad():
                voxels = model.visible_voxels([pts], training=False, ratios=(0.0,))
                if len(voxels.coords) == 0:
                    bar.update(1)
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
    save_state(steps)
    calibration = _calibration_subset(len(samples), calibration_frames, seed)
    if model.sparse:
        recalibrate_decoder(model, samples, calibration)
    model.eval()
    threshold = iou_optimal_threshold(model, samples, calibration)
    if carve_beyond is None:
        carve = calibrate_carving(model, samples, calibration, threshold)
    else:
        carve = None if math.isinf(carve_beyond) else float(carve_beyond)
    model.config = config.merged({"train": {"online_threshold": threshold, "online_carve_beyond": carve}})
    log.info("online threshold %.3f (IoU-optimal on %d training frames); own free space carved beyond %s",
             threshold, len(calibration), "no range" if carve is None else f"{carve:g} m")
    path = out / "online.pth"
    summary = store_summary(out / "samples")
    save_atomic(model_checkpoint(model, online={**run, "frames": len(samples), "frames_read": summary["frames"],
                                                "skipped_duplicates": summary["skipped_duplicates"],
                                                "calibrated_on": len(calibration)},
                                 sources=ckpt.get("sources")), path)
    (out / "config.yaml").write_text(model.config.to_yaml())
    return path


def _epoch_order(seed: int, epoch: int, n: int) -> np.ndarray:
    return np.random.default_rng([seed, epoch]).permutation(n)


def _calibration_subset(n: int, most: int, seed: int) -> list[int]:
    """All of ``n`` samples when they are at most ``most``, else ``most`` of them drawn with ``seed``, in order."""
    if n <= most:
        return list(range(n))
    return sorted(int(i) for i in np.random.default_rng([seed, 0xCA1]).choice(n, most, replace=False))


def _resume_state(last: Path, run: dict) -> dict:
    """The state in ``last``, checked against this run's arguments (ValueError naming the first that differs)."""
    if not last.is_file():
        raise ValueError(f"--resume: {last} does not exist (nothing to continue; start without --resume)")
    state = torch.load(last, map_location="cpu", weights_only=True)
    if state.get("format") != "occmae-online-state":
        raise ValueError(f"--resume: {last} is not an online-stage state file")
    for k, v in run.items():
        if state["run"].get(k) != v:
            raise ValueError(f"--resume: {last} was written with {k}={state['run'].get(k)!r}, this run has {v!r}; "
                             "resume with the same arguments")
    return state


def online_samples(groups: dict[str, list], config, window: int, min_sweeps: int, target: str = "sweeps",
                   progress: bool = False) -> list[tuple[torch.Tensor, "OccupancyTruth", str]]:
    """(point features (N, C), ground truth, frame name) of every frame of ``groups`` (drive -> its frames,
    as :func:`~occmae_core.sources.frames_by_drive` gives them), in memory, near-duplicates too: the multi-sweep
    truth, or for ``target="scene"`` the simulated scene's exact occupancy over the voxels it makes known
    (ValueError for a recorded drive). Training goes through :func:`~occmae_core.train.online_store.build_store`."""
    settings = SampleSettings(window, min_sweeps, target, "given", None, DedupParams(enabled=False))
    return [(torch.from_numpy(points), truth, str(frames[t].origin))
            for path, frames in tqdm(groups.items(), desc="ground truth", unit="drive", disable=not progress)
            for t, points, truth in drive_samples(path, frames, config, settings)]


@torch.no_grad()
def recalibrate_decoder(model, samples, indices: list[int]) -> None:
    """The sparse decoder's BatchNorm statistics as the plain average over ``samples[i]`` for ``indices``, with
    the final weights (a few hundred steps leave momentum-averaged statistics behind the weights); the encoder
    stays in eval mode, as in the online stage."""
    model.eval()
    with cumulative_batchnorm(model.decoder):
        for i in indices:
            points, truth, _ = samples[i]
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


def _node_probabilities(model, samples, indices: list[int]):
    """(points, truth, [nz, ny, nx] probabilities of the node's output: input voxels kept, nothing carved) for
    ``samples[i]``, one ``i`` of ``indices`` at a time: what the threshold and the carving range are calibrated
    on (held one frame at a time: a fleet's probabilities do not fit in memory)."""
    from occmae_core.online import OnlinePredictor

    predictor = OnlinePredictor(model)
    for i in indices:
        points, truth, _ = samples[i]
        yield points, truth, torch.sigmoid(predictor.occupancy_logits(points.numpy()))


@torch.no_grad()
def iou_optimal_threshold(model, samples, indices: list[int], bins: int = 200) -> float:
    """The node's threshold: the probability (to 1/``bins``) with the highest IoU over the known voxels of
    ``samples[i]`` for ``indices``, pooled."""
    tp = fp = fn = torch.zeros(bins, dtype=torch.float64)
    for _, truth, prob in _node_probabilities(model, samples, indices):
        known = truth.known
        a, b, c = threshold_counts([prob[known]], [truth.occupied[known]], bins)
        tp, fp, fn = tp + a, fp + b, fn + c
    return float(torch.argmax(tp / (tp + fp + fn).clamp(min=1))) / bins


@torch.no_grad()
def calibrate_carving(model, samples, indices: list[int], threshold: float) -> float | None:
    """``train.online_carve_beyond`` from ``samples[i]`` for ``indices`` and the node's output at ``threshold``:
    see :func:`choose_carve_beyond`. Each band is scored with the node's output as it is and with every voxel of
    the band that its own sweep's rays crossed carved (:meth:`~occmae_core.online.OnlinePredictor.carved`)."""
    from occmae_core.online import OnlinePredictor

    voxel = model.config.voxel
    nx, ny, nz = voxel.grid_size
    bands = band_grid(voxel, (nz, ny, nx))
    carving = OnlinePredictor(model, threshold=threshold, carve_beyond=0.0)
    kept = [Counts() for _ in BANDS]
    carved = [Counts() for _ in BANDS]
    for points, truth, prob in _node_probabilities(model, samples, indices):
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
