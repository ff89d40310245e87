"""The LiDAR simulator: determinism, the sensors' beam tables and limits, labels, true occupancy, the bag."""
from __future__ import annotations

import numpy as np
import pytest

from occmae_core.simulate import SENSORS, Label, Simulation
from occmae_core.sources import iter_frames


def test_same_seed_same_frame_other_seed_other_scene():
    a, b = Simulation("vlp16", 5).frame(2).points, Simulation("vlp16", 5).frame(2).points
    c = Simulation("vlp16", 6).frame(2).points
    assert a.tobytes() == b.tobytes()
    assert len(a) != len(c) or a.tobytes() != c.tobytes()


@pytest.mark.parametrize("sensor", sorted(SENSORS))
def test_points_follow_the_sensor_beam_table_and_limits(sensor):
    model = SENSORS[sensor]
    p = Simulation(sensor, 1).frame(0).points
    r3 = np.sqrt(p["x"] ** 2 + p["y"] ** 2 + p["z"] ** 2)
    assert r3.max() <= model.max_range_m + 5 * model.range_noise_m
    assert r3.min() >= model.min_range_m - 5 * model.range_noise_m
    elev = np.degrees(np.arcsin(p["z"] / r3))
    table = np.asarray(model.elevations_deg)
    # range noise moves points along their ray, so each point keeps its beam's elevation
    np.testing.assert_allclose(elev, table[p["ring"]], atol=0.01)
    assert set(np.unique(p["ring"])) == set(range(model.beams))
    rays = model.beams * model.columns
    assert 0.5 * rays < len(p) < rays
    assert 0 <= p["intensity"].min() and p["intensity"].max() <= 255
    assert np.all(np.diff(p["time"]) >= 0) and p["time"].max() < 0.1


def test_hdl64_sweep_is_kitti_sized_and_sees_every_class():
    p = Simulation("hdl64", 0).frame(0).points
    assert 100_000 < len(p) < 133_000
    seen = set(np.unique(p["label"]).tolist())
    assert {int(v) for v in Label} - seen <= {int(Label.PEDESTRIAN), int(Label.CYCLIST)}
    assert {int(Label.ROAD), int(Label.BUILDING), int(Label.CAR), int(Label.VEGETATION)} <= seen
    road = p[p["label"] == Label.ROAD]
    # the road lies about one mount height below the sensor
    assert abs(np.median(road["z"]) + SENSORS["hdl64"].mount_height_m) < 0.5


def test_ego_moves_and_moving_objects_move():
    sim = Simulation("hdl64", 0)
    assert sim.sensor_pose(10)[0, 3] - sim.sensor_pose(0)[0, 3] == pytest.approx(sim.scene.ego_speed, rel=1e-9)
    p0, p1 = sim.scene.primitives(0.0), sim.scene.primitives(1.0)
    moved = np.linalg.norm(p1.box_c - p0.box_c, axis=1) > 0.5
    assert moved.any() and not moved.all()


def test_true_occupancy_covers_what_the_sensor_sees_and_more():
    sim = Simulation("hdl64", 2)
    pcr = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)
    vs = (0.2, 0.2, 0.2)
    occ = sim.true_occupancy(0, pcr, vs)
    assert occ.dtype == np.int32 and occ.shape[1] == 3
    p = sim.frame(0).points
    xyz = np.stack([p["x"], p["y"], p["z"]], axis=1).astype(np.float64)
    idx = np.floor((xyz - pcr[:3]) / vs).astype(np.int64)
    grid = np.round((np.array(pcr[3:]) - pcr[:3]) / vs).astype(np.int64)
    ok = np.all((idx >= 0) & (idx < grid), axis=1)
    seen = {tuple(v) for v in idx[ok][:, ::-1]}
    truth = {tuple(v) for v in occ.tolist()}
    near = 0
    for z, y, x in seen:
        if any((z + dz, y + dy, x + dx) in truth for dz in (-1, 0, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1)):
            near += 1
    assert near / len(seen) > 0.99  # every observed voxel is (within range noise) real geometry
    assert len(truth) > 1.5 * len(seen)  # and the scene holds much that the sensor did not see
    assert np.all(occ >= 0) and np.all(occ < grid[::-1])


def test_bag_has_clouds_tf_and_labels(sim_bag):
    frames = list(iter_frames([sim_bag]))
    assert len(frames) == 5
    assert frames[0].channels == ("x", "y", "z", "intensity", "ring", "time", "label")
    assert frames[0].frame_id == "velodyne"
    np.testing.assert_array_equal(frames[1].points[:, :3], np.stack(
        [Simulation("hdl64", 3).frame(1).points[a] for a in "xyz"], axis=1))
