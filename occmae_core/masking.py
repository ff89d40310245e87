"""Range-aware random masking of occupied voxels (Occupancy-MAE, section 3.2).

Each voxel's band is chosen by the horizontal distance of its centre from the sensor origin, in metres (the
reference code measured it from the grid corner in voxel units, which put every voxel in the far band). Within
each sample and each band, ``round(ratio x count)`` voxels are masked, drawn uniformly without replacement.
"""
from __future__ import annotations

import torch

from occmae_core.config import MaskingConfig, VoxelConfig
from occmae_core.voxelize import voxel_centers


def horizontal_range(coords: torch.Tensor, voxel: VoxelConfig) -> torch.Tensor:
    """(M,) float32 metres from the sensor (origin of the point frame) to each voxel centre, in the x-y plane."""
    c = voxel_centers(coords, voxel)
    return torch.hypot(c[:, 0], c[:, 1])


def band_index(distance: torch.Tensor, band_edges: tuple[float, ...]) -> torch.Tensor:
    """(M,) int64 band of each distance: 0 below the first edge, len(edges) at or beyond the last."""
    edges = torch.tensor(band_edges, dtype=distance.dtype, device=distance.device)
    return torch.bucketize(distance, edges, right=True)


def range_aware_mask(coords: torch.Tensor, voxel: VoxelConfig, masking: MaskingConfig,
                     generator: torch.Generator | None = None, ratios: tuple[float, ...] | None = None
                     ) -> torch.Tensor:
    """Boolean (M,) mask, True for voxels to hide from the encoder.

    Args:
        coords: (M, 4) int (batch, z, y, x).
        voxel, masking: the grid and the bands.
        generator: a CPU ``torch.Generator`` for reproducible draws.
        ratios: override ``masking.ratios`` (all zeros for online inference: nothing masked).
    """
    ratios = tuple(masking.ratios if ratios is None else ratios)
    masked = torch.zeros(len(coords), dtype=torch.bool, device=coords.device)
    if len(coords) == 0 or not any(ratios):
        return masked
    bands = band_index(horizontal_range(coords, voxel), masking.band_edges)
    group = coords[:, 0].long() * len(ratios) + bands  # (sample, band) pairs drawn independently
    order = torch.argsort(group.cpu(), stable=True)
    counts = torch.bincount(group.cpu(), minlength=int(group.max()) + 1)
    start = 0
    for g, n in enumerate(counts.tolist()):
        if n:
            k = int(round(ratios[g % len(ratios)] * n))
            if k:
                pick = torch.randperm(n, generator=generator)[:k]
                masked[order[start + pick].to(coords.device)] = True
        start += n
    return masked
