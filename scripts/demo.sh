#!/usr/bin/env bash
# Sets everything up from zero (venv, pinned packages) and runs the quick demo: generate SimB, train two contrasting
# study cells on a small CPU budget, evaluate both, print P1/P2 side by side and draw predicted trajectories.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
exec simb demo "$@"
