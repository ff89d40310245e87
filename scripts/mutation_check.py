#!/usr/bin/env python3
"""Mutation check: one small deliberate bug at a time in a scratch copy of the project, then the tests that
should catch it. Prints a table (caught or survived) and the catch rate.

    .venv/bin/python scripts/mutation_check.py            # every mutation
    .venv/bin/python scripts/mutation_check.py -k slerp   # those whose name contains "slerp" (-k again: or)

Each mutation replaces one exact snippet of one file (it must occur exactly once, or the script says so). The
scratch copy is imported ahead of the editable install through PYTHONPATH, in the tests and in the processes
they start. The named tests run first on the unmutated copy: a mutation only counts as caught when those tests
pass without it and fail with it. A run that outlasts ``--timeout`` (a machine loaded by another job slows the
suite) decides nothing: it runs once more with twice the time, and if that too runs out the mutation is
reported undecided, neither caught nor survived.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutation:
    name: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]
    #: a processor flag (/proc/cpuinfo) without which the mutated code never runs (the AVX-512 kernels): such a
    #: mutation is reported "not run here" and left out of the count
    needs: str = ""


M = Mutation
ENCODER = ("tests/test_model.py::test_encoder_layers_are_openpcdets_stride_padding_and_stage_shapes",
           "tests/test_model.py::test_encoder_state_dict_matches_openpcdet")
MASKING = ("tests/test_model.py::test_masking_bands_use_horizontal_not_3d_distance", "tests/test_model.py::test_samples_are_masked_independently",
           "tests/test_model.py::test_bands_are_metres_from_the_sensor_whatever_the_grid_origin")
FOCAL = ("tests/test_model.py::test_focal_loss_equals_its_formula_by_hand", "tests/test_model.py::test_focal_loss_at_gamma_zero_is_weighted_bce_and_stable",
         "tests/test_model.py::test_focal_loss_counts_only_the_positives_the_weight_keeps")
VOXELS = ("tests/test_model.py::test_voxelizer_equals_the_slow_reference_on_real_scans",
          "tests/test_model.py::test_occupancy_target_is_never_truncated_by_the_cap")
SHORTCUT = ("tests/test_model.py::test_shortcut_is_a_per_band_3x3x3_filter_on_the_dilated_visible_voxels",
            "tests/test_model.py::test_untrained_model_scores_a_voxel_by_its_visible_neighbours")
FAST = ("tests/test_fast_encoder.py",)
SPARSE = ("tests/test_sparse_decoder.py",)
NATIVE = ("tests/test_native_builds.py", "tests/test_fast_encoder.py")
LOCAL_MAP = ("tests/test_local_map.py",)
PACE = ("tests/test_pace.py",)
DOCS = ("tests/test_docs.py",)
MUTATIONS = [
    # --- poses and multi-frame targets
    M("fused target: rotation not transposed", "occmae_core/train/dataset.py",
      "parts.append(f.xyz.astype(np.float64) @ m[:3, :3].T + m[:3, 3])",
      "parts.append(f.xyz.astype(np.float64) @ m[:3, :3] + m[:3, 3])", ("tests/test_poses.py",)),
    M("fused target: pose @ inv instead of inv @ pose", "occmae_core/train/dataset.py",
      "m = inv @ f.pose", "m = f.pose @ inv", ("tests/test_poses.py",)),
    M("kitti poses without Tr", "occmae_core/sources/kitti.py",
      "inv_tr @ _homogeneous(p) @ tr for p in cam", "_homogeneous(p) for p in cam", ("tests/test_poses.py",)),
    M("kitti poses: Tr and inv(Tr) swapped", "occmae_core/sources/kitti.py",
      "inv_tr @ _homogeneous(p) @ tr for p in cam", "tr @ _homogeneous(p) @ inv_tr for p in cam",
      ("tests/test_poses.py",)),
    M("slerp arguments swapped", "occmae_core/sources/poses.py",
      "pose_matrix(trans, slerp(self.rotations[a], self.rotations[b], u))",
      "pose_matrix(trans, slerp(self.rotations[b], self.rotations[a], u))", ("tests/test_poses.py",)),
    M("slerp weights swapped", "occmae_core/sources/poses.py",
      "(np.sin((1 - u) * theta) * q0 + np.sin(u * theta) * q1)", "(np.sin(u * theta) * q0 + np.sin((1 - u) * theta) * q1)",
      ("tests/test_poses.py",)),
    M("translation interpolated backwards", "occmae_core/sources/poses.py",
      "trans = (1 - u) * self.translations[a] + u * self.translations[b]",
      "trans = u * self.translations[a] + (1 - u) * self.translations[b]", ("tests/test_poses.py",)),
    M("static transform never replaced by dynamic ones", "occmae_core/sources/poses.py",
      "if edge is None or edge.static != static:", "if edge is None:", ("tests/test_poses.py",)),
    M("parent change drops history", "occmae_core/sources/poses.py",
      "        if self.parents[a] != self.parents[b]:\n            return self.parents[a],",
      "        if self.parents[a] != self.parents[b]:\n            return self.parents[b],", ("tests/test_poses.py",)),
    # --- where outputs land
    M("BEV grid transposed", "occmae_core/online.py",
      "grid = np.round(torch.sigmoid(logits[z0:z1].amax(dim=0)).numpy() * 100.0)",
      "grid = np.round(torch.sigmoid(logits[z0:z1].amax(dim=0)).numpy().T * 100.0)",
      ("tests/test_ros_node.py::test_outputs_land_where_the_walls_are_in_metres",)),
    M("voxel centres at the corner", "occmae_core/voxelize.py",
      "return (zyx.flip(1) + 0.5) * vs + lo", "return zyx.flip(1) * vs + lo",
      ("tests/test_ros_node.py::test_outputs_land_where_the_walls_are_in_metres",)),
    M("grid origin at the centre of cell (0, 0)", "occmae_core/online.py",
      "return float(r[0]), float(r[1])", "return float(r[0]) + 0.2, float(r[1]) + 0.2",
      ("tests/test_ros_node.py::test_outputs_land_where_the_walls_are_in_metres",)),
    M("input voxels not kept online", "occmae_core/online.py",
      "flat[self._keys(seen)] = OBSERVED_LOGIT", "pass",
      ("tests/test_ros_node.py::test_outputs_land_where_the_walls_are_in_metres",)),
    M("empty cloud reaches spconv", "occmae_core/model/occmae.py", "        if len(near.coords) == 0:", "        if False:",
      ("tests/test_model.py::test_predict_and_the_online_path_on_an_empty_or_out_of_range_cloud",
       "tests/test_ros_node.py::test_an_empty_cloud_gets_empty_outputs")),
    M("output header not the input's", "occmae_ros/occupancy_node.py",
      "        header = messages.header_of(msg.header.stamp, msg.header.frame_id)\n",
      "        header = messages.header_of(0, msg.header.frame_id)\n",
      ("tests/test_ros_node.py::test_outputs_land_where_the_walls_are_in_metres",)),
    # --- evaluation
    M("visible voxels scored too", "occmae_core/evaluation/masked.py", "        cand = ~c.visible\n",
      "        cand = torch.ones_like(c.visible)\n", ("tests/test_evaluate.py",)),
    M("range-band labels reversed", "occmae_core/evaluation/masked.py", "for k, (name, _, _) in enumerate(BANDS):",
      "for k, (name, _, _) in enumerate(BANDS[::-1]):", ("tests/test_evaluate.py",)),
    M("band grid from cell corners", "occmae_core/evaluation/masked.py",
      "x = (torch.arange(nx) + 0.5) * config.voxel_size[0]", "x = torch.arange(nx) * config.voxel_size[0]",
      ("tests/test_evaluate.py",)),
    M("F1 threshold inclusive edge", "occmae_core/evaluation/masked.py", "        pred = ss >= threshold\n",
      "        pred = ss > threshold + 0.15\n", ("tests/test_evaluate.py",)),
    # --- encoder, masking, loss, augmentation
    M("conv4 padding 1 instead of (0, 1, 1)", "occmae_core/model/encoder.py",
      'padding=(0, 1, 1), indice_key="spconv4"', 'padding=1, indice_key="spconv4"', ENCODER),
    M("conv_out stride (1, 1, 1)", "occmae_core/model/encoder.py", "stride=(2, 1, 1), padding=0",
      "stride=(1, 1, 1), padding=0", ENCODER),
    M("masking bands by 3-D distance", "occmae_core/masking.py", "return torch.hypot(c[:, 0], c[:, 1])",
      "return torch.linalg.norm(c, dim=1)", MASKING),
    M("masking: band edge inclusive on the left", "occmae_core/masking.py",
      "return torch.bucketize(distance, edges, right=True)", "return torch.bucketize(distance, edges, right=False)", MASKING),
    M("masking: samples share their draws", "occmae_core/masking.py",
      "group = coords[:, 0].long() * len(ratios) + bands", "group = bands", MASKING),
    M("focal loss: positives counted without the weight", "occmae_core/model/losses.py",
      "        positives = targets * weight\n", "        positives = targets\n", FOCAL),
    M("focal loss: alpha on the wrong class", "occmae_core/model/losses.py",
      "alpha_t = alpha * targets + (1.0 - alpha) * (1.0 - targets)",
      "alpha_t = (1.0 - alpha) * targets + alpha * (1.0 - targets)", FOCAL),
    M("augment returns its input", "occmae_core/train/dataset.py",
      "return (apply(points), *(apply(t) for t in also)) if also else apply(points)",
      "return (points, *also) if also else points", ("tests/test_train.py::test_augmentation_draws_flips_rotations_and_scales_over_the_documented_ranges",)),
    M("augment: rotation range halved", "occmae_core/train/dataset.py",
      "a = rng.uniform(-math.pi / 4, math.pi / 4)", "a = rng.uniform(-math.pi / 8, math.pi / 8)",
      ("tests/test_train.py::test_augmentation_draws_flips_rotations_and_scales_over_the_documented_ranges",)),
    M("augment: z not scaled", "occmae_core/train/dataset.py", "pts[:, :3] *= scale", "pts[:, :2] *= scale",
      ("tests/test_train.py::test_augmentation_draws_flips_rotations_and_scales_over_the_documented_ranges",)),
    # --- voxels and the shortcut
    M("occupancy target: y and x swapped", "occmae_core/voxelize.py",
      "return torch.stack([z, rem // nx, rem % nx], dim=1).int()", "return torch.stack([z, rem % nx, rem // nx], dim=1).int()", VOXELS),
    M("shortcut offsets mirrored", "occmae_core/model/occmae.py",
      "z, y, x = (c[:, i, None] - self.offsets[None, :, i - 1] for i in (1, 2, 3))",
      "z, y, x = (c[:, i, None] + self.offsets[None, :, i - 1] for i in (1, 2, 3))", SHORTCUT),
    # --- the online task: ground truth and its metrics
    M("online metrics: unknown voxels scored", "occmae_core/evaluation/online.py",
      "pred = (prob >= threshold) & known\n        occ = truth.occupied\n        frame = Counts()\n"
      "        frame.add(pred[known], occ[known])\n",
      "pred = prob >= threshold\n        occ = truth.occupied\n        frame = Counts()\n        frame.add(pred, occ)\n",
      ("tests/test_evaluate.py",)),
    M("online metrics: IoU without the misses", "occmae_core/evaluation/online.py",
      '"iou": tp / max(tp + fp + fn, 1)', '"iou": tp / max(tp + fp, 1)', ("tests/test_evaluate.py",)),
    M("online metrics: ECE unweighted by bin size", "occmae_core/evaluation/online.py",
      "return float((self.n[ok] / max(self.n.sum(), 1) * gap).sum())", "return float(gap.mean())",
      ("tests/test_evaluate.py",)),
    M("scene target: the scene's surfaces outside the known voxels", "occmae_core/truth.py",
      "return OccupancyTruth(scene.occupied & known, known & ~scene.occupied, sweeps.sweeps)",
      "return OccupancyTruth(scene.occupied, known & ~scene.occupied, sweeps.sweeps)",
      ("tests/test_truth.py::test_scene_target_relabels_known_voxels_only",)),
    M("online stage: target scene ignored", "occmae_core/train/online.py",
      "            if sim is not None:\n                truth = scene_target(",
      "            if False:\n                truth = scene_target(",
      ("tests/test_truth.py::test_online_samples_take_the_scene_target_from_the_drives_own_simulation",)),
    M("truth: other sweeps need one hit", "occmae_core/truth.py",
      "occupied = own | (others >= min_sweeps)", "occupied = own | (others >= 1)", ("tests/test_truth.py",)),
    M("truth: other sweeps not moved by their pose", "occmae_core/truth.py",
      "        m = inv_t @ f.pose\n", "        m = f.pose\n", ("tests/test_truth.py",)),
    M("truth: rays from the frame's own origin", "occmae_core/truth.py",
      "crossed |= ray_free_space(m[:3, 3], pts, voxel)", "crossed |= ray_free_space(np.zeros(3), pts, voxel)",
      ("tests/test_truth.py",)),
    M("rays (PyTorch): entered cell on the wrong side of the plane", "occmae_core/rays.py",
      "idx[:, a] = torch.where(forward, plane, plane - 1).long()", "idx[:, a] = plane.long()", ("tests/test_truth.py",)),
    # --- reliability
    M("malformed clouds checked only by the worker", "occmae_ros/occupancy_node.py",
      "            msg = parse_cdr_pointcloud2(raw)\n            self._check_layout(msg)\n",
      "            msg = parse_cdr_pointcloud2(raw)\n",
      ("tests/test_ros_node.py::test_malformed_clouds_never_displace_a_waiting_valid_one",)),
    M("executor thread not shielded from the shutdown", "occmae_ros/occupancy_node.py",
      "target=_spin, args=(executor,)", "target=executor.spin",
      ("tests/test_ros_node.py::test_sigterm_ends_the_node_as_cleanly_as_sigint",)),
    M("crafted checkpoint: torch's message passed on", "occmae_core/checkpoint.py",
      "    except pickle.UnpicklingError as exc:", "    except ZeroDivisionError as exc:",
      ("tests/test_train.py::test_a_crafted_checkpoint_is_refused_with_occmaes_own_message",)),
    M("config values not type-checked", "occmae_core/config.py",
      '            _check_type(f"{where}{name}", str(f.type), value)\n', "",
      ("tests/test_train.py::test_yaml_configs_load_safely_and_name_unknown_keys_and_wrong_types",)),
    M("non-finite loss not checked", "occmae_core/train/loop.py", "if not torch.isfinite(res.loss):", "if False:",
      ("tests/test_train.py::test_a_nan_loss_stops_naming_the_step_and_frame_or_is_skipped",)),
    # --- damaged bags
    M("salvage: a bad chunk ends the read instead of being skipped", "occmae_core/sources/salvage.py",
      "f\"{exc}); skipped\")\n        pos = end", "f\"{exc}); skipped\")\n            return\n        pos = end",
      ("tests/test_damaged_bags.py::test_a_chunk_that_fails_its_crc_costs_only_its_own_message",)),
    M("salvage: chunk CRCs not checked", "occmae_core/sources/salvage.py",
      "breakup_chunk(Chunk.read(stream), validate_crc=True)", "breakup_chunk(Chunk.read(stream), validate_crc=False)",
      ("tests/test_damaged_bags.py::test_a_chunk_that_fails_its_crc_costs_only_its_own_message",)),
    M("salvage: a record running past the end is read anyway", "occmae_core/sources/salvage.py",
      "        if end > size:\n", "        if end > size + 1_000_000_000:\n",
      ("tests/test_damaged_bags.py::test_an_mcap_cut_anywhere_gives_every_cloud_whose_chunk_is_whole",)),
    M("salvage: sqlite probe stops at the first missing id", "occmae_core/sources/salvage.py",
      "_ID_GAP = 256", "_ID_GAP = 1",
      ("tests/test_damaged_bags.py::test_a_cut_sqlite_bag_gives_the_rows_on_whole_pages",)),
    M("salvage: the last probed sqlite row lost", "occmae_core/sources/salvage.py",
      "rows = _probe_rows(con)", "rows = _probe_rows(con)[:-2]",
      ("tests/test_damaged_bags.py::test_a_cut_sqlite_bag_gives_the_rows_on_whole_pages",)),
    M("--skip-bad ignored: damaged bags pass unchecked", "occmae_core/sources/health.py",
      "    if damaged and not skip_bad:\n", "    if damaged and False:\n",
      ("tests/test_damaged_bags.py::test_runs_stop_before_any_work_on_damage_and_skip_bad_uses_what_is_readable",)),
    M("message compression not recognised without metadata", "occmae_core/sources/decoding.py",
      "if bytes(data[:4]) != ZSTD_MAGIC:", "if True:",
      ("tests/test_damaged_bags.py::test_a_compressed_bag_reads_without_its_metadata",)),
    # --- fast inference encoder and sparse decoder
    M("fast encoder: kernel taps read mirrored", "occmae_core/model/fast_encoder.py",
      "return torch.cartesian_prod(*[torch.arange(k) for k in kernel]).reshape(-1, 3)",
      "return torch.cartesian_prod(*[torch.arange(k - 1, -1, -1) for k in kernel]).reshape(-1, 3)", FAST),
    M("BatchNorm folded without the mean (fast encoder, folded decoder)", "occmae_core/model/fast_encoder.py",
      "norm.bias.detach() + (b - norm.running_mean) * scale", "norm.bias.detach() + b * scale",
      FAST + ("tests/test_model.py::test_folded_dense_decoder_equals_the_module_with_its_batchnorm_statistics",)),
    M("fast encoder: strided outputs one voxel off", "occmae_core/model/fast_encoder.py",
      "terms.append(torch.where(ok, torch.div(num, s, rounding_mode=\"floor\") * mult[axis], cells))",
      "terms.append(torch.where(ok, (torch.div(num, s, rounding_mode=\"floor\") + 1).clamp(max=n_out - 1) * mult[axis], cells))",
      FAST),
    # --- native kernels (C++; the build cache is keyed by the source, so each mutant compiles afresh)
    M("native: kernel map taps mirrored in x", "occmae_core/model/native/sparse_conv.cpp",
      "const int32_t x = x0 + dx;\n                            const int32_t at",
      "const int32_t x = x0 - dx + 2;\n                            const int32_t at", FAST),
    M("native: strided outputs reached with the padding's sign flipped", "occmae_core/model/native/sparse_conv.cpp",
      "const int32_t top = c[1 + a] + pad[a],", "const int32_t top = c[1 + a] - pad[a],", FAST),
    M("native: hash lookup trusts any filled slot", "occmae_core/model/native/sparse_conv.cpp",
      "if (here == k) return rows[s];", "if (here != -1) return rows[s];", FAST),
    M("native: dense table not reset after a call", "occmae_core/model/native/sparse_conv.cpp",
      "if (inside(coords + 4 * i)) (*dense)[cell(coords + 4 * i)] = -1;", "(void)0;", FAST),
    M("native: a group's rows written to each other's outputs", "occmae_core/model/native/sparse_conv.cpp",
      "dst[r] = &acc[po[i + r] * C_OUT + c0];", "dst[r] = &acc[po[i + (here > 1 ? r ^ 1 : r)] * C_OUT + c0];",
      FAST),
    M("native: ReLU clips below -1", "occmae_core/model/native/sparse_conv.cpp",
      "float v = relu && a[c] < 0.f ? 0.f : a[c];", "float v = relu && a[c] < -1.f ? 0.f : a[c];", FAST),
    M("native transposed convolution (AVX-512): z phase without the padding", "occmae_core/model/native/sparse_conv.cpp",
      "for (int tz = (zo + pz) % sz; tz < kz; tz += sz) {\n                    const int iz = (zo + pz - tz) / sz;\n"
      "                    if (iz < 0 || iz >= z_in) continue;",
      "for (int tz = zo % sz; tz < kz; tz += sz) {\n                    const int iz = (zo + pz - tz) / sz;\n"
      "                    if (iz < 0 || iz >= z_in) continue;", FAST, needs="avx512f"),
    M("native transposed convolution (AVX-512): x phase written one voxel off",
      "occmae_core/model/native/sparse_conv.cpp",
      "const int xo = a * sx + r - px;", "const int xo = a * sx + r - px + (r == 0);", FAST, needs="avx512f"),
    M("native transposed convolution (portable): z phase without the padding",
      "occmae_core/model/native/sparse_conv.cpp",
      "for (int tz = (zo + pz) % sz; tz < kz; tz += sz) {\n                const int iz = (zo + pz - tz) / sz;",
      "for (int tz = zo % sz; tz < kz; tz += sz) {\n                const int iz = (zo + pz - tz) / sz;", FAST),
    M("sparse decoder, native refinement: weight's in and out channels swapped", "occmae_core/model/decoders.py",
      "w = conv.weight.detach().float().reshape(c_out, 27, -1).permute(1, 2, 0)",
      "w = conv.weight.detach().float().reshape(c_out, 27, -1).permute(1, 0, 2)", SPARSE),
    M("native shortcut: neighbour offset added, not subtracted, in y", "occmae_core/model/native/sparse_conv.cpp",
      "const int32_t y = c[2] - oy;", "const int32_t y = c[2] + oy;",
      ("tests/test_model.py::test_shortcut_is_a_per_band_3x3x3_filter_on_the_dilated_visible_voxels",)),
    M("native shortcut: the top layer not kept out", "occmae_core/model/native/sparse_conv.cpp",
      "if (z < 0 || z >= height) continue;", "if (z < 0 || z >= nz) continue;",
      ("tests/test_model.py::test_shortcut_is_a_per_band_3x3x3_filter_on_the_dilated_visible_voxels",)),
    M("native: table voxels off the grid not left out", "occmae_core/model/native/sparse_conv.cpp",
      "return c[0] >= 0 && c[1] >= 0 && c[1] < nz && c[2] >= 0 && c[2] < ny && c[3] >= 0 && c[3] < nx;",
      "return c[0] >= 0 && c[1] >= 0 && c[2] >= 0 && c[3] >= 0;", FAST),
    M("sparse decoder, native inference: input voxels' cells not pooled to the level", "occmae_core/model/decoders.py",
      "self._rows(pooled(visible, level), coords, shape, batch_size)",
      "self._rows(pooled(visible, 0), coords, shape, batch_size)", SPARSE),
    M("native: bfloat16 weight pairs not interleaved", "occmae_core/model/native.py",
      "return weight.reshape(k, -1, 2, c_out).transpose(2, 3).contiguous().to(torch.bfloat16)",
      "return weight.reshape(k, -1, c_out, 2).contiguous().to(torch.bfloat16)", FAST, needs="avx512_bf16"),
    M("sparse decoder: true cells not kept in training", "occmae_core/model/decoders.py",
      "            keep |= true\n", "            pass\n", SPARSE),
    M("sparse decoder: children not doubled in z", "occmae_core/model/decoders.py",
      "coords = (coords[:, None, :] * torch.tensor([1, 2, 2, 2])", "coords = (coords[:, None, :] * torch.tensor([1, 1, 2, 2])",
      SPARSE),
    M("sparse online loss without the shortcut", "occmae_core/train/online.py",
      "stages, _ = model.sparse_stages(encoded, multi, F.pad(torch.nonzero(truth.occupied), (1, 0)))",
      "stages, _ = model.decoder(encoded, multi, F.pad(torch.nonzero(truth.occupied), (1, 0)))", SPARSE),
    M("shortcut without a grid: offsets mirrored", "occmae_core/model/occmae.py",
      "values = self.weight.reshape(len(self.weight), 27)[band, torch.arange(27)]",
      "values = self.weight.reshape(len(self.weight), 27)[band, torch.arange(26, -1, -1)]", SPARSE),
    M("sparse node path: BEV grid transposed", "occmae_core/online.py",
      "cells = (coords[in_band, 1] * nx + coords[in_band, 2])", "cells = (coords[in_band, 2] * nx + coords[in_band, 1])",
      SPARSE),
    M("sparse node path: input voxels not kept", "occmae_core/online.py",
      "        if self.keep_input and len(seen):\n            keys", "        if False:\n            keys",
      SPARSE),
    # --- segmentation downstream
    M("learning map: moving cars ignored", "occmae_core/segmentation.py", "252: 1,", "252: 0,",
      ("tests/test_segment.py::test_the_learning_map_folds_moving_classes_and_drops_instances",)),
    M("voxel labels: minority instead of majority", "occmae_core/segmentation.py", "out = votes.argmax(dim=1)",
      "out = torch.where(votes > 0, votes, votes.max() + 1).argmin(dim=1)",
      ("tests/test_segment.py::test_voxel_labels_are_the_majority_of_their_points_in_metres",)),
    M("point to voxel: x and y swapped", "occmae_core/segmentation.py",
      "flat = (idx[:, 2] * ny + idx[:, 1]) * nx + idx[:, 0]", "flat = (idx[:, 2] * ny + idx[:, 0]) * nx + idx[:, 1]",
      ("tests/test_segment.py::test_voxel_labels_are_the_majority_of_their_points_in_metres",)),
    M("mIoU over absent classes too", "occmae_core/segmentation.py",
      "float(iou[present].mean()) if present.any()", "float(iou.mean()) if present.any()",
      ("tests/test_segment.py::test_scores_by_hand",)),
    M("frozen backbone keeps updating its BatchNorm statistics", "occmae_core/train/segment.py",
      "        if freeze or keep_bn_stats or probing:\n            net.encoder.eval()\n", "",
      ("tests/test_segment.py::test_training_is_seeded_starts_from_the_checkpoint_and_freezes",)),
    M("probe steps: the encoder's weights train during the probe", "occmae_core/train/segment.py",
      "p.requires_grad_(not probing)", "p.requires_grad_(True)",
      ("tests/test_segment.py::test_probe_steps_train_the_head_alone_then_the_encoder_too",)),
    M("probe steps: the encoder's statistics drift during the probe", "occmae_core/train/segment.py",
      "        if freeze or keep_bn_stats or probing:", "        if freeze or keep_bn_stats:",
      ("tests/test_segment.py::test_probe_steps_train_the_head_alone_then_the_encoder_too",)),
    M("probe steps: the probe lasts one step too long", "occmae_core/train/segment.py",
      "probing = step < probe_steps", "probing = step <= probe_steps",
      ("tests/test_segment.py::test_probe_steps_train_the_head_alone_then_the_encoder_too",)),
    M("probe steps: a run resumed inside the probe trains the encoder", "occmae_core/train/segment.py",
      "step in (start, probe_steps)", "step in (0, probe_steps)",
      ("tests/test_segment.py::test_probe_steps_train_the_head_alone_then_the_encoder_too",)),
    M("BatchNorm recalibration: an exponential average, not the batches' mean", "occmae_core/train/segment.py",
      "m.momentum = None  # cumulative average", "m.momentum = 0.5",
      ("tests/test_segment.py::test_batchnorm_recalibration_averages_the_batch_statistics_and_touches_no_weight",)),
    M("BatchNorm recalibration: the old statistics not reset", "occmae_core/train/segment.py",
      "        m.reset_running_stats()\n", "",
      ("tests/test_segment.py::test_batchnorm_recalibration_averages_the_batch_statistics_and_touches_no_weight",)),
    M("BatchNorm recalibration: the momentum not restored", "occmae_core/train/segment.py",
      "            m.momentum = momentum\n", "            pass\n",
      ("tests/test_segment.py::test_batchnorm_recalibration_averages_the_batch_statistics_and_touches_no_weight",)),
    M("segmentation resume restarts the step count", "occmae_core/train/segment.py",
      "start = int(ckpt[\"step\"])", "start = 0",
      ("tests/test_segment.py::test_resume_after_an_interruption_gives_the_uninterrupted_weights",)),
    M("CDR: 4-byte reads not bounds-checked", "occmae_core/sources/wire.py",
      "        if self.pos + 4 > len(self.buf):\n            raise WireFormatError(f\"message ends at byte", 
      "        if False:\n            raise WireFormatError(f\"message ends at byte",
      ("tests/test_pointcloud2.py::test_truncated_cdr_names_the_problem",)),
    M("point_step beyond numpy's itemsize not refused", "occmae_core/pointcloud2.py",
      "    if point_step > MAX_POINT_STEP:\n", "    if False:\n",
      ("tests/test_pointcloud2.py::test_fuzzed_clouds_decode_exactly_or_raise_the_named_error",)),
    M("folded decoder: BatchNorm scale on the input channels", "occmae_core/model/decoders.py",
      "(w * scale[None, :, None, None, None])", "(w * scale.mean())",
      ("tests/test_model.py::test_folded_dense_decoder_equals_the_module_with_its_batchnorm_statistics",)),
    M("folded decoder: ReLU left out", "occmae_core/model/decoders.py",
      "            if relu:\n                x = x.relu_()", "            if False:\n                x = x.relu_()",
      ("tests/test_model.py::test_folded_dense_decoder_equals_the_module_with_its_batchnorm_statistics",)),
    M("segment: --keep-bn-stats ignored (the encoder's statistics drift)", "occmae_core/train/segment.py",
      "        if freeze or keep_bn_stats or probing:", "        if freeze or probing:",
      ("tests/test_segment.py::test_training_is_seeded_starts_from_the_checkpoint_and_freezes",)),
    # the cropped decode: each bound of the reach of an active cell, and the crop's margin
    M("decoder crop: active cells do not reach the cell before them in y", "occmae_core/model/decoders.py",
      "max(int(c[:, 2].min()) - 1, 0)", "int(c[:, 2].min())",
      ("tests/test_model.py::test_the_folded_decoder_decodes_only_the_columns_active_cells_reach_and_equals_the_whole_grid",)),
    M("decoder crop: the last active column left out in x", "occmae_core/model/decoders.py",
      "int(c[:, 3].max()) + 1)", "int(c[:, 3].max()))",
      ("tests/test_model.py::test_the_folded_decoder_decodes_only_the_columns_active_cells_reach_and_equals_the_whole_grid",)),
    M("decoder crop: no margin around the rectangle", "occmae_core/model/decoders.py",
      "max(y0 - 1, 0), min(y1 + 1, ny8), max(x0 - 1, 0), min(x1 + 1, nx8)", "y0, y1, x0, x1",
      ("tests/test_model.py::test_the_folded_decoder_decodes_only_the_columns_active_cells_reach_and_equals_the_whole_grid",)),
    M("decoder crop: pasted one cell off in y", "occmae_core/model/decoders.py",
      "crop[:, :, (y0 - cy0) * s:(y1 - cy0) * s,", "crop[:, :, (y0 - cy0 + 1) * s:(y1 - cy0 + 1) * s,",
      ("tests/test_model.py::test_the_folded_decoder_decodes_only_the_columns_active_cells_reach_and_equals_the_whole_grid",)),
    M("folded decoder, sparse first layer: the kernel's taps mirrored", "occmae_core/model/decoders.py",
      "at = c[:, None, 1:] * torch.tensor(stride) + self._first_offsets[None]",
      "at = c[:, None, 1:] * torch.tensor(stride) + self._first_offsets.flip(0)[None]",
      ("tests/test_model.py::test_folded_dense_decoder_equals_the_module_with_its_batchnorm_statistics",)),
    M("folded decoder, sparse first layer: bias left out", "occmae_core/model/decoders.py",
      "return out.add_(bias.view(1, -1, 1, 1, 1)).relu_()", "return out.relu_()",
      ("tests/test_model.py::test_folded_dense_decoder_equals_the_module_with_its_batchnorm_statistics",)),
    M("folded decoder, sparse first layer: the crop's origin not taken off", "occmae_core/model/decoders.py",
      "c = encoded.indices.long() - torch.tensor([0, 0, y0, x0])", "c = encoded.indices.long()",
      ("tests/test_model.py::test_the_folded_decoder_decodes_only_the_columns_active_cells_reach_and_equals_the_whole_grid",)),
    M("dense node path: carving after the returns (their voxels carved)", "occmae_core/online.py",
      "            if len(seen):\n                flat[self._keys(seen)] = OBSERVED_LOGIT",
      "            if len(seen):\n                flat[self._keys(seen)] = OBSERVED_LOGIT\n"
      "            if crossed is not None:\n                flat[crossed] = -OBSERVED_LOGIT",
      ("tests/test_model.py::test_the_predictor_carves_what_its_own_rays_crossed_beyond_the_range_only_in_metres",)),
    M("observed: a voxel's key with x and y swapped", "occmae_core/online.py",
      "        return (zyx[:, 0] * ny + zyx[:, 1]) * nx + zyx[:, 2]",
      "        return (zyx[:, 0] * ny + zyx[:, 2]) * nx + zyx[:, 1]",
      ("tests/test_sparse_decoder.py::test_the_sparse_decoder_learns_the_scene_in_metres_and_the_node_path_publishes_it",
       "tests/test_model.py::test_the_predictor_carves_what_its_own_rays_crossed_beyond_the_range_only_in_metres")),
    M("transposed convolution, portable: x taps 0 and 2 swapped in the interleave", "occmae_core/model/native/sparse_conv.cpp",
      "o = vload(ys[0] + i + 1) + vload(ys[2] + i);", "o = vload(ys[2] + i + 1) + vload(ys[0] + i);", NATIVE),
    M("transposed convolution, portable: the combination's tap offset with the wrong sign",
      "occmae_core/model/native/sparse_conv.cpp",
      "const int k = xo + px - tx;", "const int k = xo + px + tx;", NATIVE),
    M("transposed convolution, portable: every tap of a segment given the first tap's weight",
      "occmae_core/model/native/sparse_conv.cpp",
      "for (int t = 0; t < T; ++t) wv[t] = wp[t];", "for (int t = 0; t < T; ++t) wv[t] = wp[0];", NATIVE),
    M("transposed convolution, portable: a later chunk of x taps reads the first chunk's weights",
      "occmae_core/model/native/sparse_conv.cpp",
      "+ row_tzy[i]) * c_in * kx + tx0;", "+ row_tzy[i]) * c_in * kx;", NATIVE),
    M("transposed convolution, portable: the last segment of a row as long as the others",
      "occmae_core/model/native/sparse_conv.cpp",
      "segment[n_t][std::min(max_v, vectors - v0)]", "segment[n_t][max_v]", NATIVE),
    M("folded BatchNorm: variance without eps", "occmae_core/model/fast_encoder.py",
      "torch.sqrt(norm.running_var + norm.eps)", "torch.sqrt(norm.running_var)",
      ("tests/test_model.py::test_the_online_path_runs_the_folded_decoder_and_publishes_what_the_module_would",)),
    # carving the sweep's own free space
    M("ray min_range: measured in 3D, not horizontally", "occmae_core/rays.py",
      "metres = torch.hypot(u[:, 0] * vs[0], u[:, 1] * vs[1])",
      "metres = torch.linalg.norm(u * vs, dim=1)",
      ("tests/test_truth.py::test_min_range_keeps_only_the_part_of_a_ray_beyond_it_horizontally_in_metres",)),
    M("ray min_range: far rays dropped, near ones kept", "occmae_core/rays.py",
      "points = points[dx * dx + dy * dy > min_range * min_range]",
      "points = points[dx * dx + dy * dy < min_range * min_range]",
      ("tests/test_truth.py::test_min_range_keeps_only_the_part_of_a_ray_beyond_it_horizontally_in_metres",)),
    M("carve: the grid's centre ranges ignored (ray parts beyond the range only)", "occmae_core/online.py",
      "        return flat[self._column_range.view(-1)[flat % (ny * nx)] >= self.carve_beyond]",
      "        return flat",
      ("tests/test_model.py::test_the_predictor_carves_what_its_own_rays_crossed_beyond_the_range_only_in_metres",)),
    M("carve: the input's own voxels carved too", "occmae_core/online.py",
      "        carved[self._keys(seen)] = False", "        pass",
      ("tests/test_model.py::test_the_predictor_carves_what_its_own_rays_crossed_beyond_the_range_only_in_metres",)),
    M("carve: the sparse path ignores it", "occmae_core/online.py",
      "            logits = logits.masked_fill(self._among(self._keys(coords), self._mask(carved)), -float(\"inf\"))",
      "            pass",
      ("tests/test_sparse_decoder.py::test_the_sparse_decoder_learns_the_scene_in_metres_and_the_node_path_publishes_it",)),
    M("model_range: the far voxels encoded too", "occmae_core/model/occmae.py",
      "        encoded, multi = self.encode(near, encoder)", "        encoded, multi = self.encode(voxels, encoder)",
      ("tests/test_model.py::test_model_range_gives_the_model_only_the_near_voxels_and_publishes_the_far_ones_as_observed_in_metres",)),
    M("model_range: the far voxels not published as observed", "occmae_core/model/occmae.py",
      "        return Prediction(self.decode(encoded, multi, decoder) if decode else None, encoded, multi, voxels)",
      "        return Prediction(self.decode(encoded, multi, decoder) if decode else None, encoded, multi, near)",
      ("tests/test_model.py::test_model_range_gives_the_model_only_the_near_voxels_and_publishes_the_far_ones_as_observed_in_metres",)),
    M("node: the model_range parameter ignored", "occmae_ros/occupancy_node.py",
      "float(get(\"carve_beyond\")), float(get(\"model_range\")))", "float(get(\"carve_beyond\")))",
      ("tests/test_ros_node.py::test_raising_the_threshold_carving_nearer_or_a_shorter_model_range_publishes_fewer_voxels",)),
    M("pace: the slowest cloud decides, not the second slowest (one outlier steps it back)", "occmae_core/pace.py",
      "sorted(self._times)[-2] if len(self._times) > 1 else -math.inf", "max(self._times)", PACE),
    M("pace: a range that missed tried again at once", "occmae_core/pace.py",
      "            if missed is None or budget > missed[0] or self._clouds - missed[1] >= self.retry:",
      "            if True:", PACE),
    M("pace: widening before a whole window fits", "occmae_core/pace.py",
      "        elif len(self._times) == self.window and self.level > 0:", "        elif self.level > 0:",
      PACE),
    M("pace: the window kept across a step", "occmae_core/pace.py", "        self._times.clear()", "        pass",
      PACE),
    M("node: the keep_pace parameter ignored", "occmae_ros/occupancy_node.py",
      "        self.pace = PaceKeeper(float(get(\"model_range\"))) if bool(get(\"keep_pace\")) else None",
      "        self.pace = None",
      ("tests/test_ros_node.py::test_keep_pace_widens_the_model_range_while_clouds_fit_and_narrows_it_when_they_come_too_fast",)),
    M("node: the carve_beyond parameter ignored", "occmae_ros/occupancy_node.py",
      "                                         float(get(\"carve_beyond\")), float(get(\"model_range\")))",
      "                                         float(\"inf\"), float(get(\"model_range\")))",
      ("tests/test_ros_node.py::test_raising_the_threshold_carving_nearer_or_a_shorter_model_range_publishes_fewer_voxels",)),
    M("input voxels: the encoder's taken even when its cap cut some", "occmae_core/online.py",
      "        if v is not None and len(v.coords) < self.model.config.voxel.max_voxels_test:",
      "        if v is not None:",
      ("tests/test_model.py::test_the_predictor_keeps_every_input_voxel_from_the_encoders_voxels_or_when_the_cap_cut_them_its_own",)),
    M("carve range: a band that carving leaves equal counts as raised", "occmae_core/train/online.py",
      "        if iou_carved[k] <= iou_kept[k]:", "        if iou_carved[k] < iou_kept[k]:",
      ("tests/test_train.py::test_carving_starts_at_the_nearest_band_from_which_it_raises_every_band_beyond",)),
    M("carve range: bands walked from the sensor outwards", "occmae_core/train/online.py",
      "    for k in reversed(range(len(BANDS))):", "    for k in range(len(BANDS)):",
      ("tests/test_train.py::test_carving_starts_at_the_nearest_band_from_which_it_raises_every_band_beyond",)),
    # --- transport and training faults
    M("DDS profile: a message limit above the segment (Fast DDS refuses the transport)",
      "occmae_ros/config/fastdds_large_data.xml", "<maxMessageSize>8388608</maxMessageSize>",
      "<maxMessageSize>33554432</maxMessageSize>", ("tests/test_dds_profile.py",)),
    M("DDS profile: a misspelt segment size (Fast DDS keeps 512 KB)", "occmae_ros/config/fastdds_large_data.xml",
      "<segment_size>16777216</segment_size>", "<segmentSize>16777216</segmentSize>", ("tests/test_dds_profile.py",)),
    M("DDS profile overrides the user's own", "occmae_ros/dds_profile.py", "    if chosen:\n", "    if False:\n",
      ("tests/test_dds_profile.py",)),
    M("resume forgets the learning-rate schedule", "occmae_core/train/loop.py",
      "        sched.load_state_dict(ckpt[\"scheduler\"])\n", "",
      ("tests/test_train.py::test_sigterm_saves_a_checkpoint_exits_cleanly_and_resume_matches_an_uninterrupted_run",)),
    M("calibration over every known voxel, not those near the input", "occmae_core/evaluation/online.py",
      "        sel = support & known\n", "        sel = known\n",
      ("tests/test_evaluate.py::test_calibration_is_taken_near_the_input_not_over_all_known_voxels",)),
    M("DDS profile: /dev/shm with room for one segment accepted", "occmae_ros/dds_profile.py",
      "        if free < 4 * SEGMENT_BYTES:", "        if free < SEGMENT_BYTES:",
      ("tests/test_dds_profile.py::test_shared_memory_with_room_for_one_segment_keeps_the_defaults",)),
    # --- the native kernels' portable (AVX2, NEON) code, and what runs them
    M("kernels (portable): a 16-channel tile advanced as if 32 wide", "occmae_core/model/native/sparse_conv.cpp",
      "constexpr int ISA_F32_ROWS = 6, ISA_F32_COLS = 16;", "constexpr int ISA_F32_ROWS = 6, ISA_F32_COLS = 32;",
      NATIVE),
    M("kernels (portable): the absent row counted as present", "occmae_core/model/native/sparse_conv.cpp",
      "n += uint32_t(j) < uint64_t(n_in);", "n += uint32_t(j) <= uint64_t(n_in);", NATIVE),
    M("kernels (portable): transposed rows cached one channel too close", "occmae_core/model/native/sparse_conv.cpp",
      "std::memcpy(row + ci * pitch, x + ci * volume", "std::memcpy(row + ci * (pitch - 1), x + ci * volume",
      NATIVE),
    M("kernels (portable): a cached row never refreshed", "occmae_core/model/native/sparse_conv.cpp",
      "if (tag[slot] != iy) {", "if (tag[slot] < 0) {", NATIVE),
    M("kernels: a map's x edge lets x = nx in", "occmae_core/model/native/sparse_conv.cpp",
      "const int32_t at = uint32_t(x) < nx ? cells[x] : -1;", "const int32_t at = uint32_t(x) <= nx ? cells[x] : -1;",
      NATIVE),
    M("kernels: strided outputs from a floored lower bound", "occmae_core/model/native/sparse_conv.cpp",
      "lo[a] = bottom <= 0 ? 0 : (bottom + st[a] - 1) / st[a];", "lo[a] = bottom <= 0 ? 0 : bottom / st[a];",
      NATIVE),
    M("kernels: each thread's part one row short", "occmae_core/model/native/sparse_conv.cpp",
      "body(std::min(n, p * step), std::min(n, (p + 1) * step));",
      "body(std::min(n, p * step), std::min(n, (p + 1) * step - 1));", NATIVE),
    M("ray traversal (native): the voxel before a plane taken when going backwards",
      "occmae_core/model/native/sparse_conv.cpp", "cell = forward ? 0.0 : -1.0;", "cell = 0.0;",
      ("tests/test_truth.py",)),
    M("ray traversal (native): a batch after the first goes forward whatever the ray's direction",
      "occmae_core/model/native/sparse_conv.cpp", "first[a]) + step * double(k0);", "first[a]) + double(k0);",
      ("tests/test_truth.py",)),
    M("ray traversal (native): the last crossing of every batch left out",
      "occmae_core/model/native/sparse_conv.cpp", "const int m = int(count - k0 < BATCH ? count - k0 : BATCH);",
      "const int m = int(count - k0 < BATCH ? count - k0 : BATCH - 1);", ("tests/test_truth.py",)),
    M("ray traversal (native): the two other axes' strides swapped", "occmae_core/model/native/sparse_conv.cpp",
      "box(i1, top[b1]) * stride[b1] +", "box(i1, top[b1]) * stride[b2] +", ("tests/test_truth.py",)),
    M("ray clipping (native): the far face ignored, a ray runs to its end beyond the box",
      "occmae_core/model/native/sparse_conv.cpp", "t_out = far < t_out ? far : t_out;", "t_out = t_out;",
      ("tests/test_truth.py",)),
    M("ray clipping (native): rays that miss the box traversed anyway", "occmae_core/model/native/sparse_conv.cpp",
      "            if (!(t_out > t_in)) continue;\n", "", ("tests/test_truth.py",)),
    M("ray clipping (native): the last voxel's plane counted (no step back from the end)",
      "occmae_core/model/native/sparse_conv.cpp", "const double p_out = o[a] + dir[a] * (t_out - 1e-9);",
      "const double p_out = o[a] + dir[a] * t_out;", ("tests/test_truth.py",)),
    M("ray clipping (native): rays start where the box begins behind the sensor (t >= 0 dropped)",
      "occmae_core/model/native/sparse_conv.cpp", "double t_in = 0.0, t_out = length, dir[3];",
      "double t_in = -1e300, t_out = length, dir[3];", ("tests/test_truth.py",)),
    M("diagnostics: PyTorch's instruction set named where the native kernels run", "occmae_core/online.py",
      "            isa = native.isa()\n", "            isa = torch.backends.cpu.get_cpu_capability()\n",
      ("tests/test_ros_node.py::test_diagnostics_name_the_path_the_processor_runs",)),
    M("info: a bag with several PointCloud2 topics asks for one again", "occmae_core/info.py",
      "    health = check_bag(path, topic, every_cloud_topic=True)\n", "    health = check_bag(path, topic)\n",
      ("tests/test_info_cli.py::test_info_lists_every_pointcloud2_topic_of_a_bag_with_several",)),
    M("node: an rclpy error after a signal's shutdown not taken for the shutdown", "occmae_ros/occupancy_node.py",
      "    return isinstance(exc, Exception) and not rclpy.ok()", "    return False",
      ("tests/test_ros_node.py::test_sigterm_ends_the_node_as_cleanly_as_sigint",)),
    # --- the local map: fusion, clearing, the window, the planner's grid, the node, eval --map
    M("local map: the pose's rotation applied transposed", "occmae_core/local_map.py",
      "for row, shift in zip(pose[:3, :3], offset):", "for row, shift in zip(pose[:3, :3].T, offset):", LOCAL_MAP),
    M("local map: rays cast to the sums of the returns, not their mean", "occmae_core/local_map.py",
      "index_add_(0, group, v) / count for v in ends]", "index_add_(0, group, v) for v in ends]", LOCAL_MAP),
    M("local map: the returns beyond the window kept as a voxel of their own", "occmae_core/local_map.py",
      "        if len(hits) and int(hits[0]) < 0:", "        if False:", LOCAL_MAP),
    M("local map: a miss where the cloud publishes a completion", "occmae_core/local_map.py",
      "(before_completed * c.decay + completion)", "(log_odds[completed] + completion)", LOCAL_MAP),
    M("local map: a crossed completion counted as an uncrossed one and the other way round", "occmae_core/local_map.py",
      "crossed[completed], c.crossed_completion, c.completion)", "crossed[completed], c.completion, c.crossed_completion)",
      LOCAL_MAP),
    M("rays: the map's grid of crossed voxels leaves out the near ones", "occmae_core/rays.py",
      "    _traverse(origin, points, voxel, CHUNK_SAMPLES, 0.0, mark, use_native, mask, grouped)",
      "    _traverse(origin, points, voxel, CHUNK_SAMPLES, 1.0, mark, use_native, mask, grouped)",
      ("tests/test_truth.py::test_native_and_pytorch_traversals_give_the_same_voxels",)),
    M("rays: the native grid of crossed voxels not set", "occmae_core/rays.py",
      "            native.ray_cells(o.contiguous(), u.contiguous(), p_in.contiguous(), crossings.contiguous(), (nz, ny, nx),\n                             mask)",
      "            native.ray_cells(o.contiguous(), u.contiguous(), p_in.contiguous(), crossings.contiguous(), (nz, ny, nx))",
      ("tests/test_truth.py::test_native_and_pytorch_traversals_give_the_same_voxels",)),
    M("rays: grouped ray ends grouped again (one ray per lattice cell)", "occmae_core/rays.py",
      "    ends = (ends if grouped else end_points(ends, lo.float(), vs.float())).double()",
      "    ends = end_points(ends, lo.float(), vs.float()).double()", ("tests/test_truth.py",)),
    M("local map: no decay (the PyTorch step)", "occmae_core/local_map.py", "            log_odds *= c.decay\n",
      "            pass\n", LOCAL_MAP),
    M("local map: no decay (the native step)", "occmae_core/model/native/sparse_conv.cpp",
      "const float v = lo[i] * decay, missed", "const float v = lo[i], missed", LOCAL_MAP),
    M("local map: the native step's miss where no ray crossed", "occmae_core/model/native/sparse_conv.cpp",
      "lo[i] = crossed[i] ? missed : v;", "lo[i] = crossed[i] ? v : missed;", LOCAL_MAP),
    M("local map: the native step leaves a crossed voxel unknown", "occmae_core/model/native/sparse_conv.cpp",
      "        known[i] |= crossed[i];\n", "", LOCAL_MAP),
    M("local map: the native grouping of returns by voxel takes y for x", "occmae_core/model/native/sparse_conv.cpp",
      "f0 * step[0] + f1 * step[1] + f2 * step[2]", "f1 * step[0] + f0 * step[1] + f2 * step[2]", LOCAL_MAP),
    M("local map: the native grouping keeps returns beyond the window's far x face",
      "occmae_core/model/native/sparse_conv.cpp", "(f0 < bound[0])", "(f0 <= bound[0])", LOCAL_MAP),
    M("local map: a return does not forget free space", "occmae_core/local_map.py",
      "(before_hits * c.decay).clamp(min=0.0)", "(before_hits * c.decay)", LOCAL_MAP),
    M("local map: clamped before the miss (the PyTorch step)", "occmae_core/local_map.py",
      "            log_odds += torch.zeros(len(log_odds)).masked_fill_(crossed, c.miss)\n            log_odds.clamp_(c.clamp_min, c.clamp_max)\n",
      "            log_odds.clamp_(c.clamp_min, c.clamp_max)\n            log_odds += torch.zeros(len(log_odds)).masked_fill_(crossed, c.miss)\n", LOCAL_MAP),
    M("local map: clamped before the miss (the native step)", "occmae_core/model/native/sparse_conv.cpp",
      "missed = std::min(std::max(v + miss, cmin), cmax)", "missed = std::min(std::max(v, cmin), cmax) + miss",
      LOCAL_MAP),
    M("local map: the window shifted the wrong way", "occmae_core/local_map.py",
      "        src.append(slice(max(0, s), n + min(0, s)))", "        src.append(slice(max(0, -s), n - max(0, s)))",
      LOCAL_MAP),
    M("local map: the window centred on the wrong axis order", "occmae_core/local_map.py",
      "want -= np.array([nx // 2, ny // 2, below])", "want -= np.array([ny // 2, nx // 2, below])", LOCAL_MAP),
    M("local map: the grid's band not relative to the sensor", "occmae_core/local_map.py",
      "* self.voxel_size[2] - self.sensor_xyz[2]", "* self.voxel_size[2]", LOCAL_MAP),
    M("local map: a column with a known voxel left unknown", "occmae_core/local_map.py",
      "        out[self.known[band].any(dim=0).numpy()] = FREE\n", "", LOCAL_MAP),
    M("local map: the threshold's log-odds inverted", "occmae_core/local_map.py",
      "math.log(c.threshold / (1.0 - c.threshold))", "math.log((1.0 - c.threshold) / c.threshold)", LOCAL_MAP),
    M("map config: a positive miss accepted", "occmae_core/config.py", "or mp.miss >= 0:", "or mp.miss > 1e9:",
      LOCAL_MAP),
    M("local map node: the mount applied on the wrong side", "occmae_ros/local_map_node.py",
      "return base if frame == self.base_frame else base @ self.mount",
      "return base if frame == self.base_frame else self.mount @ base", ("tests/test_local_map_node.py",)),
    M("local map node: a cloud without a pose waits for ever", "occmae_ros/local_map_node.py",
      "if (time.monotonic() - arrived) * 1e9 < self.timeout_ns:", "if True:", ("tests/test_local_map_node.py",)),
    M("local map node: an answer fused with the newest LiDAR cloud whatever its stamp", "occmae_ros/local_map_node.py",
      "raw, missing = self.clouds.get((stamp, frame)), \"\"",
      "raw, missing = next(reversed(self.clouds.values()), None), \"\"",
      ("tests/test_local_map_node.py",)),
    M("local map: a driver's zero points taken for returns (the native grouping)",
      "occmae_core/model/native/sparse_conv.cpp",
      "const bool is_return = (x != 0.0) | (y != 0.0) | (z != 0.0);", "const bool is_return = true;",
      ("tests/test_local_map_node.py", "tests/test_local_map.py")),
    M("local map: a driver's zero points taken for returns (the PyTorch grouping)", "occmae_core/local_map.py",
      "torch.isfinite(xyz).all(dim=1) & (xyz != 0).any(dim=1)", "torch.isfinite(xyz).all(dim=1)", LOCAL_MAP),
    M("point clouds: x, y, z rows viewed whatever the byte order", "occmae_core/pointcloud2.py",
      "    if bool(msg.is_bigendian) or point_step % 4", "    if point_step % 4", ("tests/test_pointcloud2.py",)),
    M("local map node: the observed voxels taken for the completions", "occmae_ros/local_map_node.py",
      "completions = cloud[cloud[:, 4] <= 0.5, :3]", "completions = cloud[cloud[:, 4] > 0.5, :3]",
      ("tests/test_local_map_node.py",)),
    M("map judge: the map read on the sensor's lattice", "occmae_core/evaluation/local_map.py",
      "    lattice = lattice_pose(frames[t].pose, voxel)", "    lattice = frames[t].pose", LOCAL_MAP),
    M("map judge: the lattice's origin off the map's voxels", "occmae_core/evaluation/local_map.py",
      "out[:3, 3] = np.floor(np.asarray(pose, np.float64)[:3, 3] / size) * size",
      "out[:3, 3] = np.asarray(pose, np.float64)[:3, 3]", LOCAL_MAP),
    M("local map: the grouping's slot grid not reset for the next cloud", "occmae_core/model/native/sparse_conv.cpp",
      "    for (int64_t g = 0; g < groups; ++g) slot[cells[g]] = -1;\n", "", LOCAL_MAP),
    M("local map move (native): rows visited in the wrong order when the window moves back",
      "occmae_core/model/native/sparse_conv.cpp", "const int64_t r = ahead ? q : rows - 1 - q;",
      "const int64_t r = q;", LOCAL_MAP),
    M("local map move (native): a row moved the wrong way in x", "occmae_core/model/native/sparse_conv.cpp",
      "std::memmove(row - dx * elem, src, size_t(keep * elem));",
      "std::memmove(row, src - dx * elem, size_t(keep * elem));", LOCAL_MAP),
    M("local map move (native): y taken for the slice's rows the wrong way", "occmae_core/model/native/sparse_conv.cpp",
      "const int64_t k = r / ny, j = r % ny, sk = k + dz, sj = j + dy;",
      "const int64_t k = r / ny, j = r % ny, sk = k + dz, sj = j - dy;", LOCAL_MAP),
    M("local map read: the grid from every slice, not the band's", "occmae_core/model/native/sparse_conv.cpp",
      "        if (band[k]) {\n            for (int64_t c = 0; c < nxy; ++c) {  // vector code",
      "        if (true) {\n            for (int64_t c = 0; c < nxy; ++c) {  // vector code", LOCAL_MAP),
    M("local map read: a column's last slice wins, not its highest state", "occmae_core/model/native/sparse_conv.cpp",
      "column[c] = state > column[c] ? state : column[c];", "column[c] = kn[c] ? state : column[c];", LOCAL_MAP),
    M("local map read: each block's last voxel left out", "occmae_core/model/native/sparse_conv.cpp",
      "const int64_t c1 = c0 + B < nxy ? c0 + B : nxy;", "const int64_t c1 = (c0 + B < nxy ? c0 + B : nxy) - 1;",
      LOCAL_MAP),
    M("local map read: the threshold taken as a probability, not log-odds", "occmae_core/local_map.py",
      "native.map_read(self.log_odds, self.known, self._occupied_logit, band)",
      "native.map_read(self.log_odds, self.known, self.config.threshold, band)", LOCAL_MAP),
    M("local map node: a cloud cut short kills the node", "occmae_ros/local_map_node.py",
      "        except (WireFormatError, ValueError, OverflowError) as exc:\n            self.rejected += 1",
      "        except KeyError as exc:\n            self.rejected += 1", ("tests/test_local_map_node.py",)),
    M("local map node: a malformed answer fused or dropped unnamed", "occmae_ros/local_map_node.py",
      "            cloud = decode(msg, list(FIELDS)).points",
      "            cloud = decode(msg, None).points if len(msg.fields) > 4 else np.zeros((0, 5), np.float32)",
      ("tests/test_local_map_node.py",)),
    M("local map node: the map volatile for late subscribers", "occmae_ros/local_map_node.py",
      "durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)", "durability=QoSDurabilityPolicy.VOLATILE)",
      ("tests/test_local_map_node.py",)),
    M("online: observed marks every published voxel", "occmae_core/online.py",
      "            observed = self._holding_returns(occ, seen).numpy()",
      "            observed = np.ones(len(occ), bool)",
      ("tests/test_sparse_decoder.py::test_the_sparse_decoder_learns_the_scene_in_metres_and_the_node_path_publishes_it",)),
    M("truth: the map's judge fuses sweeps before t too", "occmae_core/truth.py",
      "    before, after = (window, window) if span is None else span",
      "    before, after = (window, window) if span is None else (span[1], span[1])",
      ("tests/test_local_map.py::test_the_maps_judge_holds_only_the_sweeps_from_t_on", "tests/test_truth.py")),
    # --- the documentation's drift checks
    M("docs: the cli page's drift never found", "tests/test_docs.py",
      "    return [line for line in diff if", "    return [] and [line for line in diff if", DOCS),
    M("cli reference: an argument's option strings left out", "occmae_core/cli_reference.py",
      'name = ", ".join(f"`{s}`" for s in a.option_strings) or f"`{a.dest}`"', 'name = f"`{a.dest}`"', DOCS),
    M("docs: history words no longer searched", "tests/test_docs.py",
      'HISTORY = re.compile("|".join([r"\\bsessions? \\d",', 'HISTORY = re.compile("|".join([r"\\bsessionz? \\d",',
      DOCS),
    M("node.md: a ROS workspace's pip line pins another spconv than the bootstrap", "docs/node.md",
      "pip install spconv==2.3.8 rosbags", "pip install spconv==2.3.6 rosbags", DOCS),
    M("README: a benchmark named with an option its script lacks", "README.md",
      "--row keep_pace:=true` |", "--rows keep_pace:=true` |", DOCS),
    M("README: the evaluation quick start writes outside its folder", "README.md",
      "--json /tmp/occmae/online.json", "--json /tmp/online.json",
      ("tests/test_quick_starts.py::test_the_evaluation_quick_start_scores_the_node_and_the_local_map_as_the_readme_says",)),
]


def copy_tree(dst: Path) -> None:
    ignore = shutil.ignore_patterns(".venv", ".git", "out", "__pycache__", ".pytest_cache", ".hypothesis", "build",
                                    "install", "log", "*.egg-info")
    shutil.copytree(ROOT, dst, ignore=ignore)


def run_tests(copy: Path, tests: tuple[str, ...], timeout: float) -> tuple[int, float]:
    # the native kernels' builds of the mutants go to the scratch copy, not to the user's cache
    env = dict(os.environ, PYTHONPATH=str(copy), OCCMAE_CACHE=str(copy / ".occmae-cache"),
               OCCMAE_REALDATA=os.environ.get("OCCMAE_REALDATA", str(ROOT.parent / "shared" / "realdata")))
    t0 = time.time()
    try:
        rc = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
                            cwd=copy, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            timeout=timeout).returncode
    except subprocess.TimeoutExpired:
        rc = None
    return rc, time.time() - t0


def decide(copy: Path, tests: tuple[str, ...], timeout: float) -> tuple[int | None, float]:
    """``run_tests``, once more with twice the time where the first run ran out; rc None: undecided."""
    rc, secs = run_tests(copy, tests, timeout)
    if rc is None:
        rc, more = run_tests(copy, tests, 2 * timeout)
        secs += more
    return rc, secs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-k", action="append", default=[], help="only mutations whose name contains this text "
                    "(given again: any of them)")
    ap.add_argument("--timeout", type=float, default=900, help="seconds per test run (default 900)")
    args = ap.parse_args()
    chosen = [m for m in MUTATIONS if not args.k or any(k in m.name for k in args.k)]
    try:
        flags = set(next(ln for ln in open("/proc/cpuinfo") if ln.startswith(("flags", "Features"))).split())
    except (OSError, StopIteration):
        flags = set()
    absent = [m for m in chosen if m.needs and m.needs not in flags]
    chosen = [m for m in chosen if m not in absent]
    with tempfile.TemporaryDirectory(prefix="occmae-mutants-") as tmp:
        copy = Path(tmp) / "occmae"
        copy_tree(copy)
        baseline: dict[tuple[str, ...], int] = {}
        rows, caught, undecided = [], 0, 0
        for m in chosen:
            target = copy / m.path
            text = target.read_text()
            n = text.count(m.old)
            if n != 1:
                rows.append((m.name, f"snippet found {n} times in {m.path}", ""))
                continue
            if m.tests not in baseline:
                baseline[m.tests], _ = decide(copy, m.tests, args.timeout)
            if baseline[m.tests] != 0:
                why = "ran out of time" if baseline[m.tests] is None else f"rc {baseline[m.tests]}"
                rows.append((m.name, f"tests fail without the mutation ({why})", ""))
                continue
            target.write_text(text.replace(m.old, m.new))
            try:
                rc, secs = decide(copy, m.tests, args.timeout)
            finally:
                target.write_text(text)
            result = "UNDECIDED" if rc is None else "caught" if rc != 0 else "SURVIVED"
            caught += result == "caught"
            undecided += result == "UNDECIDED"
            rows.append((m.name, result, f"{secs:.0f} s"))
            print(f"{result:<9} {m.name}", flush=True)
    rows += [(m.name, f"not run here: the processor lacks {m.needs}", "") for m in absent]
    width = max(len(r[0]) for r in rows)
    print(f"\n| {'mutation':<{width}} | result | time |\n|{'-' * (width + 2)}|--------|------|")
    for name, result, secs in rows:
        print(f"| {name:<{width}} | {result} | {secs} |")
    print(f"\ncaught {caught} of {len(chosen)} mutations ({100 * caught / max(len(chosen), 1):.0f} %)"
          + (f"; {undecided} undecided (the tests ran out of time twice: rerun on a quieter machine)" if undecided else ""))
    return 0 if caught == len(chosen) else 1


if __name__ == "__main__":
    sys.exit(main())
