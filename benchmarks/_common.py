"""Helpers shared by the benchmark scripts: timing, a plain-text table, and the processor each figure was measured on."""
from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

ROOT = Path(__file__).resolve().parents[1]
REALDATA = Path(os.environ.get("OCCMAE_REALDATA", str(ROOT.parent / "shared" / "realdata")))


def median_time(fn: Callable[[], object], repeats: int, warmup: int = 2) -> float:
    """Median wall time of ``fn()`` in seconds."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    times.sort()
    return times[len(times) // 2]


def table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """Rows formatted as an aligned text table."""
    cells = [[str(h) for h in headers]] + [[f"{c:.3g}" if isinstance(c, float) else str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    line = lambda r: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))
    return "\n".join([line(cells[0]), "  ".join("-" * w for w in widths)] + [line(r) for r in cells[1:]])


def odometry_sequences() -> Path:
    """$OCCMAE_REALDATA/kitti_odometry/sequences; exits naming the folder when its drives are absent."""
    import sys

    seqs = REALDATA / "kitti_odometry" / "sequences"
    if not (seqs / "00").is_dir():
        sys.exit(f"the KITTI odometry drives are not under {seqs} (set OCCMAE_REALDATA)")
    return seqs


def kitti_drives():
    """(name, KittiSequence, its frames) for every KITTI odometry drive under $OCCMAE_REALDATA; exits naming the
    folder when it is absent."""
    import sys

    from occmae_core.sources import KittiSequence

    seqs = REALDATA / "kitti_odometry" / "sequences"
    if not seqs.is_dir():
        sys.exit(f"the KITTI odometry drives are not under {seqs} (set OCCMAE_REALDATA)")
    for drive in sorted(p.name for p in seqs.iterdir()):
        seq = KittiSequence(seqs / drive)
        yield drive, seq, [seq.frame(i) for i in range(len(seq))]


def kitti_cloud_bodies(n: int) -> list:
    """``n`` 64-beam cloud bodies (x, y, z, intensity in the Velodyne layout): the KITTI sequence scans under
    $OCCMAE_REALDATA repeated, or simulated HDL-64E sweeps when they are absent."""
    import numpy as np

    from occmae_core.pointcloud2 import VELODYNE_DTYPE, encode

    scans = sorted((REALDATA / "kitti_sequence").glob("*.bin"))
    if not scans:
        from occmae_core.simulate import Simulation, encode as sim_encode

        sim = Simulation("hdl64", 0)
        return [sim_encode(sim.frame(k % 5).points) for k in range(n)]
    out = []
    for k in range(n):
        s = np.fromfile(scans[k % len(scans)], np.float32).reshape(-1, 4)
        arr = np.zeros(len(s), VELODYNE_DTYPE)
        for j, name in enumerate(("x", "y", "z", "intensity")):
            arr[name] = s[:, j]
        out.append(encode(arr))
    return out


def ouster_like(scan, nan_share: float = 0.1):
    """(N, 4) x, y, z, intensity as an Ouster-like 48-byte structured array with ``nan_share`` more rows of NaN
    (no return), as organized drivers send them."""
    import numpy as np

    dtype = np.dtype({"names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range"],
                      "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2", "<u2", "<u2", "<u4"],
                      "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32], "itemsize": 48})
    n = len(scan)
    arr = np.zeros(n + int(round(n * nan_share / (1 - nan_share))), dtype)
    for j, name in enumerate(("x", "y", "z", "intensity")):
        arr[name][:n] = scan[:, j]
        arr[name][n:] = np.nan if j < 3 else 0.0
    return arr


def processor() -> str:
    """This machine's processor and the instruction sets that decide occmae's speed, in one line: every speed
    figure is printed under it (figures from different processors are not comparable)."""
    try:
        info = open("/proc/cpuinfo").read().splitlines()
    except OSError:
        info = []
    model = next((ln.split(":", 1)[1].strip() for ln in info if ln.startswith("model name")), platform.processor())
    family = next((ln.split(":", 1)[1].strip() for ln in info if ln.startswith("cpu family")), "?")
    number = next((ln.split(":", 1)[1].strip() for ln in info if ln.startswith("model\t")), "?")
    from occmae_core.model import native

    flags = native.processor_flags()
    have = [f for f in ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "asimd", "sve") if f in flags]

    built = native.isa() or f"unavailable ({native.unavailable_reason()})"
    import torch

    return (f"processor: {model} (family {family} model {number}, {platform.machine()}), {os.cpu_count()} cores, "
            f"flags {' '.join(have) or 'none of avx2/avx512'}; native kernels {built} (-march={native.target()}); "
            f"PyTorch CPU kernels {torch.backends.cpu.get_cpu_capability()}")


#: what limits PyTorch's own kernels to AVX2 (MKL's BLAS, oneDNN, ATen), so that a floor or a reference row is
#: measured with the instruction set of an AVX2 build of the native kernels
AVX2_ONLY = {"MKL_ENABLE_INSTRUCTIONS": "AVX2", "ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2"}


def same_isa_as_the_kernels() -> None:
    """Where the native kernels are forced to AVX2 (``OCCMAE_NATIVE_TARGET=x86-64-v3``) on a processor with
    AVX-512, run this script again with PyTorch limited to AVX2 too (it reads those variables only at start-up):
    the arithmetic floor and the PyTorch rows then use the instruction set of the kernels they are compared with."""
    target = os.environ.get("OCCMAE_NATIVE_TARGET", "")
    if target != "x86-64-v3" or all(os.environ.get(k) == v for k, v in AVX2_ONLY.items()):
        return
    from occmae_core.model import native

    if "avx512f" in native.processor_flags():
        print("OCCMAE_NATIVE_TARGET=x86-64-v3 on an AVX-512 processor: running again with PyTorch limited to AVX2 "
              f"({' '.join(f'{k}={v}' for k, v in AVX2_ONLY.items())})", flush=True)
        os.execve(sys.executable, [sys.executable, *sys.argv], {**os.environ, **AVX2_ONLY})
