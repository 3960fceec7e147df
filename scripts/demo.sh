#!/usr/bin/env bash
# Set up (if needed) and run the main job at toy scale, printing its results:
# a small dataset (worlds -> expert trajectories -> rendered images -> verified zarr shards),
# its check and summary, and pictures of a world and of the camera along a path.
# Training and evaluation join this run when their stages land.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
OUT=${OUT:-out/demo}
mkdir -p "$OUT"
DANCTL=.venv/bin/danctl
"$DANCTL" gen --envs 20 --val 2 --test 10 --out "$OUT/data"
"$DANCTL" check "$OUT/data"
"$DANCTL" info "$OUT/data"
"$DANCTL" show env --split test500 --index 0 -o "$OUT/env_test500_0.png"
"$DANCTL" show views --split test500 --index 0 -o "$OUT/views_test500_0.png"
"$DANCTL" expert solve --split test500 --index 0 --episode 0
echo "demo: dataset in $OUT/data, pictures in $OUT/"
