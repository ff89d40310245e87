"""Completion metrics: precision, recall, F1 and average precision over masked voxels, and baselines."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F

from occmae_core.config import VoxelConfig
from occmae_core.voxelize import Voxels

if TYPE_CHECKING:
    from occmae_core.model.occmae import OccupancyMAE


def pr_curve(scores: torch.Tensor, labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Precision and recall at every distinct threshold of flat ``scores`` (descending), ``labels`` bool.

    Tied scores form one operating point: a method that gives many voxels the same score (the dilation baseline
    gives only 0 or 1) is scored the same whatever order a sort leaves its ties in.
    """
    s, order = torch.sort(scores, descending=True)
    tp = torch.cumsum(labels[order].to(torch.float64), 0)
    last = torch.ones(len(s), dtype=torch.bool, device=s.device)
    last[:-1] = s[1:] != s[:-1]  # the last element of each run of equal scores
    k = torch.nonzero(last).squeeze(1)
    tp = tp[k]
    return tp / (k + 1).to(torch.float64), tp / labels.sum().clamp(min=1).to(torch.float64)


def average_precision(scores: torch.Tensor, labels: torch.Tensor) -> float:
    """Area under the step precision-recall curve, sum over thresholds of (recall gained) x precision (as
    scikit-learn's ``average_precision_score``); 0 without positives."""
    if not labels.any():
        return 0.0
    precision, recall = pr_curve(scores, labels)
    gained = torch.diff(recall, prepend=recall.new_zeros(1))
    return float((gained * precision).sum())


def recall_at_precision(scores: torch.Tensor, labels: torch.Tensor, precision: float) -> float:
    """Largest recall reached at a threshold whose precision is at least ``precision``."""
    p, r = pr_curve(scores, labels)
    ok = p >= precision
    return float(r[ok].max()) if ok.any() else 0.0


BANDS = (("0-30", 0.0, 30.0), ("30-50", 30.0, 50.0), ("50-inf", 50.0, float("inf")))


@dataclass
class CompletionCase:
    """One masked frame: bool grids [41, ny, nx] of the visible input and the (uncapped) occupancy."""

    visible: torch.Tensor
    target: torch.Tensor
    origin: str


def masked_cases(model: "OccupancyMAE", points: list[torch.Tensor], origins: list[str], seed: int
                 ) -> list[tuple[CompletionCase, Voxels]]:
    """Voxelize (test cap) and mask each frame with the configured ratios and a generator seeded from ``seed``
    and the frame's position, so that every method is scored on the same visible voxels."""
    cases = []
    for i, (p, origin) in enumerate(zip(points, origins)):
        seen = model.visible_voxels([p.to(model.device)], False, torch.Generator().manual_seed(seed + i))
        cases.append((CompletionCase(model.dense(seen.coords, 1)[0], model.occupancy([p])[0], origin), seen))
    return cases


def score_grid(model: "OccupancyMAE", seen: Voxels) -> torch.Tensor:
    """Occupancy probabilities [41, ny, nx] from the visible voxels."""
    with torch.no_grad():
        return torch.sigmoid(model.decode(*model.encode(seen)))[0]


def dilate(grid: torch.Tensor, radius: int = 1) -> torch.Tensor:
    """[nz, ny, nx] bool dilated by a (2 radius + 1)^3 cube."""
    k = 2 * radius + 1
    return F.max_pool3d(grid.float()[None, None], k, stride=1, padding=radius)[0, 0] > 0


def dilation_grid(case: CompletionCase) -> torch.Tensor:
    """Non-learned baseline: the visible voxels dilated by one voxel (3 x 3 x 3), as 0/1 scores."""
    return dilate(case.visible).float()


def band_grid(config: VoxelConfig, shape: tuple[int, int, int]) -> torch.Tensor:
    """[41, ny, nx] int band index of every voxel by horizontal distance of its centre from the sensor."""
    nz, ny, nx = shape
    x = (torch.arange(nx) + 0.5) * config.voxel_size[0] + config.point_cloud_range[0]
    y = (torch.arange(ny) + 0.5) * config.voxel_size[1] + config.point_cloud_range[1]
    r = torch.hypot(x[None, :], y[:, None])
    edges = torch.tensor([b[2] for b in BANDS[:-1]])
    return torch.bucketize(r, edges, right=True).expand(nz, ny, nx)


def completion_metrics(scores: list[torch.Tensor], cases: list[CompletionCase], config: VoxelConfig,
                       threshold: float) -> dict[str, Any]:
    """Precision, recall, F1 at ``threshold`` and AP over masked voxels: every voxel the encoder did not see is
    a candidate, positives are occupied ones. Overall and per range band."""
    bands = band_grid(config, tuple(cases[0].target.shape))
    s_all, l_all, b_all = [], [], []
    for s, c in zip(scores, cases):
        cand = ~c.visible
        s_all.append(s[cand].float().cpu())
        l_all.append(c.target[cand].cpu())
        b_all.append(bands.to(cand.device)[cand].cpu())
    s, lab, band = torch.cat(s_all), torch.cat(l_all), torch.cat(b_all)

    def block(sel: torch.Tensor) -> dict[str, float]:
        ss, ll = s[sel], lab[sel]
        pred = ss >= threshold
        tp = float((pred & ll).sum())
        p = tp / max(float(pred.sum()), 1.0)
        r = tp / max(float(ll.sum()), 1.0)
        return {"precision": p, "recall": r, "f1": 2 * p * r / max(p + r, 1e-12), "ap": average_precision(ss, ll),
                "positives": int(ll.sum())}

    out = {"overall": block(torch.ones_like(lab)), "bands": {}}
    for k, (name, _, _) in enumerate(BANDS):
        out["bands"][name] = block(band == k)
    return out


def true_cases(frames: list, cases: list[CompletionCase], voxel: VoxelConfig) -> list[CompletionCase] | None:
    """For frames from simulated bags: the same visible voxels, with the scene's true occupancy (every surface
    voxel, seen or not) as the target. None unless every frame comes from a simulated bag."""
    from occmae_core.simulate import simulation_of

    sims: dict[str, Any] = {}
    out = []
    for f, c in zip(frames, cases):
        path = f.origin.path
        if path not in sims:
            sims[path] = simulation_of(path)
        sim = sims[path]
        if sim is None:
            return None
        occ = torch.from_numpy(sim.true_occupancy(f.origin.index, voxel.point_cloud_range, voxel.voxel_size)).long()
        grid = torch.zeros_like(c.target)
        grid[occ[:, 0], occ[:, 1], occ[:, 2]] = True
        out.append(CompletionCase(c.visible, grid | c.target, c.origin))
    return out


def evaluate_checkpoint(checkpoint: str, sources: list[str], topic: str | None = None, seed: int = 0,
                        png_dir: str | None = None, threshold: float | None = None,
                        skip_bad: bool = False) -> dict[str, Any]:
    """``occmae eval``: the checkpoint, the same model untrained, and the dilation baseline, scored on the same
    masked frames. Returns ``{"model", "untrained", "dilation"}`` metric blocks plus ``frames`` and ``damaged``
    (what ``skip_bad`` used or skipped); for simulated bags also ``true_occupancy``: the same three scored against
    what the scene really holds. A damaged bag stops it before any scoring unless ``skip_bad``."""
    from occmae_core.checkpoint import load_model
    from occmae_core.features import point_features
    from occmae_core.model.occmae import OccupancyMAE
    from occmae_core.sources import expand_sources, iter_frames
    from occmae_core.sources.health import usable_sources

    model, _ = load_model(checkpoint)
    config = model.config
    thr = config.train.threshold if threshold is None else threshold
    usable = usable_sources(expand_sources(sources), topic, skip_bad, announce=True)
    frames = list(iter_frames(usable.paths, topic, fields=list(config.features.extra), salvage=usable.salvage))
    if not frames:
        raise ValueError(f"no frames in {sources}")
    points = [torch.from_numpy(point_features(f, config.features)) for f in frames]
    origins = [str(f.origin) for f in frames]
    torch.manual_seed(seed)
    untrained = OccupancyMAE(config).eval()
    cases = masked_cases(model, points, origins, seed)
    results: dict[str, Any] = {"frames": origins, "threshold": thr, "preset": config.name,
                               "damaged": usable.report()}
    scores_by = {}
    truth = true_cases(frames, [c for c, _ in cases], config.voxel)
    if truth is not None:
        results["true_occupancy"] = {}
    for name, fn in (("model", lambda seen, c: score_grid(model, seen)),
                     ("untrained", lambda seen, c: score_grid(untrained, seen)),
                     ("dilation", lambda seen, c: dilation_grid(c))):
        scores = [fn(seen, c) for c, seen in cases]
        scores_by[name] = scores
        results[name] = completion_metrics(scores, [c for c, _ in cases], config.voxel, thr)
        if truth is not None:
            results["true_occupancy"][name] = completion_metrics(scores, truth, config.voxel, thr)
    if png_dir is not None:
        from occmae_core.render import completion_png

        for i, (c, _) in enumerate(cases):
            m = results["model"]["overall"]
            completion_png(c.visible, c.target, scores_by["model"][i] >= thr, f"{png_dir}/frame_{i:04d}.png",
                           title=f"{c.origin}  masked F1 {m['f1']:.3f}  AP {m['ap']:.3f} (all frames)")
    return results


def threshold_counts(scores: list[torch.Tensor], labels: list[torch.Tensor], bins: int
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(tp, fp, fn) per threshold k / ``bins`` (score >= threshold is positive) over the pooled flat ``scores``
    (probabilities) and bool ``labels``; histograms, so one pass however many voxels there are."""
    pos = torch.zeros(bins, dtype=torch.float64)
    neg = torch.zeros(bins, dtype=torch.float64)
    for s, lab in zip(scores, labels):
        idx = (s.float().clamp(0, 1 - 1e-7) * bins).long()
        pos += torch.bincount(idx[lab], minlength=bins).double()
        neg += torch.bincount(idx[~lab], minlength=bins).double()
    tp = pos.flip(0).cumsum(0).flip(0)  # predicted positive: score >= bin start
    fp = neg.flip(0).cumsum(0).flip(0)
    return tp, fp, pos.sum() - tp


def best_f1_threshold(scores: list[torch.Tensor], labels: list[torch.Tensor], bins: int = 1000) -> float:
    """The probability threshold (to 1/``bins``) that maximises F1 over the pooled elements."""
    tp, fp, fn = threshold_counts(scores, labels, bins)
    return float(torch.argmax(2 * tp / (2 * tp + fp + fn).clamp(min=1))) / bins


def calibrate_threshold(model: "OccupancyMAE", points: list[torch.Tensor], seed: int = 0) -> float:
    """Masked-voxel F1-optimal threshold of ``model`` on ``points`` (label-free: the masking makes the labels)."""
    cases = masked_cases(model, points, [""] * len(points), seed)
    scores = [score_grid(model, seen)[~c.visible] for c, seen in cases]
    labels = [c.target[~c.visible] for c, _ in cases]
    return best_f1_threshold(scores, labels)
