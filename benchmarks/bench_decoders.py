"""Sparse against dense decoder, trained the same way, judged on held-out real drives in one run.

    python benchmarks/bench_decoders.py [--epochs 3] [--online-epochs 3] [--out DIR]

For each decoder (``dense``, the paper's, and ``sparse``, coarse to fine), with the same data, masking, loss,
seed and budget: ``occmae pretrain`` (realtime preset, batch 1) on the 6 KITTI object scans and KITTI odometry
drives 00, 01, 03, then ``occmae train-online`` on drives 00, 01, 03. Both are scored on drives 02 and 04, which no
step saw:

- the masked metrics of ``occmae eval`` (AP, F1 at the checkpoint's threshold, per range band);
- the online metrics of ``occmae eval --online`` (IoU of what the node publishes against the +-5-sweep truth,
  published / true voxels, ECE, per band).

Checkpoints stay in a temporary folder (KITTI licence) unless ``--out``. About 25 minutes on 2 cores.
"""
from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REALDATA, odometry_sequences, table  # noqa: E402

from occmae_core.config import preset  # noqa: E402
from occmae_core.evaluation.masked import evaluate_checkpoint  # noqa: E402
from occmae_core.evaluation.online import evaluate_online  # noqa: E402
from occmae_core.train.loop import PretrainOptions, pretrain  # noqa: E402
from occmae_core.train.online import train_online  # noqa: E402

TRAIN_DRIVES = ("00", "01", "03")
HELD_OUT = ("02", "04")
BANDS = ("0-30", "30-50", "50-inf")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=3, help="pretraining epochs")
    ap.add_argument("--online-epochs", type=int, default=3, help="online-stage epochs")
    ap.add_argument("--out", help="keep the checkpoints here (default: a temporary folder, deleted)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    seqs = odometry_sequences()
    train = [str(p) for p in sorted((REALDATA / "kitti_object").glob("*.bin"))] + [str(seqs / s) for s in TRAIN_DRIVES]
    held = [str(seqs / s) for s in HELD_OUT]
    masked_rows, online_rows, cost_rows = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out or tmp)
        for kind in ("dense", "sparse"):
            t0 = time.perf_counter()
            ckpt = pretrain(preset("realtime").with_decoder(kind),
                            PretrainOptions(train, out / kind / "masked", epochs=args.epochs, batch_size=1,
                                            progress=False))
            t1 = time.perf_counter()
            online = train_online(str(ckpt), [str(seqs / s) for s in TRAIN_DRIVES], out / kind / "online",
                                  epochs=args.online_epochs, progress=False)
            t2 = time.perf_counter()
            cost_rows.append([kind, f"{t1 - t0:.0f}", f"{t2 - t1:.0f}"])
            for drive, source in zip(HELD_OUT, held):
                m = evaluate_checkpoint(str(ckpt), [source])["model"]
                masked_rows.append([kind, drive, f"{m['overall']['ap']:.3f}", f"{m['overall']['f1']:.3f}",
                                    *[f"{m['bands'][b]['ap']:.3f} / {m['bands'][b]['f1']:.3f}" for b in BANDS]])
                r = evaluate_online(str(online), [source], progress=False)
                mo = r["model"]
                online_rows.append([kind, drive, f"{mo['overall']['iou']:.3f}", f"{r['input']['overall']['iou']:.3f}",
                                    *[f"{mo['bands'][b]['iou']:.3f}" for b in BANDS],
                                    f"{mo['overall']['count_ratio']:.2f}", f"{r['ece']:.3f}", f"{r['threshold']:.3f}"])
                print(*masked_rows[-1], "|", *online_rows[-1], flush=True)
    print(f"\nmasked metrics (occmae eval) of the pretrained checkpoints on held-out drives {', '.join(HELD_OUT)}")
    print(table(["decoder", "drive", "AP", "F1", *[f"{b} m AP / F1" for b in BANDS]], masked_rows))
    print("\nonline metrics (occmae eval --online) after the online stage: IoU of the published occupancy against "
          "the +-5-sweep truth, known voxels")
    print(table(["decoder", "drive", "IoU", "input IoU", *[f"{b} m IoU" for b in BANDS], "published/true", "ECE",
                 "threshold"], online_rows))
    print("\ntraining time, s (2 threads)")
    print(table(["decoder", "pretrain", "online stage"], cost_rows))


if __name__ == "__main__":
    main()
