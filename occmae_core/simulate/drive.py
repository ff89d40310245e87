"""How the ego vehicle moves along the street: a cruise speed and at most one stop.

A :class:`Drive` turns a time into the distance driven along +x. Speeds span a parked robot (0 m/s) to a
motorway (about 33 m/s); a stop brakes at ``brake_mps2`` to standstill at ``stop_at_s``, stands for
``stop_for_s`` and pulls away at ``accel_mps2`` back to the cruise speed.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class Drive:
    """The ego's motion. ``speed_mps`` None: the scene's own speed (6-10 m/s, drawn from its seed).

    Args:
        speed_mps: cruise speed (m/s), >= 0.
        stop_at_s: time (s) at which the vehicle stands still (None: no stop).
        stop_for_s: seconds it stands.
        brake_mps2, accel_mps2: deceleration before and acceleration after the stop (m/s^2), > 0.
    """

    speed_mps: float | None = None
    stop_at_s: float | None = None
    stop_for_s: float = 0.0
    brake_mps2: float = 2.5
    accel_mps2: float = 2.0

    def __post_init__(self) -> None:
        if self.speed_mps is not None and not (math.isfinite(self.speed_mps) and self.speed_mps >= 0):
            raise ValueError(f"drive speed_mps {self.speed_mps}: must be a finite speed >= 0")
        if self.stop_at_s is not None and not (math.isfinite(self.stop_at_s) and self.stop_at_s >= 0):
            raise ValueError(f"drive stop_at_s {self.stop_at_s}: must be a finite time >= 0")
        if not (math.isfinite(self.stop_for_s) and self.stop_for_s >= 0):
            raise ValueError(f"drive stop_for_s {self.stop_for_s}: must be a finite duration >= 0")
        if not (self.brake_mps2 > 0 and self.accel_mps2 > 0):
            raise ValueError(f"drive brake_mps2 {self.brake_mps2} and accel_mps2 {self.accel_mps2} must be > 0")

    def to_dict(self) -> dict:
        return asdict(self)

    def distance_m(self, t: float, speed_mps: float) -> float:
        """Metres driven in the first ``t`` seconds at cruise speed ``speed_mps`` (the drive's own when it has
        one). A stop due sooner than braking from the cruise speed takes starts the drive already braking."""
        return self._odometer(t, speed_mps) - self._odometer(0.0, speed_mps)

    def _odometer(self, t: float, speed_mps: float) -> float:
        v = speed_mps if self.speed_mps is None else self.speed_mps
        if self.stop_at_s is None or v == 0:
            return v * t
        brake_s = v / self.brake_mps2
        t_brake = self.stop_at_s - brake_s  # braking starts here (may be before 0: the drive starts braking)
        t_go = self.stop_at_s + self.stop_for_s
        accel_s = v / self.accel_mps2

        at_stop = v * t_brake + v * brake_s - 0.5 * self.brake_mps2 * brake_s ** 2
        if t <= t_brake:
            return v * t
        if t <= self.stop_at_s:
            dt = t - t_brake
            return v * t_brake + v * dt - 0.5 * self.brake_mps2 * dt ** 2
        if t <= t_go:
            return at_stop
        dt = t - t_go
        if dt <= accel_s:
            return at_stop + 0.5 * self.accel_mps2 * dt ** 2
        return at_stop + 0.5 * self.accel_mps2 * accel_s ** 2 + v * (dt - accel_s)

    def farthest_m(self, duration_s: float, speed_mps: float) -> float:
        """An upper bound on the metres driven in ``duration_s`` (what the street must cover)."""
        v = speed_mps if self.speed_mps is None else self.speed_mps
        return v * duration_s


#: Shares of the fleet's drives by kind, and the cruise speeds (m/s) drawn for each.
FLEET_MIX = (("parked", 0.12, (0.0, 0.0)), ("crawl", 0.13, (0.5, 3.0)), ("urban", 0.40, (5.0, 14.0)),
             ("highway", 0.35, (20.0, 33.0)))
#: Share of moving drives that stop once (a light, a queue), and how long they stand (s).
STOP_SHARE, STOP_SECONDS = 0.3, (1.0, 3.0)


def fleet_drive(rng: np.random.Generator, duration_s: float) -> tuple[str, Drive]:
    """One drive of a fleet's mix (:data:`FLEET_MIX`), drawn from ``rng``: (kind, drive)."""
    kinds, shares, ranges = zip(*FLEET_MIX)
    k = int(rng.choice(len(kinds), p=np.asarray(shares) / sum(shares)))
    lo, hi = ranges[k]
    speed = float(rng.uniform(lo, hi))
    if speed > 0 and rng.random() < STOP_SHARE:
        stand = float(rng.uniform(*STOP_SECONDS))
        return kinds[k] + "+stop", Drive(speed, stop_at_s=float(rng.uniform(0.3, 0.7)) * duration_s,
                                         stop_for_s=stand)
    return kinds[k], Drive(speed)
