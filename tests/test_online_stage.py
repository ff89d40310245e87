"""The online stage at a fleet's scale: samples built once on disk, near-duplicates left out, calibration one
frame at a time, and a stopped run resumed to the weights of an unbroken one."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from occmae_core.config import preset
from occmae_core.sources import frames_by_drive
from occmae_core.sources.dedup import DedupParams, keep_by_pose
from occmae_core.train.online_store import SampleSettings, build_store, store_summary
from occmae_core.truth import fused_truth

OCCMAE = [str(Path(sys.executable).with_name("occmae"))]


@pytest.fixture(scope="module")
def stop_bag(tmp_path_factory) -> Path:
    """12 sweeps of a VLP-16 at 6 m/s that brakes hard to stand still from 0.5 s to 0.9 s (2.1 m in)."""
    from occmae_core.simulate import Drive, write_simulated_bag

    return write_simulated_bag(tmp_path_factory.mktemp("stop") / "vlp16", "vlp16", 12, seed=21, progress=False,
                               drive=Drive(6.0, stop_at_s=0.5, stop_for_s=0.4, brake_mps2=20.0,
                                           accel_mps2=20.0))


@pytest.fixture(scope="module")
def drive_bag(tmp_path_factory) -> Path:
    from occmae_core.simulate import write_simulated_bag

    return write_simulated_bag(tmp_path_factory.mktemp("drive") / "hdl32", "hdl32", 6, seed=22, progress=False)


def bundled() -> str:
    from occmae_ros.occupancy_node import default_checkpoint

    return default_checkpoint()


def test_standing_frames_are_left_out_of_the_samples_but_still_make_the_truth(stop_bag, tmp_path):
    config = preset("realtime")
    settings = SampleSettings(5, 2, "sweeps", "given", None, DedupParams())
    store = build_store(tmp_path / "samples", [str(stop_bag)], config, settings, progress=False)
    frames = frames_by_drive([str(stop_bag)], None, list(config.features.extra), "given", set())[str(stop_bag)]
    kept = keep_by_pose([f.pose for f in frames], DedupParams())
    assert 5 <= len(kept) <= 8 and len(store) == len(kept)  # 12 sweeps, 5 of them standing
    assert store_summary(tmp_path / "samples") == {"drives": 1, "frames": 12, "kept": len(kept),
                                                   "skipped_duplicates": 12 - len(kept)}
    for i in (0, len(kept) // 2, len(kept) - 1):
        points, truth, origin = store[i]
        t = kept[i]
        assert origin == str(frames[t].origin)
        want = fused_truth(frames, t, config.voxel, 5, 2)  # every sweep of the window, the standing ones too
        assert torch.equal(truth.occupied, want.occupied) and torch.equal(truth.free, want.free)
        assert truth.sweeps == want.sweeps and points.shape[0] == len(frames[t].points)
    every = build_store(tmp_path / "every", [str(stop_bag)], config,
                        SampleSettings(5, 2, "sweeps", "given", None, DedupParams(enabled=False)), progress=False)
    assert len(every) == 12


def test_finished_drives_are_kept_and_other_settings_rebuild(stop_bag, drive_bag, tmp_path):
    config = preset("realtime")
    settings = SampleSettings(2, 2, "sweeps", "given", None, DedupParams())
    folder = tmp_path / "samples"
    first = build_store(folder, [str(stop_bag), str(drive_bag)], config, settings, workers=2, progress=False)
    assert first[0][1].sweeps == 3  # frames 0..2: a window of 2
    files = sorted(folder.rglob("*.npz"))
    stamps = [f.stat().st_mtime_ns for f in files]
    again = build_store(folder, [str(stop_bag), str(drive_bag)], config, settings, progress=False)
    assert [f.stat().st_mtime_ns for f in files] == stamps and len(again) == len(first)
    assert [again[i][2] for i in range(len(again))] == [first[i][2] for i in range(len(first))]
    # a drive cut short (not in the index yet) is built again; the other stays
    index = json.loads((folder / "index.json").read_text())
    del index["drives"][str(drive_bag)]
    (folder / "index.json").write_text(json.dumps(index))
    build_store(folder, [str(stop_bag), str(drive_bag)], config, settings, progress=False)
    assert files[0].stat().st_mtime_ns == stamps[0]
    assert files[-1].stat().st_mtime_ns != stamps[-1]
    wider = build_store(folder, [str(stop_bag)], config, SampleSettings(5, 2, "sweeps", "given", None,
                                                                         DedupParams()), progress=False)
    assert json.loads((folder / "index.json").read_text())["settings"]["window"] == 5
    assert not (folder / "00001").exists() and wider[0][1].sweeps == 6


def test_the_threshold_chosen_one_frame_at_a_time_is_the_pooled_one(drive_bag, tmp_path):
    from occmae_core.checkpoint import load_model
    from occmae_core.evaluation.online import best_iou_threshold
    from occmae_core.online import OnlinePredictor
    from occmae_core.train.online import _calibration_subset, iou_optimal_threshold

    model, _ = load_model(bundled())
    store = build_store(tmp_path / "samples", [str(drive_bag)], model.config,
                        SampleSettings(2, 2, "sweeps", "given", None, DedupParams()), progress=False)
    predictor = OnlinePredictor(model)
    probs = [torch.sigmoid(predictor.occupancy_logits(store[i][0].numpy())) for i in range(len(store))]
    pooled = best_iou_threshold(probs, [store[i][1] for i in range(len(store))])
    assert iou_optimal_threshold(model, store, list(range(len(store)))) == pooled
    some = _calibration_subset(100, 7, seed=3)
    assert len(some) == 7 == len(set(some)) and some == sorted(some) and some == _calibration_subset(100, 7, 3)
    assert _calibration_subset(5, 7, 3) == [0, 1, 2, 3, 4]


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)["model"]


@pytest.mark.long
def test_a_stopped_online_stage_resumes_to_the_weights_of_an_unbroken_run_on_two_threads(stop_bag, drive_bag,
                                                                                          tmp_path):
    epochs = 2
    args = [bundled(), str(stop_bag), str(drive_bag), "--epochs", str(epochs), "--window", "2", "--seed", "4",
            "--dropout", "0.2", "--carve-beyond", "inf", "--checkpoint-every", "3", "--workers", "1"]
    env = {**os.environ, "OMP_NUM_THREADS": "2"}  # thread order must not matter: deterministic kernels
    straight = subprocess.run(OCCMAE + ["train-online", *args, "--out", str(tmp_path / "straight")], env=env,
                              capture_output=True, text=True, timeout=300)
    assert straight.returncode == 0, straight.stderr[-2000:]
    out = tmp_path / "split"
    proc = subprocess.Popen(OCCMAE + ["train-online", *args, "--out", str(out)], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 240
    while not (out / "last_online.pth").exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 75, stderr[-2000:]
    assert "interrupted by SIGINT at step" in stdout and not (out / "online.pth").exists()
    stopped = torch.load(out / "last_online.pth", weights_only=True)["step"]
    samples = json.loads((out / "samples" / "index.json").read_text())["drives"]
    total = epochs * sum(len(d["samples"]) for d in samples.values())
    assert 0 < stopped < total
    stamp = (out / "samples" / "index.json").stat().st_mtime_ns
    resumed = subprocess.run(OCCMAE + ["train-online", *args, "--out", str(out), "--resume"], env=env,
                             capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert (out / "samples" / "index.json").stat().st_mtime_ns == stamp  # the truth was not built again
    a, b = _weights(tmp_path / "straight" / "online.pth"), _weights(out / "online.pth")
    assert all(torch.equal(a[k], b[k]) for k in a)
    init = _weights(Path(bundled()))
    assert not torch.equal(a["shortcut.weight"], init["shortcut.weight"])  # it trained
    meta = torch.load(out / "online.pth", weights_only=True)["online"]
    kept = total // epochs
    assert meta["frames"] == kept and meta["frames_read"] == 18 and meta["skipped_duplicates"] == 18 - kept


def test_resume_with_other_arguments_or_nothing_to_resume_names_what_differs(drive_bag, tmp_path):
    from occmae_core.train.online import train_online

    with pytest.raises(ValueError, match="last_online.pth does not exist"):
        train_online(bundled(), [str(drive_bag)], tmp_path / "run", epochs=1, window=1, resume=True, progress=False)
    train_online(bundled(), [str(drive_bag)], tmp_path / "run", epochs=1, window=1, carve_beyond=np.inf,
                 progress=False)
    with pytest.raises(ValueError, match=r"written with lr=0\.001, this run has 0\.002"):
        train_online(bundled(), [str(drive_bag)], tmp_path / "run", epochs=1, window=1, lr=2e-3,
                     carve_beyond=np.inf, resume=True, progress=False)


@pytest.mark.long
def test_the_bundled_recipe_stopped_in_pretraining_and_run_again_continues_from_its_checkpoint(tmp_path):
    """scripts/train_default_checkpoint.sh itself on a tiny fleet (2 drives of 8 sweeps, motorway and urban): SIGINT
    to its process group during the masked stage, then the same command again. What this adds to the stages' own
    resume tests (test_train, test_online_stage: the same weights as an unbroken run) is the script's control
    flow: it passes --resume to the stage that stopped, keeps the simulated fleet, and ends with the checkpoint."""
    from tests.conftest import ROOT

    script = str(ROOT / "scripts" / "train_default_checkpoint.sh")
    env = {**os.environ, "DRIVES": "2", "FRAMES": "8", "SEED": "4"}  # one thread: the other test worker is timed
    work = tmp_path / "b"
    cmd = [script, str(tmp_path / "split.pth")]
    proc = subprocess.Popen(cmd, env={**env, "OCCMAE_WORK": str(work)}, start_new_session=True, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    run = work / "drives_2_seed_4_frames_8" / "run"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        metrics = run / "metrics.csv"
        if metrics.exists() and len(metrics.read_text().splitlines()) >= 3:  # two steps done
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 75, (proc.returncode, stdout[-2000:], stderr[-3000:])
    assert (run / "last.pth").exists() and not (run / "final.pth").exists()
    stopped = torch.load(run / "last.pth", weights_only=True)["global_step"]
    fleet = run.parent / "fleet"
    bags = {p: p.stat().st_mtime_ns for p in fleet.rglob("drive_*/*") if p.is_file()}
    listing = (fleet / "fleet.json").read_text()
    again = subprocess.run(cmd, env={**env, "OCCMAE_WORK": str(work)}, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    # it went on from the step it stopped at, in the same run folder, with the same simulated drives
    assert 0 < stopped < 8 and f" {stopped}/8 [" in again.stderr and " 0/8 [" not in again.stderr
    assert len(bags) == 4 and {p: p.stat().st_mtime_ns for p in fleet.rglob("drive_*/*") if p.is_file()} == bags
    assert (fleet / "fleet.json").read_text() == listing
    pretrained = torch.load(run / "final.pth", weights_only=True)
    assert pretrained["global_step"] == 8
    # the online stage started from the finished pretraining and the script copied its result
    online = work / "drives_2_seed_4_frames_8" / "online" / "online.pth"
    a, b = _weights(online), _weights(tmp_path / "split.pth")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["shortcut.weight"], pretrained["model"]["shortcut.weight"])
    fleet_json = json.loads((fleet / "fleet.json").read_text())["drives"]
    assert [d["sensor"] for d in fleet_json] == ["hdl32", "hdl64"] and len({d["seed"] for d in fleet_json}) == 2
