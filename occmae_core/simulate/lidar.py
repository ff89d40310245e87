"""Spinning LiDAR models: beam elevation tables, azimuth resolution, range limit, range noise and dropout."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LidarModel:
    """A spinning multi-beam LiDAR.

    Attributes:
        name: the ``--sensor`` name.
        elevations_deg: (B,) beam elevations in degrees, ascending (ring 0 is the lowest beam, as in the
            Velodyne driver).
        columns: azimuth steps per revolution at 10 Hz.
        max_range_m, min_range_m: returns outside these ranges are not reported.
        range_noise_m: standard deviation of the range error, metres.
        dropout: base probability that a return is lost (dark, far targets lose more).
        frame_id: frame of the published clouds.
        mount_height_m: height of the optical centre above the ground under the vehicle.
        topic: default topic of the driver.
    """

    name: str
    elevations_deg: tuple[float, ...]
    columns: int
    max_range_m: float
    min_range_m: float
    range_noise_m: float
    dropout: float
    frame_id: str
    mount_height_m: float
    topic: str

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)

    def ray_directions(self) -> np.ndarray:
        """(columns, beams, 3) float64 unit directions in the sensor frame, column-major like the driver's output
        (a full column of beams per azimuth step; azimuth 0 along +x, counter-clockwise)."""
        az = 2 * np.pi * np.arange(self.columns) / self.columns
        el = np.deg2rad(np.asarray(self.elevations_deg))
        ce, se = np.cos(el), np.sin(el)
        d = np.empty((self.columns, self.beams, 3))
        d[..., 0] = np.cos(az)[:, None] * ce[None, :]
        d[..., 1] = np.sin(az)[:, None] * ce[None, :]
        d[..., 2] = se[None, :]
        return d


def _linspace(a: float, b: float, n: int) -> tuple[float, ...]:
    return tuple(float(v) for v in np.round(np.linspace(a, b, n), 3))


# HDL-64E S2 (the KITTI sensor): an upper block of 32 lasers from -8.33 to +2.0 degrees (1/3 degree spacing)
# and a lower block of 32 from -24.33 to -8.83 degrees (1/2 degree spacing).
_HDL64_ELEVATIONS = tuple(sorted(_linspace(-24.33, -8.83, 32) + _linspace(-8.33, 2.0, 32)))

SENSORS: dict[str, LidarModel] = {
    "vlp16": LidarModel("vlp16", _linspace(-15.0, 15.0, 16), 1800, 100.0, 0.5, 0.03, 0.02, "velodyne", 1.73,
                        "/velodyne_points"),
    "hdl32": LidarModel("hdl32", _linspace(-30.67, 10.67, 32), 2170, 100.0, 0.5, 0.02, 0.02, "velodyne", 1.73,
                        "/velodyne_points"),
    "hdl64": LidarModel("hdl64", _HDL64_ELEVATIONS, 2083, 120.0, 0.9, 0.02, 0.02, "velodyne", 1.73,
                        "/velodyne_points"),
    "os1-128": LidarModel("os1-128", _linspace(-22.5, 22.5, 128), 1024, 120.0, 0.3, 0.03, 0.02, "os_sensor", 1.73,
                          "/ouster/points"),
}
