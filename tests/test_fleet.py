"""Pretraining on a fleet's logs: the source index (reused, rebuilt when stale, never trusted), the whole-corpus
shuffle, near-duplicate skipping in metres and degrees, sampling, folders at any depth, what a run says it read,
and resume and stop in every mode (one process, data-loader workers, torchrun across two nodes)."""
from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from occmae_core.config import preset
from occmae_core.pointcloud2 import encode
from occmae_core.sources import expand_sources
from occmae_core.sources import index as index_mod
from occmae_core.sources.dedup import DedupParams, OccupancyDeduplicator, keep_by_pose, relative_motion
from occmae_core.sources.index import IndexedSource, index_sources, read_index
from occmae_core.sources.writer import BagWriter
from occmae_core.train.corpus import Sampling, build_corpus
from occmae_core.train.dataset import FrameStream, steps_per_epoch
from occmae_core.train.loop import PretrainOptions, pretrain
from tests.fleet_data import driving, kitti_with_a_stop, wait_for_steps, write_bag

BIN = Path(sys.executable).parent
@pytest.fixture(scope="module")
def fleet(tmp_path_factory) -> Path:
    """A corpus folder of folders: 6 driving bags of 4 frames under two levels, and one parked bag (1 m, then
    9 frames standing still)."""
    root = tmp_path_factory.mktemp("fleet") / "logs"
    for k in range(6):
        write_bag(root / f"robot_{k % 2}" / f"day_{k // 2}" / f"drive_{k}", driving(4), seed=k)
    write_bag(root / "robot_0" / "parked", [(0.0, 0.0, 0.0)] + [(1.0, 0.0, 0.0)] * 9, seed=9)
    return root


def snapshot(root: Path) -> dict[str, tuple[int, int, str]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest())
            for p in sorted(root.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------ folders, duplicates
def test_folders_are_walked_to_any_depth_and_a_source_named_twice_is_read_once(fleet, caplog):
    found = expand_sources([fleet])
    assert [p.name for p in found] == ["drive_0", "drive_2", "drive_4", "parked", "drive_1", "drive_3", "drive_5"]
    drive = fleet / "robot_0" / "day_1" / "drive_2"
    storage = next(drive.glob("*.mcap"))
    with caplog.at_level(logging.WARNING):
        again = expand_sources([fleet, drive, storage])
    assert again == found
    assert sum("is named twice" in r.message for r in caplog.records) == 2


# ------------------------------------------------------------------ the index
def test_the_index_is_reused_rebuilt_when_stale_and_never_trusted(fleet, tmp_path, monkeypatch):
    paths = expand_sources([fleet])
    cache = tmp_path / "cache" / "sources.json"
    before = snapshot(fleet)
    looked: list[str] = []
    real = index_mod.probe
    monkeypatch.setattr(index_mod, "probe", lambda p, *a: looked.append(Path(p).name) or real(p, *a))

    first, rep = index_sources(paths, workers=0, cache=cache, progress=False)
    assert len(looked) == len(paths) and rep.probed == len(paths)
    assert [s.frames for s in first] == [4, 4, 4, 10, 4, 4, 4]
    looked.clear()
    second, rep = index_sources(paths, workers=0, cache=cache, progress=False)
    assert looked == [] and rep.from_index == len(paths) and second == first  # no bag opened

    # a changed file (new modification time) is looked at again, only it
    storage = next((fleet / "robot_1" / "day_0" / "drive_1").glob("*.mcap"))
    st = storage.stat()
    os.utime(storage, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    index_sources(paths, workers=0, cache=cache, progress=False)
    assert looked == ["drive_1"]
    # a hand-edited entry (a count of the wrong type, frames beyond the count) is read again, the rest trusted
    doc = json.loads(cache.read_text())
    keys = list(doc["entries"])
    doc["entries"][keys[0]]["frames"] = "4"
    doc["entries"][keys[1]]["kept"] = [0, 1, 99]
    cache.write_text(json.dumps(doc))
    assert len(read_index(cache)) == len(doc["entries"]) - 2
    looked.clear()
    index_sources(paths, workers=0, cache=cache, progress=False)
    assert len(looked) == 2
    # other thresholds: every source again
    looked.clear()
    index_sources(paths, dedup=DedupParams(distance_m=0.5), workers=0, cache=cache, progress=False)
    assert len(looked) == len(paths)
    # truncated, foreign, or not JSON at all: rebuilt with a warning, never an error
    for text in (cache.read_text()[:200], json.dumps({"format": "something-else", "entries": {}}), "\x00\x01"):
        cache.write_text(text)
        looked.clear()
        again, _ = index_sources(paths, workers=0, cache=cache, progress=False)
        assert len(looked) == len(paths)
        assert [(s.path, s.frames, s.kept) for s in again] == [(s.path, s.frames, s.kept) for s in first]
    assert json.loads(cache.read_text())["format"] == "occmae-source-index"
    os.utime(storage, ns=(st.st_atime_ns, st.st_mtime_ns))  # the fixture as it was
    assert snapshot(fleet) == before  # the corpus is neither modified nor added to


def test_the_first_look_runs_in_parallel_processes_with_the_same_result(fleet, tmp_path, monkeypatch):
    paths = expand_sources([fleet]) * 1
    monkeypatch.setattr(index_mod, "PARALLEL_FROM", 2)
    serial, _ = index_sources(paths, workers=0, progress=False)
    parallel, _ = index_sources(paths, workers=2, progress=False)
    assert parallel == serial


# ------------------------------------------------------------------ near-duplicates
def test_pose_rule_in_metres_and_degrees_on_an_asymmetric_path():
    def pose(x, y, yaw):
        m = np.eye(4)
        m[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        m[:2, 3] = [x, y]
        return m
    # 0.07 m per frame towards -y, then standing still while turning 0.75 degrees per frame
    path = [pose(3.0, -0.07 * i, 0.3) for i in range(10)]
    path += [pose(3.0, -0.63, 0.3 + math.radians(0.75 * k)) for k in range(1, 9)]
    moved, turned = relative_motion(path[0], path[3])
    assert moved == pytest.approx(0.21) and turned == pytest.approx(0.0, abs=1e-6)
    kept = keep_by_pose(path, DedupParams(distance_m=0.2, angle_deg=2.0))
    # every third frame while driving (0.21 m >= 0.2 m; 0.14 m is not), then every third while turning
    # (2.25 degrees >= 2; 1.5 is not), counted from the last kept frame
    assert kept == [0, 3, 6, 9, 12, 15]
    assert keep_by_pose([path[0], None, path[0]], DedupParams()) == [0, 1, 2]


def test_occupancy_rule_skips_a_standing_sensor_and_keeps_a_moving_one():
    rng = np.random.default_rng(0)
    scene = rng.uniform([-20, -20, -2], [20, 20, 2], (3000, 3))
    dedup = OccupancyDeduplicator(DedupParams(overlap=0.9, cell_m=1.0))
    assert dedup.keep(scene)
    assert not dedup.keep(scene + rng.normal(0, 0.02, scene.shape))  # the same view, sensor noise
    assert dedup.keep(scene - [3.0, 0.0, 0.0])  # 3 m on
    assert not dedup.keep(scene - [3.0, 0.0, 0.0])


def test_a_real_drive_with_a_stop_keeps_the_driving_and_drops_the_wait(realdata, tmp_path):
    from occmae_core.sources.kitti import KittiSequence

    src = realdata / "kitti_odometry" / "sequences" / "04"
    seq = kitti_with_a_stop(src, tmp_path / "04_stop", repeats=20)
    [entry], _ = index_sources([seq], workers=0, progress=False)
    moving = len(list((src / "velodyne").glob("*.bin")))
    assert entry.frames == moving + 20 and entry.poses == "kitti"
    assert entry.kept == list(range(moving))  # drive 04 moves about 1 m per sweep; the wait adds nothing
    # without poses, the occupancy rule on the same clouds in a bag
    frames = list(KittiSequence(seq).frames())
    bag = tmp_path / "no_poses"
    with BagWriter(bag) as w:
        for f in frames:
            xyz = f.xyz
            w.write_cloud("/points", encode({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}), f.stamp_ns + 1, "lidar")
    [entry], _ = index_sources([bag], workers=0, progress=False)
    assert entry.poses is None and entry.kept[:moving] == list(range(moving)) and len(entry.kept) <= moving + 1


# ------------------------------------------------------------------ sampling
def _fake(frames: list[int]) -> list[IndexedSource]:
    return [IndexedSource(f"/logs/bag_{j:04d}", "bag", "/points", n, list(range(n)), [], {}) for j, n in
            enumerate(frames)]


def test_sampling_every_fraction_and_cap():
    sources = _fake([10, 7, 1])
    assert [f.tolist() for f in build_corpus(sources, Sampling(every=3)).frames] == [[0, 3, 6, 9], [0, 3, 6], [0]]
    half = build_corpus(_fake([1000]), Sampling(fraction=0.25), seed=1)
    assert 200 < half.total < 300 and build_corpus(_fake([1000]), Sampling(fraction=0.25), seed=1).total == half.total
    capped = build_corpus(_fake([50] * 20), Sampling(max_frames=100), seed=2)
    assert capped.total == 100 and sum(len(f) > 0 for f in capped.frames) > 10  # drawn from many bags
    assert capped.fingerprint() == build_corpus(_fake([50] * 20), Sampling(max_frames=100), seed=2).fingerprint()
    assert capped.fingerprint() != build_corpus(_fake([50] * 20), Sampling(max_frames=100), seed=3).fingerprint()
    with pytest.raises(ValueError, match="--keep-fraction 0"):
        Sampling(fraction=0)


# ------------------------------------------------------------------ the whole-corpus shuffle
def _batches(stream: FrameStream, epoch: int, roles: int, batch: int) -> list[list[tuple[int, int]]]:
    """Batches in the loader's order: one of each role in turn."""
    per_role = [stream.plan(epoch, stream.shard + stream.num_shards * r, stream.num_shards * roles)[1]
                for r in range(roles)]
    steps = steps_per_epoch(stream.corpus.total, stream.num_shards * roles, batch)
    return [per_role[i % roles][(i // roles) * batch:(i // roles + 1) * batch] for i in range(roles * steps)]


def test_every_epoch_shuffles_the_whole_corpus_across_shards():
    corpus = build_corpus(_fake([5] * 1000))
    cfg = preset("realtime")
    covered = []
    for shard in range(2):
        stream = FrameStream(corpus, cfg, shard=shard, num_shards=2, shuffle_buffer=16)
        for b in _batches(stream, 0, 2, 2):
            covered += b
    assert sorted(covered) == [(j, f) for j in range(1000) for f in range(5)]  # each frame once per epoch

    stream = FrameStream(corpus, cfg, shuffle_buffer=16)
    batches = _batches(stream, 0, 1, 2)
    # consecutive batches come from distant bags: the sorted order would put them 0 or 1 bag apart
    gaps = [abs(a[0] - b[0]) for x, y in zip(batches, batches[1:]) for a in x for b in y]
    assert np.median(gaps) > 100
    assert np.mean([len({s for s, _ in b}) == 1 for b in batches]) < 0.5
    first_bags = [s for s, _ in stream.plan(0, 0, 1)[0][:200]]
    assert len(set(first_bags)) > 30 and max(first_bags) > 500  # after 200 frames, far into the corpus
    order0 = list(dict.fromkeys(stream.epoch_order(0)[0].tolist()))
    order1 = list(dict.fromkeys(stream.epoch_order(1)[0].tolist()))
    assert order0 != order1 and sorted(order0) == sorted(order1)  # a new order of the bags every epoch

    # one long bag among short ones does not fill consecutive batches by itself
    stream = FrameStream(build_corpus(_fake([2000] + [5] * 200)), cfg, shuffle_buffer=16)
    batches = _batches(stream, 0, 1, 4)
    assert np.mean([all(s == 0 for s, _ in b) for b in batches[:200]]) < 0.5


def test_resume_skips_by_position_without_decoding(fleet, monkeypatch):
    from occmae_core.sources import bags

    corpus = build_corpus(index_sources(expand_sources([fleet]), workers=0, progress=False)[0])
    cfg = preset("realtime")
    whole = [s.index for s in FrameStream(corpus, cfg, shuffle_buffer=4, batch_size=2)]
    decoded = []
    real = bags.frame_from_message
    monkeypatch.setattr(bags, "frame_from_message", lambda *a, **k: decoded.append(1) or real(*a, **k))
    rest = [s.index for s in FrameStream(corpus, cfg, shuffle_buffer=4, batch_size=2, start_step=5)]
    assert rest == whole[10:] and len(decoded) == len(rest)


# ------------------------------------------------------------------ what a run reads, resume, stop
def _opts(sources, out, **kw) -> PretrainOptions:
    base = dict(sources=[str(s) for s in sources], out_dir=out, batch_size=1, epochs=1, shuffle_buffer=3,
                progress=False, device="cpu", recalibrate_frames=2, index_cache=out.parent / "cache.json")
    return PretrainOptions(**{**base, **kw})


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, weights_only=True)["model"]


def test_a_run_writes_what_it_read_and_skips_the_parked_robot(fleet, tmp_path):
    out = tmp_path / "run"
    pretrain(preset("realtime"), _opts([fleet, fleet / "robot_0" / "parked"], out, max_steps=1))
    data = json.loads((out / "data.json").read_text())
    assert (data["frames"], data["kept"], data["skipped_duplicates"]) == (34, 26, 8)
    parked = next(s for s in data["sources"] if s["path"].endswith("parked"))
    assert (parked["frames"], parked["kept"], parked["skipped_duplicates"]) == (10, 2, 8)
    assert len(data["sources"]) == 7  # the parked bag named twice is read once
    pretrain(preset("realtime"), _opts([fleet], tmp_path / "every", max_steps=1, sampling=Sampling(every=2),
                                       dedup=DedupParams(enabled=False)))
    data = json.loads((tmp_path / "every" / "data.json").read_text())
    assert (data["frames"], data["kept"], data["skipped_duplicates"]) == (34, 17, 0)


def test_resume_with_data_loader_workers_trains_the_frames_of_an_uninterrupted_run(fleet, tmp_path):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the threads' order is test_train's two-thread test's: these sweeps are too small
    try:
        sources = [fleet / "robot_0"]  # 12 + 10 frames, 14 after de-duplication
        pretrain(preset("realtime"), _opts(sources, tmp_path / "straight", workers=2))
        pretrain(preset("realtime"), _opts(sources, tmp_path / "split", workers=2, max_steps=5))  # an odd step
        assert torch.load(tmp_path / "split" / "last.pth", weights_only=True)["global_step"] == 5
        with pytest.raises(ValueError, match="same --workers"):
            pretrain(preset("realtime"), _opts(sources, tmp_path / "split", workers=1, resume=True))
        pretrain(preset("realtime"), _opts(sources, tmp_path / "split", workers=2, resume=True))
    finally:
        torch.set_num_threads(threads)
    a, b = _weights(tmp_path / "straight" / "final.pth"), _weights(tmp_path / "split" / "final.pth")
    assert all(torch.equal(a[k], b[k]) for k in a)
    rows = (tmp_path / "split" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 14


def test_signals_to_a_data_loader_worker_stop_the_run_like_one_to_the_trainer(fleet, tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([str(BIN / "occmae"), "pretrain", str(fleet), "--out", str(out), "--epochs", "50",
                             "--batch-size", "1", "--workers", "2", "--index-cache", str(tmp_path / "c.json")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    wait_for_steps(out, 2)
    children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
    workers = [int(c) for c in children if "occmae" in Path(f"/proc/{c}/cmdline").read_text()]
    assert len(workers) >= 2, children
    os.kill(workers[0], signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 75, stderr[-2000:]
    assert "interrupted by SIGTERM" in stdout and "Traceback" not in stderr
    assert torch.load(out / "last.pth", weights_only=True)["global_step"] >= 2 and not (out / "final.pth").exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _two_nodes(sources: list[Path], out: Path, *extra: str, stop_node: int | None = None,
               after_rows: int = 3) -> list[subprocess.CompletedProcess]:
    """Two torchrun nodes (one rank each) on 127.0.0.1; with ``stop_node``, SIGINT to that node's torchrun once
    ``after_rows`` steps are logged. Returns each node's (returncode, stdout + stderr)."""
    port = _free_port()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen([str(BIN / "torchrun"), "--nnodes", "2", "--nproc-per-node", "1", "--node-rank",
                               str(n), "--master-addr", "127.0.0.1", "--master-port", str(port), "--max-restarts", "0",
                               str(BIN / "occmae"), "pretrain", *map(str, sources), "--out", str(out),
                               "--batch-size", "1", "--index-cache", str(out.parent / "cache.json"), *extra],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
             for n in (0, 1)]
    if stop_node is not None:
        deadline = time.time() + 180
        csv = out / "metrics.csv"
        while time.time() < deadline and not (csv.exists() and len(csv.read_text().splitlines()) > after_rows):
            time.sleep(0.2)
        procs[stop_node].send_signal(signal.SIGINT)
    return [subprocess.CompletedProcess(p.args, p.wait(timeout=300), p.stdout.read()) for p in procs]


@pytest.mark.long
def test_sigint_to_either_node_of_a_two_node_run_leaves_one_checkpoint_and_resume_matches(fleet, tmp_path):
    """One run stopped twice: SIGINT to node 1, resume; SIGINT to node 0 in the resumed run, resume again; its
    final weights equal an unbroken run's."""
    sources = [fleet / "robot_1"]  # 12 frames: 6 steps an epoch on 2 ranks, 18 in all
    args = ("--epochs", "3", "--no-augment")
    out = tmp_path / "split"
    stopped = [0]
    for stop_node, rows in ((1, 3), (0, 9)):
        node0, node1 = _two_nodes(sources, out, *args, *(["--resume"] if stopped[-1] else []), stop_node=stop_node,
                                  after_rows=rows)
        logs = {0: node0.stdout, 1: node1.stdout}
        # rank 0 alone saved and says so; rank 1 says it stopped and that rank 0 wrote the checkpoint
        assert "interrupted by SIGINT" in logs[0] and "checkpoint saved to" in logs[0], logs[0][-3000:]
        assert "rank 1: stopped by SIGINT" in logs[1] and "checkpoint saved" not in logs[1], logs[1][-3000:]
        assert "occmae_core" not in "".join(line for line in (logs[0] + logs[1]).splitlines() if "File " in line)
        # every rank exits with the interrupted status (torchrun's summary names the rank's exit code)
        unsignalled = logs[1 - stop_node]
        assert "exitcode  : 75" in unsignalled or "exitcode: 75" in unsignalled, unsignalled[-3000:]
        ckpt = torch.load(out / "last.pth", weights_only=True)
        assert stopped[-1] < ckpt["global_step"] < 18 and ckpt["world_size"] == 2, (stopped, ckpt["global_step"])
        assert not (out / "final.pth").exists()
        stopped.append(ckpt["global_step"])
    assert stopped[1] >= 3 and stopped[2] >= 9, stopped
    resumed = _two_nodes(sources, out, *args, "--resume")
    assert [r.returncode for r in resumed] == [0, 0], resumed[0].stdout[-3000:]
    assert sum("checkpoint: " in r.stdout for r in resumed) == 1  # only rank 0 prints it
    straight = _two_nodes(sources, tmp_path / "straight", *args)
    assert [r.returncode for r in straight] == [0, 0]
    a, b = _weights(tmp_path / "straight" / "final.pth"), _weights(out / "final.pth")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_occmae_info_prints_totals_without_importing_torch(fleet):
    code = ("import sys, json; from occmae_core.cli import main; main(['info', sys.argv[1], '--json']); "
            "print(json.dumps({'torch': 'torch' in sys.modules, 'spconv': 'spconv' in sys.modules}))")
    res = subprocess.run([sys.executable, "-c", code, str(fleet)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    report, imported = res.stdout.rsplit("\n{", 1)
    assert json.loads("{" + imported) == {"torch": False, "spconv": False}
    totals = json.loads(report)["totals"]
    assert (totals["sources"], totals["bags"], totals["clouds"], totals["damaged"]) == (7, 7, 34, 0)
    assert totals["hours"] == pytest.approx((6 * 0.3 + 0.9) / 3600, abs=1e-4)
    assert totals["gigabytes"] == pytest.approx(sum(p.stat().st_size for p in fleet.rglob("*") if p.is_file()) / 1e9,
                                                abs=1e-4)
    text = subprocess.run([str(BIN / "occmae"), "info", str(fleet)], capture_output=True, text=True, timeout=120)
    assert "total: 7 sources (7 bags), 34 clouds" in text.stdout


def test_sigterm_to_one_rank_of_torchrun_on_one_machine_stops_both_and_resume_finishes(fleet, tmp_path):
    out = tmp_path / "run"
    cmd = [str(BIN / "torchrun"), "--nproc-per-node", "2", "--master-port", str(_free_port()), str(BIN / "occmae"),
           "pretrain", str(fleet / "robot_1"), "--out", str(out), "--batch-size", "1", "--epochs", "2",
           "--index-cache", str(tmp_path / "cache.json")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.time() + 180
    csv = out / "metrics.csv"
    while time.time() < deadline and not (csv.exists() and len(csv.read_text().splitlines()) > 3):
        time.sleep(0.2)
    ranks = {}
    for pid in Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split():
        env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        rank = next(e for e in env if e.startswith(b"RANK=")).split(b"=")[1]
        ranks[int(rank)] = int(pid)
    os.kill(ranks[1], signal.SIGTERM)  # the rank's own process, not torchrun
    log = proc.communicate(timeout=300)[0]
    assert "interrupted by SIGTERM" in log and "rank 1: stopped by SIGTERM" in log, log[-3000:]
    assert log.count("checkpoint saved to") == 1 and "exitcode  : 75" in log
    assert torch.load(out / "last.pth", weights_only=True)["world_size"] == 2
    res = subprocess.run(cmd[:3] + ["--master-port", str(_free_port())] + cmd[5:] + ["--resume"], capture_output=True,
                         text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert res.returncode == 0 and (out / "final.pth").exists(), res.stdout[-2000:] + res.stderr[-2000:]
