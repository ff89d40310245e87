"""The pretraining loop: Adam one-cycle, gradient clipping, AMP on CUDA, DistributedDataParallel through
torchrun, atomic checkpoints with an exact resume, SIGINT/SIGTERM handling, tqdm, CSV and TensorBoard logs.

A global batch is ``world_size x accumulate x batch_size`` frames. Micro-batch ``a`` of rank ``r`` reads shard
``r * accumulate + a`` and masks with a generator seeded from (seed, epoch, step, shard), so the run's result
does not depend on how the global batch is split over processes.
"""
from __future__ import annotations

import csv
import logging
import os
import signal
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader
from tqdm import tqdm

from occmae_core.checkpoint import load_checkpoint, model_checkpoint, remove_stale_temporaries, save_atomic
from occmae_core.config import OccMAEConfig
from occmae_core.evaluation.masked import calibrate_threshold
from occmae_core.model.occmae import OccupancyMAE, recalibrate_batchnorm
from occmae_core.sources import expand_sources
from occmae_core.sources.health import usable_sources
from occmae_core.train.dataset import FrameStream, collate, count_frames, frames_left_out, steps_per_epoch

log = logging.getLogger(__name__)


@dataclass
class PretrainOptions:
    """Everything about a run that is not the model configuration."""

    sources: list[str]
    out_dir: Path
    topic: str | None = None
    epochs: int | None = None          # default: config.train.epochs
    batch_size: int | None = None      # per rank and micro-batch; default: config.train.batch_size
    accumulate: int = 1
    workers: int = 0
    shuffle_buffer: int = 16
    seed: int = 0
    checkpoint_every: int = 0          # steps; 0: only at the end of each epoch
    resume: bool = False
    device: str = "auto"
    progress: bool = True
    augment: bool = True
    skip_bad: bool = False             # damaged bags: use their readable frames instead of stopping
    recalibrate_frames: int = 32       # BatchNorm statistics (and the threshold) re-estimated on these at the end
    max_steps: int | None = None       # stop early (tests)


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _seed_of(*parts: int) -> int:
    h = 0
    for p in parts:
        h = (h * 1_000_003 + int(p)) % (2 ** 61 - 1)
    return h


class _Stop:
    """Records SIGINT / SIGTERM so that the loop can save a checkpoint and exit between steps."""

    def __init__(self) -> None:
        self.signal: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> "_Stop":
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[s] = signal.signal(s, self._handle)
            except ValueError:  # not the main thread
                pass
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        self.signal = signum

    def __exit__(self, *exc: object) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def make_optimizer(model: torch.nn.Module, config: OccMAEConfig, total_steps: int):
    """OpenPCDet's adam_onecycle: decoupled weight decay, one cycle of lr (div 10, 40 % warm-up) and momentum
    (0.95 -> 0.85); the decoder's shortcut in its own group at ``train.shortcut_lr_scale`` times the lr."""
    t = config.train
    named = list(model.named_parameters())
    groups = [([p for n, p in named if "shortcut." not in n], 1.0),
              ([p for n, p in named if "shortcut." in n], t.shortcut_lr_scale)]
    groups = [(params, scale) for params, scale in groups if params]
    # OneCycleLR sets each group's starting lr to its max_lr / div_factor
    opt = torch.optim.AdamW([{"params": params} for params, _ in groups], lr=t.lr / 10, betas=(0.95, 0.99),
                            weight_decay=t.weight_decay)
    max_lr = [t.lr * scale for _, scale in groups]
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=max_lr, total_steps=max(total_steps, 1), pct_start=0.4,
                                                div_factor=10.0, cycle_momentum=True, base_momentum=0.85,
                                                max_momentum=0.95)
    return opt, sched


def pretrain(config: OccMAEConfig, opts: PretrainOptions) -> Path:
    """Run (or resume) pretraining; returns the final checkpoint path (``out_dir/final.pth``)."""
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    device = _device(opts.device)
    if distributed and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    rank = dist.get_rank() if distributed else 0
    world = dist.get_world_size() if distributed else 1
    if device.type == "cuda" and distributed:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    out = Path(opts.out_dir)
    epochs = opts.epochs or config.train.epochs
    batch = opts.batch_size or config.train.batch_size
    # the run's own values, so that config.yaml and every checkpoint say what ran
    config = config.merged({"train": {"epochs": epochs, "batch_size": batch}})
    shards = world * opts.accumulate
    usable = usable_sources(expand_sources(opts.sources), opts.topic, opts.skip_bad, announce=rank == 0)
    sources = [str(p) for p in usable.paths]
    salvage = usable.salvage
    total = sum(count_frames(usable.paths, opts.topic, salvage))
    if total < shards:
        raise ValueError(f"{total} frames cannot give each of the {shards} ranks x accumulation slots one frame; "
                         "use fewer ranks or --accumulate")
    per_epoch = steps_per_epoch(total, shards, batch)
    left_out = frames_left_out(total, shards, batch)
    if left_out and rank == 0:
        msg = (f"each epoch trains on {total - left_out} of {total} frames: every one of the {shards} ranks x "
               f"accumulation slots must take the same {per_epoch} steps of at most {batch} frames, and the "
               f"smallest shard fills only those")
        log.warning(msg)
        print(msg)
    total_steps = epochs * per_epoch
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        for stale in remove_stale_temporaries(out):
            log.warning("removed %s, left by a checkpoint write that was killed", stale)
        (out / "config.yaml").write_text(config.to_yaml())

    torch.manual_seed(opts.seed)
    model = OccupancyMAE(config).to(device)
    opt, sched = make_optimizer(model, config, total_steps)
    start_epoch, start_step = 0, 0
    last = out / "last.pth"
    if opts.resume:
        if not last.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {last}")
        ckpt = load_checkpoint(last, device)
        _check_resumable(ckpt, config, world, opts.accumulate, batch, opts.seed, last)
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        start_epoch, start_step = int(ckpt["epoch"]), int(ckpt["step_in_epoch"])
        if start_step >= per_epoch:
            start_epoch, start_step = start_epoch + 1, 0
        log.info("resuming %s at epoch %d step %d", last, start_epoch, start_step)
    net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device] if device.type == "cuda" else None) \
        if distributed else model
    scaler = torch.amp.GradScaler("cuda", enabled=device.type == "cuda")
    autocast = (lambda: torch.autocast("cuda", dtype=torch.float16)) if device.type == "cuda" else nullcontext

    metrics_csv = out / "metrics.csv"
    writer = _tensorboard(out) if rank == 0 else None
    global_step = start_epoch * per_epoch + start_step

    def save(path: Path, epoch: int, step_in_epoch: int) -> None:
        if rank != 0:
            return
        save_atomic(model_checkpoint(
            model, optimizer=opt.state_dict(), scheduler=sched.state_dict(), epoch=epoch, step_in_epoch=step_in_epoch,
            global_step=global_step, rng={"torch": torch.get_rng_state()}, world_size=world,
            accumulate=opts.accumulate, batch_size=batch, seed=opts.seed, sources=sources, frames_per_epoch=total,
            steps_per_epoch=per_epoch), path)

    bar = tqdm(total=total_steps, initial=global_step, desc="pretrain", unit="step",
               disable=not opts.progress or rank != 0)
    stopped = None
    skipped: list[str] = []
    with _Stop() as stop:
        for epoch in range(start_epoch, epochs):
            skip = start_step * batch if epoch == start_epoch else 0
            loaders = [iter(DataLoader(FrameStream(sources, config, opts.topic, rank * opts.accumulate + a, shards,
                                                   opts.shuffle_buffer, opts.seed, epoch, opts.augment, skip=skip,
                                                   limit=(per_epoch - (skip // batch)) * batch, salvage=salvage),
                                       batch_size=batch, collate_fn=collate, num_workers=opts.workers))
                       for a in range(opts.accumulate)]
            first = start_step if epoch == start_epoch else 0
            for step in range(first, per_epoch):
                t0 = time.perf_counter()
                net.train()
                opt.zero_grad(set_to_none=True)
                logged: dict[str, float] = {}
                frames = 0
                bad: str | None = None
                for a, loader in enumerate(loaders):
                    samples = next(loader)
                    frames += len(samples)
                    shard = rank * opts.accumulate + a
                    gen = torch.Generator().manual_seed(_seed_of(opts.seed, epoch, step, shard))
                    sync = nullcontext() if (not distributed or a == opts.accumulate - 1) else net.no_sync()
                    with sync, autocast():
                        extra = [None if s.target is None else s.target.to(device) for s in samples]
                        res = net([s.points.to(device) for s in samples], gen,
                                  extra if any(e is not None for e in extra) else None)
                        loss = res.loss / opts.accumulate
                    if not torch.isfinite(res.loss):  # before backward: the weights are still the last good ones
                        bad = (f"loss {float(res.loss)} at epoch {epoch + 1}, step {step + 1} (global step "
                               f"{global_step + 1}), frames {', '.join(s.origin for s in samples)}")
                        break
                    scaler.scale(loss).backward()
                    for k, v in res.metrics.items():
                        logged[k] = logged.get(k, 0.0) + v / opts.accumulate
                if bad is not None:
                    if config.train.on_nan == "stop":
                        save(last, epoch, step)
                        raise FloatingPointError(f"non-finite {bad}; the last good weights are in {last} "
                                                 "(train.on_nan: skip leaves such steps out)")
                    skipped.append(bad)
                    log.warning("skipped a step with a non-finite %s", bad)
                    opt.zero_grad(set_to_none=True)
                    sched.step()
                    global_step += 1
                    bar.update(1)
                    continue
                scaler.unscale_(opt)
                grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), config.train.grad_clip))
                scaler.step(opt)
                scaler.update()
                sched.step()
                global_step += 1
                fps = world * frames / (time.perf_counter() - t0)
                if rank == 0:
                    row = {"global_step": global_step, "epoch": epoch, "step": step, "lr": sched.get_last_lr()[0],
                           "grad_norm": grad_norm, "frames": frames, "frames_per_s": fps, **logged}
                    _append_csv(metrics_csv, row)
                    if writer is not None:
                        for k, v in row.items():
                            if k not in ("global_step", "epoch", "step"):
                                writer.add_scalar(f"pretrain/{k}", v, global_step)
                bar.set_postfix(loss=f"{logged['loss']:.3f}", fps=f"{fps:.1f}")
                bar.update(1)
                if opts.checkpoint_every and global_step % opts.checkpoint_every == 0:
                    save(last, epoch, step + 1)
                if stop.signal is not None or (opts.max_steps is not None and global_step >= opts.max_steps):
                    stopped = stop.signal
                    save(last, epoch, step + 1)
                    break
            else:
                save(last, epoch, per_epoch)
                save(out / f"epoch_{epoch + 1}.pth", epoch, per_epoch)
                continue
            break
    bar.close()
    if writer is not None:
        writer.close()
    if skipped and rank == 0:
        print(f"skipped {len(skipped)} step(s) with a non-finite loss (train.on_nan: skip):")
        for line in skipped:
            print(f"  {line}")
    if stopped is not None:
        name = signal.Signals(stopped).name
        log.warning("%s: checkpoint saved to %s; continue with --resume", name, last)
        if rank == 0:
            print(f"interrupted by {name} at step {global_step}: checkpoint saved to {last}; continue with --resume")
        return last
    final = out / "final.pth"
    if rank == 0 and global_step >= total_steps:
        _recalibrate(model, config, opts, sources, batch, device, salvage)
        save_atomic(model_checkpoint(model, epoch=epochs, global_step=global_step, sources=sources), final)
    if distributed:
        dist.barrier()
    return final if global_step >= total_steps else last


def _recalibrate(model: OccupancyMAE, config: OccMAEConfig, opts: PretrainOptions, sources: list[str], batch: int,
                 device: torch.device, salvage: frozenset[str]) -> None:
    """BatchNorm statistics of the final weights (momentum 0.01 lags far behind a short run)."""
    if opts.recalibrate_frames <= 0:
        return
    stream = FrameStream(sources, config, opts.topic, 0, 1, opts.shuffle_buffer, opts.seed, 10_000, augment=False,
                         limit=opts.recalibrate_frames, salvage=salvage)
    batches = []
    for s in stream:
        batches.append([s.points.to(device)])
    recalibrate_batchnorm(model, batches, torch.Generator().manual_seed(opts.seed))
    # Focal loss keeps probabilities low: pick the masked-voxel F1-optimal threshold on (a few of) the same frames
    model.eval()
    threshold = calibrate_threshold(model, [b[0] for b in batches[:8]], opts.seed)
    model.config = model.config.merged({"train": {"threshold": threshold}})
    log.info("calibrated occupancy threshold %.3f (masked-voxel F1 on %d training frames)", threshold,
             min(8, len(batches)))


def _check_resumable(ckpt: dict, config: OccMAEConfig, world: int, accumulate: int, batch: int, seed: int,
                     path: Path) -> None:
    if ckpt["config"] != config.to_dict():
        diff = [k for k in config.to_dict() if ckpt["config"].get(k) != config.to_dict()[k]]
        raise ValueError(f"{path}: --resume with a different configuration (differs in: {', '.join(diff)})")
    was = (ckpt.get("world_size"), ckpt.get("accumulate"), ckpt.get("batch_size"), ckpt.get("seed"))
    if was[0] * was[1] * was[2] != world * accumulate * batch or was[3] != seed:
        raise ValueError(f"{path}: --resume needs the same global batch and seed (checkpoint: {was[0]} ranks x "
                         f"{was[1]} accumulate x {was[2]} frames, seed {was[3]}; now {world} x {accumulate} x "
                         f"{batch}, seed {seed})")


def _append_csv(path: Path, row: dict[str, Any]) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional: the CSV has the same numbers
        log.info("tensorboard not installed; metrics go to metrics.csv only")
        return None
    return SummaryWriter(str(out / "tensorboard"))
