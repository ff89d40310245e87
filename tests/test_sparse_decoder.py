"""The sparse coarse-to-fine decoder: what it proposes, what it learns (in metres, on an asymmetric scene), and
that the node's sparse output path publishes exactly what the grid path would."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from occmae_core.checkpoint import load_model, model_checkpoint, save_atomic
from occmae_core.config import ConfigError, preset
from occmae_core.model.decoders import contains, pooled_keys
from occmae_core.model.occmae import EMPTY_LOGIT, OccupancyMAE, recalibrate_batchnorm
from occmae_core.online import OnlinePredictor
from occmae_core.voxelize import occupied_coords, voxel_centers


def _wall_scene(seed: int = 0) -> torch.Tensor:
    """A wall along y at x = +12 m (y from 2 to 9 m, z from -1.5 to 1.5 m) and a post at (-7, -4) m."""
    rng = np.random.default_rng(seed)
    wall = np.c_[np.full(4000, 12.0), rng.uniform(2, 9, 4000), rng.uniform(-1.5, 1.5, 4000)]
    post = np.c_[rng.normal(-7, 0.05, 800), rng.normal(-4, 0.05, 800), rng.uniform(-1.7, 0.5, 800)]
    xyz = np.concatenate([wall, post])
    return torch.from_numpy(np.c_[xyz, rng.uniform(0, 1, len(xyz))].astype(np.float32))


def _sparse_model(**decoder) -> OccupancyMAE:
    torch.manual_seed(0)
    config = preset("realtime").with_decoder("sparse")
    if decoder:
        config = config.merged({"decoder": decoder})
    return OccupancyMAE(config)


def test_training_keeps_every_true_voxel_at_every_level():
    """With the target given, every true cell within the encoder's stride-8 reach is proposed at every level, so
    every such positive is supervised (a true cell whose whole stride-8 neighbourhood is masked is out of reach,
    for the dense decoder's stride-8 features as much as here)."""
    model = _sparse_model().train()
    clouds = [_wall_scene(0), _wall_scene(1)[::2] + torch.tensor([0.0, -6.0, 0.0, 0.0])]
    out = model(clouds, torch.Generator().manual_seed(0))
    target = model.target_coords(clouds)
    assert [s.level for s in out.stages] == [3, 2, 1, 0]
    start = out.stages[0]
    reach = target[contains(pooled_keys(start.coords, 0, start.shape),
                            torch.cat([target[:, :1], target[:, 1:] >> 3], 1), start.shape)]
    assert 0.5 * len(target) < len(reach) < len(target)  # masking leaves some positives out of reach
    for s in out.stages[1:]:
        cells = torch.unique(torch.cat([reach[:, :1], reach[:, 1:] >> s.level], 1), dim=0)
        proposed = contains(pooled_keys(s.coords, 0, s.shape), cells, s.shape)
        assert proposed.all(), f"level {s.level}: {int((~proposed).sum())} true cells in reach not proposed"
    # children lie inside their parents' cells: every full-resolution proposal's level-1 cell was kept there
    final, level1 = out.stages[-1], out.stages[-2]
    parent = final.coords.clone()
    parent[:, 1:] >>= 1
    assert contains(pooled_keys(level1.coords, 0, level1.shape), parent, level1.shape).all()
    assert out.loss.requires_grad and torch.isfinite(out.loss)


def test_inference_prunes_below_the_threshold_and_within_the_budget():
    model = _sparse_model(max_keep=300).eval()
    clouds = [_wall_scene(0), _wall_scene(2)]
    voxels = model.voxelizer()(clouds, training=False)
    with torch.no_grad():
        stages, final = model.sparse_stages(*model.encode(voxels))
    for i, s in enumerate(stages[:-1]):
        for b in (0, 1):
            kept = stages[i + 1].coords
            parents = kept[kept[:, 0] == b].clone()
            parents[:, 1:] >>= 1
            assert len(torch.unique(parents, dim=0)) <= 300, f"level {s.level} sample {b} over the budget"
    assert torch.equal(final.coords, stages[-1].coords)


def test_the_sparse_decoder_learns_the_scene_in_metres_and_the_node_path_publishes_it():
    """Trained unmasked to reproduce one asymmetric scene, the published occupancy holds the wall at x = +12 m
    and the post at (-7, -4) m, and nothing at their mirror images; the node's sparse path equals its grid path."""
    model = _sparse_model()
    model.config = model.config.merged({"masking": {"ratios": [0.0, 0.0, 0.0]}, "loss": {"supervise": "all"}})
    scene = _wall_scene(0)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    for step in range(60):
        model.train()
        out = model([scene], torch.Generator().manual_seed(step))
        opt.zero_grad()
        out.loss.backward()
        opt.step()
    recalibrate_batchnorm(model, [[scene]])  # as pretraining ends
    model.eval()
    predictor = OnlinePredictor(model, threshold=0.5, keep_input=False, encoder="float32")
    res = predictor.process(scene.numpy())
    xyz = res.occupied_xyz
    assert len(xyz) > 100
    on_wall = (np.abs(xyz[:, 0] - 12.0) < 0.8) & (xyz[:, 1] > 1.5) & (xyz[:, 1] < 9.5)
    on_post = (np.hypot(xyz[:, 0] + 7.0, xyz[:, 1] + 4.0) < 0.8)
    assert (on_wall | on_post).mean() > 0.9, "published voxels away from the scene's surfaces"
    assert on_wall.sum() > 0.5 * len(torch.unique(model.target_coords([scene[scene[:, 0] > 10]]), dim=0))
    x, y = xyz[:, 0], xyz[:, 1]
    mirrored = ((np.abs(x + 12.0) < 1.0) & (np.abs(y - 5.5) < 3.5)) | ((np.abs(x - 12.0) < 1.0) & (np.abs(y + 5.5) < 3.5)) \
        | (np.hypot(x - 7.0, y - 4.0) < 0.8) | (np.hypot(x - 7.0, y + 4.0) < 0.8)
    assert not mirrored.any(), "voxels at a mirror image of the wall or the post"
    assert res.grid[int((5.0 + 51.2) / 0.4), int((12.0 + 51.2) / 0.4)] >= 50  # grid[y, x]: the wall at x 12, y 5
    # the node's sparse path and the grid path publish the same voxels and the same grid
    grid_xyz, grid_p, grid, _ = predictor._occupancy(predictor.occupancy_logits(scene.numpy()))
    order = lambda a: a[np.lexsort(a.T)]
    np.testing.assert_array_equal(order(grid_xyz), order(xyz))
    np.testing.assert_array_equal(grid, res.grid)
    kept = OnlinePredictor(model, threshold=0.5, keep_input=True, encoder="float32")
    sparse_res = kept.process(scene.numpy())
    dense_res = kept._occupancy(kept.occupancy_logits(scene.numpy()))
    np.testing.assert_array_equal(order(dense_res[0]), order(sparse_res.occupied_xyz))
    np.testing.assert_array_equal(dense_res[2], sparse_res.grid)
    # carving the sweep's own free space (here beyond 5 m, at a low threshold that publishes voxels in front of
    # the wall): both paths drop the same voxels, and only voxels the rays crossed
    low = OnlinePredictor(model, threshold=0.05, keep_input=True, encoder="float32")
    carving = OnlinePredictor(model, threshold=0.05, keep_input=True, encoder="float32", carve_beyond=5.0)
    uncarved, carved = low.process(scene.numpy()), carving.process(scene.numpy())
    # observed: exactly the published voxels that hold an input point (where the local map casts its rays)
    voxel = model.config.voxel
    flat = lambda c: set(((c[:, 0] * 1000 + c[:, 1]) * 1000 + c[:, 2]).tolist())
    inputs = flat(occupied_coords(scene[:, :3], voxel).long())
    published = occupied_coords(torch.from_numpy(uncarved.occupied_xyz), voxel).long()
    holds = [k in inputs for k in ((published[:, 0] * 1000 + published[:, 1]) * 1000 + published[:, 2]).tolist()]
    assert uncarved.observed.tolist() == holds and any(holds) and not all(holds)
    dense_carved = carving._occupancy(carving.occupancy_logits(scene.numpy()))
    np.testing.assert_array_equal(order(dense_carved[0]), order(carved.occupied_xyz))
    np.testing.assert_array_equal(dense_carved[2], carved.grid)
    kept_set = set(map(tuple, carved.occupied_xyz.tolist()))
    dropped = [p for p in map(tuple, uncarved.occupied_xyz.tolist()) if p not in kept_set]
    assert len(dropped) >= 1 and len(kept_set) < len(uncarved.occupied_xyz)  # (one, in front of the post)
    free = carving.carved(scene.numpy())
    assert all(free[occupied_coords(torch.tensor([p]), model.config.voxel)[0].long().unbind()] for p in dropped)


def test_unproposed_voxels_are_empty_in_the_grid_and_the_checkpoint_round_trips(tmp_path):
    model = _sparse_model().eval()
    scene = _wall_scene(3)
    voxels = model.voxelizer()([scene], training=False)
    with torch.no_grad():
        enc, multi = model.encode(voxels)
        sparse = model.decode_sparse(enc, multi)
        grid = model.decode(enc, multi)
    assert grid.shape == model.grid_shape(1)
    c = sparse.coords
    assert torch.equal(grid[c[:, 0], c[:, 1], c[:, 2], c[:, 3]], sparse.logits)
    assert int((grid != EMPTY_LOGIT).sum()) == len(torch.unique(c, dim=0))
    # untrained (last head zero): each proposal's logit is the prior plus shortcut_init per visible voxel among its
    # 26 neighbours and itself, as with the dense decoder
    dc = model.config.decoder
    prior = float(torch.logit(torch.tensor(dc.prior_probability)))
    visible = torch.zeros(model.grid_shape(1), dtype=torch.bool)
    v = voxels.coords.long()
    visible[v[:, 0], v[:, 1], v[:, 2], v[:, 3]] = True
    count = torch.nn.functional.conv3d(visible.float()[:, None], torch.ones(1, 1, 3, 3, 3), padding=1)[:, 0]
    want = prior + dc.shortcut_init * count[c[:, 0], c[:, 1], c[:, 2], c[:, 3]]
    assert torch.allclose(sparse.logits, want, atol=1e-4)
    save_atomic(model_checkpoint(model), tmp_path / "sparse.pth")
    loaded, _ = load_model(tmp_path / "sparse.pth")
    assert loaded.config.decoder.kind == "sparse"
    with torch.no_grad():
        again = loaded.decode_sparse(*loaded.encode(voxels))
    assert torch.equal(again.coords, sparse.coords) and torch.allclose(again.logits, sparse.logits)
    # the node's sparse path publishes the input's own voxels, which this decoder puts below 0.5 (a negative
    # shortcut: every proposal below the prior), exactly as the grid path does
    model.shortcut.weight.data.fill_(-1.0)
    kept = OnlinePredictor(model, threshold=0.5, keep_input=True, encoder="float32").process(scene.numpy())
    alone = OnlinePredictor(model, threshold=0.5, keep_input=False, encoder="float32").process(scene.numpy())
    predictor = OnlinePredictor(model, threshold=0.5, keep_input=True, encoder="float32")
    grid_xyz, _, grid2d, _ = predictor._occupancy(predictor.occupancy_logits(scene.numpy()))
    order = lambda a: a[np.lexsort(a.T)]
    np.testing.assert_array_equal(order(kept.occupied_xyz), order(grid_xyz))
    np.testing.assert_array_equal(kept.grid, grid2d)
    inputs = voxel_centers(occupied_coords(scene[:, :3], model.config.voxel), model.config.voxel).numpy()
    assert len(alone.occupied_xyz) == 0
    np.testing.assert_allclose(order(kept.occupied_xyz), order(inputs), atol=1e-5)


def test_it_takes_grids_the_dense_decoder_cannot():
    """30 layers and an x extent that is not a multiple of 8 voxels: the dense decoder refuses, the sparse one
    trains and predicts."""
    grid = {"voxel": {"point_cloud_range": [-20.0, -16.0, -3.0, 30.4, 16.0, 3.0], "voxel_size": [0.4, 0.4, 0.2]}}
    with pytest.raises(ConfigError, match="40 voxels high"):
        preset("realtime").merged(grid)
    config = preset("realtime").with_decoder("sparse").merged(grid)
    assert config.voxel.grid_size == (126, 80, 30)
    model = OccupancyMAE(config)
    out = model([_wall_scene(0)], torch.Generator().manual_seed(0))
    out.loss.backward()
    assert torch.isfinite(out.loss)
    model.eval()
    res = OnlinePredictor(model, threshold=0.01, encoder="float32").process(_wall_scene(1).numpy())
    assert res.grid.shape == (80, 126)


def test_config_names_what_the_sparse_decoder_does_not_take():
    with pytest.raises(ConfigError, match="masked_and_free"):
        preset("realtime").with_decoder("sparse").merged({"loss": {"supervise": "masked"}})
    with pytest.raises(ConfigError, match="choose dense or sparse"):
        preset("realtime").merged({"decoder": {"kind": "octree"}})


def test_the_online_loss_trains_every_level_and_the_shortcut_the_node_adds():
    """The online stage's sparse loss reaches every level's head and the shortcut: inference adds the shortcut,
    so a loss without it trains a decoder the node never runs (found: ECE 0.13 on held-out drives)."""
    from occmae_core.train.online import sparse_online_loss
    from occmae_core.truth import OccupancyTruth, voxel_hits

    model = _sparse_model().eval()
    scene = _wall_scene(0)
    observed = voxel_hits(scene[::2], model.config.voxel)  # half the points in, the whole scene the truth
    occupied = voxel_hits(scene, model.config.voxel)
    free = torch.zeros_like(occupied)
    free[:, :, : free.shape[2] // 2] = True
    free &= ~occupied
    voxels = model.visible_voxels([scene[::2]], training=False, ratios=(0.0,))
    with torch.no_grad():
        encoded, multi = model.encode(voxels)
    model.decoder.train()
    loss = sparse_online_loss(model, encoded, multi, OccupancyTruth(occupied, free, 3), observed)
    loss.backward()
    assert model.shortcut.weight.grad is not None and model.shortcut.weight.grad.abs().sum() > 0
    for head in model.decoder.heads:
        assert head.bias.grad is not None and head.bias.grad.abs().sum() > 0


def test_the_shortcut_without_a_grid_equals_the_grid_it_replaces(monkeypatch):
    """On volumes beyond DENSE_TABLE_LIMIT cells the shortcut is read at the proposals through the visible voxels'
    index; with different weights per band and offset it must give exactly what add_to's grid holds there."""
    from occmae_core.model import occmae as occmae_module
    from occmae_core.model.fast_encoder import LevelIndex

    model = _sparse_model().eval()
    with torch.no_grad():
        model.shortcut.weight.copy_(torch.randn(model.shortcut.weight.shape, generator=torch.Generator().manual_seed(1)))
    far = _wall_scene(0) + torch.tensor([30.0, 10.0, 0.0, 0.0])  # the wall crosses the 30 m and 50 m band edges
    voxels = model.voxelizer()([torch.cat([_wall_scene(0), far])], training=False)
    with torch.no_grad():
        _, final = model.sparse_stages(*model.encode(voxels))
    index = LevelIndex(voxels.coords.long(), model.config.voxel.sparse_shape, 1)
    c = final.coords
    grid = model.shortcut.add_to(torch.zeros(model.grid_shape(1)), voxels.coords)[c[:, 0], c[:, 1], c[:, 2], c[:, 3]]
    monkeypatch.setattr(occmae_module, "DENSE_TABLE_LIMIT", 0)
    with torch.no_grad():
        without_grid = model.shortcut.at(c, index)
    assert (grid != 0).sum() > 100
    assert torch.allclose(without_grid, grid, atol=1e-5)


@pytest.mark.parametrize("autocast", [False, True])
def test_inference_on_the_native_kernels_equals_the_pytorch_path(autocast, monkeypatch):
    """Under no_grad the refinement convolutions and the lookups (skip features, the input's cells kept) run on
    the native kernels: the same proposals at every level
    and the same logits as the PyTorch gather-GEMM (float32 within 1e-4 of the largest; under bfloat16 autocast,
    as the node runs it, every level's logits within 3e-2 of the largest where both propose), on a batch of two
    asymmetric scenes with BatchNorm statistics that are not the identity."""
    from occmae_core.model import native

    if native.library() is None:
        pytest.skip(f"native kernels unavailable: {native.unavailable_reason()}")
    if autocast and not native.has_bf16():
        pytest.skip("the processor has no AVX-512-BF16: the native build has no bfloat16 kernels")
    model = _sparse_model().eval()
    g = torch.Generator().manual_seed(4)
    for m in model.decoder.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.2)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
    clouds = [_wall_scene(0), _wall_scene(3)[::2] + torch.tensor([-3.0, 5.0, 0.0, 0.0])]
    voxels = model.voxelizer()(clouds, training=False)

    with torch.no_grad():
        encoded = model.encode(voxels)

    def stages():
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            return model.sparse_stages(*encoded)[0]

    calls = []
    real_conv = native.conv
    monkeypatch.setattr(native, "conv", lambda *a, **k: calls.append(1) or real_conv(*a, **k))
    fast = stages()
    assert len(calls) == 3, "the three refinement convolutions ran on the native kernel"
    monkeypatch.setattr(native, "library", lambda: None)  # every step on PyTorch: maps, lookups, shortcut
    slow = stages()
    for a, b in zip(fast, slow):
        if not autocast:
            assert torch.equal(a.coords, b.coords), f"level {a.level}: other proposals"
            err = float((a.logits.float() - b.logits.float()).abs().max() / b.logits.float().abs().max())
            assert err < 1e-4, f"level {a.level}: {err:.1e}"
        else:  # bfloat16 rounding may move a proposal across the threshold: compare where both propose
            nz, ny, nx = a.shape
            key = lambda s: ((s.coords[:, 0] * nz + s.coords[:, 1]) * ny + s.coords[:, 2]) * nx + s.coords[:, 3]
            ka, kb = key(a), key(b)
            common, ia, ib = np.intersect1d(ka.numpy(), kb.numpy(), return_indices=True)
            assert len(common) >= 0.98 * max(len(ka), len(kb)), f"level {a.level}"
            la, lb = a.logits.float()[ia], b.logits.float()[ib]
            assert float((la - lb).abs().max() / lb.abs().max()) < 3e-2, f"level {a.level}"
