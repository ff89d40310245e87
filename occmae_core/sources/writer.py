"""Write rosbag2 bags (MCAP by default) of PointCloud2 and TF messages with rosbags."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from occmae_core.pointcloud2 import CloudMessage


class BagWriter:
    """A rosbag2 writer for clouds and transforms, with the ROS 2 Jazzy message definitions.

    Args:
        path: the bag folder to create (it must not exist).
        storage: ``"mcap"`` or ``"sqlite3"``.
        compression: None, or rosbag2's zstd compression per ``"file"`` or per ``"message"``.
    """

    def __init__(self, path: str | Path, storage: str = "mcap", compression: str | None = None):
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"{self.path}: already exists; choose a new bag folder")
        plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self._writer = Writer(self.path, version=9, storage_plugin=plugin)
        if compression is not None:
            mode = {"file": CompressionMode.FILE, "message": CompressionMode.MESSAGE}[compression]
            self._writer.set_compression(mode, CompressionFormat.ZSTD)
        self._writer.open()
        self._conns: dict[str, object] = {}

    def _conn(self, topic: str, msgtype: str):
        if topic not in self._conns:
            self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=self.typestore)
        return self._conns[topic]

    def _header(self, stamp_ns: int, frame_id: str):
        t = self.typestore.types
        return t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000),
            frame_id=frame_id)

    def write_cloud(self, topic: str, cloud: CloudMessage, stamp_ns: int, frame_id: str,
                    log_time_ns: int | None = None) -> None:
        """One sensor_msgs/PointCloud2 (log time defaults to the stamp)."""
        t = self.typestore.types
        fields = [t["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
                  for f in cloud.fields]
        msg = t["sensor_msgs/msg/PointCloud2"](
            header=self._header(stamp_ns, frame_id), height=cloud.height, width=cloud.width, fields=fields,
            is_bigendian=cloud.is_bigendian, point_step=cloud.point_step, row_step=cloud.row_step,
            data=np.frombuffer(cloud.data, dtype=np.uint8), is_dense=cloud.is_dense)
        self._write(topic, "sensor_msgs/msg/PointCloud2", msg, stamp_ns if log_time_ns is None else log_time_ns)

    def write_transforms(self, topic: str, stamp_ns: int,
                         transforms: Sequence[tuple[str, str, np.ndarray, np.ndarray]]) -> None:
        """One tf2_msgs/TFMessage of (parent, child, translation (3,), quaternion x, y, z, w (4,))."""
        t = self.typestore.types
        items = []
        for parent, child, trans, quat in transforms:
            items.append(t["geometry_msgs/msg/TransformStamped"](
                header=self._header(stamp_ns, parent), child_frame_id=child,
                transform=t["geometry_msgs/msg/Transform"](
                    translation=t["geometry_msgs/msg/Vector3"](x=float(trans[0]), y=float(trans[1]), z=float(trans[2])),
                    rotation=t["geometry_msgs/msg/Quaternion"](x=float(quat[0]), y=float(quat[1]), z=float(quat[2]),
                                                               w=float(quat[3])))))
        self._write(topic, "tf2_msgs/msg/TFMessage", t["tf2_msgs/msg/TFMessage"](transforms=items), stamp_ns)

    def _write(self, topic: str, msgtype: str, msg: object, log_time_ns: int) -> None:
        self._writer.write(self._conn(topic, msgtype), log_time_ns, self.typestore.serialize_cdr(msg, msgtype))

    def set_custom_data(self, key: str, value: str) -> None:
        """A key/value pair in metadata.yaml's custom_data."""
        self._writer.set_custom_data(key, value)

    def close(self) -> None:
        self._writer.close()

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, exc_type, *exc: object) -> None:
        self.close()
