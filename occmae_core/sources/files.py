"""Point cloud files: KITTI ``.bin`` (float32 x 4), nuScenes ``.pcd.bin`` (float32 x 5), PCD (via pypcd4)."""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from occmae_core.sources.frame import Frame, FrameOrigin

KITTI_CHANNELS = ("x", "y", "z", "intensity")
NUSCENES_CHANNELS = ("x", "y", "z", "intensity", "ring")
FILE_PERIOD_NS = 100_000_000  # files carry no time; successive files are taken as 10 Hz sweeps


class PointFileError(ValueError):
    """A point cloud file that cannot be read; the message names the file."""


def is_point_file(path: Path) -> bool:
    """True for the file kinds this module reads."""
    return path.name.endswith((".bin", ".pcd"))


def read_bin(path: Path, channels: tuple[str, ...]) -> np.ndarray:
    """(N, len(channels)) float32 from a flat little-endian float32 file."""
    c = len(channels)
    size = path.stat().st_size
    if size % (4 * c):
        raise PointFileError(f"{path}: {size} bytes is not a whole number of {c}-float32 points "
                             f"({', '.join(channels)})")
    return np.fromfile(path, dtype="<f4").reshape(-1, c).astype(np.float32, copy=False)


def read_pcd(path: Path) -> tuple[np.ndarray, tuple[str, ...], tuple[int, int] | None]:
    """Points, channel names and organized shape of a PCD file (ascii, binary or binary_compressed)."""
    from pypcd4 import PointCloud

    try:
        pc = PointCloud.from_path(path)
    except Exception as exc:  # pypcd4 raises assorted types for bad headers and truncated bodies
        raise PointFileError(f"{path}: not a readable PCD file ({type(exc).__name__}: {exc})") from exc
    names = tuple(pc.fields)
    if not all(a in names for a in ("x", "y", "z")):
        raise PointFileError(f"{path}: PCD has no x, y, z fields; fields are {list(names)}")
    order = ("x", "y", "z") + tuple(n for n in names if n not in ("x", "y", "z"))
    arr = pc.numpy(order).astype(np.float32, copy=False)
    arr = np.ascontiguousarray(arr[np.isfinite(arr[:, :3]).all(axis=1)])
    h, w = int(pc.metadata.height), int(pc.metadata.width)
    return arr, order, ((h, w) if h > 1 else None)


def read_point_file(path: Path, index: int = 0) -> Frame:
    """One Frame from one file; the file's kind comes from its name."""
    path = Path(path)
    shape = None
    if path.name.endswith(".pcd.bin"):
        channels = NUSCENES_CHANNELS
        points = read_bin(path, channels)
    elif path.suffix == ".bin":
        channels = KITTI_CHANNELS
        points = read_bin(path, channels)
    elif path.suffix == ".pcd":
        points, channels, shape = read_pcd(path)
    else:
        raise PointFileError(f"{path}: unknown point file kind (expected .bin, .pcd.bin or .pcd)")
    if points.size:
        points = points[np.isfinite(points[:, :3]).all(axis=1)]
    stamp = index * FILE_PERIOD_NS
    return Frame(np.ascontiguousarray(points), channels, stamp, stamp, "", FrameOrigin(str(path), "", index), shape)


def iter_point_files(paths: list[Path]) -> Iterator[Frame]:
    """Frames from files in the given order, indexed 0, 1, ..."""
    for i, p in enumerate(paths):
        yield read_point_file(p, i)
