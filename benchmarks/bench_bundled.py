"""Candidates for the bundled checkpoint on held-out real drives, on both judges, beside the input.

    python benchmarks/bench_bundled.py --checkpoint LABEL=PATH [--checkpoint LABEL=PATH ...]
        [--drives 02 04] [--json FILE] [--png FILE] [--previous FILE]

For every checkpoint and every drive (KITTI odometry 02 and 04 by default: no training or choice saw them):

- the ±5-sweeps judge (``occmae eval --online``): known-space IoU of the node's output, overall and per range
  band, beside the input cloud's voxels;
- the next-5-sweeps judge (``occmae eval --map``): IoU of the node's single-cloud output, of the local map fused
  from it and of the input, against what the next half second reveals; OctoMap fusing the raw clouds once (it
  does not depend on the checkpoint).

Then the issue's targets per drive: the output beats the input by at least 0.05 overall (±5 sweeps), the
single cloud beats the input on the next-5-sweeps judge, the map beats OctoMap by 0.05 and the single cloud.
Labels sharing a prefix before ``#`` (``10x#100``, ``10x#101``) are seeds of one recipe: their spread (max - min)
per figure is printed too. The PNG plots held-out IoU against the sweeps each checkpoint was trained on (the
online stage's kept frames, read from the checkpoint).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import odometry_sequences, table  # noqa: E402

import torch  # noqa: E402

from occmae_core.evaluation.local_map import evaluate_map  # noqa: E402
from occmae_core.evaluation.online import evaluate_online  # noqa: E402

BANDS = ("0-30", "30-50", "50-inf")


def sweeps_trained(path: str) -> int:
    """Frames the checkpoint's online stage trained on (its drives' near-duplicates left out)."""
    online = torch.load(path, map_location="cpu", weights_only=True).get("online") or {}
    return int(online.get("frames", 0))


def judge(path: str, drive: Path, octomap: bool) -> dict:
    on = evaluate_online(path, [str(drive)], progress=False)
    mp = evaluate_map(path, [str(drive)], progress=False, octomap=octomap)
    return {"iou": on["model"]["overall"]["iou"], "input": on["input"]["overall"]["iou"],
            "bands": {b: on["model"]["bands"][b]["iou"] for b in BANDS},
            "input_bands": {b: on["input"]["bands"][b]["iou"] for b in BANDS},
            "threshold": on["threshold"],
            "next5": {k: (mp[k]["iou"] if mp[k] else None) for k in ("single", "map", "octomap", "input")}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", action="append", required=True, metavar="LABEL=PATH",
                    help="a checkpoint to judge (repeat); LABEL#SEED groups seeds of one recipe")
    ap.add_argument("--drives", nargs="+", default=["02", "04"], help="KITTI odometry drives (held out)")
    ap.add_argument("--json", help="write every figure to this JSON file")
    ap.add_argument("--png", help="write held-out IoU against sweeps trained to this PNG")
    ap.add_argument("--previous", help="a --json file of an earlier run of this script (the same judging code): its "
                    "checkpoints join the table, the spreads and the picture without being judged again, and its "
                    "OctoMap figures are reused")
    args = ap.parse_args()
    seqs = odometry_sequences()
    runs = json.loads(Path(args.previous).read_text()) if args.previous else {}
    octomap: dict[str, float] = {d: r["next5"]["octomap"] for run in runs.values() for d, r in run["drives"].items()}
    for spec in args.checkpoint:
        label, _, path = spec.partition("=")
        if not path or not Path(path).is_file():
            sys.exit(f"--checkpoint {spec}: give LABEL=PATH of an existing checkpoint file")
        runs[label] = {"path": path, "sweeps": sweeps_trained(path), "drives": {}}
        for d in args.drives:
            res = judge(path, seqs / d, octomap=d not in octomap)
            octomap.setdefault(d, res["next5"]["octomap"])
            res["next5"]["octomap"] = octomap[d]
            runs[label]["drives"][d] = res
            print(f"{label} on {d}: IoU {res['iou']:.4f} (input {res['input']:.4f}); next 5 sweeps: single "
                  f"{res['next5']['single']:.4f}, map {res['next5']['map']:.4f}, input {res['next5']['input']:.4f}",
                  flush=True)
    rows = []
    for label, run in runs.items():
        for d, r in run["drives"].items():
            n5 = r["next5"]
            met = [r["iou"] - r["input"] >= 0.05, n5["single"] > n5["input"],
                   n5["map"] - n5["octomap"] >= 0.05 and n5["map"] > n5["single"]]
            rows.append([label, run["sweeps"], d, f"{r['iou']:.4f} / {r['input']:.4f}", f"{r['iou'] - r['input']:+.4f}",
                         *(f"{r['bands'][b]:.4f} / {r['input_bands'][b]:.4f}" for b in BANDS),
                         f"{n5['single']:.4f} / {n5['input']:.4f}", f"{n5['map']:.4f} / {n5['octomap']:.4f}",
                         " ".join("yes" if m else "NO" for m in met)])
    print()
    print(table(["checkpoint", "sweeps", "drive", "IoU +-5 (model / input)", "margin", "0-30 m", "30-50 m", "> 50 m",
                 "next 5: single / input", "map / OctoMap", "+0.05, single, map"], rows))
    groups: dict[str, list[str]] = {}
    for label in runs:
        groups.setdefault(label.split("#")[0], []).append(label)
    for name, labels in groups.items():
        if len(labels) < 2:
            continue
        for d in args.drives:
            vals = {"IoU": [runs[x]["drives"][d]["iou"] for x in labels],
                    "> 50 m": [runs[x]["drives"][d]["bands"]["50-inf"] for x in labels],
                    "single (next 5)": [runs[x]["drives"][d]["next5"]["single"] for x in labels]}
            print(f"{name}, {len(labels)} seeds, drive {d}: " + ", ".join(
                f"{k} {min(v):.4f}..{max(v):.4f} (spread {max(v) - min(v):.4f})" for k, v in vals.items()))
    if args.json:
        Path(args.json).write_text(json.dumps(runs, indent=1))
    if args.png:
        plot(runs, args.drives, args.png)


def plot(runs: dict, drives: list[str], path: str) -> None:
    """Held-out IoU against sweeps trained, both judges; a seed group (``LABEL#SEED``) as its median with the
    range of its seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    groups: dict[str, list[dict]] = {}
    for label, run in runs.items():
        groups.setdefault(label.split("#")[0], []).append(run)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharex=True)
    for ax, (key, title) in zip(axes, (("iou", "+-5 sweeps, known space"), ("single", "next 5 sweeps"))):
        pick = (lambda r, d: r["drives"][d]["iou"]) if key == "iou" else (lambda r, d: r["drives"][d]["next5"]["single"])
        for d, marker in zip(drives, "os^v"):
            rows = sorted((float(np.median([r["sweeps"] for r in g])), [pick(r, d) for r in g]) for g in groups.values())
            x = [r[0] for r in rows]
            mid = np.array([np.median(v) for _, v in rows])
            err = np.array([[m - min(v), max(v) - m] for m, (_, v) in zip(mid, rows)]).T
            line = ax.errorbar(x, mid, yerr=err, marker=marker, capsize=4, label=f"output, drive {d} (median, seeds' range)")
            color = line[0].get_color()
            base = next(iter(runs.values()))["drives"][d]
            ax.axhline(base["input"] if key == "iou" else base["next5"]["input"], ls="--", lw=1, color=color,
                       label=f"input, drive {d}")
            if key == "iou":
                ax.axhline(base["input"] + 0.05, ls=":", lw=1, color=color, label=f"target (input + 0.05), {d}")
        ax.set_xscale("log")
        ticks = sorted({float(np.median([r["sweeps"] for r in g])) for g in groups.values()})
        ax.set_xticks(ticks, [f"{n:,.0f}" for n in ticks])
        ax.minorticks_off()
        ax.set_xlabel("simulated sweeps trained (both stages, near-duplicates left out)")
        ax.set_ylabel("IoU on held-out KITTI drives")
        ax.set_title(title)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
