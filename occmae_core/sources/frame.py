"""The Frame record that every source yields."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class FrameOrigin:
    """Where a frame came from: the file, the topic ('' for plain files) and its index within that topic/file set."""

    path: str
    topic: str
    index: int

    def __str__(self) -> str:
        return f"{self.path}{'#' + self.topic if self.topic else ''}[{self.index}]"


@dataclass
class Frame:
    """One LiDAR sweep.

    Attributes:
        points: (N, C) float32, C-contiguous, one row per valid return (non-finite points removed).
        channels: names of the C columns, starting with x, y, z (metres, sensor frame).
        stamp_ns: header stamp in nanoseconds (for files: the index times 100 ms).
        log_time_ns: time the recorder logged the message, nanoseconds (equals stamp_ns for files).
        frame_id: the cloud's coordinate frame ('' when unknown).
        origin: file, topic and index.
        organized_shape: (height, width) of the message grid, or None when the source is unorganized.
        pose: (4, 4) float64 pose of ``frame_id`` in the bag's fixed frame at ``stamp_ns``, when known.
    """

    points: np.ndarray
    channels: tuple[str, ...]
    stamp_ns: int
    log_time_ns: int
    frame_id: str
    origin: FrameOrigin
    organized_shape: tuple[int, int] | None = None
    pose: np.ndarray | None = field(default=None, repr=False)

    def channel(self, name: str) -> np.ndarray:
        """Column ``name`` as an (N,) view; KeyError naming the available channels otherwise."""
        try:
            return self.points[:, self.channels.index(name)]
        except ValueError:
            raise KeyError(f"{self.origin}: no channel {name!r}; channels are {list(self.channels)}") from None

    @property
    def xyz(self) -> np.ndarray:
        """(N, 3) float32 view of x, y, z."""
        return self.points[:, :3]
