"""The Occupancy-MAE model: configuration, voxelizer, masking, encoder, decoder, focal loss, gradients."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from occmae_core.config import PRESETS, ConfigError, OccMAEConfig, preset
from occmae_core.masking import band_index, horizontal_range, range_aware_mask
from occmae_core.model.encoder import VoxelBackBone8x
from occmae_core.model.losses import focal_loss
from occmae_core.voxelize import Voxelizer, occupied_coords, voxel_centers


def kitti_scans(realdata, n=None):
    files = sorted((realdata / "kitti_object").glob("*.bin")) + sorted((realdata / "kitti_sequence").glob("*.bin"))
    return [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for f in files[:n]]


# ------------------------------------------------------------------ configuration
def test_presets_validate_and_round_trip_through_yaml(tmp_path):
    for name in PRESETS:
        cfg = preset(name)
        assert cfg.voxel.grid_size[2] == 40 and cfg.voxel.sparse_shape[0] == 41
        path = tmp_path / f"{name}.yaml"
        path.write_text(cfg.to_yaml())
        assert OccMAEConfig.from_yaml(path) == cfg
    assert preset("kitti").voxel.grid_size == (1408, 1600, 40)
    assert preset("waymo").features.channels == ("x", "y", "z", "intensity", "elongation")
    assert preset("kitti").loss.alpha == 0.25 and preset("kitti").loss.gamma == 2.0
    assert preset("kitti").masking.ratios == (0.9, 0.7, 0.5)


def test_config_errors_name_the_dimension_and_a_fit():
    cfg = preset("kitti")
    with pytest.raises(ConfigError, match=r"40 voxels high .* gives 20: use voxel z 0.1 m or a z range of 8 m"):
        cfg.merged({"voxel": {"voxel_size": [0.05, 0.05, 0.2]}})
    with pytest.raises(ConfigError, match=r"x grid divisible by 8; 1410 voxels is not: use a x range of 70.4 m or 70.8 m"):
        cfg.merged({"voxel": {"point_cloud_range": [0, -40, -3, 70.5, 40, 1]}})
    with pytest.raises(ConfigError, match="unknown configuration key 'voxel.size'"):
        cfg.merged({"voxel": {"size": 1}})
    with pytest.raises(ConfigError, match="alpha and gamma swapped"):
        cfg.merged({"loss": {"alpha": 2.0, "gamma": 0.25}})
    with pytest.raises(ConfigError, match="unknown preset 'kity'"):
        preset("kity")


# ------------------------------------------------------------------ voxelizer
def reference_voxels(points: np.ndarray, vc, cap: int):
    """Obviously correct OpenPCDet voxelization: float32 index, first-come voxels and points, mean."""
    lo = np.array(vc.point_cloud_range[:3], np.float32)
    vs = np.array(vc.voxel_size, np.float32)
    grid = np.array(vc.grid_size)
    voxels: dict[tuple[int, int, int], list[np.ndarray]] = {}
    for p in points:
        i = np.floor((p[:3] - lo) / vs).astype(int)
        if np.any(i < 0) or np.any(i >= grid):
            continue
        key = (int(i[2]), int(i[1]), int(i[0]))
        if key not in voxels:
            if len(voxels) == cap:
                continue
            voxels[key] = []
        if len(voxels[key]) < vc.max_points_per_voxel:
            voxels[key].append(p)
    return voxels


@pytest.mark.parametrize("name, cap", [("kitti", 200_000), ("kitti", 5000), ("realtime", 30000)])
def test_voxelizer_equals_the_slow_reference_on_real_scans(realdata, name, cap):
    vc = replace(preset(name).voxel, max_voxels_test=cap)
    pts = kitti_scans(realdata, 1)[0]
    out = Voxelizer(vc, 4)([pts], training=False)
    ref = reference_voxels(pts, vc, cap)
    keys = [tuple(int(v) for v in c) for c in out.coords[:, 1:].tolist()]
    assert keys == list(ref)  # same voxels, same first-come order
    assert out.coords.dtype == torch.int32 and torch.all(out.coords[:, 0] == 0)
    want = np.stack([np.mean(ref[k], axis=0) for k in keys])
    np.testing.assert_allclose(out.features.numpy(), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(out.num_points.numpy(), [len(ref[k]) for k in keys])


def test_occupancy_target_is_never_truncated_by_the_cap(realdata):
    vc = replace(preset("kitti").voxel, max_voxels_test=5000, max_voxels_train=5000)
    pts = kitti_scans(realdata, 1)[0]
    capped = Voxelizer(vc, 4)([pts], training=True, generator=torch.Generator().manual_seed(0))
    target = occupied_coords(pts, vc)
    full = reference_voxels(pts, vc, 10 ** 9)
    assert len(capped.coords) == 5000 and len(target) == len(full) > 40_000
    assert {tuple(c) for c in target.tolist()} == set(full)


def test_batches_prepend_the_sample_index(realdata):
    a, b = kitti_scans(realdata, 2)
    vc = preset("realtime").voxel
    out = Voxelizer(vc, 4)([a, b], training=False)
    n0 = len(Voxelizer(vc, 4)([a], training=False).coords)
    assert out.batch_size == 2 and torch.all(out.coords[:n0, 0] == 0) and torch.all(out.coords[n0:, 0] == 1)


# ------------------------------------------------------------------ masking
def test_masking_bands_and_ratios_on_real_scans(realdata):
    cfg = preset("realtime")
    scans = kitti_scans(realdata, 4)
    vox = Voxelizer(cfg.voxel, 4)(scans, training=False)
    masked = range_aware_mask(vox.coords, cfg.voxel, cfg.masking, torch.Generator().manual_seed(0))
    bands = band_index(horizontal_range(vox.coords, cfg.voxel), cfg.masking.band_edges)
    for b in range(4):
        for band, ratio in enumerate(cfg.masking.ratios):
            sel = (vox.coords[:, 0] == b) & (bands == band)
            if sel.sum() >= 50:
                assert abs(masked[sel].float().mean().item() - ratio) <= 0.02
    # independent per sample: the masked pattern of sample 0 is not sample 1's pattern shifted
    again = range_aware_mask(vox.coords, cfg.voxel, cfg.masking, torch.Generator().manual_seed(0))
    other = range_aware_mask(vox.coords, cfg.voxel, cfg.masking, torch.Generator().manual_seed(1))
    assert torch.equal(masked, again) and not torch.equal(masked, other)
    visible = vox.coords[~masked]
    assert len(torch.unique(visible, dim=0)) == len(visible)  # no duplicates
    assert len(visible) + int(masked.sum()) == len(vox.coords)  # nothing lost
    assert not range_aware_mask(vox.coords, cfg.voxel, cfg.masking, ratios=(0.0, 0.0, 0.0)).any()


def test_samples_are_masked_independently():
    cfg = preset("realtime")
    one = torch.tensor([[0, 10, 128, 140 + i] for i in range(60)], dtype=torch.int32)  # 5 to 29 m ahead
    two = torch.cat([one, one.clone().index_fill_(1, torch.tensor([0]), 1)])
    m = range_aware_mask(two, cfg.voxel, cfg.masking, torch.Generator().manual_seed(3))
    assert m[:60].sum() == m[60:].sum() == 54
    assert not torch.equal(m[:60], m[60:])


def test_bands_are_metres_from_the_sensor_whatever_the_grid_origin():
    for name in ("kitti", "realtime", "waymo"):
        vc = preset(name).voxel
        lo, vs = vc.point_cloud_range, vc.voxel_size
        # the voxel whose centre lies 40 m ahead of the sensor, at the sensor's height
        ix, iy, iz = (int((40.0 - lo[0]) / vs[0]), int((0.0 - lo[1]) / vs[1]), int((0.0 - lo[2]) / vs[2]))
        c = torch.tensor([[0, iz, iy, ix]])
        d = horizontal_range(c, vc)
        assert abs(d.item() - 40.0) < vs[0]
        assert band_index(d, (30.0, 50.0)).item() == 1
        np.testing.assert_allclose(voxel_centers(c, vc)[0, 0].item(), 40.0, atol=vs[0])


# ------------------------------------------------------------------ encoder and decoder
def test_encoder_state_dict_matches_openpcdet():
    enc = VoxelBackBone8x(4, preset("kitti").voxel.sparse_shape)
    sd = enc.state_dict()
    assert len(sd) == 72
    assert sum(p.numel() for p in enc.parameters()) == 711_872
    assert tuple(sd["conv_input.0.weight"].shape) == (16, 3, 3, 3, 4)
    assert tuple(sd["conv_out.0.weight"].shape) == (128, 3, 1, 1, 64)
    assert tuple(sd["conv4.0.0.weight"].shape) == (64, 3, 3, 3, 64)
    expected = ["conv_input.0.weight"] + [f"conv_input.1.{s}" for s in
                                          ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")]
    blocks = ["conv1.0"] + [f"conv{i}.{j}" for i in (2, 3, 4) for j in range(3)]
    for b in blocks:
        expected += [f"{b}.0.weight"] + [f"{b}.1.{s}" for s in
                                         ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")]
    expected += ["conv_out.0.weight"] + [f"conv_out.1.{s}" for s in
                                         ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")]
    assert list(sd) == expected
    bn = enc.conv2[0][1]
    assert bn.eps == 1e-3 and bn.momentum == 0.01
    assert enc.conv2[0][0].indice_key == "spconv2" and enc.conv2[1][0].indice_key == "subm2"
    assert enc.conv_out[0].indice_key == "spconv_down2"


def test_forward_shapes_and_every_encoder_parameter_gets_a_gradient(realdata):
    """From the second step on: the zero-initialised last decoder layer passes no gradient back at the first."""
    from occmae_core.model.occmae import OccupancyMAE

    torch.manual_seed(0)
    model = OccupancyMAE(preset("realtime"))
    pts = [torch.from_numpy(p) for p in kitti_scans(realdata, 2)]
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    for step in range(2):
        opt.zero_grad()
        out = model(pts, torch.Generator().manual_seed(0))
        assert out.logits.shape == (2, 41, 256, 256)
        assert out.target.sum() > out.visible.sum() > 0 and not (out.masked & out.visible).any()
        out.loss.backward()
        silent = [n for n, p in model.encoder.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
        assert len(silent) == (len(list(model.encoder.parameters())) if step == 0 else 0), silent
        opt.step()
    pred = model.eval().predict(pts[:1])
    assert pred.probabilities.shape == (1, 41, 256, 256)
    assert pred.encoded.spatial_shape == [2, 32, 32] and pred.encoded.features.shape[1] == 128
    assert [pred.multi_scale[k].features.shape[1] for k in ("x_conv1", "x_conv2", "x_conv3", "x_conv4")] == \
        [16, 32, 64, 64]
    with pytest.raises(ValueError, match=r"expects 4 point features \(x, y, z, intensity\); sample 0 has shape"):
        model.predict([torch.zeros(10, 5)])


# ------------------------------------------------------------------ focal loss
def test_focal_loss_equals_its_formula_by_hand():
    logits = torch.tensor([2.0, -1.0, 0.5, -3.0])
    targets = torch.tensor([1.0, 1.0, 0.0, 0.0])
    alpha, gamma = 0.25, 2.0
    total = 0.0
    for x, y in zip(logits.tolist(), targets.tolist()):
        p = 1 / (1 + math.exp(-x))
        p_t = p if y else 1 - p
        a_t = alpha if y else 1 - alpha
        total += -a_t * (1 - p_t) ** gamma * math.log(p_t)
    assert focal_loss(logits, targets, alpha, gamma).item() == pytest.approx(total / 2, rel=1e-6)


def test_focal_loss_at_gamma_zero_is_weighted_bce_and_stable():
    torch.manual_seed(0)
    logits = torch.randn(1000) * 5
    targets = (torch.rand(1000) < 0.1).float()
    w = torch.where(targets > 0, 0.25, 0.75)
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, targets, weight=w, reduction="sum")
    assert focal_loss(logits, targets, 0.25, 0.0).item() == pytest.approx(bce.item() / targets.sum().item(), rel=1e-5)
    extreme = focal_loss(torch.tensor([80.0, -80.0, 80.0]), torch.tensor([1.0, 0.0, 0.0]))
    assert torch.isfinite(extreme) and extreme.item() == pytest.approx(0.75 * 80.0, rel=1e-4)
    weight = torch.tensor([1.0, 0.0, 0.0])
    assert focal_loss(torch.tensor([80.0, -80.0, 80.0]), torch.tensor([1.0, 0.0, 0.0]), weight=weight).item() < 1e-6


@pytest.mark.long
def test_pretraining_on_real_scans_learns_to_complete_masked_voxels(realdata):
    """The paper's encoder-decoder on its own (no shortcut, every voxel supervised, random last layer): 100 CPU
    steps of one scan on 10 real scans raise masked-voxel recall at precision 0.2, and AP, on two held-out scans far above
    the same model untrained (both with BatchNorm statistics re-estimated the same way)."""
    import copy

    from occmae_core.evaluation.masked import average_precision, recall_at_precision
    from occmae_core.model.occmae import OccupancyMAE, recalibrate_batchnorm

    scans = [torch.from_numpy(s) for s in kitti_scans(realdata)]
    train, held_out = scans[:5] + scans[6:11], [scans[5], scans[11]]
    config = preset("realtime").merged({"decoder": {"shortcut": False, "zero_init": False},
                                        "loss": {"supervise": "all"}})
    torch.manual_seed(0)
    model = OccupancyMAE(config)
    untrained = copy.deepcopy(model)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(1)
    for _ in range(100):
        idx = torch.randint(len(train), (1,), generator=g)
        out = model([train[i] for i in idx], g)
        opt.zero_grad()
        out.loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()

    def score(m):
        recalibrate_batchnorm(m, [[s] for s in train], torch.Generator().manual_seed(5))
        m.eval()
        res = []
        for scan in held_out:
            with torch.no_grad():
                o = m([scan], torch.Generator().manual_seed(123))  # the paper's masking, fixed seed
            s, lab = o.logits[~o.visible], o.masked[~o.visible]
            res.append((recall_at_precision(s, lab, 0.2), average_precision(s, lab)))
        return res

    before, after = score(untrained), score(model)
    for (r0, ap0), (r1, ap1) in zip(before, after):
        assert r1 >= r0 + 0.2, (before, after)
        assert ap1 >= 3 * ap0 + 0.05, (before, after)


def test_online_predictor_outputs_and_the_features_only_mode(realdata):
    from occmae_core.checkpoint import load_model
    from occmae_core.online import OnlinePredictor
    from occmae_ros.occupancy_node import default_checkpoint

    model, _ = load_model(default_checkpoint())  # the bundled, simulator-trained checkpoint
    scan = kitti_scans(realdata, 1)[0]
    low, high = OnlinePredictor(model, threshold=0.1), OnlinePredictor(model, threshold=0.3, max_range=40.0)
    a, b = low.process(scan, want_bev_features=True), high.process(scan)
    assert len(a.occupied_xyz) > len(b.occupied_xyz) > 0 and np.all(a.probabilities >= 0.1)
    assert a.grid.shape == (256, 256) and a.grid.dtype == np.int8 and a.grid.max() <= 100
    assert (b.grid == -1).sum() > (a.grid == -1).sum()  # beyond max_range the grid is unknown
    assert a.features.shape[1] == 128 and a.bev_features.shape == (256, 32, 32)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # spconv's CPU kernels are bitwise deterministic only on one thread
    try:
        a = low.process(scan)
        f = low.process(scan, want_occupancy=False)
    finally:
        torch.set_num_threads(threads)
    assert len(f.occupied_xyz) == 0 and (f.grid == -1).all()
    # spconv may emit the stride-8 voxels in another order from run to run; compare them by position
    oa, of = np.lexsort(a.feature_xyz.T), np.lexsort(f.feature_xyz.T)
    np.testing.assert_array_equal(f.feature_xyz[of], a.feature_xyz[oa])
    np.testing.assert_allclose(f.features[of], a.features[oa], rtol=1e-6, atol=1e-6)


def test_warm_up_changes_no_output_and_leaves_the_first_small_cloud_nothing_to_build():
    from occmae_core.model.occmae import OccupancyMAE
    from occmae_core.online import OnlinePredictor

    model = OccupancyMAE(preset("realtime")).eval()
    _trained_like(model.decoder)
    warm = OnlinePredictor(model, threshold=0.5, encoder="float32")
    cold = OnlinePredictor(model, threshold=0.5, encoder="float32", fast_encoder=warm.fast_encoder)
    assert cold.fast_decoder is not warm.fast_decoder and not warm.fast_decoder._background
    assert warm.warm_up() > 0
    assert len(warm.fast_decoder._background) == 1  # the cropped path's empty-grid output, built once
    # a rebuilt predictor (the node's parameter changes) keeps it
    rebuilt = OnlinePredictor(model, threshold=0.4, encoder="float32", fast_encoder=warm.fast_encoder,
                              fast_decoder=warm.fast_decoder)
    assert rebuilt.fast_decoder is warm.fast_decoder
    rng = np.random.default_rng(2)
    pts = rng.uniform([-12, -5, -2, 0], [20, 9, 1, 1], (2500, 4)).astype(np.float32)  # a small, off-centre sweep
    a, b = warm.process(pts, want_bev_features=True), cold.process(pts, want_bev_features=True)
    assert len(a.occupied_xyz) > 0
    assert sorted(map(tuple, a.occupied_xyz.tolist())) == sorted(map(tuple, b.occupied_xyz.tolist()))
    np.testing.assert_array_equal(a.grid, b.grid)
    np.testing.assert_allclose(a.bev_features, b.bev_features, rtol=0, atol=1e-6)


def test_the_predictor_carves_what_its_own_rays_crossed_beyond_the_range_only_in_metres():
    from occmae_core.model.occmae import OccupancyMAE
    from occmae_core.online import OBSERVED_LOGIT, OnlinePredictor
    from occmae_core.rays import ray_free_space

    model = OccupancyMAE(preset("realtime")).eval()
    _trained_like(model.decoder)
    v = model.config.voxel
    # a far wall at x = -49 m, y 24..30 m (horizontally 54.6-57.5 m away, inside the grid's +-51.2 m square)
    # and a near one at x = +12 m
    yy, zz = np.meshgrid(np.arange(24.0, 30.0, 0.1), np.arange(-1.5, 0.5, 0.1))
    far = np.c_[np.full(yy.size, -49.0), yy.ravel(), zz.ravel()]
    yy, zz = np.meshgrid(np.arange(2.0, 6.0, 0.1), np.arange(-1.5, 0.5, 0.1))
    near = np.c_[np.full(yy.size, 12.0), yy.ravel(), zz.ravel()]
    pts = np.c_[np.r_[far, near], np.zeros(len(far) + len(near))].astype(np.float32)
    plain = OnlinePredictor(model, threshold=0.5, encoder="float32")
    carving = OnlinePredictor(model, threshold=0.5, encoder="float32", carve_beyond=50.0,
                              fast_encoder=plain.fast_encoder, fast_decoder=plain.fast_decoder)
    with torch.no_grad():
        before, after = plain.occupancy_logits(pts), carving.occupancy_logits(pts)
    changed = before != after
    carved = carving.carved(pts)
    assert torch.equal(changed, carved & (before != -OBSERVED_LOGIT)) and int(carved.sum()) > 100
    assert bool((after[carved] == -OBSERVED_LOGIT).all())
    assert not (carved & ~ray_free_space(np.zeros(3), pts[:, :3], v)).any()  # only what the rays crossed
    z, y, x = torch.nonzero(carved).T
    centre_x = v.point_cloud_range[0] + (x + 0.5) * v.voxel_size[0]
    centre_y = v.point_cloud_range[1] + (y + 0.5) * v.voxel_size[1]
    assert float(torch.hypot(centre_x, centre_y).min()) >= 50.0 and float(centre_x.max()) < 0  # the far wall's side

    def at(x: float, y: float, z: float) -> tuple[int, int, int]:
        c = occupied_coords(torch.tensor([[x, y, z]]), v)[0].long()
        return int(c[0]), int(c[1]), int(c[2])

    # on the ray to (-49, 27, -0.5): 95 % of the way (53.1 m out) carved; 80 % (44.8 m) and the mirror images not
    assert carved[at(-49 * 0.95, 27 * 0.95, -0.5 * 0.95)]
    assert not carved[at(-49 * 0.80, 27 * 0.80, -0.5 * 0.80)]
    assert not carved[at(49 * 0.95, 27 * 0.95, -0.5 * 0.95)] and not carved[at(-49 * 0.95, -27 * 0.95, -0.5 * 0.95)]
    assert float(after[at(-49.0, 27.0, -0.5)]) == OBSERVED_LOGIT  # the return itself stays observed
    assert OnlinePredictor(model, carve_beyond=math.inf).carved(pts) is None


def test_model_range_gives_the_model_only_the_near_voxels_and_publishes_the_far_ones_as_observed_in_metres():
    from occmae_core.model.occmae import OccupancyMAE
    from occmae_core.online import OBSERVED_LOGIT, OnlinePredictor

    model = OccupancyMAE(preset("realtime")).eval()
    _trained_like(model.decoder)
    v = model.config.voxel
    # a near wall at x = +12 m and a far one at x = -32 m, y 14..20 m (35.0-37.7 m away horizontally)
    yy, zz = np.meshgrid(np.arange(2.0, 6.0, 0.1), np.arange(-1.5, 0.5, 0.1))
    near = np.c_[np.full(yy.size, 12.0), yy.ravel(), zz.ravel()]
    yy, zz = np.meshgrid(np.arange(14.0, 20.0, 0.1), np.arange(-1.5, 0.5, 0.1))
    far = np.c_[np.full(yy.size, -32.0), yy.ravel(), zz.ravel()]
    pts = np.c_[np.r_[near, far], np.zeros(len(near) + len(far))].astype(np.float32)
    ranged = OnlinePredictor(model, threshold=0.5, encoder="float32", model_range=30.0)
    full = OnlinePredictor(model, threshold=0.5, encoder="float32", fast_encoder=ranged.fast_encoder,
                           fast_decoder=ranged.fast_decoder)
    with torch.no_grad():
        got = ranged.occupancy_logits(pts)
        alone = full.occupancy_logits(pts[:len(near)])  # the model on the near wall alone
        both = full.occupancy_logits(pts)
        pred = model.predict([torch.from_numpy(pts)], encoder=ranged.fast_encoder, encode_within=30.0)
    far_voxels = occupied_coords(torch.from_numpy(far), v).long()
    # the encoder saw the near wall only (its voxel centres within 30 m); the prediction keeps every input voxel
    assert float(horizontal_range(pred.multi_scale["x_conv1"].indices, v).max()) <= 30.0
    assert len(pred.voxels.coords) == len(occupied_coords(torch.from_numpy(pts[:, :3]), v))
    # what is published: the near wall's own prediction, and the far wall's voxels as observed, not completed
    want = alone.clone()
    want[far_voxels[:, 0], far_voxels[:, 1], far_voxels[:, 2]] = OBSERVED_LOGIT
    assert torch.allclose(got, want, atol=1e-4 * float(want.abs().max()), rtol=0)
    assert bool((got[far_voxels[:, 0], far_voxels[:, 1], far_voxels[:, 2]] == OBSERVED_LOGIT).all())
    # at full range the far wall is completed: the comparison above has something to tell apart
    x = v.point_cloud_range[0] + (torch.arange(got.shape[2]) + 0.5) * v.voxel_size[0]
    beyond = x < -30.0  # columns on the far wall's side, x < -30 m
    assert not torch.allclose(got[:, :, beyond], both[:, :, beyond], atol=1e-3, rtol=0)
    assert torch.allclose(got[:, :, x > 0], both[:, :, x > 0], atol=1e-4 * float(want.abs().max()), rtol=0)


def test_the_predictor_keeps_every_input_voxel_from_the_encoders_voxels_or_when_the_cap_cut_them_its_own():
    from occmae_core.model.occmae import OccupancyMAE
    from occmae_core.online import OBSERVED_LOGIT, OnlinePredictor

    rng = np.random.default_rng(5)
    pts = np.c_[rng.uniform([-40, -20, -2.5], [30, 45, 1.5], (6000, 3)), rng.random(6000)].astype(np.float32)
    pts[:200, :2] = np.round(pts[:200, :2] / 0.4) * 0.4  # on voxel faces, where float rounding decides
    want = {tuple(c) for c in occupied_coords(torch.from_numpy(pts[:, :3]), preset("realtime").voxel).tolist()}
    assert len(want) > 3000
    for cap in (40000, 1000):  # the realtime preset's test cap; one that cuts most of the voxels
        model = OccupancyMAE(preset("realtime").merged({"voxel": {"max_voxels_test": cap}})).eval()
        predictor = OnlinePredictor(model, threshold=0.99, encoder="float32")
        with torch.no_grad():
            pred = model.predict([torch.from_numpy(pts)], encoder=predictor.fast_encoder,
                                 decoder=predictor.fast_decoder)
        assert (len(pred.voxels.coords) < len(want)) == (cap < len(want))
        assert {tuple(c) for c in predictor._input_voxels(pred, pts).tolist()} == want
        logits = predictor.occupancy_logits(pts)
        assert {tuple(c) for c in torch.nonzero(logits == OBSERVED_LOGIT).tolist()} == want


def test_average_precision_is_the_step_curve_over_distinct_scores_whatever_the_order_of_ties():
    from occmae_core.evaluation.masked import average_precision

    g = torch.Generator().manual_seed(0)
    for _ in range(20):
        scores = torch.randint(0, 6, (300,), generator=g).float() / 5  # many ties, like 0/1 dilation scores
        labels = torch.rand(300, generator=g) < 0.3
        expected, before = 0.0, 0.0
        for t in sorted(set(scores.tolist()), reverse=True):  # one operating point per distinct score
            sel = scores >= t
            recall = float((sel & labels).sum() / labels.sum())
            expected += (recall - before) * float((sel & labels).sum() / sel.sum())
            before = recall
        perm = torch.randperm(300, generator=g)
        assert average_precision(scores, labels) == pytest.approx(expected, abs=1e-6)
        assert average_precision(scores[perm], labels[perm]) == pytest.approx(expected, abs=1e-6)
    assert average_precision(torch.tensor([0.9, 0.8, 0.1]), torch.tensor([True, False, True])) == pytest.approx(
        0.5 * 1.0 + 0.5 * 2 / 3)


@pytest.mark.parametrize("training", [True, False])
def test_shortcut_is_a_per_band_3x3x3_filter_on_the_dilated_visible_voxels(realdata, training, monkeypatch):
    """Against a dense reference: Conv3d over the one-hot band channels of the visible voxels (two samples),
    nothing added farther than one voxel from a visible one, and gradients that reach the weights (training:
    the PyTorch scatter-add; inference, under no_grad: the native loop where it builds)."""
    from occmae_core.model import native
    from occmae_core.model.occmae import VisibleShortcut

    if not training and native.library() is None:
        pytest.skip(f"native kernels unavailable: {native.unavailable_reason()}")
    calls = []
    real_add = native.shortcut_add
    monkeypatch.setattr(native, "shortcut_add", lambda *a: calls.append(1) or real_add(*a))

    config = preset("realtime")
    vox = Voxelizer(config.voxel, 4, torch.device("cpu"))([torch.from_numpy(s) for s in kitti_scans(realdata, 2)],
                                                           training=False)
    seen = vox.select(~range_aware_mask(vox.coords, config.voxel, config.masking, torch.Generator().manual_seed(0)))
    shortcut = VisibleShortcut(0.0, config.voxel, config.masking.band_edges)
    with torch.no_grad():
        shortcut.weight.copy_(torch.randn(shortcut.weight.shape, generator=torch.Generator().manual_seed(1)))
    shape = config.voxel.sparse_shape
    top = torch.tensor([[1, shape[0] - 2, 100, 100]], dtype=seen.coords.dtype)  # in the highest layer with points
    coords = torch.cat([seen.coords, top])
    with torch.set_grad_enabled(training):
        got = shortcut.add_to(torch.zeros(2, *shape), coords)
    assert len(calls) == (0 if training else 1)

    c = coords.long()
    band = band_index(horizontal_range(coords, config.voxel), config.masking.band_edges)
    dense = torch.zeros(2, 3, *shape)
    dense[c[:, 0], band, c[:, 1], c[:, 2], c[:, 3]] = 1.0
    with torch.no_grad():
        expected = torch.nn.functional.conv3d(dense, shortcut.weight[None], padding=1)[:, 0]
    near = torch.nn.functional.max_pool3d(dense.sum(1, keepdim=True), 3, stride=1, padding=1)[:, 0] > 0
    assert expected[1, -1].abs().sum() > 0
    expected[:, -1] = 0  # OpenPCDet's extra top layer (sparse_shape is nz + 1) holds no point: nothing goes there
    near[:, -1] = False
    assert torch.allclose(got.detach(), expected, atol=1e-4)
    assert torch.count_nonzero(got.detach()[~near]) == 0 and torch.count_nonzero(got.detach()[near]) > 0
    if training:
        got.sum().backward()
        assert shortcut.weight.grad is not None and torch.count_nonzero(shortcut.weight.grad) > 0


def test_untrained_model_scores_a_voxel_by_its_visible_neighbours(realdata):
    """With the last decoder layer zero-initialised, the untrained model is logit(prior) plus ``shortcut_init``
    per visible voxel in the 3 x 3 x 3 neighbourhood: a weighted dilation, the baseline training must beat."""
    from occmae_core.model.occmae import OccupancyMAE

    config = preset("realtime")
    model = OccupancyMAE(config).eval()
    scan = torch.from_numpy(kitti_scans(realdata, 1)[0])
    pred = model.predict([scan], config.masking.ratios, torch.Generator().manual_seed(0))
    visible = model.dense(pred.voxels.coords, 1).float()
    count = torch.nn.functional.conv3d(visible[None], torch.ones(1, 1, 3, 3, 3), padding=1)[0]
    prior = math.log(config.decoder.prior_probability / (1 - config.decoder.prior_probability))
    assert torch.allclose(pred.logits, prior + config.decoder.shortcut_init * count, atol=1e-4)


def test_the_shortcut_trains_at_its_own_learning_rate():
    from occmae_core.model.occmae import OccupancyMAE
    from occmae_core.train.loop import make_optimizer

    config = preset("realtime").merged({"train": {"shortcut_lr_scale": 50.0}})
    model = OccupancyMAE(config)
    opt, sched = make_optimizer(model, config, total_steps=10)
    rest, short = opt.param_groups
    assert short["params"] == [model.shortcut.weight]
    assert len(rest["params"]) == len(list(model.parameters())) - 1
    for _ in range(4):
        opt.step()
        sched.step()
    assert short["lr"] == pytest.approx(50.0 * rest["lr"])
    with pytest.raises(ConfigError, match="shortcut_lr_scale"):
        preset("realtime").merged({"train": {"shortcut_lr_scale": 0.0}})


def test_cpu_sparse_convolution_is_exact_on_several_threads(realdata):
    """spconv's CPU scatter-add drops additions on more than one thread (see spconv_compat); with the patch, a
    16-channel SparseConv3d on a real scan equals a dense Conv3d at every output voxel, run after run."""
    import spconv.pytorch as spconv

    import occmae_core.model.spconv_compat  # noqa: F401

    config = preset("realtime")
    vox = Voxelizer(config.voxel, 4, torch.device("cpu"))([torch.from_numpy(kitti_scans(realdata, 1)[0])],
                                                           training=False)
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(len(vox.coords), 16, generator=g)
    conv = spconv.SparseConv3d(16, 16, 3, padding=1, bias=False)
    shape = config.voxel.sparse_shape
    c = vox.coords.long()
    dense = torch.zeros(16, *shape)
    dense[:, c[:, 1], c[:, 2], c[:, 3]] = feats.T
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with torch.no_grad():
            ref = torch.nn.functional.conv3d(dense[None], conv.weight.permute(0, 4, 1, 2, 3), padding=1)[0]
            for _ in range(5):
                out = conv(spconv.SparseConvTensor(feats, vox.coords, list(shape), 1))
                i = out.indices.long()
                assert torch.allclose(out.features, ref[:, i[:, 1], i[:, 2], i[:, 3]].T, atol=1e-4)
    finally:
        torch.set_num_threads(threads)


# ------------------------------------------------------------------ checked against definitions, by hand
#: OpenPCDet's VoxelBackBone8x (pcdet/models/backbones_3d/spconv_backbone.py): (module, submanifold, kernel,
#: stride, padding, indice_key). Submanifold blocks are built without a padding argument (spconv's default 0).
OPENPCDET_LAYERS = [
    ("conv_input.0", True, (3, 3, 3), (1, 1, 1), (1, 1, 1), "subm1"),
    ("conv1.0.0", True, (3, 3, 3), (1, 1, 1), (0, 0, 0), "subm1"),
    ("conv2.0.0", False, (3, 3, 3), (2, 2, 2), (1, 1, 1), "spconv2"),
    ("conv2.1.0", True, (3, 3, 3), (1, 1, 1), (0, 0, 0), "subm2"),
    ("conv2.2.0", True, (3, 3, 3), (1, 1, 1), (0, 0, 0), "subm2"),
    ("conv3.0.0", False, (3, 3, 3), (2, 2, 2), (1, 1, 1), "spconv3"),
    ("conv3.1.0", True, (3, 3, 3), (1, 1, 1), (0, 0, 0), "subm3"),
    ("conv3.2.0", True, (3, 3, 3), (1, 1, 1), (0, 0, 0), "subm3"),
    ("conv4.0.0", False, (3, 3, 3), (2, 2, 2), (0, 1, 1), "spconv4"),
    ("conv4.1.0", True, (3, 3, 3), (1, 1, 1), (0, 0, 0), "subm4"),
    ("conv4.2.0", True, (3, 3, 3), (1, 1, 1), (0, 0, 0), "subm4"),
    ("conv_out.0", False, (3, 1, 1), (2, 1, 1), (0, 0, 0), "spconv_down2"),
]


def test_encoder_layers_are_openpcdets_stride_padding_and_stage_shapes():
    enc = VoxelBackBone8x(4, preset("kitti").voxel.sparse_shape)
    modules = dict(enc.named_modules())
    for name, subm, kernel, stride, padding, key in OPENPCDET_LAYERS:
        conv = modules[name]
        got = (bool(conv.subm), tuple(conv.kernel_size), tuple(conv.stride), tuple(conv.padding),
               tuple(conv.dilation), conv.indice_key)
        assert got == (subm, kernel, stride, padding, (1, 1, 1), key), name
        assert conv.bias is None, name
        bn = modules[name[:-1] + "1"]
        assert (bn.eps, bn.momentum) == (1e-3, 0.01), name
    # stage shapes from the convolution arithmetic out = (in + 2 pad - kernel) // stride + 1, by hand:
    # KITTI [41, 1600, 1408] -> [21, 800, 704] -> [11, 400, 352] -> [5, 200, 176] -> [2, 200, 176]
    g = torch.Generator().manual_seed(0)
    for name, want in (("kitti", [[41, 1600, 1408], [21, 800, 704], [11, 400, 352], [5, 200, 176], [2, 200, 176]]),
                       ("realtime", [[41, 256, 256], [21, 128, 128], [11, 64, 64], [5, 32, 32], [2, 32, 32]])):
        shape = preset(name).voxel.sparse_shape
        enc = VoxelBackBone8x(4, shape).eval()
        coords = torch.stack([torch.zeros(300, dtype=torch.int64)] +
                             [torch.randint(0, n - 1, (300,), generator=g) for n in shape], 1).unique(dim=0).int()
        out, multi = enc(torch.rand(len(coords), 4, generator=g), coords, 1)
        got = [list(multi[k].spatial_shape) for k in ("x_conv1", "x_conv2", "x_conv3", "x_conv4")]
        assert got + [list(out.spatial_shape)] == want, name
        assert out.features.shape[1] == 128 and multi["x_conv4"].features.shape[1] == 64


def test_masking_bands_use_horizontal_not_3d_distance():
    from occmae_core.config import MaskingConfig, VoxelConfig

    vc = VoxelConfig((-60.0, -60.0, -20.0, 60.0, 60.0, 20.0), (1.0, 1.0, 1.0))
    # voxel centres (x, y, z) in metres: index = centre - min - 0.5
    centres = np.array([[26.5, 0.5, 17.5],    # horizontal 26.5 m (band 0); 3-D 31.8 m would say band 1
                        [-0.5, 29.5, -18.5],  # horizontal 29.5 m (band 0); 3-D 34.8 m
                        [40.5, -20.5, 19.5],  # horizontal 45.4 m (band 1); 3-D 49.6 m
                        [30.5, 0.5, 0.5],     # horizontal 30.5 m (band 1)
                        [-49.5, -10.5, 15.5]])  # horizontal 50.6 m (band 2)
    idx = (centres - np.array([-60.0, -60.0, -20.0]) - 0.5).astype(int)
    coords = torch.tensor(np.c_[np.zeros(len(idx), int), idx[:, ::-1]], dtype=torch.int32)
    np.testing.assert_allclose(horizontal_range(coords, vc).numpy(), np.hypot(centres[:, 0], centres[:, 1]),
                               rtol=1e-6)
    assert band_index(horizontal_range(coords, vc), (30.0, 50.0)).tolist() == [0, 0, 1, 1, 2]
    # the bands are [0, 30), [30, 50), [50, inf) m, in masking as in evaluation's band names
    edges = torch.tensor([0.0, 29.999, 30.0, 49.999, 50.0, 1e4])
    assert band_index(edges, (30.0, 50.0)).tolist() == [0, 0, 1, 1, 2, 2]
    from occmae_core.evaluation.masked import BANDS

    assert [(lo, hi) for _, lo, hi in BANDS] == [(0.0, 30.0), (30.0, 50.0), (50.0, float("inf"))]
    for ratios, want in (((1.0, 0.0, 0.0), [True, True, False, False, False]),
                         ((0.0, 1.0, 0.0), [False, False, True, True, False]),
                         ((0.0, 0.0, 1.0), [False, False, False, False, True])):
        mask = range_aware_mask(coords, vc, MaskingConfig((30.0, 50.0), ratios), torch.Generator().manual_seed(0))
        assert mask.tolist() == want, ratios


def test_focal_loss_counts_only_the_positives_the_weight_keeps():
    logits = torch.tensor([1.5, -0.5, 0.3, -2.0, 0.7])
    targets = torch.tensor([1.0, 1.0, 0.0, 0.0, 1.0])
    weight = torch.tensor([1.0, 0.0, 1.0, 1.0, 0.0])  # drops two of the three positives
    alpha, gamma = 0.25, 2.0
    kept = 0.0
    for x, y, w in zip(logits.tolist(), targets.tolist(), weight.tolist()):
        p = 1 / (1 + math.exp(-x))
        p_t, a_t = (p, alpha) if y else (1 - p, 1 - alpha)
        kept += w * -a_t * (1 - p_t) ** gamma * math.log(p_t)
    # normalised by the one positive that stays supervised, not by all three
    assert focal_loss(logits, targets, alpha, gamma, weight).item() == pytest.approx(kept / 1.0, rel=1e-6)
    half = torch.tensor([0.5, 0.0, 1.0, 1.0, 0.5])
    part = sum(w * -a * (1 - pt) ** gamma * math.log(pt) for w, a, pt in (
        (0.5, alpha, 1 / (1 + math.exp(-1.5))), (1.0, 1 - alpha, 1 - 1 / (1 + math.exp(-0.3))),
        (1.0, 1 - alpha, 1 - 1 / (1 + math.exp(2.0))), (0.5, alpha, 1 / (1 + math.exp(-0.7)))))
    assert focal_loss(logits, targets, alpha, gamma, half).item() == pytest.approx(part / 1.0, rel=1e-6)


def test_predict_and_the_online_path_on_an_empty_or_out_of_range_cloud():
    from occmae_core.model.occmae import OccupancyMAE
    from occmae_core.online import OnlinePredictor

    model = OccupancyMAE(preset("realtime")).eval()
    for pts in (np.zeros((0, 4), np.float32), np.array([[80.0, 80.0, 0.0, 0.1], [0.0, 0.0, 50.0, 0.2]], np.float32)):
        pred = model.predict([torch.from_numpy(pts)])
        assert pred.encoded is None and not (torch.sigmoid(pred.logits) > 1e-6).any()
        res = OnlinePredictor(model, threshold=0.5).process(pts, want_bev_features=True)
        assert res.occupied_xyz.shape == (0, 3) and res.probabilities.shape == (0,)
        assert res.features.shape == (0, 128) and res.feature_xyz.shape == (0, 3)
        assert res.bev_features.shape == (256, 32, 32) and not res.bev_features.any()
        assert res.grid.shape == (256, 256) and res.grid.max() == 0


def _trained_like(decoder) -> None:
    """Give a DenseDecoder BatchNorm statistics and affine terms far from the identity, and a nonzero last layer
    (zero_init leaves it zero): folding mistakes then show in the logits."""
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for norm in (decoder.deconv1[1], decoder.deconv2[1]):
            n = len(norm.running_mean)
            norm.running_mean.copy_(torch.randn(n, generator=g))
            norm.running_var.copy_(torch.rand(n, generator=g) * 3 + 0.2)
            norm.running_var[:2] = 1e-4  # a near-constant channel: there BatchNorm's eps matters
            norm.weight.copy_(torch.randn(n, generator=g))
            norm.bias.copy_(torch.randn(n, generator=g))
        decoder.deconv3.weight.copy_(torch.randn(decoder.deconv3.weight.shape, generator=g) * 0.3)


@pytest.mark.parametrize("native_output_layer", [True, False])
def test_folded_dense_decoder_equals_the_module_with_its_batchnorm_statistics(native_output_layer, monkeypatch):
    import spconv.pytorch as spconv

    from occmae_core.model import native
    from occmae_core.model.decoders import DenseDecoder, FoldedDenseDecoder

    if native_output_layer and native.library() is None:
        pytest.skip(f"native kernels unavailable: {native.unavailable_reason()}")
    if not native_output_layer:
        monkeypatch.setattr(FoldedDenseDecoder, "NATIVE_MAX_CHANNELS", 0)
    decoder = DenseDecoder().eval()
    _trained_like(decoder)
    # two samples on an asymmetric grid (ny / 8 = 5, nx / 8 = 7), the second with other voxels than the first
    g = torch.Generator().manual_seed(0)
    cells = torch.cartesian_prod(torch.arange(2), torch.arange(2), torch.arange(5), torch.arange(7))
    keep = torch.rand(len(cells), generator=g) < 0.4
    indices = cells[keep].int()
    encoded = spconv.SparseConvTensor(torch.randn(len(indices), 128, generator=g), indices, [2, 5, 7], 2)
    with torch.no_grad():
        want = decoder(encoded)
    got = FoldedDenseDecoder(decoder)(encoded)
    assert got.shape == want.shape == (2, 41, 40, 56)
    assert torch.allclose(got, want, atol=1e-4 * float(want.abs().max()), rtol=0)
    assert not torch.allclose(want[0], want[1])  # the samples differ: a mix-up of the batch would show


def test_the_folded_decoder_decodes_only_the_columns_active_cells_reach_and_equals_the_whole_grid():
    import spconv.pytorch as spconv

    from occmae_core.model.decoders import DenseDecoder, FoldedDenseDecoder

    decoder = DenseDecoder().eval()
    _trained_like(decoder)
    folded = FoldedDenseDecoder(decoder)
    g = torch.Generator().manual_seed(3)
    ny8, nx8 = 12, 9  # an asymmetric stride-8 grid: 96 x 72 voxels
    # (b, z, y, x) of the active cells: one cell inside, the two extreme corners, an off-centre cluster, and
    # a batch of two whose samples lie far apart
    cases = {"one inside": [[0, 1, 6, 4]], "first corner": [[0, 0, 0, 0]], "last corner": [[0, 1, 11, 8]],
             "cluster": [[0, 0, 2, 5], [0, 1, 3, 6], [0, 0, 4, 5]], "batch": [[0, 0, 1, 1], [1, 1, 9, 6]]}
    for name, cells in cases.items():
        indices = torch.tensor(cells, dtype=torch.int32)
        batch = int(indices[:, 0].max()) + 1
        encoded = spconv.SparseConvTensor(torch.randn(len(cells), 128, generator=g).abs(), indices, [2, ny8, nx8],
                                          batch)
        y0, y1, x0, x1 = folded.active_columns(encoded)
        assert (y1 - y0) * (x1 - x0) < folded.FULL_SHARE * ny8 * nx8, name  # the cropped path runs
        whole = folded._decode(encoded.dense())
        got = folded(encoded)
        assert got.shape == whole.shape == (batch, 41, 8 * ny8, 8 * nx8)
        assert torch.allclose(got, whole, atol=1e-5 * float(whole.abs().max()), rtol=0), name
        # what the cells change reaches beyond their own columns, so the comparison covers the crop's edges
        empty = folded(spconv.SparseConvTensor(torch.zeros(0, 128), torch.zeros(0, 4, dtype=torch.int32),
                                               [2, ny8, nx8], batch))
        changed = (whole - empty).abs().amax(dim=(0, 1)) > 1e-4
        rows = torch.nonzero(changed.any(1)).squeeze(1)
        cell_rows = indices[:, 2].long() * 8
        assert int(rows.min()) < int(cell_rows.min()) or int(cell_rows.min()) == 0, name


def test_the_online_path_runs_the_folded_decoder_and_publishes_what_the_module_would():
    from occmae_core.model.decoders import FoldedDenseDecoder
    from occmae_core.model.occmae import OccupancyMAE
    from occmae_core.online import OnlinePredictor

    model = OccupancyMAE(preset("realtime")).eval()
    _trained_like(model.decoder)
    predictor = OnlinePredictor(model, threshold=0.5, encoder="float32")
    assert isinstance(predictor.fast_decoder, FoldedDenseDecoder)
    rng = np.random.default_rng(1)
    pts = np.concatenate([rng.uniform([-30, -20, -2, 0], [40, 25, 1, 1], (3000, 4)),
                          rng.uniform([5, 8, -2, 0], [9, 9, 1, 1], (500, 4))]).astype(np.float32)  # a wall
    got = predictor.occupancy_logits(pts)
    module = model.predict([torch.from_numpy(pts)], encoder=predictor.fast_encoder).logits[0]
    want = predictor._final_logits(module, predictor.in_range(pts))
    assert torch.allclose(got, want, atol=1e-4 * float(want.abs().max()), rtol=0)
    assert float(got.std()) > 0.1  # the decoder's output is not flat: the comparison has something to compare
