"""The online ground truth on real drives: ray traversal speed, and what the moving-object rule does.

    python benchmarks/bench_truth.py [--window 5] [--repeats 3]

Per KITTI odometry drive (frame 4, the realtime grid): the time of one sweep's exact ray traversal
(``ray_free_space``; target under 1 s on 2 cores) and of the whole +-window ground truth; then the rule for
moving objects (a voxel of another sweep counts as occupied only where ``min_sweeps`` = 2 sweeps agree), measured
against SemanticKITTI's point labels: of the voxels that one other sweep alone marks (kept by ``min_sweeps`` 1,
removed by 2), the share holding a point labelled moving (classes 252-259), against that share among the voxels
both rules keep. A rule that removes smears should remove mostly moving voxels.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import kitti_drives, table  # noqa: E402

from occmae_core.config import preset  # noqa: E402
from occmae_core.rays import ray_free_space  # noqa: E402
from occmae_core.truth import fused_truth, voxel_hits  # noqa: E402

MOVING = np.arange(252, 260)


def moving_voxels(seq, frames: list, t: int, window: int, voxel) -> torch.Tensor:
    """Voxels of frame t's grid holding a point labelled moving in any sweep of the window (``seq``: a
    KittiSequence, for its labels)."""
    inv_t = np.linalg.inv(frames[t].pose)
    grid = torch.zeros(voxel_hits(np.zeros((0, 3), np.float32), voxel).shape, dtype=torch.bool)
    for j in range(max(0, t - window), min(len(frames), t + window + 1)):
        labels = seq.labels(j)
        if labels is None:
            continue
        moving = np.isin(labels & 0xFFFF, MOVING)
        m = inv_t @ frames[j].pose
        pts = frames[j].xyz[moving].astype(np.float64) @ m[:3, :3].T + m[:3, 3]
        grid |= voxel_hits(pts.astype(np.float32), voxel)
    return grid


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--window", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(2)
    voxel = preset("realtime").voxel
    rows = []
    for drive, seq, frames in kitti_drives():
        t = min(4, len(frames) - 1)
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            free = ray_free_space(np.zeros(3), frames[t].xyz, voxel)
            times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        strict = fused_truth(frames, t, voxel, args.window, min_sweeps=2)
        fused_s = time.perf_counter() - t0
        loose = fused_truth(frames, t, voxel, args.window, min_sweeps=1)
        moving = moving_voxels(seq, frames, t, args.window, voxel)
        removed = loose.occupied & ~strict.occupied
        kept = strict.occupied & ~voxel_hits(frames[t].xyz, voxel)  # kept from other sweeps
        share = lambda g: float((g & moving).sum()) / max(int(g.sum()), 1)  # noqa: E731
        rows.append([drive, len(frames[t].xyz), f"{1e3 * sorted(times)[len(times) // 2]:.0f}", int(free.sum()),
                     f"{fused_s:.1f}", int(strict.occupied.sum()), int(loose.occupied.sum()), int(removed.sum()),
                     f"{100 * share(removed):.1f} %", f"{100 * share(kept):.2f} %"])
        print(*rows[-1], flush=True)
    print(f"\nframe 4 of each drive, realtime grid, +-{args.window} sweeps")
    print(table(["drive", "points", "rays of one sweep (ms)", "voxels crossed", "whole truth (s)",
                 "occupied (2 agree)", "occupied (1 enough)", "removed by the rule", "moving among removed",
                 "moving among kept (others)"], rows))


if __name__ == "__main__":
    main()
