#!/usr/bin/env bash
# Rebuild the node's bundled checkpoint (occmae_ros/checkpoints/realtime_sim.pth) from simulator bags only
# (licence-clean): four sensors, 20 sweeps each, realtime preset, 4 epochs at batch 2 (~2 minutes on 2 cores).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
seed=100
for sensor in vlp16 hdl32 hdl64 os1-128; do
  .venv/bin/occmae simulate --sensor "$sensor" --frames 20 --seed "$seed" --out "$work/$sensor"
  seed=$((seed + 1))
done
.venv/bin/occmae pretrain "$work"/vlp16 "$work"/hdl32 "$work"/hdl64 "$work"/os1-128 \
  --preset realtime --epochs 4 --batch-size 2 --seed 0 --out "$work/run"
mkdir -p occmae_ros/checkpoints
cp "$work/run/final.pth" occmae_ros/checkpoints/realtime_sim.pth
echo "wrote occmae_ros/checkpoints/realtime_sim.pth"
