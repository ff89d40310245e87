"""Frames -> the (N, C) point features a configuration asks for."""
from __future__ import annotations

import numpy as np

from occmae_core.config import PointFeatureConfig
from occmae_core.sources.frame import Frame


class FeatureMismatchError(ValueError):
    """A source that lacks the point features a model was configured (or trained) with."""


def point_features(frame: Frame, features: PointFeatureConfig) -> np.ndarray:
    """(N, C) float32 in the order ``features.channels`` (x, y, z, then the extras), intensity scaled to 0..1.

    Raises :class:`FeatureMismatchError` naming what the configuration expects and what the frame has.
    """
    want = features.channels
    missing = [c for c in want if c not in frame.channels]
    if missing:
        raise FeatureMismatchError(
            f"{frame.origin}: the model expects {len(want)} point features ({', '.join(want)}); this source gives "
            f"{len(frame.channels)} ({', '.join(frame.channels)}), without {', '.join(missing)}")
    out = frame.points[:, [frame.channels.index(c) for c in want]]
    if "intensity" in want:
        col = out[:, want.index("intensity")]
        scale = features.intensity_scale
        factor = (1.0 if col.size == 0 or float(col.max()) <= 1.0 else 1.0 / 255.0) if scale == "auto" else float(scale)
        if factor != 1.0:
            col *= np.float32(factor)
    return np.ascontiguousarray(out, dtype=np.float32)
