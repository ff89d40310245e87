"""PNG pictures of occupancy: bird's-eye views a person can judge at a glance."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

BACKGROUND = (20, 20, 24)


def bev(grid: torch.Tensor) -> np.ndarray:
    """[nz, ny, nx] bool -> [ny, nx] bool, any voxel in the column, image rows with +y up."""
    return grid.any(dim=0).cpu().numpy()[::-1]


def _panel(mask: np.ndarray, color: tuple[int, int, int], title: str) -> Image.Image:
    img = np.empty(mask.shape + (3,), np.uint8)
    img[:] = BACKGROUND
    img[mask] = color
    return _titled(Image.fromarray(img), title)


def _titled(img: Image.Image, title: str) -> Image.Image:
    out = Image.new("RGB", (img.width, img.height + 18), BACKGROUND)
    out.paste(img, (0, 18))
    ImageDraw.Draw(out).text((4, 3), title, fill=(230, 230, 230))
    return out


def completion_png(visible: torch.Tensor, target: torch.Tensor, predicted: torch.Tensor, path: str | Path,
                   title: str = "") -> Path:
    """Four bird's-eye panels side by side: visible input, masked truth, prediction, error map (true positives
    green, false positives red, missed voxels blue). All grids [nz, ny, nx] bool; predicted excludes visible."""
    masked = target & ~visible
    vis, truth, pred = bev(visible), bev(masked), bev(predicted & ~visible)
    err = np.empty(vis.shape + (3,), np.uint8)
    err[:] = BACKGROUND
    err[truth & ~pred] = (60, 110, 255)
    err[pred & ~truth] = (235, 70, 60)
    err[pred & truth] = (70, 220, 90)
    panels = [_panel(vis, (230, 230, 230), "visible input"), _panel(truth, (250, 200, 60), "masked truth"),
              _panel(pred, (120, 200, 255), "prediction"), _titled(Image.fromarray(err), "error: TP FP FN")]
    w = sum(p.width for p in panels) + 4 * (len(panels) - 1)
    sheet = Image.new("RGB", (w, panels[0].height + (18 if title else 0)), (0, 0, 0))
    x = 0
    for p in panels:
        sheet.paste(p, (x, 18 if title else 0))
        x += p.width + 4
    if title:
        ImageDraw.Draw(sheet).text((4, 3), title, fill=(255, 255, 255))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)
    return path
