"""The inference encoder (its PyTorch gather-GEMM backend and its native C++ kernels) against spconv's own forward
pass: same voxels at every stride, features within the stated tolerance (float32 1e-5, bfloat16 1e-2 of the
largest feature), on an asymmetric scene and with BatchNorm statistics that make folding matter; the native
kernels' maps against the PyTorch ones, their convolution against a float64 reference, and their fallback."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from occmae_core.config import preset
from occmae_core.model import fast_encoder, native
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


def _need(backend: str, dtype: torch.dtype = torch.float32) -> None:
    """Skip, saying why, where the native kernels cannot be had on this machine."""
    if backend == "native":
        if native.library() is None:
            pytest.skip(f"native kernels unavailable: {native.unavailable_reason()}")
        if dtype == torch.bfloat16 and not native.has_bf16():
            pytest.skip("the processor has no AVX-512-BF16: the native build has no bfloat16 kernels")


@pytest.fixture
def hash_lookups():
    """Native lookups through the hash, as grids beyond the dense table's 2 ** 24 cells (kitti preset) use."""
    was = native.set_dense_cells(0)
    yield
    native.set_dense_cells(was)


@pytest.mark.parametrize("dtype, tolerance", [(torch.float32, 1e-5), (torch.bfloat16, 1e-2)])
@pytest.mark.parametrize("dense_table", [True, False])
@pytest.mark.parametrize("backend", ["torch", "native"])
def test_fast_encoder_matches_spconv_at_every_stride(dtype, tolerance, dense_table, backend, monkeypatch, request):
    _need(backend, dtype)
    if not dense_table:  # the lookups that grids beyond the dense tables' limits (kitti preset) use
        monkeypatch.setattr(fast_encoder, "DENSE_TABLE_LIMIT", 0)
        if backend == "native":
            request.getfixturevalue("hash_lookups")
    torch.manual_seed(0)
    model = _trained_looking(OccupancyMAE(preset("realtime")))
    clouds = [_scene(), _scene()[::3] + torch.tensor([3.0, -2.0, 0.0, 0.0])]  # batch of two different clouds
    voxels = model.voxelizer()(clouds, training=False)
    with torch.no_grad():
        ref, ref_multi = model.encode(voxels)
    encoder = FastEncoder(model.encoder, dtype, backend)
    assert encoder.backend == backend
    out, multi = encoder(voxels.features, voxels.coords, voxels.batch_size)
    assert tuple(out.spatial_shape) == tuple(ref.spatial_shape)
    for name, a, b in [("out", ref, out)] + [(k, ref_multi[k], multi[k]) for k in ref_multi]:
        ka, fa = _canonical(a)
        kb, fb = _canonical(b)
        assert torch.equal(ka, kb), f"{name}: {len(ka)} voxels from spconv, {len(kb)} here"
        assert fb.dtype == torch.float32
        err = float((fa - fb).abs().max() / fa.abs().max())
        assert err < tolerance, f"{name}: largest difference {err:.2e} of the largest feature"


@pytest.mark.parametrize("backend", ["torch", "native"])
def test_fast_encoder_matches_spconv_at_the_grid_edges(backend):
    """Points in the corner voxels of the grid (taps that reach off the grid on every axis) and one near the top."""
    _need(backend)
    model = _trained_looking(OccupancyMAE(preset("realtime")))
    r = model.config.voxel.point_cloud_range
    corners = torch.tensor([[r[0] + 0.1, r[1] + 0.1, r[2] + 0.05, 0.5], [r[3] - 0.1, r[4] - 0.1, r[5] - 0.05, 0.2],
                            [r[3] - 0.1, r[1] + 0.1, r[2] + 0.05, 0.9], [1.3, -2.1, r[5] - 0.3, 0.4]])
    voxels = model.voxelizer()([corners], training=False)
    with torch.no_grad():
        ref, ref_multi = model.encode(voxels)
    out, multi = FastEncoder(model.encoder, backend=backend)(voxels.features, voxels.coords, 1)
    for name, a, b in [("out", ref, out)] + [(k, ref_multi[k], multi[k]) for k in ref_multi]:
        ka, fa = _canonical(a)
        kb, fb = _canonical(b)
        assert torch.equal(ka, kb), name
        assert torch.allclose(fa, fb, atol=1e-5, rtol=1e-4), name


@pytest.mark.parametrize("dense_table", [True, False])
def test_native_kernel_maps_equal_the_pytorch_maps(dense_table, request):
    """Submanifold and strided maps, level by level down the encoder, exactly as the PyTorch path builds them
    (same output voxels in the same (b, z, y, x) order, same rows), on a batch of two asymmetric clouds."""
    _need("native")
    if not dense_table:
        request.getfixturevalue("hash_lookups")
    model = OccupancyMAE(preset("realtime")).eval()
    voxels = model.voxelizer()([_scene(), _scene()[::2] + torch.tensor([-4.0, 6.0, 0.5, 0.0])], training=False)
    coords = voxels.coords.to(torch.int32).contiguous()
    index = fast_encoder.LevelIndex(coords, tuple(model.encoder.sparse_shape), 2)
    shape = tuple(model.encoder.sparse_shape)
    strided = [(conv.kernel, conv.stride, conv.padding) for stage in FastEncoder(model.encoder, backend="torch").stages
               for conv in stage if not conv.submanifold]
    assert len(strided) == 4
    for kernel, stride, padding in strided:
        sub = native.conv_map(coords, coords, shape, (3, 3, 3), (1, 1, 1), (1, 1, 1))
        assert torch.equal(sub, fast_encoder.submanifold_map(index, (3, 3, 3)).to(torch.int32))
        out_index, nbr = fast_encoder.strided_map(index, kernel, stride, padding)
        out_shape = out_index.shape
        out_coords = native.strided_outputs(coords, out_shape, kernel, stride, padding)
        assert torch.equal(out_coords, out_index.coords.to(torch.int32)), f"outputs of the {stride} convolution"
        got = native.conv_map(coords, out_coords, shape, kernel, stride, padding)
        assert torch.equal(got, nbr.to(torch.int32)), f"rows of the {stride} convolution"
        index, coords, shape = out_index, out_coords, out_shape


def _reference_conv(x, nbr, weight, bias, relu):
    """float64 sum over present taps of x[nbr[:, t]] @ weight[t] (+ bias, ReLU)."""
    n = len(x)
    padded = torch.cat([x.double(), torch.zeros(1, x.shape[1], dtype=torch.float64)])
    out = bias.double() + torch.einsum("mkc,kcd->md", padded[nbr.long().clamp(max=n)], weight.double())
    return out.relu() if relu else out


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("c_in, c_out", [(4, 16), (3, 32), (16, 64), (32, 128), (64, 64)])
def test_native_convolution_matches_a_float64_reference(dtype, c_in, c_out):
    """Random features, 27 taps of which a random 60 % are absent (row N), each output channel count the kernels
    have; float32 within 1e-5 and bfloat16 within 1e-2 of the largest output (the reference sees the same
    bfloat16-rounded inputs), with and without ReLU. An odd C_in runs through pack_weight's zero channel."""
    _need("native", dtype)
    g = torch.Generator().manual_seed(c_in * 1000 + c_out)
    n, m, k = 700, 900, 27
    x = torch.randn(n, c_in, generator=g)
    nbr = torch.randint(0, n, (m, k), generator=g, dtype=torch.int32)
    nbr[torch.rand(m, k, generator=g) < 0.6] = n
    nbr[:7] = n  # outputs with no present tap at all: bias alone
    bad = nbr.clone()
    bad[7:9, :3] = torch.tensor([n + 5, -1, 1 << 30], dtype=torch.int32)  # rows beyond x read as absent
    weight = torch.randn(k, c_in, c_out, generator=g) / (k * c_in) ** 0.5
    bias = torch.randn(c_out, generator=g)
    if dtype == torch.bfloat16:
        x, weight = x.bfloat16().float(), weight.bfloat16().float()
    for relu in (False, True):
        xin = x.to(dtype)
        if dtype == torch.bfloat16 and c_in % 2:
            xin = torch.cat([xin, xin.new_zeros(n, 1)], dim=1)
        got = native.conv(xin.contiguous(), nbr, native.pack_weight(weight, dtype), bias, relu)
        assert got.dtype == dtype and got.shape == (m, c_out)
        want = _reference_conv(x, nbr, weight, bias, relu)
        err = float((got.double() - want).abs().max() / want.abs().max())
        assert err < (1e-5 if dtype == torch.float32 else 1e-2), f"relu={relu}: {err:.2e}"
        assert torch.allclose(got[:7].double(), want[:7], atol=1e-2), "an output with no present tap is its bias"
        clean = bad.clone()
        clean[7:9, :3] = n
        assert torch.equal(native.conv(xin.contiguous(), bad, native.pack_weight(weight, dtype), bias, relu),
                           native.conv(xin.contiguous(), clean, native.pack_weight(weight, dtype), bias, relu))


def test_native_kernels_reject_wrong_buffers():
    """A wrong dtype, shape or channel count is a ValueError that names it, not a read of the wrong memory."""
    _need("native")
    x = torch.zeros(10, 16)
    nbr = torch.full((5, 27), 10, dtype=torch.int32)
    w, b = torch.zeros(27, 16, 32), torch.zeros(32)
    with pytest.raises(ValueError, match="x: float32 or bfloat16"):
        native.conv(x.double(), nbr, w, b, True)
    with pytest.raises(ValueError, match="neighbours"):
        native.conv(x, nbr.long(), w, b, True)
    with pytest.raises(ValueError, match=r"weight: expected shape \(27, 16, 32\)"):
        native.conv(x, nbr, torch.zeros(27, 8, 32), b, True)
    with pytest.raises(ValueError, match="24 output channels"):
        native.conv(x, nbr, torch.zeros(27, 16, 24), torch.zeros(24), True)
    with pytest.raises(ValueError, match="in_coords"):
        native.conv_map(torch.zeros(3, 4, dtype=torch.int64), torch.zeros(3, 4, dtype=torch.int32), (4, 4, 4),
                        (3, 3, 3), (1, 1, 1), (1, 1, 1))


@pytest.fixture
def fresh_native(monkeypatch, tmp_path):
    """The native module as before its first use, building into an empty cache folder."""
    monkeypatch.setenv("OCCMAE_CACHE", str(tmp_path))
    for name, value in (("_lib", None), ("_reason", None), ("_tried", False)):
        monkeypatch.setattr(native, name, value)
    return tmp_path / "native"


def test_a_failed_native_build_falls_back_to_pytorch_and_says_why(fresh_native, monkeypatch):
    monkeypatch.setenv("CXX", "false")  # a compiler that fails
    assert native.library() is None
    assert "false failed on" in native.unavailable_reason() and "sparse_conv.cpp" in native.unavailable_reason()
    assert not list(fresh_native.glob("*")), "a failed build leaves nothing in the cache"
    model = OccupancyMAE(preset("realtime")).eval()
    assert FastEncoder(model.encoder).backend == "torch"
    with pytest.raises(RuntimeError, match="native backend cannot run this encoder: false failed"):
        FastEncoder(model.encoder, backend="native")


def test_native_kernels_can_be_turned_off(fresh_native, monkeypatch):
    monkeypatch.setenv("OCCMAE_NATIVE", "0")
    assert native.library() is None and native.unavailable_reason() == "turned off by OCCMAE_NATIVE=0"
    assert FastEncoder(OccupancyMAE(preset("realtime")).encoder).backend == "torch"


def test_native_build_is_cached_by_source_and_processor(fresh_native):
    if native.library() is None:
        pytest.skip(f"native kernels unavailable: {native.unavailable_reason()}")
    built = list(fresh_native.glob("sparse_conv-*.so"))
    assert len(built) == 1, "one library, named by its hash"
    stamp = built[0].stat().st_mtime_ns
    for name, value in (("_lib", None), ("_tried", False)):
        setattr(native, name, value)
    assert native.library() is not None
    assert built[0].stat().st_mtime_ns == stamp, "a second process loads the cached build, it does not rebuild"


@pytest.mark.parametrize("c_in, c_out, shape, stride, padding, output_padding, kernel", [
    (8, 1, (5, 6, 9), (3, 2, 2), (1, 1, 1), (1, 1, 1), (3, 3, 3)),  # the dense decoder's output layer, small grid
    (6, 3, (3, 7, 4), (4, 2, 1), (1, 0, 1), (1, 1, 0), (3, 3, 3)),  # a z stride beyond the kernel: rows, no tap
    (2, 2, (4, 3, 5), (1, 3, 2), (0, 2, 1), (0, 2, 1), (3, 3, 3)),  # stride 1, a padding beyond what x reaches
    (3, 1, (2, 3, 170), (1, 1, 2), (1, 1, 1), (0, 0, 1), (3, 3, 3)),  # rows of 340: several register segments
    (4, 2, (3, 4, 29), (2, 1, 3), (1, 2, 2), (1, 0, 2), (2, 4, 5)),  # 5 x taps: a segment of 3, then one of 2
    (5, 3, (2, 5, 41), (1, 2, 1), (0, 1, 0), (0, 1, 0), (1, 3, 1)),  # 1 x tap, 12 accumulators of it
])
def test_native_transposed_convolution_equals_pytorchs(c_in, c_out, shape, stride, padding, output_padding,
                                                       kernel):
    """Two samples, asymmetric grids, strides and kernels, with and without bias and ReLU, against
    F.conv_transpose3d."""
    _need("native")
    g = torch.Generator().manual_seed(sum(shape))
    x = torch.randn(2, c_in, *shape, generator=g)
    w = torch.randn(c_in, c_out, *kernel, generator=g)
    for bias in (torch.randn(c_out, generator=g), None):
        for relu in (False, True):
            want = torch.nn.functional.conv_transpose3d(x, w, bias, stride, padding, output_padding)
            want = want.relu() if relu else want
            got = native.conv_transpose3d(x, w, bias, stride, padding, output_padding, relu)
            assert got.shape == want.shape
            assert torch.allclose(got, want, atol=1e-5 * float(want.abs().max()), rtol=0), (bias is None, relu)
            assert not torch.allclose(got[0], got[1])


def test_the_build_for_a_processor_without_avx512_gives_the_same_results(fresh_native, monkeypatch):
    """The kernels as built for an AVX2-only processor (x86-64-v3: the plain-loop paths, no bfloat16): maps,
    convolution and transposed convolution pass the same checks as the AVX-512 build."""
    monkeypatch.setenv(native.TARGET_VARIABLE, "x86-64-v3")
    if native.library() is None:
        pytest.skip(f"no x86-64-v3 build here: {native.unavailable_reason()}")
    assert not native.has_bf16()
    test_native_kernel_maps_equal_the_pytorch_maps(True, None)
    for c_in, c_out in ((3, 32), (64, 64)):
        test_native_convolution_matches_a_float64_reference(torch.float32, c_in, c_out)
    test_native_transposed_convolution_equals_pytorchs(3, 1, (2, 3, 170), (1, 1, 2), (1, 1, 1), (0, 0, 1), (3, 3, 3))
    test_native_transposed_convolution_equals_pytorchs(6, 3, (3, 7, 4), (4, 2, 1), (1, 0, 1), (1, 1, 0), (3, 3, 3))
    test_native_transposed_convolution_equals_pytorchs(4, 2, (3, 4, 29), (2, 1, 3), (1, 2, 2), (1, 0, 2), (2, 4, 5))


@pytest.mark.parametrize("dense_table", [True, False])
def test_native_lookups_leave_voxels_off_the_grid_out(dense_table, request):
    """A table voxel one cell beyond the grid (z = nz, x = nx) must not alias an in-grid cell of the next row or
    sample: in a dense table (b, nz, y, x) is the cell of (b + 1, 0, y, x)."""
    _need("native")
    if not dense_table:
        request.getfixturevalue("hash_lookups")
    nz, ny, nx = 4, 5, 6
    table = torch.tensor([[0, 0, 0, 0], [0, nz, 2, 3], [0, 1, 1, nx], [1, 3, 3, 3]], dtype=torch.int32)
    query = torch.tensor([[1, 0, 2, 3], [0, 1, 2, 0], [0, 0, 0, 0], [1, 3, 3, 3]], dtype=torch.int32)
    rows = native.conv_map(table, query, (nz, ny, nx), (1, 1, 1), (1, 1, 1), (0, 0, 0))[:, 0]
    assert rows.tolist() == [4, 4, 0, 3]
