#!/usr/bin/env bash
# Set up (if needed), then run the main job end to end at toy scale and print its results:
# a small dataset (worlds -> expert trajectories -> rendered images -> verified zarr shards), a
# world and the camera along a path past furniture, one Task B row and its DAN twin trained
# briefly (B3 independent, B4 end to end), both evaluated in closed loop beside the reference
# policies, and the results table. About 3-5 minutes after setup on 2 CPU cores.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
OUT=${OUT:-out/demo}
DANCTL=.venv/bin/danctl

# Toy scale (tests/test_demo_script.py runs these same settings): 20 training envs, a few
# hundred updates at most, evaluation in the first 10 of the 500 test envs, one episode each.
GEN_ARGS="--envs 20 --val 2 --test 10"
TRAIN_B3="--max-epochs 3 --epoch-batches 10"
TRAIN_B4="--max-epochs 3 --epoch-batches 3 --update trajectory"
EVAL_ENVS=10

STEP=0
step() { STEP=$((STEP + 1)); echo; echo "== demo step $STEP/8 ($SECONDS s): $*"; }

rm -rf "$OUT/runs"          # a rerun trains afresh; gen resumes (keeps) a finished dataset
mkdir -p "$OUT"
step "generate a toy dataset (20 train, 2 val, the first 10 test500 worlds)"
"$DANCTL" gen $GEN_ARGS -o "$OUT/data"
step "verify it and summarise it"
"$DANCTL" check "$OUT/data"
"$DANCTL" info "$OUT/data"
step "draw a world, and the robot's camera along a path past furniture (a desk, a cabinet, a bookshelf)"
"$DANCTL" show env --split test500 --index 2 -o "$OUT/env_test500_2.png"
"$DANCTL" show views --split test500 --index 2 --start 1,13,E --steps 12 -o "$OUT/views_test500_2.png"
step "train B3 (filter + planner, each model trained alone; toy: $TRAIN_B3)"
"$DANCTL" train --regime independent --arch B3 --data "$OUT/data" -o "$OUT/runs/B3__independent__s0" $TRAIN_B3 --no-progress
step "train B4, its DAN twin, end to end (toy: $TRAIN_B4)"
"$DANCTL" train --regime e2e --arch B4 --data "$OUT/data" -o "$OUT/runs/B4__e2e__s0" $TRAIN_B4 --no-progress
step "evaluate both in closed loop in the first $EVAL_ENVS test500 envs (B4 with a video of its own belief)"
"$DANCTL" eval --run "$OUT/runs/B3__independent__s0" --envs $EVAL_ENVS
"$DANCTL" eval --run "$OUT/runs/B4__e2e__s0" --envs $EVAL_ENVS --video 1
step "the A4 and B4 shipped in zoo/ (trained on 10,000 envs), in the same envs"
"$DANCTL" eval --run zoo/A4 --envs $EVAL_ENVS -o "$OUT/runs/zoo_A4/eval_test500"
"$DANCTL" eval --run zoo/B4 --envs $EVAL_ENVS -o "$OUT/runs/zoo_B4/eval_test500"
step "the reference rows in the same envs (and the Task D expert with the camera, one video)"
for p in expert optimal qmdp stay random; do
    "$DANCTL" eval --policy $p --task B --envs $EVAL_ENVS -o "$OUT/runs/ref_${p}_B/eval_test500"
done
"$DANCTL" eval --policy expert --task D --envs $EVAL_ENVS --video 1 -o "$OUT/runs/ref_expert_D/eval_test500"
step "the results table"
echo "TOY SCALE: trained on 20 envs for a few dozen updates (the paper: 10,000 envs to early stop),"
echo "evaluated in $EVAL_ENVS of the 500 test envs; the numbers show the pipeline runs, not the paper's results."
echo "The A4 and B4 rows trained on 10,000 envs are zoo/'s (their own test500 results: zoo/*/eval_test500/summary.json)."
"$DANCTL" table "$OUT"/runs/* --csv "$OUT/table.csv"
echo
echo "demo done in $SECONDS s: dataset $OUT/data, pictures $OUT/*.png, runs and eval results $OUT/runs/,"
echo "videos $OUT/runs/B4__e2e__s0/eval_test500/videos/ and $OUT/runs/ref_expert_D/eval_test500/videos/, table $OUT/table.csv"
