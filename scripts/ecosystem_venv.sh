#!/usr/bin/env bash
# A separate virtual environment with danctl beside LeRobot and robomimic, where the tests that
# read our exports with those packages' own loaders run instead of skipping:
#   tests/datasets/test_lerobot_export.py   LeRobotDataset loads `export --format lerobot`
#   tests/eval/test_export_rollouts.py, tests/eval/test_gym_compat.py
#                                           robomimic's create_env_from_metadata rolls out the HDF5 export
# Usage: bash scripts/ecosystem_venv.sh DIR, then DIR/bin/python -m pytest -q those files.
#
# Neither package can be installed with its declared dependencies beside a CPU torch 2.13:
# lerobot 0.4.4 (the last release for Python 3.11; the 0.4 series reads and writes dataset format
# v3.0) requires torch<2.11 and torchvision<0.26, and on Linux PyPI's torch of those versions is
# the CUDA build (several GB); robomimic 0.3.0 requires egl_probe (built with cmake against GL).
# So both come with --no-deps, after the runtime dependencies their dataset and env modules import.
# lerobot's dataset module imports torchvision, which must be built for the torch beside it: PyPI's
# Linux torchvision wheels are linked against CUDA torch (libc10_cuda.so). Where PyTorch's CPU index
# is reachable, its CPU torchvision goes beside danctl's CPU torch; elsewhere PyPI's matched pair
# (TORCH_PAIR, torch 2.14.1 + torchvision 0.29.1: the CUDA build, about 5.5 GB in the venv, which
# runs on the CPU) replaces the CPU torch in this venv.
set -euo pipefail
cd "$(dirname "$0")/.."
DIR=${1:?usage: bash scripts/ecosystem_venv.sh DIR}
LEROBOT=${LEROBOT:-lerobot==0.4.4}
ROBOMIMIC=${ROBOMIMIC:-robomimic==0.3.0}

# danctl, its test extra and the CPU torch of scripts/constraints.txt, as scripts/setup.sh installs them
VENV=$DIR EXTRAS=test bash scripts/setup.sh
TORCH_INDEX=${TORCH_INDEX-https://download.pytorch.org/whl/cpu}
index_opt=()
if [ -n "$TORCH_INDEX" ] && "$DIR/bin/python" -c 'import sys, urllib.request; urllib.request.urlopen(sys.argv[1] + "/torchvision/", timeout=5)' \
        "$TORCH_INDEX" >/dev/null 2>&1; then
    index_opt=(--extra-index-url "$TORCH_INDEX")
fi
pip=("$DIR/bin/python" -m pip install --disable-pip-version-check -q)
if [ ${#index_opt[@]} -gt 0 ]; then
    # torchvision: the release built for the constrained CPU torch
    "${pip[@]}" -c scripts/constraints.txt "${index_opt[@]}" torchvision
else
    read -r -a pair <<< "${TORCH_PAIR:-torch==2.14.1 torchvision==0.29.1}"
    "${pip[@]}" "${pair[@]}"
fi
# The rest: lerobot's own ranges (torch stays as installed above: each admits it)
"${pip[@]}" "datasets>=4,<5" "huggingface-hub>=0.34.2,<0.36" "accelerate>=1.10,<2" "av>=15,<16" "gym==0.26.2" termcolor
"${pip[@]}" --no-deps "$LEROBOT" "$ROBOMIMIC"
"$DIR/bin/python" -c 'import torchvision' 2>/dev/null || {
    echo "ecosystem_venv: torchvision does not load beside torch $("$DIR/bin/python" -c 'import torch; print(torch.__version__)')" \
         "(each must be built for the other): lerobot cannot import here" >&2; exit 1; }
"$DIR/bin/python" - <<'EOF'
import importlib.metadata as m, torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: F401
import robomimic.utils.env_utils  # noqa: F401
print("ecosystem venv:", ", ".join(f"{p} {m.version(p)}" for p in ("lerobot", "robomimic", "gym", "datasets", "torch")),
      "(CUDA build)" if torch.version.cuda else "(CPU build)")
EOF
