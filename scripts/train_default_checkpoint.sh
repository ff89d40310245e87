#!/usr/bin/env bash
# Rebuild the node's bundled checkpoint (occmae_ros/checkpoints/realtime_sim.pth) from simulator bags only
# (licence-clean), at a fleet's scale: 320 simulated drives of 40 sweeps (12,800 sweeps; the four sensors in turn,
# a new street each, parked to motorway, 30 % of the moving ones stopping once), near-duplicates skipped (about
# 8,769 sweeps kept), realtime preset; masked pretraining (1 epoch at batch 2), then the online stage on the same
# drives (1 epoch, ground truth from +-5 sweeps). About 2 h 50 min on 2 cores (AMD EPYC Zen 2, measured on the
# full run): simulation 20 min, pretraining 54 min (4,385 steps), ground truth 57 min, online stage 40 min
# (8,769 steps).
#
#   scripts/train_default_checkpoint.sh [OUT]   (default OUT: occmae_ros/checkpoints/realtime_sim.pth)
#
# Resumable: the work lives in $OCCMAE_WORK (default build/default_checkpoint); stopped at any point (Ctrl-C,
# SIGTERM, a reboot), the same command continues where it stopped, to the same weights. DRIVES (default 320),
# FRAMES (sweeps per drive, default 40) and SEED (default 100) set the corpus, TRAIN_SEED (default 0) the
# training's initialisation, order and masking; each gets its own work folder.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
out=${1:-occmae_ros/checkpoints/realtime_sim.pth}
drives=${DRIVES:-320}
frames=${FRAMES:-40}
seed=${SEED:-100}
train_seed=${TRAIN_SEED:-0}
work=${OCCMAE_WORK:-build/default_checkpoint}/drives_${drives}_seed_${seed}${FRAMES:+_frames_$FRAMES}${TRAIN_SEED:+_train_$TRAIN_SEED}
occmae=.venv/bin/occmae
mkdir -p "$work"
$occmae simulate --drives "$drives" --frames "$frames" --seed "$seed" --out "$work/fleet"
pretrain=(--preset realtime --epochs 1 --batch-size 2 --seed "$train_seed" --checkpoint-every 200
          --index-cache "$work/sources.json" --out "$work/run")
if [[ ! -f $work/run/final.pth ]]; then
  if [[ -f $work/run/last.pth ]]; then
    $occmae pretrain "$work/fleet" "${pretrain[@]}" --resume
  else
    rm -rf "$work/run"
    $occmae pretrain "$work/fleet" "${pretrain[@]}"
  fi
fi
# --carve-beyond 50: the simulator cannot choose the carving range itself (rays graze its flat box walls: beyond
# 50 m about as many completed voxels that rays crossed are free as occupied). On real drives 00, 01 and 03,
# carving raised IoU beyond 50 m and lowered it at 30-50 m (docs/results.md, "Carving the sweep's own free
# space"); 02 and 04 stay held out of that choice.
online=(--epochs 1 --window 5 --dropout 0 --seed "$train_seed" --carve-beyond 50 --checkpoint-every 500 --out "$work/online")
if [[ ! -f $work/online/online.pth ]]; then
  if [[ -f $work/online/last_online.pth ]]; then
    $occmae train-online "$work/run/final.pth" "$work/fleet" "${online[@]}" --resume
  else
    $occmae train-online "$work/run/final.pth" "$work/fleet" "${online[@]}"
  fi
fi
mkdir -p "$(dirname "$out")"
cp "$work/online/online.pth" "$out"
echo "wrote $out (work kept in $work)"
