"""Export the encoder for OpenPCDet: ``{'model_state': {'backbone_3d.<key>': tensor}, 'epoch', 'version'}``.

OpenPCDet's ``load_params_from_file`` copies only keys whose name and shape match and skips the rest silently;
:func:`load_report` says, key by key, what a VoxelBackBone8x detector with a given number of point features
would load from the file.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from occmae_core.checkpoint import checkpoint_config, load_checkpoint, save_atomic
from occmae_core.model.encoder import VoxelBackBone8x

PREFIX = "backbone_3d."


class ExportError(ValueError):
    """An export that would not load as the user expects."""


def openpcdet_state(ckpt: dict[str, Any]) -> dict[str, Any]:
    """The OpenPCDet checkpoint dict for an occmae checkpoint."""
    model = ckpt["model"]
    state = {PREFIX + k[len("encoder."):]: v.detach().cpu().clone() for k, v in model.items()
             if k.startswith("encoder.")}
    version = ckpt.get("versions", {}).get("occmae", "?")
    return {"model_state": state, "epoch": int(ckpt.get("epoch", 0)), "version": f"occmae {version}"}


def load_report(state: dict[str, torch.Tensor], num_point_features: int, sparse_shape) -> list[tuple[str, str]]:
    """(key, what happens to it) for every key of a detector's VoxelBackBone8x: 'loaded', or why not."""
    detector = VoxelBackBone8x(num_point_features, sparse_shape).state_dict()
    rows = []
    for key, value in detector.items():
        name = PREFIX + key
        if name not in state:
            rows.append((name, "NOT IN FILE: keeps its random initialisation"))
        elif tuple(state[name].shape) != tuple(value.shape):
            rows.append((name, f"SHAPE MISMATCH: file {tuple(state[name].shape)}, detector {tuple(value.shape)}; "
                               "OpenPCDet skips it silently"))
        else:
            rows.append((name, f"loaded {tuple(value.shape)}"))
    extra = [k for k in state if k[len(PREFIX):] not in detector]
    rows += [(k, "NOT IN DETECTOR: ignored") for k in extra]
    return rows


def export_openpcdet(checkpoint: str | Path, out: str | Path, num_point_features: int | None = None,
                     force: bool = False) -> tuple[Path, list[tuple[str, str]]]:
    """Write the OpenPCDet file; refuse (unless ``force``) when the detector's point features differ from the
    checkpoint's, since those weights would be silently skipped."""
    ckpt = load_checkpoint(checkpoint)
    config = checkpoint_config(ckpt)
    have = config.features.num_features
    want = have if num_point_features is None else num_point_features
    if want != have and not force:
        raise ExportError(f"{checkpoint}: the encoder was trained on {have} point features "
                          f"({', '.join(config.features.channels)}) but the detector has {want}; conv_input.0.weight "
                          f"would not load (OpenPCDet skips it silently). Pretrain with the detector's features, "
                          "or pass --force")
    state = openpcdet_state(ckpt)
    report = load_report(state["model_state"], want, config.voxel.sparse_shape)
    return save_atomic(state, out), report
