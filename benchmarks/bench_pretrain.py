"""Pretraining throughput per preset on CPU (and GPU when present), against the data loader alone.

    python benchmarks/bench_pretrain.py [--presets realtime nuscenes] [--steps 6] [--batch-size 2] [--workers 0 2]

The sources are the 12 real KITTI scans (plus zero channels for presets that need elongation / time_lag, written
to a temporary folder that is deleted afterwards). "loader" is the FrameStream + DataLoader alone (decode,
feature selection, shuffle, augmentation); "train" is a full optimisation step. The loader must not be what
limits training: its rate should be well above the training rate.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REALDATA, table  # noqa: E402

from occmae_core.config import preset  # noqa: E402
from occmae_core.model.occmae import OccupancyMAE  # noqa: E402
from occmae_core.train.dataset import FrameStream, collate  # noqa: E402
from occmae_core.train.loop import make_optimizer  # noqa: E402


def scans_folder(tmp: Path, extra: int) -> Path:
    """Real scans as .pcd.bin (x, y, z, intensity, zeros...) when a preset needs a fifth channel."""
    files = sorted((REALDATA / "kitti_object").glob("*.bin")) + sorted((REALDATA / "kitti_sequence").glob("*.bin"))
    if extra == 0:
        return REALDATA / "kitti_object"  # 6 scans; the sequence folder is read as well below
    out = tmp / f"extra{extra}"
    out.mkdir(exist_ok=True)
    for i, f in enumerate(files):
        s = np.fromfile(f, dtype=np.float32).reshape(-1, 4)
        np.concatenate([s, np.zeros((len(s), 1), np.float32)], axis=1).tofile(out / f"{i:06d}.pcd.bin")
    return out


def loader_fps(sources, cfg, batch: int, workers: int, frames: int) -> float:
    stream = FrameStream(sources, cfg, shuffle_buffer=4, limit=frames)
    t = time.perf_counter()
    n = sum(len(b) for b in DataLoader(stream, batch_size=batch, collate_fn=collate, num_workers=workers))
    return n / (time.perf_counter() - t)


def train_fps(sources, cfg, batch: int, steps: int, device: torch.device) -> float:
    torch.manual_seed(0)
    model = OccupancyMAE(cfg).to(device).train()
    opt, sched = make_optimizer(model, cfg, steps + 1)
    stream = FrameStream(sources, cfg, shuffle_buffer=4)
    it = iter(DataLoader(stream, batch_size=batch, collate_fn=collate))
    times = []
    for step in range(steps + 1):
        try:
            samples = next(it)
        except StopIteration:
            it = iter(DataLoader(stream, batch_size=batch, collate_fn=collate))
            samples = next(it)
        t = time.perf_counter()
        out = model([s.points.to(device) for s in samples], torch.Generator().manual_seed(step))
        opt.zero_grad()
        out.loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
        opt.step()
        sched.step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        if step:  # the first step pays one-off set-up
            times.append(time.perf_counter() - t)
    return batch / float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["realtime", "nuscenes"])
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if not (REALDATA / "kitti_object").exists():
        sys.exit(f"real KITTI scans not found under {REALDATA} (set OCCMAE_REALDATA)")
    torch.set_num_threads(args.threads)
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.presets:
            cfg = preset(name)
            extra = cfg.features.num_features - 4
            folder = scans_folder(Path(tmp), extra)
            sources = [str(folder)] if extra else [str(folder), str(REALDATA / "kitti_sequence")]
            if extra:  # the model reads the fifth channel under the preset's name
                cfg = cfg.merged({"features": {"extra": ["intensity", "ring"]}})
            for dev in devices:
                fps = train_fps(sources, cfg, args.batch_size, args.steps, dev)
                loads = [loader_fps(sources, cfg, args.batch_size, w, 12) for w in args.workers]
                rows.append([name, str(dev), f"{fps:.2f}"] + [f"{x:.1f} ({x / fps:.0f}x)" for x in loads])
    print(f"{args.threads} CPU threads, batch {args.batch_size}, frames per second (median step after the first)")
    print(table(["preset", "device", "train frames/s"] + [f"loader alone, {w} workers" for w in args.workers], rows))


if __name__ == "__main__":
    main()
