"""Pretraining on a fleet's logs: start-up against the corpus size, the loader against the training step, the
run's memory over epochs, how far apart a batch's bags lie, and what de-duplication keeps of real drives with a
stop. Every figure of one run comes from the same machine, named at the top.

    python benchmarks/bench_fleet.py [--sizes 10 100 1000 10000] [--parts startup,loader,memory,shuffle,dedup]

Corpora: rosbag2 MCAP bags of 5 simulated VLP-16 sweeps (about 26k points, 3 MB) with /tf, in folders of 100
bags; 20 distinct bags are simulated and the rest are hard links to them (each its own bag folder to occmae), so
10,000 bags take seconds and no extra disk. Launch to first step: from starting ``occmae pretrain`` (or
``torchrun``) to the first row of metrics.csv; "first" with an empty source index, "second" a new run with the
index of the first, "resume" ``--resume`` of the second after a SIGINT; peak RSS is the largest process's.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REALDATA, ROOT, processor, table  # noqa: E402

sys.path.insert(0, str(ROOT))
BIN = Path(sys.executable).parent
PRETRAIN = ["--epochs", "1", "--batch-size", "2", "--preset", "realtime"]


def make_corpus(root: Path, bags: int, distinct: Path) -> Path:
    """``bags`` bag folders under ``root`` (robot_XX/bag_XXXXX), hard links to the distinct bags."""
    originals = sorted(distinct.iterdir())
    for i in range(bags):
        src = originals[i % len(originals)]
        dst = root / f"robot_{i // 100:03d}" / f"bag_{i:05d}"
        dst.mkdir(parents=True)
        for f in src.iterdir():
            os.link(f, dst / f.name)
    return root


def distinct_bags(folder: Path, n: int = 20) -> Path:
    from occmae_core.simulate import write_simulated_bag

    for seed in range(n):
        write_simulated_bag(folder / f"sim_{seed:02d}", "vlp16", 5, seed=100 + seed, progress=False)
    return folder


def first_step(cmd: list[str], run: Path, env: dict, rows_before: int = 0) -> tuple[float, float, int]:
    """(seconds from launch to the first new metrics.csv row, peak RSS MiB, exit status after a SIGINT)."""
    rss_file = tempfile.NamedTemporaryFile(suffix=".rss", delete=False).name
    t0 = time.perf_counter()
    proc = subprocess.Popen(["/usr/bin/time", "-f", "%M", "-o", rss_file, *cmd], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    csv = run / "metrics.csv"
    while proc.poll() is None:
        if csv.exists() and len(csv.read_text().splitlines()) > rows_before + 1:
            break
        time.sleep(0.05)
    seconds = time.perf_counter() - t0
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
    code = proc.wait(timeout=600)
    if not (csv.exists() and len(csv.read_text().splitlines()) > rows_before + 1):
        sys.exit(f"{' '.join(cmd)} ended with status {code} before its first step")
    rss = float(Path(rss_file).read_text().split()[-1]) / 1024
    os.unlink(rss_file)
    return seconds, rss, code


def startup(sizes: list[int], work: Path, distinct: Path) -> list[list]:
    rows = []
    for n in sizes:
        corpus = make_corpus(work / f"c{n}", n, distinct)
        cache = work / f"cache{n}"
        env = {**os.environ, "OCCMAE_CACHE": str(cache), "OMP_NUM_THREADS": "2"}
        occmae = [str(BIN / "occmae"), "pretrain", str(corpus), *PRETRAIN]
        t_first, rss_first, _ = first_step(occmae + ["--out", str(work / f"r{n}a")], work / f"r{n}a", env)
        t_second, rss_second, code = first_step(occmae + ["--out", str(work / f"r{n}b")], work / f"r{n}b", env)
        rows_done = len((work / f"r{n}b" / "metrics.csv").read_text().splitlines()) - 1
        t_resume, rss_resume, _ = first_step(occmae + ["--out", str(work / f"r{n}b"), "--resume"], work / f"r{n}b",
                                             env, rows_done)
        rows.append([n, "occmae pretrain", f"{t_first:.1f}", f"{t_second:.1f}", f"{t_resume:.1f}",
                     f"{max(rss_first, rss_second, rss_resume):.0f}", code])
        print(f"  {n} bags: first {t_first:.1f} s, second {t_second:.1f} s, resume {t_resume:.1f} s", flush=True)
    n = sizes[-1]
    corpus = work / f"c{n}"
    for label, cache in (("first", work / "cache_ranks"), ("second", work / "cache_ranks")):
        env = {**os.environ, "OCCMAE_CACHE": str(cache), "OMP_NUM_THREADS": "1"}
        out = work / f"rt{label}"
        cmd = [str(BIN / "torchrun"), "--nproc-per-node", "2", str(BIN / "occmae"), "pretrain", str(corpus),
               *PRETRAIN, "--out", str(out)]
        t, rss, code = first_step(cmd, out, env)
        rows.append([n, f"torchrun, 2 ranks ({label})", f"{t:.1f}" if label == "first" else "",
                     f"{t:.1f}" if label == "second" else "", "", f"{rss:.0f}", code])
    return rows


def ros1_copy(mcap_bag: Path, out: Path) -> Path:
    """The clouds of a rosbag2 bag written as a ROS 1 bag by rosbags (the same real scans in ROS 1's format)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    from occmae_core.sources.bags import Bag

    ts = get_typestore(Stores.ROS1_NOETIC)
    t = ts.types
    with Bag(mcap_bag) as bag, Writer(out) as w:
        info = bag.pointcloud_topic()
        conn = w.add_connection(info.topic, "sensor_msgs/msg/PointCloud2", typestore=ts)
        for _, log_time, m in bag.messages([info.topic]):
            fields = [t["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
                      for f in m.fields]
            stamp = int(m.header.stamp)
            msg = t["sensor_msgs/msg/PointCloud2"](
                header=t["std_msgs/msg/Header"](seq=0, stamp=t["builtin_interfaces/msg/Time"](
                    sec=stamp // 10 ** 9, nanosec=stamp % 10 ** 9), frame_id=m.header.frame_id),
                height=m.height, width=m.width, fields=fields, is_bigendian=False, point_step=m.point_step,
                row_step=m.row_step, data=np.frombuffer(bytes(m.data), np.uint8), is_dense=True)
            w.write(conn, log_time, ts.serialize_ros1(msg, "sensor_msgs/msg/PointCloud2"))
    return out


def loader_rows(work: Path, distinct: Path) -> list[list]:
    """The loader alone (decode, features, augmentation) on one worker, against the training step on the same
    clouds, both in this process on the same cores."""
    import torch
    from torch.utils.data import DataLoader

    from bench_pretrain import train_fps
    from occmae_core.config import preset
    from occmae_core.train.corpus import corpus_of
    from occmae_core.train.dataset import FrameStream, collate

    cfg = preset("realtime")
    kitti_mcap = REALDATA / "bags_ros2" / "kitti_sequence_velodyne_mcap"
    ros1 = work / "kitti.bag"
    bags = [("MCAP, real 64-beam (KITTI)", kitti_mcap, None),
            ("SQLite, real 64-beam (KITTI)", REALDATA / "bags_ros2" / "kitti_object_pclxyzi_sqlite3", None),
            ("ROS 1, real 64-beam (KITTI)", ros1 if ros1.exists() else ros1_copy(kitti_mcap, ros1), None),
            ("ROS 1, real SICK LMS1xx", REALDATA / "bags_ros1" / "sick_lms1xx_rms1xxx.bag", "/cloud"),
            ("MCAP, simulated VLP-16 (the corpora above)", sorted(distinct.iterdir())[0], None)]
    train = {}
    rows = []
    for name, bag, topic in bags:
        corpus = corpus_of([bag], topic)
        stream = FrameStream(corpus, cfg, shuffle_buffer=4)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < 3.0:
            n += sum(len(b) for b in DataLoader(stream, batch_size=2, collate_fn=collate))
        fps = n / (time.perf_counter() - t0)
        points = int(np.median([len(s.points) for s in FrameStream(corpus, cfg, augment=False)]))
        step = ""
        if name.startswith("ROS 1, real 64-beam"):
            step = train[str(kitti_mcap)]  # the same clouds as the MCAP row
        elif "SICK" not in name:  # 541 points: no training step worth the name
            train[str(bag)] = step = train_fps([str(bag)], cfg, 2, 4, torch.device("cpu"))
        ratio = f"{fps / step:.0f}x" if step else ""
        rows.append([name, points, f"{fps:.0f}", f"{step:.2f}" if step else "", ratio])
        print(f"  loader {name}: {fps:.0f} frames/s", flush=True)
    return rows


def memory_rows(work: Path, distinct: Path, epochs: int = 4) -> list[list]:
    """PSS of the trainer and its data-loader workers together, sampled every 0.2 s, highest per epoch."""
    corpus = make_corpus(work / "mem", 10, distinct)
    out = work / "rmem"
    env = {**os.environ, "OCCMAE_CACHE": str(work / "cache_mem"), "OMP_NUM_THREADS": "2"}
    proc = subprocess.Popen([str(BIN / "occmae"), "pretrain", str(corpus), "--out", str(out), "--epochs", str(epochs),
                             "--batch-size", "2", "--workers", "2"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    peak: dict[int, float] = {}
    while proc.poll() is None:
        pids = [proc.pid] + _descendants(proc.pid)
        pss = sum(_pss_kib(p) for p in pids) / 1024
        csv = out / "metrics.csv"
        lines = csv.read_text().splitlines() if csv.exists() else []
        if len(lines) > 1:
            epoch = int(lines[-1].split(",")[1])
            peak[epoch] = max(peak.get(epoch, 0.0), pss)
        time.sleep(0.2)
    return [[e + 1, f"{v:.0f}"] for e, v in sorted(peak.items())]


def _descendants(pid: int) -> list[int]:
    try:
        kids = [int(k) for k in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []
    return kids + [d for k in kids for d in _descendants(k)]


def _pss_kib(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return float(line.split()[1])
    except OSError:
        pass
    return 0.0


def shuffle_rows(bags: int = 1000, batch: int = 2) -> list[list]:
    """How far apart (in the corpus's sorted order) the bags of a batch and of consecutive batches lie."""
    from occmae_core.config import preset
    from occmae_core.sources.index import IndexedSource
    from occmae_core.train.corpus import build_corpus
    from occmae_core.train.dataset import FrameStream

    sources = [IndexedSource(f"bag_{j:05d}", "bag", "/p", 5, list(range(5)), [], {}) for j in range(bags)]
    rows = []
    for buffer, interleave, name in ((16, 8, "occmae's defaults"), (16, 1, "one source at a time")):
        stream = FrameStream(build_corpus(sources), preset("realtime"), shuffle_buffer=buffer, interleave=interleave)
        read, emit = stream.plan(0, 0, 1)
        batches = [[s for s, _ in emit[i:i + batch]] for i in range(0, len(emit), batch)]
        spread = [max(b) - min(b) for b in batches]
        gaps = [abs(a - c) for x, y in zip(batches, batches[1:]) for a in x for c in y]
        reach = max(s for s, _ in emit[:122])
        order0 = [s for s, _ in stream.plan(0, 0, 1)[0]]
        order1 = [s for s, _ in stream.plan(1, 0, 1)[0]]
        rows.append([name, f"{np.mean(np.array(spread) <= 5):.0%}", int(np.median(spread)), int(np.median(gaps)),
                     f"{reach + 1} of {bags}", "yes" if order0 != order1 else "no"])
    return rows


def dedup_rows(work: Path) -> list[list]:
    """Each real KITTI drive with a 2 s stop (its last scan 20 more times, 1 cm of noise): the share kept and the
    first look's cost per frame, by poses and, as a bag without poses, by occupancy."""
    from occmae_core.sources.dedup import DedupParams
    from occmae_core.sources.index import index_sources
    from occmae_core.sources.kitti import KittiSequence
    from occmae_core.sources.writer import BagWriter
    from occmae_core.pointcloud2 import encode
    from tests.fleet_data import kitti_with_a_stop

    rows = []
    for src in sorted((REALDATA / "kitti_odometry" / "sequences").iterdir()):
        seq = kitti_with_a_stop(src, work / f"stop_{src.name}", repeats=20)
        bag = work / f"stop_{src.name}_bag"
        with BagWriter(bag) as w:
            for f in KittiSequence(seq).frames():
                w.write_cloud("/points", encode({"x": f.xyz[:, 0], "y": f.xyz[:, 1], "z": f.xyz[:, 2]}),
                              f.stamp_ns + 1, "velodyne")
        moving = len(list((src / "velodyne").glob("*.bin")))
        for rule, source in (("poses", seq), ("occupancy", bag)):
            for enabled in (False, True):
                t0 = time.perf_counter()
                [entry], _ = index_sources([source], dedup=DedupParams(enabled=enabled), workers=0, progress=False)
                ms = 1000 * (time.perf_counter() - t0) / entry.frames
                if enabled:
                    kept_moving = sum(i < moving for i in entry.kept)
                    rows.append([src.name, rule, entry.frames, f"{kept_moving} of {moving}",
                                 f"{len(entry.kept) - kept_moving} of 20", f"{len(entry.kept) / entry.frames:.0%}",
                                 f"{ms:.1f}", f"{ms - base:.1f}"])
                else:
                    base = ms
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 100, 1000, 10000])
    ap.add_argument("--parts", default="startup,loader,memory,shuffle,dedup")
    ap.add_argument("--work", help="folder for the corpora and runs (default: a temporary one, deleted after)")
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    print(f"processor: {processor()}")
    print(f"cores: {os.cpu_count()}")
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="occmae-fleet-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        distinct = work / "distinct"
        if not distinct.exists():
            distinct_bags(distinct)
        if "startup" in parts:
            rows = startup(args.sizes, work, distinct)
            print("\nlaunch to first step, s (first: empty index; second: a new run, index kept; resume: --resume)")
            print(table(["bags", "launcher", "first", "second", "resume", "peak RSS MiB", "exit after SIGINT"], rows))
            base = float(rows[0][3])
            big = next(r for r in rows if r[0] == args.sizes[-1] and r[1] == "occmae pretrain")
            print(f"at {big[0]} bags: second {float(big[3]) / base:.2f}x, resume {float(big[4]) / float(rows[0][4]):.2f}x "
                  f"the {rows[0][0]}-bag times (goal: at most 1.5x)")
        if "loader" in parts:
            rows = loader_rows(work, distinct)
            print("\nthe loader on one worker (decode, features, shuffle, augmentation) and the training step "
                  "(realtime preset, batch 2, CPU), frames/s")
            print(table(["bag", "points/frame", "loader", "training step", "loader / step"], rows))
            import torch

            print("CUDA: " + ("available, not timed here" if torch.cuda.is_available() else
                              "no GPU on this machine: the training step was timed on the CPU only"))
        if "memory" in parts:
            rows = memory_rows(work, distinct)
            print("\n--workers 2, 10 bags: PSS of the trainer and its workers together, highest per epoch, MiB")
            print(table(["epoch", "PSS MiB"], rows))
        if "shuffle" in parts:
            print("\nbatches of 2 over 1,000 bags of 5 frames, shuffle buffer 16")
            print(table(["reading", "batches within 5 bags", "median spread (bags)", "median gap to the next batch",
                         "furthest bag in the first 122 frames", "new order each epoch"], shuffle_rows()))
        if "dedup" in parts and (REALDATA / "kitti_odometry").is_dir():
            print("\nreal KITTI drives with a 2 s stop (20 repeats of the last scan, 1 cm noise): de-duplication "
                  "at 0.2 m / 2 degrees (poses) or 0.9 of 1 m cells (occupancy)")
            print(table(["drive", "rule", "frames", "driving kept", "stop kept", "kept", "first look ms/frame",
                         "of it for de-duplication"], dedup_rows(work)))
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
