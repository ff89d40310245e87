"""``occmae``: the offline tool. Each subcommand parses its arguments and calls one module."""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from typing import TYPE_CHECKING, Sequence

from occmae_core.errors import CheckpointError
from occmae_core.pointcloud2 import PointCloudLayoutError
from occmae_core.sources import BagReadError, PointFileError, SourceError

#: Errors that mean "this input (or the disk) is bad", reported as one line without a traceback.
INPUT_ERRORS = (BagReadError, PointFileError, SourceError, PointCloudLayoutError, CheckpointError, OSError,
                ValueError, FloatingPointError)

if TYPE_CHECKING:
    from occmae_core.sources.dedup import DedupParams


def _info(args: argparse.Namespace) -> int:
    from occmae_core import info

    reports = info.info(args.paths, args.topic)
    print(json.dumps(info.to_json(reports), indent=2) if args.json
          else info.format_text(reports, True if args.details else None))
    damaged = [r for r in reports if r.damaged]
    for r in damaged:  # one line per damaged file on stderr, for scripts; the report above has the details
        of = f" of {r.declared} declared" if r.declared is not None else ""
        print(f"occmae info: damaged: {r.path}: {'; '.join(r.problems)}; {r.readable}{of} PointCloud2 messages "
              "readable", file=sys.stderr)
    return 1 if damaged else 0


def _simulate(args: argparse.Namespace) -> int:
    from occmae_core.simulate import Drive, write_simulated_bag, write_simulated_fleet

    if args.frames < 1:
        raise ValueError(f"--frames {args.frames}: at least one sweep")
    if args.drives is not None:
        if args.drives < 1:
            raise ValueError(f"--drives {args.drives}: at least one drive")
        if args.workers is not None and args.workers < 1:
            raise ValueError(f"--workers {args.workers}: at least 1")
        paths = write_simulated_fleet(args.out, args.drives, args.frames, args.seed,
                                      workers=args.workers or os.cpu_count() or 1)
        print(f"{len(paths)} drives of {args.frames} frames in {args.out} (listed in {args.out}/fleet.json)")
        return 0
    if os.path.exists(args.out):
        raise ValueError(f"--out {args.out}: already exists (a simulated bag is written to a new folder)")
    drive = None
    if args.speed is not None or args.stop_at is not None:
        drive = Drive(args.speed, args.stop_at, args.stop_for)
    path = write_simulated_bag(args.out, args.sensor, args.frames, args.seed, args.topic, drive=drive)
    print(f"wrote {args.frames} {args.sensor} frames to {path}")
    return 0


def _pretrain(args: argparse.Namespace) -> int:
    from pathlib import Path

    import os

    from occmae_core.config import OccMAEConfig, preset
    from occmae_core.train.corpus import Sampling
    from occmae_core.train.loop import EXIT_INTERRUPTED, PretrainOptions, TrainingInterrupted, pretrain

    config = preset(args.preset)
    if args.decoder:
        config = config.with_decoder(args.decoder)
    if args.config:
        config = config.merged(OccMAEConfig.read_overrides(args.config))
    if args.on_nan:
        config = config.merged({"train": {"on_nan": args.on_nan}})
    opts = PretrainOptions(sources=args.sources, out_dir=Path(args.out), topic=args.topic, epochs=args.epochs,
                           batch_size=args.batch_size, accumulate=args.accumulate, workers=args.workers,
                           shuffle_buffer=args.shuffle_buffer, seed=args.seed, checkpoint_every=args.checkpoint_every,
                           resume=args.resume, device=args.device, augment=not args.no_augment,
                           skip_bad=args.skip_bad,
                           dedup=_dedup_params(args),
                           sampling=Sampling(args.every, args.keep_fraction, args.max_frames),
                           interleave=args.interleave, index_cache=Path(args.index_cache) if args.index_cache else None,
                           index_workers=args.index_workers)
    try:
        path = pretrain(config, opts)
    except TrainingInterrupted:
        return EXIT_INTERRUPTED  # every rank; rank 0 has said where the checkpoint is
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"checkpoint: {path}")
    return 0


def _eval_online(args: argparse.Namespace) -> int:
    from occmae_core.evaluation.online import METHODS, evaluate_online

    res = evaluate_online(args.checkpoint, args.sources, args.topic, args.window, args.min_sweeps, args.threshold,
                          args.png, args.poses, skip_bad=args.skip_bad, carve_beyond=args.carve_beyond,
                          max_range=args.max_range, model_range=args.model_range)
    carves = math.isfinite(res["carve_beyond"])
    carve = f"own free space carved beyond {res['carve_beyond']:g} m" if carves else "nothing carved"
    modelled = f", the model sees the voxels within {args.model_range:g} m" if math.isfinite(args.model_range) else ""
    print(f"{res['frames']} frames, threshold {res['threshold']:.3f}, {carve}{modelled}, ground truth from "
          f"+-{args.window} sweeps (other sweeps need {args.min_sweeps} to agree); known voxels only")
    for name in METHODS:
        for band, m in [("overall", res[name]["overall"])] + list(res[name]["bands"].items()):
            print(f"{name:9s} {band:8s} IoU {m['iou']:.3f}  P {m['precision']:.3f}  R {m['recall']:.3f}  "
                  f"F1 {m['f1']:.3f}  published/true {m['count_ratio']:.2f}  ({m['true_voxels']} true voxels)")
        print(f"{name:9s} ECE {res[name]['ece']:.3f}")
    for name in METHODS if "true_scene" in res else ():
        m = res["true_scene"][name]["overall"]
        print(f"{name:9s} against the simulated scene's true occupancy: IoU {m['iou']:.3f}  P {m['precision']:.3f}  "
              f"R {m['recall']:.3f}")
    if args.json:
        out = {m: {"overall": res[m]["overall"], "bands": res[m]["bands"], "ece": res[m]["ece"],
                   "reliability": res[m]["reliability"]} for m in METHODS}
        out["per_source"] = res["per_source"]
        if "true_scene" in res:
            out["true_scene"] = res["true_scene"]
        out.update(window=res["window"], min_sweeps=res["min_sweeps"], ece=res["ece"], damaged=res["damaged"],
                   carve_beyond=res["carve_beyond"] if carves else None,  # JSON has no infinity
                   max_range=res["max_range"],
                   model_range=res["model_range"] if math.isfinite(res["model_range"]) else None)
        write_json(args.json, out, run_metadata(args.checkpoint, args.sources, res["frames"], res["threshold"],
                                                res["preset"]))
    return 0


def _eval_map(args: argparse.Namespace) -> int:
    from occmae_core.evaluation.local_map import AFTER, METHODS, evaluate_map

    res = evaluate_map(args.checkpoint, args.sources, args.topic, args.min_sweeps, args.poses, skip_bad=args.skip_bad,
                       png_dir=args.png, octomap=not args.no_octomap)
    print(f"{res['frames']} clouds fused, {res['scored_frames']} scored against the truth of the next "
          f"{AFTER} sweeps (each scored frame with its own); known voxels only")
    for name in METHODS:
        if res[name] is None:
            continue
        drives = "  ".join(f"{d} {iou:.3f}" for d, iou in res[name]["per_drive"].items())
        print(f"{name:8s} IoU {res[name]['iou']:.3f}  P {res[name]['precision']:.3f}  R {res[name]['recall']:.3f}"
              f"   per drive: {drives}")
    cost = res["cost_ms"]
    octo = "" if cost["octomap_per_cloud"] is None else f", OctoMap's insertion {cost['octomap_per_cloud']:.1f} ms"
    print(f"per cloud: map fusion {cost['map_per_cloud']:.1f} ms{octo} (medians, this run)")
    if args.json:
        write_json(args.json, res, run_metadata(args.checkpoint, args.sources, res["frames"], res["threshold"],
                                                res["preset"]))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from occmae_core.evaluation.masked import evaluate_checkpoint

    if args.online and args.map:
        raise SystemExit("occmae eval: give --online or --map, not both")
    if args.online:
        return _eval_online(args)
    if args.map:
        return _eval_map(args)

    res = evaluate_checkpoint(args.checkpoint, args.sources, args.topic, args.seed, args.png, args.threshold,
                              args.skip_bad)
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
        out = {k: res[k] for k in ("model", "untrained", "dilation", "true_occupancy", "damaged") if k in res}
        write_json(args.json, out, run_metadata(args.checkpoint, args.sources, len(res["frames"]), res["threshold"],
                                                res["preset"]))
    return 0


def run_metadata(checkpoint: str, sources: list[str], frames: int, threshold: float, preset: str) -> dict:
    """What every JSON the tools write records beside its figures: enough to repeat the run."""
    from occmae_core import __version__

    return {"checkpoint": str(checkpoint), "sources": [str(s) for s in sources], "frames": int(frames),
            "threshold": float(threshold), "preset": preset, "occmae_version": __version__}


def write_json(path: str, results: dict, metadata: dict) -> None:
    with open(path, "w") as f:
        json.dump({**results, **metadata}, f, indent=2)


def _train_online(args: argparse.Namespace) -> int:
    from occmae_core.train.loop import EXIT_INTERRUPTED, TrainingInterrupted
    from occmae_core.train.online import train_online

    for name in ("workers", "calibration_frames"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} {getattr(args, name)}: at least 1")
    dedup = _dedup_params(args)
    try:
        path = train_online(args.checkpoint, args.sources, args.out, args.epochs, args.lr, args.window,
                            args.min_sweeps, args.dropout, args.seed, args.topic, args.poses, skip_bad=args.skip_bad,
                            target=args.target, carve_beyond=args.carve_beyond, dedup=dedup,
                            workers=args.workers or os.cpu_count() or 1,
                            calibration_frames=args.calibration_frames, checkpoint_every=args.checkpoint_every,
                            resume=args.resume)
    except TrainingInterrupted:
        return EXIT_INTERRUPTED
    print(f"checkpoint: {path}")
    return 0


def _segment_train(args: argparse.Namespace) -> int:
    from occmae_core.train.segment import train_segmentation

    path = train_segmentation(args.sources, args.out, args.init, args.preset, args.epochs, args.seed, args.frames,
                              args.freeze, args.steps, args.batch_size, args.lr, args.resume,
                              backbone_lr_scale=args.backbone_lr_scale, keep_bn_stats=args.keep_bn_stats,
                              probe_steps=args.probe_steps, recalibrate_passes=args.recalibrate_passes)
    print(f"checkpoint: {path}")
    return 0


def _segment_eval(args: argparse.Namespace) -> int:
    from occmae_core.evaluation.segment import evaluate_segmentation

    res = evaluate_segmentation(args.checkpoint, args.sources, args.png)
    print(f"{res['frames']} frames, {res['points_scored']} labelled points scored "
          f"({res['labelled_points_outside_grid']} outside the grid, left out)")
    print(f"mIoU {res['miou']:.3f}  accuracy {res['accuracy']:.3f}")
    for name, iou in res["per_class"].items():
        print(f"  {name:14s} IoU {iou:.3f}")
    if res["absent"]:
        print("absent from these frames (left out of the mean): " + ", ".join(res["absent"]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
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


class _HelpFormatter(argparse.HelpFormatter):
    """Adds "(default: X)" to an argument's help where X says something and the help does not state it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if ("default" in text or action.default is None or action.default is False
                or action.default == argparse.SUPPRESS or not action.option_strings):
            return text
        return f"{text} (default: {action.default})"


def _dedup_params(args: argparse.Namespace) -> DedupParams:
    """The :class:`DedupParams` of :func:`_add_dedup_arguments`'s options (the coarse-cell rule's defaults where
    the command has no such options)."""
    from occmae_core.sources.dedup import DedupParams

    d = DedupParams()
    return DedupParams(not args.no_dedup, args.dedup_distance, args.dedup_angle,
                       getattr(args, "dedup_overlap", d.overlap), getattr(args, "dedup_cell", d.cell_m))


def _add_dedup_arguments(q: argparse.ArgumentParser, without_poses: bool) -> None:
    """The near-duplicate options of ``pretrain`` and ``train-online`` (defaults: :class:`DedupParams`'s);
    ``without_poses``: also the coarse-cell rule for sources without poses (pretraining reads those)."""
    from occmae_core.sources.dedup import DedupParams

    d = DedupParams()
    rule = ("a frame is left out when the sensor moved less than --dedup-distance and turned less than "
            "--dedup-angle since the last kept one")
    rule += (", or, in a source without poses, when --dedup-overlap of its occupied coarse cells were occupied in "
             "the last kept one)" if without_poses else "; every frame still counts for the truth)")
    q.add_argument("--no-dedup", action="store_true", help=f"train on every frame, near-duplicates too (by default {rule}")
    q.add_argument("--dedup-distance", type=float, default=d.distance_m, help="metres the sensor must move for a "
                   "frame to count as new")
    q.add_argument("--dedup-angle", type=float, default=d.angle_deg, help="degrees the sensor must turn for a "
                   "frame to count as new")
    if without_poses:
        q.add_argument("--dedup-overlap", type=float, default=d.overlap, help="without poses: share (0..1) of a "
                       "frame's occupied coarse cells, occupied in the last kept frame too, from which it is a "
                       "duplicate")
        q.add_argument("--dedup-cell", type=float, default=d.cell_m, help="without poses: edge (m) of the coarse "
                       "cells")


def build_parser() -> argparse.ArgumentParser:
    from occmae_core.simulate.lidar import SENSORS

    fmt = _HelpFormatter
    p = argparse.ArgumentParser(prog="occmae", description="Occupancy-MAE for LiDAR recordings: inspect, simulate, "
                                "pretrain, evaluate and export. The node's default checkpoint is "
                                "occmae_ros/checkpoints/realtime_sim.pth.", formatter_class=fmt)
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    sources_help = ("bags (rosbag2 folders, .mcap, .db3, ROS 1 .bag), KITTI odometry sequence folders "
                    "(velodyne/, poses.txt, calib.txt), .bin/.pcd files, folders of these, glob patterns")
    topic_help = "PointCloud2 topic to read from bags (default: each bag's only PointCloud2 topic)"

    q = sub.add_parser("info", help="topics, layouts and statistics of bags and point cloud files",
                       description="Per topic: type and count; per PointCloud2 topic: fields, point_step, "
                       "organized or not, points per frame, rate, xyz and intensity ranges.", formatter_class=fmt)
    q.add_argument("paths", nargs="+", help=sources_help)
    q.add_argument("--topic", help="only this PointCloud2 topic gets statistics (default: every one)")
    q.add_argument("--json", action="store_true", help="print one JSON object instead of text, with the totals")
    q.add_argument("--details", action="store_true", help="every source's topics, layouts and ranges even beyond "
                   "20 sources (by default one line each there)")
    q.set_defaults(func=_info)

    q = sub.add_parser("simulate", help="write a simulated street drive as a rosbag2 MCAP",
                       description="A procedural street seen by a simulated LiDAR from a car at 10 Hz: PointCloud2 "
                       "in the sensor driver's layout plus a label field, /tf and /tf_static.", formatter_class=fmt)
    q.add_argument("--sensor", choices=sorted(SENSORS), default="vlp16", help="beam table and range of the sensor")
    q.add_argument("--frames", type=int, default=10, help="sweeps to write, at 10 Hz")
    q.add_argument("--seed", type=int, default=0, help="seed of the scene and the sensor noise")
    q.add_argument("--topic", help="PointCloud2 topic (default: the sensor driver's, e.g. /velodyne_points)")
    q.add_argument("--speed", type=float, help="cruise speed of the ego in m/s, 0 (parked) to 33 (motorway) "
                   "(default: the scene's own, 6-10 m/s)")
    q.add_argument("--stop-at", type=float, help="seconds into the drive at which the ego stands still (braking "
                   "at 2.5 m/s^2 before, pulling away at 2 m/s^2 after)")
    q.add_argument("--stop-for", type=float, default=2.0, help="seconds the ego stands at --stop-at")
    q.add_argument("--drives", type=int, help="write this many drives under --out instead, one bag each: a fleet's "
                   "spread from --seed (the four sensors in turn, a new street each, 12 %% parked, 13 %% crawling "
                   "at 0.5-3 m/s, 40 %% urban at 5-14 m/s, 35 %% motorway at 20-33 m/s, 30 %% of the moving ones "
                   "stopping once for 1-3 s); resumable: complete bags are kept; --sensor, --speed, --stop-* "
                   "and --topic do not apply")
    q.add_argument("--workers", type=int, help="with --drives: processes writing drives at once (default: the "
                   "cores)")
    q.add_argument("--out", required=True, help="bag folder to create (must not exist); with --drives, the folder "
                   "of the drives (created or continued)")
    q.set_defaults(func=_simulate)

    from occmae_core.config import PRESETS

    q = sub.add_parser("pretrain", help="Occupancy-MAE pretraining on bags and point files",
                       description="Range-aware masking, VoxelBackBone8x, occupancy decoder, focal loss; AdamW "
                       "one-cycle. Writes config.yaml, metrics.csv, last.pth, epoch_N.pth and final.pth under "
                       "--out, and data.json (frames read, kept, skipped as near-duplicates, per source) and "
                       "index.json (what the first look at each source learned; with the shared --index-cache a "
                       "second run, a resume and every rank but 0 read no bag before their first step). Every "
                       "epoch shuffles the whole corpus. Exit status: 0 finished, 2 bad input, 75 interrupted "
                       "by SIGINT or SIGTERM (on every rank; rank 0 wrote last.pth: continue with --resume). "
                       "Multi-process: torchrun --nproc-per-node N occmae pretrain ...", formatter_class=fmt)
    q.add_argument("sources", nargs="+", help=sources_help)
    q.add_argument("--topic", help=topic_help)
    q.add_argument("--preset", choices=sorted(PRESETS), default="realtime", help="configuration preset")
    q.add_argument("--decoder", choices=("dense", "sparse"), help="occupancy decoder: dense (the paper's) or sparse "
                   "(coarse to fine, cost with the occupied voxels: any grid, 10x+ faster); default the preset's, "
                   "dense")
    q.add_argument("--config", help="YAML file of overrides on top of the preset (nested keys, e.g. loss: "
                   "{target_frames: 3}); unknown keys are errors")
    q.add_argument("--epochs", type=int, help="passes over the sources (default: the preset's train.epochs)")
    q.add_argument("--batch-size", type=int, help="frames per rank and micro-batch (default: the preset's "
                   "train.batch_size)")
    q.add_argument("--accumulate", type=int, default=1, help="micro-batches per optimizer step")
    q.add_argument("--workers", type=int, default=0, help="data-loader worker processes (0: read in the main one)")
    q.add_argument("--shuffle-buffer", type=int, default=16, help="frames held for shuffling (memory: that many "
                   "clouds)")
    q.add_argument("--seed", type=int, default=0, help="seed of initialisation, shuffling, augmentation and masking")
    q.add_argument("--checkpoint-every", type=int, default=0, help="steps between checkpoints to last.pth (0: at "
                   "the end of each epoch only)")
    q.add_argument("--device", default="auto", help="auto (cuda when available), cpu, cuda or cuda:N")
    q.add_argument("--no-augment", action="store_true", help="no flip, rotation or scaling of the frames")
    q.add_argument("--on-nan", choices=("stop", "skip"), help="on a non-finite loss: stop (naming the step and "
                   "frames, the last good weights saved) or skip that step (default: the config's train.on_nan, stop)")
    q.add_argument("--out", required=True, help="run folder (created; --resume continues the run in it)")
    q.add_argument("--resume", action="store_true", help="continue from --out/last.pth with the same settings")
    q.add_argument("--skip-bad", action="store_true", help="damaged bags (cut short, failing CRCs, wrong "
                   "metadata): use the frames still readable and skip bags with none, reporting each (without it a "
                   "damaged bag stops the command before any work, naming the file and what is readable)")
    _add_dedup_arguments(q, without_poses=True)
    q.add_argument("--every", type=int, default=1, help="keep every N-th frame of each source (after duplicates "
                   "are skipped)")
    q.add_argument("--keep-fraction", type=float, default=1.0, help="keep each frame with this probability "
                   "(seeded by --seed)")
    q.add_argument("--max-frames", type=int, help="at most this many frames, drawn uniformly from the corpus "
                   "(seeded by --seed)")
    q.add_argument("--interleave", type=int, default=8, help="sources each data-loader worker reads at once, "
                   "drawing every next frame from a random one of them")
    q.add_argument("--index-cache", help="the shared source index (JSON; default $OCCMAE_CACHE/sources.json, "
                   "~/.cache/occmae/sources.json): what the first look at each bag learned, reused while its "
                   "files are unchanged")
    q.add_argument("--index-workers", type=int, help="processes for the first look at the sources (default: the "
                   "cores)")
    q.set_defaults(func=_pretrain)

    q = sub.add_parser("train-online", help="train a pretrained checkpoint's decoder for what the node publishes",
                       description="Second stage after pretrain: the encoder stays frozen; the decoder learns the "
                       "whole sweep -> multi-sweep occupancy of drives with poses, cross-entropy "
                       "over known voxels; the node's threshold is then set IoU-optimal on these drives. Writes "
                       "--out/online.pth, and on the way --out/samples/ (each kept frame's points and truth, built "
                       "once) and --out/last_online.pth (the run's state). Exit status: 0 finished, 2 bad input, 75 "
                       "interrupted by SIGINT or SIGTERM (the state saved: continue with --resume).",
                       formatter_class=fmt)
    q.add_argument("checkpoint", help="a pretrained occmae checkpoint (.pth)")
    q.add_argument("sources", nargs="+", help="drives with poses: " + sources_help)
    q.add_argument("--topic", help=topic_help)
    q.add_argument("--out", required=True, help="folder for online.pth and config.yaml")
    q.add_argument("--epochs", type=int, default=4, help="passes over the frames")
    q.add_argument("--lr", type=float, default=1e-3, help="starting learning rate (cosine decay to 0)")
    q.add_argument("--window", type=int, default=5, help="ground truth of frame t from sweeps t - window .. t + window")
    q.add_argument("--min-sweeps", type=int, default=2, help="other sweeps that must agree on an occupied voxel")
    q.add_argument("--dropout", type=float, default=0.0, help="largest share of input points dropped per step (0: "
                   "none; dropout teaches that the neighbours of returns are occupied, which unmasked input never "
                   "shows)")
    q.add_argument("--seed", type=int, default=0, help="seed of order and dropout")
    q.add_argument("--carve-beyond", type=float, help="the node's default range (m) beyond which the voxels a "
                   "cloud's own rays crossed are not published; inf: never (default: chosen per range band on "
                   "these drives, stored as train.online_carve_beyond)")
    q.add_argument("--poses", choices=("given", "estimate"), default="given", help="the drives' own poses, or "
                   "KISS-ICP estimates")
    q.add_argument("--target", choices=("sweeps", "scene"), default="sweeps", help="sweeps: the multi-sweep "
                   "occupancy; scene: simulated drives only, the scene's exact occupancy over the voxels the sweeps "
                   "made known")
    q.add_argument("--skip-bad", action="store_true", help="damaged bags (cut short, failing CRCs, wrong "
                   "metadata): use the frames still readable and skip bags with none, reporting each (without it a "
                   "damaged bag stops the command before any work, naming the file and what is readable)")
    _add_dedup_arguments(q, without_poses=False)
    q.add_argument("--workers", type=int, help="processes building the ground truth, one drive each (default: "
                   "the cores)")
    q.add_argument("--calibration-frames", type=int, default=400, help="frames (drawn with --seed) on which the "
                   "threshold and the carving range are chosen; all of them when there are fewer")
    q.add_argument("--checkpoint-every", type=int, default=500, help="steps between saves of the run's state to "
                   "--out/last_online.pth (0: only when stopped and at the end)")
    q.add_argument("--resume", action="store_true", help="continue from --out/last_online.pth with the same "
                   "arguments (the finished drives' samples are kept): the same weights as an unbroken run")
    q.set_defaults(func=_train_online)

    q = sub.add_parser("eval", help="masked occupancy completion against the untrained model and dilation",
                       description="Masks each frame as pretraining does (seeded) and scores the occupancy of the "
                       "voxels the encoder did not see: precision, recall, F1 at the threshold and average "
                       "precision, overall and per range band (0-30, 30-50, 50+ m), for the checkpoint, the same "
                       "model untrained, and dilation of the visible voxels; --online scores the node's output "
                       "instead. Example with the bundled checkpoint: "
                       "occmae eval occmae_ros/checkpoints/realtime_sim.pth bags/sample_vlp16", formatter_class=fmt)
    q.add_argument("checkpoint", help="occmae checkpoint (.pth), e.g. occmae_ros/checkpoints/realtime_sim.pth "
                   "or RUN/final.pth")
    q.add_argument("sources", nargs="+", help=sources_help)
    q.add_argument("--topic", help=topic_help)
    q.add_argument("--seed", type=int, default=0, help="seed of the masking draws (frame i uses seed + i)")
    q.add_argument("--threshold", type=float, help="occupancy probability counted as occupied, 0..1 (default: the "
                   "checkpoint's calibrated train.threshold)")
    q.add_argument("--json", help="write the metrics, with the checkpoint, sources, frames, threshold, preset and "
                   "occmae version, to this JSON file")
    q.add_argument("--png", help="folder for one bird's-eye picture per frame (and, with --online, the "
                   "reliability diagram)")
    q.add_argument("--online", action="store_true", help="score what the node publishes (its inference path: "
                   "unmasked input, the input's voxels kept, the node's threshold) against multi-sweep ground truth "
                   "of drives with poses, beside the input voxels and their dilation: precision, recall, F1, IoU, "
                   "published/true count and calibration (ECE) over known voxels")
    q.add_argument("--map", action="store_true", help="score the rolling local map causally: at each frame t the "
                   "map fused from the node's output of frames 0..t (the node's fusion code and defaults), beside "
                   "OctoMap fusing the raw clouds, the node's single-cloud output and the input, against the truth "
                   "of frames t..t+5 over known voxels; JSON: frames, checkpoint, sources, voxel_size, map, octomap, "
                   "single, input ({iou, precision, recall, per_drive}) and cost_ms {map_per_cloud, "
                   "octomap_per_cloud}")
    q.add_argument("--no-octomap", action="store_true", help="with --map: leave OctoMap out (it costs most of the "
                   "run's time)")
    q.add_argument("--carve-beyond", type=float, help="with --online: horizontal range (m) beyond which the voxels "
                   "the sweep's own rays crossed are not published, as the node's carve_beyond; inf: none (default: "
                   "the checkpoint's train.online_carve_beyond)")
    q.add_argument("--max-range", type=float, default=200.0, help="with --online: points farther than this "
                   "(horizontal, m) are left out of the input, as the node's max_range (default 200, the node's)")
    q.add_argument("--model-range", type=float, default=math.inf, help="with --online: only the voxels whose "
                   "centre lies within this (horizontal, m) go through the model, farther ones are scored as observed "
                   "voxels, as the node's model_range (default inf: every voxel, the node's)")
    q.add_argument("--window", type=int, default=5, help="with --online: the ground truth of frame t fuses sweeps "
                   "t - window .. t + window")
    q.add_argument("--min-sweeps", type=int, default=2, help="with --online or --map: sweeps other than frame t that must "
                   "hit a voxel for it to count as occupied (moving objects smear)")
    q.add_argument("--poses", choices=("given", "estimate"), default="given", help="with --online or --map: the drive's "
                   "own poses (/tf, Odometry, KITTI poses.txt), or estimate them with KISS-ICP")
    q.add_argument("--skip-bad", action="store_true", help="damaged bags (cut short, failing CRCs, wrong "
                   "metadata): use the frames still readable and skip bags with none, reporting each (without it a "
                   "damaged bag stops the command before any work, naming the file and what is readable)")
    q.set_defaults(func=_eval)

    seg = sub.add_parser("segment", help="3D semantic segmentation on labelled scans: what the backbone is worth "
                         "downstream", description="Fine-tune the VoxelBackBone8x encoder (pretrained or random) "
                         "with a light sparse U-Net decoder and a per-voxel classifier on SemanticKITTI labels, "
                         "and score per-point predictions.", formatter_class=fmt)
    segsub = seg.add_subparsers(dest="segment_command", required=True, metavar="SUBCOMMAND",
                                help="train (fine-tune) or eval (score a segmentation checkpoint)")
    labelled_help = ("KITTI odometry / SemanticKITTI sequence folders with labels/ (uint32 per point; SemanticKITTI's "
                     "learning map gives 19 classes plus ignore), or folders of them")
    q = segsub.add_parser("train", help="fine-tune for segmentation; writes --out/last.pth and final.pth",
                          description="Voxel labels by majority vote of their points, class-weighted "
                          "cross-entropy, the label-free augmentation of pretraining, AdamW one-cycle. Checkpoints "
                          "are atomic, weights-only and hold the configuration.", formatter_class=fmt)
    q.add_argument("sources", nargs="+", help=labelled_help)
    q.add_argument("--init", required=True, help="an occmae checkpoint whose encoder starts the network, or "
                   "'scratch' for a random one")
    q.add_argument("--preset", choices=sorted(PRESETS), help="configuration for --init scratch (default realtime); "
                   "with a checkpoint, its own preset")
    q.add_argument("--epochs", type=int, default=10, help="passes over the labelled frames (unless --steps)")
    q.add_argument("--steps", type=int, help="optimizer steps, whatever the number of frames (a fixed budget)")
    q.add_argument("--frames", type=int, help="use only the first N labelled frames")
    q.add_argument("--freeze", action="store_true", help="train only the decoder and classifier on a frozen backbone")
    q.add_argument("--batch-size", type=int, default=1, help="frames per step")
    q.add_argument("--lr", type=float, default=3e-3, help="peak learning rate")
    q.add_argument("--backbone-lr-scale", type=float, default=1.0, help="the encoder's learning rate as a multiple "
                   "of --lr (below 1 fine-tunes a pretrained backbone gently)")
    q.add_argument("--keep-bn-stats", action="store_true", help="fine-tune the encoder's weights but keep its "
                   "BatchNorm statistics (at batch 1 they otherwise drift to single-scan estimates)")
    q.add_argument("--probe-steps", type=int, default=0, help="train only the decoder and classifier for the first N "
                   "steps, then the whole network (probe, then fine-tune)")
    q.add_argument("--recalibrate-passes", type=int, default=0, help="first re-estimate the encoder's BatchNorm "
                   "statistics on N augmented passes over the labelled frames (a pretraining checkpoint's describe "
                   "masked input)")
    q.add_argument("--seed", type=int, default=0, help="seed of initialisation, order and augmentation")
    q.add_argument("--out", required=True, help="run folder (created): config.yaml, metrics.csv, last.pth, final.pth")
    q.add_argument("--resume", action="store_true", help="continue from --out/last.pth with the same settings")
    q.set_defaults(func=_segment_train)
    q = segsub.add_parser("eval", help="per-point mIoU, per-class IoU and accuracy against the labels",
                          description="Each point takes its voxel's class; points outside the grid are left out and "
                          "counted; classes absent from the frames are left out of the mean and listed.",
                          formatter_class=fmt)
    q.add_argument("checkpoint", help="a segmentation checkpoint (occmae segment train)")
    q.add_argument("sources", nargs="+", help=labelled_help)
    q.add_argument("--json", help="write the scores to this JSON file")
    q.add_argument("--png", help="folder for one bird's-eye picture per frame: labels beside predictions")
    q.set_defaults(func=_segment_eval)

    q = sub.add_parser("export", help="the encoder as an OpenPCDet --pretrained_model file",
                       description="Writes {'model_state': {'backbone_3d.<key>': ...}} and prints, key by key, what "
                       "a VoxelBackBone8x detector would load.", formatter_class=fmt)
    q.add_argument("checkpoint", help="occmae checkpoint (.pth)")
    q.add_argument("--openpcdet", required=True, help="output .pth for OpenPCDet's --pretrained_model")
    q.add_argument("--num-point-features", type=int, help="point features of the detector (default: the "
                   "checkpoint's); a mismatch is refused unless --force")
    q.add_argument("--force", action="store_true", help="write even when the detector's input channels differ")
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
