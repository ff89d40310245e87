"""Keeping the sensor's pace: the model range a node can afford, chosen from its own processing times.

A node that takes longer per cloud than the sensor's period falls behind, and on a machine it shares with the
driver it then falls further (measured on a 2-core AMD Zen 3: 73 ms per cloud alone, 113 ms inside a node that
fell behind). The voxels the model sees are what its time grows with, and most of what it adds is near the sensor
(``docs/results.md``), so the range of the voxels that go through the model is the knob: as far as the clouds
still fit a share of the sensor's period.
"""
from __future__ import annotations

import math
from collections import deque


#: the model ranges (m, horizontal) a pace keeper steps through, farthest first
RANGES = (math.inf, 50.0, 40.0, 30.0, 25.0, 20.0, 15.0)


class PaceKeeper:
    """Chooses the model range from per-cloud processing times.

    It starts at the nearest range and widens one step per ``window`` clouds while the second slowest of them
    fits the budget (``share`` of the input period); two clouds over the budget step it back at once, so a range
    that does not fit costs two late clouds, not a window of them. A range that did not fit is tried again after
    ``retry`` clouds (a machine's speed drifts), and at once if the budget grows by more than ``regrow`` (the
    sensor slowed down). The measured input period jitters by a few tenths of a millisecond from cloud to cloud;
    were any growth enough, a range that does not fit would be retried every window, at two late clouds each time.

    Args:
        farthest: the widest range allowed (m; the node's ``model_range``); the steps are the ``RANGES`` nearer
            than it, down to the nearest of them.
        share: the share of the input period a cloud may take (the rest is the driver's, the transport's).
        window: clouds per widening decision.
        retry: clouds after which a range that did not fit is tried again.
        regrow: the budget's growth (a fraction of the budget the range missed) that tries it again at once.
    """

    def __init__(self, farthest: float = math.inf, share: float = 0.8, window: int = 10, retry: int = 600,
                 regrow: float = 0.05):
        self.ranges = [farthest] + [r for r in RANGES if r < farthest]
        self.share, self.window, self.retry, self.regrow = share, window, retry, regrow
        self.level = len(self.ranges) - 1
        self._times: deque[float] = deque(maxlen=window)
        self._too_slow: dict[int, tuple[float, int]] = {}  # level -> (budget it missed, ms; cloud count then)
        self._clouds = 0
        self._told: float | None = None  # the range ``news`` told last, m
        #: the last step: the range before it (m), its second slowest cloud and the budget (ms)
        self.last: tuple[float, float, float] | None = None

    @property
    def model_range(self) -> float:
        """The range (m) for the next cloud."""
        return self.ranges[self.level]

    def update(self, processing_ms: float, period_ms: float) -> float:
        """Record one cloud's processing time at the current range and the input period (both ms); returns the
        range for the next cloud."""
        self._clouds += 1
        self._times.append(processing_ms)
        if not period_ms > 0:
            return self.model_range
        budget = self.share * period_ms
        slow = sorted(self._times)[-2] if len(self._times) > 1 else -math.inf  # the second slowest
        if slow > budget:
            self._too_slow[self.level] = (budget, self._clouds)
            if self.level + 1 < len(self.ranges):
                self._step(+1, slow, budget)
        elif len(self._times) == self.window and self.level > 0:
            missed = self._too_slow.get(self.level - 1)
            if missed is None or budget > missed[0] * (1 + self.regrow) or self._clouds - missed[1] >= self.retry:
                self._step(-1, slow, budget)
        return self.model_range

    def _step(self, direction: int, slow: float, budget: float) -> None:
        self.last = (self.model_range, slow, budget)
        self.level += direction
        self._times.clear()  # so it holds the clouds since this step, up to a window

    def news(self) -> str | None:
        """The range in words once it has held a window of clouds and differs from the range told before, else
        None. A log of these shows where the keeper settles, not its probes: a range tried again and given up
        within its window comes back to the range told, and tells nothing."""
        if len(self._times) < self.window or self.model_range == self._told:
            return None
        told, self._told = self._told, self.model_range
        was = "" if told is None else f" (told before: {told:g} m)"
        last = self.describe()
        return f"model range {self.model_range:g} m for {self.window} clouds{was}; the last step: {last}"

    def describe(self) -> str:
        """The last step in words: the range before it, the one after, and the cloud that decided it."""
        before, slow, budget = self.last or (self.model_range, math.nan, math.nan)
        return (f"model range {before:g} -> {self.model_range:g} m: the second slowest of the last clouds took "
                f"{slow:.0f} ms at {before:g} m, budget {budget:.0f} ms")
