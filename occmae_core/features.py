"""Frames -> the (N, C) point features a configuration asks for."""
from __future__ import annotations

import logging

import numpy as np

from occmae_core.config import PointFeatureConfig
from occmae_core.sources import scale_intensity
from occmae_core.sources.frame import Frame


log = logging.getLogger(__name__)


class FeatureMismatchError(ValueError):
    """A source that lacks the point features a model was configured (or trained) with."""


def point_features(frame: Frame, features: PointFeatureConfig) -> np.ndarray:
    """(N, C) float32 in the order ``features.channels`` (x, y, z, then the extras), intensity scaled to 0..1;
    points with a non-finite feature are dropped (with a warning naming the frame and the channel).

    Raises :class:`FeatureMismatchError` naming what the configuration expects and what the frame has.
    """
    want = features.channels
    missing = [c for c in want if c not in frame.channels]
    if missing:
        raise FeatureMismatchError(
            f"{frame.origin}: the model expects {len(want)} point features ({', '.join(want)}); this source gives "
            f"{len(frame.channels)} ({', '.join(frame.channels)}), without {', '.join(missing)}")
    out = np.ascontiguousarray(frame.points[:, [frame.channels.index(c) for c in want]], dtype=np.float32)
    finite = np.isfinite(out).all(axis=1)
    if not finite.all():  # x, y, z are finite (the readers drop such returns); a NaN intensity would poison a voxel
        log.warning("%s: %d points with a non-finite %s dropped", frame.origin, int((~finite).sum()),
                    " or ".join(c for k, c in enumerate(want) if not np.isfinite(out[:, k]).all()))
        out = np.ascontiguousarray(out[finite])
    if "intensity" in want:
        scale_intensity(out[:, want.index("intensity")], features.intensity_scale)
    return out
