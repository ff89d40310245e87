"""Streaming frames for pretraining: sharded over ranks and data-loader workers, shuffled through a bounded
buffer, with label-free augmentation only (flip, rotation, scaling; never ground-truth copy-paste).

Frame ``g`` (its position in the concatenation of all sources, in order) belongs to shard ``g % num_shards``.
Every shard is read by exactly one (rank, accumulation slot, worker), so no frame is read twice in an epoch, and
the order within a shard depends only on (seed, epoch, shard): a run on 2 ranks sees the same batches as a run on
1 rank that accumulates 2 micro-batches.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Collection, Iterator

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from occmae_core.config import OccMAEConfig
from occmae_core.features import point_features
from occmae_core.sources import expand_sources
from occmae_core.sources.bags import Bag, is_bag
from occmae_core.sources.files import read_point_file
from occmae_core.sources.kitti import KittiSequence, is_kitti_sequence


@dataclass
class Sample:
    """points: (N, C) float32 features in the configuration's channel order; origin: where it came from;
    target: (M, 3) points of neighbouring frames in this frame's coordinates (multi-frame targets) or None."""

    points: torch.Tensor
    origin: str
    index: int
    target: torch.Tensor | None = None


def count_frames(paths: list[Path], topic: str | None, salvage: Collection[str] = ()) -> list[int]:
    """Frames in each source (bags: the declared count of the cloud topic, or the readable count of a bag in
    ``salvage``; KITTI sequences: their scans; files: 1)."""
    counts = []
    for p in paths:
        if is_kitti_sequence(p):
            counts.append(len(KittiSequence(p)))
        elif is_bag(p):
            with Bag(p, salvage=str(p) in salvage) as bag:
                counts.append(bag.pointcloud_topic(topic).count)
        else:
            counts.append(1)
    return counts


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
    """Frames of shard ``shard`` of ``num_shards`` for one epoch, shuffled and augmented.

    Args:
        sources: bags, point files, folders, globs.
        config: gives the point features.
        shard, num_shards: this stream's share (data-loader workers subdivide it further).
        shuffle_buffer: frames held for shuffling (memory: about this many clouds).
        seed, epoch: the order and the augmentation follow from (seed, epoch, shard).
        skip: samples to drop at the start (resuming mid-epoch).
        limit: stop after this many samples (whole batches per shard).
        salvage: damaged bags to read through the salvaging readers (their readable frames).
    """

    def __init__(self, sources: list[str | Path], config: OccMAEConfig, topic: str | None = None, shard: int = 0,
                 num_shards: int = 1, shuffle_buffer: int = 16, seed: int = 0, epoch: int = 0,
                 augment: bool = True, skip: int = 0, limit: int | None = None, salvage: Collection[str] = ()):
        super().__init__()
        self.paths = expand_sources(sources)
        self.config, self.topic = config, topic
        self.shard, self.num_shards = shard, num_shards
        self.shuffle_buffer, self.seed, self.epoch = max(1, shuffle_buffer), seed, epoch
        self.augment, self.skip, self.limit = augment, skip, limit
        self.salvage = frozenset(salvage)

    def _frames(self, shard: int, num_shards: int) -> Iterator[Sample]:
        """This shard's frames in source order, decoded (frames of other shards are skipped undecoded)."""
        g0 = 0
        k = self.config.loss.target_frames
        for p in self.paths:
            if is_bag(p) or is_kitti_sequence(p):
                n = yield from self._sequence(p, g0, shard, num_shards, k)
                g0 += n
            else:
                if g0 % num_shards == shard:
                    f = read_point_file(p, g0)
                    yield Sample(torch.from_numpy(point_features(f, self.config.features)), str(f.origin), g0)
                g0 += 1

    def _sequence(self, path: Path, base: int, shard: int, num_shards: int, k: int):
        """This shard's frames of one bag or KITTI sequence (global indices from ``base``); returns its length.
        With multi-frame targets (k > 1) a frame is also read when one of the next k - 1 frames is ours."""
        mine = lambda i: (base + i) % num_shards == shard  # noqa: E731
        needed = lambda i: any(mine(i + j) for j in range(k))  # noqa: E731
        history: list = []

        def samples(frames):
            nonlocal history
            for f in frames:
                i = f.origin.index
                history = [h for h in history if h.origin.index >= i - (k - 1)] + [f]
                if mine(i):
                    yield Sample(torch.from_numpy(point_features(f, self.config.features)), str(f.origin), base + i,
                                 _fused_target(history[:-1], f) if k > 1 else None)

        if is_kitti_sequence(path):
            seq = KittiSequence(path)
            yield from samples(seq.frames(select=needed))
            return len(seq)
        with Bag(path, salvage=str(path) in self.salvage) as bag:
            n = bag.pointcloud_topic(self.topic).count
            frames = bag.frames(self.topic, fields=list(self.config.features.extra), select=needed,
                                poses=_poses_for_targets(bag, k))
            yield from samples(frames)
        return n

    def __iter__(self) -> Iterator[Sample]:
        info = get_worker_info()
        shard, num_shards = self.shard, self.num_shards
        if info is not None and info.num_workers > 1:
            # g % (S * W) == k + S * w implies g % S == k: each worker reads a part of this shard
            shard, num_shards = shard + num_shards * info.id, num_shards * info.num_workers
        rng = np.random.default_rng([self.seed, self.epoch, shard, num_shards])

        def shuffled() -> Iterator[Sample]:
            buffer: list[Sample] = []
            for sample in self._frames(shard, num_shards):
                buffer.append(sample)
                if len(buffer) >= self.shuffle_buffer:
                    yield buffer.pop(int(rng.integers(len(buffer))))
            while buffer:
                yield buffer.pop(int(rng.integers(len(buffer))))

        for n, sample in enumerate(shuffled()):
            if self.limit is not None and n >= self.skip + self.limit:
                return
            if self.augment:  # drawn for skipped samples too, so that a resumed run continues the same stream
                pts, target = augment(sample.points, rng, sample.target)
                sample = Sample(pts, sample.origin, sample.index, target)
            if n >= self.skip:
                yield sample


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
