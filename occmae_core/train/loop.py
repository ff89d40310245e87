"""The pretraining loop: Adam one-cycle, gradient clipping, AMP on CUDA, DistributedDataParallel through
torchrun, atomic checkpoints with an exact resume, SIGINT/SIGTERM handling, tqdm, CSV and TensorBoard logs.

A global batch is ``world_size x accumulate x batch_size`` frames. Micro-batch ``a`` of rank ``r`` reads shard
``r * accumulate + a`` and masks with a generator seeded from (seed, epoch, step, shard), so the run's result
does not depend on how the global batch is split over processes.

Rank 0 alone looks at the sources (:mod:`occmae_core.sources.index`) and sends the index to the other ranks.
Before every step the ranks agree (one all-reduce) on whether any process of any node was signalled or ran out
of readable frames; a signal anywhere stops every rank at the same step, rank 0 writes the one checkpoint, and
every rank raises :class:`TrainingInterrupted` (the command exits with :data:`EXIT_INTERRUPTED`).
"""
from __future__ import annotations

import csv
import json
import logging
import os
import signal
import time
import contextlib
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader
from tqdm import tqdm

from occmae_core.checkpoint import load_checkpoint, model_checkpoint, remove_stale_temporaries, save_atomic
from occmae_core.config import OccMAEConfig
from occmae_core.evaluation.masked import calibrate_threshold
from occmae_core.model.occmae import OccupancyMAE, recalibrate_batchnorm
from occmae_core.sources import SourceError, expand_sources
from occmae_core.sources.dedup import DedupParams
from occmae_core.sources.health import BagHealth, UsableSources
from occmae_core.sources.index import IndexedSource, default_cache, entries_from_json, entries_to_json, \
    index_key, index_sources, write_index
from occmae_core.train.corpus import Corpus, Sampling, build_corpus, sampling_dict
from occmae_core.train.dataset import FrameStream, collate, frames_left_out, steps_per_epoch

log = logging.getLogger(__name__)

#: exit status of ``occmae pretrain`` on every rank of a run stopped by SIGINT or SIGTERM (EX_TEMPFAIL: the
#: checkpoint is whole; continue with --resume); a finished run exits 0, bad input 2
EXIT_INTERRUPTED = 75


class TrainingInterrupted(Exception):
    """A run stopped by a signal between two steps; ``checkpoint`` is the one rank 0 wrote."""

    def __init__(self, signal_name: str, step: int, checkpoint: Path):
        super().__init__(f"interrupted by {signal_name} at step {step}: checkpoint {checkpoint}")
        self.signal_name, self.step, self.checkpoint = signal_name, step, checkpoint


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
    dedup: DedupParams = DedupParams()  # near-duplicate frames skipped (occmae_core.sources.dedup)
    sampling: Sampling = Sampling()    # every N-th, a kept fraction, a cap
    interleave: int = 8                # sources each data-loader role reads at once
    index_cache: Path | None = None    # shared source index; default ~/.cache/occmae/sources.json
    index_workers: int | None = None   # processes for the first look at the sources (default: the cores)


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _seed_of(*parts: int) -> int:
    h = 0
    for p in parts:
        h = (h * 1_000_003 + int(p)) % (2 ** 61 - 1)
    return h


class StopOnSignal:
    """Records SIGINT / SIGTERM so that the loop can save a checkpoint and exit between steps."""

    def __init__(self) -> None:
        self.signal: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> "StopOnSignal":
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


@contextlib.contextmanager
def deterministic_algorithms() -> Iterator[None]:
    """Torch's deterministic kernels for the length of a training run (the caller's setting restored after). On
    the CPU the backward of indexing (the shortcut's per-band weights) otherwise sums in whatever order the
    threads finish: two runs of one seed differed in the third step's gradient norm's 8th digit and by up to 5.6
    in a weight after 40 steps. Ops without a deterministic kernel warn instead of failing."""
    enabled = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(enabled, warn_only=warn_only)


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
    workers = max(1, opts.workers)
    corpus = _corpus(opts, rank, distributed, out)
    total = corpus.total
    sources = [s.path for s in corpus.sources]
    if total < shards * workers:
        raise ValueError(f"{total} frames cannot give each of the {shards} ranks x accumulation slots x {workers} "
                         "data-loader workers one frame; use fewer ranks, --accumulate or --workers")
    per_epoch = workers * steps_per_epoch(total, shards * workers, batch)
    left_out = frames_left_out(total, shards * workers, batch)
    if left_out and rank == 0:
        msg = (f"each epoch trains on {total - left_out} of {total} frames: every one of the {shards} ranks x "
               f"accumulation slots x {workers} workers must take the same number of batches of at most {batch} "
               "frames, and the smallest share fills only those")
        log.warning(msg)
        print(msg)
    total_steps = epochs * per_epoch
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        for stale in remove_stale_temporaries(out):
            log.warning("removed %s, left by a checkpoint write that was killed", stale)
        (out / "config.yaml").write_text(config.to_yaml())
        data = {**corpus.report(), "frames_per_epoch": total - left_out, "steps_per_epoch": per_epoch,
                "dedup": opts.dedup.to_dict(), "sampling": sampling_dict(opts.sampling), "seed": opts.seed}
        (out / "data.json").write_text(_one_source_a_line(data))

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
        _check_same_data(ckpt, corpus, opts.workers, last)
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

    run_index = out / "index.json"
    index_written = False

    def save(path: Path, epoch: int, step_in_epoch: int) -> None:
        nonlocal index_written
        if rank != 0:
            return
        if not index_written:  # the run's own index, for its resume, with its first checkpoint (off the start)
            write_index(run_index, {index_key(x.path, opts.topic): x.to_dict() for x in corpus.sources})
            index_written = True
        save_atomic(model_checkpoint(
            model, optimizer=opt.state_dict(), scheduler=sched.state_dict(), epoch=epoch, step_in_epoch=step_in_epoch,
            global_step=global_step, rng={"torch": torch.get_rng_state()}, world_size=world,
            accumulate=opts.accumulate, batch_size=batch, seed=opts.seed, sources=sources, frames_per_epoch=total,
            steps_per_epoch=per_epoch, workers=opts.workers, corpus=corpus.fingerprint()), path)

    bar = tqdm(total=total_steps, initial=global_step, desc="pretrain", unit="step",
               disable=not opts.progress or rank != 0)
    stopped: int | None = None
    finished = False
    skipped: list[str] = []
    with StopOnSignal() as stop, deterministic_algorithms():
        loaders = [_loader(FrameStream(corpus, config, opts.topic, rank * opts.accumulate + a, shards,
                                       opts.shuffle_buffer, opts.seed, start_epoch, opts.augment, batch_size=batch,
                                       start_step=start_step, interleave=opts.interleave,
                                       role_offset=start_step % workers, skip_bad=opts.skip_bad),
                           batch, opts.workers)
                   for a in range(opts.accumulate)]
        try:
            for epoch in range(start_epoch, epochs):
                iters = [iter(lo) for lo in loaders]
                first = start_step if epoch == start_epoch else 0
                epoch_done = False
                for step in range(first, per_epoch):
                    t0 = time.perf_counter()
                    batches = [next(it, None) for it in iters]
                    signum, short = _agree(stop.signal or 0, any(b is None for b in batches), distributed)
                    if signum:
                        stopped = signum
                        save(last, epoch, step)
                        break
                    if short:  # a damaged bag gave fewer frames than indexed (--skip-bad): on to the next epoch
                        msg = (f"epoch {epoch + 1} ended at step {step} of {per_epoch}: a damaged source gave "
                               "fewer frames than its index says (--skip-bad)")
                        log.warning(msg)
                        if rank == 0:
                            print(msg)
                        global_step += per_epoch - step
                        bar.update(per_epoch - step)
                        epoch_done = True
                        break
                    net.train()
                    opt.zero_grad(set_to_none=True)
                    logged: dict[str, float] = {}
                    frames = 0
                    bad: str | None = None
                    for a, samples in enumerate(batches):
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
                        row = {"global_step": global_step, "epoch": epoch, "step": step,
                               "lr": sched.get_last_lr()[0], "grad_norm": grad_norm, "frames": frames,
                               "frames_per_s": fps, **logged}
                        _append_csv(metrics_csv, row)
                        if writer is not None:
                            for k, v in row.items():
                                if k not in ("global_step", "epoch", "step"):
                                    writer.add_scalar(f"pretrain/{k}", v, global_step)
                    bar.set_postfix(loss=f"{logged['loss']:.3f}", fps=f"{fps:.1f}")
                    bar.update(1)
                    if opts.checkpoint_every and global_step % opts.checkpoint_every == 0:
                        save(last, epoch, step + 1)
                    if opts.max_steps is not None and global_step >= opts.max_steps:
                        save(last, epoch, step + 1)
                        break
                else:
                    epoch_done = True
                if epoch_done:
                    save(last, epoch, per_epoch)
                    save(out / f"epoch_{epoch + 1}.pth", epoch, per_epoch)
                    continue
                break
            else:
                finished = True
        finally:
            for lo in loaders:  # the workers go before the signal handlers do (they pass signals to this process)
                _close(lo)
    bar.close()
    if writer is not None:
        writer.close()
    if skipped and rank == 0:
        print(f"skipped {len(skipped)} step(s) with a non-finite loss (train.on_nan: skip):")
        for line in skipped:
            print(f"  {line}")
    if stopped is not None:
        name = signal.Signals(stopped).name
        if distributed:
            dist.barrier()  # no rank leaves before rank 0's checkpoint is whole
        if rank == 0:
            print(f"interrupted by {name} at step {global_step}: checkpoint saved to {last}; continue with --resume")
        else:
            log.warning("rank %d: stopped by %s at step %d; rank 0 wrote the checkpoint", rank, name, global_step)
        raise TrainingInterrupted(name, global_step, last)
    final = out / "final.pth"
    done = finished and global_step >= total_steps
    if rank == 0 and done:
        _recalibrate(model, config, opts, corpus, batch, device)
        save_atomic(model_checkpoint(model, epoch=epochs, global_step=global_step, sources=sources), final)
    if distributed:
        dist.barrier()
    return final if done else last


def _corpus(opts: PretrainOptions, rank: int, distributed: bool, out: Path) -> Corpus:
    """The run's corpus: rank 0 indexes the sources (from ``out/index.json`` and the shared cache where they
    match, else by one look) and sends the index to every other rank; damaged bags stop the run unless
    ``skip_bad``."""
    text, error = "", ""
    found: list[IndexedSource] = []
    if rank == 0:
        try:
            paths = expand_sources(opts.sources)
            found, report = index_sources(paths, opts.topic, opts.dedup, run_index=out / "index.json",
                                          cache=opts.index_cache or default_cache(), workers=opts.index_workers,
                                          progress=opts.progress)
            log.info("source index: %d sources from the index, %d read (%.1f s)", report.from_index, report.probed,
                     report.seconds)
            found = _usable(found, opts.skip_bad)
            text = entries_to_json(found) if distributed else ""
        except (SourceError, OSError, ValueError, RuntimeError) as exc:
            if not distributed:
                raise
            error = f"{type(exc).__name__}\t{exc}"
    if distributed:
        payload = [text or ("\0" + error)]
        dist.broadcast_object_list(payload, src=0)
        text = payload[0]
        if text.startswith("\0"):
            msg = text[1:].partition("\t")[2]
            if rank == 0:
                raise SourceError(msg)
            raise SourceError(f"rank 0 could not index the sources: {msg}")
    if rank != 0:
        found = entries_from_json(text)
    return build_corpus([s for s in found if s.frames > 0], opts.sampling, opts.seed)


def _usable(found: list[IndexedSource], skip_bad: bool) -> list[IndexedSource]:
    """``found`` if no bag is damaged; with ``skip_bad``, the damaged ones too (reported); else an error that
    names every damaged bag and what is readable of it."""
    damaged = [BagHealth(s.path, s.topic, s.declared, s.frames, s.problems, s.notes) for s in found if s.problems]
    if damaged and not skip_bad:
        raise SourceError(f"{len(damaged)} damaged source(s), nothing was trained or scored: "
                          + " | ".join(h.describe() for h in damaged)
                          + ". Give --skip-bad to use the readable frames and skip what is left")
    if not damaged:
        return found
    skipped = [h.path for h in damaged if h.readable == 0]
    if len(skipped) == len(found):
        raise SourceError("--skip-bad: no source has a readable frame: " + " | ".join(h.describe() for h in damaged))
    UsableSources([Path(s.path) for s in found if s.path not in skipped],
                  frozenset(h.path for h in damaged if h.readable), damaged, skipped).announce()
    return found


def _one_source_a_line(data: dict) -> str:
    """JSON of ``data`` with each of its ``sources`` on a line of its own: readable, and at 10,000 sources five
    times faster to write than indented JSON."""
    head = {k: v for k, v in data.items() if k != "sources"}
    rows = ",\n  ".join(json.dumps(r) for r in data["sources"])
    return "{\n" + "".join(f" {json.dumps(k)}: {json.dumps(v)},\n" for k, v in head.items()) + \
        f' "sources": [\n  {rows}\n ]\n}}\n'


def _agree(signum: int, short: bool, distributed: bool) -> tuple[int, bool]:
    """(signal, ran short) as every rank sees them: the largest of every rank's (one all-reduce)."""
    if not distributed:
        return signum, short
    t = torch.tensor([signum, int(short)], dtype=torch.int64)
    if dist.get_backend() == "nccl":  # NCCL reduces only tensors on the rank's GPU
        t = t.cuda()
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return int(t[0]), bool(t[1])


def _loader(stream: FrameStream, batch: int, workers: int) -> DataLoader:
    """A data-loader over ``stream``; its workers persist over the run (each keeps its copy and counts its
    epochs), so no epoch forks new ones, and they pass SIGINT and SIGTERM to this process."""
    if workers == 0:
        return DataLoader(stream, batch_size=batch, collate_fn=collate)
    return DataLoader(stream, batch_size=batch, collate_fn=collate, num_workers=workers, persistent_workers=True,
                      worker_init_fn=_forward_signals)


def _forward_signals(worker_id: int) -> None:
    """In a data-loader worker: a SIGINT or SIGTERM sent to it stops the run as if sent to the trainer."""
    parent = os.getppid()

    def forward(signum: int, frame: Any) -> None:
        if os.getppid() == parent:
            os.kill(parent, signum)
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, forward)


def _close(loader: DataLoader) -> None:
    """Stop a data-loader's persistent workers now."""
    it = getattr(loader, "_iterator", None)
    if it is not None and hasattr(it, "_shutdown_workers"):
        it._shutdown_workers()
    loader._iterator = None


def _check_same_data(ckpt: dict, corpus: Corpus, workers: int, path: Path) -> None:
    if ckpt.get("workers", workers) != workers:
        raise ValueError(f"{path}: --resume needs the same --workers (checkpoint: {ckpt['workers']}, now "
                         f"{workers}): the workers' shares of each epoch depend on it")
    if ckpt.get("corpus") not in (None, corpus.fingerprint()):
        raise ValueError(f"{path}: --resume with other frames than the run trained on (the sources, their "
                         "files, the de-duplication or the sampling changed); resume with the same ones")


def _recalibrate(model: OccupancyMAE, config: OccMAEConfig, opts: PretrainOptions, corpus: Corpus, batch: int,
                 device: torch.device) -> None:
    """BatchNorm statistics of the final weights (momentum 0.01 lags far behind a short run)."""
    if opts.recalibrate_frames <= 0:
        return
    stream = FrameStream(corpus, config, opts.topic, 0, 1, opts.shuffle_buffer, opts.seed, 10_000, augment=False,
                         limit=opts.recalibrate_frames, skip_bad=opts.skip_bad)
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
