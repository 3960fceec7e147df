#!/usr/bin/env bash
# Set up (if needed) and run the main job at toy scale, printing its results:
# a small dataset (worlds -> expert trajectories -> rendered images -> verified zarr shards),
# its check and summary, and pictures of a world and of the camera along a path.
# then closed-loop evaluation of the reference policies and the results table.
# Training joins this run when its stage lands.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
OUT=${OUT:-out/demo}
mkdir -p "$OUT"
DANCTL=.venv/bin/danctl
"$DANCTL" gen --envs 20 --val 2 --test 10 -o "$OUT/data"
"$DANCTL" check "$OUT/data"
"$DANCTL" info "$OUT/data"
"$DANCTL" show env --split test500 --index 0 -o "$OUT/env_test500_0.png"
# a path along which furniture comes into view (a desk, a cabinet, a bookshelf)
"$DANCTL" show views --split test500 --index 2 --start 1,13,E --steps 12 -o "$OUT/views_test500_2.png"
"$DANCTL" expert solve --split test500 --index 0 --episode 0
# closed loop in the first 10 test500 envs (toy scale): the reference rows of Task B, then the table
rm -rf "$OUT/runs"
"$DANCTL" eval --split test500 --policy expert --task B --envs 10 --out "$OUT/runs/ref_expert_B/eval_test500"
"$DANCTL" eval --split test500 --policy optimal --task B --envs 10 --out "$OUT/runs/ref_optimal_B/eval_test500"
"$DANCTL" eval --split test500 --policy stay --task B --envs 10 --out "$OUT/runs/ref_stay_B/eval_test500"
"$DANCTL" eval --split test500 --policy expert --task D --envs 10 --video 1 --out "$OUT/runs/ref_expert_D/eval_test500"
echo "toy scale: 10 of the 500 test envs, 1 episode each"
"$DANCTL" table "$OUT"/runs/* --csv "$OUT/table.csv"
echo "demo: dataset in $OUT/data, pictures in $OUT/, eval results in $OUT/runs/, video $OUT/runs/ref_expert_D/eval_test500/videos/"
