"""Per-preset cost of the Occupancy-MAE steps on real KITTI scans (2 CPU threads).

    python benchmarks/bench_model.py [--presets kitti realtime ...] [--repeats 3] [--no-backward-for kitti waymo]

For each preset: the time of voxelize, mask, encode, decode, loss and backward, the voxel counts, and the
encoder's arithmetic (GFLOP from the kernel-map pair counts: 2 x pairs x C_in x C_out per layer) against the
machine's measured float32 matmul peak on the same threads. Presets that need channels the KITTI scans lack
(waymo: elongation, nuscenes: time_lag) get zeros there.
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

from occmae_core.config import PRESETS, preset  # noqa: E402
from occmae_core.masking import range_aware_mask  # noqa: E402
from occmae_core.model.losses import focal_loss  # noqa: E402
from occmae_core.model.occmae import OccupancyMAE  # noqa: E402


def matmul_peak_gflops(threads: int, tries: int = 5) -> float:
    """Best of ``tries`` 2048^3 float32 matmuls: what these cores reach on dense arithmetic."""
    torch.set_num_threads(threads)
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    best = float("inf")
    for _ in range(tries):
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2 * 2048 ** 3 / best / 1e9


def encoder_gflop(model: OccupancyMAE, encoded, num_input: int) -> float:
    """Multiply-adds x 2 of every sparse convolution, from the pairs each kernel map holds."""
    pairs_of = {}
    for key, data in encoded.indice_dict.items():
        num = data.indice_pair_num.long()
        k = len(num)
        pairs = int(num.sum())
        if data.is_subm:
            # spconv keeps one half of a submanifold map (the other is its mirror) and does the centre directly
            if k > 1 and int(num[k // 2 + 1:].sum()) == 0:
                pairs += int(num[: k // 2].sum())
            if k > 1 and int(num[k // 2]) == 0:
                pairs += int(data.indices.shape[0]) if hasattr(data, "indices") else num_input
        pairs_of[key] = pairs
    flop = 0
    for mod in model.encoder.modules():
        key = getattr(mod, "indice_key", None)
        if key in pairs_of:
            flop += 2 * pairs_of[key] * mod.in_channels * mod.out_channels
    return flop / 1e9


def scan_points(cfg, scan: np.ndarray) -> torch.Tensor:
    extra = cfg.features.num_features - 4
    pts = np.concatenate([scan, np.zeros((len(scan), extra), np.float32)], axis=1) if extra else scan
    return torch.from_numpy(np.ascontiguousarray(pts))


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def bench_preset(name: str, scans: list[np.ndarray], repeats: int, backward: bool) -> dict:
    cfg = preset(name)
    torch.manual_seed(0)
    model = OccupancyMAE(cfg).train()
    rows = []
    for r in range(repeats):
        pts = [scan_points(cfg, scans[r % len(scans)])]
        g = torch.Generator().manual_seed(r)
        t = {}
        vox, t["voxelize"] = timed(lambda: model.voxelizer()(pts, training=True, generator=g))
        hidden, t["mask"] = timed(lambda: range_aware_mask(vox.coords, cfg.voxel, cfg.masking, g))
        seen = vox.select(~hidden)
        (enc, multi), t["encode"] = timed(lambda: model.encode(seen))
        logits, t["decode"] = timed(lambda: model.decode(enc, multi))
        target = model.occupancy(pts)
        loss, t["loss"] = timed(lambda: focal_loss(logits, target, cfg.loss.alpha, cfg.loss.gamma))
        if backward:
            _, t["backward"] = timed(lambda: loss.backward())
            model.zero_grad(set_to_none=True)
        t["voxels"] = len(vox.coords)
        t["visible"] = len(seen.coords)
        t["occupied"] = int(target.sum())
        t["gflop"] = encoder_gflop(model, enc, len(seen.coords))
        logits = target = loss = enc = None  # free the full-grid tensors before the inference pass
        model.eval()  # inference: every voxel, test-time cap
        with torch.no_grad():
            full = model.voxelizer()(pts, training=False)
            (enc, _), t["encode_all"] = timed(lambda: model.encode(full))
            t["gflop_all"] = encoder_gflop(model, enc, len(full.coords))
            t["voxels_all"] = len(full.coords)
        model.train()
        rows.append(t)
    return {k: float(np.median([r[k] for r in rows])) if k in rows[0] else None for k in
            ("voxelize", "mask", "encode", "decode", "loss", "backward", "voxels", "visible", "occupied", "gflop",
             "encode_all", "gflop_all", "voxels_all")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=list(PRESETS))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-backward-for", nargs="*", default=["waymo", "once"],
                    help="presets whose dense backward would need >20 GB here")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    files = sorted((REALDATA / "kitti_object").glob("*.bin"))
    if not files:
        sys.exit(f"real KITTI scans not found under {REALDATA} (set OCCMAE_REALDATA)")
    scans = [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for f in files]
    peak = matmul_peak_gflops(args.threads)
    torch.set_num_threads(args.threads)
    rows = []
    for name in args.presets:
        r = bench_preset(name, scans, args.repeats, name not in args.no_backward_for)
        ms = lambda k: "-" if r[k] is None else f"{1e3 * r[k]:.0f}"
        achieved = r["gflop_all"] / r["encode_all"]
        rows.append([name, "x".join(str(v) for v in preset(name).voxel.grid_size), f"{r['voxels']:.0f}",
                     f"{r['visible']:.0f}", f"{r['occupied']:.0f}", ms("voxelize"), ms("mask"), ms("encode"),
                     f"{r['gflop']:.2f}", ms("decode"), ms("loss"), ms("backward"), f"{r['voxels_all']:.0f}",
                     ms("encode_all"), f"{r['gflop_all']:.2f}", f"{achieved:.1f} ({achieved / peak:.1%})"])
    print(f"{args.threads} threads; float32 matmul peak measured here: {peak:.0f} GFLOP/s; median of {args.repeats} "
          "real KITTI scans; times in ms")
    print("training step (masked, train cap) | inference encode (every voxel, test cap)")
    print(table(["preset", "grid x*y*z", "voxels", "visible", "occupied", "voxelize", "mask", "encode", "GFLOP",
                 "decode", "loss", "backward", "| voxels", "encode", "GFLOP", "GFLOP/s (of peak)"], rows))


if __name__ == "__main__":
    main()
