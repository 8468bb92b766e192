#!/usr/bin/env bash
# Installs the package with its test extra into .venv and runs the default suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh test,bench-torch
export JAX_PLATFORMS="${JAX_PLATFORMS:-cpu}"
exec .venv/bin/python -m pytest -q -m "not slow" "$@"
