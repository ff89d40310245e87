"""Occupancy-MAE: mask occupied voxels by range, encode the visible ones with SECOND's sparse backbone, decode
the occupancy of the whole grid, and score it with a focal loss.

    voxels  = voxelize(points)                  # OpenPCDet semantics, capped for the encoder
    masked  = range_aware_mask(voxels)          # 90 / 70 / 50 % of the voxels within 30 / 50 / beyond 50 m
    encoded = encoder(voxels[~masked])          # VoxelBackBone8x, stride 8
    logits  = decoder(encoded)                  # [B, 41, ny, nx]
            + shortcut(voxels[~masked])         # learned 3x3x3 filter over the visible voxels (not in the paper)
    target  = occupancy(points)                 # every occupied voxel, no cap
    loss    = focal_loss(logits, target)
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import spconv.pytorch as spconv
import torch
import torch.nn.functional as F
from torch import nn

from occmae_core.config import OccMAEConfig, VoxelConfig
from occmae_core.masking import band_index, horizontal_range, range_aware_mask
from occmae_core.model import native
from occmae_core.model.decoders import DenseDecoder, SparseDecoder, SparseLogits, Stage, contains, pooled_keys
from occmae_core.model.encoder import VoxelBackBone8x
from occmae_core.model.fast_encoder import DENSE_TABLE_LIMIT, LevelIndex
from occmae_core.model.losses import focal_loss
from occmae_core.voxelize import Voxelizer, Voxels, occupied_coords


#: The logit :meth:`OccupancyMAE.predict` gives every voxel of a batch without a single voxel in range.
EMPTY_LOGIT = -30.0


@dataclass
class TrainOutput:
    """loss: scalar; logits: [B, 41, ny, nx]; target, visible, masked: bool grids of the same shape (masked =
    occupied voxels the encoder did not see); metrics: floats for logging. The sparse decoder makes no grid:
    the four grids are None and ``stages`` holds its proposals level by level."""

    loss: torch.Tensor
    logits: torch.Tensor | None
    target: torch.Tensor | None
    visible: torch.Tensor | None
    masked: torch.Tensor | None
    metrics: dict[str, float]
    stages: list[Stage] | None = None


@dataclass
class Prediction:
    """logits: [B, 41, ny, nx] occupancy logits; encoded: the stride-8 sparse tensor (128 channels);
    multi_scale: x_conv1..x_conv4 sparse tensors; voxels: the input voxels (the encoder's, unless
    ``encode_within`` left some out); sparse: the sparse decoder's
    proposals when asked for instead of the grid (``logits`` is then None). A batch without any voxel in range has
    ``encoded`` None, no multi-scale features, and every logit at ``EMPTY_LOGIT`` (no proposal)."""

    logits: torch.Tensor | None
    encoded: spconv.SparseConvTensor | None
    multi_scale: dict[str, spconv.SparseConvTensor]
    voxels: Voxels
    sparse: SparseLogits | None = None

    @property
    def probabilities(self) -> torch.Tensor:
        """[B, 41, ny, nx] sigmoid of the logits (computed on each access: the grid has millions of voxels)."""
        return torch.sigmoid(self.logits)


class VisibleShortcut(nn.Module):
    """A learned 3 x 3 x 3 filter over the visible voxels at full resolution, one per masking band, whose output
    is added to the decoder's logits on the visible voxels dilated by one (the dilation baseline's support); a
    visible voxel is ``x_conv1``'s index set, which is the encoder's input.

    Why: the decoder sees the scene only through stride-8 features (3.2 m cells in the realtime preset) and cannot
    place a voxel next to a visible one before it has learned to encode sub-cell positions, which takes far more
    steps than a short run has. The shortcut is a learned "surfaces continue": the input of each visible voxel is
    the one-hot of its range band (the masking ratio, and so the meaning of a visible neighbour, changes at the
    band edges); every weight starts at ``init`` logits per visible neighbour and is trained with the rest (it
    learns, for instance, that beyond 30 m a neighbour in the same horizontal layer counts more than one above
    or below). It belongs to the decoder: export leaves it behind with the decoder.
    """

    def __init__(self, init: float, voxel: VoxelConfig, band_edges: tuple[float, ...]):
        super().__init__()
        self.voxel, self.band_edges = voxel, tuple(band_edges)
        # [band, dz, dy, dx]: what a visible voxel of that band at offset (dz-1, dy-1, dx-1) adds to a voxel
        self.weight = nn.Parameter(torch.full((len(self.band_edges) + 1, 3, 3, 3), float(init)))
        self.register_buffer("offsets", torch.cartesian_prod(*[torch.arange(-1, 2)] * 3), persistent=False)

    def add_to(self, logits: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        """``logits`` [B, nz, ny, nx] plus the shortcut of the visible voxels ``coords`` ((M, 4) int (b, z, y, x)),
        added in place: 27 scatter-adds per visible voxel, no second dense grid (the kitti preset's output has
        92 M voxels) and no kernel map (spconv's SparseConv3d took 32 ms for this on a 15k-voxel scan, this 6 ms)."""
        logits = logits.contiguous()  # a no-op for the decoder's output
        band = band_index(horizontal_range(coords, self.voxel), self.band_edges)
        values = self.weight.reshape(len(self.weight), 27)[band]  # (M, 27)
        _, nz, ny, nx = logits.shape
        # the grid's top layer (OpenPCDet's sparse_shape is one higher than the range) holds no point: keep it out
        height = min(nz, self.voxel.grid_size[2])
        if logits.dtype == torch.float32 and native.serves(logits):  # the same adds in one native loop (5 -> 0.5 ms)
            return native.shortcut_add(logits, coords.to(torch.int32).contiguous(),
                                       values.float().contiguous(), height)
        c = coords.long()
        z, y, x = (c[:, i, None] - self.offsets[None, :, i - 1] for i in (1, 2, 3))  # (M, 27) each
        inside = (z >= 0) & (z < height) & (y >= 0) & (y < ny) & (x >= 0) & (x < nx)
        flat = ((c[:, 0, None] * nz + z) * ny + y) * nx + x
        # out-of-grid contributions become zeros added at index 0: no boolean indexing, which cost 2/3 of the time
        logits.view(-1).index_add_(0, torch.where(inside, flat, 0).view(-1),
                                   (values * inside).to(logits.dtype).view(-1))
        return logits

    def at(self, voxels: torch.Tensor, visible: LevelIndex) -> torch.Tensor:
        """(K,) what :meth:`add_to` adds at (K, 4) ``voxels`` (the sparse decoder's full-resolution proposals) for
        the visible voxels of ``visible``. On a small volume (at most ``DENSE_TABLE_LIMIT`` cells) by
        :meth:`add_to` into a zero grid, read at ``voxels`` (6 ms on the realtime grid); on a larger one without a
        grid of the volume (the kitti grid's would be 370 MB a forward): each visible neighbour u = v + offset gives
        the weight of u's band at that offset (21 ms on the realtime grid, measured)."""
        v = voxels.long()
        shape = (visible.batch_size, *visible.shape)
        if math.prod(shape) <= DENSE_TABLE_LIMIT:
            grid = self.add_to(torch.zeros(shape, device=v.device), visible.coords)
            return grid[v[:, 0], v[:, 1], v[:, 2], v[:, 3]]
        rows = visible.rows(visible.tap_keys(v, (3, 3, 3), (1, 1, 1), (1, 1, 1)))  # (K, 27)
        band = band_index(horizontal_range(visible.coords, self.voxel), self.band_edges)
        band = torch.cat([band, band.new_zeros(1)])[rows]  # a missing neighbour reads band 0, masked below
        values = self.weight.reshape(len(self.weight), 27)[band, torch.arange(27)]
        return (values * (rows != visible.missing)).sum(dim=1)


class OccupancyMAE(nn.Module):
    """The whole model for one configuration (see :class:`~occmae_core.config.OccMAEConfig`)."""

    def __init__(self, config: OccMAEConfig):
        super().__init__()
        self.config = config.validate()
        self.encoder = VoxelBackBone8x(config.features.num_features, config.voxel.sparse_shape)
        dc = config.decoder
        if dc.kind == "sparse":
            self.decoder = SparseDecoder(self.encoder.num_point_features, dc.prior_probability, dc.zero_init,
                                         config.voxel.sparse_shape, config.voxel.grid_size[2], dc.keep_threshold,
                                         dc.max_keep)
        else:
            self.decoder = DenseDecoder(self.encoder.num_point_features, dc.prior_probability, dc.zero_init)
        self.shortcut = (VisibleShortcut(dc.shortcut_init, config.voxel, config.masking.band_edges)
                         if dc.shortcut else None)
        self._voxelizers: dict[torch.device, Voxelizer] = {}

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def voxelizer(self) -> Voxelizer:
        dev = self.device
        if dev not in self._voxelizers:
            self._voxelizers[dev] = Voxelizer(self.config.voxel, self.config.features.num_features, dev)
        return self._voxelizers[dev]

    # ------------------------------------------------------------------ the steps
    def grid_shape(self, batch_size: int) -> tuple[int, int, int, int]:
        """[B, nz + 1, ny, nx], the decoder's output shape."""
        return (batch_size, *self.config.voxel.sparse_shape)

    def dense(self, coords: torch.Tensor, batch_size: int) -> torch.Tensor:
        """Bool grid [B, 41, ny, nx] with True at (M, 4) (b, z, y, x) ``coords``."""
        grid = torch.zeros(self.grid_shape(batch_size), dtype=torch.bool, device=self.device)
        c = coords.long().to(self.device)
        grid[c[:, 0], c[:, 1], c[:, 2], c[:, 3]] = True
        return grid

    def occupancy(self, points: list[torch.Tensor]) -> torch.Tensor:
        """Target: every voxel with at least one point, uncapped, as a bool grid [B, 41, ny, nx]."""
        coords = [F.pad(occupied_coords(p.to(self.device), self.config.voxel), (1, 0), value=b)
                  for b, p in enumerate(points)]
        return self.dense(torch.cat(coords), len(points))

    def visible_voxels(self, points: list[torch.Tensor], training: bool, generator: torch.Generator | None = None,
                       ratios: tuple[float, ...] | None = None) -> Voxels:
        """What the encoder sees: ``points`` voxelized (train or test cap; the generator shuffles only in
        training) without the voxels range-aware masking hides (``ratios`` default: the configured ones; all
        zeros: none hidden)."""
        voxels = self.voxelizer()(points, training=training, generator=generator if training else None)
        ratios = self.config.masking.ratios if ratios is None else tuple(ratios)
        if not any(ratios):
            return voxels
        return voxels.select(~range_aware_mask(voxels.coords, self.config.voxel, self.config.masking, generator,
                                               ratios))

    @property
    def sparse(self) -> bool:
        return isinstance(self.decoder, SparseDecoder)

    def decode(self, encoded: spconv.SparseConvTensor, multi_scale: dict[str, spconv.SparseConvTensor],
               decoder=None) -> torch.Tensor:
        """[B, 41, ny, nx] occupancy logits from the encoder's outputs (:meth:`encode`); the sparse decoder's
        unproposed voxels get ``EMPTY_LOGIT`` (use :meth:`decode_sparse` to skip the grid). ``decoder``: another
        implementation of the dense decoder's contract (a
        :class:`~occmae_core.model.decoders.FoldedDenseDecoder` of this model's), default the model's own."""
        if self.sparse:
            return self.decode_sparse(encoded, multi_scale).dense(EMPTY_LOGIT)
        logits = (decoder or self.decoder)(encoded)
        return logits if self.shortcut is None else self.shortcut.add_to(logits, multi_scale["x_conv1"].indices)

    def decode_sparse(self, encoded: spconv.SparseConvTensor, multi_scale: dict[str, spconv.SparseConvTensor],
                      target: torch.Tensor | None = None) -> SparseLogits:
        """The sparse decoder's full-resolution logits of the voxels it proposes (``target``: see
        :meth:`SparseDecoder.forward`)."""
        return self.sparse_stages(encoded, multi_scale, target)[1]

    def sparse_stages(self, encoded: spconv.SparseConvTensor, multi_scale: dict[str, spconv.SparseConvTensor],
                      target: torch.Tensor | None = None) -> tuple[list[Stage], SparseLogits]:
        """The sparse decoder's proposals level by level and its full-resolution logits, the shortcut included
        (every caller, training or inference, goes through here so that none leaves it out)."""
        return self.decoder(encoded, multi_scale, target, self.shortcut)

    def encode(self, voxels: Voxels, encoder=None) -> tuple[spconv.SparseConvTensor, dict[str, spconv.SparseConvTensor]]:
        """The encoder's outputs for ``voxels``; ``encoder``: another implementation of the same contract (e.g. a
        :class:`~occmae_core.model.fast_encoder.FastEncoder` built from this model's), default the model's own."""
        return (encoder or self.encoder)(voxels.features, voxels.coords, voxels.batch_size)

    def supervision(self, visible: torch.Tensor, masked: torch.Tensor) -> torch.Tensor | None:
        """Weight grid of the voxels that enter the loss (None: all), by ``config.loss.supervise``."""
        mode = self.config.loss.supervise
        if mode == "all":
            return None
        if mode == "masked_and_free":
            return (~visible).float()
        near = F.max_pool3d(masked.float().unsqueeze(1), 3, stride=1, padding=1).squeeze(1) > 0
        return (near & ~visible).float()

    # ------------------------------------------------------------------ training and inference
    def forward(self, points: list[torch.Tensor], generator: torch.Generator | None = None,
                extra_targets: list[torch.Tensor | None] | None = None) -> TrainOutput:
        """Training step on a batch of (N_i, C) clouds: voxelize, mask, encode, decode, loss, metrics.

        ``extra_targets``: per sample, (M_i, >= 3) more points (e.g. neighbouring frames moved into this one)
        whose voxels count as occupied in the target, though the encoder never sees them.
        """
        points = [torch.as_tensor(p, dtype=torch.float32) for p in points]
        self._check_features(points)
        seen = self.visible_voxels(points, training=True, generator=generator)
        target_points = points if extra_targets is None else [
            p if e is None else torch.cat([p[:, :3], torch.as_tensor(e, dtype=torch.float32)[:, :3]])
            for p, e in zip(points, extra_targets)]
        if self.sparse:
            return self._sparse_forward(seen, target_points)
        logits = self.decode(*self.encode(seen))
        target = self.occupancy(target_points)
        visible = self.dense(seen.coords, len(points))
        masked = target & ~visible
        weight = self.supervision(visible, masked)
        lc = self.config.loss
        loss = focal_loss(logits, target, lc.alpha, lc.gamma, weight)
        return TrainOutput(loss, logits, target, visible, masked, self._metrics(loss, logits, masked, visible))

    def target_coords(self, points: list[torch.Tensor]) -> torch.Tensor:
        """(T, 4) int64 (b, z, y, x) of every voxel holding a point of ``points`` (uncapped, unique)."""
        coords = [F.pad(occupied_coords(p.to(self.device), self.config.voxel).long(), (1, 0), value=b)
                  for b, p in enumerate(points)]
        return torch.cat(coords) if coords else torch.zeros((0, 4), dtype=torch.long)

    def sparse_loss(self, stages: list[Stage], ignore: torch.Tensor | None = None) -> torch.Tensor:
        """Sum over the sparse decoder's levels of the focal loss of each level's proposals against their labels
        (``Stage.true``: the target pooled to the level); at full resolution the voxels in ``ignore`` ((I, 4), e.g.
        the visible ones under ``supervise: masked_and_free``) are left out."""
        lc = self.config.loss
        total = torch.zeros((), device=self.device)
        for s in stages:
            weight = None
            if s.level == 0 and ignore is not None:
                weight = (~contains(pooled_keys(ignore, 0, s.shape), s.coords, s.shape)).float()
            total = total + focal_loss(s.logits, s.true, lc.alpha, lc.gamma, weight)
        return total

    def _sparse_forward(self, seen: Voxels, target_points: list[torch.Tensor]) -> TrainOutput:
        target = self.target_coords(target_points)
        stages, final = self.sparse_stages(*self.encode(seen), target)
        visible = seen.coords.long()
        ignore = visible if self.config.loss.supervise == "masked_and_free" else None
        loss = self.sparse_loss(stages, ignore)
        with torch.no_grad():
            shape = stages[-1].shape
            visible_keys = pooled_keys(visible, 0, shape)
            masked_count = int((~contains(visible_keys, target, shape)).sum())  # target voxels are unique
            thr = float(torch.logit(torch.tensor(self.config.train.threshold)))
            pred = (final.logits >= thr) & ~contains(visible_keys, final.coords, shape)
            tp = int((pred & stages[-1].true).sum())
            metrics = {"loss": float(loss.detach()), "masked_voxels": float(masked_count),
                       "masked_recall": tp / max(masked_count, 1), "masked_precision": tp / max(int(pred.sum()), 1),
                       "proposed_voxels": float(len(final.coords))}
        return TrainOutput(loss, None, None, None, None, metrics, stages)

    def _metrics(self, loss: torch.Tensor, logits: torch.Tensor, masked: torch.Tensor, visible: torch.Tensor
                 ) -> dict[str, float]:
        with torch.no_grad():
            thr = float(torch.logit(torch.tensor(self.config.train.threshold)))
            pred = (logits > thr) & ~visible
            tp = (pred & masked).sum().item()
            return {"loss": float(loss.detach()), "masked_voxels": float(masked.sum().item()),
                    "masked_recall": tp / max(masked.sum().item(), 1),
                    "masked_precision": tp / max(pred.sum().item(), 1)}

    @torch.no_grad()
    def predict(self, points: list[torch.Tensor], mask_ratios: tuple[float, ...] | None = None,
                generator: torch.Generator | None = None, decode: bool = True, encoder=None,
                sparse_output: bool = False, decoder=None, encode_within: float = math.inf) -> Prediction:
        """Inference: occupancy logits and backbone features.

        ``mask_ratios`` None or all zeros encodes every voxel (online use); the paper's ratios reproduce the
        pretraining task for evaluation. ``decode=False`` skips the decoder (backbone features only; ``logits``
        is then None). ``encoder``: as in :meth:`encode`; ``decoder``: as in :meth:`decode`. ``sparse_output`` with
        the sparse decoder: its proposals in ``Prediction.sparse`` and no grid. ``encode_within`` (m): only the
        voxels whose centre lies this near the sensor horizontally go through the encoder (``Prediction.voxels``
        keeps them all).
        """
        points = [torch.as_tensor(p, dtype=torch.float32) for p in points]
        self._check_features(points)
        voxels = self.visible_voxels(points, False, generator, (0.0,) if mask_ratios is None else mask_ratios)
        sparse = decode and sparse_output and self.sparse
        near = voxels
        if math.isfinite(encode_within):
            near = voxels.select(horizontal_range(voxels.coords, self.config.voxel) <= encode_within)
        if len(near.coords) == 0:  # nothing in range (a covered or blinded sensor): nothing occupied, no features
            if sparse:
                none = SparseLogits(torch.zeros((0, 4), dtype=torch.long), torch.zeros(0), self.grid_shape(len(points)))
                return Prediction(None, None, {}, voxels, none)
            logits = torch.full(self.grid_shape(len(points)), EMPTY_LOGIT, device=self.device) if decode else None
            return Prediction(logits, None, {}, voxels)
        encoded, multi = self.encode(near, encoder)
        if sparse:
            return Prediction(None, encoded, multi, voxels, self.decode_sparse(encoded, multi))
        return Prediction(self.decode(encoded, multi, decoder) if decode else None, encoded, multi, voxels)

    def _check_features(self, points: list[torch.Tensor]) -> None:
        want = self.config.features.channels
        for b, p in enumerate(points):
            if p.ndim != 2 or p.shape[1] != len(want):
                raise ValueError(f"the model expects {len(want)} point features ({', '.join(want)}); sample {b} "
                                 f"has shape {tuple(p.shape)}")


@contextlib.contextmanager
def cumulative_batchnorm(module: nn.Module):
    """Within the block, every BatchNorm of ``module`` is reset, in training mode, and averages the statistics of
    every forward plainly (momentum None); afterwards the momenta and ``module``'s training mode come back."""
    norms = [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    momenta = [m.momentum for m in norms]
    was_training = module.training
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average
    module.train()
    try:
        yield
    finally:
        for m, mom in zip(norms, momenta):
            m.momentum = mom
        module.train(was_training)


@torch.no_grad()
def recalibrate_batchnorm(model: OccupancyMAE, batches: list[list[torch.Tensor]],
                          generator: torch.Generator | None = None) -> None:
    """Re-estimate every BatchNorm's running statistics as the plain average over ``batches`` (training
    forwards, masking included), then restore the momenta.

    OpenPCDet's BatchNorm momentum of 0.01 needs thousands of steps before the running statistics describe
    the trained weights; after a short pretraining run, evaluation in eval mode would otherwise use statistics
    of the initial weights.
    """
    with cumulative_batchnorm(model):
        for batch in batches:
            model(batch, generator)
