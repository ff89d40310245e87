"""Evaluation metrics on small hand-built grids whose answers are worked out by hand, per range band."""
from __future__ import annotations

import pytest
import torch

from occmae_core.config import VoxelConfig
from occmae_core.evaluate import CompletionCase, completion_metrics

#: 12 x 12 cells of 10 m, one layer: cell centres at -55, -45, ..., 55 m in x and y.
GRID = VoxelConfig((-60.0, -60.0, 0.0, 60.0, 60.0, 1.0), (10.0, 10.0, 1.0))


def cell(x: float, y: float) -> tuple[int, int, int]:
    """(z, iy, ix) of the cell whose centre is (x, y)."""
    return 0, int((y + 60) // 10), int((x + 60) // 10)


def test_completion_metrics_by_hand_per_band():
    visible = torch.zeros(1, 12, 12, dtype=torch.bool)
    target = torch.zeros_like(visible)
    scores = torch.zeros(1, 12, 12)
    # visible voxels: never candidates, whatever their score (one of them occupied, one free)
    for (x, y), occupied in (((5, 5), True), ((-35, 25), False), ((55, -45), True)):
        visible[cell(x, y)] = True
        target[cell(x, y)] = occupied
        scores[cell(x, y)] = 1.0
    # (x, y, occupied, score); horizontal range of each centre in brackets
    for x, y, occ, s in ((15, 5, True, 0.9),     # band 0-30 (15.8 m): true positive at 0.5
                         (-25, 5, True, 0.2),    # band 0-30 (25.5 m): missed
                         (5, -15, False, 0.8),   # band 0-30 (15.8 m): false positive
                         (35, 5, True, 0.6),     # band 30-50 (35.4 m): true positive
                         (-35, -15, False, 0.7),  # band 30-50 (38.1 m): false positive
                         (55, 5, True, 0.1)):    # band 50-inf (55.2 m): missed
        target[cell(x, y)] = occ
        scores[cell(x, y)] = s
    m = completion_metrics([scores], [CompletionCase(visible, target, "hand")], GRID, threshold=0.5)
    o, b = m["overall"], m["bands"]
    assert (o["precision"], o["recall"], o["f1"], o["positives"]) == pytest.approx((0.5, 0.5, 0.5, 4))
    # AP overall: ranks 0.9 P, 0.8 N, 0.7 N, 0.6 P, 0.2 P, 0.1 P -> 1/4 (1 + 1/2 + 3/5 + 4/6)
    assert o["ap"] == pytest.approx(0.25 * (1 + 0.5 + 0.6 + 4 / 6))
    assert (b["0-30"]["precision"], b["0-30"]["recall"], b["0-30"]["f1"]) == pytest.approx((0.5, 0.5, 0.5))
    assert b["0-30"]["ap"] == pytest.approx(0.5 * 1 + 0.5 * (2 / 3)) and b["0-30"]["positives"] == 2
    assert (b["30-50"]["precision"], b["30-50"]["recall"], b["30-50"]["f1"]) == pytest.approx((0.5, 1.0, 2 / 3))
    assert b["30-50"]["ap"] == pytest.approx(0.5) and b["30-50"]["positives"] == 1
    assert (b["50-inf"]["precision"], b["50-inf"]["recall"], b["50-inf"]["f1"]) == (0.0, 0.0, 0.0)
    assert b["50-inf"]["ap"] == pytest.approx(1.0) and b["50-inf"]["positives"] == 1
