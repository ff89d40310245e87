"""Poses from bags: ``/tf`` + ``/tf_static`` (tf2_msgs/TFMessage) or nav_msgs/Odometry, interpolated at any stamp.

A :class:`PoseBuffer` holds every transform of a bag. ``lookup(frame, t)`` walks from ``frame`` up its parents to
the root of its tree (the bag's fixed frame, e.g. ``odom`` or ``map``), interpolating each dynamic edge at ``t``
(linear in translation, spherical in rotation) and composing the edges into a 4 x 4 pose of ``frame`` in the root.
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np

from occmae_core.sources.bags import ODOMETRY_TYPES, TF_TYPES, Bag, stamp_ns


class PoseLookupError(LookupError):
    """No pose for a frame at a stamp; the message says which and why."""


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(4,) quaternion x, y, z, w (any norm) -> (3, 3) rotation matrix."""
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions (x, y, z, w), shortest path."""
    q0, q1 = q0 / np.linalg.norm(q0), q1 / np.linalg.norm(q1)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(d)
    return (np.sin((1 - u) * theta) * q0 + np.sin(u * theta) * q1) / np.sin(theta)


def pose_matrix(translation: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """4 x 4 homogeneous transform from translation (3,) and quaternion x, y, z, w (4,)."""
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(quaternion)
    m[:3, 3] = translation
    return m


@dataclass
class _Edge:
    """Transforms of one child frame in its parent, sorted by stamp."""

    parent: str
    static: bool
    stamps: list[int] = field(default_factory=list)
    translations: list[np.ndarray] = field(default_factory=list)
    rotations: list[np.ndarray] = field(default_factory=list)

    def at(self, t: int, max_extrapolation_ns: int) -> np.ndarray:
        if self.static or len(self.stamps) == 1:
            if not self.static and abs(t - self.stamps[0]) > max_extrapolation_ns:
                raise PoseLookupError(f"only one transform at {self.stamps[0]} ns, {t} ns is too far away")
            return pose_matrix(self.translations[-1], self.rotations[-1])
        i = bisect.bisect_left(self.stamps, t)
        if i == 0 or i == len(self.stamps):
            j = 0 if i == 0 else len(self.stamps) - 1
            if abs(t - self.stamps[j]) > max_extrapolation_ns:
                raise PoseLookupError(f"stamp {t} ns lies outside the recorded transforms "
                                      f"[{self.stamps[0]}, {self.stamps[-1]}] ns")
            return pose_matrix(self.translations[j], self.rotations[j])
        t0, t1 = self.stamps[i - 1], self.stamps[i]
        u = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
        trans = (1 - u) * self.translations[i - 1] + u * self.translations[i]
        return pose_matrix(trans, slerp(self.rotations[i - 1], self.rotations[i], u))


class PoseBuffer:
    """Every transform of a bag, queryable as the pose of a frame in its tree's root at a stamp.

    Args:
        max_extrapolation_ns: how far beyond the first or last transform a lookup may hold the end pose.
    """

    def __init__(self, max_extrapolation_ns: int = 50_000_000):
        self._edges: dict[str, _Edge] = {}
        self.max_extrapolation_ns = max_extrapolation_ns

    def add(self, parent: str, child: str, stamp: int, translation: Iterable[float], rotation: Iterable[float],
            static: bool = False) -> None:
        """Record ``child``'s pose in ``parent`` at ``stamp`` (ns); rotation is a quaternion x, y, z, w."""
        parent, child = parent.lstrip("/"), child.lstrip("/")
        edge = self._edges.get(child)
        if edge is None or edge.parent != parent:
            edge = self._edges[child] = _Edge(parent, static)
        i = bisect.bisect_right(edge.stamps, stamp)
        edge.stamps.insert(i, stamp)
        edge.translations.insert(i, np.asarray(list(translation), dtype=np.float64))
        edge.rotations.insert(i, np.asarray(list(rotation), dtype=np.float64))

    @property
    def frames(self) -> set[str]:
        """Every frame named by a transform."""
        return set(self._edges) | {e.parent for e in self._edges.values()}

    def root(self, frame: str) -> str:
        """The top of ``frame``'s tree."""
        frame = frame.lstrip("/")
        seen = set()
        while frame in self._edges and frame not in seen:
            seen.add(frame)
            frame = self._edges[frame].parent
        return frame

    def lookup(self, frame: str, stamp: int) -> np.ndarray:
        """(4, 4) pose of ``frame`` in the root of its tree at ``stamp`` ns."""
        frame = frame.lstrip("/")
        if frame not in self.frames:
            known = ", ".join(sorted(self.frames)) or "none"
            raise PoseLookupError(f"no transform names frame {frame!r}; frames are: {known}")
        pose = np.eye(4)
        seen = set()
        while frame in self._edges:
            if frame in seen:
                raise PoseLookupError(f"transform loop through frame {frame!r}")
            seen.add(frame)
            edge = self._edges[frame]
            try:
                pose = edge.at(stamp, self.max_extrapolation_ns) @ pose
            except PoseLookupError as exc:
                raise PoseLookupError(f"{edge.parent} -> {frame}: {exc}") from None
            frame = edge.parent
        return pose

    def __len__(self) -> int:
        return sum(len(e.stamps) for e in self._edges.values())


def _vec(v: Any, names: str) -> list[float]:
    return [float(getattr(v, n)) for n in names]


def read_poses(bag: Bag) -> PoseBuffer:
    """A PoseBuffer from every TFMessage and Odometry topic of ``bag`` (empty if it has none)."""
    buf = PoseBuffer()
    topics = [t for t in bag.topics() if t.msgtype in TF_TYPES + ODOMETRY_TYPES]
    if not topics:
        return buf
    kinds = {t.topic: t.msgtype for t in topics}
    for topic, _, msg in bag.messages(list(kinds)):
        if kinds[topic] in TF_TYPES:
            for tr in msg.transforms:
                buf.add(tr.header.frame_id, tr.child_frame_id, stamp_ns(tr.header),
                        _vec(tr.transform.translation, "xyz"), _vec(tr.transform.rotation, "xyzw"),
                        static="static" in topic)
        else:
            p = msg.pose.pose
            buf.add(msg.header.frame_id, msg.child_frame_id, stamp_ns(msg.header), _vec(p.position, "xyz"),
                    _vec(p.orientation, "xyzw"))
    return buf
