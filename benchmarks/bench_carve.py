"""The node's occupancy path with and without its two measures, in one run: carving the sweep's own free
space, and the input voxels taken from the encoder's voxelization instead of computed again.

    python benchmarks/bench_carve.py [--checkpoint CKPT] [--carve-beyond 50] [--repeats 5] [--threads 2]

Three ``OnlinePredictor`` paths, alternating frame by frame (median over frames and repeats):
- recomputed: the input voxels computed again from the points, nothing carved;
- reuse: the encoder's input voxels reused, nothing carved;
- reuse + carve: and the voxels beyond ``--carve-beyond`` that the sweep's own rays crossed dropped (the node's
  default with a checkpoint that carves).
Per source (the bundled 16-beam sample bag; real 64-beam KITTI odometry scans when ``../shared/realdata`` is
there): the occupancy stage (``process()``'s "occupancy" timing: the model's logits to published voxels and grid),
the whole ``process()``, the carving step alone, and the share of published voxels carving removed.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import table  # noqa: E402
from bench_decoder_crop import sources  # noqa: E402

from occmae_core.checkpoint import load_model  # noqa: E402
from occmae_core.online import OnlinePredictor  # noqa: E402


class RecomputingPredictor(OnlinePredictor):
    """The occupancy path without reuse: the input voxels computed again from the points."""

    def _input_voxels(self, pred, pts):
        return super()._input_voxels(None, pts)


def main() -> None:
    from occmae_ros.occupancy_node import default_checkpoint

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=default_checkpoint())
    ap.add_argument("--carve-beyond", type=float, help="metres (default: the checkpoint's, else 50)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model, _ = load_model(args.checkpoint)
    beyond = args.carve_beyond or (model.config.train.online_carve_beyond or 50.0)
    thr = model.config.train.node_threshold
    recomputing = RecomputingPredictor(model, threshold=thr)
    paths = {"recomputed": recomputing,
             "reuse": OnlinePredictor(model, threshold=thr, fast_encoder=recomputing.fast_encoder,
                                      fast_decoder=recomputing.fast_decoder),
             "reuse + carve": OnlinePredictor(model, threshold=thr, carve_beyond=beyond,
                                              fast_encoder=recomputing.fast_encoder, fast_decoder=recomputing.fast_decoder)}
    recomputing.warm_up()
    rows = []
    for name, clouds in sources(model.config.features).items():
        stage = {k: [] for k in paths}
        whole = {k: [] for k in paths}
        published = {k: 0 for k in paths}
        step = []
        order = list(paths)
        for rep in range(args.repeats + 1):
            for i, pts in enumerate(clouds):
                for key in order[(rep + i) % 3:] + order[:(rep + i) % 3]:  # rotate which runs first
                    t0 = time.perf_counter()
                    result = paths[key].process(pts)
                    if rep:  # the first pass warms up
                        whole[key].append(time.perf_counter() - t0)
                        stage[key].append(result.timings_ms["occupancy"] / 1e3)
                    if rep == 1:
                        published[key] += len(result.occupied_xyz)
                t0 = time.perf_counter()
                paths["reuse + carve"].carved_indices(paths["reuse + carve"].in_range(pts))
                if rep:
                    step.append(time.perf_counter() - t0)

        def ms(v):
            return 1e3 * float(np.median(v))

        base_stage, base_whole = ms(stage["recomputed"]), ms(whole["recomputed"])
        rows.append([name, len(clouds),
                     *[f"{ms(stage[k]):.1f} ({ms(stage[k]) / base_stage:.2f})" for k in paths],
                     *[f"{ms(whole[k]):.1f} ({ms(whole[k]) / base_whole:.2f})" for k in paths],
                     f"{ms(step):.1f}",
                     f"{100 * (1 - published['reuse + carve'] / max(published['reuse'], 1)):.1f} %",
                     "yes" if published["reuse"] == published["recomputed"] else "NO"])
    print(f"checkpoint {args.checkpoint}, carving beyond {beyond:g} m, {args.threads} threads, median over "
          f"{args.repeats} passes; ms (over the recomputed path)")
    print(table(["source", "frames", "occupancy stage: recomputed", "reuse", "reuse + carve",
                 "process(): recomputed", "reuse", "reuse + carve", "carving step ms", "published voxels carved",
                 "reuse publishes the same count"], rows))


if __name__ == "__main__":
    main()
