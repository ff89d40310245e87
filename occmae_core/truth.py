"""Ground truth for the online task: what a drive's neighbouring sweeps say is occupied, free or unknown.

For frame t of a drive with poses, the sweeps t-k .. t+k are moved into frame t (``inv(T_t) @ T_j``):

- **occupied**: a voxel holding a return of frame t itself, or returns of at least ``min_sweeps`` other sweeps of
  the window. Moving objects smear across a window; a smear voxel seen by one other sweep only is not counted
  (and a later ray through it makes it known free), while a parked car seen by every sweep is.
- **free**: a voxel that a ray of a window sweep crosses on its way from that sweep's sensor origin to its return,
  and that is not occupied.
- **unknown**: the rest: no ray reached it. Scoring and the online loss leave it out, as SemanticKITTI's scene
  completion leaves out its invalid voxels.

The rays are traversed by :func:`occmae_core.rays.ray_free_space` (exact; one ray per lattice cell holding returns).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from occmae_core.config import VoxelConfig
from occmae_core.rays import grid_shape, ray_free_space
from occmae_core.voxelize import occupied_coords

if TYPE_CHECKING:
    from occmae_core.simulate import Simulation


@dataclass
class OccupancyTruth:
    """Bool grids [nz, ny, nx] (the range's layers, without OpenPCDet's extra top layer): ``occupied`` and
    ``free`` are disjoint; ``known`` is their union. ``sweeps``: how many sweeps the window held."""

    occupied: torch.Tensor
    free: torch.Tensor
    sweeps: int

    @property
    def known(self) -> torch.Tensor:
        return self.occupied | self.free


def voxel_hits(points: np.ndarray | torch.Tensor, voxel: VoxelConfig) -> torch.Tensor:
    """Bool grid [nz, ny, nx] of the voxels holding at least one of (N, >= 3) ``points`` (metres)."""
    grid = torch.zeros(grid_shape(voxel), dtype=torch.bool)
    c = occupied_coords(torch.as_tensor(points)[:, :3], voxel).long()
    grid[c[:, 0], c[:, 1], c[:, 2]] = True
    return grid

def fused_truth(frames: list, t: int, voxel: VoxelConfig, window: int = 5, min_sweeps: int = 2,
                span: tuple[int, int] | None = None) -> OccupancyTruth:
    """The ground truth of ``frames[t]`` from ``frames[t - window .. t + window]`` (those that exist), each with a
    ``pose`` (4 x 4, the sensor in a common fixed frame) and ``xyz`` (N, 3) in its own sensor frame. ``span``
    (before, after): the sweeps ``t - before .. t + after`` instead (the local map's judge: ``(0, 5)``, what the
    next half second reveals)."""
    if frames[t].pose is None:
        raise ValueError(f"{frames[t].origin}: no pose; the online ground truth needs the drive's poses")
    inv_t = np.linalg.inv(frames[t].pose)
    shape = grid_shape(voxel)
    own = voxel_hits(frames[t].xyz, voxel)
    others = torch.zeros(shape, dtype=torch.int16)
    crossed = torch.zeros(shape, dtype=torch.bool)
    used = 0
    before, after = (window, window) if span is None else span
    for j in range(max(0, t - before), min(len(frames), t + after + 1)):
        f = frames[j]
        if f.pose is None:
            raise ValueError(f"{f.origin}: no pose; the online ground truth needs the drive's poses")
        m = inv_t @ f.pose
        pts = (f.xyz.astype(np.float64) @ m[:3, :3].T + m[:3, 3]).astype(np.float32)
        if j != t:
            others += voxel_hits(pts, voxel).to(torch.int16)
        crossed |= ray_free_space(m[:3, 3], pts, voxel)
        used += 1
    occupied = own | (others >= min_sweeps)
    return OccupancyTruth(occupied, crossed & ~occupied, used)


def scene_truth(sim: "Simulation", index: int, voxel: VoxelConfig) -> OccupancyTruth:
    """The simulated scene's own truth at sweep ``index``: every surface voxel occupied, all else free (an exact
    judge: it also holds what no sweep saw, so its recall is lower than against the multi-sweep truth)."""
    nx, ny, nz = voxel.grid_size
    occ = torch.zeros((nz, ny, nx), dtype=torch.bool)
    c = torch.from_numpy(sim.true_occupancy(index, voxel.point_cloud_range, voxel.voxel_size)).long()
    occ[c[:, 0], c[:, 1], c[:, 2]] = True
    return OccupancyTruth(occ, ~occ, 1)


def scene_target(scene: OccupancyTruth, sweeps: OccupancyTruth) -> OccupancyTruth:
    """The simulated scene's exact occupancy as a training target, over the voxels the sweeps made known (the
    rest stays unknown: what no ray reached is not the node's to publish): no smear of moving objects, no
    surface voxel called free because a grazing ray crossed it, no voxel called occupied by range noise alone."""
    known = sweeps.known
    return OccupancyTruth(scene.occupied & known, known & ~scene.occupied, sweeps.sweeps)
