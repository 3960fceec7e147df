#!/usr/bin/env bash
# Set up (if needed) and run the main job at toy scale, printing its results.
# Today: worlds of each split drawn as pictures. Grows into gen -> train -> eval.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
OUT=${OUT:-out/demo}
mkdir -p "$OUT"
DANCTL=.venv/bin/danctl
for split in train val test500; do
    for index in 0 1; do
        "$DANCTL" show env --split "$split" --index "$index" -o "$OUT/env_${split}_${index}.png"
    done
done
echo "demo: pictures in $OUT/"
