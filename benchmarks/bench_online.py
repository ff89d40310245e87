"""What the node publishes against multi-sweep ground truth, per drive: the online task's targets in one run.

    python benchmarks/bench_online.py [--bundled CKPT] [--window 5] [--out DIR] [--masked CKPT]

1. A checkpoint pretrained on real scans: ``occmae pretrain`` (realtime, 3 epochs, batch 1) on the 6 KITTI object
   scans and KITTI odometry drives 00, 01, 03 (or ``--masked``: that masked-stage checkpoint), then ``occmae
   train-online`` on drives 00, 01, 03 (3 epochs). It stays in a temporary folder (KITTI licence).
2. ``occmae eval --online``'s code for that checkpoint and the bundled one (simulator drives only), on each KITTI
   odometry drive separately (02 and 04 are held out of everything; 00, 01, 03 are the real checkpoint's training
   drives) and on a simulator drive that no training used (hdl64, seed 77).
3. A table per checkpoint and drive: IoU of the node's output, the input voxels and their dilation, overall and
   per band (bands with at least 1,000 true voxels count for the target), beyond 50 m also without carving the
   sweep's own free space (the node's ``carve_beyond`` off), published / true voxels, ECE; then whether each
   target holds: IoU above input and dilation overall and in every such band, published / true in
   0.7 .. 1.5, ECE at most 0.05.

About 10 minutes on 2 cores.
"""
from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REALDATA, odometry_sequences, table  # noqa: E402

from occmae_core.config import preset  # noqa: E402
from occmae_core.evaluation.online import evaluate_online  # noqa: E402
from occmae_core.train.loop import PretrainOptions, pretrain  # noqa: E402
from occmae_core.train.online import train_online  # noqa: E402

TRAIN_DRIVES = ("00", "01", "03")
HELD_OUT = ("02", "04")
BANDS = ("0-30", "30-50", "50-inf")


def targets(res: dict) -> tuple[list[str], bool]:
    """Cells of the target columns, and whether all hold."""
    m, i, d = res["model"], res["input"], res["dilation"]
    blocks = [("overall", m["overall"], i["overall"], d["overall"])]
    blocks += [(b, m["bands"][b], i["bands"][b], d["bands"][b]) for b in BANDS if m["bands"][b]["true_voxels"] >= 1000]
    beats = all(x["iou"] > max(y["iou"], z["iou"]) for _, x, y, z in blocks)
    ratio = 0.7 <= m["overall"]["count_ratio"] <= 1.5
    ece = m["ece"] <= 0.05
    return ["yes" if beats else "NO", "yes" if ratio else "NO", "yes" if ece else "NO"], beats and ratio and ece


def main() -> None:
    from occmae_ros.occupancy_node import default_checkpoint

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundled", default=default_checkpoint(), help="the shipped checkpoint to judge too")
    ap.add_argument("--window", type=int, default=5, help="ground truth from sweeps t - window .. t + window")
    ap.add_argument("--out", help="keep the real checkpoint here (default: a temporary folder, deleted)")
    ap.add_argument("--masked", help="start the real checkpoint's online stage from this masked-stage checkpoint "
                    "(e.g. an earlier run's OUT/masked/final.pth) instead of pretraining again")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    seqs = odometry_sequences()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out or tmp)
        from occmae_core.simulate import write_simulated_bag

        sim = write_simulated_bag(Path(tmp) / "sim_hdl64", "hdl64", 10, seed=77, progress=False)
        train = [str(p) for p in sorted((REALDATA / "kitti_object").glob("*.bin"))] + [str(seqs / s)
                                                                                    for s in TRAIN_DRIVES]
        masked = args.masked or pretrain(preset("realtime"), PretrainOptions(train, out / "masked", epochs=3,
                                                                             batch_size=1, progress=False))
        real = train_online(str(masked), [str(seqs / s) for s in TRAIN_DRIVES], out / "online", epochs=3,
                            window=args.window, progress=False)
        rows, summary = [], []
        for name, ckpt in (("real (KITTI 00 01 03)", str(real)), ("bundled (simulator)", args.bundled)):
            for drive in (*HELD_OUT, *TRAIN_DRIVES, "sim"):
                source = str(sim) if drive == "sim" else str(seqs / drive)
                res = evaluate_online(ckpt, [source], window=args.window, progress=False)
                uncarved = evaluate_online(ckpt, [source], window=args.window, progress=False,
                                           carve_beyond=float("inf"))["model"]["bands"]["50-inf"]["iou"] \
                    if res["carve_beyond"] != float("inf") else None
                role = "simulated, unseen" if drive == "sim" else ("held out" if drive in HELD_OUT else
                                                                   ("trained on" if name.startswith("real") else
                                                                    "unseen"))
                cells, ok = targets(res)
                m, i, d = res["model"], res["input"], res["dilation"]
                rows.append([name, f"{drive} ({role})",
                             f"{m['overall']['iou']:.3f} / {i['overall']['iou']:.3f} / {d['overall']['iou']:.3f}",
                             *[f"{m['bands'][b]['iou']:.4f} / {i['bands'][b]['iou']:.4f}"
                               + ("" if m["bands"][b]["true_voxels"] >= 1000 else " (<1k)") for b in BANDS],
                             "-" if uncarved is None else f"{uncarved:.4f}",
                             f"{m['overall']['count_ratio']:.2f}", f"{m['ece']:.3f}", f"{res['threshold']:.3f}",
                             "-" if res["carve_beyond"] == float("inf") else f"{res['carve_beyond']:g} m",
                             *cells])
                if "true_scene" in res:
                    ts = res["true_scene"]
                    summary.append(f"{name} on the simulated drive against the scene's true occupancy: IoU model "
                                   f"{ts['model']['overall']['iou']:.3f}, input {ts['input']['overall']['iou']:.3f}, "
                                   f"dilation {ts['dilation']['overall']['iou']:.3f}")
                print(*rows[-1], flush=True)
    print(f"\nthe node's output against +-{args.window}-sweep ground truth, known voxels only "
          "(IoU model / input / dilation; per band model / input)")
    print(table(["checkpoint", "drive", "IoU overall", "0-30 m", "30-50 m", "> 50 m", "> 50 m uncarved",
                 "published/true", "ECE", "threshold", "carved beyond", "beats both", "count 0.7-1.5", "ECE <= 0.05"],
                rows))
    print("\n".join(summary))


if __name__ == "__main__":
    main()
