#!/usr/bin/env python3
"""Subscribe to occupancy_node's backbone features and turn them into the tensors an OpenPCDet head takes.

    python examples/features_for_openpcdet.py [--checkpoint CKPT] [--once]

- ``~/features`` (PointCloud2: x, y, z of each stride-8 voxel's centre, f0 .. f127) becomes OpenPCDet's
  ``encoded_spconv_tensor``: ``voxel_features`` (M, 128) float32 and ``voxel_coords`` (M, 4) int32 as
  (batch, z, y, x) on the stride-8 grid, with its ``spatial_shape`` (2, ny / 8, nx / 8).
- ``~/bev_features`` (Float32MultiArray, dims C, H, W) becomes ``spatial_features`` [1, C, H, W] (what
  HeightCompression gives a BEV backbone and a dense head): channel c * 2 + z holds the sparse feature c of layer z.

Start the node with ``-p publish_bev_features:=true``. Per cloud the script prints one JSON line: the tensors'
shapes and how far the two outputs disagree (the sparse voxels scattered and height-compressed against the BEV
map: 0 when they are one encoder output). ``--once``: the first cloud only.
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import rclpy
import torch
from rclpy.qos import QoSProfile, QoSReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float32MultiArray

from occmae_core.checkpoint import checkpoint_config, load_checkpoint
from occmae_core.config import VoxelConfig
from occmae_core.pointcloud2 import decode
from occmae_ros.occupancy_node import default_checkpoint


def sparse_tensors(msg: PointCloud2, voxel: VoxelConfig) -> dict[str, torch.Tensor | tuple[int, int, int]]:
    """``voxel_features`` (M, C), ``voxel_coords`` (M, 4) int32 (batch 0, z, y, x) and ``spatial_shape``."""
    names = [f.name for f in msg.fields]
    cloud = decode(msg, names).points
    x0, y0, z0, _, _, z1 = voxel.point_cloud_range
    vx, vy, _ = voxel.voxel_size
    nx, ny, _ = voxel.grid_size
    ix = np.floor((cloud[:, 0] - x0) / (8 * vx)).astype(np.int32)
    iy = np.floor((cloud[:, 1] - y0) / (8 * vy)).astype(np.int32)
    iz = np.floor((cloud[:, 2] - z0) / ((z1 - z0) / 2)).astype(np.int32)
    coords = np.stack([np.zeros_like(ix), iz, iy, ix], axis=1)
    return {"voxel_features": torch.from_numpy(np.ascontiguousarray(cloud[:, 3:])),
            "voxel_coords": torch.from_numpy(coords), "spatial_shape": (2, ny // 8, nx // 8)}


def bev_tensor(msg: Float32MultiArray) -> torch.Tensor:
    """[1, C, H, W] float32 from the C, H, W layout."""
    dims = [d.size for d in msg.layout.dim]
    return torch.tensor(np.asarray(msg.data, np.float32).reshape(dims)).unsqueeze(0)


def height_compressed(sparse: dict) -> torch.Tensor:
    """The sparse voxels scattered to [1, C, 2, H, W] and reshaped to [1, 2C, H, W], as HeightCompression does."""
    feats, coords = sparse["voxel_features"], sparse["voxel_coords"].long()
    d, h, w = sparse["spatial_shape"]
    dense = torch.zeros(1, feats.shape[1], d, h, w)
    dense[0, :, coords[:, 1], coords[:, 2], coords[:, 3]] = feats.T
    return dense.reshape(1, feats.shape[1] * d, h, w)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=default_checkpoint(), help="the node's checkpoint (its voxel grid)")
    ap.add_argument("--node", default="/occupancy_node", help="the node's namespace and name")
    ap.add_argument("--once", action="store_true", help="one pair, checked, as a JSON line; then exit")
    args = ap.parse_args()
    voxel = checkpoint_config(load_checkpoint(args.checkpoint)).voxel
    rclpy.init()
    node = rclpy.create_node("features_for_openpcdet")
    qos = QoSProfile(depth=2, reliability=QoSReliabilityPolicy.RELIABLE)
    last: dict[str, object] = {}
    # Float32MultiArray has no header: a BEV map belongs to the features published just before it
    node.create_subscription(PointCloud2, f"{args.node}/features", lambda m: last.update(features=m), qos)
    node.create_subscription(Float32MultiArray, f"{args.node}/bev_features", lambda m: last.update(bev=m), qos)
    try:
        while rclpy.ok():
            rclpy.spin_once(node, timeout_sec=0.1)
            if "features" not in last or "bev" not in last:
                continue
            if args.once:
                for _ in range(5):  # a straggler of the same cloud
                    rclpy.spin_once(node, timeout_sec=0.1)
            sparse, dense = sparse_tensors(last.pop("features"), voxel), bev_tensor(last.pop("bev"))
            summary = {"voxel_features": list(sparse["voxel_features"].shape),
                       "voxel_coords": list(sparse["voxel_coords"].shape),
                       "spatial_shape": list(sparse["spatial_shape"]), "spatial_features": list(dense.shape),
                       "max_difference": float((height_compressed(sparse) - dense).abs().max())}
            print(json.dumps(summary), flush=True)
            if args.once:
                break
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    main()
