"""``occmae eval --online``: what the node publishes, scored against the multi-sweep ground truth of real drives.

The node's own inference path (:class:`~occmae_core.online.OnlinePredictor`: unmasked input, the input's voxels
kept, the node's threshold) runs on every frame of drives with poses; :func:`~occmae_core.truth.fused_truth` gives
each frame's occupied, free and unknown voxels. Over known voxels only, overall and per range band: precision,
recall, F1, IoU (SemanticKITTI completion style: counts summed over all frames, then the ratios), and the ratio of
published to truly occupied voxels; calibration as the expected calibration error over 10 equal bins. Baselines in
the same run: the input voxels alone, and their 3 x 3 x 3 dilation.

Calibration is measured where the answer is not trivial: known voxels within two voxels of an input voxel (the
same support for every method). Over all known voxels, the millions of far, free, near-zero voxels make any
model look calibrated.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from occmae_core.evaluation.masked import BANDS, band_grid, dilate, threshold_counts
from occmae_core.sources import expand_sources, frames_by_drive
from occmae_core.sources.health import usable_sources
from occmae_core.truth import OccupancyTruth, fused_truth, scene_truth, voxel_hits

log = logging.getLogger(__name__)
METHODS = ("model", "input", "dilation")
ECE_BINS = 10


@dataclass
class Counts:
    """Voxel counts over known space: true positives, false positives, missed."""

    tp: int = 0
    fp: int = 0
    fn: int = 0

    def add(self, pred: torch.Tensor, truth: torch.Tensor) -> None:
        self.tp += int((pred & truth).sum())
        self.fp += int((pred & ~truth).sum())
        self.fn += int((~pred & truth).sum())

    def merge(self, other: "Counts") -> None:
        self.tp, self.fp, self.fn = self.tp + other.tp, self.fp + other.fp, self.fn + other.fn

    def metrics(self) -> dict[str, float]:
        tp, fp, fn = self.tp, self.fp, self.fn
        p = tp / max(tp + fp, 1)
        r = tp / max(tp + fn, 1)
        return {"precision": p, "recall": r, "f1": 2 * p * r / max(p + r, 1e-12), "iou": tp / max(tp + fp + fn, 1),
                "count_ratio": (tp + fp) / max(tp + fn, 1), "true_voxels": tp + fn, "published": tp + fp}


@dataclass
class Scores:
    """Counts overall and per band, and the calibration histogram, accumulated over frames."""

    overall: Counts = field(default_factory=Counts)
    bands: dict[str, Counts] = field(default_factory=lambda: {name: Counts() for name, _, _ in BANDS})
    prob_sum: np.ndarray = field(default_factory=lambda: np.zeros(ECE_BINS))
    hits: np.ndarray = field(default_factory=lambda: np.zeros(ECE_BINS))
    n: np.ndarray = field(default_factory=lambda: np.zeros(ECE_BINS))

    def add(self, prob: torch.Tensor, threshold: float, truth: OccupancyTruth, bands: torch.Tensor,
            support: torch.Tensor) -> dict[str, float]:
        """Score one frame's [nz, ny, nx] probabilities; returns that frame's overall metrics."""
        known = truth.known
        pred = (prob >= threshold) & known
        occ = truth.occupied
        frame = Counts()
        frame.add(pred[known], occ[known])
        self.overall.merge(frame)
        for k, (name, _, _) in enumerate(BANDS):
            sel = known & (bands == k)
            self.bands[name].add(pred[sel], occ[sel])
        sel = support & known
        p, y = prob[sel].double().numpy(), occ[sel].numpy()
        b = np.minimum((p * ECE_BINS).astype(int), ECE_BINS - 1)
        self.prob_sum += np.bincount(b, weights=p, minlength=ECE_BINS)
        self.hits += np.bincount(b, weights=y.astype(float), minlength=ECE_BINS)
        self.n += np.bincount(b, minlength=ECE_BINS)
        return frame.metrics()

    def merge(self, other: "Scores") -> None:
        """Add ``other``'s counts and calibration histogram to these."""
        self.overall.merge(other.overall)
        for k, counts in self.bands.items():
            counts.merge(other.bands[k])
        self.prob_sum += other.prob_sum
        self.hits += other.hits
        self.n += other.n

    def ece(self) -> float:
        """Sum over bins of (share of voxels) x |mean probability - fraction occupied|."""
        ok = self.n > 0
        gap = np.abs(self.prob_sum[ok] / self.n[ok] - self.hits[ok] / self.n[ok])
        return float((self.n[ok] / max(self.n.sum(), 1) * gap).sum())

    def reliability(self) -> list[dict[str, float]]:
        return [{"bin": f"{i / ECE_BINS:.1f}-{(i + 1) / ECE_BINS:.1f}", "voxels": int(self.n[i]),
                 "mean_probability": float(self.prob_sum[i] / self.n[i]) if self.n[i] else None,
                 "fraction_occupied": float(self.hits[i] / self.n[i]) if self.n[i] else None}
                for i in range(ECE_BINS)]

    def result(self) -> dict[str, Any]:
        return {"overall": self.overall.metrics(), "bands": {k: c.metrics() for k, c in self.bands.items()},
                "ece": self.ece(), "reliability": self.reliability()}


def evaluate_online(checkpoint: str, sources: list[str], topic: str | None = None, window: int = 5,
                    min_sweeps: int = 2, threshold: float | None = None, png_dir: str | None = None,
                    poses: str = "given", progress: bool = True, skip_bad: bool = False,
                    carve_beyond: float | None = None, max_range: float = 200.0,
                    model_range: float = math.inf) -> dict[str, Any]:
    """``occmae eval --online``. Returns ``{"model" | "input" | "dilation": {"overall", "bands", "ece",
    "reliability"}, "per_source": {source: {method: ...}}, "frames", "threshold", "carve_beyond", "window",
    "min_sweeps", "damaged"}``, and for simulated drives ``"true_scene"``: the same methods against the scene's
    true occupancy. ``threshold`` and ``carve_beyond`` (m; infinity: nothing carved) default to the checkpoint's,
    as in the node; ``max_range`` (m, horizontal) leaves farther points out of the input, as the node's parameter
    (the ground truth keeps them); ``model_range`` (m) gives the model only the voxels within it, as the node's
    parameter (the others are published as observed). A damaged bag stops it before any scoring unless
    ``skip_bad`` (then its readable frames are scored)."""
    from occmae_core.checkpoint import load_model
    from occmae_core.features import point_features
    from occmae_core.online import OnlinePredictor
    from occmae_core.simulate import simulation_of

    model, _ = load_model(checkpoint)
    config = model.config
    thr = config.train.node_threshold if threshold is None else threshold
    carve = config.train.node_carve_beyond if carve_beyond is None else carve_beyond
    predictor = OnlinePredictor(model, threshold=thr, carve_beyond=carve, max_range=max_range,
                                model_range=model_range)
    voxel = config.voxel
    usable = usable_sources(expand_sources(sources), topic, skip_bad, announce=True)
    groups = frames_by_drive(usable.paths, topic, list(config.features.extra), poses, usable.salvage)
    nx, ny, nz = voxel.grid_size
    bands = band_grid(voxel, (nz, ny, nx))
    total = {m: Scores() for m in METHODS}
    per_source: dict[str, dict[str, Scores]] = {}
    frames_done = 0
    bar = tqdm(total=sum(len(v) for v in groups.values()), desc="eval --online", unit="frame", disable=not progress)
    exact = {m: Scores() for m in METHODS}  # simulated drives only: against the scene's true occupancy
    for path, frames in groups.items():
        per_source[path] = {m: Scores() for m in METHODS}
        sim = simulation_of(path)
        for t, f in enumerate(frames):
            truth = fused_truth(frames, t, voxel, window, min_sweeps)
            pts = predictor.in_range(point_features(f, config.features))
            observed = voxel_hits(pts, voxel)
            support = dilate(observed, 2)
            with torch.no_grad():
                probs = {"model": torch.sigmoid(predictor.occupancy_logits(pts)).cpu(),
                         "input": observed.float(), "dilation": dilate(observed).float()}
            frame_scores = {m: per_source[path][m].add(probs[m], thr, truth, bands, support) for m in METHODS}
            if sim is not None:
                scene = scene_truth(sim, f.origin.index, voxel)
                for m in METHODS:
                    exact[m].add(probs[m], thr, scene, bands, support)
            if png_dir is not None:
                from occmae_core.render import online_png

                online_png(probs["model"], probs["model"] >= thr, truth, voxel,
                           Path(png_dir) / f"frame_{frames_done:04d}.png",
                           title=f"{f.origin}  ckpt {Path(checkpoint).name}  thr {thr:.3f}",
                           scores=frame_scores)
            frames_done += 1
            bar.update(1)
    bar.close()
    for scores in per_source.values():
        for m in METHODS:
            total[m].merge(scores[m])
    results: dict[str, Any] = {m: total[m].result() for m in METHODS}
    results["per_source"] = {p: {m: s.result() for m, s in d.items()} for p, d in per_source.items()}
    if any(e.overall.tp + e.overall.fn for e in exact.values()):
        results["true_scene"] = {m: exact[m].result() for m in METHODS}
    results.update(ece=results["model"]["ece"], frames=frames_done, threshold=thr, carve_beyond=carve,
                   max_range=max_range, model_range=model_range, window=window,
                   min_sweeps=min_sweeps, preset=config.name, damaged=usable.report())
    if png_dir is not None:
        from occmae_core.render import reliability_png

        reliability_png({m: total[m].reliability() for m in METHODS}, Path(png_dir) / "reliability.png",
                        title=f"{Path(checkpoint).name}: reliability over known voxels near the input "
                              f"(ECE model {results['model']['ece']:.3f})")
    return results


def best_iou_threshold(prob_grids: list[torch.Tensor], truths: list[OccupancyTruth], bins: int = 200) -> float:
    """The probability threshold (to 1/``bins``) with the highest IoU over the known voxels of all frames."""
    tp, fp, fn = threshold_counts([p[t.known] for p, t in zip(prob_grids, truths)],
                                  [t.occupied[t.known] for t in truths], bins)
    return float(torch.argmax(tp / (tp + fp + fn).clamp(min=1))) / bins
