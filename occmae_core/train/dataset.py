"""Streaming frames for pretraining: the whole corpus shuffled every epoch, sharded over ranks and data-loader
workers, with label-free augmentation only (flip, rotation, scaling; never ground-truth copy-paste).

Every epoch the sources are put in a new order (seeded by (seed, epoch), the same on every rank) and their
trained frames concatenated; position ``p`` of that sequence belongs to sub-shard ``p % (shards x workers)``.
Each sub-shard reads its sources ``interleave`` at a time, drawing each next frame from a random open one, and
passes the frames through a shuffle buffer, so that consecutive batches come from distant bags even when a bag
holds thousands of frames. Which frame comes when is decided from the corpus's frame counts alone, before any
cloud is read: a resumed run skips what was trained by position, undecoded, and workers know which batches
are theirs. Micro-batch ``a`` of rank ``r`` is shard ``r * accumulate + a``, so a run on 2 ranks sees the same
batches as a run on 1 rank that accumulates 2 micro-batches.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Collection, Iterator

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from occmae_core.config import OccMAEConfig
from occmae_core.features import point_features
from occmae_core.sources.bags import Bag, BagReadError
from occmae_core.sources.files import read_point_file
from occmae_core.sources.kitti import KittiSequence
from occmae_core.train.corpus import Corpus, corpus_of

log = logging.getLogger(__name__)


@dataclass
class Sample:
    """points: (N, C) float32 features in the configuration's channel order; origin: where it came from;
    target: (M, 3) points of neighbouring frames in this frame's coordinates (multi-frame targets) or None."""

    points: torch.Tensor
    origin: str
    index: int
    target: torch.Tensor | None = None


def shard_sizes(total: int, num_shards: int) -> list[int]:
    """Frames in each shard when frame g goes to shard g % num_shards."""
    return [len(range(k, total, num_shards)) for k in range(num_shards)]


def steps_per_epoch(total: int, num_shards: int, batch_size: int) -> int:
    """Steps of an epoch: every shard must have a (possibly partial) batch at every step, because all ranks take
    the same number of steps; the smallest shard's last batch may be partial."""
    return min(math.ceil(n / batch_size) for n in shard_sizes(total, num_shards))


def frames_left_out(total: int, num_shards: int, batch_size: int) -> int:
    """Frames an epoch does not train on: those of larger shards beyond the steps the smallest shard can fill
    (0 on one shard, where the last batch is trained on even when partial)."""
    steps = steps_per_epoch(total, num_shards, batch_size)
    return sum(max(0, n - steps * batch_size) for n in shard_sizes(total, num_shards))


def augment(points: torch.Tensor, rng: np.random.Generator, *also: torch.Tensor | None) -> torch.Tensor:
    """OpenPCDet's label-free augmentations: flip across the x axis (p = 0.5), rotation about z in
    [-pi/4, pi/4], global scaling in [0.95, 1.05]. Only x, y, z change. Tensors in ``also`` (e.g. the
    multi-frame target points) get the same transform; then a tuple is returned."""
    flip = rng.random() < 0.5
    a = rng.uniform(-math.pi / 4, math.pi / 4)
    scale = rng.uniform(0.95, 1.05)
    c, s = math.cos(a), math.sin(a)

    def apply(t: torch.Tensor | None) -> torch.Tensor | None:
        if t is None:
            return None
        pts = t.clone()
        if flip:
            pts[:, 1] = -pts[:, 1]
        x, y = pts[:, 0].clone(), pts[:, 1].clone()
        pts[:, 0], pts[:, 1] = c * x - s * y, s * x + c * y
        pts[:, :3] *= scale
        return pts
    return (apply(points), *(apply(t) for t in also)) if also else apply(points)


class FrameStream(IterableDataset):
    """Frames of shard ``shard`` of ``num_shards``, epoch after epoch, shuffled and augmented.

    Iterating it again gives the next epoch (persistent data-loader workers keep one copy each, so every
    worker counts its own epochs). In a data-loader with ``W`` workers, worker ``j`` reads sub-shard
    ``shard + num_shards * ((j + role_offset) % W)``; the loader takes one batch from each worker in turn, so
    batch ``i`` of the epoch is a batch of role ``i % W``.

    Args:
        sources: bags, point files, folders, globs (read into a corpus of every frame), or a :class:`Corpus`.
        config: gives the point features and the multi-frame targets.
        shard, num_shards: this stream's share (data-loader workers subdivide it further).
        shuffle_buffer: frames held for shuffling (memory: about this many clouds).
        seed, epoch: the order and the augmentation follow from (seed, epoch); ``epoch`` is the first one.
        batch_size, start_step: with ``batch_size``, the first epoch starts at step ``start_step`` of the loader:
            each role skips, by position and undecoded, the batches of the steps before it.
        limit: at most this many samples per role and epoch.
        interleave: sources open at once per role.
        skip_bad: a bag found damaged while reading is read on through the salvaging readers, and its
            unreadable frames are left out with a warning (else the error stops the run).
        salvage: damaged bags (paths) to read through the salvaging readers from the start.
    """

    def __init__(self, sources: list[str | Path] | Corpus, config: OccMAEConfig, topic: str | None = None,
                 shard: int = 0, num_shards: int = 1, shuffle_buffer: int = 16, seed: int = 0, epoch: int = 0,
                 augment: bool = True, batch_size: int | None = None, start_step: int = 0,
                 limit: int | None = None, interleave: int = 8, role_offset: int = 0, skip_bad: bool = False,
                 salvage: Collection[str] = ()):
        super().__init__()
        self.corpus = sources if isinstance(sources, Corpus) else corpus_of(sources, topic)
        self.config = config
        self.shard, self.num_shards = shard, num_shards
        self.shuffle_buffer, self.seed, self.epoch = max(1, shuffle_buffer), seed, epoch
        self.augment, self.batch_size, self.start_step, self.limit = augment, batch_size, start_step, limit
        self.interleave, self.role_offset, self.skip_bad = max(1, interleave), role_offset, skip_bad
        self.salvage = frozenset(salvage) | {s.path for s in self.corpus.sources if s.salvage}
        self._iterations = 0

    # ---------------------------------------------------------------- the plan: decided from counts alone
    def epoch_order(self, epoch: int) -> tuple[np.ndarray, np.ndarray]:
        """(source, frame) arrays of the whole corpus in epoch ``epoch``'s order, the same on every rank."""
        c = self.corpus
        order = np.random.default_rng([self.seed, epoch, 3]).permutation(len(c.sources))
        src = np.concatenate([np.full(len(c.frames[j]), j, np.int64) for j in order] or [np.zeros(0, np.int64)])
        frm = np.concatenate([c.frames[j] for j in order] or [np.zeros(0, np.int64)])
        return src, frm

    def plan(self, epoch: int, sub: int, subs: int) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
        """(read order, emit order) of sub-shard ``sub`` of ``subs`` in ``epoch``: lists of (source, frame)."""
        src, frm = self.epoch_order(epoch)
        src, frm = src[sub::subs], frm[sub::subs]
        if len(src) == 0:
            return [], []
        rng = np.random.default_rng([self.seed, epoch, sub, subs, 7])
        # the runs of one source, in the epoch's source order, as [start, end) into src / frm
        edges = np.concatenate([[0], np.flatnonzero(np.diff(src)) + 1, [len(src)]]).tolist()
        queues = list(zip(edges[:-1], edges[1:]))[::-1]  # pop() takes the next source
        active = [list(queues.pop()) for _ in range(min(self.interleave, len(queues)))]
        # drawn in bulk (one Generator call per frame costs 5 us): the interleave's, then the buffer's
        draws = rng.random(2 * len(src) + self.shuffle_buffer).tolist()
        order: list[int] = []
        while active:
            j = int(draws[len(order)] * len(active))
            order.append(active[j][0])
            active[j][0] += 1
            if active[j][0] == active[j][1]:
                if queues:
                    active[j] = list(queues.pop())
                else:
                    active.pop(j)
        read = list(zip(src[order].tolist(), frm[order].tolist())) if order else []
        emit: list[tuple[int, int]] = []
        buffer: list[tuple[int, int]] = []
        for k, item in enumerate(read):
            buffer.append(item)
            if len(buffer) >= self.shuffle_buffer:
                emit.append(buffer.pop(int(draws[len(src) + k] * len(buffer))))
        k = len(read)
        while buffer:
            emit.append(buffer.pop(int(draws[len(src) + k] * len(buffer))))
            k += 1
        return read, emit

    # ---------------------------------------------------------------- reading
    def __iter__(self) -> Iterator[Sample]:
        info = get_worker_info()
        workers = info.num_workers if info is not None else 1
        first = self._iterations == 0
        epoch = self.epoch + self._iterations
        self._iterations += 1
        role = ((info.id if info is not None else 0) + (self.role_offset if first else 0)) % workers
        subs = self.num_shards * workers
        read, emit = self.plan(epoch, self.shard + self.num_shards * role, subs)
        stop = len(emit)
        skip = 0
        if self.batch_size is not None:
            per_role = steps_per_epoch(self.corpus.total, subs, self.batch_size)
            stop = min(stop, per_role * self.batch_size)
            if first:
                skip = min(stop, len(range(role, self.start_step, workers)) * self.batch_size)
        if self.limit is not None:
            stop = min(stop, skip + self.limit)
        yield from self._read(read, emit[skip:stop], epoch)

    def _read(self, read: list[tuple[int, int]], want: list[tuple[int, int]], epoch: int) -> Iterator[Sample]:
        """The samples of ``want`` in that order; sources are read in ``read`` order, and frames not wanted are
        skipped undecoded. Holds at most the shuffle buffer's frames beyond what it yields."""
        wanted = set(want)
        per_source: dict[int, list[int]] = {}
        for s, f in read:
            if (s, f) in wanted:
                per_source.setdefault(s, []).append(f)
        readers: dict[int, Iterator[Sample]] = {}
        left = {s: len(fs) for s, fs in per_source.items()}
        ready: dict[tuple[int, int], Sample] = {}
        missing: set[tuple[int, int]] = set()  # wanted, but the damaged source skipped them
        dead: set[int] = set()
        r = 0
        for item in want:
            while item not in ready and item not in missing and item[0] not in dead:
                s, f = read[r]
                r += 1
                if (s, f) not in wanted or s in dead or (s, f) in missing:
                    continue
                if s not in readers:
                    readers[s] = self._source(s, per_source[s])
                sample = next(readers[s], None)
                if sample is None:  # the source ended early (damage, with skip_bad)
                    dead.add(s)
                    continue
                got = sample.index - self.corpus.offsets[s]
                missing.update((s, g) for g in per_source[s] if f <= g < got)
                ready[(s, got)] = sample
                left[s] -= 1
                if left[s] == 0:
                    readers.pop(s).close()
            if item in ready:
                sample = ready.pop(item)
                if self.augment:
                    rng = np.random.default_rng([self.seed, epoch, sample.index, 11])
                    pts, target = augment(sample.points, rng, sample.target)
                    sample = Sample(pts, sample.origin, sample.index, target)
                yield sample
        for reader in readers.values():
            reader.close()

    def _source(self, j: int, frames: list[int]) -> Iterator[Sample]:
        """Samples of frames ``frames`` (ascending) of source ``j``, in order."""
        src = self.corpus.sources[j]
        base = self.corpus.offsets[j]
        path = Path(src.path)
        if src.kind == "file":
            f = read_point_file(path, base)
            yield Sample(torch.from_numpy(point_features(f, self.config.features)), str(f.origin), base)
            return
        k = self.config.loss.target_frames
        mine = set(frames)
        needed = set(i - d for i in frames for d in range(k)) if k > 1 else mine
        history: list = []
        done = -1

        def samples(stream):
            nonlocal history, done
            for fr in stream:
                i = fr.origin.index
                history = [h for h in history if h.origin.index >= i - (k - 1)] + [fr]
                if i in mine:
                    done = i
                    yield Sample(torch.from_numpy(point_features(fr, self.config.features)), str(fr.origin),
                                 base + i, _fused_target(history[:-1], fr) if k > 1 else None)

        if src.kind == "kitti":
            yield from samples(KittiSequence(path).frames(select=needed.__contains__))
            return
        salvage = src.path in self.salvage
        try:
            with Bag(path, salvage=salvage) as bag:
                yield from samples(bag.frames(src.topic, fields=list(self.config.features.extra),
                                              select=needed.__contains__, poses=_poses_for_targets(bag, k)))
            return
        except BagReadError as exc:
            if not self.skip_bad or salvage:
                raise
            log.warning("--skip-bad: %s; reading the rest of it through the salvaging readers", exc)
        later = {i for i in needed if i > done}
        try:
            with Bag(path, salvage=True) as bag:
                yield from samples(bag.frames(src.topic, fields=list(self.config.features.extra),
                                              select=later.__contains__, poses=_poses_for_targets(bag, k)))
        except BagReadError as exc:
            log.warning("--skip-bad: %s; the rest of it is left out of this epoch", exc)


def _poses_for_targets(bag: Bag, k: int):
    """The bag's poses when multi-frame targets need them (k > 1), else None."""
    if k <= 1:
        return None
    from occmae_core.sources.poses import read_poses

    poses = read_poses(bag)
    if not len(poses):
        raise ValueError(f"{bag.path}: loss.target_frames is {k} but the bag has no poses (/tf, /tf_static or "
                         "nav_msgs/Odometry) to move neighbouring frames into each other")
    return poses


def _fused_target(previous: list, frame) -> torch.Tensor | None:
    """(M, 3) float32: the x, y, z of ``previous`` frames moved into ``frame``'s coordinates by their poses."""
    if not previous:
        return None
    inv = np.linalg.inv(frame.pose)
    parts = []
    for f in previous:
        m = inv @ f.pose
        parts.append(f.xyz.astype(np.float64) @ m[:3, :3].T + m[:3, 3])
    return torch.from_numpy(np.concatenate(parts).astype(np.float32))


def collate(samples: list[Sample]) -> list[Sample]:
    """Clouds differ in size: a batch is a list."""
    return samples
