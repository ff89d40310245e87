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


# ------------------------------------------------------------------ drives: speeds, stops, a fleet
def test_a_stop_brakes_to_standstill_stands_and_pulls_away_in_metres():
    from occmae_core.simulate import Drive

    d = Drive(10.0, stop_at_s=6.0, stop_for_s=2.0)  # braking 4 s at 2.5 m/s^2 from t = 2 s, 20 m
    sim = Simulation("vlp16", 4, drive=d)
    pos = [sim.scene.ego_position(t)[0] for t in (0.0, 1.0, 2.0, 6.0, 7.0, 8.0, 9.0, 14.0, 15.0)]
    assert pos[0] == 0.0 and pos[1] == pytest.approx(10.0) and pos[2] == pytest.approx(20.0)  # cruising
    assert pos[3] == pytest.approx(40.0)  # 20 m cruising + 20 m braking
    assert pos[4] == pytest.approx(40.0, abs=1e-9) and pos[5] == pytest.approx(40.0, abs=1e-9)  # standing
    assert pos[6] == pytest.approx(41.0)  # 1 s at 2 m/s^2
    assert pos[8] - pos[7] == pytest.approx(10.0)  # back at cruise speed 5 s after pulling away
    assert pos[7] == pytest.approx(40.0 + 25.0 + 10.0)  # 25 m accelerating to 10 m/s, 1 s cruising
    assert sim.sensor_pose(70)[0, 3] == pytest.approx(40.0, abs=1e-9)  # the pose at 10 Hz says the same


def test_a_stop_sooner_than_braking_takes_starts_the_drive_braking_at_x_zero():
    from occmae_core.simulate import Drive

    d = Drive(30.0, stop_at_s=2.0, stop_for_s=1.0)  # 12 s of braking would be needed: 2 s of it are left
    assert d.distance_m(0.0, 8.0) == 0.0
    assert d.distance_m(2.0, 8.0) == pytest.approx(0.5 * 2.5 * 2.0 ** 2)  # 5 m/s at t = 0, to rest at 2 s
    assert d.distance_m(3.0, 8.0) == pytest.approx(5.0)
    assert Drive(0.0).distance_m(9.0, 8.0) == 0.0 and Drive().distance_m(2.0, 8.0) == 16.0  # parked; the scene's


def test_bad_drives_are_refused_naming_the_value():
    from occmae_core.simulate import Drive

    with pytest.raises(ValueError, match="speed_mps -1"):
        Drive(-1.0)
    with pytest.raises(ValueError, match="stop_for_s nan"):
        Drive(5.0, 1.0, float("nan"))


def test_a_fast_drive_gets_a_street_long_enough_to_see_ahead_at_its_last_sweep():
    from occmae_core.simulate import Drive, street_length_for

    drive = Drive(33.0)
    length = street_length_for("hdl64", 60, drive)
    sim = Simulation("hdl64", 9, length, drive)
    assert sim.sensor_pose(59)[0, 3] == pytest.approx(33.0 * 5.9)
    p = sim.frame(59).points
    ahead = p[(p["x"] > 60.0) & (np.abs(p["y"]) < 30.0) & (p["z"] > 0.5)]  # buildings, poles, trees ahead
    assert len(ahead) > 100
    assert length >= 150.0 + 33.0 * 6.0 + SENSORS["hdl64"].max_range_m


def test_a_simulated_bag_rebuilds_its_drive_from_its_metadata(tmp_path):
    from occmae_core.simulate import Drive, simulation_of, write_simulated_bag

    drive = Drive(3.0, stop_at_s=0.2, stop_for_s=0.3)
    bag = write_simulated_bag(tmp_path / "stop", "vlp16", 8, seed=12, progress=False, drive=drive)
    sim = simulation_of(bag)
    assert sim.scene.drive == drive and sim.street_length_m == Simulation("vlp16").street_length_m
    frames = list(iter_frames([str(bag)], None, with_poses=True))
    for f in (frames[1], frames[6]):
        np.testing.assert_allclose(f.pose[:3, 3], sim.sensor_pose(f.origin.index)[:3, 3], atol=1e-6)
    xs = [f.pose[0, 3] for f in frames]
    assert xs[2] == pytest.approx(xs[5], abs=1e-6) and xs[1] < xs[2]  # standing 0.2-0.5 s
    assert xs[7] - xs[5] == pytest.approx(0.5 * 2.0 * 0.2 ** 2, abs=1e-5)  # 0.2 s of pulling away at 2 m/s^2


def test_a_fleet_is_the_same_for_a_seed_spreads_speeds_and_resumes_a_cut_drive(tmp_path):
    import json

    from occmae_core.simulate import write_simulated_fleet
    from occmae_core.simulate.drive import fleet_drive

    rng = np.random.default_rng(1)
    kinds = [fleet_drive(rng, 4.0)[0] for _ in range(400)]
    for kind, share in (("parked", 0.12), ("highway", 0.35 * 0.7), ("urban+stop", 0.40 * 0.3)):
        assert abs(kinds.count(kind) / 400 - share) < 0.06, kind
    paths = write_simulated_fleet(tmp_path / "a", 5, 3, seed=7, progress=False, workers=2)
    again = write_simulated_fleet(tmp_path / "b", 5, 3, seed=7, progress=False)
    plan = json.loads((tmp_path / "a" / "fleet.json").read_text())["drives"]
    assert [p.name for p in paths] == [d["bag"] for d in plan] == [p.name for p in again]
    assert [d["sensor"] for d in plan] == ["hdl32", "hdl64", "os1-128", "vlp16", "hdl32"]
    assert len({d["seed"] for d in plan}) == 5  # a new street each
    mcap = lambda p: next(p.glob("*.mcap")).read_bytes()  # noqa: E731
    assert all(mcap(a) == mcap(b) for a, b in zip(paths, again))
    # a drive cut short (no metadata.yaml yet) is rewritten, the finished ones are kept as they are
    (paths[2] / "metadata.yaml").unlink()
    kept = paths[0].stat().st_mtime_ns, next(paths[0].glob("*.mcap")).stat().st_mtime_ns
    write_simulated_fleet(tmp_path / "a", 5, 3, seed=7, progress=False)
    assert (paths[2] / "metadata.yaml").is_file() and mcap(paths[2]) == mcap(again[2])
    assert (paths[0].stat().st_mtime_ns, next(paths[0].glob("*.mcap")).stat().st_mtime_ns) == kept
