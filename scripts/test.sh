#!/usr/bin/env bash
# Set up (if needed) and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
# One pytest worker per core, at most 4 (each holds its own torch); -n 0 runs in this process.
# Arguments after ours win (e.g. bash scripts/test.sh -n 0 tests/sim).
cores=$(.venv/bin/python -c 'import os; print(len(os.sched_getaffinity(0)))')
workers=$(( cores < 2 ? 0 : (cores > 4 ? 4 : cores) ))
exec .venv/bin/python -m pytest -q -n "$workers" "$@"
