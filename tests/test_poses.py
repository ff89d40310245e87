"""Poses, checked by geometry: KITTI odometry poses align real scans, multi-frame targets on a real drive that
turns 24 degrees, interpolation off the midpoint, and tf2's rules for static, dynamic and re-parented frames."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from occmae_core.sources.poses import PoseBuffer, PoseLookupError, matrix_to_quat, quat_to_matrix, slerp


def yaw_of(m: np.ndarray) -> float:
    """Rotation about z of a 3 x 3 (or 4 x 4) matrix, degrees."""
    return math.degrees(math.atan2(m[1, 0], m[0, 0]))


def quat_z(deg: float) -> np.ndarray:
    a = math.radians(deg) / 2
    return np.array([0.0, 0.0, math.sin(a), math.cos(a)])


def static_points(xyz: np.ndarray, max_range: float, z_min: float) -> np.ndarray:
    """Points that are structure rather than ground or the car itself: 2.5 m .. max_range, above z_min."""
    r = np.hypot(xyz[:, 0], xyz[:, 1])
    return xyz[(r > 2.5) & (r < max_range) & (xyz[:, 2] > z_min)].astype(np.float64)


def median_gap(moved: np.ndarray, reference: np.ndarray) -> float:
    """Median distance (m) from each point of ``moved`` to the nearest point of ``reference``."""
    d, _ = cKDTree(static_points(reference, 40.0, -1.6)).query(static_points(moved, 30.0, -1.4))
    return float(np.median(d))


# ---------------------------------------------------------------------- interpolation
def test_slerp_off_the_midpoint_turns_from_the_first_rotation():
    q0, q1 = quat_z(10.0), quat_z(90.0)
    for u, want in ((0.0, 10.0), (0.25, 30.0), (0.9, 82.0), (1.0, 90.0)):
        assert yaw_of(quat_to_matrix(slerp(q0, q1, u))) == pytest.approx(want, abs=1e-6), u
    # the shortest path: 170 -> -170 degrees passes through 180, not through 0
    assert abs(yaw_of(quat_to_matrix(slerp(quat_z(170.0), quat_z(-170.0), 0.25)))) == pytest.approx(175.0, abs=1e-6)


def test_lookup_between_poses_interpolates_translation_and_rotation_at_the_stamp():
    buf = PoseBuffer()
    buf.add("odom", "base", 0, [0.0, 0.0, 0.0], quat_z(0.0))
    buf.add("odom", "base", 1_000_000_000, [4.0, -2.0, 0.0], quat_z(40.0))
    m = buf.lookup("base", 250_000_000)
    np.testing.assert_allclose(m[:3, 3], [1.0, -0.5, 0.0], atol=1e-12)
    assert yaw_of(m) == pytest.approx(10.0, abs=1e-9)


@pytest.mark.parametrize("deg_axis", [(0.0, (0, 0, 1)), (37.0, (1, 2, 3)), (179.9, (0, 1, 0)), (180.0, (1, 0, 0)),
                                      (180.0, (1, 1, 0)), (-120.0, (0, 0, 1))])
def test_matrix_to_quaternion_round_trips(deg_axis):
    deg, axis = deg_axis
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = math.radians(deg) / 2
    q = np.r_[axis * math.sin(a), math.cos(a)]
    r = quat_to_matrix(q)
    np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(r)), r, atol=1e-12)


# ---------------------------------------------------------------------- tf2's rules
def test_dynamic_transforms_after_a_static_one_replace_it_as_in_tf2():
    buf = PoseBuffer()
    buf.add("odom", "base", 0, [20.0, 0.0, 0.0], quat_z(0.0), static=True)
    for t, x in ((0, 0.0), (1, 10.0), (2, 20.0)):
        buf.add("odom", "base", t * 1_000_000_000, [x, 0.0, 0.0], quat_z(0.0))
    np.testing.assert_allclose(buf.lookup("base", 500_000_000)[:3, 3], [5.0, 0.0, 0.0])
    # and the reverse: a static transform after dynamic ones holds at every stamp
    buf.add("odom", "base", 0, [-3.0, 1.0, 0.0], quat_z(0.0), static=True)
    np.testing.assert_allclose(buf.lookup("base", 1_700_000_000)[:3, 3], [-3.0, 1.0, 0.0])
    np.testing.assert_allclose(buf.lookup("base", 99_000_000_000)[:3, 3], [-3.0, 1.0, 0.0])


def test_a_parent_change_keeps_the_earlier_history():
    buf = PoseBuffer()
    buf.add("world", "odom", 0, [100.0, 0.0, 0.0], quat_z(0.0), static=True)
    buf.add("world", "map", 0, [0.0, 50.0, 0.0], quat_z(0.0), static=True)
    buf.add("odom", "base", 0, [0.0, 0.0, 0.0], quat_z(0.0))
    buf.add("odom", "base", 1_000_000_000, [2.0, 0.0, 0.0], quat_z(0.0))
    buf.add("map", "base", 2_000_000_000, [7.0, 0.0, 0.0], quat_z(0.0))
    buf.add("map", "base", 3_000_000_000, [9.0, 0.0, 0.0], quat_z(0.0))
    # before the re-parenting: odom's history, interpolated, through odom to world
    np.testing.assert_allclose(buf.lookup("base", 500_000_000)[:3, 3], [101.0, 0.0, 0.0])
    # between samples of different parents: the earlier one holds (tf2 does not interpolate across parents)
    np.testing.assert_allclose(buf.lookup("base", 1_500_000_000)[:3, 3], [102.0, 0.0, 0.0])
    # after: map's history
    np.testing.assert_allclose(buf.lookup("base", 2_500_000_000)[:3, 3], [8.0, 50.0, 0.0])
    assert buf.root("base") == "world"


def test_lookups_far_outside_the_recorded_stamps_name_the_edge():
    buf = PoseBuffer(max_extrapolation_ns=50_000_000)
    buf.add("odom", "base", 1_000_000_000, [0.0, 0.0, 0.0], quat_z(0.0))
    buf.add("odom", "base", 2_000_000_000, [1.0, 0.0, 0.0], quat_z(0.0))
    np.testing.assert_allclose(buf.lookup("base", 2_040_000_000)[:3, 3], [1.0, 0.0, 0.0])
    with pytest.raises(PoseLookupError, match="odom -> base: stamp 3000000000 ns lies 1000 ms after the newest transform"):
        buf.lookup("base", 3_000_000_000)


# ---------------------------------------------------------------------- real drives
@pytest.fixture(scope="module")
def drive01(realdata):
    """KITTI odometry sequence 01 (a highway drive turning 24 degrees over its 10 scans)."""
    from occmae_core.sources import KittiSequence

    return KittiSequence(realdata / "kitti_odometry" / "sequences" / "01")


def test_kitti_lidar_poses_align_real_scans_and_the_camera_poses_do_not(drive01):
    from occmae_core.sources.kitti import _homogeneous, _rows

    f0, f9 = drive01.frame(0), drive01.frame(9)
    assert yaw_of(f9.pose) == pytest.approx(-23.7, abs=0.5)  # the drive's turn, as its README states
    m = np.linalg.inv(f9.pose) @ f0.pose
    good = median_gap(f0.xyz @ m[:3, :3].T + m[:3, 3], f9.xyz)
    cam = _rows(drive01.path / "poses.txt", 12)
    p0, p9 = _homogeneous(cam[0]), _homogeneous(cam[9])
    wrong = np.linalg.inv(p9) @ p0  # the camera poses used on LiDAR points, forgetting Tr
    bad = median_gap(f0.xyz @ wrong[:3, :3].T + wrong[:3, 3], f9.xyz)
    assert good < 0.15 and bad > 2 * good, (good, bad)
    assert f9.stamp_ns - f0.stamp_ns == pytest.approx(0.93e9, rel=0.01)  # times.txt, not a 10 Hz guess


def test_kitti_sequence_errors_name_the_file(tmp_path):
    from occmae_core.sources import KittiSequence, PointFileError

    seq = tmp_path / "07"
    (seq / "velodyne").mkdir(parents=True)
    np.zeros((3, 4), np.float32).tofile(seq / "velodyne" / "000000.bin")
    (seq / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    (seq / "calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(PointFileError, match=r"calib.txt: no 'Tr:' line"):
        KittiSequence(seq)
    (seq / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(PointFileError, match=r"poses.txt:1: 11 numbers, expected 12"):
        KittiSequence(seq)


#: Where the drive's first scan sits in the bag's map frame: a real map frame is not the first scan's (where
#: every composition order agrees).
MAP_FROM_SCAN0 = np.array([[math.cos(0.5), -math.sin(0.5), 0.0, 512.0], [math.sin(0.5), math.cos(0.5), 0.0, -230.0],
                           [0.0, 0.0, 1.0, 12.0], [0.0, 0.0, 0.0, 1.0]])


def write_drive_with_tf(drive, path, frames: int):
    """The drive's scans as PointCloud2 on /points (frame velodyne) and its LiDAR poses on /tf (map ->
    velodyne), as a recorder would have written them: the bag carries no other pose information."""
    from occmae_core.pointcloud2 import encode
    from occmae_core.sources.writer import BagWriter

    with BagWriter(path) as w:
        for i in range(frames):
            f = drive.frame(i)
            t = 1_000_000_000 + f.stamp_ns
            pose = MAP_FROM_SCAN0 @ f.pose
            w.write_transforms("/tf", t, [("map", "velodyne", pose[:3, 3], matrix_to_quat(pose[:3, :3]))])
            cols = {c: f.points[:, k].copy() for k, c in enumerate(f.channels)}
            w.write_cloud("/points", encode(cols), t, "velodyne")
    return path


def test_multi_frame_targets_on_a_real_turning_drive(drive01, tmp_path):
    """Frame 9's fused target holds frames 0..8 moved into frame 9 through the /tf poses: over the 24 degree
    turn the moved scans must land on frame 9's structure (the transpose or composition-order bugs put them
    metres off)."""
    import torch

    from occmae_core.config import preset
    from occmae_core.train.dataset import FrameStream

    bag = write_drive_with_tf(drive01, tmp_path / "drive01", 10)
    cfg = preset("realtime").merged({"loss": {"target_frames": 10}})
    for source in (bag, drive01.path):  # through /tf in a bag, and from the sequence folder's own poses
        samples = {s.index: s for s in FrameStream([source], cfg, augment=False)}
        fused = samples[9].target.numpy()
        assert len(fused) == sum(len(drive01.frame(j).xyz) for j in range(9))
        frame9 = samples[9].points[:, :3].numpy()
        assert median_gap(fused, frame9) < 0.15, source
        # scan by scan: the earliest, 9 m back and 24 degrees round, is where a wrong rotation shows most
        start = 0
        for j in range(9):
            n = len(drive01.frame(j).xyz)
            assert median_gap(fused[start:start + n], frame9) < 0.2, (source, j)
            start += n
        assert torch.equal(samples[9].points, torch.from_numpy(drive01.frame(9).points))


@pytest.mark.parametrize("drive, per_frame_cm, end_cm", [("00", 4.0, 15.0), ("01", 7.0, 15.0), ("04", 7.0, 20.0)])
def test_kiss_icp_estimates_real_poses_within_centimetres(realdata, drive, per_frame_cm, end_cm):
    """--poses estimate on a drive read without its poses, against the real ones (measured: 1.9 / 4.6 / 4.5 cm per
    frame and 9 / 9 / 14 cm after 10 scans for 00 / 01 / 04)."""
    from occmae_core.sources import KittiSequence
    from occmae_core.sources.odometry import estimate_poses

    seq = KittiSequence(realdata / "kitti_odometry" / "sequences" / drive)
    frames = [seq.frame(i) for i in range(10)]
    est = estimate_poses(frames)
    real = [np.linalg.inv(frames[0].pose) @ f.pose for f in frames]  # the estimate starts at the first scan
    step = [np.linalg.norm((np.linalg.inv(est[i - 1]) @ est[i])[:3, 3] - (np.linalg.inv(real[i - 1]) @ real[i])[:3, 3])
            for i in range(1, 10)]
    assert 100 * np.mean(step) < per_frame_cm, step
    assert 100 * np.linalg.norm(est[-1][:3, 3] - real[-1][:3, 3]) < end_cm
    assert abs(yaw_of(est[-1]) - yaw_of(real[-1])) < 0.5  # degrees, over the 24-degree turn of 01 too


def test_a_source_without_poses_names_the_fix(sim_bag, tmp_path):
    from occmae_core.sources import frames_by_drive as drives
    from occmae_core.pointcloud2 import encode
    from occmae_core.sources import iter_frames
    from occmae_core.sources.writer import BagWriter

    bare = tmp_path / "bare"
    with BagWriter(bare) as w:  # the simulated drive's clouds without /tf
        for f in iter_frames([sim_bag], fields=["intensity"]):
            w.write_cloud("/points", encode({c: f.points[:, k].copy() for k, c in enumerate(f.channels)}), f.stamp_ns,
                          "velodyne")
    with pytest.raises(ValueError, match=r"bare.*5 of 5 frames have no pose.*--poses estimate"):
        drives([str(bare)], None, ["intensity"], "given")
    groups = drives([str(bare)], None, ["intensity"], "estimate")
    poses = next(iter(groups.values()))
    assert len(poses) == 5 and all(f.pose is not None for f in poses)
    np.testing.assert_allclose(poses[0].pose, np.eye(4), atol=1e-9)
