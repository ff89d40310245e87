"""Label efficiency: 3D semantic segmentation fine-tuned from the Occupancy-MAE backbone against from scratch, on
real SemanticKITTI labels, the paper's label-efficiency figure in miniature.

    python benchmarks/bench_label_efficiency.py [--pretrain-epochs 3] [--steps 50] [--frames 1 2 5 30]
                                                [--seeds 0 1 2] [--out label_efficiency.png]

1. Pretraining, occmae's recipe of bench_completion (realtime preset, defaults, batch 1) on 36 unlabelled real
   scans: the 6 KITTI object scans and the scans of odometry drives 00, 01, 02 (their labels unused); with
   ``--sim-sweeps N`` also on N simulated sweeps of each of four sensors. ``--pretrained CKPT`` skips this step.
2. Fine-tuning (`occmae segment train`'s code) on the first 1, 2, 5 and all 30 labelled scans of drives 00, 01,
   02, from the pretrained encoder and from a random one, with the same budget and schedule (``--steps``
   optimizer steps, batch 1, AdamW one-cycle 3e-3) and seeds ``--seeds``. The pretrained encoder's own options
   (``--backbone-lr-scale``, ``--keep-bn-stats``, ``--probe-steps``, ``--recalibrate-passes``) leave scratch,
   which trains every layer at the full rate, as it is.
3. Evaluation (`occmae segment eval`'s code) on drives 03 and 04, which neither pretraining nor fine-tuning saw:
   per-point mIoU over the classes present there, mean and spread (min-max) over the seeds. To choose a recipe
   without looking at them, validate first: ``--fine-tune-drives 00 01 --held-out-drives 02``.
   ``--pretrain-on-held-out`` adds the scored drives' scans, unlabelled, to pretraining: the transductive case of
   a team that pretrains on all its recordings (not the held-out protocol; the output says so).
4. The frozen-backbone probe: decoder and classifier trained on all 30 scans on a frozen backbone, pretrained
   against random: what the node's published features alone hold.
The table is printed and the curve (mIoU against labelled scans) drawn to ``--out``. Everything stays in a
temporary folder (KITTI licence). About 20 minutes on 2 cores with the defaults; the run
(``--sim-sweeps 40 --pretrain-epochs 6 --steps 200 --probe-steps 100 --backbone-lr-scale 0.1 --keep-bn-stats
--recalibrate-passes 8``) about 50; the run (``--sim-sweeps 40 --pretrain-epochs 6 --steps 200 --frames 1 2
5 15 30 --recalibrate-passes 8``) 58. ``--jobs 2`` runs two fine-tunings at once, each on one core: about 1.4x
sooner on 2 cores.
"""
from __future__ import annotations

import argparse
import logging
import multiprocessing
import os
import sys
import tempfile
import textwrap
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REALDATA, table  # noqa: E402

from occmae_core.checkpoint import load_checkpoint  # noqa: E402
from occmae_core.config import preset  # noqa: E402
from occmae_core.evaluation.segment import evaluate_segmentation  # noqa: E402
from occmae_core.simulate import write_simulated_bag  # noqa: E402
from occmae_core.train.loop import PretrainOptions, pretrain  # noqa: E402
from occmae_core.train.segment import train_segmentation  # noqa: E402

FINE_TUNE, HELD_OUT = ("00", "01", "02"), ("03", "04")
SIM_SENSORS = ("vlp16", "hdl32", "hdl64", "os1-128")


def curve_png(frames: list[int], results: dict[str, dict[int, list[float]]], path: Path, title: str,
              held_out: list[str]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for name, color in (("pretrained", "tab:blue"), ("scratch", "tab:orange")):
        m = np.array([np.mean(results[name][n]) for n in frames]) * 100
        lo = np.array([np.min(results[name][n]) for n in frames]) * 100
        hi = np.array([np.max(results[name][n]) for n in frames]) * 100
        ax.plot(frames, m, marker="o", color=color, label=f"{name} (mean of seeds)")
        ax.fill_between(frames, lo, hi, color=color, alpha=0.2, label=f"{name} (min-max of seeds)")
    ax.set_xscale("log")
    ax.set_xticks(frames)
    ax.set_xticklabels([str(n) for n in frames])
    ax.set_xlabel("labelled scans used for fine-tuning")
    ax.set_ylabel(f"mIoU (%) on held-out drives {', '.join(held_out)}")
    ax.set_title(textwrap.fill(title, 90), fontsize=8)  # the whole title, within the figure
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def check_held_out(ckpt: Path, held: list[str]) -> dict:
    """The checkpoint ``ckpt``; exits when it was pretrained on a held-out drive (a source that is, holds or lies in
    one)."""
    loaded = load_checkpoint(ckpt)
    drives = [Path(d).resolve() for d in held]
    for source in loaded.get("sources") or []:
        s = Path(source).resolve()
        for h in drives:
            if s == h or s in h.parents or h in s.parents:
                sys.exit(f"--pretrained {ckpt}: it was pretrained on {source}, which holds held-out drive {h.name}")
    return loaded


def fine_tune_and_score(job: dict, tune: list[str], held: list[str]) -> tuple[dict, dict]:
    """(``job``, ``occmae segment eval``'s result) of one fine-tuning run: ``job`` holds ``train_segmentation``'s
    keyword arguments, its output folder as ``run`` and a ``tag`` naming its table cell."""
    kwargs = {k: v for k, v in job.items() if k not in ("tag", "run")}
    final = train_segmentation(tune, job["run"], progress=False, **kwargs)
    return job, evaluate_segmentation(str(final), held, progress=False)


def _worker_threads(threads: int) -> None:
    torch.set_num_threads(threads)


def run_jobs(jobs: list[dict], tune: list[str], held: list[str], workers: int) -> Iterator[tuple[dict, dict]]:
    """Each job's (job, result) as it finishes: in order in this process, or over ``workers`` processes that
    share the cores (each run is batch 1 and small: on 2 cores two single-threaded runs at once finish about 1.4x
    sooner than one after the other with two threads)."""
    if workers <= 1:
        for job in jobs:
            yield fine_tune_and_score(job, tune, held)
        return
    threads = max(1, (os.cpu_count() or 1) // workers)
    # spawn: a forked child of a process whose OpenMP pool is running can hang in it
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_threads,
                             initargs=(threads,)) as pool:
        for done in as_completed([pool.submit(fine_tune_and_score, job, tune, held) for job in jobs]):
            yield done.result()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pretrain-epochs", type=int, default=3)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--frames", type=int, nargs="+", default=[1, 2, 5, 30])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--backbone-lr-scale", type=float, default=1.0, help="the pretrained encoder's learning rate "
                    "as a multiple of the decoder's (scratch always trains its encoder at the full rate)")
    ap.add_argument("--out", default="label_efficiency.png")
    ap.add_argument("--keep-bn-stats", action="store_true", help="fine-tune the pretrained encoder with its BatchNorm "
                    "statistics kept (scratch runs train theirs)")
    ap.add_argument("--probe-steps", type=int, default=0, help="fine-tune the pretrained encoder only after this many "
                    "steps of training the head alone on it (probe, then fine-tune; scratch trains everything)")
    ap.add_argument("--recalibrate-passes", type=int, default=0, help="re-estimate the pretrained encoder's "
                    "BatchNorm statistics on this many augmented passes over the labelled scans before fine-tuning "
                    "(its pretraining statistics describe masked input)")
    ap.add_argument("--sim-sweeps", type=int, default=0, help="also pretrain on simulated drives: this many sweeps "
                    "from each of four sensors (vlp16, hdl32, hdl64, os1-128), written to the temporary folder")
    ap.add_argument("--pretrained", help="an occmae pretraining checkpoint to use instead of pretraining here; refused "
                    "when its recorded sources include a held-out drive")
    ap.add_argument("--fine-tune-drives", nargs="+", default=list(FINE_TUNE), help="drives whose labels fine-tune "
                    "(and whose scans, unlabelled, pretrain)")
    ap.add_argument("--held-out-drives", nargs="+", default=list(HELD_OUT), help="drives scored, seen by neither "
                    "stage (give a validation drive here, and the rest to --fine-tune-drives, to choose a recipe "
                    "without looking at the test drives)")
    ap.add_argument("--pretrain-on-held-out", action="store_true", help="also pretrain on the held-out drives' scans, "
                    "unlabelled (transductive: a team pretraining on all its own recordings, then scoring where it "
                    "drives; the labels there still only score). Not the issue's protocol: say so when reporting")
    ap.add_argument("--jobs", type=int, default=1, help="fine-tuning runs at once, in as many processes sharing the "
                    "cores (2 on a 2-core machine: about 1.4x sooner)")
    ap.add_argument("--probe-only", action="store_true", help="only the frozen-backbone probe (pretrained against "
                    "random features), on the largest of --frames: no fine-tuning curve, no PNG")
    args = ap.parse_args()
    if set(args.fine_tune_drives) & set(args.held_out_drives):
        sys.exit(f"--held-out-drives {' '.join(args.held_out_drives)}: also given to --fine-tune-drives")
    seqs = REALDATA / "kitti_odometry" / "sequences"
    if not seqs.is_dir():
        sys.exit(f"the SemanticKITTI drives are not under {seqs} (set OCCMAE_REALDATA)")
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(2)
    tune = [str(seqs / d) for d in args.fine_tune_drives]
    held = [str(seqs / d) for d in args.held_out_drives]
    for d in tune + held:
        if not Path(d, "labels").is_dir():
            sys.exit(f"{d}: no SemanticKITTI drive with labels/ there")
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if args.pretrained:
            ckpt = Path(args.pretrained)
            loaded = load_checkpoint(ckpt) if args.pretrain_on_held_out else check_held_out(ckpt, held)
            print(f"pretrained: {ckpt} ({loaded.get('epoch')} epochs)")
        else:
            objects = [str(p) for p in sorted((REALDATA / "kitti_object").glob("*.bin"))]
            drives = args.fine_tune_drives + (args.held_out_drives if args.pretrain_on_held_out else [])
            unlabelled = objects + [str(seqs / d) for d in drives]
            sim = [str(write_simulated_bag(tmp / f"sim_{sensor}", sensor, args.sim_sweeps, seed=200 + i,
                                           progress=False))
                   for i, sensor in enumerate(SIM_SENSORS)] if args.sim_sweeps else []
            ckpt = pretrain(preset("realtime"), PretrainOptions(sim + unlabelled, tmp / "pretrain",
                                                                epochs=args.pretrain_epochs, batch_size=1,
                                                                progress=False))
            print(f"pretrained on {len(objects)} object scans and drives {', '.join(drives)}"
                  f"{f', and {len(sim)} x {args.sim_sweeps} simulated sweeps' if sim else ''} "
                  f"({args.pretrain_epochs} epochs) in {time.time() - t0:.0f} s")
        results: dict[str, dict[int, list[float]]] = {"pretrained": {}, "scratch": {}}
        probe: dict[str, list[float]] = {"pretrained": [], "random": []}
        jobs = []
        for n in ([] if args.probe_only else args.frames):
            for name, init in (("pretrained", str(ckpt)), ("scratch", "scratch")):
                mine = name == "pretrained"  # the pretrained encoder's own options; scratch trains as it is
                jobs += [dict(tag=(name, n), run=str(tmp / f"{name}_{n}_{seed}"), init=init, seed=seed, frames=n,
                              steps=args.steps, backbone_lr_scale=args.backbone_lr_scale if mine else 1.0,
                              keep_bn_stats=args.keep_bn_stats and mine,
                              probe_steps=args.probe_steps if mine else 0,
                              recalibrate_passes=args.recalibrate_passes if mine else 0) for seed in args.seeds]
        for name, init in (("pretrained", str(ckpt)), ("random", "scratch")):
            jobs += [dict(tag=("probe", name), run=str(tmp / f"probe_{name}_{seed}"), init=init, seed=seed,
                          frames=max(args.frames), steps=args.steps, freeze=True) for seed in args.seeds]
        for job, r in run_jobs(jobs, tune, held, args.jobs):
            kind, key = job["tag"]
            if kind == "probe":
                probe[key].append(r["miou"])
                print(f"  probe {key:10s} seed {job['seed']}: mIoU {r['miou']:.3f}  ({time.time() - t0:.0f} s)",
                      flush=True)
            else:
                results[kind].setdefault(key, []).append(r["miou"])
                print(f"  {kind:10s} {key:3d} scans seed {job['seed']}: mIoU {r['miou']:.3f} accuracy "
                      f"{r['accuracy']:.3f}  ({time.time() - t0:.0f} s)", flush=True)
        absent = r["absent"]

    def cell(v: list[float]) -> str:
        return f"{100 * np.mean(v):.1f} ({100 * np.min(v):.1f}-{100 * np.max(v):.1f})"

    probe_rows = [["pretrained features", cell(probe["pretrained"])], ["random features", cell(probe["random"])]]
    if args.probe_only:
        print(f"\nfrozen-backbone probe on all {max(args.frames)} scans, {args.steps} steps, seeds {args.seeds}; "
              f"mIoU (%) on held-out drives {', '.join(args.held_out_drives)}; classes absent there, left out: "
              f"{', '.join(absent)}")
        print(table(["frozen-backbone probe", "mIoU mean (min-max)"], probe_rows))
        ahead = min(probe["pretrained"]) > max(probe["random"])
        print(f"pretrained - random: {100 * (np.mean(probe['pretrained']) - np.mean(probe['random'])):+.1f}; "
              f"beyond the spread: {'yes' if ahead else 'no'}  ({time.time() - t0:.0f} s)")
        return
    rows = []
    for n in args.frames:
        p, s = results["pretrained"][n], results["scratch"][n]
        gap = 100 * (np.mean(p) - np.mean(s))
        beyond = "yes" if min(p) > max(s) else "no"
        rows.append([n, cell(p), cell(s), f"{gap:+.1f}", beyond])
    print(f"\nmIoU (%) on held-out drives {', '.join(args.held_out_drives)}, {args.steps} steps, seeds {args.seeds}, "
          f"pretrained encoder at {args.backbone_lr_scale:g}x the learning rate"
          f"{', its BatchNorm statistics kept' if args.keep_bn_stats else ''}"
          f"{f', after {args.probe_steps} steps of the head alone' if args.probe_steps else ''}"
          f"{f', its statistics re-estimated ({args.recalibrate_passes} passes)' if args.recalibrate_passes else ''}"
          f"{'; TRANSDUCTIVE: pretrained on the held-out scans too, unlabelled' if args.pretrain_on_held_out else ''}"
          "; "
          f"classes absent there, left out: {', '.join(absent)}")
    print(table(["labelled scans", "pretrained mean (min-max)", "scratch mean (min-max)", "pretrained - scratch",
                 "beyond the spread"], rows))
    full = np.mean(results["scratch"][max(args.frames)])
    reach = [n for n in args.frames if np.mean(results["pretrained"][n]) >= full]
    print(f"scratch with all {max(args.frames)} scans: {100 * full:.1f}; the pretrained curve reaches it with "
          f"{reach[0] if reach else 'none'} of them")
    print(table(["frozen-backbone probe (all scans)", "mIoU mean (min-max)"], probe_rows))
    title = (f"SemanticKITTI miniature: fine-tuned on drives {', '.join(args.fine_tune_drives)}, scored on "
             f"{', '.join(args.held_out_drives)} ({args.steps} steps, {len(args.seeds)} seeds)"
             + (", transductive pretraining" if args.pretrain_on_held_out else ""))
    out = curve_png(args.frames, results, Path(args.out), title, args.held_out_drives)
    print(f"curve: {out}  ({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()
