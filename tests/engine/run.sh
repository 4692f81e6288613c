#!/usr/bin/env bash
# The compose farm on a real Docker engine: build the images, run the farm, scale it, kill parts
# of it, CURVE, down -v (the checks are tests/engine/test_engine.py, pytest marker `engine`).
#
#   sudo tests/engine/run.sh            # .ci/run runs it after the unit tests
#
# What it needs it sets up, and undoes what it started (tests/engine/engine.sh): the engine
# (Debian's docker.io and Compose v2 where missing; a private dockerd where none answers, stopped
# by its pid when this script ends, however it ends) and, where no registry is reachable, the
# bases from Debian's packages and a CPU-only trainer. Then, on the same engine and bases, the
# SLURM farm on a cluster of containers (tests/cluster/run.sh; HINTED_CLUSTER=0 skips it).
set -euo pipefail
cd "$(dirname "$0")/../.."
ROOT=$PWD
PY=${PYTHON:-$ROOT/.venv/bin/python}
say() { echo "engine: $*"; }
# shellcheck source=tests/engine/engine.sh
source tests/engine/engine.sh

say "checks (bases: $HINTED_GENERATOR_BASE, $HINTED_TRAINER_BASE; torch: $HINTED_TRAINER_TORCH)"
timeout --signal=INT 1200 "$PY" -m pytest -m engine tests/engine -p no:cacheprovider -v

# the SLURM farm across a cluster of containers, on this engine and its bases (tests/cluster/run.sh)
if [ "${HINTED_CLUSTER:-1}" != 0 ]; then
    bash tests/cluster/run.sh
fi
