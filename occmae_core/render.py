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


# ---------------------------------------------------------------------- the online task (matplotlib)
#: error-map colours: distinct in hue and lightness, so that a prediction never reads as a miss
TRUE_POSITIVE, FALSE_POSITIVE, MISSED = "#2ca02c", "#ff7f0e", "#1f4fff"
FREE, UNKNOWN = "#f4f4f4", "#bdbdbd"


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _metres(ax, extent: tuple[float, float, float, float], frame: str = "sensor frame") -> None:
    """Axis labels (``frame``: the axes' frame), the sensor at the origin, a 10 m scale bar (white outlined in
    black: legible on any colour)."""
    from matplotlib import patheffects

    ax.set_xlabel(f"x (m, {frame})")
    ax.set_ylabel("y (m)")
    ax.plot([0], [0], marker="^", color="black", markersize=9, markeredgecolor="white", zorder=5)
    outline = [patheffects.withStroke(linewidth=3, foreground="black")]
    ax.annotate("sensor", (0, 0), xytext=(4, -10), textcoords="offset points", fontsize=7, color="white",
                path_effects=outline)
    x0, x1, y0, y1 = extent
    bx, by = x0 + 0.05 * (x1 - x0), y0 + 0.05 * (y1 - y0)
    ax.plot([bx, bx + 10], [by, by], color="white", linewidth=3,
            path_effects=[patheffects.withStroke(linewidth=5, foreground="black")])
    ax.text(bx + 5, by + 0.015 * (y1 - y0), "10 m", ha="center", va="bottom", fontsize=8, color="white",
            path_effects=outline)


def online_png(prob: torch.Tensor, published: torch.Tensor, truth, voxel, path: str | Path, title: str = "",
               scores: dict | None = None) -> Path:
    """Two bird's-eye panels of one frame: the published probability (max over height, colour bar) and the error
    map over known space (true positive, false positive, missed, free, unknown; legend). ``prob`` and
    ``published`` are [nz, ny, nx]; ``truth`` an :class:`~occmae_core.truth.OccupancyTruth`; ``scores``: that
    frame's metrics per method, printed in the header."""
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    plt = _figure()
    r = voxel.point_cloud_range
    extent = (r[0], r[3], r[1], r[4])
    known = truth.known
    pub = (published & known).any(0).numpy()
    occ = truth.occupied.any(0).numpy()
    seen = known.any(0).numpy()
    err = np.zeros(occ.shape, np.int8)  # 0 unknown, 1 free, 2 tp, 3 fp, 4 missed
    err[seen] = 1
    err[pub & occ] = 2
    err[pub & ~occ] = 3
    err[~pub & occ] = 4
    fig, axes = plt.subplots(1, 2, figsize=(13, 6.4), constrained_layout=True)
    im = axes[0].imshow(prob.amax(0).numpy(), origin="lower", extent=extent, cmap="magma", vmin=0, vmax=1)
    fig.colorbar(im, ax=axes[0], shrink=0.8, label="occupancy probability (max over height)")
    axes[0].set_title("published probability")
    cmap = ListedColormap([UNKNOWN, FREE, TRUE_POSITIVE, FALSE_POSITIVE, MISSED])
    axes[1].imshow(err, origin="lower", extent=extent, cmap=cmap, vmin=-0.5, vmax=4.5, interpolation="nearest")
    axes[1].set_title("published against the multi-sweep truth (known space)")
    axes[1].legend(handles=[Patch(color=c, label=n) for c, n in ((TRUE_POSITIVE, "true positive"),
                                                               (FALSE_POSITIVE, "false positive"),
                                                               (MISSED, "missed"), (FREE, "known free"),
                                                               (UNKNOWN, "unknown"))],
                   loc="upper right", fontsize=7, framealpha=0.9)
    for ax in axes:
        _metres(ax, extent)
    head = title
    if scores:
        head += "\n" + "   ".join(f"{m}: IoU {s['iou']:.3f} P {s['precision']:.3f} R {s['recall']:.3f} "
                                   f"count {s['count_ratio']:.2f}" for m, s in scores.items())
    fig.suptitle(head, fontsize=9)
    return _save(plt, fig, path)


def map_png(local, octo, truth, pose: np.ndarray, voxel, path: str | Path, title: str = "",
            band: tuple[float, float] = (-1.5, 1.0), frame: str = "sensor frame") -> Path:
    """Three bird's-eye panels around the sensor at ``pose`` (its grid, metres): the truth (an
    :class:`~occmae_core.truth.OccupancyTruth` of that grid), the fused local map read at the grid's voxels, and
    OctoMap's occupied cells (``octo``: an :class:`~occmae_core.evaluation.local_map.OctoMapBaseline`, or None), over the
    height ``band`` (m in the grid's frame; the node's grid band by default: what a planner reads). A column is
    occupied where any of its band's voxels is, else free where any is known, else unknown. ``frame`` names the
    grid's frame in the labels."""
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    from occmae_core.voxelize import voxel_centers

    plt = _figure()
    r = voxel.point_cloud_range
    extent = (r[0], r[3], r[1], r[4])
    shape = truth.occupied.shape
    idx = torch.nonzero(torch.ones(shape, dtype=torch.bool))
    centres = voxel_centers(idx, voxel).double().numpy() @ pose[:3, :3].T + pose[:3, 3]
    occ, known = local.sample(centres)
    panels = [("truth: frames t .. t + 5", truth.occupied, truth.known),
              ("occmae local map", occ.view(shape), known.view(shape))]
    if octo is not None:
        lo, hi = centres.min(axis=0), centres.max(axis=0)
        octo_occ = torch.isin(octo.keys(centres), octo.occupied_keys(lo, hi)).view(shape)
        panels.append(("OctoMap (raw clouds, ray casting)", octo_occ, None))
    zc = r[2] + (np.arange(shape[0]) + 0.5) * voxel.voxel_size[2]
    layers = torch.from_numpy((zc >= band[0]) & (zc <= band[1]))
    panels = [(name, occupied[layers], None if seen is None else seen[layers]) for name, occupied, seen in panels]
    cmap = ListedColormap([UNKNOWN, FREE, TRUE_POSITIVE])
    fig, axes = plt.subplots(1, len(panels), figsize=(6.2 * len(panels), 6.4), constrained_layout=True)
    for ax, (name, occupied, seen) in zip(axes, panels):
        img = np.zeros(shape[1:], np.int8)
        if seen is not None:
            img[seen.any(0).numpy()] = 1
        img[occupied.any(0).numpy()] = 2
        ax.imshow(img, origin="lower", extent=extent, cmap=cmap, vmin=-0.5, vmax=2.5, interpolation="nearest")
        ax.set_title(name)
        _metres(ax, extent, frame)
    axes[-1].legend(handles=[Patch(color=TRUE_POSITIVE, label="occupied"), Patch(color=FREE, label="known free"),
                             Patch(color=UNKNOWN, label="unknown (OctoMap: not occupied)")],
                    loc="upper right", fontsize=7, framealpha=0.9)
    fig.suptitle(f"{title}; height band {band[0]:g} .. {band[1]:g} m ({frame})", fontsize=9)
    return _save(plt, fig, path)


def reliability_png(tables: dict[str, list[dict]], path: str | Path, title: str = "") -> Path:
    """Reliability diagram: fraction occupied against mean probability per bin, one line per method, with the
    diagonal of perfect calibration and the voxel count per bin."""
    plt = _figure()
    fig, (ax, hist) = plt.subplots(2, 1, figsize=(6, 7), gridspec_kw={"height_ratios": [3, 1]},
                                   constrained_layout=True)
    ax.plot([0, 1], [0, 1], color="grey", linestyle="--", label="perfectly calibrated")
    for name, rows in tables.items():
        pts = [(r["mean_probability"], r["fraction_occupied"]) for r in rows if r["voxels"]]
        if pts:
            ax.plot(*zip(*pts), marker="o", label=name)
    ax.set_xlabel("mean predicted probability in the bin")
    ax.set_ylabel("fraction truly occupied")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    model = tables.get("model") or next(iter(tables.values()))
    hist.bar([i / len(model) + 0.05 for i in range(len(model))], [max(r["voxels"], 1) for r in model], width=0.09,
             log=True, color="#555555")
    hist.set_xlim(0, 1)
    hist.set_xlabel("probability bin (model)")
    hist.set_ylabel("voxels")
    return _save(plt, fig, path)


def grid_png(cells: np.ndarray, origin_xy: tuple[float, float], resolution: float, path: str | Path,
             points_xyz: np.ndarray | None = None, title: str = "") -> Path:
    """The node's ``~/occupancy_grid`` as a picture: (ny, nx) int8 cells (0..100 probability, -1 unknown) over
    metres, a colour bar, unknown cells hatched grey, the input points of that frame, the sensor and a scale bar."""
    from matplotlib.patches import Patch

    plt = _figure()
    ny, nx = cells.shape
    extent = (origin_xy[0], origin_xy[0] + nx * resolution, origin_xy[1], origin_xy[1] + ny * resolution)
    prob = np.ma.masked_less(cells.astype(np.float32), 0) / 100.0
    fig, ax = plt.subplots(figsize=(8.2, 7), constrained_layout=True)
    ax.set_facecolor(UNKNOWN)
    im = ax.imshow(prob, origin="lower", extent=extent, cmap="magma", vmin=0, vmax=1, interpolation="nearest")
    fig.colorbar(im, ax=ax, shrink=0.85, label="occupancy probability over the height band")
    handles = [Patch(color=UNKNOWN, label="unknown (outside min/max range)")]
    if points_xyz is not None and len(points_xyz):
        step = max(1, len(points_xyz) // 20000)
        ax.scatter(points_xyz[::step, 0], points_xyz[::step, 1], s=0.3, color="#00c8ff", alpha=0.6, linewidths=0)
        handles.append(Patch(color="#00c8ff", label="input points of this frame"))
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    _metres(ax, extent)
    ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.9)
    ax.set_title(title, fontsize=9)
    return _save(plt, fig, path)


def segmentation_png(xy: np.ndarray, truth: np.ndarray, pred: np.ndarray, extent: tuple[float, float, float, float],
                     path: str | Path, title: str = "") -> Path:
    """Bird's-eye view of one scan, labels beside predictions, in SemanticKITTI's colours with a legend of the
    classes present. ``xy``: (N, 2) metres; ``truth``, ``pred``: (N,) training ids (-1: unlabelled, drawn grey)."""
    from occmae_core.segmentation import CLASSES, COLORS

    plt = _figure()
    palette = np.array([COLORS[c] for c in CLASSES] + [(90, 90, 90)], np.float32) / 255.0
    fig, axes = plt.subplots(1, 2, figsize=(13, 6.4), sharex=True, sharey=True)
    for ax, ids, name in ((axes[0], truth, "labels (SemanticKITTI)"), (axes[1], pred, "prediction")):
        ax.set_facecolor((0.08, 0.08, 0.1))
        ax.scatter(xy[:, 0], xy[:, 1], c=palette[np.where(ids < 0, len(CLASSES), ids)], s=0.3, linewidths=0)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_aspect("equal")
        ax.set_title(name)
        _metres(ax, extent)
    present = sorted(set(truth[truth >= 0].tolist()) | set(pred[pred >= 0].tolist()))
    handles = [plt.Line2D([], [], marker="s", linestyle="", color=palette[k], label=CLASSES[k]) for k in present]
    handles.append(plt.Line2D([], [], marker="s", linestyle="", color=palette[-1], label="unlabelled / not predicted"))
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 7), fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.07, 1, 0.96))
    return _save(plt, fig, path)
