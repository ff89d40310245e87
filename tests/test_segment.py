"""3D semantic segmentation on the pretrained backbone: the learning map, voxel votes in metres, the scores by
hand, the network's voxels, training (init, freeze, exact resume) and `occmae segment eval` on real labels."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from occmae_core.config import preset
from occmae_core.segmentation import (CLASSES, IGNORE, SegmentationNet, confusion, point_voxel_index, scores,
                                      training_labels, voxel_labels)
from occmae_core.voxelize import Voxelizer

ROOT = Path(__file__).resolve().parents[1]
BUNDLED = ROOT / "occmae_ros/checkpoints/realtime_sim.pth"


def test_the_learning_map_folds_moving_classes_and_drops_instances():
    car, road = CLASSES.index("car"), CLASSES.index("road")
    raw = np.array([10 | (7 << 16), 252, 60, 52, 1000, 40 | (3 << 16), 0, 259], np.uint32)
    assert training_labels(raw).tolist() == [car, car, road, IGNORE, IGNORE, road, IGNORE,
                                             CLASSES.index("other-vehicle")]


def test_voxel_labels_are_the_majority_of_their_points_in_metres():
    """realtime grid: origin (-51.2, -51.2, -5) m, voxels 0.4 x 0.4 x 0.2 m. (10.1, 2.1, 0.05) lies in voxel
    x 153, y 133, z 25; (-3.3, 7.9, -1.0) in x 119, y 147, z 20; (60, 0, 0) is outside."""
    cfg = preset("realtime")
    car, road = CLASSES.index("car"), CLASSES.index("road")
    pts = torch.tensor([[10.1, 2.1, 0.05, 0], [10.15, 2.15, 0.1, 0], [10.3, 2.3, 0.15, 0],  # car, car, road
                        [-3.3, 7.9, -1.0, 0], [-3.25, 7.95, -0.95, 0],                      # road, ignored
                        [2.1, 10.1, 0.05, 0],                                               # transposed: ignored
                        [60.0, 0.0, 0.0, 0]], dtype=torch.float32)
    labels = torch.tensor([car, car, road, road, IGNORE, IGNORE, car])
    vox = Voxelizer(cfg.voxel, 4)([pts], training=False)
    rows = point_voxel_index(pts, vox.coords, cfg.voxel)
    assert rows[-1] == -1 and (rows[:-1] >= 0).all()
    zyx = vox.coords[rows[:-1], 1:].tolist()
    assert zyx[0] == zyx[1] == zyx[2] == [25, 133, 153] and zyx[3] == zyx[4] == [20, 147, 119]
    assert zyx[5] == [25, 153, 133]
    got = voxel_labels(rows, labels, len(vox.coords))
    assert got[rows[0]] == car and got[rows[3]] == road and got[rows[5]] == IGNORE


def test_scores_by_hand():
    car, road, pole = (CLASSES.index(c) for c in ("car", "road", "pole"))
    truth = torch.tensor([car, car, car, road, road, IGNORE])
    pred = torch.tensor([car, car, road, road, pole, car])
    s = scores(confusion(pred, truth))
    # car: tp 2, fn 1, fp 0 -> 2/3; road: tp 1, fn 1, fp 1 -> 1/3; pole has no labelled point: absent, not in the mean
    assert s["per_class"] == pytest.approx({"car": 2 / 3, "road": 1 / 3})
    assert s["miou"] == pytest.approx(0.5) and s["accuracy"] == pytest.approx(3 / 5)
    assert "pole" in s["absent"] and "car" not in s["absent"] and len(s["absent"]) == len(CLASSES) - 2


def test_the_decoder_gives_one_row_per_input_voxel():
    cfg = preset("realtime")
    rng = np.random.default_rng(0)
    pts = torch.from_numpy(np.c_[rng.uniform(-20, 30, (3000, 2)), rng.uniform(-2, 1, 3000),
                                 rng.uniform(0, 1, 3000)].astype(np.float32))
    vox = Voxelizer(cfg.voxel, 4)([pts, pts[:1000]], training=False)
    net = SegmentationNet(cfg).eval()
    out = net(vox.features, vox.coords, 2)
    assert out.shape == (len(vox.coords), len(CLASSES))
    # each voxel's logits depend on its own neighbourhood: the first sample's voxels alone give the same rows
    first = vox.coords[:, 0] == 0
    alone = net(vox.features[first], vox.coords[first], 1)
    torch.testing.assert_close(alone, out[first], rtol=1e-4, atol=1e-4)


def _drive(realdata: Path, name: str) -> str:
    return str(realdata / "kitti_odometry/sequences" / name)


@pytest.fixture
def one_thread():
    """spconv's CPU pair generation may order voxels differently on several threads: exactness needs one."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _stopped_then_resumed(out: Path, stop_after: int, **options) -> Path:
    """``train_segmentation(**options)`` into ``out``, interrupted right after the checkpoint of step
    ``stop_after``, then resumed: the resumed run's final checkpoint."""
    import occmae_core.train.segment as seg

    real_save = seg.save_atomic

    def save_then_stop(obj, path):
        real_save(obj, path)
        if obj["step"] == stop_after:
            raise KeyboardInterrupt

    seg.save_atomic = save_then_stop
    try:
        with pytest.raises(KeyboardInterrupt):
            seg.train_segmentation(out_dir=out, progress=False, **options)
    finally:
        seg.save_atomic = real_save
    return seg.train_segmentation(out_dir=out, progress=False, resume=True, **options)


def _same_weights(a: Path, b: Path) -> None:
    from occmae_core.train.segment import load_segmentation

    wa, wb = load_segmentation(a)[0].state_dict(), load_segmentation(b)[0].state_dict()
    assert wa.keys() == wb.keys()
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=0, msg=k)


def test_training_is_seeded_starts_from_the_checkpoint_and_freezes(realdata, tmp_path, one_thread):
    from occmae_core.checkpoint import load_model
    from occmae_core.train.segment import load_segmentation, train_segmentation

    src = [_drive(realdata, "00")]
    a = train_segmentation(src, tmp_path / "a", init=str(BUNDLED), steps=3, frames=2, progress=False)
    b = train_segmentation(src, tmp_path / "b", init=str(BUNDLED), steps=3, frames=2, progress=False)
    _same_weights(a, b)
    losses = [float(r.split(",")[1]) for r in (tmp_path / "a/metrics.csv").read_text().splitlines()[1:]]
    assert len(losses) == 3 and all(np.isfinite(losses))
    pretrained, _ = load_model(BUNDLED)
    frozen = train_segmentation(src, tmp_path / "frozen", init=str(BUNDLED), steps=2, frames=1, freeze=True,
                                progress=False)
    net, _ = load_segmentation(frozen)
    for k, v in pretrained.encoder.state_dict().items():  # weights and BatchNorm statistics alike
        torch.testing.assert_close(net.encoder.state_dict()[k], v, rtol=0, atol=0, msg=k)
    tuned, _ = load_segmentation(a)
    assert not torch.equal(tuned.encoder.conv1[0][0].weight, pretrained.encoder.conv1[0][0].weight)
    assert not torch.equal(tuned.encoder.conv1[0][1].running_mean, pretrained.encoder.conv1[0][1].running_mean)
    # keep_bn_stats: the encoder's weights train, its BatchNorm statistics stay the checkpoint's
    kept, _ = load_segmentation(train_segmentation(src, tmp_path / "kept", init=str(BUNDLED), steps=2, frames=1,
                                                   keep_bn_stats=True, progress=False))
    assert not torch.equal(kept.encoder.conv1[0][0].weight, pretrained.encoder.conv1[0][0].weight)
    for k, v in pretrained.encoder.state_dict().items():
        if "running_" in k or "num_batches" in k:
            torch.testing.assert_close(kept.encoder.state_dict()[k], v, rtol=0, atol=0, msg=k)
    scratch, _ = load_segmentation(train_segmentation(src, tmp_path / "s", init="scratch", steps=1, frames=1,
                                                      progress=False))
    assert not torch.allclose(scratch.encoder.conv_input[0].weight, pretrained.encoder.conv_input[0].weight)
    with pytest.raises(ValueError, match="was trained with the realtime preset"):
        train_segmentation(src, tmp_path / "k", init=str(BUNDLED), preset_name="kitti", steps=1, progress=False)


def test_probe_steps_train_the_head_alone_then_the_encoder_too(realdata, tmp_path, one_thread):
    import occmae_core.train.segment as seg
    from occmae_core.checkpoint import load_model

    src = [_drive(realdata, "00")]
    pretrained = load_model(BUNDLED)[0].encoder.state_dict()
    saved: dict[int, dict[str, torch.Tensor]] = {}
    real_save = seg.save_atomic

    def keep(obj, path):  # one frame, so a checkpoint after every step
        saved[obj["step"]] = {k: v.clone() for k, v in obj["model"].items()}
        real_save(obj, path)

    seg.save_atomic = keep
    try:
        seg.train_segmentation(src, tmp_path / "p", init=str(BUNDLED), steps=3, frames=1, probe_steps=2,
                               progress=False)
    finally:
        seg.save_atomic = real_save
    for step in (1, 2):  # the probe: the encoder's weights and statistics stay the checkpoint's, the head trains
        for k, v in pretrained.items():
            torch.testing.assert_close(saved[step]["encoder." + k], v, rtol=0, atol=0, msg=f"step {step}: {k}")
    head = [k for k in saved[1] if k.startswith("head.")]
    assert head and not all(torch.equal(saved[1][k], saved[2][k]) for k in head)
    weight, stats = "encoder.conv1.0.0.weight", "encoder.conv1.0.1.running_mean"
    assert not torch.equal(saved[3][weight], pretrained[weight[len("encoder."):]])  # then the encoder trains too
    assert not torch.equal(saved[3][stats], pretrained[stats[len("encoder."):]])
    # a run that dies inside the probe phase, after step 1, resumes exactly
    resumed = _stopped_then_resumed(tmp_path / "r", 1, sources=src, init=str(BUNDLED), steps=3, frames=1,
                                    probe_steps=2)
    _same_weights(tmp_path / "p/final.pth", resumed)
    with pytest.raises(ValueError, match="--probe-steps 3: must lie in 0..2"):
        seg.train_segmentation(src, tmp_path / "q", init=str(BUNDLED), steps=3, frames=1, probe_steps=3,
                               progress=False)
    with pytest.raises(ValueError, match="with --freeze"):
        seg.train_segmentation(src, tmp_path / "q", init=str(BUNDLED), steps=3, frames=1, probe_steps=1,
                               freeze=True, progress=False)


def test_batchnorm_recalibration_averages_the_batch_statistics_and_touches_no_weight(realdata, one_thread):
    import spconv.pytorch as spconv

    from occmae_core.checkpoint import load_model
    from occmae_core.train.segment import labelled_frames, recalibrate_batchnorm

    encoder = load_model(BUNDLED)[0].encoder.eval()
    config = preset("realtime")
    frames = labelled_frames([_drive(realdata, "00")], config, limit=3)
    batches = [Voxelizer(config.voxel, 4)([f.points], training=False) for f in frames[::2]]  # scans 0 and 2
    weights = {k: v.clone() for k, v in encoder.state_dict().items() if "running" not in k and "num_batches" not in k}
    old_mean = encoder.conv_input[1].running_mean.clone()
    recalibrate_batchnorm(encoder, batches)
    first = []  # what the first BatchNorm saw: the first convolution's output of each batch
    with torch.no_grad():
        for v in batches:
            x = spconv.SparseConvTensor(v.features, v.coords, encoder.sparse_shape, 1)
            first.append(encoder.conv_input[0](x).features)
    norm = encoder.conv_input[1]
    torch.testing.assert_close(norm.running_mean, (first[0].mean(0) + first[1].mean(0)) / 2, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(norm.running_var, (first[0].var(0) + first[1].var(0)) / 2, rtol=1e-4, atol=1e-5)
    assert not torch.allclose(norm.running_mean, old_mean, atol=1e-3)
    assert int(norm.num_batches_tracked) == 2 and norm.momentum == 0.01 and not encoder.training
    for k, v in weights.items():
        torch.testing.assert_close(encoder.state_dict()[k], v, rtol=0, atol=0, msg=k)


def test_resume_after_an_interruption_gives_the_uninterrupted_weights(realdata, tmp_path, one_thread):
    import occmae_core.train.segment as seg

    src = [_drive(realdata, "00")]
    full = seg.train_segmentation(src, tmp_path / "full", init="scratch", steps=4, frames=2, progress=False)
    stopped = tmp_path / "stopped"
    # the run dies right after its epoch-1 checkpoint (step 2 of 4)
    resumed = _stopped_then_resumed(stopped, 2, sources=src, init="scratch", steps=4, frames=2)
    _same_weights(full, resumed)
    rows = (stopped / "metrics.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows] == ["step", "1", "2", "3", "4"]
    with pytest.raises(ValueError, match="written by another run"):
        seg.train_segmentation(src, stopped, init="scratch", steps=5, frames=2, progress=False, resume=True)


@pytest.mark.long
def test_segment_cli_train_and_eval_on_a_held_out_drive(realdata, tmp_path):
    occmae = [sys.executable, "-m", "occmae_core.cli"]
    out = tmp_path / "run"
    res = subprocess.run(occmae + ["segment", "train", _drive(realdata, "00"), "--init", str(BUNDLED), "--frames", "2",
                                   "--steps", "6", "--probe-steps", "2", "--recalibrate-passes", "1", "--out",
                                   str(out)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    from occmae_core.train.segment import load_segmentation_checkpoint

    run = load_segmentation_checkpoint(out / "final.pth")["run"]
    assert (run["probe_steps"], run["recalibrate_passes"], run["total_steps"]) == (2, 1, 6)
    report = tmp_path / "eval.json"
    res = subprocess.run(occmae + ["segment", "eval", str(out / "final.pth"), _drive(realdata, "04"), "--json",
                                   str(report), "--png", str(tmp_path / "png")], capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    r = json.loads(report.read_text())
    assert r["frames"] == 10 and r["checkpoint"] == str(out / "final.pth")
    # the classes scored are exactly those with a labelled point inside the grid in drive 04, worked out here
    from occmae_core.sources import KittiSequence

    seq = KittiSequence(_drive(realdata, "04"))
    present = set()
    for i in range(len(seq)):
        lab = training_labels(seq.labels(i))
        xyz = seq.frame(i).points[:, :3]
        inside = (np.abs(xyz[:, 0]) < 51.2) & (np.abs(xyz[:, 1]) < 51.2) & (xyz[:, 2] >= -5) & (xyz[:, 2] < 3)
        present |= {CLASSES[k] for k in np.unique(lab[inside & (lab >= 0)])}
    assert set(r["per_class"]) == present and set(r["absent"]) == set(CLASSES) - present
    assert 0 <= r["miou"] <= 1 and 0 <= r["accuracy"] <= 1 and r["points_scored"] > 100_000
    assert len(list((tmp_path / "png").glob("*.png"))) == 10
    res = subprocess.run(occmae + ["segment", "train", str(realdata / "kitti_object"), "--init", "scratch", "--out",
                                   str(tmp_path / "x")], capture_output=True, text=True, timeout=600)
    assert res.returncode == 2 and "segmentation needs point labels" in res.stderr
