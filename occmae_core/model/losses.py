"""Binary focal loss on logits (Lin et al., 2017), as the Occupancy-MAE paper intends it."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0,
               weight: torch.Tensor | None = None) -> torch.Tensor:
    """Sum over elements of ``alpha_t (1 - p_t)^gamma BCE(logit, target)``, divided by max(1, positives).

    ``p_t`` is the predicted probability of the true class, ``alpha_t`` is ``alpha`` for positives and
    ``1 - alpha`` for negatives. The cross-entropy comes from ``binary_cross_entropy_with_logits`` (stable for
    any logit), and ``p_t`` from ``exp(-BCE)``, so no probability is ever rounded to 0 or 1 before a log.
    Normalising by the number of positives (RetinaNet) keeps the loss scale independent of the grid size, which
    holds 1e3-1e4 times more empty voxels than occupied ones. ``weight`` (0/1 or fractional, same shape) selects
    the supervised elements; positives are counted among them. At gamma 0 this is alpha-weighted BCE.

    Args:
        logits, targets: same shape; targets 0 or 1.
        weight: optional per-element weight.
    """
    targets = targets.to(logits.dtype)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = torch.exp(-ce)
    alpha_t = alpha * targets + (1.0 - alpha) * (1.0 - targets)
    loss = alpha_t * (1.0 - p_t).pow(gamma) * ce if gamma else alpha_t * ce
    positives = targets
    if weight is not None:
        loss = loss * weight
        positives = targets * weight
    return loss.sum() / positives.sum().clamp(min=1.0)
