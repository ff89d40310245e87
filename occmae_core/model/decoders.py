"""Occupancy decoders: stride-8 encoder output -> occupancy logits at full resolution.

``dense``: the paper's, a logit for every voxel of the grid. ``sparse``: coarse to fine, logits for the voxels it
proposes (every other voxel is certainly empty).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import spconv.pytorch as spconv
import torch
import torch.nn.functional as F
from torch import nn

from occmae_core.model import native
from occmae_core.model.fast_encoder import LevelIndex, fold_batchnorm, gather_rows, submanifold_map


class DenseDecoder(nn.Module):
    """The paper's decoder: three dense transposed 3D convolutions (shapes as in the official code).

    Input: the encoder output made dense, [B, 128, 2, ny/8, nx/8]. z grows 2 -> 4 -> 14 -> 41 and y, x by 8, so
    the output [B, 41, ny, nx] fits grids 40 voxels high (41 with the encoder's extra layer) with nx, ny
    divisible by 8 (``OccMAEConfig.validate`` checks that).

    One change from the official code: the last layer has a bias, initialised to logit(``prior_probability``)
    as the focal-loss paper prescribes (Lin et al. 2017, section 4.1). Without it every voxel starts at p = 0.5
    while fewer than 1 % are occupied, and the first hundreds of steps only learn "empty" (measured here: masked
    AP 0.04 instead of 0.18 after 100 steps on real scans). ``zero_init`` also starts its weights at zero: the
    untrained decoder then adds logit(prior) everywhere rather than random structure, and what it adds later
    is what the loss taught it (with the shortcut, random init cost 0.01-0.02 masked AP beyond 30 m after a
    3-epoch run).
    """

    def __init__(self, in_channels: int = 128, prior_probability: float = 0.01, zero_init: bool = True):
        super().__init__()
        self.deconv1 = nn.Sequential(
            nn.ConvTranspose3d(in_channels, 32, 3, stride=2, padding=1, output_padding=1, bias=False),
            nn.BatchNorm3d(32), nn.ReLU())
        self.deconv2 = nn.Sequential(
            nn.ConvTranspose3d(32, 8, 3, stride=(4, 2, 2), padding=1, output_padding=1, bias=False),
            nn.BatchNorm3d(8), nn.ReLU())
        self.deconv3 = nn.ConvTranspose3d(8, 1, 3, stride=(3, 2, 2), padding=1, output_padding=1, bias=True)
        nn.init.constant_(self.deconv3.bias, math.log(prior_probability / (1.0 - prior_probability)))
        if zero_init:
            nn.init.zeros_(self.deconv3.weight)

    def forward(self, encoded: spconv.SparseConvTensor) -> torch.Tensor:
        """[B, 41, ny, nx] occupancy logits."""
        x = encoded.dense()  # [B, 128, 2, ny/8, nx/8]
        return self.deconv3(self.deconv2(self.deconv1(x))).squeeze(1)


class FoldedDenseDecoder:
    """Inference-only twin of a trained :class:`DenseDecoder`: each BatchNorm (eval statistics) folded into its
    transposed convolution's weight and a bias, ReLU in place. The same convolutions, without the two BatchNorm
    passes over the large intermediate grids: 30 -> 20 ms on the realtime preset's grid on 2 threads
    (``benchmarks/bench_pipeline.py``), logits within 1e-5 of the module's (``tests/test_model.py``); the
    first layer on the active cells alone (one matrix product), the few-channel layers (``NATIVE_MAX_CHANNELS``)
    on the native kernel
    (:func:`occmae_core.model.native.conv_transpose3d`) where it builds. Build it again after the weights change.

    Where the encoder's output leaves part of the bird's-eye view empty (a sparse sensor, an open scene), only the
    rectangle of columns that an active cell can reach is decoded (with a margin); the rest is the decoder's output
    for an all-zero input (computed once per grid), which is what it would compute there. Exact, not an
    approximation: with kernel 3, padding 1 and stride 2 in y and x, stride-8 cell ``c`` reaches full-resolution
    rows ``8 c - 7 .. 8 c + 7`` only (cells ``c - 1`` and ``c``), and a crop of the input aligns with the full output
    at 8 rows per cell (``tests/test_model.py`` compares both on asymmetric inputs, at the grid's edges too)."""

    #: decode the whole grid when the rectangle covers at least this share of the columns (a crop costs a copy)
    FULL_SHARE = 0.85

    def __init__(self, decoder: DenseDecoder):
        self.layers = []
        for block, relu in ((decoder.deconv1, True), (decoder.deconv2, True), (decoder.deconv3, False)):
            conv, norm = (block[0], block[1]) if isinstance(block, nn.Sequential) else (block, None)
            w = conv.weight.detach()  # [in, out, kz, ky, kx]
            scale, bias = fold_batchnorm(norm, conv.bias, w.shape[1], w.device)
            self.layers.append(((w * scale[None, :, None, None, None]).contiguous(), bias.contiguous(), conv.stride,
                                conv.padding, conv.output_padding, relu))
        w = self.layers[0][0]
        # the first layer's 27 taps side by side, [C_in, 27 * C_out] (tap-major), for one matrix product of the
        # active cells' features
        self._first_taps = w.permute(0, 2, 3, 4, 1).reshape(w.shape[0], -1).contiguous()
        k = w.shape[2:]
        self._first_offsets = torch.cartesian_prod(*(torch.arange(n) for n in k)).view(-1, 3)  # (27, 3) kz, ky, kx
        self._background: dict[tuple[int, ...], torch.Tensor] = {}

    #: layers with at most this many output channels run on the native kernel where it is available: PyTorch's
    #: CPU path for these is slow (AVX-512, the output layer onto the full realtime grid: 11-15 ms against 3 ms; the
    #: 32 -> 8 layer 6 against 4.6 ms). The 128 -> 32 layer is not among them: the native kernel took 16 ms with
    #: AVX-512 and 13 with AVX2 (AMD Zen 3) against oneDNN's 3.7 and 6.5 ms; it runs on the active cells alone
    #: (``_first_layer``), except for the empty grid's output, which oneDNN computes once
    NATIVE_MAX_CHANNELS = 8

    def _decode(self, x: torch.Tensor, first_done: bool = False) -> torch.Tensor:
        """[B, 41, ...] logits from the dense input [B, C, 2, ...] (``first_done``: ``x`` is the first layer's
        output already)."""
        for w, bias, stride, padding, output_padding, relu in self.layers[1 if first_done else 0:]:
            if w.shape[1] <= self.NATIVE_MAX_CHANNELS and x.dtype == torch.float32 and native.serves(x):
                x = native.conv_transpose3d(x.contiguous(), w, bias, stride, padding, output_padding, relu)
                continue
            x = F.conv_transpose3d(x, w, bias, stride, padding, output_padding)
            if relu:
                x = x.relu_()
        return x.squeeze(1)

    def active_columns(self, encoded: spconv.SparseConvTensor) -> tuple[int, int, int, int]:
        """(y0, y1, x0, x1), stride-8 cells, end exclusive: the columns whose output an active cell can reach."""
        if len(encoded.indices) == 0:
            return 0, 0, 0, 0
        c = encoded.indices.long()
        return (max(int(c[:, 2].min()) - 1, 0), int(c[:, 2].max()) + 1,
                max(int(c[:, 3].min()) - 1, 0), int(c[:, 3].max()) + 1)

    def _first_layer(self, encoded: spconv.SparseConvTensor, y0: int, y1: int, x0: int, x1: int) -> torch.Tensor:
        """The first layer's output [B, C_out, ...] (BatchNorm folded, ReLU) for the input cropped to stride-8 cells
        ``y0:y1``, ``x0:x1`` (every active cell must lie inside), from the active cells alone: one matrix product
        of their features with the 27 taps, added where each tap lands. The dense convolution also multiplies
        the empty cells' zeros: on a real 64-beam scan (1,009 of the realtime grid's 2,048 cells active) this takes
        6-7 ms against oneDNN's dense 11 ms (AMD Zen 3, 2 threads)."""
        w, bias, stride, padding, output_padding, _ = self.layers[0]
        c_out = w.shape[1]
        size_in = (int(encoded.spatial_shape[0]), y1 - y0, x1 - x0)
        k = w.shape[2:]
        # output size per axis, and a padded one that holds every tap's landing place (o + padding >= 0)
        size = [(n - 1) * s - 2 * p + kk + op for n, s, p, kk, op in zip(size_in, stride, padding, k, output_padding)]
        padded = [max((n - 1) * s + kk, p + d) for n, s, kk, p, d in zip(size_in, stride, k, padding, size)]
        c = encoded.indices.long() - torch.tensor([0, 0, y0, x0])
        # landing place of tap k of input cell i, per axis, in the padded output: i * stride + k (o = that - pad)
        at = c[:, None, 1:] * torch.tensor(stride) + self._first_offsets[None]  # (M, 27, 3)
        flat = ((c[:, 0, None] * padded[0] + at[..., 0]) * padded[1] + at[..., 1]) * padded[2] + at[..., 2]
        taps = encoded.features.to(w.dtype) @ self._first_taps  # (M, 27 * C_out)
        out = torch.zeros(encoded.batch_size * padded[0] * padded[1] * padded[2], c_out, dtype=w.dtype)
        out.index_add_(0, flat.view(-1), taps.view(-1, c_out))
        out = out.view(encoded.batch_size, *padded, c_out)
        (pz, py, px), (dz, dy, dx) = padding, size
        out = out[:, pz:pz + dz, py:py + dy, px:px + dx].permute(0, 4, 1, 2, 3).contiguous()
        return out.add_(bias.view(1, -1, 1, 1, 1)).relu_()

    @torch.no_grad()
    def __call__(self, encoded: spconv.SparseConvTensor) -> torch.Tensor:
        """[B, 41, ny, nx] occupancy logits, as :meth:`DenseDecoder.forward`."""
        _, ny8, nx8 = (int(n) for n in encoded.spatial_shape)
        y0, y1, x0, x1 = self.active_columns(encoded)
        if (y1 - y0) * (x1 - x0) >= self.FULL_SHARE * ny8 * nx8:
            return self._decode(self._first_layer(encoded, 0, ny8, 0, nx8), first_done=True)
        key = (self.layers[0][0].shape[0], int(encoded.spatial_shape[0]), ny8, nx8)
        if key not in self._background:
            self._background[key] = self._decode(torch.zeros((1, *key)))
        out = self._background[key].expand(encoded.batch_size, -1, -1, -1).clone()
        if y1 > y0:
            # one more cell on each side: the crop reads the background beyond its edges as zeros (it is not, after
            # the first layer's bias), and that error reaches less than one cell inwards
            cy0, cy1, cx0, cx1 = max(y0 - 1, 0), min(y1 + 1, ny8), max(x0 - 1, 0), min(x1 + 1, nx8)
            s = 8  # full-resolution voxels per stride-8 cell in y and x
            crop = self._decode(self._first_layer(encoded, cy0, cy1, cx0, cx1), first_done=True)
            out[:, :, y0 * s:y1 * s, x0 * s:x1 * s] = crop[:, :, (y0 - cy0) * s:(y1 - cy0) * s,
                                                           (x0 - cx0) * s:(x1 - cx0) * s]
        return out


# ---------------------------------------------------------------------------------------------------- sparse
@dataclass
class Stage:
    """One level of the sparse decoder: the voxels it proposed and their occupancy logits.

    coords: (K, 4) int (b, z, y, x) at this level (level 0 = full resolution, level l = 2^l voxels per cell and
    axis); logits: (K,); shape: (nz, ny, nx) of the level's grid; level: l; true: (K,) bool, whether each proposal
    holds a voxel of the target (given a target, in training; None otherwise): the losses' labels.
    """

    coords: torch.Tensor
    logits: torch.Tensor
    shape: tuple[int, int, int]
    level: int
    true: torch.Tensor | None = None


def voxel_keys(coords: torch.Tensor, shape: tuple[int, int, int]) -> torch.Tensor:
    """Keys ((b * nz + z) * ny + y) * nx + x of (K, 4) (b, z, y, x) ``coords`` on a grid of ``shape``."""
    nz, ny, nx = shape
    return ((coords[:, 0] * nz + coords[:, 1]) * ny + coords[:, 2]) * nx + coords[:, 3]


@dataclass
class SparseLogits:
    """Full-resolution logits of the voxels the sparse decoder proposed; every other voxel counts as
    ``fill`` (certainly empty). coords: (K, 4) int64 (b, z, y, x); logits: (K,); shape: [B, nz + 1, ny, nx]."""

    coords: torch.Tensor
    logits: torch.Tensor
    shape: tuple[int, int, int, int]

    def dense(self, fill: float) -> torch.Tensor:
        """[B, nz + 1, ny, nx] grid (differentiable in ``logits``)."""
        b, nz, ny, nx = self.shape
        grid = torch.full((b * nz * ny * nx,), fill, dtype=self.logits.dtype, device=self.logits.device)
        return grid.index_put((voxel_keys(self.coords, (nz, ny, nx)),), self.logits).view(self.shape)


def pooled(coords: torch.Tensor, level: int) -> torch.Tensor:
    """(M, 4) long: full-resolution (b, z, y, x) ``coords`` pooled to ``level`` (z, y, x >> level)."""
    c = coords.long().clone()
    c[:, 1:] >>= level
    return c


def pooled_keys(coords: torch.Tensor, level: int, shape: tuple[int, int, int]) -> torch.Tensor:
    """Sorted unique keys ((b * nz + z) * ny + y) * nx + x of full-resolution ``coords`` (M, 4) pooled to
    ``level`` on a grid of ``shape``."""
    return torch.unique(voxel_keys(pooled(coords, level), shape))


def contains(sorted_keys: torch.Tensor, coords: torch.Tensor, shape: tuple[int, int, int]) -> torch.Tensor:
    """(K,) bool: whether each of (K, 4) ``coords`` has its key in ``sorted_keys``."""
    keys = voxel_keys(coords, shape)
    if not len(sorted_keys):
        return torch.zeros(len(keys), dtype=torch.bool, device=keys.device)
    pos = torch.searchsorted(sorted_keys, keys).clamp(max=len(sorted_keys) - 1)
    return sorted_keys[pos] == keys


class GatherConv(nn.Module):
    """A submanifold 3 x 3 x 3 convolution as gather-GEMM over a neighbour table (autograd through plain PyTorch
    operations: no spconv backward on the CPU). Weight [out, 3, 3, 3, in] (spconv's KRSC layout), no bias."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(c_out, 3, 3, 3, c_in))
        nn.init.kaiming_uniform_(self.weight.view(c_out, -1), a=math.sqrt(5))

    def forward(self, features: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
        if not len(neighbours):
            return features.new_zeros(0, len(self.weight))
        return gather_rows(features, neighbours).reshape(len(neighbours), -1) @ self.weight.reshape(
            len(self.weight), -1).t()


class SparseDecoder(nn.Module):
    """Coarse-to-fine generative decoder: from the encoder's stride-8 voxels to full resolution (8 -> 4 -> 2 -> 1),
    with a cost that grows with the occupied voxels, not with the volume.

    level 3  the encoder's ``x_conv4`` voxels, each with its own features and those of the stride-8 output
             (``encoded``, z-downsampled: the voxel of its z-parent), mixed by a linear layer and a 3 x 3 x 3
             convolution
    level l  every kept voxel of level l + 1 proposes its 8 children (a generative transposed convolution with a
             2 x 2 x 2 kernel, stride 2: one matrix per child offset); the encoder's features of level l are added
             where the child is one of its voxels (skip connection); BatchNorm, ReLU, a 3 x 3 x 3 convolution at
             levels 2 and 1
    head     a linear layer per level gives each voxel an occupancy logit; voxels below ``keep_threshold`` are
             pruned, and at most ``max_keep`` per sample (the most likely) go on to the next level. The cells of the
             encoder's input voxels are always kept (they hold a return), and in training so are the true occupied
             voxels of the level (the target pooled to it), so every positive of the next level is proposed and
             supervised; the pruned negatives are supervised at their own level.

    The encoder's voxels at level l contain the parents (coordinates >> 1) of its voxels at level l - 1 (its
    strided convolutions dilate), so every visible voxel's cells are proposed from the start.

    Args:
        in_channels: channels of ``encoded`` (128).
        sparse_shape: (nz + 1, ny, nx) of the full-resolution grid; ``height``: the layers that can hold points
            (nz; OpenPCDet's extra top layer is never proposed).
        keep_threshold: probability below which a proposal is pruned (inference) before the next level.
        max_keep: at most this many voxels per sample go on from a level.
    """

    channels = (64, 32, 16, 8)  # levels 3, 2, 1, 0
    skip_channels = (64, 64, 32, 16)  # x_conv4, x_conv3, x_conv2, x_conv1

    def __init__(self, in_channels: int, prior_probability: float, zero_init: bool, sparse_shape, height: int,
                 keep_threshold: float = 0.1, max_keep: int = 200_000):
        super().__init__()
        self.sparse_shape, self.height = tuple(sparse_shape), height
        self.keep_logit = math.log(keep_threshold / (1.0 - keep_threshold))
        self.max_keep = max_keep
        c3, c2, c1, c0 = self.channels
        self.mix = nn.Linear(self.skip_channels[0] + in_channels, c3, bias=False)
        self.mix_norm = nn.BatchNorm1d(c3, eps=1e-3)
        self.up = nn.ParameterList([nn.Parameter(torch.empty(a, 8 * b)) for a, b in ((c3, c2), (c2, c1), (c1, c0))])
        for w in self.up:
            nn.init.kaiming_uniform_(w.t(), a=math.sqrt(5))
        self.skip = nn.ModuleList([nn.Linear(s, c, bias=False) for s, c in zip(self.skip_channels[1:], (c2, c1, c0))])
        self.norm = nn.ModuleList([nn.BatchNorm1d(c, eps=1e-3) for c in (c2, c1, c0)])
        self.refine = nn.ModuleList([GatherConv(c, c) for c in (c3, c2, c1)])
        self.refine_norm = nn.ModuleList([nn.BatchNorm1d(c, eps=1e-3) for c in (c3, c2, c1)])
        self.heads = nn.ModuleList([nn.Linear(c, 1) for c in self.channels])
        for h in self.heads:
            nn.init.constant_(h.bias, math.log(prior_probability / (1.0 - prior_probability)))
        if zero_init:
            nn.init.zeros_(self.heads[-1].weight)
        self.register_buffer("child_offsets", torch.cartesian_prod(*[torch.arange(2)] * 3), persistent=False)

    def forward(self, encoded: spconv.SparseConvTensor, multi: dict[str, spconv.SparseConvTensor],
                target: torch.Tensor | None = None, shortcut=None) -> tuple[list[Stage], SparseLogits]:
        """The proposals of every level and the full-resolution logits.

        Args:
            encoded, multi: the encoder's outputs.
            target: (T, 4) int (b, z, y, x) full-resolution occupied voxels, kept at every level (training); None
                in inference.
            shortcut: a :class:`~occmae_core.model.occmae.VisibleShortcut` whose learned 3 x 3 x 3 filter over the
                visible voxels is added to the full-resolution logits (the same as with the dense decoder).
        """
        b = encoded.batch_size
        x4 = multi["x_conv4"]
        coords = x4.indices.long()
        parent = coords.clone()
        parent[:, 1] = torch.clamp(coords[:, 1] // 2, max=encoded.spatial_shape[0] - 1)
        enc_feats = gather_rows(encoded.features, self._rows(encoded.indices, parent, encoded.spatial_shape, b))
        x = F.relu(self.mix_norm(self.mix(torch.cat([x4.features, enc_feats], dim=1))))
        stages: list[Stage] = []
        skips = [multi["x_conv3"], multi["x_conv2"], multi["x_conv1"]]
        visible = skips[2].indices.long()  # submanifold: x_conv1's voxels are the encoder's input voxels
        # the encoder's level grids: z 41 -> 21 -> 11 -> 5 (conv4 has no z padding), x and y halved, rounded up
        shapes = {3: x4.spatial_shape, 2: skips[0].spatial_shape, 1: skips[1].spatial_shape, 0: skips[2].spatial_shape}
        for level in (3, 2, 1, 0):
            shape = tuple(int(v) for v in shapes[level])
            if level < 3:  # propose the 8 children of every kept parent
                i = 3 - level - 1
                c_out = self.channels[3 - level]
                x = (x @ self.up[i]).reshape(len(x) * 8, c_out)
                coords = (coords[:, None, :] * torch.tensor([1, 2, 2, 2]) + F.pad(self.child_offsets, (1, 0))[None]
                          ).reshape(-1, 4)
                height = self.height if level == 0 else shape[0]
                inside = (coords[:, 1] < height) & (coords[:, 2] < shape[1]) & (coords[:, 3] < shape[2])
                x, coords = x[inside], coords[inside]
                skip = skips[i]
                skip_feats = gather_rows(skip.features, self._rows(skip.indices, coords, skip.spatial_shape, b))
                x = F.relu(self.norm[i](x + self.skip[i](skip_feats)))
            if level > 0:  # context: a 3 x 3 x 3 convolution over this level's voxels
                r = 3 - level
                x = F.relu(self.refine_norm[r](x + self._refine(r, x, coords, shape, b)))
            logits = self.heads[3 - level](x).squeeze(1)
            if level == 0 and shortcut is not None:  # level 0's skip voxels are exactly the visible voxels
                logits = logits + shortcut.at(coords, LevelIndex(skip.indices.long(), tuple(skip.spatial_shape), b))
            true = contains(pooled_keys(target, level, shape), coords, shape) if target is not None else None
            stages.append(Stage(coords, logits, shape, level, true))
            if level == 0:
                break
            keep = self._keep(logits.detach(), coords, level, shape, true, visible, b)
            x, coords = x[keep], coords[keep]
        final = stages[-1]
        return stages, SparseLogits(final.coords, final.logits, (b, *self.sparse_shape))

    def _rows(self, table: torch.Tensor, query: torch.Tensor, shape, batch_size: int) -> torch.Tensor:
        """(K,) row of ``table`` ((M, 4) (b, z, y, x) voxels of a level grid of ``shape``) holding each of
        ``query`` (K, 4), M where none (what :func:`gather_rows` reads as zeros)."""
        shape = tuple(int(v) for v in shape)
        if native.serves(query) and len(query):
            return native.conv_map(table.to(torch.int32).contiguous(), query.to(torch.int32).contiguous(), shape,
                                   (1, 1, 1), (1, 1, 1), (0, 0, 0))[:, 0]
        index = LevelIndex(table.long(), shape, batch_size)
        return index.rows(index.keys(query.long()))

    def _refine(self, r: int, x: torch.Tensor, coords: torch.Tensor, shape, batch_size: int) -> torch.Tensor:
        """Refinement convolution ``r`` of (K, C) features at ``coords`` (K, 4) on a level grid of ``shape``. In
        inference on the CPU, the native kernels (hash or table map, absent taps skipped) where they serve x's
        dtype; else the PyTorch gather-GEMM, which autograd goes through."""
        conv = self.refine[r]
        c_out = conv.weight.shape[0]
        if (native.serves(x) and len(coords) and native.supports(c_out)
                and (x.dtype == torch.float32 or (x.dtype == torch.bfloat16 and native.has_bf16()))):
            c32 = coords.to(torch.int32).contiguous()
            neighbours = native.conv_map(c32, c32, shape, (3, 3, 3), (1, 1, 1), (1, 1, 1))
            w = conv.weight.detach().float().reshape(c_out, 27, -1).permute(1, 2, 0)  # (27, C_in, C_out)
            return native.conv(x.contiguous(), neighbours, native.pack_weight(w, x.dtype),
                               torch.zeros(c_out), relu=False)
        return conv(x, submanifold_map(LevelIndex(coords, shape, batch_size), (3, 3, 3)))

    def _keep(self, logits: torch.Tensor, coords: torch.Tensor, level: int, shape, true: torch.Tensor | None,
              visible: torch.Tensor, batch_size: int) -> torch.Tensor:
        """Indices of the voxels that go on to the next level: the likely ones, the cells of the encoder's input
        voxels (a cell holding a return is occupied at every level) and, in training, the ``true`` ones."""
        keep = logits >= self.keep_logit
        if native.serves(coords) and len(coords):  # cells of the input's voxels: a native lookup, no sort
            keep |= self._rows(pooled(visible, level), coords, shape, batch_size) != len(visible)
        else:
            keep |= contains(pooled_keys(visible, level, shape), coords, shape)
        score = logits
        if true is not None:
            keep |= true
            score = logits.masked_fill(true, float("inf"))
        out = []
        for s in range(batch_size):  # the budget is per sample
            idx = torch.nonzero(keep & (coords[:, 0] == s) if batch_size > 1 else keep).squeeze(1)
            if len(idx) > self.max_keep:
                idx = idx[torch.topk(score[idx], self.max_keep).indices]
            out.append(idx)
        return torch.cat(out)
