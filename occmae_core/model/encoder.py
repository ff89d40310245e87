"""OpenPCDet's ``VoxelBackBone8x`` (pcdet/models/backbones_3d/spconv_backbone.py), layer for layer.

Same layers, indice keys, BatchNorm1d(eps=1e-3, momentum=0.01), bias-free convolutions and state-dict keys, so
that weights move between occmae and OpenPCDet detectors unchanged (spconv 2.x "KRSC" weight layout:
[out, kz, ky, kx, in]). At 4 input channels it has 72 state-dict entries and 711,872 parameters.
"""
from __future__ import annotations

from functools import partial

import spconv.pytorch as spconv
import torch
from torch import nn

from occmae_core.model import spconv_compat  # noqa: F401  (CPU-only backward)

#: Weight layout of spconv 2.2+ convolutions, stored in checkpoints.
SPCONV_WEIGHT_LAYOUT = "KRSC"

BatchNorm = partial(nn.BatchNorm1d, eps=1e-3, momentum=0.01)


def post_act_block(c_in: int, c_out: int, kernel_size, indice_key: str, stride=1, padding=0,
                   conv_type: str = "subm") -> spconv.SparseSequential:
    """conv -> BatchNorm1d -> ReLU, as OpenPCDet builds it (submanifold convs get no padding argument)."""
    if conv_type == "subm":
        conv = spconv.SubMConv3d(c_in, c_out, kernel_size, bias=False, indice_key=indice_key)
    else:
        conv = spconv.SparseConv3d(c_in, c_out, kernel_size, stride=stride, padding=padding, bias=False,
                                   indice_key=indice_key)
    return spconv.SparseSequential(conv, BatchNorm(c_out), nn.ReLU())


class VoxelBackBone8x(nn.Module):
    """SECOND's sparse 3D backbone: strides 1, 2, 4, 8 and a final z-downsampling to 128 channels.

    Args:
        in_channels: point features per voxel (4 for x, y, z, intensity).
        sparse_shape: (nz + 1, ny, nx) of the input grid.
    """

    def __init__(self, in_channels: int, sparse_shape: tuple[int, int, int]):
        super().__init__()
        self.sparse_shape = list(sparse_shape)
        self.conv_input = spconv.SparseSequential(
            spconv.SubMConv3d(in_channels, 16, 3, padding=1, bias=False, indice_key="subm1"),
            BatchNorm(16), nn.ReLU())
        self.conv1 = spconv.SparseSequential(post_act_block(16, 16, 3, padding=1, indice_key="subm1"))
        self.conv2 = spconv.SparseSequential(
            post_act_block(16, 32, 3, stride=2, padding=1, indice_key="spconv2", conv_type="spconv"),
            post_act_block(32, 32, 3, padding=1, indice_key="subm2"),
            post_act_block(32, 32, 3, padding=1, indice_key="subm2"))
        self.conv3 = spconv.SparseSequential(
            post_act_block(32, 64, 3, stride=2, padding=1, indice_key="spconv3", conv_type="spconv"),
            post_act_block(64, 64, 3, padding=1, indice_key="subm3"),
            post_act_block(64, 64, 3, padding=1, indice_key="subm3"))
        self.conv4 = spconv.SparseSequential(
            post_act_block(64, 64, 3, stride=2, padding=(0, 1, 1), indice_key="spconv4", conv_type="spconv"),
            post_act_block(64, 64, 3, padding=1, indice_key="subm4"),
            post_act_block(64, 64, 3, padding=1, indice_key="subm4"))
        self.conv_out = spconv.SparseSequential(
            spconv.SparseConv3d(64, 128, (3, 1, 1), stride=(2, 1, 1), padding=0, bias=False,
                                indice_key="spconv_down2"),
            BatchNorm(128), nn.ReLU())
        self.num_point_features = 128

    def forward(self, features: torch.Tensor, coords: torch.Tensor, batch_size: int
                ) -> tuple[spconv.SparseConvTensor, dict[str, spconv.SparseConvTensor]]:
        """Encode voxels.

        Args:
            features: (M, C_in) voxel features.
            coords: (M, 4) int32 (batch, z, y, x).
            batch_size: B.

        Returns: the stride-8 output (128 channels, spatial shape (2, ny/8, nx/8) for a 41-high input) and
        the multi-scale features ``x_conv1`` .. ``x_conv4`` (strides 1, 2, 4, 8; 16, 32, 64, 64 channels).
        """
        x = spconv.SparseConvTensor(features, coords.int(), self.sparse_shape, batch_size)
        x = self.conv_input(x)
        x1 = self.conv1(x)
        x2 = self.conv2(x1)
        x3 = self.conv3(x2)
        x4 = self.conv4(x3)
        out = self.conv_out(x4)
        return out, {"x_conv1": x1, "x_conv2": x2, "x_conv3": x3, "x_conv4": x4}
