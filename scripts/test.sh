#!/usr/bin/env bash
# Installs the package with its test extra into .venv and runs the default suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh test,bench-torch
export JAX_PLATFORMS="${JAX_PLATFORMS:-cpu}"
# Two workers (pytest-xdist), one test file each at a time so module fixtures (a trained
# smoke checkpoint) are built once: most of the suite is XLA compilation, which is
# single-threaded, so this halves the wall time on two cores.
exec .venv/bin/python -m pytest -q -m "not slow" -n "${VTP_TEST_WORKERS:-2}" --dist loadfile "$@"
