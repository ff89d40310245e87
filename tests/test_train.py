"""Pretraining, evaluation and export: streaming shards, DDP on gloo against one process, exact resume, signals,
atomic and weights-only checkpoints, the OpenPCDet export, and the eval report."""
from __future__ import annotations

import json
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
import torch.multiprocessing as mp

from occmae_core.checkpoint import CheckpointError, load_checkpoint, load_model, save_atomic
from occmae_core.config import preset
from occmae_core.train.dataset import FrameStream, shard_sizes, steps_per_epoch
from occmae_core.train.loop import PretrainOptions, pretrain
from tests.fleet_data import wait_for_steps

OCCMAE = [str(Path(sys.executable).with_name("occmae"))]


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory) -> Path:
    from occmae_core.simulate import write_simulated_bag

    return write_simulated_bag(tmp_path_factory.mktemp("train") / "vlp16", "vlp16", 12, seed=11, progress=False)


@pytest.fixture(scope="module")
def eval_bag(tmp_path_factory) -> Path:
    from occmae_core.simulate import write_simulated_bag

    return write_simulated_bag(tmp_path_factory.mktemp("eval") / "vlp16", "vlp16", 3, seed=12, progress=False)


def params(path: Path) -> dict[str, torch.Tensor]:
    ckpt = load_checkpoint(path)
    names = {n for n, _ in _model_of(ckpt).named_parameters()}
    return {k: v for k, v in ckpt["model"].items() if k in names}


def _model_of(ckpt):
    from occmae_core.config import OccMAEConfig
    from occmae_core.model.occmae import OccupancyMAE

    return OccupancyMAE(OccMAEConfig.from_dict(ckpt["config"]))


# ------------------------------------------------------------------ streaming data
def test_shards_are_disjoint_and_cover_every_frame(small_bag, tmp_path):
    cfg = preset("realtime")
    seen = []
    for k in range(3):
        stream = FrameStream([small_bag], cfg, shard=k, num_shards=3, shuffle_buffer=4, seed=0, epoch=0)
        seen.append([s.index for s in stream])
    flat = sum(seen, [])
    assert sorted(flat) == list(range(12)) and len(set(flat)) == 12
    assert [len(s) for s in seen] == shard_sizes(12, 3) == [4, 4, 4]
    assert all(i % 3 == k for k, s in enumerate(seen) for i in s)
    # shuffled within the shard, differently in another epoch, identically for the same (seed, epoch)
    again = [s.index for s in FrameStream([small_bag], cfg, shard=0, num_shards=3, shuffle_buffer=4, epoch=0)]
    other = [s.index for s in FrameStream([small_bag], cfg, shard=0, num_shards=1, shuffle_buffer=12, epoch=1)]
    assert again == seen[0] and other != list(range(12))
    assert steps_per_epoch(13, 3, 2) == 2


def test_dataloader_workers_split_a_shard(small_bag):
    from torch.utils.data import DataLoader

    from occmae_core.train.dataset import collate

    cfg = preset("realtime")
    stream = FrameStream([small_bag], cfg, shard=1, num_shards=2, shuffle_buffer=2, augment=False)
    got = [s.index for b in DataLoader(stream, batch_size=1, collate_fn=collate, num_workers=2) for s in b]
    assert sorted(got) == [1, 3, 5, 7, 9, 11]


def test_augmentation_is_label_free_and_rigid(small_bag):
    from occmae_core.train.dataset import augment

    pts = torch.randn(100, 4) * 10
    out = augment(pts, np.random.default_rng(0))
    torch.testing.assert_close(out[:, 3], pts[:, 3])
    r0, r1 = torch.linalg.norm(pts[:, :3], dim=1), torch.linalg.norm(out[:, :3], dim=1)
    scale = (r1 / r0).median()
    assert 0.95 <= scale <= 1.05
    torch.testing.assert_close(r1, r0 * scale, rtol=1e-4, atol=1e-4)


# ------------------------------------------------------------------ DDP against one process
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, bag: str, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    pretrain(preset("realtime"), PretrainOptions(sources=[bag], out_dir=Path(out), batch_size=1, epochs=1,
                                                 shuffle_buffer=3, max_steps=3, progress=False, device="cpu"))
    torch.distributed.destroy_process_group()


def test_two_gloo_processes_equal_one_process_with_the_same_global_batch(small_bag, tmp_path):
    port = _free_port()
    mp.spawn(_ddp_worker, args=(2, port, str(small_bag), str(tmp_path / "ddp")), nprocs=2, join=True)
    # one thread on both sides: a float32 sum over millions of voxels changes in the 5th digit with the
    # threads' partition of it, and Adam turns such differences into lr-sized steps for near-zero gradients
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    pretrain(preset("realtime"), PretrainOptions(sources=[str(small_bag)], out_dir=tmp_path / "one", batch_size=1,
                                                 accumulate=2, epochs=1, shuffle_buffer=3, max_steps=3,
                                                 progress=False, device="cpu"))
    torch.set_num_threads(threads)
    a, b = params(tmp_path / "ddp" / "last.pth"), params(tmp_path / "one" / "last.pth")
    init = params_of_init()
    moved = 0
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5, msg=k)
        moved += int(not torch.allclose(a[k], init[k]))
    assert moved > len(a) // 2  # the comparison is between trained weights, not two copies of the init
    assert load_checkpoint(tmp_path / "ddp" / "last.pth")["world_size"] == 2


def params_of_init() -> dict[str, torch.Tensor]:
    from occmae_core.model.occmae import OccupancyMAE

    torch.manual_seed(0)
    m = OccupancyMAE(preset("realtime"))
    return {k: v.detach() for k, v in m.named_parameters()}


# ------------------------------------------------------------------ resume, signals, checkpoints
def test_resume_continues_exactly(small_bag, tmp_path):
    def opts(out, steps, resume=False):
        return PretrainOptions(sources=[str(small_bag)], out_dir=out, batch_size=2, epochs=2, shuffle_buffer=3,
                               max_steps=steps, progress=False, resume=resume, device="cpu")
    cfg = preset("realtime")
    threads = torch.get_num_threads()
    # one thread: a VLP-16's sweeps are too small for torch to split a sum over threads, so a second one would
    # only compete with the other test worker (the threads' order: test_two_runs_of_one_seed_on_two_threads...)
    torch.set_num_threads(1)
    pretrain(cfg, opts(tmp_path / "straight", 5))
    pretrain(cfg, opts(tmp_path / "split", 2))
    first = load_checkpoint(tmp_path / "split" / "last.pth")
    assert (first["epoch"], first["step_in_epoch"], first["global_step"]) == (0, 2, 2)
    pretrain(cfg, opts(tmp_path / "split", 5, resume=True))
    torch.set_num_threads(threads)
    a, b = params(tmp_path / "straight" / "last.pth"), params(tmp_path / "split" / "last.pth")
    for k in a:
        assert torch.equal(a[k], b[k]), k
    rows = (tmp_path / "split" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 5 and rows[0].startswith("global_step,epoch,step,lr")


def test_checkpoints_are_weights_only_and_self_describing(small_bag, tmp_path):
    out = tmp_path / "run"
    path = pretrain(preset("realtime"), PretrainOptions(sources=[str(small_bag)], out_dir=out, batch_size=4,
                                                        epochs=1, progress=False, device="cpu"))
    assert path == out / "final.pth" and (out / "epoch_1.pth").exists() and (out / "config.yaml").exists()
    ckpt = torch.load(out / "last.pth", weights_only=True)
    assert {"model", "optimizer", "scheduler", "rng", "epoch", "step_in_epoch", "config", "versions",
            "spconv_weight_layout"} <= set(ckpt)
    assert ckpt["spconv_weight_layout"] == "KRSC" and ckpt["config"]["name"] == "realtime"
    model, _ = load_model(path)
    assert not model.training and 0.0 < model.config.train.threshold < 1.0  # calibrated at the end of the run
    assert model.config.train.epochs == 1  # what ran, not the preset's 3
    assert model.config.merged({"train": {"threshold": 0.5, "epochs": 3}}) == preset("realtime")
    assert list((out / "tensorboard").glob("events.out.tfevents.*"))


def test_atomic_save_keeps_the_previous_file_when_writing_fails(tmp_path):
    path = tmp_path / "ckpt.pth"
    save_atomic({"a": torch.ones(3)}, path)
    with pytest.raises(Exception):
        save_atomic({"bad": lambda: None}, path)  # cannot be pickled
    assert torch.equal(torch.load(path, weights_only=True)["a"], torch.ones(3))
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pth"]
    path.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(path)


def test_checkpoints_written_before_the_shortcut_load_as_they_were_built(tmp_path):
    """A configuration without the decoder.shortcut / zero_init settings describes the paper's decoder; weights
    that do not fit a configuration give an error naming the file."""
    from occmae_core.checkpoint import model_checkpoint
    from occmae_core.model.occmae import OccupancyMAE

    old = OccupancyMAE(preset("realtime").merged({"decoder": {"shortcut": False, "zero_init": False}}))
    ckpt = model_checkpoint(old)
    for key in ("shortcut", "shortcut_init", "zero_init"):
        del ckpt["config"]["decoder"][key]
    del ckpt["config"]["train"]["shortcut_lr_scale"]
    save_atomic(ckpt, tmp_path / "old.pth")
    model, _ = load_model(tmp_path / "old.pth")
    assert model.shortcut is None and not model.config.decoder.zero_init
    assert all(torch.equal(v, old.state_dict()[k]) for k, v in model.state_dict().items())
    ckpt["config"]["decoder"]["shortcut"] = True
    save_atomic(ckpt, tmp_path / "mismatch.pth")
    with pytest.raises(CheckpointError, match=r"mismatch\.pth: its weights do not fit its configuration"):
        load_model(tmp_path / "mismatch.pth")


def test_sigterm_saves_a_checkpoint_exits_as_interrupted_and_resume_matches_an_uninterrupted_run(small_bag, tmp_path):
    out = tmp_path / "run"
    # one thread, as the suite's workers (the threads' order is test_two_runs_of_one_seed_on_two_threads...'s)
    proc = subprocess.Popen(OCCMAE + ["pretrain", str(small_bag), "--preset", "realtime", "--epochs", "50",
                                      "--batch-size", "1", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    wait_for_steps(out, 2)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 75, stderr[-2000:]  # told from a finished run (0) and from bad input (2)
    assert "interrupted by SIGTERM" in stdout and "Traceback" not in stderr and "checkpoint: " not in stdout
    ckpt = load_checkpoint(out / "last.pth")
    stopped = ckpt["global_step"]
    assert stopped >= 2 and not (out / "final.pth").exists()

    # --resume from there gives the same next losses and weights as a run that was never interrupted
    def opts(folder, resume):
        return PretrainOptions(sources=[str(small_bag)], out_dir=folder, epochs=50, batch_size=1, resume=resume,
                               max_steps=stopped + 2, progress=False, device="cpu")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        pretrain(preset("realtime"), opts(out, True))
        pretrain(preset("realtime"), opts(tmp_path / "straight", False))
    finally:
        torch.set_num_threads(threads)
    import csv

    def rows(folder):  # every column but the wall-clock rate
        with open(folder / "metrics.csv") as f:
            return [{k: v for k, v in r.items() if k != "frames_per_s"} for r in csv.DictReader(f)]
    resumed, straight = rows(out), rows(tmp_path / "straight")
    assert len(straight) == stopped + 2 and resumed[-2:] == straight[-2:]
    assert "loss" in straight[-1] and resumed[-1]["global_step"] == str(stopped + 2)
    a, b = params(out / "last.pth"), params(tmp_path / "straight" / "last.pth")
    assert all(torch.equal(a[k], b[k]) for k in a)


_WRITER = """
import sys, torch
from occmae_core.checkpoint import save_atomic
v = 0
while True:
    save_atomic({"version": torch.tensor(v), "w": torch.full((4_000_000,), float(v))}, sys.argv[1])
    print(v, flush=True)
    v += 1
"""


def test_sigkill_during_checkpoint_writes_leaves_the_previous_one_loadable(tmp_path):
    """SIGKILL at random moments of a loop of 16 MB checkpoint writes: the file always loads whole, with the last
    version reported written or the one after it, never a torn mix; the temporary files killed writes leave behind
    are found and removed."""
    import random

    from occmae_core.checkpoint import remove_stale_temporaries

    path = tmp_path / "last.pth"
    rng = random.Random(0)
    stale_seen = 0
    for trial in range(6):
        proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE, text=True)
        versions = [int(proc.stdout.readline()) for _ in range(2)]
        time.sleep(rng.uniform(0.0, 0.08))
        proc.kill()
        proc.wait()
        rest = proc.stdout.read().split()
        versions += [int(v) for v in rest]
        ckpt = torch.load(path, weights_only=True)
        v = int(ckpt["version"])
        assert v in (versions[-1], versions[-1] + 1), (v, versions[-3:])
        assert torch.all(ckpt["w"] == float(v))
        stale = remove_stale_temporaries(tmp_path)
        stale_seen += bool(stale)
        assert [p.name for p in tmp_path.iterdir()] == ["last.pth"]
    assert stale_seen >= 1  # at least one kill landed in the middle of a write


@pytest.fixture
def small_disk(tmp_path):
    """A 16 MB tmpfs: room for one 10 MB training checkpoint, not for the temporary copy of the next."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here (needs root): {res.stderr.strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_a_full_disk_ends_pretraining_with_a_clear_error_and_the_last_checkpoint_intact(small_bag, small_disk):
    out = small_disk / "run"
    res = subprocess.run(OCCMAE + ["pretrain", str(small_bag), "--preset", "realtime", "--epochs", "2",
                                   "--batch-size", "2", "--checkpoint-every", "1", "--out", str(out)],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 2, res.stderr[-2000:]
    lines = [line for line in res.stderr.splitlines() if "error" in line]
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr[-2000:]
    assert f"cannot write checkpoint {out / 'last.pth'}: No space left on device" in lines[0]
    assert "the previous checkpoint there is intact" in lines[0]
    ckpt = load_checkpoint(out / "last.pth")
    assert ckpt["global_step"] == 1 and all(torch.isfinite(v).all() for v in ckpt["model"].values()
                                            if v.is_floating_point())
    assert not list(out.glob(".*.tmp"))


# ------------------------------------------------------------------ export and eval
@pytest.mark.long
def test_export_loads_every_backbone_key_into_voxelbackbone8x(small_bag, tmp_path):
    from occmae_core.model.encoder import VoxelBackBone8x

    run = tmp_path / "run"
    pretrain(preset("realtime"), PretrainOptions(sources=[str(small_bag)], out_dir=run, batch_size=4, epochs=1,
                                                 progress=False, device="cpu"))
    out = tmp_path / "pcdet.pth"
    res = subprocess.run(OCCMAE + ["export", str(run / "final.pth"), "--openpcdet", str(out)], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "loads 72 of 72 backbone keys" in res.stdout
    exported = torch.load(out, weights_only=True)
    assert set(exported) == {"model_state", "epoch", "version"}
    # what OpenPCDet's load_params_from_file does: copy keys whose name and shape match, skip the rest
    detector = VoxelBackBone8x(4, preset("realtime").voxel.sparse_shape)
    target = detector.state_dict()
    updated = {}
    for key, val in exported["model_state"].items():
        k = key[len("backbone_3d."):]
        if k in target and target[k].shape == val.shape:
            updated[k] = val
    assert len(updated) == len(target) == 72
    detector.load_state_dict(updated, strict=True)
    trained = load_checkpoint(run / "final.pth")["model"]
    torch.testing.assert_close(detector.state_dict()["conv_input.0.weight"], trained["encoder.conv_input.0.weight"])

    res = subprocess.run(OCCMAE + ["export", str(run / "final.pth"), "--openpcdet", str(tmp_path / "x.pth"),
                                   "--num-point-features", "5"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "trained on 4 point features" in res.stderr and "--force" in res.stderr
    res = subprocess.run(OCCMAE + ["export", str(run / "final.pth"), "--openpcdet", str(tmp_path / "x.pth"),
                                   "--num-point-features", "5", "--force"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "backbone_3d.conv_input.0.weight" in res.stdout and "SHAPE MISMATCH" in res.stdout
    assert "loads 71 of 72" in res.stdout


@pytest.mark.long
def test_eval_writes_json_and_pictures(small_bag, eval_bag, tmp_path):
    run = tmp_path / "run"
    pretrain(preset("realtime"), PretrainOptions(sources=[str(small_bag)], out_dir=run, batch_size=4, epochs=1,
                                                 progress=False, device="cpu"))
    res = subprocess.run(OCCMAE + ["eval", str(run / "final.pth"), str(eval_bag), "--json", str(tmp_path / "e.json"),
                                   "--png", str(tmp_path / "png")], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    # the two dependency notices of every run are filtered where occmae calls spconv; nothing else is hidden
    assert "is_fx_tracing" not in res.stderr and "non-tuple sequence" not in res.stderr, res.stderr[-2000:]
    data = json.loads((tmp_path / "e.json").read_text())
    from occmae_core import __version__

    meta = {k: data.pop(k) for k in ("checkpoint", "sources", "frames", "threshold", "preset", "occmae_version")}
    ckpt = load_checkpoint(run / "final.pth")
    assert meta == {"checkpoint": str(run / "final.pth"), "sources": [str(eval_bag)], "frames": 3,
                    "threshold": ckpt["config"]["train"]["threshold"], "preset": "realtime",
                    "occmae_version": __version__}
    assert set(data) == {"model", "untrained", "dilation", "true_occupancy", "damaged"}  # simulated: the true scene
    assert data.pop("damaged") == []  # a whole bag: nothing salvaged or skipped
    truth = data.pop("true_occupancy")
    assert set(truth) == {"model", "untrained", "dilation"}
    # the scene holds far more than the sensor saw, and all that was masked is in it
    assert truth["dilation"]["overall"]["positives"] > 3 * data["dilation"]["overall"]["positives"]
    for block in data.values():
        assert set(block["bands"]) == {"0-30", "30-50", "50-inf"}
        for m in [block["overall"], *block["bands"].values()]:
            assert {"precision", "recall", "f1", "ap"} <= set(m) and all(0 <= m[k] <= 1 for k in ("precision", "f1", "ap"))
    d = data["dilation"]["overall"]
    assert d["recall"] > 0.3 and d["precision"] > 0.05  # a real, non-trivial baseline
    assert data["model"]["overall"]["positives"] == d["positives"] > 1000
    pngs = sorted((tmp_path / "png").glob("*.png"))
    assert len(pngs) == 3
    from PIL import Image

    img = Image.open(pngs[0])
    assert img.width > 4 * 256 and img.height > 256


def test_eval_names_missing_point_features(tmp_path, small_bag):
    from pypcd4 import PointCloud

    run = tmp_path / "run"
    pretrain(preset("realtime"), PretrainOptions(sources=[str(small_bag)], out_dir=run, batch_size=4, epochs=1,
                                                 progress=False, device="cpu", recalibrate_frames=0))
    PointCloud.from_xyz_points(np.random.rand(100, 3).astype(np.float32)).save(tmp_path / "xyz.pcd")
    res = subprocess.run(OCCMAE + ["eval", str(run / "final.pth"), str(tmp_path / "xyz.pcd")], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2
    assert "expects 4 point features (x, y, z, intensity); this source gives 3 (x, y, z)" in res.stderr


#: KITTI odometry drives for pretraining, and (drive, scan) of the drives held out of every pretraining run here.
TRAIN_DRIVES = ("00", "01", "03")
HELD_OUT_SCANS = (("02", "000000"), ("04", "000005"))


@pytest.mark.long
def test_acceptance_realtime_3_epochs_on_real_kitti(realdata, tmp_path):
    """The acceptance run: 3 epochs of the realtime preset on 36 real scans (the 6 KITTI object scans and KITTI
    odometry drives 00, 01 and 03), evaluated on scans of two drives that training never saw (odometry 02 and
    04); the pretrained model must be ahead of the untrained one and of the dilation baseline in masked F1 and
    AP, overall and in every band with voxels. (The earlier held-out sequence scan 000005 followed training scan
    000004 and shared 42 % of its voxels; 10 training scans, measured on the unseen drives, fall behind dilation.)"""
    train = tmp_path / "train"
    train.mkdir()
    for f in sorted((realdata / "kitti_object").glob("*.bin")):
        (train / f"object_{f.name}").symlink_to(f)
    for s in TRAIN_DRIVES:
        (train / f"drive_{s}").symlink_to(realdata / "kitti_odometry" / "sequences" / s)
    held = [str(realdata / f"kitti_odometry/sequences/{s}/velodyne/{i}.bin") for s, i in HELD_OUT_SCANS]
    run = tmp_path / "run"
    res = subprocess.run(OCCMAE + ["pretrain", str(train), "--preset", "realtime", "--epochs", "3", "--batch-size",
                                   "1", "--out", str(run)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    res = subprocess.run(OCCMAE + ["eval", str(run / "final.pth"), *held, "--json", str(tmp_path / "e.json")],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    print(res.stdout)
    data = json.loads((tmp_path / "e.json").read_text())
    blocks = [("overall", data["model"]["overall"], data["untrained"]["overall"], data["dilation"]["overall"])]
    blocks += [(band, m, data["untrained"]["bands"][band], data["dilation"]["bands"][band])
               for band, m in data["model"]["bands"].items() if m["positives"] > 0]
    assert len(blocks) == 4  # the held-out scans have masked voxels in every band
    for name, model, untrained, dilation in blocks:
        for metric in ("f1", "ap"):
            assert model[metric] > max(untrained[metric], dilation[metric]), (name, metric, model, untrained,
                                                                              dilation)


def test_multi_frame_targets_move_previous_frames_into_the_current_one(small_bag, tmp_path):
    from occmae_core.simulate import Simulation
    from occmae_core.sources import iter_frames

    cfg = preset("realtime").merged({"loss": {"target_frames": 3}})
    samples = {s.index: s for s in FrameStream([small_bag], cfg, shard=1, num_shards=2, augment=False)}
    assert sorted(samples) == [1, 3, 5, 7, 9, 11]
    frames = list(iter_frames([small_bag]))
    sim = Simulation("vlp16", 11)
    for i in (1, 5):
        # frame i's target holds frames i-1 and i-2 (i = 1: only frame 0), moved by the ego motion
        prev = [j for j in (i - 2, i - 1) if j >= 0]
        want = np.concatenate([frames[j].xyz + (sim.sensor_pose(j)[:3, 3] - sim.sensor_pose(i)[:3, 3])
                               for j in prev]).astype(np.float32)
        np.testing.assert_allclose(samples[i].target.numpy(), want, atol=1e-4)
    # the fused target has more occupied voxels than the frame alone, and pretraining runs with it
    from occmae_core.model.occmae import OccupancyMAE

    torch.manual_seed(0)
    model = OccupancyMAE(cfg)
    s = samples[5]
    single = model([s.points], torch.Generator().manual_seed(0))
    fused = model([s.points], torch.Generator().manual_seed(0), [s.target])
    assert fused.target.sum() > 1.3 * single.target.sum()
    path = pretrain(cfg, PretrainOptions(sources=[str(small_bag)], out_dir=tmp_path / "run", batch_size=2, epochs=1,
                                         max_steps=2, progress=False, device="cpu"))
    assert load_checkpoint(path)["config"]["loss"]["target_frames"] == 3


def test_multi_frame_targets_need_poses(tmp_path):
    from occmae_core.pointcloud2 import VELODYNE_DTYPE, encode
    from occmae_core.sources.writer import BagWriter

    with BagWriter(tmp_path / "noposes") as w:
        for i in range(3):
            w.write_cloud("/points", encode(np.zeros(10, VELODYNE_DTYPE)), i * 100_000_000 + 1, "lidar")
    cfg = preset("realtime").merged({"loss": {"target_frames": 2}})
    with pytest.raises(ValueError, match="target_frames is 2 but the bag has no poses"):
        list(FrameStream([tmp_path / "noposes"], cfg))


def test_augmentation_draws_flips_rotations_and_scales_over_the_documented_ranges():
    """Each draw, recovered from the points by least squares, is s R(a) F with F a flip of y or not, a rotation
    a in [-45, 45] degrees and s in [0.95, 1.05], applied to x, y and (scale only) z; over 200 draws the ranges are
    covered and about half flip."""
    from occmae_core.train.dataset import augment

    rng = np.random.default_rng(1)
    pts = torch.tensor([[10.0, 0.0, 1.0, 0.3], [0.0, 5.0, -2.0, 0.6], [3.0, -4.0, 0.5, 0.9], [-7.0, 2.0, 0.0, 0.1]])
    angles, scales, flips = [], [], 0
    for _ in range(200):
        out = augment(pts, rng).double()
        a, *_ = np.linalg.lstsq(pts[:, :2].double().numpy(), out[:, :2].numpy(), rcond=None)  # out = in @ a
        m = a.T
        s = math.sqrt(abs(np.linalg.det(m)))
        np.testing.assert_allclose(m @ m.T, s * s * np.eye(2), atol=1e-6)  # a similarity: no shear
        np.testing.assert_allclose(out[:, 2].numpy(), s * pts[:, 2].double().numpy(), atol=1e-5)
        np.testing.assert_allclose(out[:, 3].numpy(), pts[:, 3].double().numpy())
        flipped = np.linalg.det(m) < 0
        flips += flipped
        r = m @ np.diag([1.0, -1.0]) if flipped else m  # undo the flip of y, applied first
        angles.append(math.degrees(math.atan2(r[1, 0], r[0, 0])))
        scales.append(s)
    assert -45.0 <= min(angles) < -35.0 and 35.0 < max(angles) <= 45.0
    assert 0.95 <= min(scales) < 0.96 and 1.04 < max(scales) <= 1.05
    assert 70 <= flips <= 130


def test_a_run_records_the_options_it_ran_with_and_trains_the_last_partial_batch(sim_bag, tmp_path):
    """5 frames at batch 4: two steps (4 + 1 frames), and config.yaml and the checkpoint say epochs 1, batch 4
    (the preset says 3 and 4), so the run can be repeated from what it wrote."""
    import csv

    import yaml

    from occmae_core.train.dataset import frames_left_out

    assert steps_per_epoch(5, 1, 4) == 2 and frames_left_out(5, 1, 4) == 0
    assert steps_per_epoch(13, 3, 2) == 2 and frames_left_out(13, 3, 2) == 1  # shards of 5, 4, 4 frames
    run = tmp_path / "run"
    res = subprocess.run(OCCMAE + ["pretrain", str(sim_bag), "--preset", "realtime", "--epochs", "1", "--batch-size",
                                   "4", "--out", str(run)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert [int(r["frames"]) for r in rows] == [4, 1]
    written = yaml.safe_load((run / "config.yaml").read_text())
    assert (written["train"]["epochs"], written["train"]["batch_size"]) == (1, 4)
    assert preset("realtime").train.epochs == 3  # so the file does not merely repeat the preset
    ckpt = load_checkpoint(run / "final.pth")
    assert (ckpt["config"]["train"]["epochs"], ckpt["config"]["train"]["batch_size"]) == (1, 4)


def test_carving_starts_at_the_nearest_band_from_which_it_raises_every_band_beyond():
    from occmae_core.train.online import choose_carve_beyond

    kept = [0.70, 0.50, 0.46]  # IoU per band 0-30, 30-50, > 50 m without carving
    assert choose_carve_beyond(kept, [0.65, 0.49, 0.48]) == 50.0  # raises only the far band
    assert choose_carve_beyond(kept, [0.65, 0.50, 0.48]) == 50.0  # no gain at 30-50 m is no reason to start there
    assert choose_carve_beyond(kept, [0.60, 0.52, 0.48]) == 30.0
    assert choose_carve_beyond(kept, [0.71, 0.52, 0.48]) == 0.0
    assert choose_carve_beyond(kept, [0.71, 0.52, 0.45]) is None  # harms the far band: never, though it helps nearer
    assert choose_carve_beyond(kept, [0.71, 0.49, 0.48]) == 50.0  # a band it harms stops it from starting nearer


@pytest.mark.long
def test_online_stage_and_eval_online_on_a_simulated_drive(sim_bag, tmp_path):
    """pretrain -> train-online -> eval --online on a simulated drive with /tf: the JSON has the issue's layout,
    the node's default threshold becomes the online one, and the pictures are written."""
    run = tmp_path / "run"
    pretrain(preset("realtime"), PretrainOptions(sources=[str(sim_bag)], out_dir=run, batch_size=2, epochs=1,
                                                 progress=False, device="cpu"))
    res = subprocess.run(OCCMAE + ["train-online", str(run / "final.pth"), str(sim_bag), "--out", str(tmp_path / "on"),
                                   "--epochs", "1", "--window", "1"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    ckpt = load_checkpoint(tmp_path / "on" / "online.pth")
    thr = ckpt["config"]["train"]["online_threshold"]
    assert 0.0 < thr < 1.0 and ckpt["online"]["window"] == 1 and ckpt["online"]["frames"] == 5
    model, _ = load_model(tmp_path / "on" / "online.pth")
    assert model.config.train.node_threshold == thr != model.config.train.threshold
    carve = ckpt["config"]["train"]["online_carve_beyond"]  # chosen on the training drive: a band edge or never
    assert carve in (None, 0.0, 30.0, 50.0)
    assert model.config.train.node_carve_beyond == (math.inf if carve is None else carve)
    out = tmp_path / "e.json"
    res = subprocess.run(OCCMAE + ["eval", "--online", str(tmp_path / "on" / "online.pth"), str(sim_bag), "--window",
                                   "1", "--json", str(out), "--png", str(tmp_path / "png")],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    data = json.loads(out.read_text())
    assert data["threshold"] == thr and data["frames"] == 5 and data["sources"] == [str(sim_bag)]
    assert data["carve_beyond"] == carve  # the node's default, as JSON writes it (no infinity)
    assert data["checkpoint"] == str(tmp_path / "on" / "online.pth") and 0.0 <= data["ece"] <= 1.0
    for method in ("model", "input", "dilation"):
        block = data[method]
        assert {"precision", "recall", "f1", "iou", "count_ratio"} <= set(block["overall"])
        assert set(block["bands"]) == {"0-30", "30-50", "50-inf"}
    # the input's own voxels are occupied in the truth by definition: its precision is 1 wherever it has voxels
    assert data["input"]["overall"]["precision"] == 1.0
    # dilation publishes more than the input, the input less than the truth
    assert data["dilation"]["overall"]["count_ratio"] > 1.0 > data["input"]["overall"]["count_ratio"]
    # a simulated drive: also judged against the scene's true occupancy, which holds more than any sweep saw
    scene = data["true_scene"]
    assert scene["input"]["overall"]["true_voxels"] > 2 * data["input"]["overall"]["true_voxels"]
    assert scene["input"]["overall"]["precision"] > 0.8  # returns lie on the true surfaces
    assert sorted(p.name for p in (tmp_path / "png").glob("*.png"))[-1] == "reliability.png"
    assert len(list((tmp_path / "png").glob("frame_*.png"))) == 5


class _RunsCode:
    """A pickle that would run a shell command if loaded with weights_only=False."""

    def __reduce__(self):
        return (os.system, ("echo this should never run",))


def test_a_crafted_checkpoint_is_refused_with_occmaes_own_message(tmp_path):
    path = tmp_path / "crafted.pth"
    torch.save({"format": 1, "model": _RunsCode()}, path)
    with pytest.raises(CheckpointError) as err:
        load_model(path)
    text = str(err.value)
    assert "crafted.pth" in text and "system" in text and "never runs code" in text
    assert "weights_only" not in text and "trusted source" not in text  # never torch's advice to disable the check
    res = subprocess.run(OCCMAE + ["export", str(path), "--openpcdet", str(tmp_path / "x.pth")], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2 and "never runs code" in res.stderr and "weights_only" not in res.stderr


def test_yaml_configs_load_safely_and_name_unknown_keys_and_wrong_types(tmp_path):
    from occmae_core.config import ConfigError, OccMAEConfig

    cases = {"train:\n  epochs: three\n": r"'train.epochs' must be int; got 'three'",
             "voxel:\n  voxel_size: [0.4, 0.4]\n": r"'voxel.voxel_size' must be tuple\[float, float, float\]",
             "loss:\n  alpah: 0.3\n": r"unknown configuration key 'loss.alpah'",
             "masking:\n  ratios: [0.9, high, 0.5]\n": r"'masking.ratios' must be tuple\[float, \.\.\.\]",
             "decoder: !!python/object/apply:os.system ['echo no']\n": r"not valid YAML"}
    for text, message in cases.items():
        path = tmp_path / "c.yaml"
        path.write_text(text)
        with pytest.raises(ConfigError, match=message):
            OccMAEConfig.from_yaml(path)


@pytest.mark.long
def test_a_nan_loss_stops_naming_the_step_and_frame_or_is_skipped(tmp_path):
    """A diverging run (learning rate 1e8) reaches a non-finite loss within a few steps: it stops naming the step
    and frames with the last good weights saved, or with --on-nan skip leaves those steps out and still ends; a
    scan with a NaN intensity is cleaned at the source instead (the point dropped, with a warning)."""
    import re

    rng = np.random.default_rng(0)
    src = tmp_path / "scans"
    src.mkdir()
    for i in range(6):
        pts = np.c_[rng.uniform(-30, 30, (3000, 2)), rng.uniform(-2, 1, 3000), rng.uniform(0, 1, 3000)]
        if i == 2:
            pts[17, 3] = np.nan
        pts.astype(np.float32).tofile(src / f"{i:06d}.bin")
    (tmp_path / "diverge.yaml").write_text("train:\n  lr: 1.0e+8\n")
    args = ["pretrain", str(src), "--epochs", "1", "--batch-size", "1", "--no-augment", "--config",
            str(tmp_path / "diverge.yaml")]
    res = subprocess.run(OCCMAE + args + ["--out", str(tmp_path / "stop")], capture_output=True, text=True, timeout=600)
    assert res.returncode == 2, res.stderr[-2000:]
    found = re.search(r"non-finite loss (nan|inf) at epoch 1, step (\d) \(global step \d\), frames \S+\.bin",
                      res.stderr)
    assert found, res.stderr[-2000:]
    saved = load_checkpoint(tmp_path / "stop" / "last.pth")
    assert saved["step_in_epoch"] == int(found.group(2)) - 1
    res = subprocess.run(OCCMAE + args + ["--on-nan", "skip", "--out", str(tmp_path / "skip")], capture_output=True,
                         text=True, timeout=600)
    assert re.search(r"skipped \d step\(s\) with a non-finite loss", res.stdout), res.stdout[-2000:] + res.stderr[-2000:]
    # the skipping run reads every frame (the corpus is shuffled: the stopping run may end before the NaN one)
    assert "000002.bin[2]: 1 points with a non-finite intensity dropped" in res.stderr


@pytest.mark.long
def test_two_runs_of_one_seed_on_two_threads_train_the_same_weights(tmp_path):
    """The backward of indexing sums in thread order on the CPU unless the run's kernels are deterministic; it
    shows on full 64-beam sweeps (a VLP-16's are too small for torch to split the sum over threads)."""
    from occmae_core.simulate import write_simulated_bag

    bag = write_simulated_bag(tmp_path / "hdl64", "hdl64", 6, seed=8, progress=False)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        for run in ("a", "b"):
            pretrain(preset("realtime"), PretrainOptions(sources=[str(bag)], out_dir=tmp_path / run, batch_size=2,
                                                         epochs=1, progress=False, device="cpu"))
    finally:
        torch.set_num_threads(threads)
    a, b = params(tmp_path / "a" / "final.pth"), params(tmp_path / "b" / "final.pth")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.are_deterministic_algorithms_enabled()  # the caller's setting is back
