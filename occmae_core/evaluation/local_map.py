"""``occmae eval --map``: the rolling local map scored causally on drives with poses, beside OctoMap.

For every frame t of a drive, four answers to "what is occupied around the sensor now", each built from frames
0 .. t only (causal):

- ``map``: every cloud so far (its returns and the node's completions of it) fused by
  :class:`~occmae_core.local_map.LocalMap` (the node's own fusion code, the checkpoint's ``map`` defaults);
- ``octomap``: OctoMap (its C++ core through ``pyoctomap``) fusing the raw clouds with ray casting at the same
  resolution, its default sensor model (hit 0.7, miss 0.4, clamping 0.12 .. 0.97), discretized insertion and rays
  cut at the scoring window's half diagonal (nothing inside the window is lost);
- ``single``: the node's output for cloud t alone; ``input``: cloud t's own voxels.

The judge is the truth fused from frames t .. t + 5 (:func:`~occmae_core.truth.fused_truth` with ``span=(0, 5)``:
the current sweep and what the next half second reveals, which no map has seen yet), over its known voxels in the
model's grid around the sensor at t, on each method's own lattice: the sensor's at t for the single cloud and the
input, the fixed frame's (:func:`lattice_pose`: the map's voxels) for the map and OctoMap, so that no answer is
resampled from one lattice to another (which costs a surface up to half a voxel). Frames whose drive lacks t + 5
are fused but not scored. Counts are summed over the scored frames, then IoU = tp / (tp + fp + fn).
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from occmae_core.config import VoxelConfig
from occmae_core.evaluation.online import Counts
from occmae_core.local_map import LocalMap
from occmae_core.sources import expand_sources, frames_by_drive
from occmae_core.sources.health import usable_sources
from occmae_core.truth import OccupancyTruth, fused_truth, voxel_hits
from occmae_core.voxelize import voxel_centers

METHODS = ("map", "octomap", "single", "input")
#: frames after t whose sweeps judge frame t
AFTER = 5


class OctoMapBaseline:
    """OctoMap's occupancy (``pyoctomap.OcTree``) fed raw clouds in the fixed frame.

    Args:
        resolution: cube edge, metres. max_range: rays are cut here (metres; -1: never).
    """

    def __init__(self, resolution: float, max_range: float = -1.0):
        try:
            import pyoctomap
        except ImportError:
            raise RuntimeError("OctoMap's comparison needs pyoctomap (pip install -r requirements-dev.txt); give "
                               "--no-octomap to score the map without it") from None

        self.tree = pyoctomap.OcTree(resolution)
        self.resolution = resolution
        self.max_range = max_range

    def insert(self, points: np.ndarray, origin: np.ndarray) -> float:
        """Insert (N, 3) fixed-frame points seen from ``origin`` (3,); returns the time it took, ms."""
        pts = np.ascontiguousarray(points, dtype=np.float64)
        t0 = time.perf_counter()
        self.tree.insertPointCloud(pts, np.asarray(origin, dtype=np.float64).copy(), max_range=self.max_range,
                                   discretize=True)
        return (time.perf_counter() - t0) * 1e3

    def occupied_keys(self, lower: np.ndarray, upper: np.ndarray) -> torch.Tensor:
        """Sorted int64 keys (:meth:`keys`) of the resolution cells OctoMap holds occupied in the box ``lower`` ..
        ``upper`` (fixed frame, m); a pruned leaf larger than one cell counts for every cell it covers."""
        res = self.resolution
        cells = []
        for it in self.tree.begin_leafs_bbx(np.asarray(lower, np.float64), np.asarray(upper, np.float64)):
            if not self.tree.isNodeOccupied(it):
                continue
            c, size = np.asarray(it.getCoordinate(), np.float64), float(it.getSize())
            k = max(1, int(round(size / res)))
            offs = (np.arange(k) - (k - 1) / 2) * res
            g = np.stack(np.meshgrid(offs, offs, offs, indexing="ij"), -1).reshape(-1, 3)
            cells.append(c + g)
        if not cells:
            return torch.zeros(0, dtype=torch.long)
        return torch.unique(self.keys(np.concatenate(cells)))

    def keys(self, points: np.ndarray) -> torch.Tensor:
        """(M,) int64 key of the resolution cell holding each of (M, 3) fixed-frame points."""
        idx = np.floor(np.asarray(points, np.float64) / self.resolution).astype(np.int64) + (1 << 20)
        return torch.from_numpy((idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2])


def drive_name(path: str) -> str:
    """A drive named by its folder (a KITTI sequence's number, a bag folder's name)."""
    p = Path(path)
    return p.name if p.is_dir() else p.stem


def evaluate_map(checkpoint: str, sources: list[str], topic: str | None = None, min_sweeps: int = 2,
                 poses: str = "given", progress: bool = True, skip_bad: bool = False, png_dir: str | None = None,
                 octomap: bool = True, max_frames: int | None = None, map_overrides: dict | None = None
                 ) -> dict[str, Any]:
    """``occmae eval --map``. Returns ``{"frames", "scored_frames", "checkpoint", "sources", "voxel_size",
    "map_config", "map" | "octomap" | "single" | "input": {"iou", "precision", "recall", "per_drive": {drive:
    iou}}, "cost_ms": {"map_per_cloud", "octomap_per_cloud"} (medians over every cloud, timed in this run),
    "map_bytes"}``. ``max_frames``: the first frames of each drive only; ``map_overrides``: keys of
    :class:`~occmae_core.config.MapConfig` to change (e.g. ``{"decay": 1.0}``). ``octomap=False`` leaves OctoMap out (its
    entries are then None)."""
    from occmae_core.checkpoint import load_model
    from occmae_core.features import point_features
    from occmae_core.online import OnlinePredictor

    model, _ = load_model(checkpoint)
    config = model.config.merged({"map": map_overrides}) if map_overrides else model.config
    voxel = config.voxel
    predictor = OnlinePredictor(model, threshold=config.train.node_threshold,
                                carve_beyond=config.train.node_carve_beyond, max_range=200.0)
    usable = usable_sources(expand_sources(sources), topic, skip_bad, announce=True)
    groups = frames_by_drive(usable.paths, topic, list(config.features.extra), poses, usable.salvage)
    if max_frames is not None:
        groups = {k: v[:max_frames] for k, v in groups.items()}
    methods = [m for m in METHODS if octomap or m != "octomap"]
    counts: dict[str, dict[str, Counts]] = {m: {} for m in methods}
    cost: dict[str, list[float]] = {"map": [], "octomap": []}
    r = voxel.point_cloud_range
    half_diagonal = float(np.linalg.norm(np.maximum(np.abs(r[:3]), np.abs(r[3:]))))
    frames_done = scored = 0
    map_bytes = 0
    bar = tqdm(total=sum(len(v) for v in groups.values()), desc="eval --map", unit="frame", disable=not progress)
    for path, frames in groups.items():
        drive = drive_name(path)
        for m in methods:
            counts[m][drive] = Counts()
        local = LocalMap(voxel.voxel_size, config.map)
        octo = OctoMapBaseline(float(voxel.voxel_size[0]), half_diagonal) if octomap else None
        for t, f in enumerate(frames):
            pose = np.asarray(f.pose, np.float64)
            pts = predictor.in_range(point_features(f, config.features))
            with torch.no_grad():
                res = predictor.process(pts)
            t0 = time.perf_counter()
            local.fuse(pts, res.completions(), pose)
            cost["map"].append((time.perf_counter() - t0) * 1e3)
            world = pts[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
            if octo is not None:
                cost["octomap"].append(octo.insert(world, pose[:3, 3]))
            map_bytes = local.nbytes
            frames_done += 1
            bar.update(1)
            if t + AFTER >= len(frames):
                continue
            judged, fixed, lattice = judge_frame(frames, t, voxel, min_sweeps, local, octo, res.occupied_xyz, pts)
            for m in methods:
                counts[m][drive].add(*judged[m])
            scored += 1
            if png_dir is not None and t + AFTER == len(frames) - 1:
                from occmae_core.render import map_png

                map_png(local, octo, fixed, lattice, voxel, Path(png_dir) / f"map_{drive}.png",
                        title=f"{drive} frame {t}: fused over {t + 1} clouds; truth from frames {t}..{t + AFTER}",
                        frame="the fixed frame's axes, from the sensor")
    bar.close()
    out: dict[str, Any] = {"frames": frames_done, "scored_frames": scored, "checkpoint": str(checkpoint),
                           "sources": [str(s) for s in sources], "voxel_size": list(voxel.voxel_size),
                           "map_config": config.to_dict()["map"], "threshold": config.train.node_threshold, "preset": config.name,
                           "map_bytes": map_bytes, "damaged": usable.report()}
    for m in METHODS:
        if m not in counts:
            out[m] = None
            continue
        total = Counts()
        for c in counts[m].values():
            total.merge(c)
        metrics = total.metrics()
        out[m] = {"iou": metrics["iou"], "precision": metrics["precision"], "recall": metrics["recall"],
                  "per_drive": {d: c.metrics()["iou"] for d, c in counts[m].items()}}
    out["cost_ms"] = {"map_per_cloud": _median(cost["map"]), "octomap_per_cloud": _median(cost["octomap"])}
    return out


def judge_frame(frames: list, t: int, voxel: VoxelConfig, min_sweeps: int, local: LocalMap,
                octo: OctoMapBaseline | None, published_xyz: np.ndarray, points: np.ndarray
                ) -> tuple[dict[str, tuple[torch.Tensor, torch.Tensor]], OccupancyTruth, np.ndarray]:
    """Frame ``t`` judged, each method on its own lattice: the single cloud's output (``published_xyz``, (K, 3)
    sensor frame) and its input ``points`` (N, >= 3) on the sensor's grid at t, the map and OctoMap on the fixed
    frame's (:func:`lattice_pose`). Returns ``{method: (answers, truth)}`` (both (V,) bool over the known voxels
    of that method's judge), the fixed-frame truth and its lattice pose (for the picture)."""
    truth = fused_truth(frames, t, voxel, min_sweeps=min_sweeps, span=(0, AFTER))
    lattice = lattice_pose(frames[t].pose, voxel)
    fixed = fused_truth(_seen_from(frames, t, lattice), t, voxel, min_sweeps=min_sweeps, span=(0, AFTER))
    answers = cloud_answers(published_xyz, points, truth.known, voxel)
    answers.update(map_answers(local, octo, lattice, fixed.known, voxel))
    out = {}
    for m, a in answers.items():
        judge = fixed if m in ("map", "octomap") else truth
        out[m] = (a, judge.occupied[judge.known])
    return out, fixed, lattice


def lattice_pose(pose: np.ndarray, voxel: VoxelConfig) -> np.ndarray:
    """(4, 4) the frame whose grid (``voxel``'s range and voxels) is the map's own lattice around the sensor at
    ``pose``: the fixed frame's axes, its origin the lattice point at or below the sensor on each axis. The map
    and OctoMap are judged there, where a planner reads them, without resampling."""
    out = np.eye(4)
    size = np.asarray(voxel.voxel_size, dtype=np.float64)
    out[:3, 3] = np.floor(np.asarray(pose, np.float64)[:3, 3] / size) * size
    return out


def _seen_from(frames: list, t: int, pose: np.ndarray) -> list:
    """``frames`` with frame ``t`` moved into the frame at ``pose`` (its points and pose): the truth of frame t
    built on that frame's grid."""
    f = frames[t]
    to = np.linalg.inv(pose) @ np.asarray(f.pose, np.float64)
    points = f.points.copy()
    points[:, :3] = (f.xyz.astype(np.float64) @ to[:3, :3].T + to[:3, 3]).astype(np.float32)
    out = list(frames)
    out[t] = dataclasses.replace(f, points=points, pose=np.asarray(pose, np.float64))
    return out


def cloud_answers(published_xyz: np.ndarray, points: np.ndarray, known: torch.Tensor, voxel: VoxelConfig
                  ) -> dict[str, torch.Tensor]:
    """The single cloud's output (``published_xyz``, (K, 3) sensor frame) and its input ``points`` (N, >= 3),
    occupied-or-not at the ``known`` voxels ([nz, ny, nx] bool, the sensor's own grid), in ``torch.nonzero(known)``
    order."""
    return {"single": voxel_hits(published_xyz, voxel)[known], "input": voxel_hits(points, voxel)[known]}


def map_answers(local: LocalMap, octo: OctoMapBaseline | None, lattice: np.ndarray, known: torch.Tensor,
                voxel: VoxelConfig) -> dict[str, torch.Tensor]:
    """The map and OctoMap occupied-or-not at the ``known`` voxels of the grid at ``lattice``
    (:func:`lattice_pose`: the map's own voxels), in ``torch.nonzero(known)`` order, read at the voxels' centres."""
    idx = torch.nonzero(known)
    centres = voxel_centers(idx, voxel).double().numpy() + np.asarray(lattice, np.float64)[:3, 3]
    answers = {"map": local.sample(centres)[0]}
    if octo is not None:
        lower, upper = centres.min(axis=0), centres.max(axis=0)
        occupied = octo.occupied_keys(lower - octo.resolution, upper + octo.resolution)
        answers["octomap"] = torch.isin(octo.keys(centres), occupied)
    return answers


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None
