"""The online ground truth, checked by geometry: rays in metres on asymmetric cases, an exact voxel walk, and
a synthetic drive with a moving object; then a real drive."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from occmae_core.config import VoxelConfig
from occmae_core.sources.frame import Frame, FrameOrigin
from occmae_core.rays import grid_shape, ray_free_space
from occmae_core.truth import fused_truth, voxel_hits

#: 1 m voxels over x -10..10, y -5..15, z -2..2 (not symmetric: the y axis is offset)
GRID = VoxelConfig((-10.0, -5.0, -2.0, 10.0, 15.0, 2.0), (1.0, 1.0, 1.0))


def idx(x: float, y: float, z: float) -> tuple[int, int, int]:
    """(z, y, x) grid index of the voxel holding the point (x, y, z) metres."""
    return int(np.floor(z + 2)), int(np.floor(y + 5)), int(np.floor(x + 10))


def test_a_ray_marks_the_voxels_it_crosses_in_metres():
    free = ray_free_space(np.array([0.5, 0.5, 0.5]), np.array([[4.6, 0.5, 0.5]], np.float32), GRID)
    want = {idx(x + 0.5, 0.5, 0.5) for x in range(0, 5)}  # x voxels [0,1) .. [4,5): the return's own included
    assert {tuple(i) for i in torch.nonzero(free).tolist()} == want
    # a diagonal ray in the x-y plane, from (0.5, 0.5) to (2.5, 1.5): the voxels a straight line crosses
    free = ray_free_space(np.array([0.5, 0.5, 0.5]), np.array([[2.5, 1.5, 0.5]], np.float32), GRID)
    got = {(i[2] - 10, i[1] - 5) for i in torch.nonzero(free).tolist()}  # (x, y) voxel corners in metres
    assert got == {(0, 0), (1, 0), (1, 1), (2, 1)}
    # from (0.5, 0.5) to (3.5, 2.5) the line clips voxel (1, 0) for only 0.3 voxel: an exact walk still has it
    free = ray_free_space(np.array([0.5, 0.5, 0.5]), np.array([[3.5, 2.5, 0.5]], np.float32), GRID)
    got = {(i[2] - 10, i[1] - 5) for i in torch.nonzero(free).tolist()}
    assert got == {(0, 0), (1, 0), (1, 1), (2, 1), (2, 2), (3, 2)}


def test_min_range_keeps_only_the_part_of_a_ray_beyond_it_horizontally_in_metres():
    # from (0.5, 0.5, 0.5) to (-8.5, 7.5, 0.5): 9 m in -x, 7 m in +y; horizontally 11.40 m long
    o, e = np.array([0.5, 0.5, 0.5]), np.array([[-8.5, 7.5, 0.5]], np.float32)
    whole = {tuple(i) for i in torch.nonzero(ray_free_space(o, e, GRID)).tolist()}
    far = {tuple(i) for i in torch.nonzero(ray_free_space(o, e, GRID, min_range=6.0)).tolist()}
    assert far < whole
    for z, y, x in whole:  # each voxel's nearest and farthest horizontal distance from the origin
        cx, cy = x - 10 + 0.5 - o[0], y - 5 + 0.5 - o[1]
        near = np.hypot(max(abs(cx) - 0.5, 0), max(abs(cy) - 0.5, 0))
        farthest = np.hypot(abs(cx) + 0.5, abs(cy) + 0.5)
        if near > 6.0:
            assert (z, y, x) in far  # wholly beyond 6 m: kept
        if farthest < 6.0:
            assert (z, y, x) not in far  # wholly nearer: left out
    # the origin's own horizontal offset counts, not the grid's: from (3.5, 0.5) the same 6 m starts elsewhere
    shifted = ray_free_space(np.array([3.5, 0.5, 0.5]), np.array([[-5.5, 7.5, 0.5]], np.float32), GRID,
                             min_range=6.0)
    assert {(z, y, x - 3) for z, y, x in torch.nonzero(shifted).tolist()} == far
    # a steep ray (3.4 m up over 6.4 m): exactly the voxels of its part beyond 3 m horizontally (3.40 m along
    # it, at z 0.095 m; 3 m along it would start below z = 0, in another voxel)
    o, e = np.array([0.5, 0.5, -1.5]), np.array([-4.5, 4.5, 1.9])
    start = o + (e - o) * 3.0 / np.hypot(*(e - o)[:2])
    far = {tuple(i) for i in torch.nonzero(ray_free_space(o, e[None].astype(np.float32), GRID,
                                                          min_range=3.0)).tolist()}
    assert far == exact_walk(start, e, GRID)
    # a ray that ends nearer than min_range marks nothing
    assert not ray_free_space(o, np.array([[4.0, 3.0, 0.5]], np.float32), GRID, min_range=6.0).any()


def test_rays_from_outside_the_grid_are_clipped_not_dropped():
    # from x = -30 m (outside) to x = -8.5 m: only the grid's voxels -10..-8 are marked
    free = ray_free_space(np.array([-30.0, 0.5, 0.5]), np.array([[-8.5, 0.5, 0.5]], np.float32), GRID)
    assert {tuple(i) for i in torch.nonzero(free).tolist()} == {idx(-9.5, 0.5, 0.5), idx(-8.5, 0.5, 0.5)}


def exact_walk(o: np.ndarray, e: np.ndarray, voxel: VoxelConfig) -> set[tuple[int, int, int]]:
    """Voxels of the segment o -> e (metres, both inside the grid), by sampling 2000 times per voxel length."""
    lo, vs = np.array(voxel.point_cloud_range[:3]), np.array(voxel.voxel_size)
    n = int(np.linalg.norm((e - o) / vs) * 2000) + 2
    p = o + (e - o) * np.linspace(0, 1, n)[:, None]
    i = np.floor((p - lo) / vs).astype(int)
    return {(c[2], c[1], c[0]) for c in i}


def test_traversal_equals_an_exact_voxel_walk():
    rng = np.random.default_rng(0)
    grid = VoxelConfig((-20.0, -20.0, -3.0, 20.0, 20.0, 3.0), (0.4, 0.4, 0.2))
    exact, got = set(), set()
    o = np.array([0.13, -0.07, 0.31])
    ends = np.c_[rng.uniform(-19, 19, (200, 2)), rng.uniform(-2.9, 2.9, 200)].astype(np.float32)
    for e in ends:
        exact |= exact_walk(o, e.astype(np.float64), grid)
        got |= {tuple(i) for i in torch.nonzero(ray_free_space(o, e[None], grid)).tolist()}
    # the reference samples 2000 times per voxel length and can itself miss clips thinner than that
    assert len(got - exact) <= 0.002 * len(exact) and len(exact - got) <= 0.002 * len(exact), \
        (len(got - exact), len(exact - got), len(exact))


def frame(i: int, xyz: np.ndarray, pose: np.ndarray) -> Frame:
    pts = np.c_[xyz, np.zeros(len(xyz))].astype(np.float32)
    return Frame(pts, ("x", "y", "z", "intensity"), i, i, "lidar", FrameOrigin("synthetic", "", i), pose=pose)


def translation(x: float, y: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = (x, y, 0.0)
    return m


def test_fused_truth_of_a_synthetic_drive_with_a_moving_object():
    """The sensor drives +2 m in x per sweep; a wall at world x = 8.5 m is static; a pedestrian stands at world
    (3.5, 6.5) in sweep 1 only and at (3.5, 9.5) in sweep 2 only; sweep 0 sees a post at world (-4.5, 2.5)."""
    wall = np.array([(8.5, y, z) for y in np.arange(-1.5, 4.0, 1.0) for z in (-0.5, 0.5)])
    poses = [translation(2.0 * i, 0.0) for i in range(3)]
    seen = {0: [wall, [(-4.5, 2.5, 0.5)]], 1: [wall, [(3.5, 6.5, 0.5)]], 2: [wall, [(3.5, 9.5, 0.5)]]}
    frames = []
    for i in range(3):
        world = np.concatenate([np.asarray(p, float).reshape(-1, 3) for p in seen[i]])
        frames.append(frame(i, world - poses[i][:3, 3], poses[i]))  # each sweep in its own sensor frame
    truth = fused_truth(frames, 1, GRID, window=1, min_sweeps=2)
    at = lambda x, y, z: idx(x - 2.0, y, z)  # noqa: E731  (world metres -> frame 1, whose sensor is at x = 2)
    assert truth.sweeps == 3
    assert truth.occupied[at(8.5, 1.5, 0.5)] and truth.occupied[at(8.5, -1.5, -0.5)]  # the wall: every sweep
    assert truth.occupied[at(3.5, 6.5, 0.5)]  # the pedestrian in frame 1 itself always counts
    assert not truth.occupied[at(3.5, 9.5, 0.5)]  # where only sweep 2 saw it: one sweep is not enough
    assert not truth.occupied[at(-4.5, 2.5, 0.5)]  # the post: sweep 0 only
    # free: what the rays crossed; the ray of sweep 2 to (3.5, 9.5) crosses (3.5, 7.5)-ish, sweep 0's ray to the
    # post crosses world (-2.5, 1.5)
    assert truth.free[at(-2.5, 1.5, 0.5)]
    assert truth.free[at(6.5, 0.5, 0.5)]  # in front of the wall
    assert truth.free[at(1.5, -0.5, 0.5)]  # behind frame 1's sensor: only sweep 0's rays, from 2 m back, cross it
    assert not truth.free[at(9.5, 0.5, 0.5)] and not truth.occupied[at(9.5, 0.5, 0.5)]  # behind it: unknown
    assert not (truth.free & truth.occupied).any()
    # with min_sweeps 1, the smear counts
    assert fused_truth(frames, 1, GRID, window=1, min_sweeps=1).occupied[at(3.5, 9.5, 0.5)]
    # frame 1 alone, window 0: its own voxels and its own rays only
    alone = fused_truth(frames, 1, GRID, window=0)
    assert alone.sweeps == 1 and torch.equal(alone.occupied, voxel_hits(frames[1].xyz, GRID))


def test_fused_truth_needs_poses():
    frames = [frame(0, np.zeros((3, 3)), None)]
    with pytest.raises(ValueError, match=r"synthetic\[0\]: no pose"):
        fused_truth(frames, 0, GRID)


def test_real_drive_truth_adds_structure_the_sweep_did_not_see(realdata):
    from occmae_core.config import preset
    from occmae_core.sources import KittiSequence

    seq = KittiSequence(realdata / "kitti_odometry" / "sequences" / "00")
    frames = [seq.frame(i) for i in range(10)]
    voxel = preset("realtime").voxel
    truth = fused_truth(frames, 4, voxel, window=5)
    own = voxel_hits(frames[4].xyz, voxel)
    assert torch.equal(truth.occupied & own, own)  # frame 4's own voxels always count
    assert truth.occupied.sum() > 1.3 * own.sum()  # the other sweeps add what this one did not see
    assert truth.free.sum() > 5 * truth.occupied.sum()
    assert 0.02 < float(truth.known.float().mean()) < 0.5  # most of the grid is unknown (above, behind, far)


def test_scene_target_relabels_known_voxels_only():
    """The scene's exact occupancy replaces the sweeps' labels where the sweeps made space known; what no ray
    reached stays unknown even where the scene has a surface (a 1 x 2 x 3 grid, every case once)."""
    from occmae_core.truth import OccupancyTruth, scene_target

    # voxel (z, y, x):          (0,0,0) (0,0,1) (0,0,2) (0,1,0) (0,1,1) (0,1,2)
    sweeps_occ = torch.tensor([[[True, False, False], [True, False, False]]])
    sweeps_free = torch.tensor([[[False, True, True], [False, False, False]]])
    scene = torch.tensor([[[True, True, False], [False, False, True]]])
    out = scene_target(OccupancyTruth(scene, ~scene, 1), OccupancyTruth(sweeps_occ, sweeps_free, 11))
    # (0,0,0) both occupied; (0,0,1) swept free but a surface: occupied; (0,0,2) free in both;
    # (0,1,0) a return where the scene has none (noise, smear): free; (0,1,1), (0,1,2) unknown, whatever the scene
    assert out.occupied.tolist() == [[[True, True, False], [False, False, False]]]
    assert out.free.tolist() == [[[False, False, True], [True, False, False]]]
    assert out.sweeps == 11


def test_scene_target_needs_a_simulated_drive(sim_bag, tmp_path):
    import shutil

    import yaml

    from occmae_core.train.online import train_online

    plain = tmp_path / "recorded"
    shutil.copytree(sim_bag, plain)
    meta = yaml.safe_load((plain / "metadata.yaml").read_text())
    meta["rosbag2_bagfile_information"]["custom_data"] = {}
    (plain / "metadata.yaml").write_text(yaml.safe_dump(meta))
    from occmae_ros.occupancy_node import default_checkpoint

    with pytest.raises(ValueError, match=f"target scene: {plain} is not a simulated drive"):
        train_online(default_checkpoint(), [str(plain)], tmp_path / "out", epochs=1, window=1, target="scene",
                     progress=False)
    with pytest.raises(ValueError, match="target 'exact'; choose one of sweeps, scene"):
        train_online(default_checkpoint(), [str(sim_bag)], tmp_path / "out", target="exact", progress=False)


def test_online_samples_take_the_scene_target_from_the_drives_own_simulation(sim_bag):
    from occmae_core.config import preset
    from occmae_core.evaluation.online import scene_truth
    from occmae_core.simulate import simulation_of
    from occmae_core.sources import frames_by_drive
    from occmae_core.train.online import online_samples

    config = preset("realtime")
    groups = frames_by_drive([str(sim_bag)], None, list(config.features.extra), "given", set())
    frames = groups[str(sim_bag)]
    sweeps = online_samples(groups, config, 1, 2, "sweeps")
    scene = online_samples(groups, config, 1, 2, "scene")
    sim = simulation_of(sim_bag)
    for t in (0, 3):
        multi = fused_truth(frames, t, config.voxel, 1, 2)
        exact = scene_truth(sim, t, config.voxel).occupied
        assert torch.equal(sweeps[t][1].occupied, multi.occupied) and torch.equal(sweeps[t][1].free, multi.free)
        assert torch.equal(scene[t][1].occupied, exact & multi.known)
        assert torch.equal(scene[t][1].known, multi.known)
        # the two targets really differ (grazing rays, range noise): on about 5 % of the known voxels here
        changed = int((scene[t][1].occupied != multi.occupied).sum())
        assert 0 < changed < 0.1 * int(multi.known.sum())


@pytest.mark.parametrize("use_native", [True, False])
def test_grouped_ray_ends_get_a_ray_each_where_ungrouped_ones_share_their_cells(use_native):
    """Two ends in one 1 m cell, at (6.1, 3.9) and (6.9, 3.1) m: one per lattice cell gives one ray, to their mean
    (6.5, 3.5); ``grouped`` (the local map's ends, one per voxel already) one ray to each, which cross other
    voxels."""
    from occmae_core.model import native
    from occmae_core.rays import ray_mask

    if use_native and native.library() is None:
        pytest.skip(f"native kernels unavailable: {native.unavailable_reason()}")
    o = np.array([0.5, 0.5, 0.5])
    ends = np.array([[6.1, 3.9, 0.5], [6.9, 3.1, 0.5]], np.float32)
    each = [ray_mask(o, ends[i:i + 1], GRID, use_native) for i in range(2)]
    to_mean = ray_mask(o, np.array([[6.5, 3.5, 0.5]], np.float32), GRID, use_native)
    assert not torch.equal(each[0] | each[1], to_mean)
    assert each[0][idx(5.5, 3.5, 0.5)] and not each[1][idx(5.5, 3.5, 0.5)]  # the rays really part
    assert torch.equal(ray_mask(o, ends, GRID, use_native, grouped=True), each[0] | each[1])
    assert torch.equal(ray_mask(o, ends, GRID, use_native), to_mean)


def test_native_and_pytorch_traversals_give_the_same_voxels():
    """Exactly the same flat indices, repeats included: random rays from an asymmetric origin, rays that start
    outside the grid, rays that cross 64 planes and more backwards (the native kernel computes 64 at a time),
    rays along an axis, and rays from a voxel corner to voxel corners (where a rounding difference would pick
    another voxel); with and without a minimum range, and in chunks of a few voxels. The native grid of the same
    voxels (``ray_mask``, what the local map fuses) holds exactly those."""
    from occmae_core.model import native
    from occmae_core.rays import ray_crossings, ray_mask

    if native.library() is None:
        pytest.skip(f"native kernels unavailable: {native.unavailable_reason()}")
    grid = VoxelConfig((-20.0, -20.0, -3.0, 20.0, 20.0, 3.0), (0.4, 0.4, 0.2))
    rng = np.random.default_rng(3)
    random_ends = np.c_[rng.uniform(-30, 30, (400, 2)), rng.uniform(-4, 4, 400)]
    corners = np.c_[rng.integers(-50, 50, (200, 2)) * 0.4, rng.integers(-15, 15, 200) * 0.2]
    axis = np.array([[17.0, 0.2, 0.1], [0.2, -19.0, 0.1], [0.2, 0.2, -2.9], [-19.6, 0.2, 0.1]])
    # from near the grid's +x +y corner: rays that cross more than one batch of planes going backwards
    for origin, ends in ((np.array([0.13, -0.07, 0.31]), random_ends), (np.array([-31.0, 4.1, 0.5]), random_ends),
                         (np.array([19.7, 18.9, 0.3]), random_ends),
                         (np.array([0.0, 0.0, 0.0]), corners), (np.array([0.2, 0.2, 0.1]), axis)):
        ends = ends.astype(np.float32)
        for min_range in (0.0, 7.5):
            a = ray_crossings(origin, ends, grid, min_range, use_native=True)
            b = ray_crossings(origin, ends, grid, min_range, use_native=False)
            assert len(a) > 0 and torch.equal(torch.sort(a).values, torch.sort(b).values), (origin, min_range)
        want = torch.zeros(grid_shape(grid), dtype=torch.bool)
        want.view(-1)[ray_crossings(origin, ends, grid, use_native=False)] = True
        for use_native in (True, False):
            assert torch.equal(ray_mask(origin, ends, grid, use_native=use_native), want), (origin, use_native)
        chunked = ray_free_space(origin, ends, grid, chunk_samples=7, use_native=True)
        assert torch.equal(chunked, ray_free_space(origin, ends, grid, use_native=False))
