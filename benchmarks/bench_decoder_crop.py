"""The folded dense decoder decoding only the columns that active cells reach, against the whole grid, same run.

    python benchmarks/bench_decoder_crop.py [--checkpoint CKPT] [--repeats 5] [--threads 2]

``FoldedDenseDecoder`` (what the node runs for a dense checkpoint such as the bundled one) decodes the rectangle of
bird's-eye columns that the encoder's active stride-8 cells can reach and fills the rest with its output for an
empty input; that is exact, so the published voxels must be the same. Per source (the bundled 16-beam sample bag;
real 64-beam KITTI odometry scans when ``../shared/realdata`` is there), on each frame: the share of columns
decoded, the decoder's time both ways (alternating, median over frames and repeats), the node's whole model and
occupancy path (``OnlinePredictor.process``) both ways, and whether both publish the same voxels.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REALDATA, table  # noqa: E402

from occmae_core.checkpoint import load_model  # noqa: E402
from occmae_core.features import point_features  # noqa: E402
from occmae_core.online import OnlinePredictor  # noqa: E402
from occmae_core.sources import iter_frames  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def sources(features) -> dict[str, list[np.ndarray]]:
    out = {"sample bag (16 beams, simulated)": [point_features(f, features) for f in
                                                iter_frames([ROOT / "bags" / "sample_vlp16"],
                                                            fields=list(features.extra))]}
    seqs = REALDATA / "kitti_odometry" / "sequences"
    if seqs.is_dir():
        scans = sorted(seqs.glob("0*/velodyne/*.bin"))[::5]
        out["KITTI odometry (64 beams, real)"] = [np.fromfile(p, np.float32).reshape(-1, 4) for p in scans]
    else:
        print(f"no KITTI odometry drives under {seqs}: the sample bag only")
    return out


def main() -> None:
    from occmae_ros.occupancy_node import default_checkpoint

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=default_checkpoint(), help="a dense-decoder checkpoint")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model, _ = load_model(args.checkpoint)
    if model.sparse:
        sys.exit(f"{args.checkpoint} has the sparse decoder; this compares the dense one's two paths")
    cropped = OnlinePredictor(model, threshold=model.config.train.node_threshold)
    whole = OnlinePredictor(model, threshold=model.config.train.node_threshold, fast_encoder=cropped.fast_encoder)
    whole.fast_decoder.FULL_SHARE = 0.0  # every frame through the whole grid: the previous path
    rows = []
    for name, clouds in sources(model.config.features).items():
        share, dec, node, same = [], {"crop": [], "whole": []}, {"crop": [], "whole": []}, True
        voxels: dict[str, set] = {}
        for rep in range(args.repeats + 1):
            for i, pts in enumerate(clouds):
                with torch.no_grad():
                    encoded = model.predict([torch.from_numpy(cropped.in_range(pts))], decode=False,
                                            encoder=cropped.fast_encoder).encoded
                    y0, y1, x0, x1 = cropped.fast_decoder.active_columns(encoded)
                    ny8, nx8 = encoded.spatial_shape[1:]
                    pair = [("crop", cropped), ("whole", whole)]
                    for key, p in (pair if (rep + i) % 2 else pair[::-1]):  # alternate which runs first
                        t0 = time.perf_counter()
                        p.fast_decoder(encoded)
                        t1 = time.perf_counter()
                        result = p.process(pts)
                        t2 = time.perf_counter()
                        if rep:  # the first pass warms up
                            dec[key].append(t1 - t0)
                            node[key].append(t2 - t1)
                        voxels[key] = set(map(tuple, result.occupied_xyz.tolist()))
                    same &= voxels["crop"] == voxels["whole"]
                if rep == 0:
                    share.append((y1 - y0) * (x1 - x0) / (ny8 * nx8))

        def ms(v):
            return 1e3 * float(np.median(v))

        rows.append([name, len(clouds), f"{100 * np.mean(share):.0f} % ({100 * min(share):.0f}-{100 * max(share):.0f})",
                     f"{ms(dec['whole']):.1f}", f"{ms(dec['crop']):.1f}", f"{ms(dec['whole']) / ms(dec['crop']):.2f}x",
                     f"{ms(node['whole']):.1f}", f"{ms(node['crop']):.1f}", f"{ms(node['whole']) / ms(node['crop']):.2f}x",
                     "yes" if same else "NO"])
    print(f"checkpoint {args.checkpoint}, {args.threads} threads, median over {args.repeats} passes; crop used "
          f"where the rectangle is under {100 * cropped.fast_decoder.FULL_SHARE:.0f} % of the columns")
    print(table(["source", "frames", "columns active cells reach", "decoder whole ms", "cropped ms", "ratio",
                 "process() whole ms", "cropped ms", "ratio", "same voxels"], rows))


if __name__ == "__main__":
    main()
