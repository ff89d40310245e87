"""Online inference on one cloud at a time: what the ROS node computes, without ROS.

points -> range filter -> predict (nothing masked) -> occupied voxels: the input's own voxels (observed: probability
1) and every voxel the decoder puts at or above a threshold, except, beyond ``carve_beyond``, those the sweep's own
rays crossed (space it saw free); a bird's-eye occupancy grid over a height band, the stride-8 encoder voxels and,
on request, the dense BEV feature map.
"""
from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from occmae_core.model import native
from occmae_core.model.decoders import FoldedDenseDecoder, SparseLogits
from occmae_core.model.fast_encoder import FastEncoder, bf16_supported
from occmae_core.model.occmae import OccupancyMAE, Prediction
from occmae_core.rays import ray_crossings
from occmae_core.voxelize import occupied_coords, voxel_centers

#: What ``OnlinePredictor(encoder=...)`` accepts: spconv's own path, or the PyTorch gather-GEMM path in float32 or
#: bfloat16; "auto" is bfloat16 where the CPU multiplies it natively, else float32, and spconv on CUDA.
ENCODERS = ("auto", "spconv", "float32", "bfloat16")


#: The logit given to the input's own voxels (sigmoid 1 in float32).
OBSERVED_LOGIT = 40.0


@dataclass
class OnlineResult:
    """occupied_xyz: (K, 3) float32 voxel centres (m) with probability >= threshold, probabilities (K,), observed
    (K,) bool: the voxel holds a return of the cloud (the rest are the decoder's completions); grid: (ny, nx) int8, 0..100 occupancy of the height band, -1 outside [min_range, max_range];
    feature_xyz (M, 3) and features (M, 128): the stride-8 encoder output; bev_features: (256, ny/8, nx/8) or
    None; timings_ms: per stage."""

    occupied_xyz: np.ndarray
    probabilities: np.ndarray
    grid: np.ndarray
    feature_xyz: np.ndarray
    features: np.ndarray
    bev_features: np.ndarray | None
    input_points: int
    timings_ms: dict[str, float] = field(default_factory=dict)
    observed: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))

    def completions(self) -> np.ndarray:
        """(C, 3) float32 centres (m) of the published voxels that hold no return: what the local map takes from
        the node beside the cloud's returns (:meth:`~occmae_core.local_map.LocalMap.fuse`)."""
        return self.occupied_xyz[~self.observed]


class OnlinePredictor:
    """Per-cloud inference with the node's parameters.

    Args:
        model: a model in eval mode.
        threshold: probability at or above which a voxel is published as occupied.
        min_range, max_range: horizontal range of the input points kept, metres.
        bev_z_min, bev_z_max: height band (sensor frame, m) projected into the occupancy grid.
        keep_input: publish the input's own voxels as occupied (probability 1) whatever the decoder says of them:
            a return is an observation, and the decoder's job online is what the sweep did not see.
        encoder: one of ``ENCODERS`` (the fast paths agree with spconv within 1e-5 in float32 and 1e-2 of the
            largest feature in bfloat16: ``tests/test_fast_encoder.py``).
        fast_encoder, fast_decoder: the inference twins of another predictor of the same model and weights, to
            reuse (building them folds the weights; the decoder keeps its empty-grid output).
        carve_beyond: horizontal range (m) beyond which a voxel that a ray of this sweep crossed on its way from
            the sensor (the origin of the points' frame) to its return is never published, whatever the decoder
            says: the sweep saw through it. Infinity: nothing carved. The decoder cannot see rays, only returns;
            measured on real drives, its far completions land on such voxels often enough to fall below the
            input beyond 50 m, while nearer, grazing rays cross ground the other sweeps hold occupied, so the
            online stage picks the range per band on its training drives (``train.online_carve_beyond``).
        model_range: horizontal range (m) of the voxel centres that go through the model; the voxels beyond it
            (up to ``max_range``) are published as observed only, without completion, and their rays still carve.
            The encoder's cost falls with the voxels left out: the setting for a processor that cannot keep the
            sensor's pace at full range (``docs/results.md`` measures both sides). The stride-8 features then
            cover the range only. Infinity: every voxel.
    """

    def __init__(self, model: OccupancyMAE, threshold: float = 0.3, min_range: float = 0.0,
                 max_range: float = 1e9, bev_z_min: float = -1.5, bev_z_max: float = 1.0, keep_input: bool = True,
                 encoder: str = "auto", fast_encoder: FastEncoder | None = None,
                 fast_decoder: FoldedDenseDecoder | None = None, carve_beyond: float = math.inf,
                 model_range: float = math.inf):
        self.model = model.eval()
        self.encoder_kind = self.resolve_encoder(encoder, model.device)
        dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16}.get(self.encoder_kind)
        if dtype is not None and (fast_encoder is None or fast_encoder.dtype != dtype):
            # folding the weights costs a few ms: a caller that rebuilds the predictor hands the old one back
            fast_encoder = FastEncoder(model.encoder, dtype)
        self.fast_encoder = fast_encoder if dtype is not None else None
        # BatchNorm folded into the dense decoder's convolutions (a third less time, same logits within 1e-5)
        # (a caller that rebuilds the predictor hands the old one back, with its warmed-up empty-grid output)
        self.fast_decoder = None if model.sparse else (fast_decoder or FoldedDenseDecoder(model.decoder))
        self.keep_input = keep_input
        self.threshold, self.min_range, self.max_range = threshold, min_range, max_range
        self.carve_beyond, self.model_range = carve_beyond, model_range
        self.bev_z_min, self.bev_z_max = bev_z_min, bev_z_max
        v = model.config.voxel
        nz, ny, nx = v.sparse_shape
        zc = v.point_cloud_range[2] + (np.arange(nz) + 0.5) * v.voxel_size[2]
        self._band = torch.from_numpy((zc >= bev_z_min) & (zc <= bev_z_max))
        xc = v.point_cloud_range[0] + (np.arange(nx) + 0.5) * v.voxel_size[0]
        yc = v.point_cloud_range[1] + (np.arange(ny) + 0.5) * v.voxel_size[1]
        r = np.hypot(xc[None, :], yc[:, None])
        self._outside = (r < min_range) | (r > max_range)
        self._column_range = torch.from_numpy(r)  # [ny, nx] horizontal range of each column's centre, m

    def encoder_description(self) -> str:
        """What runs the encoder, in words: ``spconv``, or the fast path's dtype, backend and instruction set
        (``bfloat16, native kernels (avx512-bf16)``; ``float32, PyTorch (native kernels unavailable: <why>)``)."""
        if self.fast_encoder is None:
            return self.encoder_kind
        if self.fast_encoder.backend == "native":
            return f"{self.encoder_kind}, native kernels ({native.isa()})"
        why = self.fast_encoder.native_unfit
        return f"{self.encoder_kind}, PyTorch" + (f" (native kernels unavailable: {why})" if why else "")

    def compute_path(self) -> dict[str, str]:
        """The path the encoder runs, for start-up lines, diagnostics and benchmark rows, so that two measurements
        can be compared: ``precision`` (float32, bfloat16), ``backend`` (native, PyTorch, spconv) and
        ``instruction_set``: the native build's (avx512-bf16, avx512, avx2, neon, portable) where it runs, else
        what PyTorch's CPU kernels use (``torch.backends.cpu.get_cpu_capability()``, e.g. AVX2), or the device."""
        if self.fast_encoder is None:
            precision, backend = "float32", "spconv"
        else:
            precision = self.encoder_kind
            backend = "native" if self.fast_encoder.backend == "native" else "PyTorch"
        if self.model.device.type != "cpu":
            isa = self.model.device.type
        elif backend == "native":
            isa = native.isa()
        else:
            isa = torch.backends.cpu.get_cpu_capability()
        return {"precision": precision, "backend": backend, "instruction_set": isa}

    @staticmethod
    def resolve_encoder(name: str, device: torch.device) -> str:
        """``name`` with "auto" resolved for ``device``; ValueError naming the choices for an unknown one."""
        if name not in ENCODERS:
            raise ValueError(f"encoder {name!r}; choose one of {', '.join(ENCODERS)}")
        if device.type != "cpu":
            return "spconv"  # the gather-GEMM path is for CPUs; spconv's CUDA kernels are the fast path there
        if name == "auto":
            return "bfloat16" if bf16_supported() else "float32"
        return name

    def process(self, points: np.ndarray, want_bev_features: bool = False, want_occupancy: bool = True
                ) -> OnlineResult:
        """``points``: (N, C) float32 in the model's feature order (x, y, z first). ``want_occupancy=False``
        skips the decoder (features only): the occupancy fields of the result are then empty."""
        t0 = time.perf_counter()
        pts = self.in_range(points)
        t1 = time.perf_counter()
        with self._precision():
            pred = self.model.predict([torch.from_numpy(np.ascontiguousarray(pts))], decode=want_occupancy,
                                      encoder=self.fast_encoder, sparse_output=True, decoder=self.fast_decoder,
                                      encode_within=self.model_range)
        t2 = time.perf_counter()
        observed = np.zeros(0, bool)
        if want_occupancy:
            seen = self._input_voxels(pred, pts)
            if pred.sparse is not None:
                xyz, p, grid, occ = self._sparse_occupancy(pred.sparse, pts, seen)
            else:
                xyz, p, grid, occ = self._occupancy(self._final_logits(pred.logits[0], pts, seen))
            observed = self._holding_returns(occ, seen).numpy()
        else:
            xyz, p, grid = np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.full(self._outside.shape, -1, np.int8)
        t3 = time.perf_counter()
        enc = pred.encoded
        bev = None
        nz8, ny8, nx8 = self._stride8_shape()
        if want_bev_features:
            if enc is None:
                bev = np.zeros((self.model.encoder.num_point_features * nz8, ny8, nx8), np.float32)
            else:
                dense = enc.dense()[0]  # [128, 2, ny/8, nx/8]
                bev = dense.reshape(-1, dense.shape[-2], dense.shape[-1]).numpy()  # OpenPCDet HeightCompression
        if enc is None:
            feats = np.zeros((0, self.model.encoder.num_point_features), np.float32)
            fxyz = np.zeros((0, 3), np.float32)
        else:
            feats, fxyz = enc.features.detach().numpy(), self._stride8_centres(enc.indices)
        t4 = time.perf_counter()
        timings = dict(filter=(t1 - t0) * 1e3, model=(t2 - t1) * 1e3, occupancy=(t3 - t2) * 1e3,
                       features=(t4 - t3) * 1e3)
        return OnlineResult(xyz, p, grid, fxyz, feats, bev, len(pts), timings, observed)

    def warm_up(self) -> float:
        """Run the whole path on two synthetic sweeps (ground over the whole grid, then a small patch near the
        sensor: the dense decoder's whole-grid and cropped paths) so that the first real clouds do not pay for
        first-call allocations and the cropped decoder's empty-grid output (measured on the sample bag: the first
        cloud 122 ms, the fifth 52 ms). Returns the time it took, in ms; the outputs are discarded."""
        v = self.model.config.voxel
        x0, y0, z0, x1, y1, _ = v.point_cloud_range
        gx, gy = np.meshgrid(np.arange(x0 + 0.5, x1, 1.0), np.arange(y0 + 0.5, y1, 1.0))
        ground = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z0 + 0.25 * (v.point_cloud_range[5] - z0))], 1)
        patch = ground[np.hypot(ground[:, 0], ground[:, 1]) < 10.0]
        width = len(self.model.config.features.channels)
        t0 = time.perf_counter()
        for xyz in (ground, patch):
            pts = np.zeros((len(xyz), width), np.float32)
            pts[:, :3] = xyz
            self.process(pts, want_bev_features=True)
        return (time.perf_counter() - t0) * 1e3

    def _stride8_shape(self) -> tuple[int, int, int]:
        nz, ny, nx = self.model.config.voxel.sparse_shape
        return 2, ny // 8, nx // 8

    def in_range(self, points: np.ndarray) -> np.ndarray:
        """The points within [min_range, max_range] horizontally (``points`` itself where all of them are)."""
        r2 = np.square(points[:, 0]) + np.square(points[:, 1])  # squared: no square root per point
        keep = (r2 >= self.min_range ** 2) & (r2 <= self.max_range ** 2)
        return points if keep.all() else points[keep]

    def occupancy_logits(self, points: np.ndarray) -> torch.Tensor:
        """[nz, ny, nx] logits of what :meth:`process` publishes (the input's voxels at ``OBSERVED_LOGIT`` when
        ``keep_input``); a voxel is published where its logit is at least ``logit(threshold)``."""
        pts = self.in_range(points)
        with self._precision():
            pred = self.model.predict([torch.from_numpy(np.ascontiguousarray(pts))], encoder=self.fast_encoder,
                                      decoder=self.fast_decoder, encode_within=self.model_range)
        return self._final_logits(pred.logits[0].float(), pts, self._input_voxels(pred, pts))

    def _precision(self):
        """bfloat16 autocast for the sparse decoder when the encoder runs in bfloat16 (its gathers and matrix
        products: 2x faster, measured); float32 otherwise."""
        if self.encoder_kind == "bfloat16" and self.model.sparse:
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _input_voxels(self, pred: Prediction | None, pts: np.ndarray) -> torch.Tensor:
        """(K, 3) long (z, y, x) of the voxels holding ``pts``: the voxelizer's own (``pred.voxels``, those beyond
        ``model_range`` included) when its cap left none out (the same float32 indices; computing them again costs
        5 ms on a 64-beam sweep), else every one of them again."""
        v = None if pred is None else pred.voxels
        if v is not None and len(v.coords) < self.model.config.voxel.max_voxels_test:
            return v.coords[:, 1:].long()
        return occupied_coords(torch.from_numpy(np.ascontiguousarray(pts[:, :3])), self.model.config.voxel).long()

    def _keys(self, zyx: torch.Tensor) -> torch.Tensor:
        """(K,) long flat indices into [nz, ny, nx] (z-major) of (K, 3) (z, y, x) voxels."""
        _, ny, nx = self.model.config.voxel.sparse_shape
        zyx = zyx.long()
        return (zyx[:, 0] * ny + zyx[:, 1]) * nx + zyx[:, 2]

    def _zyx(self, keys: torch.Tensor) -> torch.Tensor:
        """(K, 3) long (z, y, x) of (K,) flat indices (the inverse of :meth:`_keys`)."""
        _, ny, nx = self.model.config.voxel.sparse_shape
        return torch.stack([keys // (ny * nx), keys // nx % ny, keys % nx], dim=1)

    @staticmethod
    def _among(keys: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(K,) bool: ``mask`` (a :meth:`_mask` table) at ``keys``; False beyond the table (the sparse decoder's
        extra top layer, which holds no return and is never carved)."""
        inside = keys < len(mask)
        out = torch.zeros(len(keys), dtype=torch.bool)
        out[inside] = mask[keys[inside]]
        return out

    @property
    def _threshold_logit(self) -> float:
        """logit(threshold): a voxel is published where its logit is at least this."""
        return float(torch.logit(torch.tensor(min(max(self.threshold, 1e-6), 1 - 1e-6))))

    def _mask(self, keys: torch.Tensor) -> torch.Tensor:
        """Flat bool grid of the range's layers [nz * ny * nx], True at ``keys``: a lookup table that answers "is
        this voxel among them" for any number of voxels in one gather (``torch.isin`` sorts: 6 ms for 40k voxels
        against 30k on a 64-beam sweep, the table under 1 ms)."""
        nz = self.model.config.voxel.grid_size[2]
        _, ny, nx = self.model.config.voxel.sparse_shape
        mask = torch.zeros(nz * ny * nx, dtype=torch.bool)
        mask[keys] = True
        return mask

    def _crossed(self, pts: np.ndarray) -> torch.Tensor | None:
        """Flat indices (z-major, range's layers; repeats possible, the returns' own voxels among them) of the
        voxels beyond ``carve_beyond`` horizontally (the voxel's centre) that a ray of ``pts`` (N, >= 3, sensor
        frame, m) crossed; None when nothing is carved. Only the rays that reach beyond the range are traversed."""
        if not math.isfinite(self.carve_beyond) or len(pts) == 0:
            return None
        _, ny, nx = self.model.config.voxel.sparse_shape
        flat = ray_crossings(np.zeros(3), pts[:, :3], self.model.config.voxel, min_range=self.carve_beyond)
        return flat[self._column_range.view(-1)[flat % (ny * nx)] >= self.carve_beyond]

    def carved_indices(self, pts: np.ndarray, seen: torch.Tensor | None = None) -> torch.Tensor | None:
        """The voxels not to publish, as flat indices into [nz, ny, nx] (the range's layers; unique, ascending):
        beyond ``carve_beyond`` horizontally (the voxel's centre), crossed by a ray of ``pts`` (N, >= 3, sensor
        frame, m), holding no return (``seen``: (K, 3) (z, y, x) of the voxels holding ``pts``, if known). None
        when nothing is carved. No grid of the volume's values is built."""
        flat = self._crossed(pts)
        if flat is None or len(flat) == 0:
            return flat
        voxel = self.model.config.voxel
        if seen is None:
            # returns in those voxels: a point lies at most half a voxel diagonal nearer than its voxel's centre
            r = np.hypot(pts[:, 0], pts[:, 1])
            near = pts[r >= self.carve_beyond - 0.5 * float(np.hypot(*voxel.voxel_size[:2])), :3]
            seen = occupied_coords(torch.from_numpy(np.ascontiguousarray(near)), voxel).long()
        carved = self._mask(flat)
        carved[self._keys(seen)] = False
        return torch.from_numpy(np.flatnonzero(carved.numpy()))

    def carved(self, pts: np.ndarray) -> torch.Tensor | None:
        """:meth:`carved_indices` as a bool grid [nz, ny, nx]."""
        flat = self.carved_indices(pts)
        if flat is None:
            return None
        nz = self.model.config.voxel.grid_size[2]
        _, ny, nx = self.model.config.voxel.sparse_shape
        return self._mask(flat).view(nz, ny, nx)

    def _final_logits(self, logits: torch.Tensor, pts: np.ndarray, seen: torch.Tensor | None = None
                      ) -> torch.Tensor:
        """The range's layers of [41, ny, nx] ``logits`` (modified in place): the voxels :meth:`carved` names
        certain empty, then the input's own voxels (``seen``, (K, 3) (z, y, x); default: those of ``pts``) certain
        occupied when ``keep_input``. The top layer
        (OpenPCDet's sparse shape is one voxel higher than the point-cloud range) is left out: no point can fall
        there, and what the decoder says of it is an artefact."""
        logits = logits[:self.model.config.voxel.grid_size[2]]
        seen = self._input_voxels(None, pts) if seen is None else seen
        flat = logits.view(-1)
        if self.keep_input:
            # every voxel a ray crossed, the returns' own among them, which are set certain occupied next: no need
            # to take them out first
            crossed = self._crossed(pts)
            if crossed is not None:
                flat[crossed] = -OBSERVED_LOGIT
            if len(seen):
                flat[self._keys(seen)] = OBSERVED_LOGIT
        else:
            carved = self.carved_indices(pts, seen)  # a return's voxel keeps the decoder's word
            if carved is not None:
                flat[carved] = -OBSERVED_LOGIT
        return logits

    def _occupancy(self, logits: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray, torch.Tensor]:
        """Occupied voxel centres, their probabilities, the BEV grid and the voxels ((K, 3) long z, y, x) from
        [nz, ny, nx] final logits. Sigmoid is monotonic: the logits are thresholded and max-projected, and only
        the results go through the sigmoid."""
        logits = logits.detach().cpu()
        nz, ny, nx = logits.shape
        values = logits.contiguous().view(-1)
        flat = torch.from_numpy(np.flatnonzero(values.numpy() >= self._threshold_logit))  # half torch.nonzero's time
        occ = self._zyx(flat)
        xyz = voxel_centers(occ, self.model.config.voxel).numpy()
        p = torch.sigmoid(values[flat]).numpy().astype(np.float32)
        band = self._band[:nz]
        if bool(band.any()):
            layers = torch.nonzero(band).view(-1)
            z0, z1 = int(layers[0]), int(layers[-1]) + 1  # the band is one run of layers: a slice, no copy
            grid = np.round(torch.sigmoid(logits[z0:z1].amax(dim=0)).numpy() * 100.0).astype(np.int8)
        else:
            grid = np.zeros((ny, nx), np.int8)
        grid[self._outside] = -1
        return xyz, p, grid, occ

    def _sparse_occupancy(self, proposals: SparseLogits, pts: np.ndarray, seen: torch.Tensor | None = None
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, torch.Tensor]:
        """As :meth:`_occupancy` from the sparse decoder's proposals, without a grid of the volume's values: the
        input's voxels (``seen``, as in :meth:`_final_logits`) join them at ``OBSERVED_LOGIT`` (when
        ``keep_input``), every other voxel is empty."""
        _, ny, nx = self.model.config.voxel.sparse_shape
        seen = self._input_voxels(None, pts) if seen is None else seen
        coords, logits = proposals.coords[:, 1:].long(), proposals.logits.float()
        if self.keep_input and len(seen):
            keys = torch.cat([self._keys(coords), self._keys(seen)])
            values = torch.cat([logits, torch.full((len(seen),), OBSERVED_LOGIT)])
            keys, inverse = torch.unique(keys, return_inverse=True)
            logits = torch.full((len(keys),), -float("inf")).scatter_reduce_(0, inverse, values, "amax")
            coords = self._zyx(keys)
        carved = self.carved_indices(pts, seen)
        if carved is not None and len(carved):
            logits = logits.masked_fill(self._among(self._keys(coords), self._mask(carved)), -float("inf"))
        sel = logits >= self._threshold_logit
        occ = coords[sel]
        xyz = voxel_centers(occ, self.model.config.voxel).numpy().astype(np.float32)
        p = torch.sigmoid(logits[sel]).numpy().astype(np.float32)
        in_band = self._band[coords[:, 0]]
        cells = (coords[in_band, 1] * nx + coords[in_band, 2])
        band = torch.zeros(ny * nx).scatter_reduce_(0, cells, torch.sigmoid(logits[in_band]), "amax")
        grid = np.round(band.view(ny, nx).numpy() * 100.0).astype(np.int8)
        grid[self._outside] = -1
        return xyz, p, grid, occ

    def _holding_returns(self, occ: torch.Tensor, seen: torch.Tensor) -> torch.Tensor:
        """(K,) bool: which of the (K, 3) (z, y, x) published voxels are among ``seen`` (the input's voxels)."""
        return self._among(self._keys(occ), self._mask(self._keys(seen)))

    def _stride8_centres(self, indices: torch.Tensor) -> np.ndarray:
        """(M, 3) metres of stride-8 voxels (b, z, y, x): x, y at 8 voxels per cell; z over the 2 output layers."""
        v = self.model.config.voxel
        idx = indices[:, 1:].numpy().astype(np.float32)
        zr = v.point_cloud_range[5] - v.point_cloud_range[2]
        out = np.empty((len(idx), 3), np.float32)
        out[:, 0] = v.point_cloud_range[0] + (idx[:, 2] + 0.5) * v.voxel_size[0] * 8
        out[:, 1] = v.point_cloud_range[1] + (idx[:, 1] + 0.5) * v.voxel_size[1] * 8
        out[:, 2] = v.point_cloud_range[2] + (idx[:, 0] + 0.5) * zr / 2
        return out

    @property
    def grid_resolution(self) -> float:
        return float(self.model.config.voxel.voxel_size[0])

    @property
    def grid_origin(self) -> tuple[float, float]:
        r = self.model.config.voxel.point_cloud_range
        return float(r[0]), float(r[1])

    @property
    def voxel_size(self) -> tuple[float, float, float]:
        return tuple(self.model.config.voxel.voxel_size)  # type: ignore[return-value]
