"""Helpers shared by the benchmark scripts: timing and a plain-text table."""
from __future__ import annotations

import os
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
