"""``occmae segment eval``: per-point 3D semantic segmentation scored against SemanticKITTI labels.

Every point takes the class of its voxel. Points outside the grid (or in voxels the voxel cap left out) get no
prediction: they are left out of the scores and counted. Classes without a labelled point in the evaluated frames
are left out of the mean IoU and listed.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from occmae_core.segmentation import CLASSES, IGNORE, confusion, scores
from occmae_core.train.segment import labelled_frames, load_segmentation, voxelized


@torch.no_grad()
def evaluate_segmentation(checkpoint: str, sources: list[str], png_dir: str | None = None,
                          progress: bool = True) -> dict[str, Any]:
    """``{"miou", "per_class": {name: iou}, "accuracy", "absent": [names], "frames", "checkpoint",
    "points_scored", "labelled_points_outside_grid"}``; one PNG per frame in ``png_dir`` when given."""
    net, _ = load_segmentation(checkpoint)
    voxel = net.config.voxel
    data = labelled_frames(sources, net.config)
    if not data:
        raise ValueError(f"no labelled frames in {sources}")
    k = len(CLASSES)
    conf = torch.zeros((k, k), dtype=torch.long)
    outside = scored = 0
    for n, f in enumerate(tqdm(data, desc="segment eval", unit="frame", disable=not progress)):
        vox, _, rows = voxelized(net, [f], training=False)
        per_voxel = net(vox.features, vox.coords, 1).argmax(dim=1)
        row = rows[0]
        pred = torch.full_like(f.labels, IGNORE)
        pred[row >= 0] = per_voxel[row[row >= 0]]
        labelled = f.labels != IGNORE
        use = labelled & (row >= 0)
        conf += confusion(pred[use], f.labels[use])
        scored += int(use.sum())
        outside += int((labelled & (row < 0)).sum())
        if png_dir is not None:
            from occmae_core.render import segmentation_png

            frame_scores = scores(confusion(pred[use], f.labels[use]))
            lo, hi = voxel.point_cloud_range[:2], voxel.point_cloud_range[3:5]
            segmentation_png(f.points[:, :2].numpy(), f.labels.numpy(), pred.numpy(), (lo[0], hi[0], lo[1], hi[1]),
                             Path(png_dir) / f"frame_{n:04d}.png",
                             title=f"{f.origin}: mIoU {frame_scores['miou']:.3f}, accuracy "
                                   f"{frame_scores['accuracy']:.3f} ({Path(checkpoint).name})")
    out = scores(conf)
    out.update(frames=len(data), checkpoint=str(checkpoint), points_scored=scored,
               labelled_points_outside_grid=outside)
    return out
