"""PointCloud2 codec: the five driver layouts of the notes, both byte orders, padding, organized clouds, NaN,
count > 1, random layouts (hypothesis) and every invalid layout."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from occmae_core.pointcloud2 import (DATATYPES, VELODYNE_DTYPE, CloudMessage, PointCloudLayoutError, PointField,
                                     decode, encode)


def _dt(spec, itemsize):
    return np.dtype({"names": [s[0] for s in spec], "formats": [s[1] for s in spec],
                     "offsets": [s[2] for s in spec], "itemsize": itemsize})


LAYOUTS = {
    "velodyne": VELODYNE_DTYPE,
    "ouster": _dt([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("intensity", "<f4", 16), ("t", "<u4", 20),
                   ("reflectivity", "<u2", 24), ("ring", "<u2", 26), ("ambient", "<u2", 28), ("range", "<u4", 32)], 48),
    "livox": _dt([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("intensity", "<f4", 12), ("tag", "u1", 16),
                  ("line", "u1", 17), ("timestamp", "<f8", 18)], 26),
    "autoware": _dt([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("intensity", "u1", 12),
                     ("return_type", "u1", 13), ("channel", "<u2", 14), ("azimuth", "<f4", 16),
                     ("elevation", "<f4", 20), ("distance", "<f4", 24), ("time_stamp", "<u4", 28)], 32),
    "pcl_xyzi": _dt([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("intensity", "<f4", 16)], 32),
    "count3": _dt([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("normal", ("<f4", (3,)), 12),
                   ("ring", "<u2", 24)], 28),
}


def random_points(dtype: np.dtype, n: int, rng: np.random.Generator, nan_every: int = 0) -> np.ndarray:
    """Random values for every field; every ``nan_every``-th point gets a NaN in x, y or z."""
    arr = np.zeros(n, dtype=dtype)
    for name in dtype.names:
        sub = dtype.fields[name][0]
        base, shape = (sub.base, sub.shape) if sub.shape else (sub, ())
        size = (n,) + shape
        if base.kind == "f":
            vals = rng.uniform(-100, 100, size)
        else:
            info = np.iinfo(base)
            # float32 output holds integers exactly up to 2**24
            vals = rng.integers(max(info.min, -(2 ** 24)), min(info.max, 2 ** 24), size, endpoint=True)
        arr[name] = vals
    if nan_every:
        for k, axis in enumerate("xyz"):
            arr[axis][k::nan_every * 3] = np.nan
    return arr


def expected_columns(arr: np.ndarray) -> tuple[np.ndarray, list[str]]:
    cols, names = [], []
    for name in arr.dtype.names:
        v = arr[name]
        if v.ndim == arr.ndim + 1:
            for i in range(v.shape[-1]):
                cols.append(v[..., i].astype(np.float32))
                names.append(f"{name}[{i}]")
        else:
            cols.append(v.astype(np.float32))
            names.append(name)
    return np.stack(cols, axis=-1), names


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("bigendian", [False, True])
def test_round_trip_driver_layouts(layout, bigendian):
    rng = np.random.default_rng(1)
    h, w = 4, 37
    arr = random_points(LAYOUTS[layout], h * w, rng, nan_every=5)
    msg = encode(arr, organized_shape=(h, w), is_bigendian=bigendian, row_padding=6)
    assert msg.row_step == w * LAYOUTS[layout].itemsize + 6
    assert msg.is_dense is False
    want, names = expected_columns(arr.reshape(h, w))

    org = decode(msg, organized=True)
    assert org.points.shape == (h, w, len(names))
    assert list(org.channels) == names
    np.testing.assert_array_equal(org.points, want)

    flat = decode(msg)
    finite = np.isfinite(want[..., :3]).all(axis=-1).reshape(-1)
    np.testing.assert_array_equal(flat.points, want.reshape(-1, len(names))[finite])
    assert flat.points.flags["C_CONTIGUOUS"] and flat.points.flags["WRITEABLE"] and flat.points.dtype == np.float32


def test_big_endian_buffer_is_never_swapped_in_place():
    arr = random_points(VELODYNE_DTYPE, 100, np.random.default_rng(2))
    msg = encode(arr, is_bigendian=True)
    before = bytes(msg.data)
    first = decode(msg).points
    second = decode(msg).points
    assert bytes(msg.data) == before
    np.testing.assert_array_equal(first, second)
    np.testing.assert_array_equal(first[:, 0], arr["x"])


def test_decodes_read_only_bytes_and_selects_fields_in_order():
    arr = random_points(LAYOUTS["ouster"], 50, np.random.default_rng(3))
    msg = encode(arr)
    msg = replace(msg, data=bytes(msg.data))  # bag readers hand out read-only buffers
    out = decode(msg, ["ring", "x"])
    assert out.channels == ("ring", "x")
    np.testing.assert_array_equal(out.points[:, 1], arr["x"])
    out.points[0, 0] = -1  # a fresh, writable array
    with pytest.raises(PointCloudLayoutError, match="no field 'nope'"):
        decode(msg, ["nope"])


def test_non_finite_points_dropped_even_when_is_dense_claims_otherwise():
    arr = random_points(VELODYNE_DTYPE, 10, np.random.default_rng(4))
    arr["y"][3] = np.inf
    arr["z"][7] = np.nan
    msg = replace(encode(arr), is_dense=True)
    assert len(decode(msg).points) == 8


def test_drop_zeros_option_for_old_ouster_recordings():
    arr = random_points(LAYOUTS["ouster"], 10, np.random.default_rng(5))
    for a in "xyz":
        arr[a][[1, 4]] = 0.0
    msg = encode(arr)
    assert len(decode(msg).points) == 10
    assert len(decode(msg, drop_zeros=True).points) == 8


def test_encode_reports_honest_is_dense_and_fills_data_as_array():
    import array

    arr = random_points(VELODYNE_DTYPE, 10, np.random.default_rng(6))
    msg = encode(arr)
    assert msg.is_dense is True and isinstance(msg.data, array.array)
    assert len(msg.data) == 10 * 22 and msg.point_step == 22 and (msg.height, msg.width) == (1, 10)
    assert [(f.name, f.offset, f.datatype) for f in msg.fields][:2] == [("x", 0, 7), ("y", 4, 7)]


def test_encode_from_mapping_keeps_integer_types():
    msg = encode({"x": np.arange(3, dtype=np.float32), "y": np.zeros(3), "z": np.ones(3),
                  "ring": np.array([1, 2, 3], dtype=np.uint16)})
    assert [f.datatype for f in msg.fields] == [7, 8, 8, 4]
    np.testing.assert_array_equal(decode(msg).channel("ring"), [1, 2, 3])


# ------------------------------------------------------------------ random valid layouts
@st.composite
def layouts(draw):
    n_extra = draw(st.integers(0, 4))
    names = ["x", "y", "z"] + [f"f{i}" for i in range(n_extra)]
    order = draw(st.permutations(names))
    spec, offset = [], 0
    for name in order:
        code = draw(st.integers(1, 8)) if name not in "xyz" else draw(st.sampled_from([7, 8]))
        count = draw(st.integers(1, 3)) if name not in "xyz" else 1
        offset += draw(st.integers(0, 3))  # unaligned and padded fields
        base = DATATYPES[code]
        spec.append((name, (base, (count,)) if count > 1 else base, offset))
        offset += base.itemsize * count
    point_step = offset + draw(st.integers(0, 5))
    return _dt(spec, point_step)


@settings(max_examples=60, deadline=None)
@given(layouts(), st.booleans(), st.integers(1, 3), st.integers(0, 20), st.integers(0, 7), st.integers(0, 2 ** 31))
def test_random_layouts_round_trip(dtype, bigendian, h, w, padding, seed):
    rng = np.random.default_rng(seed)
    arr = random_points(dtype, h * w, rng, nan_every=4 if h * w >= 12 else 0)
    msg = encode(arr, organized_shape=(h, w), is_bigendian=bigendian, row_padding=padding)
    want, names = expected_columns(arr.reshape(h, w))
    got = decode(msg, organized=True)
    assert list(got.channels) == names
    np.testing.assert_array_equal(got.points, want)
    flat = decode(msg)
    xyz = [names.index(a) for a in "xyz"]
    keep = np.isfinite(want[..., xyz]).all(axis=-1).reshape(-1)
    np.testing.assert_array_equal(flat.points, want.reshape(-1, len(names))[keep])


# ------------------------------------------------------------------ invalid layouts
def _msg(fields, point_step=16, width=2, height=1, row_step=None, data_len=None):
    row_step = width * point_step if row_step is None else row_step
    n = row_step * height if data_len is None else data_len
    return CloudMessage(height, width, fields, False, point_step, row_step, bytes(n), True)


XYZ = [PointField("x", 0, 7), PointField("y", 4, 7), PointField("z", 8, 7)]


@pytest.mark.parametrize("msg, pattern", [
    (_msg(XYZ + [PointField("i", 12, 9)]), r"field 'i' has datatype 9; valid PointField datatypes are 1\.\.8"),
    (_msg(XYZ + [PointField("x", 12, 7)]), r"field 'x' appears twice"),
    (_msg(XYZ[:2] + [PointField("z", 20, 7)], point_step=22),
     r"field 'z' \(offset 20, float32\) runs past point_step 22"),
    (_msg(XYZ + [PointField("n", 8, 7, 3)]), r"field 'n' \(offset 8, float32 x 3\) runs past point_step 16"),
    (_msg(XYZ + [PointField("c", 12, 2, 0)]), r"field 'c' has count 0"),
    (_msg(XYZ, data_len=20), r"data holds 20 bytes; .* need at least 32"),
    (_msg(XYZ, row_step=20), r"row_step 20 is less than width 2 x point_step 16 = 32"),
    (_msg(XYZ, point_step=0), r"point_step is 0"),
    (_msg(XYZ, width=100_000, height=100_000, data_len=0), r"exceeds"),
])
def test_invalid_layouts_raise_named_errors(msg, pattern):
    with pytest.raises(PointCloudLayoutError, match=pattern):
        decode(msg)


def test_missing_xyz_is_named():
    from occmae_core.sources.bags import frame_from_message

    msg = _msg([PointField("a", 0, 7)])
    msg.header = type("H", (), {"stamp": 0, "frame_id": "f"})()
    with pytest.raises(PointCloudLayoutError, match="no field 'x'"):
        frame_from_message(msg, 0, None)


# ------------------------------------------------------------------ wire parsers against rosbags
def rosbags_cloud(ts, cloud: CloudMessage, sec: int, nanosec: int, frame_id: str):
    """A rosbags sensor_msgs/PointCloud2 carrying ``cloud``."""
    t = ts.types
    return t["sensor_msgs/msg/PointCloud2"](
        header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                        frame_id=frame_id),
        height=cloud.height, width=cloud.width,
        fields=[t["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
                for f in cloud.fields],
        is_bigendian=False, point_step=cloud.point_step, row_step=cloud.row_step,
        data=np.frombuffer(cloud.data, np.uint8), is_dense=cloud.is_dense)

@pytest.mark.parametrize("little_endian", [True, False])
def test_cdr_and_ros1_parsers_agree_with_rosbags(little_endian):
    from rosbags.typesys import Stores, get_typestore

    from occmae_core.sources.wire import parse_cdr_pointcloud2, parse_ros1_pointcloud2

    arr = random_points(LAYOUTS["livox"], 33, np.random.default_rng(7), nan_every=3)
    cloud = encode(arr, organized_shape=(3, 11), row_padding=2)
    ts = get_typestore(Stores.ROS2_JAZZY)
    msg = rosbags_cloud(ts, cloud, 12, 345, "lidar_top")
    raw = ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2", little_endian=little_endian)
    parsed = parse_cdr_pointcloud2(raw)
    assert parsed.header.stamp == 12 * 10 ** 9 + 345 and parsed.header.frame_id == "lidar_top"
    assert (parsed.height, parsed.width, parsed.point_step, parsed.row_step) == (3, 11, cloud.point_step, cloud.row_step)
    assert [(f.name, f.offset, f.datatype, f.count) for f in parsed.fields] == \
        [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields]
    assert parsed.is_dense is False
    np.testing.assert_array_equal(decode(parsed, organized=True).points, decode(cloud, organized=True).points)

    # rosbags writes a ROS 2 Header to the ROS 1 wire without seq; ROS 1 recorders put a uint32 seq first
    raw1 = b"\x07\x00\x00\x00" + bytes(ts.serialize_ros1(msg, "sensor_msgs/msg/PointCloud2"))
    p1 = parse_ros1_pointcloud2(raw1)
    assert p1.header.frame_id == "lidar_top" and p1.header.stamp == 12 * 10 ** 9 + 345
    np.testing.assert_array_equal(decode(p1, organized=True).points, decode(cloud, organized=True).points)


def test_truncated_cdr_names_the_problem():
    from occmae_core.sources.wire import WireFormatError, parse_cdr_pointcloud2

    cloud = encode(random_points(VELODYNE_DTYPE, 4, np.random.default_rng(8)))
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    msg = rosbags_cloud(ts, cloud, 1, 2, "v")
    raw = bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
    with pytest.raises(WireFormatError, match="runs past the message end"):
        parse_cdr_pointcloud2(raw[:-40])
    # cut at every byte, in both wire formats: the named error or a cloud, never another exception
    from occmae_core.pointcloud2 import PointCloudLayoutError
    from occmae_core.sources.wire import parse_ros1_pointcloud2

    ros1 = bytes(ts.cdr_to_ros1(raw, "sensor_msgs/msg/PointCloud2"))
    for parse, whole in ((parse_cdr_pointcloud2, raw), (parse_ros1_pointcloud2, ros1)):
        for cut in range(len(whole)):
            try:
                decode(parse(whole[:cut]))
            except (WireFormatError, PointCloudLayoutError):
                pass


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(__import__("tests.fuzz_clouds", fromlist=["KINDS"]).KINDS), st.integers(0, 2 ** 32 - 1))
def test_fuzzed_clouds_decode_exactly_or_raise_the_named_error(kind, seed):
    """Random layouts, NaN and Inf, row padding, oversized and truncated buffers, sizes whose product overflows,
    duplicate, unknown, zero-count, overlapping and missing fields: the exact points or the named error."""
    from tests.fuzz_clouds import outcome, random_case

    case = random_case(np.random.default_rng(seed), kind)
    result = outcome(case)
    assert result == ("decoded" if case.expected is not None else f"rejected: {kind}"), result


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_xyz_rows_is_the_buffer_itself_where_x_y_z_lead_each_point(layout):
    from occmae_core.pointcloud2 import xyz_rows

    arr = random_points(LAYOUTS[layout], 37, np.random.default_rng(5))
    msg = encode(arr)
    rows = xyz_rows(msg)
    if LAYOUTS[layout].itemsize % 4:  # livox: 26-byte points do not divide into float32 columns
        assert rows is None
        return
    assert rows.shape == (37, LAYOUTS[layout].itemsize // 4) and np.shares_memory(rows, np.frombuffer(msg.data, np.uint8))
    np.testing.assert_array_equal(rows[:, :3], np.stack([arr["x"], arr["y"], arr["z"]], 1))


def test_xyz_rows_declines_what_it_cannot_view():
    from occmae_core.pointcloud2 import xyz_rows

    arr = random_points(LAYOUTS["pcl_xyzi"], 10, np.random.default_rng(6))
    msg = encode(arr)
    assert xyz_rows(replace(msg, is_bigendian=True)) is None
    assert xyz_rows(replace(msg, row_step=msg.row_step + 4, data=bytes(msg.data) + bytes(4))) is None
    swapped = [replace(f, offset={"x": 4, "y": 0}.get(f.name, f.offset)) for f in msg.fields]
    assert xyz_rows(replace(msg, fields=swapped)) is None  # y before x
    doubles = encode(np.zeros(4, _dt([("x", "<f8", 0), ("y", "<f8", 8), ("z", "<f8", 16)], 24)))
    assert xyz_rows(doubles) is None
