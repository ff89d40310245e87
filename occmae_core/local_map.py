"""A rolling local map for planners: the node's per-cloud occupancy fused over time in a fixed frame.

Per cloud (:meth:`LocalMap.fuse`), the published voxels (sensor frame, each with its probability and whether it
holds a return) are moved into the fixed frame at the cloud's pose. Every map voxel's log-odds decays by a factor,
then changes once:

- ``hit`` where a return lands (a voxel that read free first forgets it),
- ``completion`` where the decoder publishes a voxel that holds no return (what the sweep did not see), or
  ``crossed_completion`` where a ray of the same cloud crossed that voxel (the two disagree),
- ``miss`` (negative) where a ray from the sensor to a return crossed and the cloud publishes nothing,

and is clamped to [clamp_min, clamp_max]: OctoMap's rule with a decay and the decoder's completions as a weaker
kind of hit (:class:`~occmae_core.config.MapConfig` holds the values, and why they differ from OctoMap's). A voxel that no ray and no output has reached stays unknown. The map is a dense
grid of ``size_m`` around the sensor, axis-aligned in the fixed frame, that follows the sensor a whole voxel at a
time (what leaves the window is forgotten), so memory and time per cloud are the same after a minute or an hour.
The rays are traversed by :mod:`occmae_core.rays` (the ground truth's exact traversal, one ray per returned voxel).
"""
from __future__ import annotations

import math
import time

import numpy as np
import torch

from occmae_core.config import MapConfig, VoxelConfig
from occmae_core.rays import ray_mask

#: values of :meth:`LocalMap.grid`, nav2's trinary costmap convention (its static layer reads 100 as lethal, -1 as
#: unknown and anything else as free)
OCCUPIED, FREE, UNKNOWN = 100, 0, -1


class LocalMap:
    """Log-odds occupancy in a window that follows the sensor.

    Args:
        voxel_size: (vx, vy, vz) metres: the node's own voxels (the checkpoint's ``voxel.voxel_size``).
        config: window, log-odds and threshold.

    Attributes:
        log_odds: [nz, ny, nx] float32; ``known``: [nz, ny, nx] bool, True once a ray or an output reached the
            voxel. ``corner``: (3,) int64 lattice index (x, y, z) of voxel [0, 0, 0]: window voxel [k, j, i] holds
            the fixed-frame points p with floor(p / voxel_size) == corner + (i, j, k). None before the first cloud.
    """

    def __init__(self, voxel_size: tuple[float, float, float], config: MapConfig | None = None):
        self.config = config or MapConfig()
        self.voxel_size = np.asarray(voxel_size, dtype=np.float64)
        nx, ny, nz = (int(round(s / v)) for s, v in zip(self.config.size_m, self.voxel_size))
        self.shape = (nz, ny, nx)
        self.log_odds = torch.zeros(self.shape)
        self.known = torch.zeros(self.shape, dtype=torch.bool)
        self.corner: np.ndarray | None = None
        self.sensor_xyz = np.zeros(3)
        self.clouds = 0
        c = self.config
        self._occupied_logit = math.log(c.threshold / (1.0 - c.threshold))

    # ------------------------------------------------------------------ the window
    @property
    def lower(self) -> np.ndarray:
        """(3,) fixed-frame metres of the window's lower corner (x, y, z)."""
        if self.corner is None:
            raise RuntimeError("the map has no window before its first cloud")
        return self.corner * self.voxel_size

    def follow(self, sensor_xyz: np.ndarray) -> None:
        """Move the window (whole voxels) so that ``sensor_xyz`` (3,) fixed frame, m, sits at its horizontal centre
        and ``z_below_m`` above its floor. What leaves the window is forgotten; what enters is unknown."""
        nz, ny, nx = self.shape
        below = int(round(self.config.z_below_m / self.voxel_size[2]))
        want = np.floor(np.asarray(sensor_xyz, dtype=np.float64) / self.voxel_size).astype(np.int64)
        want -= np.array([nx // 2, ny // 2, below])
        if self.corner is not None and np.any(want != self.corner):
            shift = want - self.corner
            self.log_odds = _shifted(self.log_odds, shift, 0.0)
            self.known = _shifted(self.known, shift, False)
        self.corner = want

    def window(self) -> VoxelConfig:
        """The window as a voxel grid whose origin is the window's lower corner (what the ray traversal takes)."""
        nz, ny, nx = self.shape
        vx, vy, vz = self.voxel_size
        return VoxelConfig((0.0, 0.0, 0.0, nx * vx, ny * vy, nz * vz), tuple(self.voxel_size))

    def _cells(self, points: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat window indices (z-major) of (M, 3) fixed-frame points, and which of them lie in the window."""
        nz, ny, nx = self.shape
        idx = torch.from_numpy(np.floor((points - self.lower) / self.voxel_size).astype(np.int64))
        inside = ((idx >= 0) & (idx < torch.tensor([nx, ny, nz]))).all(dim=1)
        return (idx[:, 2] * ny + idx[:, 1]) * nx + idx[:, 0], inside

    # ------------------------------------------------------------------ fusion
    def fuse(self, xyz: np.ndarray, probability: np.ndarray, observed: np.ndarray, pose: np.ndarray
             ) -> dict[str, float]:
        """Fuse one cloud's published occupancy.

        Args:
            xyz: (K, 3) voxel centres in the sensor frame, m (``OnlineResult.occupied_xyz``).
            probability: (K,) their probabilities (unused beyond the split below: every published voxel is
                occupied by the node's own threshold).
            observed: (K,) bool, the voxel holds a return of this cloud (``OnlineResult.observed``); rays are cast
                from the sensor to these.
            pose: (4, 4) the sensor in the fixed frame at the cloud's stamp.

        Returns the stages' times in ms (``follow``, ``rays``, ``update``).
        """
        del probability  # the node's threshold already decided; its ranking below that is not a measurement
        t0 = time.perf_counter()
        pose = np.asarray(pose, dtype=np.float64)
        origin = pose[:3, 3]
        self.follow(origin)
        self.sensor_xyz = origin.copy()
        observed = np.asarray(observed, dtype=bool)
        pts = np.asarray(xyz, dtype=np.float64) @ pose[:3, :3].T + origin
        flat, inside = self._cells(pts)
        obs = torch.from_numpy(observed)
        hits, completions = flat[inside & obs], flat[inside & ~obs]
        t1 = time.perf_counter()
        lower = self.lower
        crossed = ray_mask(origin - lower, (pts[observed] - lower).astype(np.float32), self.window()).view(-1)
        t2 = time.perf_counter()
        c = self.config
        delta = torch.zeros(crossed.numel()).masked_fill_(crossed, c.miss)
        delta[completions] = torch.where(crossed[completions], c.crossed_completion, c.completion)
        delta[hits] = c.hit
        log_odds = self.log_odds.view(-1)
        if c.decay != 1.0:
            log_odds *= c.decay
        log_odds[hits] = log_odds[hits].clamp(min=0.0)  # a return is a surface now, whatever read free before
        log_odds += delta
        log_odds.clamp_(c.clamp_min, c.clamp_max)
        known = self.known.view(-1)
        known |= crossed
        known[completions] = True
        known[hits] = True
        self.clouds += 1
        t3 = time.perf_counter()
        return {"follow": (t1 - t0) * 1e3, "rays": (t2 - t1) * 1e3, "update": (t3 - t2) * 1e3}

    # ------------------------------------------------------------------ reading the map
    def occupied_mask(self) -> torch.Tensor:
        """[nz, ny, nx] bool: known and at or above the threshold."""
        return self.known & (self.log_odds >= self._occupied_logit)

    def occupied(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, 3) float32 fixed-frame centres (m) of the occupied voxels and (K,) float32 their probabilities."""
        occ = torch.nonzero(self.occupied_mask())
        if self.corner is None:
            return np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
        centres = (occ.flip(1).numpy() + 0.5) * self.voxel_size + self.lower
        p = torch.sigmoid(self.log_odds[occ[:, 0], occ[:, 1], occ[:, 2]])
        return centres.astype(np.float32), p.numpy().astype(np.float32)

    def sample(self, points: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Occupied and known (both (M,) bool) at (M, 3) fixed-frame points (m): those of the voxel each lies in;
        outside the window, neither."""
        if self.corner is None:
            empty = torch.zeros(len(points), dtype=torch.bool)
            return empty, empty.clone()
        flat, inside = self._cells(np.asarray(points, dtype=np.float64))
        flat = flat.clamp(0, self.log_odds.numel() - 1)
        occ = self.occupied_mask().view(-1)[flat] & inside
        known = self.known.view(-1)[flat] & inside
        return occ, known

    def grid(self, z_min: float, z_max: float) -> tuple[np.ndarray, tuple[float, float]]:
        """The height band from ``z_min`` to ``z_max`` metres relative to the last cloud's sensor, projected:
        (ny, nx) int8 of :data:`OCCUPIED` (any voxel of the column's band occupied), :data:`FREE` (some known,
        none occupied) or :data:`UNKNOWN`, row-major with x along a row (``data[iy * nx + ix]``, as
        nav_msgs/OccupancyGrid), and the fixed-frame (x, y) of cell (0, 0)'s corner."""
        nz, ny, nx = self.shape
        if self.corner is None:
            return np.full((ny, nx), UNKNOWN, np.int8), (0.0, 0.0)
        lower = self.lower
        zc = lower[2] + (np.arange(nz) + 0.5) * self.voxel_size[2] - self.sensor_xyz[2]
        band = torch.from_numpy((zc >= z_min) & (zc <= z_max))
        out = np.full((ny, nx), UNKNOWN, np.int8)
        out[self.known[band].any(dim=0).numpy()] = FREE
        out[self.occupied_mask()[band].any(dim=0).numpy()] = OCCUPIED
        return out, (float(lower[0]), float(lower[1]))

    @property
    def nbytes(self) -> int:
        """Memory the map holds, bytes (fixed by ``size_m`` and the voxel size)."""
        return self.log_odds.numel() * self.log_odds.element_size() + self.known.numel()


def _shifted(grid: torch.Tensor, shift: np.ndarray, fill: float | bool) -> torch.Tensor:
    """[nz, ny, nx] ``grid`` seen from a window moved by ``shift`` (dx, dy, dz) voxels: new [k, j, i] holds old
    [k + dz, j + dy, i + dx]; what the old window did not hold is ``fill``."""
    out = torch.full_like(grid, fill)
    dst, src = [], []
    for n, s in zip(grid.shape, (int(shift[2]), int(shift[1]), int(shift[0]))):
        if abs(s) >= n:
            return out
        dst.append(slice(max(0, -s), n - max(0, s)))
        src.append(slice(max(0, s), n + min(0, s)))
    out[tuple(dst)] = grid[tuple(src)]
    return out
