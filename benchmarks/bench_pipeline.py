"""The node's pipeline stage by stage, occmae's against the reference, with OctoMap as the peer, on real scans.

    python benchmarks/bench_pipeline.py [--presets realtime realtime_fine kitti] [--repeats 5]
        [--dense-checkpoint CKPT] [--sparse-checkpoint CKPT] [--threads 2]

Per preset, on real 64-beam KITTI scans in an Ouster-like 48-byte layout with 10 % NaN rows (5.8 MB clouds):

- reference: spconv's encoder and the dense decoder (the paper's), occupancy read from the full grid;
- occmae: the gather-GEMM encoder (bfloat16 where the CPU has it) and the sparse decoder, occupancy read from
  its proposals;
- occmae with the dense decoder (not on kitti, whose dense grid takes seconds): the gather-GEMM encoder and the
  dense decoder with its BatchNorm folded (``FoldedDenseDecoder``), what the node runs for a dense checkpoint such
  as the bundled one;

each timed per stage (decode of the message, voxelize, encode, decode, occupancy, publish = building the ROS
messages of ~/occupancy, ~/occupancy_grid and ~/features) and in total, with the ratio reference / occmae. Then
the decoders alone (forward, and a training step: forward, loss and backward) and OctoMap (``pyoctomap``, its C++
core) inserting the same scans at the preset's voxel size, discretized, from a fresh tree, with occmae's node time
over OctoMap's. Checkpoints: ``--dense-checkpoint`` / ``--sparse-checkpoint`` for the weights (what the decoder
proposes, and so its cost, depends on them); without, untrained weights of the preset (stated in the output).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import REALDATA, ouster_like, processor, same_isa_as_the_kernels, table  # noqa: E402

from occmae_core.checkpoint import load_model  # noqa: E402
from occmae_core.config import preset  # noqa: E402
from occmae_core.model.losses import focal_loss  # noqa: E402
from occmae_core.model.occmae import OccupancyMAE  # noqa: E402
from occmae_core.online import OnlinePredictor  # noqa: E402
from occmae_core.pointcloud2 import decode, encode  # noqa: E402

STAGES = ("decode msg", "voxelize", "encode", "decode", "occupancy", "publish")


def ouster_clouds(scans: list[np.ndarray]) -> list:
    """Each scan as an Ouster-like 48-byte cloud with 10 % NaN rows (no return), as such drivers send them."""
    return [encode(ouster_like(s)) for s in scans]


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def pipeline(predictor: OnlinePredictor, msg, header, folded: bool = True) -> dict[str, float]:
    """One cloud through the node's steps, timed; what ``OccupancyNode._process`` does, stage by stage.
    ``folded``: the dense decoder as the node runs it (BatchNorm folded), else the module (the reference)."""
    from occmae_ros import messages

    model = predictor.model
    t = {}
    t0 = time.perf_counter()
    pts = decode(msg, ["x", "y", "z", "intensity"]).points
    pts[:, 3] /= 255.0 if pts[:, 3].max() > 1 else 1.0
    t["decode msg"] = _ms(t0)
    t0 = time.perf_counter()
    pts = predictor.in_range(pts)
    voxels = model.visible_voxels([torch.from_numpy(pts)], False, None, (0.0,))
    t["voxelize"] = _ms(t0)
    t0 = time.perf_counter()
    with torch.no_grad(), predictor._precision():  # the node's precision (bfloat16 autocast for the sparse decoder)
        enc, multi = model.encode(voxels, predictor.fast_encoder)
        t["encode"] = _ms(t0)
        t0 = time.perf_counter()
        if model.sparse:
            out = model.decode_sparse(enc, multi)
        else:
            out = model.decode(enc, multi, predictor.fast_decoder if folded else None)
        t["decode"] = _ms(t0)
    t0 = time.perf_counter()
    if model.sparse:
        xyz, p, grid, _ = predictor._sparse_occupancy(out, pts)
    else:
        xyz, p, grid, _ = predictor._occupancy(predictor._final_logits(out[0], pts))
    feats, fxyz = enc.features.numpy(), predictor._stride8_centres(enc.indices)
    t["occupancy"] = _ms(t0)
    t0 = time.perf_counter()
    messages.xyz_cloud(xyz, header, probability=p)
    messages.occupancy_grid(grid, predictor.grid_resolution, predictor.grid_origin, header)
    messages.feature_cloud(fxyz, feats, header)
    t["publish"] = _ms(t0)
    t["total"] = sum(t[s] for s in STAGES)
    t["published"] = len(xyz)
    return t


def decoder_times(model: OccupancyMAE, scans: list[np.ndarray], repeats: int) -> tuple[float, float]:
    """Median (forward, training step) ms of the decoder alone on masked training inputs."""
    fwd, step = [], []
    model.train()
    for r in range(repeats):
        pts = [torch.from_numpy(scans[r % len(scans)])]
        seen = model.visible_voxels(pts, True, torch.Generator().manual_seed(r))
        with torch.no_grad():
            enc, multi = model.encode(seen)
        enc = enc.replace_feature(enc.features.detach().requires_grad_())
        t0 = time.perf_counter()
        with torch.no_grad():
            model.decode_sparse(enc, multi) if model.sparse else model.decode(enc, multi)
        fwd.append(_ms(t0))
        t0 = time.perf_counter()
        if model.sparse:
            target = model.target_coords(pts)
            stages, _ = model.sparse_stages(enc, multi, target)
            loss = model.sparse_loss(stages, seen.coords.long())
        else:
            logits = model.decode(enc, multi)
            target = model.occupancy(pts)
            visible = model.dense(seen.coords, 1)
            loss = focal_loss(logits, target, 0.25, 2.0, model.supervision(visible, target & ~visible))
        loss.backward()
        model.zero_grad(set_to_none=True)
        step.append(_ms(t0))
        loss = logits = target = None
    model.eval()
    return float(np.median(fwd)), float(np.median(step))


def octomap_ms(scans: list[np.ndarray], resolution: float, max_range: float) -> float:
    import pyoctomap

    times = []
    for s in scans:
        xyz = np.ascontiguousarray(s[:, :3], dtype=np.float64)
        xyz = xyz[np.hypot(xyz[:, 0], xyz[:, 1]) <= max_range]
        tree = pyoctomap.OcTree(resolution)
        t0 = time.perf_counter()
        tree.insertPointCloud(xyz, np.zeros(3), discretize=True)
        times.append(_ms(t0))
    return float(np.median(times[1:] if len(times) > 1 else times))


def agreement(model: OccupancyMAE, scans: list[np.ndarray], threshold: float) -> list[list[str]]:
    """Per fast encoder type: the largest feature difference against spconv's encoder (share of the largest
    feature, every stride) and the share of published voxels that differ from the spconv-encoder node path."""
    from occmae_core.model.fast_encoder import FastEncoder

    reference = OnlinePredictor(model, threshold=threshold, max_range=200.0, encoder="spconv")
    rows = []
    for kind, dtype in (("float32", torch.float32), ("bfloat16", torch.bfloat16)):
        fast = FastEncoder(model.encoder, dtype)  # what the node builds: native kernels where they build
        predictor = OnlinePredictor(model, threshold=threshold, max_range=200.0, encoder=kind, fast_encoder=fast)
        err, changed, published = 0.0, 0, 0
        for scan in scans:
            voxels = model.voxelizer()([torch.from_numpy(scan)], training=False)
            with torch.no_grad():
                ref_out, ref_multi = model.encode(voxels)
            out, multi = fast(voxels.features, voxels.coords, 1)
            for a, b in [(ref_out, out)] + [(ref_multi[k], multi[k]) for k in ref_multi]:
                ka, kb = (voxel_order(t) for t in (a, b))
                err = max(err, float((a.features[ka] - b.features[kb]).abs().max() / a.features.abs().max()))
            want = {tuple(v) for v in np.round(reference.process(scan).occupied_xyz, 3).tolist()}
            got = {tuple(v) for v in np.round(predictor.process(scan).occupied_xyz, 3).tolist()}
            changed, published = changed + len(want ^ got), published + len(want)
        rows.append([f"{kind}, {fast.backend}", f"{err:.1e}",
                     f"{changed} of {published} ({changed / max(published, 1):.2%})"])
    return rows


def encoder_rows(name: str, model: OccupancyMAE, scans: list[np.ndarray], repeats: int, threads: int) -> list[list]:
    """The encoder alone, per implementation, on the first three scans: median ms, spconv's time over it, and its
    time over the float32 arithmetic floor (spconv's kernel-map pairs x 2 C_in C_out, at the matmul peak). The
    machine's speed drifts (by 1.3x within an hour, measured), so the floor is not measured once: each round times
    every implementation on one scan and then the matmul peak, and each ratio to the floor is the median over the
    rounds of that round's ratio."""
    from bench_model import encoder_gflop, matmul_peak_gflops

    from occmae_core.model import native
    from occmae_core.model.fast_encoder import FastEncoder, bf16_supported

    voxels = [model.voxelizer()([torch.from_numpy(s)], training=False) for s in scans[:3]]
    with torch.no_grad():
        gflop = float(np.median([encoder_gflop(model, model.encode(v)[0], len(v.coords)) for v in voxels]))
    impls = [("spconv float32 (reference)", model.encoder)]
    for backend in ("torch", "native"):
        for label, dtype in (("float32", torch.float32), ("bfloat16", torch.bfloat16)):
            if dtype == torch.bfloat16 and not bf16_supported():
                continue
            native_missing = native.library() is None or (dtype == torch.bfloat16 and not native.has_bf16())
            if backend == "native" and native_missing:
                continue
            title = "PyTorch gather-GEMM" if backend == "torch" else f"native kernels ({native.isa()})"
            impls.append((f"{title} {label}", FastEncoder(model.encoder, dtype, backend)))
    times: dict[str, list[float]] = {label: [] for label, _ in impls}
    floors: list[float] = []
    with torch.no_grad():
        for _, enc in impls:
            enc(voxels[0].features, voxels[0].coords, 1)
        for r in range(repeats * len(voxels)):
            v = voxels[r % len(voxels)]
            for label, enc in impls:
                t0 = time.perf_counter()
                enc(v.features, v.coords, 1)
                times[label].append(_ms(t0))
            floors.append(gflop / matmul_peak_gflops(threads, tries=2) * 1e3)
    ref = float(np.median(times[impls[0][0]]))
    rows = []
    for label, t in times.items():
        over = float(np.median([a / f for a, f in zip(t, floors)]))
        rows.append([name, label, f"{np.median(t):.1f}", f"{ref / np.median(t):.1f}x", f"{over:.2f}x"])
    floor = float(np.median(floors))
    return rows + [[name, f"float32 floor: {gflop:.2f} GFLOP at {gflop / floor * 1e3:.0f} GFLOP/s (median of "
                          f"{len(floors)} rounds)", f"{floor:.1f}", "", "1.00x"]]


def voxel_order(t) -> torch.Tensor:
    """The rows of a sparse tensor sorted by voxel (the two encoders list voxels in different orders)."""
    c = t.indices.long()
    nz, ny, nx = t.spatial_shape
    return torch.argsort(((c[:, 0] * nz + c[:, 1]) * ny + c[:, 2]) * nx + c[:, 3])


def model_for(name: str, kind: str, checkpoint: str | None) -> tuple[OccupancyMAE, str]:
    if checkpoint:
        model, _ = load_model(checkpoint)
        if model.config.decoder.kind != kind:
            sys.exit(f"{checkpoint} has the {model.config.decoder.kind} decoder; --{kind}-checkpoint needs {kind}")
        return model.eval(), checkpoint
    torch.manual_seed(0)
    return OccupancyMAE(preset(name).with_decoder(kind)).eval(), "untrained"


def main() -> None:
    from occmae_ros import messages

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["realtime", "realtime_fine", "kitti"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--dense-checkpoint", help="weights for the reference rows of the checkpoint's preset")
    ap.add_argument("--sparse-checkpoint", help="weights for occmae's rows of the checkpoint's preset")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    same_isa_as_the_kernels()
    torch.set_num_threads(args.threads)
    files = sorted((REALDATA / "kitti_sequence").glob("*.bin"))
    if not files:
        sys.exit(f"real KITTI scans not found under {REALDATA}/kitti_sequence (set OCCMAE_REALDATA)")
    scans = [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for f in files]
    clouds = ouster_clouds(scans)
    header = messages.header_of(0, "os_sensor")
    print(processor())
    print(f"{args.threads} threads; {len(scans)} real KITTI scans ({np.mean([len(s) for s in scans]):.0f} points), "
          f"Ouster-like 48-byte clouds of {np.mean([len(c.data) for c in clouds]) / 1e6:.1f} MB; median of "
          f"{args.repeats}; times in ms")
    stage_rows, decoder_rows, peer_rows, agree_rows, enc_rows = [], [], [], [], []
    for name in args.presets:
        cfg = preset(name)
        ck = {"dense": args.dense_checkpoint, "sparse": args.sparse_checkpoint}
        results, weights = {}, {}
        for kind, encoder in (("dense", "spconv"), ("sparse", "auto")):
            chosen = ck[kind] if ck[kind] and load_model(ck[kind])[0].config.name == name else None
            model, weights[kind] = model_for(name, kind, chosen)
            thr = model.config.train.node_threshold
            predictor = OnlinePredictor(model, threshold=thr, max_range=200.0, encoder=encoder)
            if kind == "dense" and name == "kitti":
                runs = [pipeline(predictor, clouds[0], header, False)]  # the dense decoder's grid: ~10 s a scan
            else:
                pipeline(predictor, clouds[0], header, False)
                runs = [pipeline(predictor, clouds[r % len(clouds)], header, False) for r in range(args.repeats)]
            results[kind] = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
            results[kind]["encoder"] = predictor.encoder_kind
            if kind == "dense" and name != "kitti":  # the node's path for this dense checkpoint
                node_path = OnlinePredictor(model, threshold=thr, max_range=200.0)
                pipeline(node_path, clouds[0], header)
                runs = [pipeline(node_path, clouds[r % len(clouds)], header) for r in range(args.repeats)]
                results["folded"] = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
                results["folded"]["encoder"] = node_path.encoder_kind
            reps = 1 if (kind == "dense" and name == "kitti") else args.repeats
            fwd, step = decoder_times(model, scans, reps)
            decoder_rows.append([name, kind, weights[kind], f"{fwd:.0f}", f"{step:.0f}"])
        ref, occ = results["dense"], results["sparse"]
        for label, r in (("reference (spconv + dense)", ref), (f"occmae ({occ['encoder']} + sparse)", occ)):
            stage_rows.append([name, label, *[f"{r[s]:.1f}" for s in STAGES], f"{r['total']:.0f}",
                               f"{r['published']:.0f}"])
        stage_rows.append([name, "ratio reference / occmae",
                           *[f"{ref[s] / max(occ[s], 1e-3):.1f}x" for s in STAGES],
                           f"{ref['total'] / occ['total']:.1f}x", ""])
        if "folded" in results:
            fo = results["folded"]
            stage_rows.append([name, f"occmae ({fo['encoder']} + dense, BatchNorm folded)",
                               *[f"{fo[s]:.1f}" for s in STAGES], f"{fo['total']:.0f}", f"{fo['published']:.0f}"])
            stage_rows.append([name, "ratio reference / occmae dense",
                               *[f"{ref[s] / max(fo[s], 1e-3):.1f}x" for s in STAGES],
                               f"{ref['total'] / fo['total']:.1f}x", ""])
        d, s = decoder_rows[-2], decoder_rows[-1]
        decoder_rows.append([name, "ratio dense / sparse", "", f"{float(d[3]) / float(s[3]):.1f}x",
                             f"{float(d[4]) / float(s[4]):.1f}x"])
        octo = octomap_ms(scans[:args.repeats + 1], cfg.voxel.voxel_size[0], 200.0)
        peer_rows.append([name, f"{cfg.voxel.voxel_size[0]:g}", f"{octo:.0f}", f"{occ['total']:.0f}",
                          f"{occ['total'] / octo:.2f}"])
        agree_rows += [[name, *r] for r in agreement(model, scans[:2], model.config.train.node_threshold)]
        enc_rows += encoder_rows(name, model, scans, args.repeats, args.threads)
        print(f"{name}: done (weights dense {weights['dense']}, sparse {weights['sparse']})", flush=True)
    print("\nthe node's pipeline per cloud, stage by stage")
    print(table(["preset", "pipeline", *STAGES, "total", "published voxels"], stage_rows))
    print("\nthe decoders alone: forward (inference) and training step (forward, loss, backward) on masked inputs")
    print(table(["preset", "decoder", "weights", "forward", "training step"], decoder_rows))
    print("\nthe peer: OctoMap inserting the same scans (discretized, fresh tree) at the preset's voxel size")
    print(table(["preset", "voxel m", "OctoMap insert", "occmae node pipeline", "occmae / OctoMap"], peer_rows))
    print("\nthe fast encoder against spconv's (sparse decoder's weights, 2 scans): largest feature difference over "
          "every stride, as a share of the largest feature; published voxels that differ from the spconv path")
    print(table(["preset", "encoder", "feature difference", "published voxels changed"], agree_rows))
    print("\nthe encoder alone, per implementation (sparse decoder's weights, 3 scans): ms, spconv's time over it, "
          "and its time over the float32 arithmetic floor")
    print(table(["preset", "encoder", "ms", "spconv / this", "over the floor"], enc_rows))


if __name__ == "__main__":
    main()
