"""Evaluation metrics on small hand-built grids whose answers are worked out by hand, per range band."""
from __future__ import annotations

import pytest
import torch

from occmae_core.config import VoxelConfig
from occmae_core.evaluation.masked import CompletionCase, completion_metrics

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


def test_online_metrics_by_hand_over_known_voxels_per_band():
    from occmae_core.evaluation.masked import band_grid
    from occmae_core.evaluation.online import Scores
    from occmae_core.truth import OccupancyTruth

    occupied = torch.zeros(1, 12, 12, dtype=torch.bool)
    free = torch.zeros_like(occupied)
    prob = torch.zeros(1, 12, 12)
    # (x, y, truth, probability): truth "occ", "free" or None (unknown: never scored)
    for x, y, t, p in ((15, 5, "occ", 0.92),     # 0-30: true positive
                       (5, -15, "occ", 0.12),    # 0-30: missed
                       (-25, 5, "free", 0.72),   # 0-30: false positive
                       (-5, -5, "free", 0.05),   # 0-30: true negative
                       (25, 25, None, 0.95),     # unknown (35.4 m, band 30-50): left out everywhere
                       (35, 5, "occ", 0.83),     # 30-50: true positive
                       (-35, -15, "occ", 0.64),  # 30-50: true positive
                       (55, 5, "free", 0.93)):   # 50-inf: false positive
        if t == "occ":
            occupied[cell(x, y)] = True
        elif t == "free":
            free[cell(x, y)] = True
        prob[cell(x, y)] = p
    truth = OccupancyTruth(occupied, free, sweeps=1)
    support = torch.ones_like(occupied)
    scores = Scores()
    frame = scores.add(prob, 0.5, truth, band_grid(GRID, (1, 12, 12)), support)
    r = scores.result()
    # overall: tp 3, fp 2, fn 1 (the unknown voxel at 0.95 is not published into the scores)
    assert frame == r["overall"]
    assert (r["overall"]["precision"], r["overall"]["recall"], r["overall"]["iou"]) == pytest.approx((0.6, 0.75, 0.5))
    assert r["overall"]["count_ratio"] == pytest.approx(5 / 4) and r["overall"]["true_voxels"] == 4
    b = r["bands"]
    assert (b["0-30"]["precision"], b["0-30"]["recall"], b["0-30"]["iou"]) == pytest.approx((0.5, 0.5, 1 / 3))
    assert (b["30-50"]["precision"], b["30-50"]["recall"], b["30-50"]["iou"]) == pytest.approx((1.0, 1.0, 1.0))
    assert (b["50-inf"]["precision"], b["50-inf"]["iou"], b["50-inf"]["true_voxels"]) == (0.0, 0.0, 0)
    # ECE over the 7 known voxels in 10 bins (probabilities away from the bin edges): bin 0 {0.05 free} gap 0.05,
    # bin 1 {0.12 occ} 0.88, bin 6 {0.64 occ} 0.36, bin 7 {0.72 free} 0.72, bin 8 {0.83 occ} 0.17,
    # bin 9 {0.92 occ, 0.93 free}: mean 0.925, half occupied, gap 0.425 for 2 voxels
    want = (0.05 + 0.88 + 0.36 + 0.72 + 0.17 + 2 * 0.425) / 7
    assert r["ece"] == pytest.approx(want)
    # a perfectly calibrated case: probability 0.25 on 4 voxels of which 1 is occupied
    occupied2 = torch.zeros(1, 12, 12, dtype=torch.bool)
    free2 = torch.zeros_like(occupied2)
    prob2 = torch.zeros(1, 12, 12)
    for k, (x, y) in enumerate(((5, 5), (15, 5), (25, 5), (5, 15))):
        (occupied2 if k == 0 else free2)[cell(x, y)] = True
        prob2[cell(x, y)] = 0.25
    s2 = Scores()
    s2.add(prob2, 0.5, OccupancyTruth(occupied2, free2, 1), band_grid(GRID, (1, 12, 12)), support)
    assert s2.ece() == pytest.approx(0.0, abs=1e-12)


def test_best_iou_threshold_picks_the_iou_optimal_cut():
    from occmae_core.evaluation.online import best_iou_threshold
    from occmae_core.truth import OccupancyTruth

    occ = torch.tensor([[[True, True, False, False, False]]])
    free = ~occ
    # IoU at a cut below 0.3: 2 / 4 (two false positives at 0.3, 0.25); between 0.3 and 0.6: 2 / 3; above 0.6: 1 / 2
    prob = torch.tensor([[[0.9, 0.6, 0.3, 0.25, 0.1]]])
    thr = best_iou_threshold([prob], [OccupancyTruth(occ, free, 1)], bins=100)
    assert 0.3 < thr <= 0.6


def test_calibration_is_taken_near_the_input_not_over_all_known_voxels():
    """Hand-worked: 40 known voxels, 4 of them near the input (the support) at p = 0.95 with 2 occupied; the 36
    far ones free at p = 0.02. Near the input the model is badly calibrated: ECE = |0.95 - 0.5| = 0.45. Over all
    known voxels the far, free, near-zero ones would hide it: 0.1 x 0.45 + 0.9 x 0.02 = 0.063."""
    from occmae_core.evaluation.online import Scores
    from occmae_core.truth import OccupancyTruth

    shape = (1, 4, 10)
    prob = torch.full(shape, 0.02)
    support = torch.zeros(shape, dtype=torch.bool)
    support[0, 0, :4] = True
    prob[support] = 0.95
    occupied = torch.zeros(shape, dtype=torch.bool)
    occupied[0, 0, 1] = occupied[0, 0, 3] = True
    truth = OccupancyTruth(occupied=occupied, free=~occupied, sweeps=3)
    scores = Scores()
    scores.add(prob, 0.5, truth, torch.zeros(shape, dtype=torch.long), support)
    assert scores.ece() == pytest.approx(0.45, abs=1e-6)
