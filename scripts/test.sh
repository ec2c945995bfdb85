#!/usr/bin/env bash
# Sets everything up from zero (venv, pinned packages, and the cluster, rpin and tensorboard extras so the Ray
# executor's, the RPIN export's and the TensorBoard logger's tests run) and runs the default test suite on both cores.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --cluster --rpin --tensorboard
. .venv/bin/activate
# loadgroup: tests marked xdist_group (the Ray tests, which share one Ray instance) stay on one worker; the rest as before.
exec python -m pytest -n 2 --dist loadgroup -q "$@"
