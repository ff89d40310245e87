"""The rolling local map, worked by hand in metres: where a return lands under a rotated pose, what its ray
clears, how many clouds a vacated voxel takes to read free, the decay, the window that follows the sensor, the
planner's grid. ``occmae eval --map`` end to end: tests/test_quick_starts.py, on the README's own commands."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from occmae_core.config import ConfigError, MapConfig, OccMAEConfig
from occmae_core.local_map import FREE, OCCUPIED, UNKNOWN, LocalMap

VOXEL = (0.4, 0.4, 0.2)


@pytest.fixture(autouse=True, params=[None, False], ids=["native", "pytorch"])
def path(request, monkeypatch):
    """Every test on both paths of the map's steps: the native kernels' (where they build) and PyTorch's."""
    import occmae_core.local_map as module

    if request.param is None and module.native.library() is None:
        pytest.skip("the native kernels do not build here")
    real = module.LocalMap.__init__
    monkeypatch.setattr(module.LocalMap, "__init__",
                        lambda self, *a, **k: real(self, *a, **{"use_native": request.param, **k}))
    return request.param


def pose(x: float, y: float, z: float, yaw_deg: float = 0.0) -> np.ndarray:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    m = np.eye(4)
    m[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    m[:3, 3] = (x, y, z)
    return m


def points(*xyz) -> np.ndarray:
    return np.array(xyz, np.float32).reshape(-1, 3)


def returns(*xyz) -> tuple[np.ndarray, np.ndarray]:
    """A cloud of these returns (sensor frame, m) and no completion."""
    return points(*xyz), points()


def completions(*xyz) -> tuple[np.ndarray, np.ndarray]:
    """A cloud without returns whose output completes these voxel centres (sensor frame, m)."""
    return points(), points(*xyz)


def occupied_at(m: LocalMap, *world) -> list[bool]:
    return m.sample(np.array(world, np.float64).reshape(-1, 3))[0].tolist()


def known_at(m: LocalMap, *world) -> list[bool]:
    return m.sample(np.array(world, np.float64).reshape(-1, 3))[1].tolist()


def test_a_return_lands_where_the_rotated_pose_puts_it_and_its_ray_reads_free():
    m = LocalMap(VOXEL)
    # the sensor at (100, -20, 1.8) turned 90 degrees left: its +x is the world's +y
    m.fuse(*returns([6.1, 1.3, -0.5], [6.15, 1.35, -0.5]), pose(100.0, -20.0, 1.8, 90.0))  # one voxel, one ray
    hit = np.array([100.0 - 1.3, -20.0 + 6.1, 1.3])
    assert occupied_at(m, hit) == [True]
    assert occupied_at(m, [100.0 + 1.3, -20.0 + 6.1, 1.3], [100.0 + 6.1, -20.0 + 1.3, 1.3]) == [False, False]
    on_ray = np.array([100.0, -20.0, 1.8]) + 0.5 * (hit - [100.0, -20.0, 1.8])
    assert known_at(m, on_ray) == [True] and occupied_at(m, on_ray) == [False]
    beyond = np.array([100.0, -20.0, 1.8]) + 1.5 * (hit - [100.0, -20.0, 1.8])
    assert known_at(m, beyond) == [False]
    xyz, p = m.occupied()
    assert len(xyz) == 1 and np.all(np.abs(xyz[0] - hit) <= np.array(VOXEL) / 2 + 1e-5)
    assert p[0] == pytest.approx(1 / (1 + math.exp(-0.85)), abs=1e-6)


def test_returns_land_in_the_map_voxel_they_lie_in_whatever_the_sensors_own_lattice():
    # the sensor 0.25 m off the map's lattice (0.4 m voxels) and turned 30 degrees: its lattice and the map's
    # disagree, and a voxel of the sensor's lattice straddles two of the map's
    m = LocalMap(VOXEL)
    sensor = pose(0.25, -0.1, 0.05, 30.0)
    near, far = np.array([4.85, 0.12, 0.1]), np.array([5.3, 0.12, 0.1])
    m.fuse(*returns(near, far), sensor)
    world = [sensor[:3, :3] @ p + sensor[:3, 3] for p in (near, far)]
    assert occupied_at(m, *world) == [True, True]
    cells = {tuple(np.floor(w / np.array(VOXEL)).astype(int)) for w in world}
    assert len(m.occupied()[0]) == len(cells) == 2  # one map voxel per return's own voxel, nothing beside them
    for w in world:
        for step in ((0.4, 0, 0), (-0.4, 0, 0), (0, 0.4, 0), (0, -0.4, 0)):
            assert occupied_at(m, w + np.array(step))[0] == (tuple(np.floor((w + step) / np.array(VOXEL)).astype(int)) in cells)


def test_a_vacated_voxel_reads_free_after_the_clouds_the_log_odds_need():
    # OctoMap-like values without decay: three hits saturate at 2.0; misses of 0.3 need 7 clouds to go below 0
    config = MapConfig(hit=0.85, miss=-0.3, clamp_max=2.0, decay=1.0, threshold=0.5)
    m = LocalMap(VOXEL, config)
    car = [5.1, 0.1, 0.1]
    for _ in range(3):
        m.fuse(*returns(car), pose(0.0, 0.0, 0.0))
    counts = []
    for k in range(1, 9):
        m.fuse(*returns([15.1, 0.3, 0.3]), pose(0.0, 0.0, 0.0))  # the car left: a ray to a wall behind it
        counts.append(occupied_at(m, car)[0])
    assert counts == [True] * 6 + [False] * 2
    # the defaults: a miss lands on clamp_min, so the first ray through it clears it
    m = LocalMap(VOXEL)
    for _ in range(3):
        m.fuse(*returns(car), pose(0.0, 0.0, 0.0))
    m.fuse(*returns([15.1, 0.3, 0.3]), pose(0.0, 0.0, 0.0))
    assert occupied_at(m, car) == [False]


def test_decay_lets_an_unconfirmed_return_fade_and_completions_need_four_clouds():
    m = LocalMap(VOXEL)  # hit 0.85, completion 0.2, decay 0.6, threshold 0.6 (log-odds 0.405)
    seen = [3.1, -7.1, 0.1]
    m.fuse(*returns(seen), pose(0.0, 0.0, 0.0))
    fade = []
    for _ in range(3):  # clouds that see elsewhere: 0.85 * 0.6 = 0.51, then 0.31
        m.fuse(*returns([-9.1, 4.1, 0.1]), pose(0.0, 0.0, 0.0))
        fade.append(occupied_at(m, seen)[0])
    assert fade == [True, False, False]
    m = LocalMap(VOXEL)
    agreed = []
    for _ in range(5):  # 0.2, 0.32, 0.392, 0.435: published from the fourth cloud on
        m.fuse(*completions([12.1, 12.1, 0.1]), pose(0.0, 0.0, 0.0))
        agreed.append(occupied_at(m, [12.1, 12.1, 0.1])[0])
    assert agreed == [False, False, False, True, True]
    assert known_at(m, [6.05, 6.05, 0.05]) == [False]  # no ray goes to a completion: what lies before it is unknown


def log_odds_at(m: LocalMap, xyz) -> float:
    flat, inside = m._cells(np.array([xyz], np.float64))
    assert bool(inside[0])
    return float(m.log_odds.view(-1)[flat[0]])


def test_within_one_cloud_a_return_beats_a_completion_and_a_ray_through_a_completion_only_lets_it_decay():
    wall, completed = [20.1, 0.1, 0.1], [10.1, 0.1, 0.1]  # the completion lies on the ray to the wall
    m = LocalMap(VOXEL)  # completion 0.2, crossed_completion 0.0, decay 0.6
    for _ in range(4):  # the completion alone (no ray crosses it): 0.2, 0.32, 0.392, 0.4352 > 0.405
        m.fuse(*completions(completed), pose(0.0, 0.0, 0.0))
    assert occupied_at(m, completed) == [True]
    # now the wall is seen through it while the decoder still completes it: neither a completion nor a miss, the
    # decay alone (0.4352 * 0.6); the wall's own voxel takes the hit
    m.fuse(points(wall), points(completed), pose(0.0, 0.0, 0.0))
    assert log_odds_at(m, completed) == pytest.approx(0.4352 * 0.6, abs=1e-6)
    assert occupied_at(m, wall, completed) == [True, False] and known_at(m, completed) == [True]
    # with crossed_completion = completion the decoder's word wins over its own rays: occupied after four clouds
    m = LocalMap(VOXEL, dataclasses.replace(MapConfig(), crossed_completion=0.2))
    for _ in range(4):
        m.fuse(points(wall), points(completed), pose(0.0, 0.0, 0.0))
    assert occupied_at(m, wall, completed) == [True, True]
    # a voxel the rays have made free reads occupied as soon as a return lands in it: the surface is there now
    m = LocalMap(VOXEL)
    for _ in range(3):
        m.fuse(*returns(wall), pose(0.0, 0.0, 0.0))
    assert known_at(m, completed) == [True] and occupied_at(m, completed) == [False]
    m.fuse(*returns(completed), pose(0.0, 0.0, 0.0))
    assert occupied_at(m, completed) == [True]


def test_the_window_follows_the_sensor_and_forgets_what_it_leaves():
    m = LocalMap(VOXEL)
    size = m.nbytes
    m.fuse(*returns([2.1, 3.1, 0.1]), pose(0.0, 0.0, 0.0))
    for y in (-10.0, -20.3, -35.0):  # driving along -y: the return stays at its place in the world
        m.fuse(*returns([-7.9, 0.1, 0.1]), pose(0.0, y, 0.0))
        assert known_at(m, [2.1, 3.1, 0.1]) == [True] and m.nbytes == size
    assert m.corner[1] == math.floor(-35.0 / 0.4) - 128
    m.fuse(*returns([0.1, 0.1, 0.1]), pose(0.0, -60.0, 0.0))  # 63 m from the return: beyond the window's half
    assert known_at(m, [2.1, 3.1, 0.1]) == [False] and m.nbytes == size
    assert known_at(m, [-7.9, -34.9, 0.1]) == [True]  # the last wall, 25 m behind, still held


def test_a_window_longer_than_wide_is_centred_on_the_sensor_and_log_odds_stay_clamped():
    m = LocalMap(VOXEL, MapConfig(size_m=(102.4, 51.2, 8.0)))  # 256 x 128 columns
    # the last return lies 0.1 m beyond the window's far x face (61.2 m), in the first row of voxels past it
    m.fuse(*returns([40.1, 0.1, 0.1], [0.1, 20.1, 0.1], [0.1, 30.1, 0.1], [51.3, 0.1, 0.1]), pose(10.0, 4.0, 1.0))
    assert m.corner.tolist() == [25 - 128, 10 - 64, 5 - 25]  # floor(sensor / voxel) - (nx / 2, ny / 2, 5 m)
    assert known_at(m, [50.1, 4.1, 1.1], [10.1, 24.1, 1.1], [10.1, 34.1, 1.1]) == [True, True, False]
    assert len(m.occupied()[0]) == 2  # the returns beyond the window are no hits anywhere in it
    for _ in range(3):  # the same rays again: misses on misses, hits on hits
        m.fuse(*returns([40.1, 0.1, 0.1]), pose(10.0, 4.0, 1.0))
    c = m.config
    assert float(m.log_odds.min()) == pytest.approx(c.clamp_min) and float(m.log_odds.max()) <= c.clamp_max


def test_the_planners_grid_is_trinary_over_the_height_band():
    m = LocalMap(VOXEL)
    m.fuse(*returns([6.1, -2.1, -0.9], [6.1, 2.1, -2.5]), pose(30.0, 40.0, 1.0))
    cells, (x0, y0) = m.grid(-1.5, 1.0)
    assert (x0, y0) == pytest.approx((m.corner[0] * 0.4, m.corner[1] * 0.4))

    def cell(x, y):
        return cells[int((y - y0) // 0.4), int((x - x0) // 0.4)]

    assert cell(36.1, 37.9) == OCCUPIED  # in the band: 0.9 m below the sensor
    assert cell(36.1, 42.1) != OCCUPIED  # 2.5 m below: under the band
    assert cell(33.0, 38.95) == FREE  # on the first ray, half way
    assert cell(20.0, 40.0) == UNKNOWN  # behind the sensor: no ray went there
    assert cells.shape == (256, 256) and set(np.unique(cells)) <= {OCCUPIED, FREE, UNKNOWN}


def test_the_maps_judge_holds_only_the_sweeps_from_t_on():
    from types import SimpleNamespace

    from occmae_core.config import VoxelConfig
    from occmae_core.truth import fused_truth

    voxel = VoxelConfig((-20.0, -20.0, -2.0, 20.0, 20.0, 2.0), VOXEL)
    wall = np.array([[10.1, y, 0.1] for y in np.arange(-3.0, 3.0, 0.2)], np.float32)
    ground = np.array([[x, 2.1, -1.5] for x in np.arange(2.0, 8.0, 0.2)], np.float32)
    # frames 0-2 see a wall at x = 10 m; frames 3-6 see only ground (the wall went); all from the same pose
    frames = [SimpleNamespace(pose=np.eye(4), xyz=wall if i < 3 else ground, origin=f"f{i}") for i in range(7)]
    judge = fused_truth(frames, 3, voxel, min_sweeps=1, span=(0, 2))
    assert judge.sweeps == 3  # frames 3, 4, 5
    x = int((10.1 + 20.0) / 0.4)
    assert not bool(judge.occupied[:, :, x].any())  # the wall of frames 0-2 is not what t .. t + 2 see
    both = fused_truth(frames, 3, voxel, min_sweeps=1, window=2)
    assert both.sweeps == 5 and bool(both.occupied[:, :, x].any())


def test_map_values_that_cannot_work_are_named():
    with pytest.raises(ConfigError, match="map.miss"):
        OccMAEConfig.from_dict({"map": {"miss": 0.4}})
    with pytest.raises(ConfigError, match="map.decay"):
        OccMAEConfig.from_dict({"map": {"decay": 0.0}})
    with pytest.raises(ConfigError, match="map.z_below_m"):
        OccMAEConfig.from_dict({"map": {"z_below_m": 9.0}})
    with pytest.raises(ConfigError, match="map.crossed_completion 0.5 must lie between map.miss -2.0 and map.completion 0.2"):
        OccMAEConfig.from_dict({"map": {"crossed_completion": 0.5}})
    assert dataclasses.asdict(OccMAEConfig().map) == dataclasses.asdict(MapConfig())


def test_the_map_of_one_cloud_judged_on_its_own_lattice_agrees_with_that_clouds_truth():
    from occmae_core.config import VoxelConfig
    from occmae_core.evaluation.local_map import judge_frame, lattice_pose
    from occmae_core.sources.frame import Frame, FrameOrigin

    voxel = VoxelConfig((-20.0, -20.0, -2.0, 20.0, 20.0, 2.0), VOXEL)
    # a wall 9 m ahead and a post to the left, seen from off the lattice and turned 30 degrees: the sensor's grid
    # and the map's disagree at every voxel
    wall = [[9.0, y, z] for y in np.arange(-3.0, 3.0, 0.13) for z in (-0.6, 0.3)]
    post = [[2.0, 5.05, z] for z in np.arange(-1.0, 1.0, 0.15)]
    xyz = np.array(wall + post, np.float32)
    sensor = pose(100.37, -40.21, 1.13, 30.0)
    frames = [Frame(xyz, ("x", "y", "z"), i, i, "lidar", FrameOrigin("drive", "", i), pose=sensor) for i in range(2)]
    lattice = lattice_pose(sensor, voxel)
    assert np.allclose(lattice[:3, :3], np.eye(3)) and np.allclose(lattice[:3, 3] / VOXEL, np.round(lattice[:3, 3] / VOXEL))
    assert np.all((sensor[:3, 3] - lattice[:3, 3] >= 0) & (sensor[:3, 3] - lattice[:3, 3] < VOXEL))
    m = LocalMap(VOXEL)
    m.fuse(xyz, points(), sensor)
    # the cloud's own voxels as the single cloud's output (a model that publishes its input and nothing else)
    judged, fixed, _ = judge_frame(frames, 0, voxel, 2, m, None, xyz, xyz)
    for method in ("map", "single", "input"):
        answers, truth = judged[method]
        assert int(truth.sum()) > 40 and torch.equal(answers, truth), method
    # the map's occupied voxels are exactly the truth's, in the fixed frame
    occupied = {tuple(np.floor(c / np.array(VOXEL)).astype(int)) for c in m.occupied()[0]}
    truth_cells = {tuple(np.floor((c + lattice[:3, 3]) / np.array(VOXEL)).astype(int))
                   for c in (torch.nonzero(fixed.occupied).flip(1).numpy() + 0.5) * VOXEL + voxel.point_cloud_range[:3]}
    assert occupied == truth_cells


def test_the_native_and_the_pytorch_steps_make_the_same_map(path):
    import occmae_core.local_map as module

    if path is False:
        pytest.skip("the comparison of the two paths runs once, under the native parameter")
    rng = np.random.default_rng(3)
    # returns a tenth of a voxel or more from every face (float32 rounding cannot move them), 15-45 m around
    cells = rng.integers(-100, 100, (4000, 3)) * np.array([1, 1, 0]) + np.array([0, 0, 1]) * rng.integers(-10, 5, (4000, 1))
    cells = cells[np.hypot(cells[:, 0], cells[:, 1]) > 10]
    xyz = ((cells + 0.5 + rng.uniform(-0.35, 0.35, cells.shape)) * VOXEL).astype(np.float32)
    completed = ((rng.integers(-60, 60, (500, 3)) * [1, 1, 0] + 0.5) * VOXEL).astype(np.float32)
    maps = [LocalMap(VOXEL, use_native=u) for u in (None, False)]
    # the sensor moves whole voxels (forward, then back in every axis): the window follows, the lattices stay
    # aligned
    for k, at in enumerate([(0.0, 0.0, 0.0), (0.4, -0.8, 0.2), (0.8, -1.6, 0.4), (-0.4, 0.4, -0.2)]):
        for m in maps:
            m.fuse(xyz[k % 3::3], completed, pose(*at))
    assert torch.equal(maps[0].known, maps[1].known) and int(maps[0].known.sum()) > 10_000
    torch.testing.assert_close(maps[0].log_odds, maps[1].log_odds, atol=1e-6, rtol=0)
    # the native read and PyTorch's, both of one map: the same voxels in the same order, the same grid
    maps[1].log_odds = maps[0].log_odds.clone()
    native_read, torch_read = (m.read(-1.5, 1.0) for m in maps)
    assert len(native_read[0]) > 500 and len(np.unique(native_read[2])) == 3
    for a, b in zip(native_read[:3], torch_read[:3]):
        np.testing.assert_array_equal(a, b)
    assert native_read[3] == torch_read[3]


def test_the_native_window_move_is_pytorchs_in_every_direction(path):
    import itertools

    from occmae_core.local_map import _shifted
    from occmae_core.model import native

    if path is False:
        pytest.skip("the native move against PyTorch's: once, under the native parameter")
    grid = torch.rand(5, 7, 11) + 0.5  # asymmetric, no zero in it: every cleared voxel shows
    for shift in [*itertools.product((-3, 0, 2), (-1, 0, 4), (-2, 0, 1)), (11, 0, 0), (0, -7, 0), (0, 0, 5)]:
        for g, fill in ((grid, 0.0), (grid > 0.9, False)):
            moved = g.clone()
            native.shift_zero(moved, np.array(shift))
            assert torch.equal(moved, _shifted(g, np.array(shift), fill)), (shift, g.dtype)


def test_non_finite_and_zero_returns_are_no_hits():
    m = LocalMap(VOXEL)
    m.fuse(*returns([5.1, 2.1, 0.1], [np.nan, 1.0, 0.0], [0.0, 0.0, 0.0], [np.inf, 0.0, 0.0]), pose(3.0, 4.0, 1.0))
    assert len(m.occupied()[0]) == 1 and occupied_at(m, [8.1, 6.1, 1.1]) == [True]
    assert occupied_at(m, [3.0, 4.0, 1.0]) == [False]  # (0, 0, 0) is the sensor itself: a driver's "no return"
