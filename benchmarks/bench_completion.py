"""Completion quality of the issue's acceptance run, per decoder variant: what each departure from the paper buys.

    python benchmarks/bench_completion.py [--epochs 3] [--seeds 0 1] [--variants paper shortcut default]

Each variant pretrains the realtime preset for ``--epochs`` at batch 1 on 36 real KITTI scans (the 6 object scans
and KITTI odometry drives 00, 01, 03) and is scored by ``occmae eval``'s code on scans of two drives training
never saw (odometry 02 scan 0 and 04 scan 5):
masked-voxel F1 at the calibrated threshold and AP, overall and per band, next to the same model untrained and
the dilation baseline. About 80 s per variant and seed on 2 cores.
"""
from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REALDATA, table  # noqa: E402

from occmae_core.config import preset  # noqa: E402
from occmae_core.evaluation.masked import evaluate_checkpoint  # noqa: E402
from occmae_core.train.loop import PretrainOptions, pretrain  # noqa: E402

PAPER = {"decoder": {"shortcut": False, "zero_init": False}, "loss": {"supervise": "all"}}
VARIANTS = {
    "paper": PAPER,  # the reference decoder and loss (with the focal-loss prior bias)
    "shortcut": {"decoder": {"zero_init": False}, "loss": {"supervise": "all"}, "train": {"shortcut_lr_scale": 1.0}},
    "shortcut_lr": {"decoder": {"zero_init": False}, "loss": {"supervise": "all"}},
    "shortcut_lr_zero": {"loss": {"supervise": "all"}},
    "default": {},  # + the loss skips the visible voxels
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    train = sorted((REALDATA / "kitti_object").glob("*.bin")) + [REALDATA / "kitti_odometry" / "sequences" / s
                                                                  for s in ("00", "01", "03")]
    held = [str(REALDATA / f"kitti_odometry/sequences/{s}/velodyne/{i}.bin") for s, i in (("02", "000000"),
                                                                                          ("04", "000005"))]
    if len(train) != 9 or not all(f.exists() for f in train):
        sys.exit(f"the real KITTI scans are not under {REALDATA} (set OCCMAE_REALDATA)")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.variants:
            for seed in args.seeds:
                config = preset("realtime").merged(VARIANTS[name])
                out = Path(tmp) / f"{name}_{seed}"
                ckpt = pretrain(config, PretrainOptions([str(f) for f in train], out, epochs=args.epochs,
                                                        batch_size=1, seed=seed, progress=False))
                res = evaluate_checkpoint(str(ckpt), held)
                for method in ("model", "untrained", "dilation") if seed == args.seeds[0] else ("model",):
                    m = res[method]
                    cells = [m["overall"]] + [m["bands"][b] for b in ("0-30", "30-50", "50-inf")]
                    rows.append([name if method == "model" else f"  {method}", seed,
                                 *[f"{c['f1']:.3f} / {c['ap']:.3f}" for c in cells]])
                print(*rows[-1], flush=True)
    print(f"\nmasked F1 / AP on the held-out drives after {args.epochs} epochs (batch 1, 36 scans)")
    print(table(["variant", "seed", "overall", "0-30 m", "30-50 m", "> 50 m"], rows))


if __name__ == "__main__":
    main()
