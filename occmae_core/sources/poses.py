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


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix -> unit quaternion x, y, z, w (w >= 0), Shepperd's method (stable for any angle)."""
    r = np.asarray(r, dtype=np.float64)
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = [0.0, 0.0, 0.0, (r[k, j] - r[j, k]) / s]
        q[i] = 0.25 * s
        q[j] = (r[j, i] + r[i, j]) / s
        q[k] = (r[k, i] + r[i, k]) / s
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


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
    """Transforms of one child frame, sorted by stamp; each sample keeps the parent it was given in."""

    static: bool
    stamps: list[int] = field(default_factory=list)
    parents: list[str] = field(default_factory=list)
    translations: list[np.ndarray] = field(default_factory=list)
    rotations: list[np.ndarray] = field(default_factory=list)

    def at(self, t: int, max_extrapolation_ns: int) -> tuple[str, np.ndarray]:
        """(parent, 4 x 4 pose in it) at ``t`` ns. As tf2's TimeCache: between two samples of different parents
        the earlier one holds (no interpolation across a re-parenting)."""
        if self.static:
            return self.parents[-1], pose_matrix(self.translations[-1], self.rotations[-1])
        i = bisect.bisect_left(self.stamps, t)
        if i < len(self.stamps) and self.stamps[i] == t:
            return self.parents[i], pose_matrix(self.translations[i], self.rotations[i])
        if i == 0 or i == len(self.stamps):
            j = 0 if i == 0 else len(self.stamps) - 1
            if abs(t - self.stamps[j]) > max_extrapolation_ns:
                where = "after the newest" if i else "before the oldest"
                raise PoseLookupError(f"stamp {t} ns lies {abs(t - self.stamps[j]) / 1e6:.0f} ms {where} transform "
                                      f"(transforms span [{self.stamps[0]}, {self.stamps[-1]}] ns)")
            return self.parents[j], pose_matrix(self.translations[j], self.rotations[j])
        a, b = i - 1, i
        if self.parents[a] != self.parents[b]:
            return self.parents[a], pose_matrix(self.translations[a], self.rotations[a])
        u = (t - self.stamps[a]) / (self.stamps[b] - self.stamps[a])
        trans = (1 - u) * self.translations[a] + u * self.translations[b]
        return self.parents[a], pose_matrix(trans, slerp(self.rotations[a], self.rotations[b], u))


class PoseBuffer:
    """Every transform of a bag, queryable as the pose of a frame in its tree's root at a stamp.

    Follows tf2 (ROS 2): a transform of a frame from /tf_static after dynamic ones of it (or the reverse)
    replaces that frame's history, so the latest kind wins; a change of parent keeps the earlier history, each
    sample with its own parent; static transforms hold at every stamp.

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
        if edge is None or edge.static != static:
            edge = self._edges[child] = _Edge(static)
        trans = np.asarray(list(translation), dtype=np.float64)
        rot = np.asarray(list(rotation), dtype=np.float64)
        if static:  # tf2's StaticCache holds one transform: the newest
            edge.stamps[:], edge.parents[:], edge.translations[:], edge.rotations[:] = [stamp], [parent], [trans], [rot]
            return
        i = bisect.bisect_right(edge.stamps, stamp)
        edge.stamps.insert(i, stamp)
        edge.parents.insert(i, parent)
        edge.translations.insert(i, trans)
        edge.rotations.insert(i, rot)

    @property
    def frames(self) -> set[str]:
        """Every frame named by a transform."""
        return set(self._edges) | {p for e in self._edges.values() for p in e.parents}

    def root(self, frame: str) -> str:
        """The top of ``frame``'s tree, by each frame's latest parent."""
        frame = frame.lstrip("/")
        seen = set()
        while frame in self._edges and frame not in seen:
            seen.add(frame)
            frame = self._edges[frame].parents[-1]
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
            try:
                parent, m = self._edges[frame].at(stamp, self.max_extrapolation_ns)
            except PoseLookupError as exc:
                raise PoseLookupError(f"{self._edges[frame].parents[-1]} -> {frame}: {exc}") from None
            pose = m @ pose
            frame = parent
        return pose

    def relative(self, target: str, frame: str, stamp: int) -> np.ndarray:
        """(4, 4) pose of ``frame`` in ``target`` at ``stamp`` ns, through their common root (tf2's
        lookupTransform(target, frame, stamp)); both must lie in one tree."""
        target, frame = target.lstrip("/"), frame.lstrip("/")
        pose = self.lookup(frame, stamp)
        root = self.root(frame)
        if target == root:
            return pose
        if target not in self.frames or self.root(target) != root:
            where = f"under {self.root(target)!r}" if target in self.frames else "named by no transform"
            raise PoseLookupError(f"frames {target!r} and {frame!r} are in no common tree ({frame!r} is under "
                                  f"{root!r}, {target!r} {where})")
        return np.linalg.solve(self.lookup(target, stamp), pose)

    def moves(self, frame: str) -> bool:
        """Whether the chain from ``frame`` up to its root holds a dynamic transform (a frame that only static
        transforms reach is part of the robot, not placed in the world yet)."""
        frame, seen = frame.lstrip("/"), set()
        while frame in self._edges and frame not in seen:
            seen.add(frame)
            if not self._edges[frame].static:
                return True
            frame = self._edges[frame].parents[-1]
        return False

    def forget_before(self, stamp: int) -> None:
        """Drop the dynamic samples older than ``stamp`` ns, keeping each frame's newest sample before it (so
        that lookups from ``stamp`` on interpolate as before): a live buffer's memory stays bounded."""
        for edge in self._edges.values():
            if edge.static:
                continue
            i = bisect.bisect_left(edge.stamps, stamp) - 1
            if i > 0:
                del edge.stamps[:i], edge.parents[:i], edge.translations[:i], edge.rotations[:i]

    def newest(self) -> int | None:
        """The newest stamp of any dynamic transform (ns), or None."""
        stamps = [e.stamps[-1] for e in self._edges.values() if not e.static and e.stamps]
        return max(stamps) if stamps else None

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
