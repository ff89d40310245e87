"""numpy <-> ROS 2 messages: PointCloud2, OccupancyGrid, Float32MultiArray, MarkerArray, DiagnosticArray.

Array fields are filled through ``array.array`` (assigning a numpy array to a message field copies it element by
element: 250 ms for a 3.8 MB cloud against 0.6 ms this way).
"""
from __future__ import annotations

import array
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point
from nav_msgs.msg import OccupancyGrid
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Float32MultiArray, Header, MultiArrayDimension
from visualization_msgs.msg import Marker, MarkerArray

from occmae_core.pointcloud2 import CloudMessage, encode


def _bytes(arr: np.ndarray | memoryview | bytes) -> array.array:
    out = array.array("B")
    out.frombytes(memoryview(np.ascontiguousarray(arr)).cast("B") if isinstance(arr, np.ndarray) else arr)
    return out


def to_ros_cloud(cloud: CloudMessage, header: Header) -> PointCloud2:
    """A sensor_msgs/PointCloud2 from an encoded cloud body."""
    msg = PointCloud2()
    msg.header = header
    msg.height, msg.width = cloud.height, cloud.width
    msg.fields = [PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in cloud.fields]
    msg.is_bigendian = cloud.is_bigendian
    msg.point_step, msg.row_step = cloud.point_step, cloud.row_step
    msg.data = cloud.data
    msg.is_dense = cloud.is_dense
    return msg


def cloud_from_serialized(cloud: Any, stamp_ns: int, frame_id: str) -> PointCloud2:
    """A sensor_msgs/PointCloud2 from any PointCloud2-like object (a bag's), data copied once."""
    msg = PointCloud2()
    msg.header = header_of(stamp_ns, frame_id)
    msg.height, msg.width = int(cloud.height), int(cloud.width)
    msg.fields = [PointField(name=str(f.name), offset=int(f.offset), datatype=int(f.datatype), count=int(f.count))
                  for f in cloud.fields]
    msg.is_bigendian = bool(cloud.is_bigendian)
    msg.point_step, msg.row_step = int(cloud.point_step), int(cloud.row_step)
    msg.data = _bytes(np.frombuffer(cloud.data, dtype=np.uint8))
    msg.is_dense = bool(cloud.is_dense)
    return msg


def header_of(stamp_ns: int, frame_id: str) -> Header:
    return Header(stamp=Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)),
                  frame_id=frame_id)


def xyz_cloud(xyz: np.ndarray, header: Header, **channels: np.ndarray) -> PointCloud2:
    """PointCloud2 of (N, 3) float32 points plus float32 channels (e.g. probability=...)."""
    cols = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}
    cols.update({k: np.asarray(v, dtype=np.float32) for k, v in channels.items()})
    return to_ros_cloud(encode({k: v.astype(np.float32, copy=False) for k, v in cols.items()}), header)


def feature_cloud(xyz: np.ndarray, features: np.ndarray, header: Header) -> PointCloud2:
    """Stride-8 encoder voxels: x, y, z of the voxel centre and f0 .. f{C-1}, all float32 (point_step 4 (3 + C))."""
    n, c = features.shape
    names = ["x", "y", "z"] + [f"f{i}" for i in range(c)]
    dtype = np.dtype({"names": names, "formats": ["<f4"] * len(names), "offsets": [4 * i for i in range(len(names))],
                      "itemsize": 4 * len(names)})
    packed = np.empty(n, dtype=dtype)
    flat = packed.view(np.float32).reshape(n, len(names))
    flat[:, :3] = xyz
    flat[:, 3:] = features
    return to_ros_cloud(encode(packed), header)


def occupancy_grid(cells: np.ndarray, resolution: float, origin_xy: tuple[float, float], header: Header
                   ) -> OccupancyGrid:
    """nav_msgs/OccupancyGrid from (ny, nx) int8 cells (0..100, -1 unknown), ``data[iy * nx + ix]``; the origin
    is the corner of cell (0, 0)."""
    msg = OccupancyGrid()
    msg.header = header
    msg.info.map_load_time = header.stamp
    msg.info.resolution = float(resolution)
    msg.info.height, msg.info.width = int(cells.shape[0]), int(cells.shape[1])
    msg.info.origin.position.x, msg.info.origin.position.y = float(origin_xy[0]), float(origin_xy[1])
    msg.info.origin.orientation.w = 1.0
    data = array.array("b")
    data.frombytes(np.ascontiguousarray(cells, dtype=np.int8).tobytes())
    msg.data = data
    return msg


def float32_multiarray(arr: np.ndarray, labels: tuple[str, ...]) -> Float32MultiArray:
    """std_msgs/Float32MultiArray with one dimension per axis of ``arr`` (row-major strides)."""
    msg = Float32MultiArray()
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    stride = arr.size
    for size, label in zip(arr.shape, labels):
        msg.layout.dim.append(MultiArrayDimension(label=label, size=int(size), stride=int(stride)))
        stride //= max(int(size), 1)
    data = array.array("f")
    data.frombytes(arr.tobytes())
    msg.data = data
    return msg


def cube_markers(xyz: np.ndarray, size: tuple[float, float, float], header: Header, max_cubes: int) -> MarkerArray:
    """One CUBE_LIST marker of at most ``max_cubes`` voxels (decimated evenly), and a DELETEALL first."""
    step = max(1, int(np.ceil(len(xyz) / max(max_cubes, 1))))
    pts = xyz[::step]
    clear = Marker(header=header, action=Marker.DELETEALL)
    m = Marker(header=header, ns="occupancy", id=0, type=Marker.CUBE_LIST, action=Marker.ADD)
    m.pose.orientation.w = 1.0
    m.scale.x, m.scale.y, m.scale.z = (float(s) for s in size)
    m.color.r, m.color.g, m.color.b, m.color.a = 0.2, 0.7, 1.0, 0.8
    m.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in pts]
    return MarkerArray(markers=[clear, m])


def quantile_text(values, q: float, empty: str = "nan") -> str:
    """The ``q`` quantile (0..1, the nearest rank) of ``values`` as diagnostics text with one decimal; ``empty``
    when there are none."""
    xs = sorted(values)
    return f"{xs[min(len(xs) - 1, int(q * len(xs)))]:.1f}" if xs else empty


def diagnostics(name: str, hardware_id: str, level: bytes, message: str, values: dict[str, Any], stamp: Time
                ) -> DiagnosticArray:
    status = DiagnosticStatus(level=level, name=name, message=message, hardware_id=hardware_id,
                              values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
    return DiagnosticArray(header=Header(stamp=stamp), status=[status])
