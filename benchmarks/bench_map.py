"""The rolling local map against OctoMap, in one run: quality, cost per cloud, moving objects, memory.

    python benchmarks/bench_map.py [--sim-frames 60] [--memory-clouds 2000] [--out DIR]
                                   [--parts quality,stages,moving,memory,values]

1. Quality and cost (``occmae eval --map``'s code, bundled checkpoint: simulator drives only, so every real drive
   is unseen by it): on each KITTI odometry drive (02 and 04 held out of the map's tuning; 00, 01, 03 tuned on)
   and a simulated drive (hdl64, seed 77). At each frame t the map fused from the returns of frames 0..t and the
   node's completions of them, OctoMap fusing the raw clouds 0..t, the single-cloud output and the input, against
   the truth of frames t..t+5, each on its own lattice (the map and OctoMap the fixed frame's, the others the
   sensor's); IoU over known voxels; the map with ``decay`` 1.0 beside (a map that keeps every return until a ray
   crosses it). Fusion cost and OctoMap's insertion of the same cloud, medians of this run. One PNG per drive in
   --out.
2. Stages: the fusion on one thread, as in ``local_map_node``, on held-out drive 04 (its returns as 16-byte
   rows and as the Ouster layout's 48-byte rows): the window and the grouping of returns, the rays, the update.
3. Moving objects (the simulated drive, whose scene gives the exact occupancy at every sweep): every cell that a
   moving object occupied at sweep t - 1 and left at t (the scene at both sweeps sampled in the same box around
   the sensor at t, so that static surfaces cancel; a cell with a return of sweep t is occupied at t), that the
   method held occupied at t: how many clouds until it reads free (p50, p95, max), the share within 5 clouds,
   those held longer (and how many of them the cloud of that moment itself fills: its returns and the node's
   completions for the map, its returns for OctoMap), and those still occupied when the drive ended or the
   object came back; the same for OctoMap in its own 0.4 m cubes.
4. Memory: a 2,000-cloud simulated drive (vlp16, a 3 km street) through the node's inference and the map: the
   process's resident memory and the fusion time at clouds 100, 500, 1000, 2000.
5. Values (``--parts values``, not by default): the map's IoU on the tuning drives with one of its values
   changed at a time (``VALUES``).

About 15 minutes on 2 cores (the values 10 more).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, odometry_sequences, ouster_like, processor, table  # noqa: E402

from occmae_core.checkpoint import load_model  # noqa: E402
from occmae_core.evaluation.local_map import OctoMapBaseline, evaluate_map  # noqa: E402
from occmae_core.features import point_features  # noqa: E402
from occmae_core.local_map import LocalMap  # noqa: E402
from occmae_core.online import OnlinePredictor  # noqa: E402
from occmae_core.simulate import Simulation, simulation_of, write_simulated_bag  # noqa: E402
from occmae_core.sources import frames_by_drive  # noqa: E402

CHECKPOINT = ROOT / "occmae_ros" / "checkpoints" / "realtime_sim.pth"
HELD_OUT = ("02", "04")
CLEARED_WITHIN = 5


def quality(drives: dict[str, Path], out: Path) -> None:
    rows = []
    for name, path in drives.items():
        res = evaluate_map(str(CHECKPOINT), [str(path)], progress=False, png_dir=str(out))
        keep = evaluate_map(str(CHECKPOINT), [str(path)], progress=False, octomap=False,
                            map_overrides={"decay": 1.0})
        iou = {m: res[m]["iou"] for m in ("map", "octomap", "single", "input")}
        cost = res["cost_ms"]
        rows.append([name, f"{iou['map']:.3f}", f"{iou['octomap']:.3f}", f"{iou['map'] - iou['octomap']:+.3f}",
                     f"{iou['single']:.3f}", f"{iou['input']:.3f}",
                     f"{res['map']['precision']:.3f} / {res['single']['precision']:.3f}", f"{keep['map']['iou']:.3f}",
                     f"{cost['map_per_cloud']:.1f}", f"{cost['octomap_per_cloud']:.1f}",
                     f"{cost['map_per_cloud'] / cost['octomap_per_cloud']:.2f}", res["scored_frames"],
                     "yes" if iou["map"] >= iou["octomap"] + 0.05 and iou["map"] > iou["single"] else "no"])
    print(table(["drive", "map IoU", "OctoMap", "map - OctoMap", "single cloud", "input",
                 "precision: map / single", "map, decay 1.0",
                 "fusion ms", "OctoMap ms", "cost ratio", "scored frames", ">= OctoMap + 0.05 and > single"], rows))


#: the map's values changed one at a time (``values``): what the defaults were chosen against
VALUES = {
    "the defaults": {},
    "crossed_completion 0.2 (the completion's own)": {"crossed_completion": 0.2},
    "crossed_completion -0.5": {"crossed_completion": -0.5},
    "crossed_completion -2.0 (the miss)": {"crossed_completion": -2.0},
    "OctoMap's values, no decay": {"hit": 0.85, "miss": -0.41, "crossed_completion": -0.41, "clamp_min": -2.0,
                                   "clamp_max": 3.5, "decay": 1.0, "threshold": 0.5},
    "completion as strong as a hit (0.85)": {"completion": 0.85},
    "threshold 0.5": {"threshold": 0.5},
}


def values(drives: dict[str, Path]) -> None:
    tuning = {name: path for name, path in drives.items() if "tuned on" in name}
    rows = []
    for label, change in VALUES.items():
        ious = [evaluate_map(str(CHECKPOINT), [str(path)], progress=False, octomap=False,
                             map_overrides=change or None)["map"]["iou"] for path in tuning.values()]
        rows.append([label, *(f"{v:.3f}" for v in ious), f"{np.mean(ious):.3f}"])
    print(table(["map values", *(n.split()[0] for n in tuning), "mean"], rows))


class Vacated:
    """Cells a moving object left, followed until the method reads them free."""

    def __init__(self):
        self.active: dict[int, int] = {}  # key -> sweep it was left at
        self.latency: list[int] = []
        self.unresolved = 0
        self.late = 0  # held past CLEARED_WITHIN clouds
        self.late_but_in_this_cloud = 0  # ... while the cloud of that moment itself puts something there

    def step(self, t: int, left: np.ndarray, occupied_now: np.ndarray, still_true: set, held,
             this_cloud: set) -> None:
        """``left``: keys vacated at t; ``occupied_now``: which of them the method holds occupied at t;
        ``still_true``: keys truly occupied at t; ``held(keys)``: the method's occupancy of any keys at t;
        ``this_cloud``: the keys the cloud of sweep t itself fills (its output, or its returns)."""
        for k, since in self.active.items():
            if t - since == CLEARED_WITHIN + 1:
                self.late += 1
                self.late_but_in_this_cloud += k in this_cloud
        for k, occ in zip(left.tolist(), occupied_now.tolist()):
            if occ and k not in self.active:
                self.active[k] = t
        for k in [k for k in self.active if k in still_true]:  # the object (or another) came back
            del self.active[k]
            self.unresolved += 1
        if not self.active:
            return
        keys = np.fromiter(self.active, np.int64)
        free = ~held(keys)
        for k, f in zip(keys.tolist(), free.tolist()):
            if f:
                self.latency.append(t - self.active.pop(k))

    def row(self, name: str) -> list:
        lat = np.array(self.latency) if self.latency else np.zeros(1)
        n = len(self.latency) + len(self.active) + self.unresolved
        within = sum(1 for v in self.latency if v <= CLEARED_WITHIN)
        return [name, n, f"{np.percentile(lat, 50):.0f}", f"{np.percentile(lat, 95):.0f}", int(lat.max()),
                f"{within / max(n, 1):.1%}", f"{self.late} ({self.late_but_in_this_cloud})", len(self.active),
                self.unresolved]


def node_predictor() -> tuple:
    """The bundled checkpoint's configuration and its predictor with the node's threshold and carving."""
    model, _ = load_model(str(CHECKPOINT))
    config = model.config
    return config, OnlinePredictor(model, threshold=config.train.node_threshold,
                                   carve_beyond=config.train.node_carve_beyond)


def stages(path: Path, frames: int = 40) -> None:
    """The fusion's stages on one thread, as in ``local_map_node`` (``num_threads`` 1): medians over a held-out
    drive's first ``frames`` clouds, the returns as float32 rows of x, y, z, intensity (16 bytes) and as the
    Ouster layout's 48-byte rows with 10 % NaN rows (what the node reads in the message's buffer)."""
    config, predictor = node_predictor()
    clouds = []
    for f in next(iter(frames_by_drive([str(path)], None, list(config.features.extra), "given").values()))[:frames]:
        pts = predictor.in_range(point_features(f, config.features))
        with torch.no_grad():
            res = predictor.process(pts)
        ouster = ouster_like(pts[:, :4]).view(np.float32).reshape(-1, 12)  # x, y, z lead each 48-byte point
        clouds.append((pts, ouster, res.completions(), np.asarray(f.pose, np.float64)))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rows = []
        for layout, column in (("x, y, z, intensity (16 bytes)", 0), ("Ouster, 48 bytes, 10 % NaN rows", 1)):
            local = LocalMap(config.voxel.voxel_size, config.map)
            times = [local.fuse(c[column], c[2], c[3]) for c in clouds]
            med = {k: float(np.median([t[k] for t in times])) for k in times[0]}
            total = float(np.median([sum(t.values()) for t in times]))
            rows.append([layout, len(times), f"{med['follow']:.1f}", f"{med['rays']:.1f}", f"{med['update']:.1f}",
                         f"{total:.1f}"])
    finally:
        torch.set_num_threads(threads)
    print(table(["returns", "clouds", "window and grouping ms", "rays ms", "update ms", "total ms"], rows))


def lattice_keys(points: np.ndarray, size: np.ndarray) -> np.ndarray:
    idx = np.floor(points / size).astype(np.int64) + (1 << 20)
    return (idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2]


def key_centres(keys: np.ndarray, size: np.ndarray) -> np.ndarray:
    mask = (1 << 21) - 1
    idx = np.stack([(keys >> 42) & mask, (keys >> 21) & mask, keys & mask], 1) - (1 << 20)
    return (idx + 0.5) * size


def moving_objects(bag: Path) -> None:
    config, predictor = node_predictor()
    voxel = config.voxel
    frames = next(iter(frames_by_drive([str(bag)], None, list(config.features.extra), "given").values()))
    sim = simulation_of(bag)
    local = LocalMap(voxel.voxel_size, config.map)
    r = np.asarray(voxel.point_cloud_range)
    octo = OctoMapBaseline(float(voxel.voxel_size[0]), float(np.linalg.norm(np.maximum(abs(r[:3]), abs(r[3:])))))
    lattices = {"map": np.asarray(voxel.voxel_size), "octomap": np.full(3, octo.resolution)}
    tracks = {m: Vacated() for m in lattices}
    for t, f in enumerate(frames):
        pose = f.pose
        pts = predictor.in_range(point_features(f, config.features))
        with torch.no_grad():
            res = predictor.process(pts)
        local.fuse(pts, res.completions(), pose)
        world = pts[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
        octo.insert(world, pose[:3, 3])
        completed = res.completions().astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
        this_cloud = {"map": set(lattice_keys(completed, lattices["map"]).tolist())
                      | set(lattice_keys(world, lattices["map"]).tolist()),
                      "octomap": set(lattice_keys(world, lattices["octomap"]).tolist())}
        origin = sim.sensor_pose(f.origin.index)[:3, 3]
        lo, hi = r[:3] + origin, r[3:] + origin
        # the scene at the sweep before and at this one, sampled in the same box: static surfaces give the same
        # samples, so the cells that differ are those the moving objects left or entered
        spacing = np.asarray(voxel.voxel_size) / 2
        before = sim.scene.surface_points(sim.time_s(f.origin.index - 1), lo, hi, spacing) if t else None
        surface = sim.scene.surface_points(sim.time_s(f.origin.index), lo, hi, spacing)
        octo_occupied = octo.occupied_keys(lo, hi).numpy()
        held = {"map": lambda k: local.sample(key_centres(k, lattices["map"]))[0].numpy(),
                "octomap": lambda k: np.isin(k, octo_occupied)}
        for m, size in lattices.items():
            # occupied now: a surface sample or a return of this sweep in the cell (the samples, half a voxel
            # apart, miss cells that a surface only clips; a return lands on a surface by construction). Left: a
            # cell of the sweep before's samples that neither holds now (its returns would not cancel: the sensor
            # moved between them)
            now = set(lattice_keys(surface, size).tolist()) | set(lattice_keys(world, size).tolist())
            left = np.zeros(0, np.int64)
            if before is not None:
                left = np.array(sorted(set(lattice_keys(before, size).tolist()) - now), np.int64)
            tracks[m].step(t, left, held[m](left) if len(left) else np.zeros(0, bool), now, held[m], this_cloud[m])
    print(table(["method", "cells left while held occupied", "clouds to free p50", "p95", "max",
                 f"freed within {CLEARED_WITHIN} clouds", f"held past {CLEARED_WITHIN} (with the cloud itself there)",
                 "still held at the end", "reoccupied first"],
                [tracks["map"].row("occmae local map"), tracks["octomap"].row("OctoMap")]))


def memory(clouds: int) -> None:
    config, predictor = node_predictor()
    sim = Simulation("vlp16", 77, street_length_m=3000.0)
    local = LocalMap(config.voxel.voxel_size, config.map)
    marks = {100, 500, 1000, 2000, clouds}
    rows, times = [], []
    for i in range(clouds):
        f = sim.frame(i)
        pts = np.stack([f.points["x"], f.points["y"], f.points["z"], f.points["intensity"] / 255.0], 1)
        with torch.no_grad():
            res = predictor.process(pts.astype(np.float32))
        t0 = time.perf_counter()
        local.fuse(pts, res.completions(), f.sensor_pose)
        times.append((time.perf_counter() - t0) * 1e3)
        if i + 1 in marks:
            rss = int(Path("/proc/self/statm").read_text().split()[1]) * 4096
            rows.append([i + 1, f"{f.sensor_pose[0, 3]:.0f}", f"{rss / 2 ** 20:.0f}", f"{local.nbytes / 2 ** 20:.1f}",
                         f"{np.median(times[-100:]):.1f}"])
    print(table(["clouds", "distance driven (m)", "process RSS (MiB)", "map (MiB)", "fusion ms (last 100)"], rows))
    first, last = float(rows[0][2]), float(rows[-1][2])
    print(f"RSS at the last mark / at cloud {rows[0][0]}: {last / first:.3f} (flat within 10 %: "
          f"{'yes' if last <= 1.1 * first else 'no'})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sim-frames", type=int, default=60, help="sweeps of the simulated drive (hdl64, seed 77)")
    ap.add_argument("--memory-clouds", type=int, default=2000, help="clouds of the memory drive (0: skip)")
    ap.add_argument("--out", default="out/map_pngs", help="folder for the bird's-eye pictures (default under "
                    "out/, which git ignores: pictures of the real drives must not enter the repository)")
    ap.add_argument("--parts", default="quality,stages,moving,memory",
                    help="comma-separated: quality, stages, moving, memory, values")
    args = ap.parse_args()
    torch.set_num_threads(2)
    print(processor())
    out = Path(args.out)
    seqs = odometry_sequences()
    with tempfile.TemporaryDirectory() as tmp:
        bag = write_simulated_bag(Path(tmp) / "sim_hdl64_seed77", "hdl64", args.sim_frames, seed=77, progress=False)
        drives = {f"{d}{' (held out)' if d in HELD_OUT else ' (tuned on)'}": seqs / d
                  for d in sorted(p.name for p in seqs.iterdir())}
        drives["simulated hdl64, seed 77"] = bag
        parts = args.parts.split(",")
        if "quality" in parts:
            print("\n## quality and cost per cloud")
            quality(drives, out)
        if "stages" in parts:
            print("\n## the fusion's stages on one thread (drive 04, held out)")
            stages(seqs / "04")
        if "values" in parts:
            print("\n## the map's values, one at a time (tuning drives)")
            values(drives)
        if "moving" in parts:
            print("\n## cells a moving object left (simulated drive)")
            moving_objects(bag)
    if args.memory_clouds and "memory" in parts:
        print(f"\n## memory over a {args.memory_clouds}-cloud simulated drive")
        memory(args.memory_clouds)


if __name__ == "__main__":
    main()
