"""A rolling local map for planners: the node's per-cloud occupancy fused over time in a fixed frame.

Per cloud (:meth:`LocalMap.fuse`), the cloud's returns and the node's completions (the voxels it publishes that
hold no return) are moved into the fixed frame at the cloud's pose. Every map voxel's log-odds decays by a factor,
then changes once:

- ``hit`` where a return lands (a voxel that read free first forgets it),
- ``completion`` where the decoder publishes a voxel that holds no return (what the sweep did not see), or
  ``crossed_completion`` where a ray of the same cloud crossed that voxel (the two disagree),
- ``miss`` (negative) where a ray from the sensor to a return crossed and the cloud publishes nothing,

and is clamped to [clamp_min, clamp_max]: OctoMap's rule with a decay and the decoder's completions as a weaker
kind of hit (:class:`~occmae_core.config.MapConfig` holds the values, and why they differ from OctoMap's). A voxel that no ray and no output has reached stays unknown. The map is a dense
grid of ``size_m`` around the sensor, axis-aligned in the fixed frame, that follows the sensor a whole voxel at a
time (what leaves the window is forgotten), so memory and time per cloud are the same after a minute or an hour.
The rays are traversed by :mod:`occmae_core.rays` (the ground truth's exact traversal, one ray per lattice cell of
returns).
"""
from __future__ import annotations

import math
import time
import warnings

import numpy as np
import torch

from occmae_core.config import MapConfig, VoxelConfig
from occmae_core.model import native
from occmae_core.rays import ray_mask

#: values of :meth:`LocalMap.grid`, nav2's trinary costmap convention (its static layer reads 100 as lethal, -1 as
#: unknown and anything else as free)
OCCUPIED, FREE, UNKNOWN = 100, 0, -1


class LocalMap:
    """Log-odds occupancy in a window that follows the sensor.

    Args:
        voxel_size: (vx, vy, vz) metres: the node's own voxels (the checkpoint's ``voxel.voxel_size``).
        config: window, log-odds and threshold.
        use_native: False for the PyTorch path of every step (the native kernels' where they build, by default:
            the same map but for returns within float32's rounding of a voxel's face).

    Attributes:
        log_odds: [nz, ny, nx] float32; ``known``: [nz, ny, nx] bool, True once a ray or an output reached the
            voxel. ``corner``: (3,) int64 lattice index (x, y, z) of voxel [0, 0, 0]: window voxel [k, j, i] holds
            the fixed-frame points p with floor(p / voxel_size) == corner + (i, j, k). None before the first cloud.
    """

    def __init__(self, voxel_size: tuple[float, float, float], config: MapConfig | None = None,
                 use_native: bool | None = None):
        self.config = config or MapConfig()
        self.use_native = use_native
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
        self._slot: torch.Tensor | None = None  # the native grouping's -1 grid, kept from cloud to cloud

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
            if self._native():  # in place: a new 13 MB window per move costs about four times the move
                native.shift_zero(self.log_odds, shift)
                native.shift_zero(self.known, shift)
            else:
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
        local = torch.from_numpy((np.asarray(points, dtype=np.float64) - self.lower).astype(np.float32))
        return self._flat([local[:, 0], local[:, 1], local[:, 2]])

    def _flat(self, axes: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """As :meth:`_cells` for the x, y and z columns ((M,) float32 each) of points relative to the window's
        lower corner, m (float32 is exact to far below a voxel over the window)."""
        nz, ny, nx = self.shape
        flat = torch.zeros(len(axes[0]), dtype=torch.long)
        inside = torch.ones(len(axes[0]), dtype=torch.bool)
        for v, n, stride, size in zip(axes, (nx, ny, nz), (1, nx, nx * ny), self.voxel_size):
            i = torch.floor(v * (1.0 / float(size))).long()
            inside &= (i >= 0) & (i < n)
            flat += i * stride
        return flat, inside

    def _native(self) -> bool:
        return self.use_native is not False and native.library() is not None

    def returns_by_voxel(self, returns: np.ndarray, pose: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """The window voxels that hold (N, >= 3) sensor-frame ``returns`` at ``pose`` (4, 4): (G,) flat indices,
        in no particular order, and (G, 3) float32 the mean of each one's returns in the window's corner frame, m
        (one hit and one ray end per voxel); returns beyond the window, non-finite ones and (0, 0, 0), which
        drivers write for no return, are left out. By the native kernels where they build, else in PyTorch (the
        same voxels but where a return lies within float32's rounding of a voxel's face)."""
        points = np.ascontiguousarray(returns, dtype=np.float32)
        if self._native():
            corner = np.concatenate([pose[:3, :3], (pose[:3, 3] - self.lower)[:, None]], axis=1)
            with warnings.catch_warnings():  # a message's read-only buffer, which the kernel only reads
                warnings.simplefilter("ignore", UserWarning)
                rows = torch.from_numpy(points)
            if self._slot is None:
                self._slot = torch.full(self.shape, -1, dtype=torch.int32)
            return native.window_cells(rows, torch.from_numpy(np.ascontiguousarray(corner)),
                                       torch.from_numpy(self.voxel_size), self.shape, self._slot)
        flat, inside = self._flat(ends := self._to_window(points[:, :3], pose))
        xyz = torch.from_numpy(points[:, :3])
        inside &= torch.isfinite(xyz).all(dim=1) & (xyz != 0).any(dim=1)
        # returns beyond the window share the key -1, the first after sorting (cheaper than selecting the others:
        # most are inside)
        hits, group = torch.unique(flat.masked_fill_(~inside, -1), return_inverse=True)
        count = torch.bincount(group, minlength=len(hits)).clamp(min=1).to(torch.float32)
        means = torch.stack([torch.zeros(len(hits)).index_add_(0, group, v) / count for v in ends], dim=1)
        if len(hits) and int(hits[0]) < 0:
            hits, means = hits[1:], means[1:]
        return hits, means

    def _to_window(self, points: np.ndarray, pose: np.ndarray) -> list[torch.Tensor]:
        """x, y and z columns ((N,) float32 each) of (N, >= 3) sensor-frame points moved by ``pose`` (4, 4) into
        the window's corner frame, m: column by column, three times faster than a matrix product of (N, 3)."""
        p = torch.from_numpy(np.asarray(points, dtype=np.float32))
        offset = pose[:3, 3] - self.lower
        out = []
        for row, shift in zip(pose[:3, :3], offset):
            v = p[:, 0] * float(row[0])
            v += p[:, 1] * float(row[1])
            v += p[:, 2] * float(row[2])
            v += float(shift)
            out.append(v)
        return out

    # ------------------------------------------------------------------ fusion
    def fuse(self, returns: np.ndarray, completions: np.ndarray, pose: np.ndarray) -> dict[str, float]:
        """Fuse one cloud: its returns and the node's completions of it.

        Args:
            returns: (N, >= 3) the cloud's points (x, y, z first), sensor frame, m. Each is a hit in the map voxel
                it lies in, and one ray is cast from the sensor to each map voxel holding returns (to their mean);
                returns beyond the window do neither.
            completions: (K, 3) centres of the voxels the node publishes that hold no return
                (``OnlineResult.completions()``: ``~/occupancy``'s points whose ``observed`` is 0), sensor frame, m.
            pose: (4, 4) the sensor in the fixed frame at the cloud's stamp.

        The returns go in themselves, not the node's voxels that hold them: the node's voxels lie on the sensor's
        lattice, which the sensor's motion shifts and turns against the map's, so a voxel's centre falls in a map
        voxel that its returns may miss by up to half a voxel (measured: such voxels held cells a moving car left
        for as long as it drove beside the sensor).

        Returns the stages' times in ms (``follow``, ``rays``, ``update``).
        """
        t0 = time.perf_counter()
        pose = np.asarray(pose, dtype=np.float64)
        origin = pose[:3, 3]
        self.follow(origin)
        self.sensor_xyz = origin.copy()
        hits, means = self.returns_by_voxel(returns, pose)
        flat, inside = self._flat(self._to_window(np.asarray(completions).reshape(-1, 3), pose))
        completed = flat[inside]
        t1 = time.perf_counter()
        crossed = ray_mask(origin - self.lower, means.numpy(), self.window(), self.use_native,
                           grouped=True).view(-1)
        t2 = time.perf_counter()
        c = self.config
        log_odds, known = self.log_odds.view(-1), self.known.view(-1)
        before_completed, before_hits = log_odds[completed], log_odds[hits]
        if self._native():
            native.map_decay_miss(log_odds, known, crossed, c.decay, c.miss, c.clamp_min, c.clamp_max)
        else:
            if c.decay != 1.0:
                log_odds *= c.decay
            log_odds += torch.zeros(len(log_odds)).masked_fill_(crossed, c.miss)
            log_odds.clamp_(c.clamp_min, c.clamp_max)
            known |= crossed
        # the voxels the cloud completes, then those it hits (a hit wins), from their values before the decay
        completion = torch.where(crossed[completed], c.crossed_completion, c.completion)
        log_odds[completed] = (before_completed * c.decay + completion).clamp_(c.clamp_min, c.clamp_max)
        # a return is a surface now, whatever read free before
        log_odds[hits] = ((before_hits * c.decay).clamp(min=0.0) + c.hit).clamp_(c.clamp_min, c.clamp_max)
        known[completed] = True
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
        xyz, p, _ = self._read(torch.zeros(self.shape[0], dtype=torch.bool))
        return xyz, p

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
        _, _, cells, origin = self.read(z_min, z_max)
        return cells, origin

    def read(self, z_min: float, z_max: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, float]]:
        """What a node publishes, from one pass over the map: :meth:`occupied`'s centres and probabilities, then
        :meth:`grid`'s cells and origin for the band ``z_min`` .. ``z_max`` (m from the sensor)."""
        nz = self.shape[0]
        if self.corner is None:  # nothing fused yet: no voxels, every cell unknown
            return (*self._read(torch.zeros(nz, dtype=torch.bool)), (0.0, 0.0))
        zc = self.lower[2] + (np.arange(nz) + 0.5) * self.voxel_size[2] - self.sensor_xyz[2]
        xyz, p, cells = self._read(torch.from_numpy((zc >= z_min) & (zc <= z_max)))
        return xyz, p, cells, (float(self.lower[0]), float(self.lower[1]))

    def _read(self, band: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The occupied voxels' (K, 3) float32 centres (m, fixed frame) and (K,) float32 probabilities, and the
        (ny, nx) int8 grid of the slices where ``band`` ((nz,) bool), in one pass."""
        nz, ny, nx = self.shape
        if self.corner is None:
            return np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.full((ny, nx), UNKNOWN, np.int8)
        if self._native():
            flat, state = native.map_read(self.log_odds, self.known, self._occupied_logit, band)
        else:
            occ = self.occupied_mask()
            flat = torch.nonzero(occ.view(-1)).view(-1)
            state = self.known[band].any(dim=0).to(torch.uint8) + occ[band].any(dim=0).to(torch.uint8)
        cell = torch.stack([flat % nx, flat // nx % ny, flat // (nx * ny)], dim=1).numpy()  # (x, y, z) indices
        centres = ((cell + 0.5) * self.voxel_size + self.lower).astype(np.float32)
        p = torch.sigmoid(self.log_odds.view(-1)[flat]).numpy()
        cells = np.array([UNKNOWN, FREE, OCCUPIED], np.int8)[state.numpy()]  # state 0 unknown, 1 known, 2 occupied
        return centres, p, cells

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
