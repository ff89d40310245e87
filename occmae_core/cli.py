"""``occmae``: the offline tool. Each subcommand parses its arguments and calls one module."""
from __future__ import annotations

import argparse
import json
import logging
import sys
from typing import Sequence

from occmae_core.checkpoint import CheckpointError
from occmae_core.pointcloud2 import PointCloudLayoutError
from occmae_core.sources import BagReadError, PointFileError, SourceError

#: Errors that mean "this input is bad", reported as one line without a traceback.
INPUT_ERRORS = (BagReadError, PointFileError, SourceError, PointCloudLayoutError, CheckpointError, FileExistsError,
                FileNotFoundError, ValueError)


def _info(args: argparse.Namespace) -> int:
    from occmae_core import info

    reports = info.info(args.paths, args.topic)
    print(json.dumps(info.to_json(reports), indent=2) if args.json else info.format_text(reports))
    return 0


def _simulate(args: argparse.Namespace) -> int:
    from occmae_core.simulate import write_simulated_bag

    path = write_simulated_bag(args.out, args.sensor, args.frames, args.seed, args.topic)
    print(f"wrote {args.frames} {args.sensor} frames to {path}")
    return 0


def _pretrain(args: argparse.Namespace) -> int:
    from pathlib import Path

    from occmae_core.config import preset
    from occmae_core.train.loop import PretrainOptions, pretrain

    config = preset(args.preset)
    if args.config:
        import yaml

        config = config.merged(yaml.safe_load(Path(args.config).read_text()) or {})
    opts = PretrainOptions(sources=args.sources, out_dir=Path(args.out), topic=args.topic, epochs=args.epochs,
                           batch_size=args.batch_size, accumulate=args.accumulate, workers=args.workers,
                           shuffle_buffer=args.shuffle_buffer, seed=args.seed, checkpoint_every=args.checkpoint_every,
                           resume=args.resume, device=args.device, augment=not args.no_augment)
    path = pretrain(config, opts)
    print(f"checkpoint: {path}")
    return 0


def _eval(args: argparse.Namespace) -> int:
    from occmae_core.evaluate import evaluate_checkpoint

    res = evaluate_checkpoint(args.checkpoint, args.sources, args.topic, args.seed, args.png, args.threshold)
    rows = []
    for name in ("model", "untrained", "dilation"):
        for band, m in [("overall", res[name]["overall"])] + list(res[name]["bands"].items()):
            rows.append(f"{name:10s} {band:8s} P {m['precision']:.3f}  R {m['recall']:.3f}  F1 {m['f1']:.3f}  "
                        f"AP {m['ap']:.3f}  ({m['positives']} masked voxels)")
    if "true_occupancy" in res:
        for name in ("model", "untrained", "dilation"):
            m = res["true_occupancy"][name]["overall"]
            rows.append(f"{name:10s} true occupancy (simulated scene): P {m['precision']:.3f}  R {m['recall']:.3f}  "
                        f"F1 {m['f1']:.3f}  AP {m['ap']:.3f}  ({m['positives']} unseen voxels)")
    print(f"{len(res['frames'])} frames, threshold {res['threshold']:.3f}")
    print("\n".join(rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({k: res[k] for k in ("model", "untrained", "dilation", "true_occupancy") if k in res}, f,
                      indent=2)
    return 0


def _export(args: argparse.Namespace) -> int:
    from occmae_core.export import export_openpcdet

    path, report = export_openpcdet(args.checkpoint, args.openpcdet, args.num_point_features, args.force)
    loaded = sum(1 for _, what in report if what.startswith("loaded"))
    for key, what in report:
        print(f"{key:48s} {what}")
    print(f"wrote {path}: a VoxelBackBone8x detector loads {loaded} of "
          f"{sum(1 for k, w in report if not w.startswith('NOT IN DETECTOR'))} backbone keys")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from occmae_core.simulate.lidar import SENSORS

    p = argparse.ArgumentParser(prog="occmae", description="Occupancy-MAE for LiDAR recordings.")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = p.add_subparsers(dest="command", required=True)

    q = sub.add_parser("info", help="topics, layouts and statistics of bags and point cloud files")
    q.add_argument("paths", nargs="+", help="bags (folders, .mcap, .db3, .bag), .bin/.pcd files, folders, globs")
    q.add_argument("--topic", help="only this PointCloud2 topic gets statistics")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(func=_info)

    q = sub.add_parser("simulate", help="write a simulated street drive as a rosbag2 MCAP")
    q.add_argument("--sensor", choices=sorted(SENSORS), default="vlp16")
    q.add_argument("--frames", type=int, default=10, help="sweeps at 10 Hz")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--topic", help="PointCloud2 topic (default: the sensor driver's)")
    q.add_argument("--out", required=True, help="bag folder to create")
    q.set_defaults(func=_simulate)

    from occmae_core.config import PRESETS

    q = sub.add_parser("pretrain", help="Occupancy-MAE pretraining on bags and point files")
    q.add_argument("sources", nargs="+")
    q.add_argument("--topic")
    q.add_argument("--preset", choices=sorted(PRESETS), default="realtime")
    q.add_argument("--config", help="YAML overrides on top of the preset")
    q.add_argument("--epochs", type=int)
    q.add_argument("--batch-size", type=int, help="frames per rank and micro-batch")
    q.add_argument("--accumulate", type=int, default=1, help="micro-batches per step")
    q.add_argument("--workers", type=int, default=0, help="data-loader worker processes")
    q.add_argument("--shuffle-buffer", type=int, default=16)
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--checkpoint-every", type=int, default=0, help="steps between checkpoints (0: per epoch)")
    q.add_argument("--device", default="auto")
    q.add_argument("--no-augment", action="store_true")
    q.add_argument("--out", required=True)
    q.add_argument("--resume", action="store_true")
    q.set_defaults(func=_pretrain)

    q = sub.add_parser("eval", help="masked occupancy completion against the untrained model and dilation")
    q.add_argument("checkpoint")
    q.add_argument("sources", nargs="+")
    q.add_argument("--topic")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--threshold", type=float)
    q.add_argument("--json")
    q.add_argument("--png", help="folder for bird's-eye pictures")
    q.set_defaults(func=_eval)

    q = sub.add_parser("export", help="the encoder as an OpenPCDet --pretrained_model file")
    q.add_argument("checkpoint")
    q.add_argument("--openpcdet", required=True, help="output .pth")
    q.add_argument("--num-point-features", type=int)
    q.add_argument("--force", action="store_true")
    q.set_defaults(func=_export)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except INPUT_ERRORS as exc:
        print(f"occmae {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
