#!/usr/bin/env bash
# Rebuild the node's bundled checkpoint (occmae_ros/checkpoints/realtime_sim.pth) from simulator bags only
# (licence-clean): four sensors, 20 sweeps each, realtime preset; masked pretraining (4 epochs at batch 2), then
# the online stage on the same drives (3 epochs, ground truth from +-5 sweeps). About 6 minutes on 2 cores.
#   scripts/train_default_checkpoint.sh [OUT]   (default OUT: occmae_ros/checkpoints/realtime_sim.pth)
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
out=${1:-occmae_ros/checkpoints/realtime_sim.pth}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
seed=100
bags=()
for sensor in vlp16 hdl32 hdl64 os1-128; do
  .venv/bin/occmae simulate --sensor "$sensor" --frames 20 --seed "$seed" --out "$work/$sensor"
  bags+=("$work/$sensor")
  seed=$((seed + 1))
done
.venv/bin/occmae pretrain "${bags[@]}" --preset realtime --epochs 4 --batch-size 2 --seed 0 --out "$work/run"
# --carve-beyond 50: the simulator cannot choose the carving range itself. Over these 80 sweeps, 293 of the
# completed voxels beyond 50 m that rays crossed are free, 319 occupied (rays graze its flat box walls), too few
# to decide. On real drives 00, 01 and 03, carving raised IoU beyond 50 m and lowered it at 30-50 m (README,
# "Carving the sweep's own free space"); 02 and 04 stay held out of that choice.
.venv/bin/occmae train-online "$work/run/final.pth" "${bags[@]}" --epochs 3 --window 5 --dropout 0 --seed 0 \
  --carve-beyond 50 --out "$work/online"
mkdir -p "$(dirname "$out")"
cp "$work/online/online.pth" "$out"
echo "wrote $out"
