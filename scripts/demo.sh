#!/usr/bin/env bash
# Installs the package into .venv and runs the main job on the embedded default:
# trains the demo config (synthetic scenes, built-in 4-camera rig, procedural
# poses: no downloads) and evaluates it on held-out synthetic scenes. Rerunning
# resumes from runs/demo. Extra arguments go to train.py.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export JAX_PLATFORMS="${JAX_PLATFORMS:-cpu}"
exec .venv/bin/python train.py --config configs/demo.py --workdir runs/demo "$@"
