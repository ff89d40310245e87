"""A faster CPU inference path for the trained :class:`~occmae_core.model.encoder.VoxelBackBone8x`.

Same weights (spconv's KRSC layout, untouched in the model and in checkpoints), same outputs within a stated
tolerance, on one of two backends:

    native   the C++ kernels of :mod:`occmae_core.model.native` (built on first use): kernel maps from a dense
             table or a hash, and a convolution that skips absent taps (AVX-512, AVX-512-BF16 dot products, or
             portable vector code: AVX2 + FMA, NEON)
    torch    plain PyTorch operations, where the native kernels cannot be built. Kernel maps come from a dense
             index table where the level's grid has at most ``DENSE_TABLE_LIMIT`` cells, a sorted search
             otherwise. The convolution is a gather-GEMM: the (M, K) neighbour table gathers an (M, K * C_in)
             matrix (a missing neighbour reads a zero row) and one matrix product with the (K * C_in, C_out)
             weight does the layer. That multiplies zeros where a neighbour is missing, but one large GEMM runs
             at 2-3x the rate of spconv's 27 small ones per layer, and in bfloat16 at 2-3x again

On both, BatchNorm is folded into the weights and a bias (inference statistics), ReLU is applied in place, and
each kernel map is built once per stride level and shared by its layers (the submanifold pair of each stage, as
spconv's indice keys do).

Why: the node's budget is one LiDAR period (100 ms) and spconv's CPU path spends 64-73 ms on the realtime preset's
encoder, a quarter of the arithmetic rate these cores reach; the native bfloat16 path takes 24-25 ms
(``benchmarks/bench_pipeline.py``).

The tensors it returns are ``spconv.SparseConvTensor`` objects like the encoder's, with the same index sets in
another order; features are float32 whatever the compute type.
"""
from __future__ import annotations

import spconv.pytorch as spconv
import torch
from torch import nn

from occmae_core.model import native
from occmae_core.model.encoder import VoxelBackBone8x

#: Grids up to this many cells (batch included) use a dense int32 index table for neighbour lookups.
DENSE_TABLE_LIMIT = 1 << 24


class LevelIndex:
    """The voxels of one grid level: look up the row of a voxel from its key.

    Keys live on the grid padded by one cell on every side, ``((b * (nz + 2) + z + 1) * (ny + 2) + y + 1) *
    (nx + 2) + x + 1``: a kernel tap is then a constant key offset (one broadcast add per convolution, no
    per-axis bounds checks), and a tap that reaches one cell off the grid lands on a padding cell, which holds no
    voxel. A dense int32 table where the padded grid has at most ``DENSE_TABLE_LIMIT`` cells (batch included),
    a sorted search otherwise. ``missing`` (= the number of voxels) is the row of an absent voxel: the
    convolutions append a zero row there.
    """

    def __init__(self, coords: torch.Tensor, shape: tuple[int, int, int], batch_size: int):
        self.coords, self.shape, self.batch_size = coords, tuple(int(v) for v in shape), batch_size
        self.padded = tuple(n + 2 for n in self.shape)
        self.missing = len(coords)
        self._built = False  # the table or sorted keys: on the first lookup (a caller may need only the coords)

    def _build(self) -> None:
        pz, py, px = self.padded
        keys = self.keys(self.coords)
        cells = self.batch_size * pz * py * px
        if cells <= DENSE_TABLE_LIMIT:
            self.table = torch.full((cells,), self.missing, dtype=torch.int32)
            self.table[keys] = torch.arange(len(self.coords), dtype=torch.int32)
            self.sorted_keys = self.order = None
        else:
            self.table = None
            self.sorted_keys, self.order = torch.sort(keys)
        self._built = True

    def keys(self, c: torch.Tensor) -> torch.Tensor:
        """Keys of (..., 4) (b, z, y, x) coordinates, each of z, y, x in -1 .. n."""
        pz, py, px = self.padded
        return ((c[..., 0] * pz + c[..., 1] + 1) * py + c[..., 2] + 1) * px + c[..., 3] + 1

    def rows(self, keys: torch.Tensor) -> torch.Tensor:
        """Row of each key, ``missing`` where there is no voxel."""
        if not self._built:
            self._build()
        if self.table is not None:
            return self.table[keys]
        if not len(self.sorted_keys):
            return torch.full_like(keys, self.missing)
        pos = torch.searchsorted(self.sorted_keys, keys).clamp(max=len(self.sorted_keys) - 1)
        return torch.where(self.sorted_keys[pos] == keys, self.order[pos].to(keys.dtype), self.missing)

    def tap_keys(self, coords: torch.Tensor, kernel, stride, padding) -> torch.Tensor:
        """(M, K) keys of the input voxels each tap of a convolution reads for outputs ``coords`` of this level's
        next one: output o reads o * stride - padding + k per axis (kernel order kz, ky, kx)."""
        for n, k, s, p in zip(self.shape, kernel, stride, padding):
            n_out = (n + 2 * p - k) // s + 1
            if p > 1 or (n_out - 1) * s - p + k - 1 > n:
                raise ValueError(f"a convolution of kernel {kernel}, stride {stride}, padding {padding} reaches "
                                 "more than one cell off the grid; the padded keys cannot hold it")
        base = coords.clone()
        base[:, 1:] = coords[:, 1:] * torch.tensor(stride, dtype=coords.dtype) - torch.tensor(padding,
                                                                                              dtype=coords.dtype)
        pz, py, px = self.padded
        off = kernel_offsets(tuple(kernel)).to(coords.dtype)
        delta = (off[:, 0] * py + off[:, 1]) * px + off[:, 2]
        return self.keys(base)[:, None] + delta[None, :]


def gather_rows(features: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """``features`` (N, C) at ``rows`` (any shape, values 0 .. N; N = missing reads zeros) -> (*rows.shape, C).
    index_select, not ``features[rows]``: 6x faster for these gathers (measured, 11k x 27 x 16 bfloat16)."""
    padded = torch.cat([features, features.new_zeros(1, features.shape[1])])
    return torch.index_select(padded, 0, rows.reshape(-1)).reshape(*rows.shape, features.shape[1])


def kernel_offsets(kernel: tuple[int, int, int]) -> torch.Tensor:
    """(K, 3) offsets (kz, ky, kx) in the order of spconv's KRSC weight [out, kz, ky, kx, in]."""
    return torch.cartesian_prod(*[torch.arange(k) for k in kernel]).reshape(-1, 3)


def submanifold_map(index: LevelIndex, kernel: tuple[int, int, int]) -> torch.Tensor:
    """(M, K) rows of the input neighbour each kernel tap reads, for a submanifold convolution at the level's own
    voxels (kernel order kz, ky, kx as in spconv's KRSC weight [out, kz, ky, kx, in])."""
    half = tuple(k // 2 for k in kernel)
    return index.rows(index.tap_keys(index.coords, kernel, (1, 1, 1), half))


def strided_map(index: LevelIndex, kernel, stride, padding) -> tuple[LevelIndex, torch.Tensor]:
    """A regular sparse convolution's output level (every output some tap reaches from an input voxel) and its
    (M_out, K) neighbour rows."""
    out_shape = tuple((n + 2 * p - k) // s + 1 for n, k, s, p in zip(index.shape, kernel, stride, padding))
    c = index.coords
    nz, ny, nx = out_shape
    cells = index.batch_size * nz * ny * nx
    mult = (ny * nx, nx, 1)
    # per axis, the outputs o with o * s = i + p - k for some tap k (no such o: a term of ``cells``, as above)
    terms = []
    for axis, (n_out, k, s, p) in enumerate(zip(out_shape, kernel, stride, padding)):
        num = c[:, axis + 1, None] + p - torch.arange(k, dtype=c.dtype)  # (M, k)
        ok = (num % s == 0) & (num >= 0) & (num < n_out * s)
        terms.append(torch.where(ok, torch.div(num, s, rounding_mode="floor") * mult[axis], cells))
    key = (c[:, 0, None, None, None] * (nz * ny * nx) + terms[0][:, :, None, None]
           + terms[1][:, None, :, None] + terms[2][:, None, None, :]).reshape(-1)
    if cells <= DENSE_TABLE_LIMIT:  # sorted unique keys without a sort
        hit = torch.zeros(cells + 1, dtype=torch.bool)
        hit[key.clamp_(max=cells)] = True
        keys = torch.nonzero(hit[:cells]).squeeze(1)
    else:
        keys = torch.unique(key[key < cells])
    keys = keys.to(c.dtype)
    coords = torch.stack([keys // (nz * ny * nx), keys // (ny * nx) % nz, keys // nx % ny, keys % nx], dim=1)
    out = LevelIndex(coords, out_shape, index.batch_size)
    return out, index.rows(index.tap_keys(coords, kernel, stride, padding))


def fold_batchnorm(norm: nn.modules.batchnorm._BatchNorm | None, conv_bias: torch.Tensor | None, channels: int,
                   device: torch.device | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(scale, bias), (channels,) each, such that BatchNorm (its eval statistics) after a convolution with
    ``conv_bias`` equals that convolution without bias, its output channels times ``scale``, plus ``bias``."""
    b = conv_bias.detach() if conv_bias is not None else torch.zeros(channels, device=device)
    if norm is None:
        return torch.ones(channels, device=device), b
    scale = norm.weight.detach() / torch.sqrt(norm.running_var + norm.eps)
    return scale, norm.bias.detach() + (b - norm.running_mean) * scale


class FoldedConv:
    """One convolution + BatchNorm (+ ReLU) as a (K * C_in, C_out) matrix and a bias, in ``dtype``."""

    def __init__(self, conv: nn.Module, norm: nn.BatchNorm1d | None, dtype: torch.dtype):
        w = conv.weight.detach().float()  # [out, kz, ky, kx, in]
        c_out = w.shape[0]
        scale, bias = fold_batchnorm(norm, getattr(conv, "bias", None), c_out, w.device)
        self.weight = (w * scale[:, None, None, None, None]).reshape(c_out, -1).t().contiguous().to(dtype)
        self.dtype = dtype
        self.bias = bias.to(dtype)
        self.kernel = tuple(conv.kernel_size)
        self.stride, self.padding = tuple(conv.stride), tuple(conv.padding)
        self.submanifold = isinstance(conv, spconv.SubMConv3d)
        self.key = conv.indice_key
        self.native_weight = None  # the native kernels' layout, set by FastEncoder where it uses them

    def __call__(self, features: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
        if self.native_weight is not None:
            return native.conv(features, neighbours, self.native_weight, self.native_bias, relu=True)
        out = torch.addmm(self.bias, gather_rows(features, neighbours).reshape(len(neighbours), -1), self.weight)
        return out.relu_()

    def use_native(self) -> None:
        """Switch this layer to the native kernel (it skips absent taps instead of multiplying zero rows)."""
        k = self.kernel[0] * self.kernel[1] * self.kernel[2]
        w = self.weight.float().reshape(k, -1, self.weight.shape[1])
        self.native_weight = native.pack_weight(w, self.dtype)
        self.native_bias = self.bias.float().contiguous()


def _blocks(seq: nn.Module) -> list[tuple[nn.Module, nn.BatchNorm1d]]:
    """(conv, norm) pairs of a SparseSequential of conv -> BatchNorm -> ReLU blocks, in order."""
    mods = [m for m in seq.modules() if isinstance(m, (spconv.SubMConv3d, spconv.SparseConv3d, nn.BatchNorm1d))]
    return list(zip(mods[0::2], mods[1::2]))


class FastEncoder:
    """Inference-only twin of a trained ``VoxelBackBone8x`` (eval-mode statistics folded in at construction:
    build it again after the weights change).

    Args:
        encoder: the trained encoder.
        dtype: compute type, ``torch.float32`` or ``torch.bfloat16`` (see :func:`bf16_supported`).
        backend: ``"native"``: the C++ kernels of :mod:`occmae_core.model.native` (a hash-table kernel map and a
            convolution that skips absent taps); ``"torch"``: kernel maps and gather-GEMM in PyTorch operations;
            ``"auto"`` (default): native where it builds and serves this encoder's layers and dtype, else torch.
            ``backend`` (the attribute) says which one runs.
    """

    def __init__(self, encoder: VoxelBackBone8x, dtype: torch.dtype = torch.float32, backend: str = "auto"):
        if backend not in ("auto", "native", "torch"):
            raise ValueError(f"backend must be 'auto', 'native' or 'torch', got {backend!r}")
        self.dtype = dtype
        self.sparse_shape = tuple(encoder.sparse_shape)
        self.stages = [[FoldedConv(c, n, dtype) for c, n in _blocks(getattr(encoder, name))]
                       for name in ("conv_input", "conv1", "conv2", "conv3", "conv4", "conv_out")]
        #: why the native kernels cannot run this encoder (None: they can)
        self.native_unfit = native_unfit(self.stages, dtype)
        if backend == "native" and self.native_unfit:
            raise RuntimeError(f"the native backend cannot run this encoder: {self.native_unfit}")
        self.backend = "native" if backend == "native" or (backend == "auto" and not self.native_unfit) else "torch"
        if self.backend == "native":
            for stage in self.stages:
                for conv in stage:
                    conv.use_native()

    @torch.no_grad()
    def __call__(self, features: torch.Tensor, coords: torch.Tensor, batch_size: int
                 ) -> tuple[spconv.SparseConvTensor, dict[str, spconv.SparseConvTensor]]:
        """Same contract as :meth:`VoxelBackBone8x.forward` (features (M, C_in), coords (M, 4) (b, z, y, x))."""
        if self.backend == "native":
            return self._native(features, coords, batch_size)
        cells = batch_size * int((torch.tensor(self.sparse_shape) + 2).prod())  # the padded grid's keys
        # int32 keys where they fit: half the memory traffic of the index arithmetic
        index = LevelIndex(coords.to(torch.int32 if cells < 2 ** 31 - 1 else torch.int64), self.sparse_shape,
                           batch_size)
        maps: dict[str, torch.Tensor] = {}
        x = features.to(self.dtype)
        outputs = []
        for stage in self.stages:
            for conv in stage:
                if conv.submanifold:
                    if conv.key not in maps:  # one map per indice key, as spconv shares them
                        maps[conv.key] = submanifold_map(index, conv.kernel)
                    x = conv(x, maps[conv.key])
                else:
                    index, nbr = strided_map(index, conv.kernel, conv.stride, conv.padding)
                    x = conv(x, nbr)
            outputs.append(spconv.SparseConvTensor(x.float(), index.coords.int(), list(index.shape), batch_size))
        multi = dict(zip(("x_conv1", "x_conv2", "x_conv3", "x_conv4"), outputs[1:5]))
        return outputs[5], multi

    def _native(self, features: torch.Tensor, coords: torch.Tensor, batch_size: int
                ) -> tuple[spconv.SparseConvTensor, dict[str, spconv.SparseConvTensor]]:
        coords = coords.to(torch.int32).contiguous()
        shape = self.sparse_shape
        x = features.to(self.dtype)
        if self.dtype == torch.bfloat16 and x.shape[1] % 2:  # pack_weight gave the weight a zero input channel
            x = torch.cat([x, x.new_zeros(len(x), 1)], dim=1)
        x = x.contiguous()
        maps: dict[str, torch.Tensor] = {}
        outputs = []
        for stage in self.stages:
            for conv in stage:
                if conv.submanifold:
                    if conv.key not in maps:
                        half = tuple(k // 2 for k in conv.kernel)
                        maps[conv.key] = native.conv_map(coords, coords, shape, conv.kernel, (1, 1, 1), half)
                    x = conv(x, maps[conv.key])
                else:
                    out_shape = tuple((n + 2 * p - k) // s + 1
                                      for n, k, s, p in zip(shape, conv.kernel, conv.stride, conv.padding))
                    out_coords = native.strided_outputs(coords, out_shape, conv.kernel, conv.stride, conv.padding)
                    x = conv(x, native.conv_map(coords, out_coords, shape, conv.kernel, conv.stride, conv.padding))
                    coords, shape = out_coords, out_shape
            outputs.append(spconv.SparseConvTensor(x.float(), coords, list(shape), batch_size))
        multi = dict(zip(("x_conv1", "x_conv2", "x_conv3", "x_conv4"), outputs[1:5]))
        return outputs[5], multi


def native_unfit(stages: list[list[FoldedConv]], dtype: torch.dtype) -> str | None:
    """Why the native kernels cannot run these layers in ``dtype`` (None: they can)."""
    if native.library() is None:
        return native.unavailable_reason()
    if dtype == torch.bfloat16 and not native.has_bf16():
        return "its build has no bfloat16 kernels (the processor lacks AVX-512-BF16)"
    if dtype not in (torch.float32, torch.bfloat16):
        return f"no kernels for {dtype}"
    for stage in stages:
        for conv in stage:
            if not native.supports(conv.weight.shape[1]):
                return f"no kernel for {conv.weight.shape[1]} output channels"
    return None


def bf16_supported() -> bool:
    """Whether this CPU multiplies bfloat16 natively (AVX-512-BF16 or AMX); elsewhere bfloat16 is emulated and
    slower than float32."""
    return bool({"avx512_bf16", "amx_bf16"} & native.processor_flags())
