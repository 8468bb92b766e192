#!/usr/bin/env bash
# Installs the package into .venv and runs the main job on the embedded default
# (synthetic scenes, built-in camera rig, no downloads).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export JAX_PLATFORMS="${JAX_PLATFORMS:-cpu}"
exec .venv/bin/python -m vtp_jax.demo "$@"
