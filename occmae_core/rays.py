"""Rays through a voxel grid: the voxels a LiDAR's rays cross from the sensor to their returns, a geometry
primitive below the node's carving (:mod:`occmae_core.online`) and the ground truth (:mod:`occmae_core.truth`).

The traversal is exact: one ray per lattice cell holding returns (OctoMap's discretized insertion). In voxel units,
every voxel a ray enters after its first is entered through one integer plane x = k, y = k or z = k, so the
crossings of each axis are enumerated for all rays at once (the steps of Amanatides and Woo's walk, without the
per-ray loop): by the native kernels where they build (:func:`occmae_core.model.native.ray_cells`), else in
PyTorch, the same voxels either way.
"""
from __future__ import annotations

import numpy as np
import torch

from occmae_core.config import VoxelConfig
from occmae_core.model import native


def grid_shape(voxel: VoxelConfig) -> tuple[int, int, int]:
    """(nz, ny, nx) of the range's layers (without OpenPCDet's extra top layer)."""
    nx, ny, nz = voxel.grid_size
    return nz, ny, nx


#: crossings held in memory at once by the ray traversal (about 0.5 GB of temporaries)
CHUNK_SAMPLES = 8_000_000


def ray_free_space(origin: np.ndarray, points: np.ndarray, voxel: VoxelConfig, chunk_samples: int = CHUNK_SAMPLES,
                   min_range: float = 0.0, use_native: bool | None = None) -> torch.Tensor:
    """Bool grid [nz, ny, nx] of the voxels crossed by the rays from ``origin`` (3,) to each of (N, 3) ``points``,
    the returns' own voxels included (callers remove what is occupied).

    One ray per lattice cell holding returns (:func:`end_points`), clipped to the grid's box first, so rays that
    start or end outside still mark what they cross; ``chunk_samples`` bounds the crossings held at once.
    ``min_range`` (m): only the part of each ray farther than this from ``origin`` horizontally (the rest costs
    nothing: the node carves beyond 50 m only). ``use_native``: False for the PyTorch enumeration of the
    crossings (the same voxels; default: the native kernels where they build).
    """
    shape = grid_shape(voxel)
    grid = torch.zeros(shape[0] * shape[1] * shape[2], dtype=torch.bool)

    def mark(flat: torch.Tensor) -> None:
        grid[flat] = True

    _traverse(origin, points, voxel, chunk_samples, min_range, mark, use_native)
    return grid.view(shape)


def ray_crossings(origin: np.ndarray, points: np.ndarray, voxel: VoxelConfig, min_range: float = 0.0,
                  use_native: bool | None = None) -> torch.Tensor:
    """The voxels :func:`ray_free_space` marks, as flat indices into [nz, ny, nx] (z-major; repeats possible, in
    no particular order), without a grid of the volume: what the node uses when few rays count (``min_range``).
    ``use_native``: False for the PyTorch enumeration (the same voxels)."""
    parts: list[torch.Tensor] = []
    _traverse(origin, points, voxel, CHUNK_SAMPLES, min_range, parts.append, use_native)
    return torch.cat(parts) if parts else torch.zeros(0, dtype=torch.long)


def ray_mask(origin: np.ndarray, points: np.ndarray, voxel: VoxelConfig, use_native: bool | None = None,
             grouped: bool = False) -> torch.Tensor:
    """[nz, ny, nx] bool: the voxels :func:`ray_crossings` lists, set in a grid. Where the native kernels build,
    they set them as they enumerate them, without the list (millions of indices for a 64-beam cloud through the
    local map's window: its copy and its scatter took more than the traversal itself). ``grouped``: ``points``
    are ray ends already (the local map's, one per voxel holding returns): one ray to each, without
    :func:`end_points`."""
    mask = torch.zeros(grid_shape(voxel), dtype=torch.bool)
    flat = mask.view(-1)

    def mark(idx: torch.Tensor) -> None:
        flat[idx] = True

    _traverse(origin, points, voxel, CHUNK_SAMPLES, 0.0, mark, use_native, mask, grouped)
    return mask


def _traverse(origin: np.ndarray, points: np.ndarray, voxel: VoxelConfig, chunk_samples: int, min_range: float,
              mark_flat, use_native: bool | None = None, mask: torch.Tensor | None = None,
              grouped: bool = False) -> None:
    """Hand ``mark_flat`` the flat indices of the voxels the rays cross, a chunk at a time. The crossings are
    enumerated by the native kernels where they build (``use_native`` None or True; False: PyTorch), which give
    the same voxels; given ``mask`` ([nz, ny, nx] bool), the native kernels set them there instead of calling
    ``mark_flat``. ``grouped``: one ray to each of ``points`` (ray ends already), not one per lattice cell."""
    nz, ny, nx = grid_shape(voxel)
    if min_range > 0 and len(points):
        # the horizontal distance from the origin grows along every ray: a ray ending nearer never gets there
        o_xy = np.asarray(origin, dtype=np.float64)[:2]
        dx, dy = points[:, 0] - o_xy[0], points[:, 1] - o_xy[1]
        points = points[dx * dx + dy * dy > min_range * min_range]  # squared: no square root per point
    if len(points) == 0:
        return
    lo = torch.tensor(voxel.point_cloud_range[:3], dtype=torch.float64)
    vs = torch.tensor(voxel.voxel_size, dtype=torch.float64)
    size = torch.tensor([nx, ny, nz], dtype=torch.float64)
    # voxel units (every voxel a unit cube), float64 so that plane crossings are exact to far below a voxel
    o = (torch.as_tensor(np.asarray(origin, dtype=np.float64)) - lo) / vs
    ends = torch.as_tensor(np.ascontiguousarray(points[:, :3], dtype=np.float32))
    ends = ends if grouped else end_points(ends, lo.float(), vs.float())
    native_kernels = use_native is not False and native.library() is not None
    if native_kernels and mask is not None and min_range == 0:
        native.ray_mask(o.contiguous(), ends.contiguous(), lo, vs, (nz, ny, nx), mask)  # the steps below, in C++
        return
    d = (ends.double() - lo) / vs - o
    # written out (not torch.linalg.norm): the native kernels compute the same, and must get the same bits
    length = torch.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
    keep = length > 1e-9
    d, length = d[keep], length[keep]
    u = d / length[:, None]
    # clip each segment [0, length] to the grid's box [0, size) (slab method)
    inv = torch.where(u.abs() > 1e-12, 1.0 / u, torch.full_like(u, 1e12))
    t0, t1 = (0.0 - o) * inv, (size - o) * inv
    t_in = torch.minimum(t0, t1).amax(dim=1).clamp(min=0.0)
    if min_range > 0:
        # t is in voxel units along u; horizontally the ray covers |u_xy| (in metres) per unit of t
        metres = torch.hypot(u[:, 0] * vs[0], u[:, 1] * vs[1])
        t_in = torch.maximum(t_in, min_range / metres.clamp(min=1e-12))
    t_out = torch.minimum(torch.maximum(t0, t1).amin(dim=1), length)
    ok = t_out > t_in
    u, t_in, t_out = u[ok], t_in[ok], t_out[ok]
    p_in = o + u * t_in[:, None]
    p_out = o + u * (t_out[:, None] - 1e-9)
    bound = torch.tensor([nx, ny, nz])

    def mark(idx: torch.Tensor) -> None:
        idx = torch.minimum(torch.maximum(idx, torch.zeros_like(bound)), bound - 1)  # rounding at the box faces
        mark_flat((idx[:, 2] * ny + idx[:, 1]) * nx + idx[:, 0])

    first_cell = torch.floor(p_in)
    crossings = (torch.floor(p_out) - first_cell).abs().long()  # (R, 3) planes crossed per axis
    if native_kernels:
        if mask is not None:
            native.ray_cells(o.contiguous(), u.contiguous(), p_in.contiguous(), crossings.contiguous(), (nz, ny, nx),
                             mask)
            return
        # the same enumeration in C++ (native.ray_cells), a chunk of rays of about chunk_samples voxels at a time
        ends = torch.cumsum(1 + crossings.sum(dim=1), 0)
        start = 0
        while start < len(u):
            done = int(ends[start - 1]) if start else 0
            stop = max(start + 1, int(torch.searchsorted(ends, done + chunk_samples, right=True)))
            mark_flat(native.ray_cells(o.contiguous(), u[start:stop].contiguous(), p_in[start:stop].contiguous(),
                                       crossings[start:stop].contiguous(), (nz, ny, nx)))
            start = stop
        return
    mark(torch.floor(p_in).long())  # the voxel each ray starts in
    # every other voxel is entered through one integer plane x = k, y = k or z = k: enumerate the crossings
    for a in range(3):
        n = crossings[:, a]
        rays = torch.nonzero(n > 0).squeeze(1)
        if len(rays) == 0:
            continue
        per_chunk = max(1, len(rays) * chunk_samples // max(int(n[rays].sum()), 1))  # rays of ~chunk_samples
        for lo_i in range(0, len(rays), per_chunk):
            r = rays[lo_i:lo_i + per_chunk]
            c = crossings[r, a]
            ray = torch.repeat_interleave(r, c)
            first = torch.cumsum(c, 0) - c
            k = torch.arange(int(c.sum())) - torch.repeat_interleave(first, c)  # 0 .. c - 1
            forward = u[ray, a] > 0
            plane = torch.where(forward, first_cell[ray, a] + 1 + k, first_cell[ray, a] - k)
            t = (plane - o[a]) / u[ray, a]
            idx = torch.floor(o + u[ray] * t[:, None]).long()
            idx[:, a] = torch.where(forward, plane, plane - 1).long()  # the cell beyond the plane, exactly
            mark(idx)


def end_points(points: torch.Tensor, lo: torch.Tensor, vs: torch.Tensor) -> torch.Tensor:
    """(M, 3) one ray end per voxel lattice cell holding returns (inside the grid or not): the mean of its returns.

    OctoMap's discretized insertion: 120k returns of a 64-beam sweep end in about 20k cells, and rays to the
    same cell cross nearly the same voxels, so one ray per cell carves the same free space 6-7 times faster.
    """
    idx = torch.floor((points - lo) / vs).long() + 4096  # lattice cells, also beyond the grid (up to 800 m)
    key = (idx[:, 0] * 8192 + idx[:, 1]) * 8192 + idx[:, 2]
    cells, group = torch.unique(key, return_inverse=True)
    sums = torch.zeros(len(cells), 3).index_add_(0, group, points)
    n = torch.bincount(group, minlength=len(cells)).clamp(min=1).to(points.dtype)
    return sums / n[:, None]
