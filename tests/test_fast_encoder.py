"""The PyTorch gather-GEMM inference encoder against spconv's own forward pass: same voxels at every stride,
features within the stated tolerance (float32 1e-5, bfloat16 1e-2 of the largest feature), on an asymmetric
scene and with BatchNorm statistics that make folding matter."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from occmae_core.config import preset
from occmae_core.model import fast_encoder
from occmae_core.model.fast_encoder import FastEncoder
from occmae_core.model.occmae import OccupancyMAE


def _scene() -> torch.Tensor:
    """A wall at x = 12 m (y 2..9 m), a post at (-7, -4) m and a ground patch: nothing symmetric in x, y or z."""
    rng = np.random.default_rng(5)
    wall = np.c_[np.full(3000, 12.0), rng.uniform(2, 9, 3000), rng.uniform(-1.5, 1.5, 3000)]
    post = np.c_[rng.normal(-7, 0.1, 600), rng.normal(-4, 0.1, 600), rng.uniform(-1.7, 0.5, 600)]
    ground = np.c_[rng.uniform(-20, 30, 4000), rng.uniform(-15, 5, 4000), np.full(4000, -1.73)]
    xyz = np.concatenate([wall, post, ground]) + rng.normal(0, 0.02, (7600, 3))
    return torch.from_numpy(np.c_[xyz, rng.uniform(0, 1, len(xyz))].astype(np.float32))


def _trained_looking(model: OccupancyMAE) -> OccupancyMAE:
    """Random BatchNorm statistics and affine terms: with the defaults (mean 0, var 1) folding is nearly a no-op."""
    g = torch.Generator().manual_seed(0)
    for m in model.encoder.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            n = m.num_features
            m.running_mean.copy_(torch.randn(n, generator=g) * 0.3)
            m.running_var.copy_(torch.rand(n, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(n, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(n, generator=g) * 0.2)
    return model.eval()


def _canonical(t) -> tuple[torch.Tensor, torch.Tensor]:
    """(keys, features) sorted by voxel key: the two implementations list voxels in different orders."""
    k = t.indices.long()
    nz, ny, nx = t.spatial_shape
    key = ((k[:, 0] * nz + k[:, 1]) * ny + k[:, 2]) * nx + k[:, 3]
    order = torch.argsort(key)
    return key[order], t.features[order]


@pytest.mark.parametrize("dtype, tolerance", [(torch.float32, 1e-5), (torch.bfloat16, 1e-2)])
@pytest.mark.parametrize("dense_table", [True, False])
def test_fast_encoder_matches_spconv_at_every_stride(dtype, tolerance, dense_table, monkeypatch):
    if not dense_table:  # the sorted-search lookup that grids beyond DENSE_TABLE_LIMIT cells (kitti preset) use
        monkeypatch.setattr(fast_encoder, "DENSE_TABLE_LIMIT", 0)
    torch.manual_seed(0)
    model = _trained_looking(OccupancyMAE(preset("realtime")))
    clouds = [_scene(), _scene()[::3] + torch.tensor([3.0, -2.0, 0.0, 0.0])]  # batch of two different clouds
    voxels = model.voxelizer()(clouds, training=False)
    with torch.no_grad():
        ref, ref_multi = model.encode(voxels)
    out, multi = FastEncoder(model.encoder, dtype)(voxels.features, voxels.coords, voxels.batch_size)
    assert tuple(out.spatial_shape) == tuple(ref.spatial_shape)
    for name, a, b in [("out", ref, out)] + [(k, ref_multi[k], multi[k]) for k in ref_multi]:
        ka, fa = _canonical(a)
        kb, fb = _canonical(b)
        assert torch.equal(ka, kb), f"{name}: {len(ka)} voxels from spconv, {len(kb)} here"
        assert fb.dtype == torch.float32
        err = float((fa - fb).abs().max() / fa.abs().max())
        assert err < tolerance, f"{name}: largest difference {err:.2e} of the largest feature"


def test_fast_encoder_matches_spconv_at_the_grid_edges():
    """Points in the corner voxels of the grid (taps that reach off the grid on every axis) and one near the top."""
    model = _trained_looking(OccupancyMAE(preset("realtime")))
    r = model.config.voxel.point_cloud_range
    corners = torch.tensor([[r[0] + 0.1, r[1] + 0.1, r[2] + 0.05, 0.5], [r[3] - 0.1, r[4] - 0.1, r[5] - 0.05, 0.2],
                            [r[3] - 0.1, r[1] + 0.1, r[2] + 0.05, 0.9], [1.3, -2.1, r[5] - 0.3, 0.4]])
    voxels = model.voxelizer()([corners], training=False)
    with torch.no_grad():
        ref, ref_multi = model.encode(voxels)
    out, multi = FastEncoder(model.encoder)(voxels.features, voxels.coords, 1)
    for name, a, b in [("out", ref, out)] + [(k, ref_multi[k], multi[k]) for k in ref_multi]:
        ka, fa = _canonical(a)
        kb, fb = _canonical(b)
        assert torch.equal(ka, kb), name
        assert torch.allclose(fa, fb, atol=1e-5, rtol=1e-4), name
