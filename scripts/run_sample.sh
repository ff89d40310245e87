#!/usr/bin/env bash
# The main job on the bundled sample: bootstrap .venv, then describe the sample bag.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
.venv/bin/occmae info bags/sample_vlp16
