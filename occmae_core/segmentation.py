"""3D semantic segmentation on the backbone occmae pretrains: the downstream task that says what its features are
worth (the paper reports +2 % mIoU over training from scratch).

The network is OpenPCDet's ``VoxelBackBone8x`` (the node's encoder, loadable from any occmae checkpoint), a light
U-Net decoder back to voxel resolution (sparse inverse convolutions that restore each stride's voxels, with skip
connections from ``x_conv3`` .. ``x_conv1``), and a per-voxel linear classifier. Voxel labels are the majority
vote of their labelled points; every point then takes its voxel's class.

Labels follow SemanticKITTI's standard learning map: ``semantic-kitti.yaml`` of the semantic-kitti-api
(github.com/PRBonn/semantic-kitti-api, ``config/semantic-kitti.yaml``, keys ``learning_map`` and ``color_map``),
19 evaluation classes plus ignore.
"""
from __future__ import annotations

import numpy as np
import spconv.pytorch as spconv
import torch
import torch.nn.functional as F
from torch import nn

from occmae_core.config import OccMAEConfig, VoxelConfig
from occmae_core.model.encoder import BatchNorm, VoxelBackBone8x

#: the 19 SemanticKITTI evaluation classes, in training-id order 0..18
CLASSES = ("car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist", "motorcyclist", "road",
           "parking", "sidewalk", "other-ground", "building", "fence", "vegetation", "trunk", "terrain", "pole",
           "traffic-sign")
IGNORE = -1

#: semantic-kitti.yaml ``learning_map``: raw class id -> 0 (unlabeled, ignored) or 1..19 (``CLASSES[k - 1]``)
LEARNING_MAP = {0: 0, 1: 0, 10: 1, 11: 2, 13: 5, 15: 3, 16: 5, 18: 4, 20: 5, 30: 6, 31: 7, 32: 8, 40: 9, 44: 10,
                48: 11, 49: 12, 50: 13, 51: 14, 52: 0, 60: 9, 70: 15, 71: 16, 72: 17, 80: 18, 81: 19, 99: 0, 252: 1,
                253: 7, 254: 6, 255: 8, 256: 5, 257: 5, 258: 4, 259: 5}

#: semantic-kitti.yaml ``color_map`` of each class's raw id (the file stores BGR; these are RGB)
COLORS = {"car": (100, 150, 245), "bicycle": (100, 230, 245), "motorcycle": (30, 60, 150), "truck": (80, 30, 180),
          "other-vehicle": (0, 0, 255), "person": (255, 30, 30), "bicyclist": (255, 40, 200),
          "motorcyclist": (150, 30, 90), "road": (255, 0, 255), "parking": (255, 150, 255), "sidewalk": (75, 0, 75),
          "other-ground": (175, 0, 75), "building": (255, 200, 0), "fence": (255, 120, 50),
          "vegetation": (0, 175, 0), "trunk": (135, 60, 0), "terrain": (150, 240, 80), "pole": (255, 240, 150),
          "traffic-sign": (255, 0, 0)}

_LUT = np.full(1 << 16, IGNORE, dtype=np.int64)
for _raw, _learn in LEARNING_MAP.items():
    _LUT[_raw] = _learn - 1 if _learn else IGNORE


def training_labels(raw: np.ndarray) -> np.ndarray:
    """(N,) int64 training ids 0..18, or IGNORE, of (N,) uint32 SemanticKITTI labels (the high 16 bits, the
    instance, are dropped; ids the learning map does not list are ignored)."""
    return _LUT[np.asarray(raw, dtype=np.uint32) & 0xFFFF]


def point_voxel_index(points: torch.Tensor, coords: torch.Tensor, voxel: VoxelConfig) -> torch.Tensor:
    """(N,) int64 row of ``coords`` ((M, 4) b, z, y, x of one sample) holding each point of (N, >= 3) ``points``,
    or -1 for a point outside the grid or in a voxel the voxelizer left out (its cap)."""
    pts = points[:, :3].to(torch.float32)
    lo = torch.tensor(voxel.point_cloud_range[:3], dtype=torch.float32)
    vs = torch.tensor(voxel.voxel_size, dtype=torch.float32)
    nx, ny, nz = voxel.grid_size
    idx = torch.floor((pts - lo) / vs).long()  # float32 division, as spconv's PointToVoxel computes it
    inside = ((idx >= 0) & (idx < torch.tensor([nx, ny, nz]))).all(dim=1)
    flat = (idx[:, 2] * ny + idx[:, 1]) * nx + idx[:, 0]
    c = coords.long()
    vflat = (c[:, 1] * ny + c[:, 2]) * nx + c[:, 3]
    order = torch.argsort(vflat)
    pos = torch.searchsorted(vflat[order], flat).clamp(max=max(len(vflat) - 1, 0))
    found = inside & (len(vflat) > 0)
    if len(vflat):
        found &= vflat[order][pos] == flat
    out = torch.full((len(pts),), -1, dtype=torch.long)
    out[found] = order[pos[found]]
    return out


def voxel_labels(point_voxel: torch.Tensor, labels: torch.Tensor, num_voxels: int) -> torch.Tensor:
    """(M,) int64 majority class of each voxel's labelled points (ties: the lower id), IGNORE where none is
    labelled. ``point_voxel``: (N,) from :func:`point_voxel_index`; ``labels``: (N,) training ids or IGNORE."""
    k = len(CLASSES)
    use = (point_voxel >= 0) & (labels != IGNORE)
    votes = torch.bincount(point_voxel[use] * k + labels[use], minlength=num_voxels * k).view(num_voxels, k)
    out = votes.argmax(dim=1)
    out[votes.sum(dim=1) == 0] = IGNORE
    return out


class SegmentationNet(nn.Module):
    """VoxelBackBone8x, a sparse U-Net decoder back to its input voxels, and a per-voxel classifier.

    ``forward(features (M, C), coords (M, 4), batch_size)`` returns (M, 19) class logits for the voxels in the
    order given.
    """

    def __init__(self, config: OccMAEConfig):
        super().__init__()
        self.config = config
        self.encoder = VoxelBackBone8x(config.features.num_features, config.voxel.sparse_shape)

        def fuse(c_in: int, c_out: int, key: str) -> nn.Module:
            return spconv.SparseSequential(spconv.SubMConv3d(c_in, c_out, 3, padding=1, bias=False, indice_key=key),
                                           BatchNorm(c_out), nn.ReLU())

        def up(c_in: int, c_out: int, key: str) -> nn.Module:
            return spconv.SparseSequential(spconv.SparseInverseConv3d(c_in, c_out, 3, indice_key=key, bias=False),
                                           BatchNorm(c_out), nn.ReLU())

        self.up4, self.fuse3 = up(64, 64, "spconv4"), fuse(128, 64, "subm3")
        self.up3, self.fuse2 = up(64, 32, "spconv3"), fuse(64, 32, "subm2")
        self.up2, self.fuse1 = up(32, 16, "spconv2"), fuse(32, 16, "subm1")
        self.head = nn.Linear(16, len(CLASSES))

    def forward(self, features: torch.Tensor, coords: torch.Tensor, batch_size: int) -> torch.Tensor:
        _, ms = self.encoder(features, coords, batch_size)
        x = ms["x_conv4"]
        for upsample, fuse, skip in ((self.up4, self.fuse3, ms["x_conv3"]), (self.up3, self.fuse2, ms["x_conv2"]),
                                     (self.up2, self.fuse1, ms["x_conv1"])):
            x = upsample(x)  # the voxels (and their order) of ``skip``, which the matching sparse conv took in
            x = fuse(x.replace_feature(torch.cat([x.features, skip.features], dim=1)))
        return self.head(x.features)


def class_weights(labels: torch.Tensor) -> torch.Tensor:
    """(19,) inverse square-root frequency of the labelled voxels, mean 1 over the classes present (absent: 0)."""
    counts = torch.bincount(labels[labels != IGNORE], minlength=len(CLASSES)).float()
    w = torch.where(counts > 0, counts.clamp(min=1).rsqrt(), torch.zeros_like(counts))
    return w / w[counts > 0].mean() if (counts > 0).any() else w


def segmentation_loss(logits: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    """Cross-entropy over the labelled voxels (IGNORE left out)."""
    return F.cross_entropy(logits, labels, weight=weights, ignore_index=IGNORE)


def confusion(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """(19, 19) int64 counts [truth, prediction] over the points whose truth is not IGNORE."""
    k = len(CLASSES)
    use = truth != IGNORE
    return torch.bincount(truth[use] * k + pred[use], minlength=k * k).view(k, k)


def scores(conf: torch.Tensor) -> dict:
    """``{"miou", "per_class": {name: iou}, "accuracy", "absent": [names]}`` from a confusion matrix; classes with
    no labelled point are left out of the mean and listed as absent."""
    tp = conf.diag().double()
    truth, pred = conf.sum(dim=1).double(), conf.sum(dim=0).double()
    iou = tp / (truth + pred - tp).clamp(min=1)
    present = truth > 0
    per_class = {name: float(iou[k]) for k, name in enumerate(CLASSES) if present[k]}
    return {"miou": float(iou[present].mean()) if present.any() else 0.0, "per_class": per_class,
            "accuracy": float(tp.sum() / truth.sum().clamp(min=1)),
            "absent": [name for k, name in enumerate(CLASSES) if not present[k]]}
