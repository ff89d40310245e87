"""Frame sources on every real file of ../shared/realdata, and on bags and files the tests write themselves."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from occmae_core.pointcloud2 import decode, encode
from occmae_core.sources import (Bag, BagReadError, PointFileError, SourceError, expand_sources, iter_frames,
                                 normalize_intensity)
from occmae_core.sources.writer import BagWriter


def kitti_bin(path: Path) -> np.ndarray:
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


# ------------------------------------------------------------------ real LiDAR bags
def test_velodyne_mcap_bag_equals_the_kitti_sequence_files(realdata):
    frames = list(iter_frames([realdata / "bags_ros2/kitti_sequence_velodyne_mcap"]))
    files = sorted((realdata / "kitti_sequence").glob("*.bin"))
    assert len(frames) == len(files) == 6
    for frame, f in zip(frames, files):
        assert frame.channels == ("x", "y", "z", "intensity", "ring", "time")
        assert frame.frame_id == "velodyne" and frame.origin.topic == "/velodyne_points"
        np.testing.assert_array_equal(frame.points[:, :4], kitti_bin(f))
    stamps = np.diff([f.stamp_ns for f in frames])
    assert np.all(stamps == 100_000_000)


def test_pcl_sqlite3_bag_equals_the_kitti_object_files(realdata):
    frames = list(iter_frames([realdata / "bags_ros2/kitti_object_pclxyzi_sqlite3"]))
    files = sorted((realdata / "kitti_object").glob("*.bin"))
    assert len(frames) == len(files) == 6
    for frame, f in zip(frames, files):
        assert frame.channels == ("x", "y", "z", "intensity") and frame.frame_id == "lidar"
        np.testing.assert_array_equal(frame.points, kitti_bin(f))


def test_bare_storage_files_read_like_their_folders(realdata):
    folder = realdata / "bags_ros2/kitti_sequence_velodyne_mcap"
    a = list(iter_frames([folder]))
    b = list(iter_frames([folder / "kitti_sequence_velodyne_mcap.mcap"]))
    c = list(iter_frames([realdata / "bags_ros2/kitti_object_pclxyzi_sqlite3/kitti_object_pclxyzi_sqlite3.db3"]))
    assert len(b) == 6 and len(c) == 6
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.points, y.points)


def test_ouster_ros1_profile_mcap_decodes_to_organized_64_by_2048(realdata):
    path = realdata / "bags_ros1_mcap/ouster_os1_64.mcap"
    with Bag(path) as bag:
        info = bag.pointcloud_topic()
        assert info.topic == "/os1_cloud_node/points" and info.count == 2
        clouds = [decode(m, organized=True) for _, _, m in bag.messages([info.topic])]
        assert sum(t.count for t in bag.topics()) == 273
    assert len(clouds) == 2
    for c in clouds:
        assert c.points.shape[:2] == (64, 2048)
        assert c.channels[:4] == ("x", "y", "z", "intensity")
    frames = list(iter_frames([path]))
    assert [f.organized_shape for f in frames] == [(64, 2048)] * 2
    # 65 % of the points are (0, 0, 0) no-returns although is_dense is true
    kept = list(iter_frames([path], drop_zeros=True))
    frac = len(kept[0].points) / len(frames[0].points)
    assert 0.25 < frac < 0.45
    assert not np.any(np.all(kept[0].xyz == 0, axis=1))


def test_ros1_bag_with_several_cloud_topics_needs_a_choice(realdata):
    path = realdata / "bags_ros1/sick_lms1xx_rms1xxx.bag"
    with pytest.raises(BagReadError) as err:
        list(iter_frames([path]))
    msg = str(err.value)
    assert "3 PointCloud2 topics" in msg and "/cloud (sensor_msgs/msg/PointCloud2, 89)" in msg
    frames = list(iter_frames([path], topic="/cloud"))
    assert len(frames) == 89 and all(len(f.points) <= 541 for f in frames)
    with pytest.raises(BagReadError, match="is sensor_msgs/msg/LaserScan, not sensor_msgs/PointCloud2"):
        list(iter_frames([path], topic="/sick_lms_1xx/scan"))


def test_pcd_and_kitti_files_folders_and_globs(realdata):
    pcd = list(iter_frames([realdata / "pcd_hdl32"]))
    assert [len(f.points) for f in pcd] == [69088, 69792]  # the POINTS of the two headers
    assert pcd[0].channels == ("x", "y", "z", "intensity")
    assert pcd[0].channel("intensity").max() > 1  # 0..215 scale, reported and normalised on request
    assert normalize_intensity(pcd[0]) == pytest.approx(1 / 255)
    assert pcd[0].channel("intensity").max() <= 1
    globbed = list(iter_frames([str(realdata / "kitti_object" / "00000[0-2].bin")]))
    assert len(globbed) == 3 and [f.origin.index for f in globbed] == [0, 1, 2]
    np.testing.assert_array_equal(globbed[2].points, kitti_bin(realdata / "kitti_object/000002.bin"))
    assert normalize_intensity(globbed[0]) == 1.0


def test_every_rosbag2_test_bag_reads_its_declared_count_or_says_why(realdata, caplog):
    root = realdata / "rosbag2_test_bags"
    paths = sorted({p.parent for p in root.rglob("metadata.yaml")}
                   | {p for p in root.rglob("*") if p.suffix in (".mcap", ".db3", ".bag")})
    assert len(paths) > 40
    readable = 0
    for p in paths:
        try:
            with Bag(p) as bag:
                declared = sum(t.count for t in bag.topics())
                read = sum(1 for _ in bag.messages([t.topic for t in bag.topics()], raw=True))
        except BagReadError as exc:
            assert str(p) in str(exc) and "cannot open" in str(exc)
            continue
        assert read == declared, p
        readable += 1
    assert readable >= len(paths) - 3
    # the pitfall: folders that yield nothing through rosbags are read through their storage files
    talker = root / "rosbag2_py/test/resources/sqlite3/talker"
    with caplog.at_level(logging.WARNING):
        with Bag(talker) as bag:
            assert sum(1 for _ in bag.messages(["/topic", "/rosout"], raw=True)) == 20
    assert "yields no messages" in caplog.text and "talker.db3" in caplog.text


def test_undecodable_types_are_named(realdata):
    path = realdata / "rosbag2_test_bags/rosbag2_tests/resources/mcap/wrong_rmw_test"
    with Bag(path) as bag, pytest.raises(BagReadError, match="wrong_format"):
        list(bag.messages([t.topic for t in bag.topics()]))
    path = realdata / "rosbag2_test_bags/rosbag2_transport/test/resources/sqlite3/rewriter_a"
    with Bag(path) as bag, pytest.raises(BagReadError, match="cannot deserialize test_msgs/msg/Empty"):
        list(bag.messages([t.topic for t in bag.topics()]))


# ------------------------------------------------------------------ poses
def test_tf_poses_from_rosbag2_and_ros1_agree_and_interpolate(realdata):
    from occmae_core.sources.poses import read_poses

    bufs = []
    for name in ("tf_example", "tf_example.bag"):
        with Bag(realdata / "tf_bags" / name) as bag:
            bufs.append(read_poses(bag))
    a, b = bufs
    assert len(a) == len(b) == 518 and a.root("base_link") == "odom"
    edge = a._edges["base_footprint"]
    t0, t1 = edge.stamps[100], edge.stamps[101]
    mid = (t0 + t1) // 2
    pa, pb = a.lookup("base_link", mid), b.lookup("base_link", mid)
    np.testing.assert_allclose(pa, pb, atol=1e-9)
    static = a.lookup("base_link", t0) @ np.linalg.inv(a.lookup("base_footprint", t0))
    # base_link = base_footprint composed with the static offset; midpoint translation is halfway
    np.testing.assert_allclose(static[:3, :3], np.eye(3), atol=1e-6)
    half = 0.5 * (a.lookup("base_footprint", t0)[:3, 3] + a.lookup("base_footprint", t1)[:3, 3])
    np.testing.assert_allclose(a.lookup("base_footprint", mid)[:3, 3], half, atol=1e-6)
    from occmae_core.sources.poses import PoseLookupError

    with pytest.raises(PoseLookupError, match="no transform names frame 'velodyne'"):
        a.lookup("velodyne", mid)
    with pytest.raises(PoseLookupError, match="10000 ms after the newest transform"):
        a.lookup("base_link", edge.stamps[-1] + 10 ** 10)


def test_simulated_bag_poses_attach_to_frames(sim_bag):
    from occmae_core.simulate import Simulation

    sim = Simulation("hdl64", 3)
    frames = list(iter_frames([sim_bag], with_poses=True))
    assert len(frames) == 5
    for i, f in enumerate(frames):
        np.testing.assert_allclose(f.pose, sim.sensor_pose(i), atol=1e-9)


def test_odometry_poses_and_slerp():
    from occmae_core.sources.poses import PoseBuffer

    buf = PoseBuffer()
    s = np.sin(np.pi / 4)
    buf.add("odom", "base", 0, [0, 0, 0], [0, 0, 0, 1])
    buf.add("odom", "base", 10, [10, 0, 0], [0, 0, s, s])  # 90 degrees about z
    buf.add("base", "lidar", 0, [1, 0, 2], [0, 0, 0, 1], static=True)
    m = buf.lookup("lidar", 5)
    yaw = np.degrees(np.arctan2(m[1, 0], m[0, 0]))
    assert yaw == pytest.approx(45.0)
    np.testing.assert_allclose(m[:3, 3], [5 + np.cos(np.radians(45)), np.sin(np.radians(45)), 2], atol=1e-9)


# ------------------------------------------------------------------ bags the tests write
def _write_bag(path: Path, clouds, storage="mcap", topic="/points"):
    with BagWriter(path, storage=storage) as w:
        for i, c in enumerate(clouds):
            w.write_cloud(topic, c, 1_000 + i * 100_000_000, "lidar")


def test_written_bags_round_trip_in_both_storages_and_byte_orders(tmp_path):
    from tests.test_pointcloud2 import LAYOUTS, random_points

    rng = np.random.default_rng(0)
    for storage in ("mcap", "sqlite3"):
        for name, dtype in LAYOUTS.items():
            arr = random_points(dtype, 60, rng, nan_every=4)
            clouds = [encode(arr, organized_shape=(3, 20), is_bigendian=True, row_padding=3), encode(arr)]
            path = tmp_path / f"{storage}_{name}"
            _write_bag(path, clouds, storage)
            frames = list(iter_frames([path]))
            assert len(frames) == 2, (storage, name)
            np.testing.assert_array_equal(frames[0].points, frames[1].points)
            assert frames[0].organized_shape == (3, 20) and frames[1].organized_shape is None
            np.testing.assert_array_equal(frames[1].channel("x"), arr["x"][np.isfinite(arr["x"] + arr["y"] + arr["z"])])


def test_truncated_bag_names_the_file(tmp_path):
    from occmae_core.simulate import SIM_DTYPE

    arr = np.zeros(1000, SIM_DTYPE)
    _write_bag(tmp_path / "good", [encode(arr)] * 4)
    mcap = tmp_path / "good" / "good.mcap"
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    with pytest.raises(BagReadError, match=str(bad)):
        list(iter_frames([bad]))
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag at all" * 10)
    with pytest.raises(BagReadError, match=str(junk)):
        list(iter_frames([junk]))


def test_file_errors_name_the_file(tmp_path):
    odd = tmp_path / "odd.bin"
    odd.write_bytes(b"\0" * 10)
    with pytest.raises(PointFileError, match=r"odd.bin: 10 bytes is not a whole number of 4-float32 points"):
        list(iter_frames([odd]))
    pcd = tmp_path / "broken.pcd"
    pcd.write_text("# .PCD v0.7\nVERSION 0.7\nFIELDS x y\n")
    with pytest.raises(PointFileError, match="broken.pcd"):
        list(iter_frames([pcd]))
    with pytest.raises(SourceError, match="matches no file"):
        expand_sources([str(tmp_path / "*.nothing")])
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="holds no bag or point cloud file"):
        expand_sources([tmp_path / "empty"])


def test_pcd_ascii_binary_and_compressed_agree(tmp_path):
    from pypcd4 import Encoding, PointCloud

    rng = np.random.default_rng(1)
    pts = rng.uniform(-50, 50, (500, 4)).astype(np.float32)
    pc = PointCloud.from_xyzi_points(pts)
    for enc in (Encoding.ASCII, Encoding.BINARY, Encoding.BINARY_COMPRESSED):
        pc.save(tmp_path / f"{enc.value}.pcd", encoding=enc)
    frames = list(iter_frames([tmp_path]))
    assert len(frames) == 3
    for f in frames:
        np.testing.assert_allclose(f.points, pts, rtol=1e-6)


def test_nuscenes_pcd_bin_has_five_channels(tmp_path):
    pts = np.arange(50, dtype=np.float32).reshape(10, 5)
    pts.tofile(tmp_path / "n.pcd.bin")
    (f,) = iter_frames([tmp_path / "n.pcd.bin"])
    assert f.channels == ("x", "y", "z", "intensity", "ring")
    np.testing.assert_array_equal(f.points, pts)


def test_compressed_mcap_chunks_read_like_the_zero_copy_path(tmp_path, sim_bag):
    """The zero-copy reader serves uncompressed chunks; lz4 and zstd chunks go through the mcap library."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    from occmae_core.sources.mcap_index import IndexedMcap

    src = next(sim_bag.glob("*.mcap"))
    with open(src, "rb") as f:
        summary = make_reader(f).get_summary()
    assert IndexedMcap(src, summary).usable
    ref = list(iter_frames([src], with_poses=True))
    for comp in (CompressionType.LZ4, CompressionType.ZSTD):
        dst = tmp_path / f"{comp.name.lower()}.mcap"
        with open(src, "rb") as f, open(dst, "wb") as g:
            reader = make_reader(f)
            writer = Writer(g, compression=comp)
            writer.start(profile="ros2", library="occmae-test")
            ids = {}
            for schema, channel, message in reader.iter_messages():
                if channel.id not in ids:
                    sid = writer.register_schema(schema.name, schema.encoding, schema.data)
                    ids[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, sid)
                writer.add_message(ids[channel.id], message.log_time, message.data, message.publish_time)
            writer.finish()
        with open(dst, "rb") as g:
            assert not IndexedMcap(dst, make_reader(g).get_summary()).usable
        got = list(iter_frames([dst], with_poses=True))
        assert len(got) == len(ref) == 5
        for a, b in zip(ref, got):
            np.testing.assert_array_equal(a.points, b.points)
            np.testing.assert_allclose(a.pose, b.pose)
            assert (a.stamp_ns, a.log_time_ns, a.frame_id) == (b.stamp_ns, b.log_time_ns, b.frame_id)
