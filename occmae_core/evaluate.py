"""Completion metrics: precision, recall, F1 and average precision over masked voxels, and baselines."""
from __future__ import annotations

import torch


def pr_curve(scores: torch.Tensor, labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Precision and recall at every threshold of flat ``scores`` (descending), ``labels`` bool."""
    order = torch.argsort(scores, descending=True)
    hits = labels[order].to(torch.float64)
    tp = torch.cumsum(hits, 0)
    k = torch.arange(1, len(hits) + 1, dtype=torch.float64, device=hits.device)
    return tp / k, tp / hits.sum().clamp(min=1)


def average_precision(scores: torch.Tensor, labels: torch.Tensor) -> float:
    """Area under the precision-recall curve (mean precision at each true positive), 0 without positives."""
    if not labels.any():
        return 0.0
    precision, _ = pr_curve(scores, labels)
    order = torch.argsort(scores, descending=True)
    return float(precision[labels[order]].mean())


def recall_at_precision(scores: torch.Tensor, labels: torch.Tensor, precision: float) -> float:
    """Largest recall reached at a threshold whose precision is at least ``precision``."""
    p, r = pr_curve(scores, labels)
    ok = p >= precision
    return float(r[ok].max()) if ok.any() else 0.0
