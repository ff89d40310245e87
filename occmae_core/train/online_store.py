"""The online stage's training samples on disk, built once per drive and read back one frame per step.

A fleet's corpus does not fit in memory as truth grids: on the realtime grid ([40, 256, 256]) a frame's
occupied and free grids take 5 MB, 8,000 frames 40 GB. And the truth is the costly part of the stage (the rays
of 11 sweeps: about 0.5 s a frame on one core, against 0.2 s for a training step). So each kept frame is written
once as ``<folder>/<drive>/<frame>.npz`` (its point features, float32 (N, C), and its truth packed to bits);
``<folder>/index.json`` lists the finished drives and the settings they were built with. Drives are built by
``workers`` processes at once; a run stopped half way, or resumed, keeps the drives that are finished.

Near-duplicate frames (a parked or queued robot) are left out of the samples by the rule pretraining uses
(:mod:`occmae_core.sources.dedup`, poses); every frame of the window still counts for the truth of a kept one.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from occmae_core.config import OccMAEConfig
from occmae_core.features import point_features
from occmae_core.rays import grid_shape
from occmae_core.simulate import simulation_of
from occmae_core.sources import frames_by_drive
from occmae_core.sources.dedup import DedupParams, keep_by_pose
from occmae_core.truth import OccupancyTruth, fused_truth, scene_target, scene_truth

log = logging.getLogger(__name__)
INDEX = "index.json"


@dataclass(frozen=True)
class SampleSettings:
    """Everything a sample depends on besides its drive: a store built with other settings is rebuilt."""

    window: int
    min_sweeps: int
    target: str
    poses: str
    topic: str | None
    dedup: DedupParams

    def key(self, config: OccMAEConfig) -> dict:
        return {"window": self.window, "min_sweeps": self.min_sweeps, "target": self.target, "poses": self.poses,
                "topic": self.topic, "dedup": self.dedup.to_dict(), "voxel": config.to_dict()["voxel"],
                "features": config.to_dict()["features"]}


def drive_samples(path: str, frames: list, config: OccMAEConfig, settings: SampleSettings):
    """(frame index, point features (N, C), truth) of each kept frame of one drive, in order."""
    sim = simulation_of(path) if settings.target == "scene" else None
    if settings.target == "scene" and sim is None:
        raise ValueError(f"target scene: {path} is not a simulated drive (its metadata.yaml names no "
                         "simulation); use target sweeps for recorded drives")
    kept = (keep_by_pose([f.pose for f in frames], settings.dedup) if settings.dedup.enabled
            else range(len(frames)))
    for t in kept:
        truth = fused_truth(frames, t, config.voxel, settings.window, settings.min_sweeps)
        if sim is not None:
            truth = scene_target(scene_truth(sim, frames[t].origin.index, config.voxel), truth)
        yield t, point_features(frames[t], config.features), truth


class SampleStore(Sequence):
    """The samples of a built store, in drive order: ``store[i]`` is (points (N, C) tensor, truth, frame name)."""

    def __init__(self, folder: Path, entries: list[tuple[str, str]], grid: tuple[int, int, int]):
        self.folder, self._entries, self._grid = folder, entries, grid

    def __len__(self) -> int:
        return len(self._entries)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, OccupancyTruth, str]:
        name, origin = self._entries[i]
        with np.load(self.folder / name) as z:
            n = int(np.prod(self._grid))
            occupied = np.unpackbits(z["occupied"], count=n).astype(bool).reshape(self._grid)
            free = np.unpackbits(z["free"], count=n).astype(bool).reshape(self._grid)
            truth = OccupancyTruth(torch.from_numpy(occupied), torch.from_numpy(free), int(z["sweeps"]))
            return torch.from_numpy(z["points"]), truth, origin


def _write_sample(file: Path, points: np.ndarray, truth: OccupancyTruth) -> None:
    tmp = file.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, points=points, occupied=np.packbits(truth.occupied.numpy().ravel()),
                        free=np.packbits(truth.free.numpy().ravel()), sweeps=np.int64(truth.sweeps))
    os.replace(tmp, file)


def _build_drive(job: tuple) -> dict:
    """Worker: every kept sample of drive number ``k`` written under ``folder/kkkkk/``; what the index records."""
    k, path, folder, config, settings, salvage = job
    torch.set_num_threads(1)
    fields = list(config.features.extra)
    frames = frames_by_drive([path], settings.topic, fields, settings.poses, salvage).get(path, [])
    sub = Path(folder) / f"{k:05d}"
    shutil.rmtree(sub, ignore_errors=True)  # a drive cut short last time starts over
    sub.mkdir(parents=True)
    entries = []
    for t, points, truth in drive_samples(path, frames, config, settings):
        name = f"{k:05d}/{t:05d}.npz"
        _write_sample(Path(folder) / name, points, truth)
        entries.append((name, str(frames[t].origin)))
    return {"path": path, "frames": len(frames), "samples": entries}


def build_store(folder: str | Path, paths: list[str], config: OccMAEConfig, settings: SampleSettings,
                salvage: set[str] | frozenset = frozenset(), workers: int = 1, progress: bool = True) -> SampleStore:
    """The samples of every drive of ``paths`` under ``folder``: drives already finished there with the same
    settings are kept, the others built (``workers`` processes). Returns the store in the order of ``paths``."""
    paths = [str(p) for p in paths]
    root = Path(folder)
    root.mkdir(parents=True, exist_ok=True)
    index_file = root / INDEX
    key = settings.key(config)
    index = {"settings": key, "drives": {}}
    if index_file.is_file():
        old = json.loads(index_file.read_text())
        if old.get("settings") == key:
            index = old
        else:
            log.info("%s: samples built with other settings; rebuilding", root)
            for child in root.iterdir():
                shutil.rmtree(child) if child.is_dir() else child.unlink()
    done = index["drives"]
    jobs = [(k, p, str(root), config, settings, set(salvage)) for k, p in enumerate(paths) if p not in done]
    if jobs:
        log.info("ground truth of %d drives (%d finished before) with %d workers", len(jobs), len(done), workers)

    def record(result: dict) -> None:
        done[result["path"]] = {"frames": result["frames"], "samples": result["samples"]}
        tmp = index_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(index))
        os.replace(tmp, index_file)

    bar = tqdm(total=len(paths), initial=len(paths) - len(jobs), desc="ground truth", unit="drive",
               disable=not progress)
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            record(_build_drive(job))
            bar.update(1)
    else:
        import multiprocessing

        # spawn, not fork: the parent's torch thread pool does not survive a fork
        with multiprocessing.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
            for result in pool.imap_unordered(_build_drive, jobs):
                record(result)
                bar.update(1)
    bar.close()
    entries = [tuple(e) for p in paths for e in done[p]["samples"]]
    return SampleStore(root, entries, grid_shape(config.voxel))


def store_summary(folder: str | Path) -> dict:
    """Frames read and samples kept, overall and per drive, from a store's index."""
    drives = json.loads((Path(folder) / INDEX).read_text())["drives"]
    frames = sum(d["frames"] for d in drives.values())
    kept = sum(len(d["samples"]) for d in drives.values())
    return {"drives": len(drives), "frames": frames, "kept": kept, "skipped_duplicates": frames - kept}
