"""What real scans have and the simulator lacks: the same statistics of real KITTI drives and simulated drives.

    python benchmarks/bench_sim_gap.py [--seeds 77 78 100] [--every 3]

Per source and horizontal range band (0-30, 30-50, 50+ m), on the realtime grid (0.4 x 0.4 x 0.2 m):

- points per sweep in the band, and the share of points per class group (SemanticKITTI labels mapped to ground,
  vegetation, building/fence, vehicle, person, pole/sign; the simulator's own labels mapped alike; real points
  beyond 50 m carry no label in these drives);
- input / true: the sweep's own voxels over the multi-sweep ground truth's occupied voxels (how much one sweep
  sees of what is there);
- P(occupied | neighbour): of the known voxels next to a return (26-neighbourhood) that are not returns
  themselves, the share the ground truth holds occupied; split into vertical and horizontal neighbours. This is
  what the decoder's completion learns: a simulator where it is higher than on real drives teaches the node to
  fill in more than is there.

Real drives: ``kitti_odometry`` 00-04 (real poses). Simulated: hdl64 drives of the given seeds, 10 sweeps each.
Truth: ``fused_truth`` with +-5 sweeps, as ``occmae eval --online``. About 3 minutes on 2 cores.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import odometry_sequences, table  # noqa: E402

from occmae_core.config import preset  # noqa: E402
from occmae_core.evaluation.masked import BANDS, band_grid, dilate  # noqa: E402
from occmae_core.features import point_features  # noqa: E402
from occmae_core.segmentation import CLASSES, training_labels  # noqa: E402
from occmae_core.simulate import Label, simulation_of, write_simulated_bag  # noqa: E402
from occmae_core.sources import frames_by_drive  # noqa: E402
from occmae_core.truth import fused_truth, voxel_hits  # noqa: E402

GROUPS = ("ground", "vegetation", "building/fence", "vehicle", "person", "pole/sign")
_KITTI_GROUP = {"car": 3, "bicycle": 3, "motorcycle": 3, "truck": 3, "other-vehicle": 3, "person": 4,
                "bicyclist": 4, "motorcyclist": 4, "road": 0, "parking": 0, "sidewalk": 0, "other-ground": 0,
                "terrain": 0, "vegetation": 1, "trunk": 1, "building": 2, "fence": 2, "pole": 5, "traffic-sign": 5}
_KITTI_LUT = np.array([_KITTI_GROUP[c] for c in CLASSES] + [-1])  # training id -1 (ignore) -> -1
_SIM_GROUP = {Label.ROAD: 0, Label.SIDEWALK: 0, Label.CURB: 0, Label.VEGETATION: 1, Label.BUILDING: 2, Label.CAR: 3,
              Label.PEDESTRIAN: 4, Label.CYCLIST: 4, Label.POLE: 5}
_SIM_LUT = np.full(max(Label) + 1, -1)  # simulator label -> group (0: no label)
for _label, _group in _SIM_GROUP.items():
    _SIM_LUT[_label] = _group


def point_groups(frame, label_files: list[Path] | None) -> np.ndarray:
    """(N,) class group index of each point of ``frame`` (-1: unlabelled): from the simulator's ``label`` field,
    else from the SemanticKITTI ``.label`` file of the frame's index in ``label_files``."""
    if label_files is None:
        return _SIM_LUT[frame.points[:, frame.channels.index("label")].astype(int)]
    return _KITTI_LUT[training_labels(np.fromfile(label_files[frame.origin.index], np.uint32))]


def statistics(source: str, every: int) -> list[dict]:
    """Per band: points per sweep, class shares, input / true, P(occupied | neighbour) (all, vertical,
    horizontal)."""
    config = preset("realtime")
    voxel = config.voxel
    nx, ny, nz = voxel.grid_size
    bands = band_grid(voxel, (nz, ny, nx))
    simulated = simulation_of(source) is not None
    fields = list(config.features.extra) + (["label"] if simulated else [])
    label_files = None if simulated else sorted((Path(source) / "labels").glob("*.label"))
    groups = frames_by_drive([source], None, fields, "given", set())
    acc = np.zeros((len(BANDS), 9 + len(GROUPS)))
    sweeps = 0
    for frames in groups.values():
        for t in range(0, len(frames), every):
            f = frames[t]
            truth = fused_truth(frames, t, voxel, 5, 2)
            pts = point_features(f, config.features)
            observed = voxel_hits(pts, voxel)
            grp = point_groups(f, label_files)
            r = np.hypot(f.points[:, 0], f.points[:, 1])
            o = observed.float()[None, None]
            near = {"all": dilate(observed),
                    "vertical": F.max_pool3d(o, (3, 1, 1), 1, (1, 0, 0))[0, 0] > 0,
                    "horizontal": F.max_pool3d(o, (1, 3, 3), 1, (0, 1, 1))[0, 0] > 0}
            near = {k: v & ~observed & truth.known for k, v in near.items()}
            for k, (_, lo, hi) in enumerate(BANDS):
                b = bands == k
                sel = (r >= lo) & (r < hi)
                acc[k, 0] += sel.sum()
                acc[k, 1] += int((observed & b).sum())
                acc[k, 2] += int((truth.occupied & truth.known & b).sum())
                for j, key in enumerate(("all", "vertical", "horizontal")):
                    acc[k, 3 + 2 * j] += int((near[key] & b).sum())
                    acc[k, 4 + 2 * j] += int((near[key] & b & truth.occupied).sum())
                for g in range(len(GROUPS)):
                    acc[k, 9 + g] += int((grp[sel] == g).sum())
            sweeps += 1
    out = []
    for k, (name, _, _) in enumerate(BANDS):
        a = acc[k]
        labelled = a[9:].sum()
        out.append({"band": name, "points": a[0] / max(sweeps, 1), "input_true": a[1] / max(a[2], 1),
                    "p_all": a[4] / max(a[3], 1), "p_vertical": a[6] / max(a[5], 1),
                    "p_horizontal": a[8] / max(a[7], 1),
                    "shares": (a[9:] / labelled) if labelled else None})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[77, 78, 100], help="simulated hdl64 drives")
    ap.add_argument("--every", type=int, default=3, help="use every k-th sweep of each drive")
    args = ap.parse_args()
    seqs = odometry_sequences()
    with tempfile.TemporaryDirectory() as tmp:
        sources = [(f"KITTI {d}", str(seqs / d)) for d in ("00", "01", "02", "03", "04")]
        sources += [(f"sim hdl64 seed {s}", str(write_simulated_bag(Path(tmp) / f"sim{s}", "hdl64", 10, seed=s,
                                                                      progress=False))) for s in args.seeds]
        rows = []
        for name, src in sources:
            for st in statistics(src, args.every):
                shares = (["-"] * len(GROUPS) if st["shares"] is None
                          else [f"{100 * v:.0f}" for v in st["shares"]])
                rows.append([name, st["band"], f"{st['points']:.0f}", f"{st['input_true']:.2f}",
                             f"{st['p_all']:.3f}", f"{st['p_vertical']:.3f}", f"{st['p_horizontal']:.3f}", *shares])
    print(table(["source", "band m", "points/sweep", "input/true", "P(occ|nbr)", "P(occ|vert nbr)",
                 "P(occ|horiz nbr)", *[f"% {g}" for g in GROUPS]], rows))


if __name__ == "__main__":
    main()
