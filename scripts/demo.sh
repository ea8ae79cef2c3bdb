#!/usr/bin/env bash
# The README's first command: install into .venv (torch pinned to the CPU build) and run one
# simulated handover end to end. Extra arguments go to `handover demo` (try --help).
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e '.[all]'
export MUJOCO_GL=egl LP_NUM_THREADS=1
exec .venv/bin/handover demo "$@"
