"""KITTI odometry / SemanticKITTI sequence folders: scans with real poses (and point labels when present).

Layout of one sequence folder (``.../sequences/XX``)::

    velodyne/000000.bin ...   float32 x, y, z, intensity (metres, LiDAR frame)
    labels/000000.label ...   uint32 per point, low 16 bits the SemanticKITTI class (optional)
    poses.txt                 row k: 3 x 4 pose P_k of the left grey camera (cam0) in cam0's frame at scan 0
    calib.txt                 ``Tr:`` 3 x 4, LiDAR -> cam0 (differs per recording day: never a constant)
    times.txt                 row k: seconds since the start of the sequence (optional)

The LiDAR pose of scan k in the LiDAR frame of scan 0 is ``T_k = inv(Tr) @ P_k @ Tr``: ``P_k`` applied to LiDAR
points directly misaligns consecutive scans by 0.3-1 m.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from occmae_core.sources.files import KITTI_CHANNELS, FILE_PERIOD_NS, PointFileError, read_bin
from occmae_core.sources.frame import Frame, FrameOrigin


def is_kitti_sequence(path: Path) -> bool:
    """True for a folder with ``velodyne/`` scans, ``poses.txt`` and ``calib.txt``."""
    path = Path(path)
    return path.is_dir() and (path / "velodyne").is_dir() and (path / "poses.txt").is_file() \
        and (path / "calib.txt").is_file()


def _rows(path: Path, width: int) -> np.ndarray:
    """(K, width) float64 of a whitespace table; errors name the file and the line."""
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            raise PointFileError(f"{path}:{n}: not a row of numbers: {line[:60]!r}") from None
        if len(values) != width:
            raise PointFileError(f"{path}:{n}: {len(values)} numbers, expected {width}")
        rows.append(values)
    return np.array(rows, dtype=np.float64).reshape(-1, width)


def _homogeneous(m34: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :] = m34.reshape(3, 4)
    return m


def read_calibration(path: Path) -> np.ndarray:
    """(4, 4) ``Tr`` (LiDAR -> cam0) from a KITTI odometry ``calib.txt``."""
    for line in Path(path).read_text().splitlines():
        key, _, rest = line.partition(":")
        if key.strip() == "Tr":
            values = rest.split()
            if len(values) != 12:
                raise PointFileError(f"{path}: Tr has {len(values)} numbers, expected 12")
            return _homogeneous(np.array([float(v) for v in values]))
    raise PointFileError(f"{path}: no 'Tr:' line (the LiDAR-to-camera transform the poses need)")


def lidar_poses(sequence: Path) -> np.ndarray:
    """(K, 4, 4) LiDAR poses ``inv(Tr) @ P_k @ Tr`` of a sequence folder, in the LiDAR frame of scan 0."""
    sequence = Path(sequence)
    tr = read_calibration(sequence / "calib.txt")
    cam = _rows(sequence / "poses.txt", 12)
    inv_tr = np.linalg.inv(tr)
    return np.stack([inv_tr @ _homogeneous(p) @ tr for p in cam]) if len(cam) else np.zeros((0, 4, 4))


class KittiSequence:
    """One sequence folder: its scans in order, each with its LiDAR pose and time.

    Raises :class:`PointFileError` (naming the file) when ``poses.txt`` has fewer rows than there are scans.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.scans = sorted((self.path / "velodyne").glob("*.bin"))
        if not self.scans:
            raise PointFileError(f"{self.path / 'velodyne'}: no .bin scans")
        self.poses = lidar_poses(self.path)
        if len(self.poses) < len(self.scans):
            raise PointFileError(f"{self.path / 'poses.txt'}: {len(self.poses)} poses for {len(self.scans)} scans")
        times = self.path / "times.txt"
        if times.is_file():
            t = _rows(times, 1)[:, 0]
            if len(t) < len(self.scans):
                raise PointFileError(f"{times}: {len(t)} times for {len(self.scans)} scans")
            self.stamps_ns = np.round(t * 1e9).astype(np.int64)
        else:
            self.stamps_ns = np.arange(len(self.scans), dtype=np.int64) * FILE_PERIOD_NS

    def __len__(self) -> int:
        return len(self.scans)

    def frame(self, i: int) -> Frame:
        """Scan ``i`` with its pose (frame_id ``velodyne``)."""
        points = read_bin(self.scans[i], KITTI_CHANNELS)
        points = np.ascontiguousarray(points[np.isfinite(points[:, :3]).all(axis=1)])
        stamp = int(self.stamps_ns[i])
        return Frame(points, KITTI_CHANNELS, stamp, stamp, "velodyne", FrameOrigin(str(self.path), "velodyne", i),
                     pose=self.poses[i].copy())

    def frames(self, select: Callable[[int], bool] | None = None) -> Iterator[Frame]:
        """Every scan (or those whose index ``select`` accepts), in order."""
        for i in range(len(self)):
            if select is None or select(i):
                yield self.frame(i)

    def labels(self, i: int) -> np.ndarray | None:
        """(N,) uint32 raw SemanticKITTI labels of scan ``i`` (before any point is dropped), or None."""
        path = self.path / "labels" / (self.scans[i].stem + ".label")
        if not path.is_file():
            return None
        return np.fromfile(path, dtype="<u4")
