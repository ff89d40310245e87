#!/usr/bin/env bash
# The main job on the bundled sample: bootstrap .venv, then run occupancy_node (bundled checkpoint) on
# bags/sample_vlp16 through the bag player, in separate processes; prints a latency summary and writes
# out/last_prediction.png.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
.venv/bin/occmae info bags/sample_vlp16
exec .venv/bin/python -m occmae_ros.live_run bags/sample_vlp16 --png out/last_prediction.png "$@"
