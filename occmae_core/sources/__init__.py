"""Frame sources: one iterator over frames from any mix of bags, point files, folders and globs."""
from __future__ import annotations

import glob
import logging
import os
from pathlib import Path
from typing import Collection, Iterable, Iterator, Sequence

import numpy as np

from occmae_core.sources.bags import Bag, BagReadError, TopicInfo, is_bag
from occmae_core.sources.files import PointFileError, is_point_file, iter_point_files
from occmae_core.sources.frame import Frame, FrameOrigin
from occmae_core.sources.kitti import KittiSequence, is_kitti_sequence

log = logging.getLogger(__name__)

__all__ = ["Bag", "BagReadError", "Frame", "FrameOrigin", "PointFileError", "SourceError", "TopicInfo",
           "KittiSequence", "expand_sources", "frames_by_drive", "is_kitti_sequence", "iter_frames", "normalize_intensity",
           "scale_intensity"]


class SourceError(ValueError):
    """A path that names nothing readable."""


def _is_source(p: Path) -> bool:
    return is_bag(p) or is_kitti_sequence(p) or (p.is_file() and is_point_file(p))


def _walk(folder: Path) -> Iterator[Path]:
    """The sources under ``folder`` at any depth, depth-first in name order; a bag folder or KITTI sequence is
    one source (never entered), symbolic links to folders are not followed (no loops)."""
    try:
        with os.scandir(folder) as it:
            children = sorted(it, key=lambda e: e.name)
    except OSError as exc:
        raise SourceError(f"{folder}: cannot list the folder ({exc.strerror or exc})") from exc
    for e in children:
        q = Path(e.path)
        if e.is_dir():  # os.scandir knows this without a stat
            if os.path.exists(os.path.join(e.path, "metadata.yaml")) or is_kitti_sequence(q):
                yield q
            elif not e.is_symlink():
                yield from _walk(q)
        elif is_bag(q) or is_point_file(q):
            yield q


def expand_sources(paths: Iterable[str | Path]) -> list[Path]:
    """Bags, KITTI odometry sequence folders and point files named by ``paths``: files, bag folders, sequence
    folders, plain folders (every bag, sequence and point file below them, at any depth, in name order) and
    glob patterns. A source named twice (the same file or folder, or a storage file inside a bag folder that is
    also named) is read once, with a warning. Raises :class:`SourceError` for a path that names none."""
    out: list[tuple[Path, str]] = []  # each source with its real path (symbolic links resolved)
    for raw in paths:
        s = str(raw)
        matches = [Path(m) for m in sorted(glob.glob(s))] if glob.has_magic(s) else [Path(s)]
        if not matches:
            raise SourceError(f"{s}: the pattern matches no file")
        for p in matches:
            if not p.exists():
                raise SourceError(f"{p}: no such file or folder")
            real = os.path.realpath(p)
            if _is_source(p):
                out.append((p, real))
            elif p.is_dir():
                inner = list(_walk(p))
                if not inner:
                    raise SourceError(f"{p}: the folder holds no bag or point cloud file, at any depth")
                # the walk follows no folder link, so only a source itself can be one
                out.extend((q, os.path.realpath(q) if os.path.islink(q) else real + str(q)[len(str(p)):])
                           for q in inner)
            else:
                raise SourceError(f"{p}: not a bag (.mcap, .db3, .bag, rosbag2 folder), KITTI sequence folder or "
                                  "point file (.bin, .pcd)")
    return _once(out)


def _once(sources: list[tuple[Path, str]]) -> list[Path]:
    """The sources without repeats: the same real path, or a file inside a folder source that is also listed."""
    seen: dict[str, Path] = {}
    folders = {r for p, r in sources if p.is_dir()}
    kept: list[Path] = []
    for p, real in sources:
        parent, inside = os.path.dirname(real), None
        while folders and parent != os.path.dirname(parent):
            if parent in folders:
                inside = parent
                break
            parent = os.path.dirname(parent)
        if real in seen or inside is not None:
            first = seen.get(real) or inside
            log.warning("%s is named twice (also as %s); it is read once", p, first)
            continue
        seen[real] = p
        kept.append(p)
    return kept


def iter_frames(paths: Iterable[str | Path], topic: str | None = None, *, fields: Sequence[str] | None = None,
                drop_zeros: bool = False, with_poses: bool = False, salvage: Collection[str] = ()) -> Iterator[Frame]:
    """Frames from every source in order. Consecutive point files form one sequence (indexed 0, 1, ...).

    Args:
        topic: the PointCloud2 topic for bags (None: each bag's only PointCloud2 topic).
        fields: bag channels to decode after x, y, z (None: all); point files always give all of theirs.
        drop_zeros: drop exact (0, 0, 0) points.
        with_poses: attach each cloud's pose from the bag's /tf, /tf_static or Odometry messages (KITTI
            sequence folders always carry their poses).
        salvage: bags (as ``str`` of their paths) to read through the salvaging readers: the readable part of
            damaged bags (:func:`~occmae_core.sources.health.usable_sources` says which).
    """
    files: list[Path] = []
    for p in expand_sources(paths):
        if is_kitti_sequence(p):
            yield from iter_point_files(files)
            files = []
            yield from KittiSequence(p).frames()
        elif is_bag(p):
            yield from iter_point_files(files)
            files = []
            with Bag(p, salvage=str(p) in salvage) as bag:
                poses = None
                if with_poses:
                    from occmae_core.sources.poses import read_poses

                    poses = read_poses(bag) or None  # a bag without any transform: frames without poses
                yield from bag.frames(topic, fields=fields, drop_zeros=drop_zeros, poses=poses)
        else:
            files.append(p)
    yield from iter_point_files(files)


def frames_by_drive(paths: Iterable[str | Path], topic: str | None, fields: Sequence[str] | None, poses: str,
                    salvage: Collection[str] = ()) -> dict[str, list[Frame]]:
    """Every frame with its pose, grouped by the source it came from (one drive each), in order.

    ``poses``: "given" (the source's /tf, Odometry or KITTI poses.txt) or "estimate" (KISS-ICP). Raises
    ValueError naming the source when frames lack a pose. ``salvage`` as in :func:`iter_frames`.
    """
    groups: dict[str, list[Frame]] = {}
    for f in iter_frames(paths, topic, fields=fields, with_poses=poses == "given", salvage=salvage):
        groups.setdefault(f.origin.path, []).append(f)
    if poses == "estimate":
        from occmae_core.sources.odometry import estimate_poses

        for frames in groups.values():
            for f, pose in zip(frames, estimate_poses(frames)):
                f.pose = pose
    for path, frames in groups.items():
        missing = [f for f in frames if f.pose is None]
        if missing:
            raise ValueError(f"{path}: {len(missing)} of {len(frames)} frames have no pose (the online ground truth "
                             "needs /tf, Odometry or KITTI poses.txt); give --poses estimate to estimate them with "
                             "KISS-ICP")
    return groups


def normalize_intensity(frame: Frame, scale: float | str = "auto") -> float:
    """Scale the frame's intensity channel in place to 0..1 and return the factor used.

    ``scale`` is a factor, or ``"auto"``: 1 when the observed maximum is at most 1 (KITTI), 1/255 otherwise
    (Velodyne, Ouster-style 8-bit scales). A frame without intensity is left as it is (factor 1).
    """
    if "intensity" not in frame.channels:
        return 1.0
    return scale_intensity(frame.channel("intensity"), scale)


def scale_intensity(col: np.ndarray, scale: float | str = "auto") -> float:
    """Scale an intensity column in place to 0..1; ``scale`` as in :func:`normalize_intensity`. Returns the factor."""
    if scale == "auto":
        factor = 1.0 if col.size == 0 or float(col.max()) <= 1.0 else 1.0 / 255.0
    else:
        factor = float(scale)
    if factor != 1.0:
        col *= np.float32(factor)
    return factor
