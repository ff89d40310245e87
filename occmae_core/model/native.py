"""The native sparse-convolution kernels (``native/sparse_conv.cpp``): built on first use, loaded with ctypes.

The C++ file needs no PyTorch headers, so it compiles in seconds with the system's ``g++``, for the processor it
runs on (``-march=native``): AVX-512 and AVX-512-BF16 kernels where the processor has them, elsewhere portable
vector code that the compiler lowers to AVX2 + FMA on x86-64 or NEON on aarch64 (:func:`isa` names which).
``OCCMAE_NATIVE_TARGET`` sets another ``-march`` target, e.g. ``x86-64-v3`` to run the AVX2 kernels on a processor
with AVX-512 (to time the path an AVX2-only robot computer runs). The library is cached under ``$OCCMAE_CACHE``
(default ``~/.cache/occmae``) by a hash of the source, the compiler command and the processor, written atomically,
so a second process, or a changed processor, never loads a stale or half-written build.

:func:`library` returns None, and :func:`unavailable_reason` says why, where there is no compiler, the build fails,
or ``OCCMAE_NATIVE=0`` turns it off; callers then use the PyTorch path.

Every function takes contiguous tensors and checks their dtype and shape: a wrong buffer here is a wrong read of
memory, not an exception.
"""
from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import torch

log = logging.getLogger(__name__)

SOURCE = Path(__file__).resolve().parent / "native" / "sparse_conv.cpp"
#: the compiler flags but the target's ``-march``; fused multiply-adds allowed (the portable vector code's
#: ``a += s * w`` is one FMA instruction)
FLAGS = ["-O3", "-std=c++17", "-shared", "-fPIC", "-fopenmp", "-ffp-contract=fast"]
TARGET_VARIABLE = "OCCMAE_NATIVE_TARGET"

_lib: ctypes.CDLL | None = None
_reason: str | None = None
_tried = False


def _cache_dir() -> Path:
    return Path(os.environ.get("OCCMAE_CACHE", str(Path.home() / ".cache" / "occmae"))) / "native"


def processor_flags() -> set[str]:
    """This processor's feature flags (``/proc/cpuinfo``: ``flags`` on x86, ``Features`` on ARM), e.g. ``avx2``,
    ``avx512f``, ``avx512_bf16``, ``asimd``; empty where that file cannot be read."""
    try:
        with open("/proc/cpuinfo") as f:
            line = next((ln for ln in f if ln.startswith(("flags", "Features"))), "")
    except OSError:
        return set()
    return set(line.partition(":")[2].split())


def _processor() -> str:
    try:
        info = open("/proc/cpuinfo").read()
    except OSError:
        return platform.processor()
    lines = [ln for ln in info.splitlines() if ln.startswith(("model name", "flags"))]
    return "\n".join(sorted(set(lines)))


def target() -> str:
    """The ``-march`` target the kernels are built for: ``$OCCMAE_NATIVE_TARGET``, default ``native``."""
    return os.environ.get(TARGET_VARIABLE, "").strip() or "native"


def _build(compiler: str) -> Path:
    flags = [*FLAGS, f"-march={target()}"]
    digest = hashlib.sha256()
    for part in (SOURCE.read_bytes(), " ".join([compiler, *flags]).encode(), _processor().encode()):
        digest.update(part)
    built = _cache_dir() / f"sparse_conv-{digest.hexdigest()[:16]}.so"
    if built.exists():
        return built
    built.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=built.parent)
    os.close(fd)
    try:
        run = subprocess.run([compiler, *flags, "-o", tmp, str(SOURCE)], capture_output=True, text=True)
        if run.returncode:
            raise RuntimeError(f"{compiler} failed on {SOURCE} (-march={target()}): {run.stderr.strip()[-2000:]}")
        os.replace(tmp, built)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return built


def _declare(lib: ctypes.CDLL) -> None:
    p, i64, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int
    lib.occ_has_bf16.restype = i32
    lib.occ_isa.restype = ctypes.c_char_p
    lib.occ_supports.argtypes, lib.occ_supports.restype = [i32], i32
    lib.occ_set_dense_cells.argtypes, lib.occ_set_dense_cells.restype = [i64], i64
    lib.occ_conv_map.argtypes = [p, i64, p, i64, p, p, p, p, p, i32]
    lib.occ_conv_map.restype = None
    lib.occ_ray_cells.argtypes, lib.occ_ray_cells.restype = [p, p, p, p, i64, p, p, p], i64
    lib.occ_window_cells.argtypes, lib.occ_window_cells.restype = [p, i64, i64, p, p, p, p, p, p, p], i64
    f32 = ctypes.c_float
    lib.occ_map_decay_miss.argtypes, lib.occ_map_decay_miss.restype = [p, p, p, i64, f32, f32, f32, f32], None
    lib.occ_ray_mask.argtypes, lib.occ_ray_mask.restype = [p, p, i64, p, p, p, p], i64
    lib.occ_shift_zero.argtypes, lib.occ_shift_zero.restype = [p, i64, i64, i64, i64, i64, i64, i64], None
    lib.occ_map_read.argtypes, lib.occ_map_read.restype = [p, p, i64, i64, f32, p, p, p], i64
    lib.occ_strided_outputs.argtypes = [p, i64, p, p, p, p, p]
    lib.occ_strided_outputs.restype = i64
    lib.occ_shortcut_add.argtypes = [p, i32, i32, i32, i32, p, i64, p]
    lib.occ_shortcut_add.restype = None
    lib.occ_conv_transpose3d_f32.argtypes = [p, i32, i32, i32, i32, p, p, i32, p, p, p, i32, i32, i32, i32, p, i32]
    lib.occ_conv_transpose3d_f32.restype = i32
    for name in ("occ_conv_f32", "occ_conv_bf16"):
        getattr(lib, name).argtypes = [p, i64, i32, p, i64, i32, p, p, i32, i32, p, i32]
        getattr(lib, name).restype = i32


def library() -> ctypes.CDLL | None:
    """The loaded kernels, building them on the first call; None where they cannot be had (see
    :func:`unavailable_reason`)."""
    global _lib, _reason, _tried
    if _tried:
        return _lib
    _tried = True
    if os.environ.get("OCCMAE_NATIVE", "1") == "0":
        _reason = "turned off by OCCMAE_NATIVE=0"
        return None
    compiler = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if compiler is None:
        _reason = "no C++ compiler (g++ or $CXX) on PATH"
    else:
        try:
            lib = ctypes.CDLL(str(_build(compiler)))
            _declare(lib)
            _lib = lib
        except (OSError, RuntimeError) as err:
            _reason = str(err)
    if _lib is None:
        log.warning("native sparse kernels unavailable (%s); using the PyTorch path", _reason)
    return _lib


def unavailable_reason() -> str | None:
    """Why :func:`library` returned None (None while it is loaded or not yet tried)."""
    return _reason


def isa() -> str | None:
    """The instruction set of the loaded build's kernels: ``avx512-bf16``, ``avx512``, ``avx2``, ``neon`` or
    ``portable``; None where there is no build (:func:`unavailable_reason`)."""
    lib = library()
    return None if lib is None else lib.occ_isa().decode()


def has_bf16() -> bool:
    """Whether the loaded build has the bfloat16 kernels (a processor with AVX-512-BF16)."""
    lib = library()
    return bool(lib is not None and lib.occ_has_bf16())


def supports(c_out: int) -> bool:
    """Whether the kernels take a convolution with ``c_out`` output channels (16, 32, 64, 128)."""
    lib = library()
    return bool(lib is not None and lib.occ_supports(int(c_out)))


def serves(t: torch.Tensor) -> bool:
    """Whether a step on ``t`` may run on these kernels: inference (no autograd: they have no backward) on the CPU,
    where they are built."""
    return not torch.is_grad_enabled() and t.device.type == "cpu" and library() is not None


def set_dense_cells(cells: int) -> int:
    """Largest grid (cells, batch included) whose lookups use a dense table rather than the hash (default
    2 ** 24); returns the previous limit. For tests of the hash path."""
    return int(library().occ_set_dense_cells(int(cells)))


def _ptr(t: torch.Tensor) -> int:
    return t.data_ptr()


def _check(t: torch.Tensor, dtype: torch.dtype, shape: tuple, name: str) -> None:
    """ValueError naming ``name`` unless ``t`` is a contiguous CPU tensor of ``dtype`` and ``shape`` (None: any)."""
    if t.dtype != dtype or not t.is_contiguous() or t.device.type != "cpu":
        raise ValueError(f"{name}: expected a contiguous CPU {dtype} tensor, got {t.dtype} on {t.device}"
                         f"{'' if t.is_contiguous() else ', not contiguous'}")
    if t.dim() != len(shape) or any(s is not None and s != n for s, n in zip(shape, t.shape)):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {tuple(t.shape)}")


def _check_grid(shape, coords: torch.Tensor, name: str) -> None:
    """The kernels pack (b, z, y, x) into 16 bits each (the hash's keys): say so where a grid or batch is larger."""
    if max(int(n) for n in shape) >= 1 << 16 or (len(coords) and int(coords[:, 0].max()) >= 1 << 15):
        raise ValueError(f"{name}: grid {tuple(int(n) for n in shape)} or batch too large for the native kernels' "
                         "16-bit keys")


def _triple(v) -> torch.Tensor:
    return torch.tensor([int(a) for a in v], dtype=torch.int32)


def conv_map(in_coords: torch.Tensor, out_coords: torch.Tensor, shape, kernel, stride, padding,
             threads: int | None = None) -> torch.Tensor:
    """(M_out, K) int32 rows of ``in_coords`` ((M_in, 4) int32 (b, z, y, x), on a grid of ``shape`` (nz, ny, nx))
    that tap t of a convolution reads for output ``out_coords[o]`` (input ``o * stride - padding + t`` per axis,
    taps in kz, ky, kx order); M_in where that voxel is absent."""
    lib = library()
    _check(in_coords, torch.int32, (None, 4), "in_coords")
    _check(out_coords, torch.int32, (None, 4), "out_coords")
    _check_grid(shape, in_coords, "in_coords")
    k = int(kernel[0]) * int(kernel[1]) * int(kernel[2])
    nbr = torch.empty((len(out_coords), k), dtype=torch.int32)
    keep = [_triple(v) for v in (shape, kernel, stride, padding)]
    lib.occ_conv_map(_ptr(in_coords), len(in_coords), _ptr(out_coords), len(out_coords), *map(_ptr, keep),
                     _ptr(nbr), threads or torch.get_num_threads())
    return nbr


def ray_cells(origin: torch.Tensor, u: torch.Tensor, p_in: torch.Tensor, crossings: torch.Tensor, shape,
              mask: torch.Tensor | None = None) -> torch.Tensor | None:
    """Flat indices (z * ny + y) * nx + x into a grid of ``shape`` (nz, ny, nx) of the voxels the rays cross:
    per ray (voxel units, float64: ``origin`` (3,), direction ``u`` (R, 3), entry point ``p_in`` (R, 3), and
    ``crossings`` (R, 3) int64, the integer planes it passes per axis), its entry voxel and the voxel beyond each
    plane; what :func:`occmae_core.rays.ray_crossings` enumerates in PyTorch, the same voxels exactly. With
    ``mask`` (a contiguous bool grid of ``shape``), those voxels are set True there instead, and None returned."""
    lib = library()
    _check(origin, torch.float64, (3,), "origin")
    _check(u, torch.float64, (None, 3), "u")
    _check(p_in, torch.float64, (len(u), 3), "p_in")
    _check(crossings, torch.int64, (len(u), 3), "crossings")
    if len(crossings) and int(crossings.min()) < 0:
        raise ValueError("crossings: counts of planes cannot be negative")
    grid = _triple(shape)  # held here: a temporary's buffer would be freed before the call reads it
    if mask is not None:
        _check(mask, torch.bool, tuple(int(n) for n in shape), "mask")
        lib.occ_ray_cells(_ptr(origin), _ptr(u), _ptr(p_in), _ptr(crossings), len(u), _ptr(grid), None, _ptr(mask))
        return None
    out = torch.empty(len(u) + int(crossings.sum()), dtype=torch.int64)
    n = lib.occ_ray_cells(_ptr(origin), _ptr(u), _ptr(p_in), _ptr(crossings), len(u), _ptr(grid), _ptr(out), None)
    return out[:n]


def ray_mask(origin: torch.Tensor, ends: torch.Tensor, lo: torch.Tensor, voxel_size: torch.Tensor, shape,
             mask: torch.Tensor) -> int:
    """Set in ``mask`` (a contiguous bool grid of ``shape`` (nz, ny, nx)) the voxels that the rays from ``origin``
    ((3,) float64, voxel units) to ``ends`` ((R, 3) float32, m) cross, the grid's lower corner at ``lo`` and its
    voxel edge ``voxel_size`` ((3,) float64 each, m): :func:`occmae_core.rays.ray_mask`'s clipping and
    :func:`ray_cells`' enumeration in one call, the same voxels exactly. Returns the voxels set (repeats counted)."""
    lib = library()
    _check(origin, torch.float64, (3,), "origin")
    _check(ends, torch.float32, (None, 3), "ends")
    _check(lo, torch.float64, (3,), "lo")
    _check(voxel_size, torch.float64, (3,), "voxel_size")
    _check(mask, torch.bool, tuple(int(n) for n in shape), "mask")
    grid = _triple(shape)
    return int(lib.occ_ray_mask(_ptr(origin), _ptr(ends), len(ends), _ptr(lo), _ptr(voxel_size), _ptr(grid),
                                _ptr(mask)))


def window_cells(points: torch.Tensor, pose: torch.Tensor, voxel_size: torch.Tensor, shape,
                 slot: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The (N, C) float32 ``points`` (x, y, z first, C >= 3) moved by ``pose`` ((3, 4) float64 [R | t], into a
    grid's corner frame, m) and grouped by the voxel of a grid of ``shape`` (nz, ny, nx) with edges ``voxel_size``
    ((3,) float64, m) each lies in: (G,) int64 flat voxels (z * ny + y) * nx + x in order of first appearance and
    (G, 3) float32 the mean of each group's moved points; points outside the grid, non-finite ones and (0, 0, 0)
    (a driver's no-return) are left out. ``slot``: an int32 grid of ``shape`` holding -1 everywhere, as it does
    again after the call, for a caller that groups cloud after cloud (a new one is 10 MB to fill for the local
    map's window); default: a new one."""
    lib = library()
    _check(points, torch.float32, (None, None), "points")
    _check(pose, torch.float64, (3, 4), "pose")
    _check(voxel_size, torch.float64, (3,), "voxel_size")
    if points.shape[1] < 3:
        raise ValueError(f"points: expected x, y, z first, got {points.shape[1]} columns")
    rt = torch.cat([pose[:, :3].reshape(-1), pose[:, 3]]).contiguous()
    grid = _triple(shape)
    if slot is None:
        slot = torch.full([int(v) for v in shape], -1, dtype=torch.int32)
    _check(slot, torch.int32, tuple(int(v) for v in shape), "slot")
    n = len(points)
    cells = torch.empty(n, dtype=torch.int64)
    sums = torch.empty((n, 3), dtype=torch.float64)
    counts = torch.empty(n, dtype=torch.int64)
    g = lib.occ_window_cells(_ptr(points), n, points.shape[1], _ptr(rt), _ptr(voxel_size), _ptr(grid), _ptr(slot),
                             _ptr(cells), _ptr(sums), _ptr(counts))
    return cells[:g].clone(), (sums[:g] / counts[:g, None]).float()


def map_decay_miss(log_odds: torch.Tensor, known: torch.Tensor, crossed: torch.Tensor, decay: float, miss: float,
                   clamp_min: float, clamp_max: float) -> None:
    """In place over a map's (V,) float32 ``log_odds`` and bool ``known``: every voxel times ``decay``, plus
    ``miss`` clamped to [clamp_min, clamp_max] and known where ``crossed`` ((V,) bool), in one pass."""
    lib = library()
    _check(log_odds, torch.float32, (None,), "log_odds")
    _check(known, torch.bool, (len(log_odds),), "known")
    _check(crossed, torch.bool, (len(log_odds),), "crossed")
    lib.occ_map_decay_miss(_ptr(log_odds), _ptr(known), _ptr(crossed), len(log_odds), float(decay), float(miss),
                           float(clamp_min), float(clamp_max))


def shift_zero(grid: torch.Tensor, shift) -> None:
    """In place: the contiguous [nz, ny, nx] ``grid`` seen from a window moved by ``shift`` (dx, dy, dz) voxels,
    new [k, j, i] = old [k + dz, j + dy, i + dx], zero (0.0, False) where the old window held nothing."""
    lib = library()
    if grid.dim() != 3 or not grid.is_contiguous() or grid.device.type != "cpu":
        raise ValueError(f"grid: expected a contiguous CPU [nz, ny, nx] tensor, got shape {tuple(grid.shape)}")
    lib.occ_shift_zero(_ptr(grid), grid.element_size(), *grid.shape, int(shift[2]), int(shift[1]), int(shift[0]))


def map_read(log_odds: torch.Tensor, known: torch.Tensor, threshold: float, band: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """One pass over a map's [nz, ny, nx] float32 ``log_odds`` and bool ``known``: (K,) int64 the flat indices of
    the occupied voxels (known, log-odds >= ``threshold``), ascending, and (ny, nx) uint8 each column's highest
    state over the slices where ``band`` ((nz,) bool): 0 unknown, 1 known, 2 occupied."""
    lib = library()
    _check(log_odds, torch.float32, (None, None, None), "log_odds")
    _check(known, torch.bool, tuple(log_odds.shape), "known")
    _check(band, torch.bool, (log_odds.shape[0],), "band")
    nz, ny, nx = log_odds.shape
    occupied = torch.empty(log_odds.numel(), dtype=torch.int64)  # untouched pages cost nothing
    column = torch.empty((ny, nx), dtype=torch.uint8)
    n = lib.occ_map_read(_ptr(log_odds), _ptr(known), nz, ny * nx, float(threshold), _ptr(band), _ptr(occupied),
                         _ptr(column))
    return occupied[:n].clone(), column


def strided_outputs(in_coords: torch.Tensor, out_shape, kernel, stride, padding) -> torch.Tensor:
    """(M_out, 4) int32: every voxel of the grid ``out_shape`` a strided convolution reaches from ``in_coords``
    ((M_in, 4) int32 (b, z, y, x)), sorted by (b, z, y, x)."""
    lib = library()
    _check(in_coords, torch.int32, (None, 4), "in_coords")
    _check_grid(out_shape, in_coords, "in_coords")
    k = int(kernel[0]) * int(kernel[1]) * int(kernel[2])
    buf = torch.empty((len(in_coords) * k, 4), dtype=torch.int32)
    keep = [_triple(v) for v in (out_shape, kernel, stride, padding)]
    n = lib.occ_strided_outputs(_ptr(in_coords), len(in_coords), *map(_ptr, keep), _ptr(buf))
    return buf[:n].clone()


def conv(x: torch.Tensor, neighbours: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, relu: bool,
         threads: int | None = None) -> torch.Tensor:
    """act(bias + sum over present taps of ``x[neighbours[:, t]] @ weight[t]``): (M, C_out), x's dtype.

    Args:
        x: (N, C_in) float32 or bfloat16 features (bfloat16: C_in even).
        neighbours: (M, K) int32 rows of x, N where absent (:func:`conv_map`); any row outside 0 .. N - 1 reads
            as absent, so a wrong table can give wrong sums but never a read outside x.
        weight: float32 (K, C_in, C_out), or bfloat16 (K, C_in / 2, C_out, 2) (:func:`pack_weight`).
        bias: (C_out,) float32.
        relu: apply ReLU.
    """
    lib = library()
    _check(x, x.dtype, (None, None), "x")
    _check(neighbours, torch.int32, (None, None), "neighbours")
    _check(bias, torch.float32, (None,), "bias")
    n, c_in = x.shape
    m, k = neighbours.shape
    c_out = bias.shape[0]
    out = torch.empty((m, c_out), dtype=x.dtype)
    if x.dtype == torch.float32:
        _check(weight, torch.float32, (k, c_in, c_out), "weight")
        fn = lib.occ_conv_f32
    elif x.dtype == torch.bfloat16:
        _check(weight, torch.bfloat16, (k, c_in // 2, c_out, 2), "weight")
        fn = lib.occ_conv_bf16
    else:
        raise ValueError(f"x: float32 or bfloat16, got {x.dtype}")
    code = fn(_ptr(x), n, c_in, _ptr(neighbours), m, k, _ptr(weight), _ptr(bias), c_out, int(relu), _ptr(out),
              threads or torch.get_num_threads())
    if code:
        raise ValueError({-1: f"no native kernel for {c_out} output channels (16, 32, 64, 128)",
                          -2: "this build has no bfloat16 kernels (the processor lacks AVX-512-BF16)",
                          -3: f"bfloat16 needs an even number of input channels, got {c_in}"}[code])
    return out


def pack_weight(weight: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """(K, C_in, C_out) float32 weight in the kernels' layout for ``dtype``: itself for float32; for bfloat16,
    (K, ceil(C_in / 2), C_out, 2), pairs of input channels interleaved (an odd C_in gains a zero channel)."""
    if dtype == torch.float32:
        return weight.float().contiguous()
    k, c_in, c_out = weight.shape
    if c_in % 2:
        weight = torch.cat([weight, weight.new_zeros(k, 1, c_out)], dim=1)
    return weight.reshape(k, -1, 2, c_out).transpose(2, 3).contiguous().to(torch.bfloat16)


def conv_transpose3d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, stride, padding,
                     output_padding, relu: bool, threads: int | None = None) -> torch.Tensor:
    """``F.conv_transpose3d`` (+ ReLU) for float32 [B, C_in, Z, Y, X] inputs and [C_in, C_out, kz, ky, kx] weights,
    by phases: no scatter, multiply-adds over contiguous input rows (what serves the dense decoder's few-channel
    layers, where oneDNN is slow). Returns [B, C_out, Zo, Yo, Xo]."""
    lib = library()
    b, c_in, z, y, xs = x.shape
    _check(x, torch.float32, tuple(x.shape), "x")
    _check(weight, torch.float32, (c_in, None, None, None, None), "weight")
    c_out = weight.shape[1]
    kernel = weight.shape[2:]
    if bias is not None:
        _check(bias, torch.float32, (c_out,), "bias")
    size = [(n - 1) * s - 2 * p + k + o for n, s, p, k, o in zip((z, y, xs), stride, padding, kernel, output_padding)]
    out = torch.empty((b, c_out, *size), dtype=torch.float32)
    keep = [_triple(v) for v in (kernel, stride, padding)]
    for i in range(b):
        code = lib.occ_conv_transpose3d_f32(_ptr(x[i]), c_in, z, y, xs, _ptr(weight), 0 if bias is None else _ptr(bias),
                                            c_out, *map(_ptr, keep), *size, int(relu), _ptr(out[i]),
                                            threads or torch.get_num_threads())
        if code:
            raise ValueError(f"x: rows of {size[2]} voxels are longer than the native kernel takes (4096)")
    return out


def shortcut_add(logits: torch.Tensor, coords: torch.Tensor, values: torch.Tensor, height: int) -> torch.Tensor:
    """``logits`` [B, nz, ny, nx] float32 plus, in place, each voxel's (M, 27) ``values`` at its neighbours: voxel
    (b, z, y, x) of ``coords`` ((M, 4) int32) adds ``values[m, t]`` at (z - oz, y - oy, x - ox) for tap t of the
    offsets (oz, oy, ox) in -1 .. 1 (kz, ky, kx order), inside the grid's lowest ``height`` layers."""
    lib = library()
    _check(logits, torch.float32, (None, None, None, None), "logits")
    _check(coords, torch.int32, (None, 4), "coords")
    _check(values, torch.float32, (len(coords), 27), "values")
    _, nz, ny, nx = logits.shape
    lib.occ_shortcut_add(_ptr(logits), nz, ny, nx, int(height), _ptr(coords), len(coords), _ptr(values))
    return logits
