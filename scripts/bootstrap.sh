#!/usr/bin/env bash
# Create or refresh .venv from the project's own files. Idempotent: a second run with unchanged
# requirements only checks a stamp. torch==2.13.0 (CPU) goes in first and alone, so that nothing
# later pulls a multi-GB CUDA build in its place. Then tf2_msgs (the /tf message type, which PyPI lacks)
# is built from its definition into .venv (scripts/build_tf2_msgs.sh, about 20-40 s).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
stamp=.venv/.occmae-bootstrap
want=$(cat requirements.txt requirements-dev.txt setup.py package.xml scripts/build_tf2_msgs.sh interfaces/requirements-build.txt \
  interfaces/fix_python_includes.cmake interfaces/tf2_msgs/package.xml interfaces/tf2_msgs/CMakeLists.txt \
  interfaces/tf2_msgs/msg/TFMessage.msg | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -x .venv/bin/python ]; then
  exit 0
fi
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install --quiet torch==2.13.0
.venv/bin/python -m pip install --quiet -r requirements.txt -r requirements-dev.txt
.venv/bin/python -m pip install --quiet --no-deps -e .
scripts/build_tf2_msgs.sh
.venv/bin/python -c "import torch, spconv.pytorch, rosbags, mcap, rclpy, tf2_msgs.msg, occmae_core" \
  || { echo "bootstrap: the environment does not import; see the pip output above" >&2; exit 1; }
echo "$want" > "$stamp"
