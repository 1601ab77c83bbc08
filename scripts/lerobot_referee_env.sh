#!/usr/bin/env bash
# Builds the test-only referee environment for the LeRobot v3.0 export (issue 27): the
# standalone lerobot-dataset package (module `ledataset`) in its own virtual environment,
# since its torchvision does not import beside our CPU torch 2.13.0. Built once at
# .venv-lerobot/ (or $1); reused when its python already imports ledataset.
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${1:-.venv-lerobot}"
if [ -x "$venv/bin/python" ] && "$venv/bin/python" -c "import ledataset" 2>/dev/null; then
  echo "lerobot referee env: reusing $venv"
  exit 0
fi
rm -rf "$venv"
python -m venv "$venv"
"$venv/bin/pip" install -q torch==2.14.1 torchvision==0.29.1
"$venv/bin/pip" install -q lerobot-dataset==0.4.4
"$venv/bin/python" -c "import ledataset" && echo "lerobot referee env: built $venv"
