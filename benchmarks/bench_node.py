"""End-to-end latency of occupancy_node at 10 Hz on real 64-beam KITTI scans, per preset (separate processes).

    python benchmarks/bench_node.py [--presets realtime kitti ...] [--frames 60] [--layout velodyne|ouster]
        [--checkpoint CKPT ...] [--with-map] [--row model_range:=30 ...] [--repeat N]

A temporary bag holds the 6 real KITTI sequence scans repeated to ``--frames`` clouds at 10 Hz (Velodyne layout,
plus zero ``elongation`` / ``time_lag`` fields for the waymo / nuscenes presets; or ``--layout ouster``: 48-byte
points with 10 % NaN rows, 6.6 MB clouds). It never leaves the temporary
folder (KITTI licence). The realtime preset runs the bundled checkpoint; other presets run untrained weights. The
model stage's time does not depend on the weights, but building and publishing ``~/occupancy`` does: its size is
the number of voxels the weights put above the threshold, so rows with other weights are not comparable there.
Goal for the realtime preset on 2 CPU cores: p50 <= 100 ms, p99 <= 150 ms, no growing backlog.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REALDATA, ouster_like, processor, table  # noqa: E402

from occmae_core.checkpoint import model_checkpoint, save_atomic  # noqa: E402
from occmae_core.config import preset  # noqa: E402
from occmae_core.model.occmae import OccupancyMAE  # noqa: E402
from occmae_core.online import OnlinePredictor  # noqa: E402
from occmae_core.pointcloud2 import encode  # noqa: E402
from occmae_core.sources.writer import BagWriter  # noqa: E402
from occmae_ros.live_run import run  # noqa: E402
from occmae_ros.occupancy_node import default_checkpoint  # noqa: E402

DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time", "elongation", "time_lag"],
                  "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4", "<f4", "<f4"],
                  "offsets": [0, 4, 8, 12, 16, 18, 22, 26], "itemsize": 30})


def write_bag(path: Path, frames: int, layout: str = "velodyne") -> list[np.ndarray]:
    """The bag, with the sensor's pose on /tf (odom -> velodyne, standing still) for the local map."""
    scans = [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for f in sorted((REALDATA / "kitti_sequence").glob("*.bin"))]
    with BagWriter(path) as w:
        for i in range(frames):
            w.write_transforms("/tf", 1_700_000_000_000_000_000 + i * 100_000_000,
                               [("odom", "velodyne", np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))])
            s = scans[i % len(scans)]
            if layout == "ouster":
                arr = ouster_like(s)
            else:
                arr = np.zeros(len(s), DTYPE)
                for k, name in enumerate(("x", "y", "z", "intensity")):
                    arr[name] = s[:, k]
            w.write_cloud("/velodyne_points", encode(arr), 1_700_000_000_000_000_000 + i * 100_000_000, "velodyne")
    return scans


def stage_times(name: str, ckpt: str, scans: list[np.ndarray], params: dict[str, str]
                ) -> tuple[dict[str, float], str]:
    """The predictor's stages (ms, median over repeated scans) in this process, with the node's defaults and
    ``params`` (encoder, max_range, model_range, carve_beyond, threshold), and the path it ran (precision, backend,
    instruction set): the node runs the same one, which its diagnostics report."""
    from occmae_core.checkpoint import load_model

    model, _ = load_model(ckpt)
    train = model.config.train
    pred = OnlinePredictor(model, threshold=float(params.get("threshold", train.node_threshold)),
                           max_range=float(params.get("max_range", 200.0)), encoder=params.get("encoder", "auto"),
                           carve_beyond=float(params.get("carve_beyond", train.node_carve_beyond)),
                           model_range=float(params.get("model_range", "inf")))
    rows = []
    for s in scans[:3] * 2:
        pts = np.concatenate([s, np.zeros((len(s), model.config.features.num_features - 4), np.float32)], axis=1)
        rows.append(pred.process(np.ascontiguousarray(pts)).timings_ms)
    path = pred.compute_path()
    return ({k: float(np.median([r[k] for r in rows[1:]])) for k in rows[0]},
            f"{path['precision']}, {path['backend']}, {path['instruction_set']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["realtime", "nuscenes", "kitti"])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--layout", choices=("velodyne", "ouster"), default="velodyne")
    ap.add_argument("--checkpoint", nargs="*", default=[], help="checkpoints to run as well (each in its own row, "
                    "on its own preset)")
    ap.add_argument("--node-param", action="append", default=[], metavar="NAME:=VALUE", help="a parameter of the "
                    "node for the default row (again for more), e.g. model_range:=30; the stage times use them too")
    ap.add_argument("--with-map", action="store_true", help="also the default realtime row with local_map_node "
                    "fusing the node's output beside it (its own process)")
    ap.add_argument("--dds-defaults", action="store_true", help="Fast DDS's default transports in the node and the "
                    "bag player (default: occmae's large-data profile, occmae_ros.dds_profile)")
    ap.add_argument("--row", action="append", default=[], metavar="NAME:=VALUE[,NAME:=VALUE]", help="one more "
                    "realtime row in the same run with these node parameters (again for more), e.g. "
                    "--row model_range:=30")
    ap.add_argument("--repeat", type=int, default=1, help="run the realtime rows (the default, each --row and the "
                    "map's) this many times, taking turns, so that a machine whose speed drifts shows in every row")
    args = ap.parse_args()
    if args.dds_defaults:
        os.environ["OCCMAE_DDS_PROFILE"] = "default"  # inherited by the node and the player
    if not (REALDATA / "kitti_sequence").exists():
        sys.exit(f"real KITTI scans not found under {REALDATA} (set OCCMAE_REALDATA)")
    torch.set_num_threads(2)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "kitti_10hz"
        scans = write_bag(bag, args.frames, args.layout)
        runs = []
        for name in args.presets:
            if name == "realtime":
                # the reference first: the same node with spconv's encoder, then the default (fast encoder)
                runs.append((f"{name} (encoder spconv)", default_checkpoint(), ["encoder:=spconv"]))
                for i in range(args.repeat):
                    run_no = f" [run {i + 1}]" if args.repeat > 1 else ""
                    runs.append((name + "".join(f", {p}" for p in args.node_param) + run_no, default_checkpoint(),
                                 args.node_param))
                    for row in args.row:
                        params = [q for q in row.split(",") if q]
                        runs.append((name + "".join(f", {q}" for q in params) + run_no, default_checkpoint(), params))
                    if args.with_map:
                        runs.append((name + " + local_map_node" + run_no, default_checkpoint(),
                                     args.node_param + ["local_map"]))
            else:
                torch.manual_seed(0)
                runs.append((name, str(save_atomic(model_checkpoint(OccupancyMAE(preset(name))),
                                                   Path(tmp) / f"{name}.pth")), []))
        from occmae_core.checkpoint import load_checkpoint

        for c in args.checkpoint:
            cfg = load_checkpoint(c)["config"]
            runs.append((f"{cfg['name']} ({cfg['decoder']['kind']}, {Path(c).name})", c, []))
        for name, ckpt, extra in runs:
            with_map = "local_map" in extra
            extra = [e for e in extra if e != "local_map"]
            params = dict(p.split(":=", 1) for p in extra)
            st, path = stage_times(name, ckpt, scans, params)
            s = run(str(bag), ckpt, rate=1.0, png=None, node_params=["publish_features:=true", *extra],
                    local_map=with_map)
            if with_map:
                m = s.get("local_map", {})
                name += f" (fused {m.get('fused', '?')}, fusion p50 {m.get('fuse_time_ms_p50', '?')} ms)"
            if "keep_pace:=true" in extra:
                name += f" (at {s['node'].get('model_range_m', '?')} m in the end)"
            goal = name.startswith("realtime")
            met = "yes" if (s["latency_ms_p50"] <= 100 and s["latency_ms_p99"] <= 150
                            and s["frames_answered"] >= 0.95 * s["frames_in"]) else "NO"
            rows.append([name, path, s["frames_in"], s["frames_answered"], s["frames_dropped"], f"{s['latency_ms_p50']:.0f}",
                         f"{s['latency_ms_p90']:.0f}", f"{s['latency_ms_p99']:.0f}",
                         f"{s['processing_ms_p50']:.0f} / {s['processing_ms_p99']:.0f}",
                         " / ".join(f"{st[k]:.0f}" for k in ("filter", "model", "occupancy", "features")),
                         met if goal else "-"])
    print(processor())
    transport = "Fast DDS's defaults" if args.dds_defaults else "occmae's large-data profile"
    print(f"10 Hz, {args.frames} real HDL-64E clouds per preset ({args.layout} layout), 2 CPU threads in the node, "
          f"node and player on {transport}; times in ms; goal (realtime): p50 <= 100, p99 <= 150, >= 95 % answered")
    print(table(["preset", "encoder path", "in", "answered", "dropped", "e2e p50", "e2e p90", "e2e p99", "node p50 / p99",
                 "stages: filter / model / occupancy / features", "goal met"], rows))


if __name__ == "__main__":
    main()
