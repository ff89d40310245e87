"""Points -> voxels with OpenPCDet semantics, and the occupancy target.

Grid size = round((max - min) / voxel) per axis; index = floor((p - min) / voxel); points outside
0 <= index < grid are dropped. Voxels are numbered first-come over the (optionally shuffled) points; points beyond
``max_points_per_voxel`` and voxels beyond the max-voxel cap are dropped; the voxel feature is the mean of its
points (MeanVFE). Coordinates are int32 (z, y, x); batching prepends the batch index.

The cap limits only the encoder input. The occupancy target is built from every occupied voxel in range.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from occmae_core.config import VoxelConfig


@dataclass
class Voxels:
    """One batch of voxels.

    features: (M, C) float32, mean of the points of each voxel.
    coords: (M, 4) int32, (batch index, z, y, x).
    num_points: (M,) int32, points that went into each mean.
    batch_size: number of samples.
    """

    features: torch.Tensor
    coords: torch.Tensor
    num_points: torch.Tensor
    batch_size: int

    def to(self, device: torch.device | str) -> "Voxels":
        return Voxels(self.features.to(device), self.coords.to(device), self.num_points.to(device), self.batch_size)

    def select(self, keep: torch.Tensor) -> "Voxels":
        """The voxels where boolean ``keep`` (M,) is true."""
        return Voxels(self.features[keep], self.coords[keep], self.num_points[keep], self.batch_size)


class Voxelizer:
    """spconv's ``PointToVoxel`` (CPU and CUDA) configured from a :class:`VoxelConfig`.

    Args:
        config: the grid.
        num_features: C, channels per point (x, y, z first).
        device: where voxelization runs.
    """

    def __init__(self, config: VoxelConfig, num_features: int, device: torch.device | str = "cpu"):
        from spconv.pytorch.utils import PointToVoxel

        self.config = config
        self.num_features = num_features
        self.device = torch.device(device)
        self._gens = {cap: PointToVoxel(vsize_xyz=list(config.voxel_size), coors_range_xyz=list(config.point_cloud_range),
                                        num_point_features=num_features, max_num_voxels=cap,
                                        max_num_points_per_voxel=config.max_points_per_voxel, device=self.device)
                      for cap in {config.max_voxels_train, config.max_voxels_test}}

    def __call__(self, points: list[torch.Tensor] | list[np.ndarray], training: bool,
                 generator: torch.Generator | None = None) -> Voxels:
        """Voxelize a batch of (N_i, C) clouds. ``training`` picks the cap and shuffles the points first
        (OpenPCDet's ``shuffle_points``), so that which points and voxels survive the caps is random."""
        cap = self.config.max_voxels_train if training else self.config.max_voxels_test
        gen = self._gens[cap]
        feats, coords, counts = [], [], []
        for b, pts in enumerate(points):
            pts = torch.as_tensor(pts, dtype=torch.float32)
            if pts.shape[1] != self.num_features:
                raise ValueError(f"sample {b} has {pts.shape[1]} point features; the voxelizer expects "
                                 f"{self.num_features}")
            if training:
                pts = pts[torch.randperm(len(pts), generator=generator)]
            pts = pts.to(self.device).contiguous()
            vox, coord, num = gen(pts, empty_mean=False)  # empty slots stay zero: sum / count is the mean
            n = num.clamp(min=1).unsqueeze(1).to(vox.dtype)
            feats.append(vox.sum(dim=1) / n)
            coords.append(torch.nn.functional.pad(coord, (1, 0), value=b))
            counts.append(num)
        return Voxels(torch.cat(feats), torch.cat(coords).int(), torch.cat(counts).int(), len(points))


def occupied_coords(points: torch.Tensor | np.ndarray, config: VoxelConfig) -> torch.Tensor:
    """(K, 3) int32 unique (z, y, x) of every voxel holding at least one point of (N, >= 3) ``points``.

    No cap: this is the occupancy target, which the max-voxel cap must not truncate.
    """
    # float32 division, exactly as spconv's PointToVoxel computes indices, so that target and input agree on
    # points that lie on a voxel boundary
    pts = torch.as_tensor(points)[:, :3].to(torch.float32)
    lo = torch.tensor(config.point_cloud_range[:3], dtype=torch.float32, device=pts.device)
    vs = torch.tensor(config.voxel_size, dtype=torch.float32, device=pts.device)
    grid = torch.tensor(config.grid_size, device=pts.device)
    idx = torch.floor((pts - lo) / vs).long()
    ok = ((idx >= 0) & (idx < grid)).all(dim=1)
    idx = idx[ok]
    nx, ny = int(grid[0]), int(grid[1])
    flat = torch.unique((idx[:, 2] * ny + idx[:, 1]) * nx + idx[:, 0])
    z, rem = flat // (ny * nx), flat % (ny * nx)
    return torch.stack([z, rem // nx, rem % nx], dim=1).int()


def voxel_centers(coords: torch.Tensor, config: VoxelConfig) -> torch.Tensor:
    """(M, 3) float32 x, y, z metres of the centres of (M, 3) (z, y, x) or (M, 4) (b, z, y, x) coordinates."""
    zyx = coords[:, -3:].to(torch.float32)
    vs = torch.tensor(config.voxel_size, dtype=torch.float32, device=coords.device)
    lo = torch.tensor(config.point_cloud_range[:3], dtype=torch.float32, device=coords.device)
    return (zyx.flip(1) + 0.5) * vs + lo
