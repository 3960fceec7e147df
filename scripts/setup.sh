#!/usr/bin/env bash
# Set up a bare machine: system GL libraries for off-screen MuJoCo, a virtual environment,
# and the package with its test, ray and tensorboard extras (EXTRAS=... to choose others) in .venv
# (VENV=DIR for another). Safe to rerun: each step is skipped when done.
set -euo pipefail
cd "$(dirname "$0")/.."

need_pkgs=()
ldconfig -p | grep -q 'libEGL.so.1' || need_pkgs+=(libegl1)
ldconfig -p | grep -q 'libOSMesa.so' || need_pkgs+=(libosmesa6)
[ -e /usr/lib/x86_64-linux-gnu/dri/swrast_dri.so ] || [ -e /usr/lib/aarch64-linux-gnu/dri/swrast_dri.so ] \
    || ls /usr/lib/*/dri/*swrast* >/dev/null 2>&1 || need_pkgs+=(libgl1-mesa-dri)
if [ ${#need_pkgs[@]} -gt 0 ]; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "setup: installing ${need_pkgs[*]} for off-screen MuJoCo" >&2
        apt-get update -qq >/dev/null
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_pkgs[@]}" >/dev/null
    else
        echo "setup: off-screen MuJoCo needs system libraries; run:" >&2
        echo "    sudo apt-get install -y ${need_pkgs[*]}" >&2
        exit 1
    fi
fi
# A C compiler for the fused training kernels (dan/training/algorithms/native.c, built on first use).
# Optional: without one training takes the torch path (same results, ~3x slower), so a failure here
# is a note, not an error.
if ! command -v cc >/dev/null && ! command -v gcc >/dev/null; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "setup: installing gcc for the fused training kernels (optional)" >&2
        { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq gcc; } >/dev/null 2>&1 \
            || echo "setup: gcc could not be installed; training will use the torch path" >&2
    else
        echo "setup: no C compiler: training will use the torch path (install gcc for ~3x faster steps)" >&2
    fi
fi

# A line every 15 s while a long step runs: pip prints nothing while it unpacks and installs
# (about 1.5 min for torch and the rest), and creating the venv can take a minute on a busy machine.
heartbeat() {
    local what=$1 t0=$SECONDS
    while sleep 15; do echo "setup: ... still $what ($((SECONDS - t0)) s)" >&2; done
}
run_with_heartbeat() {
    local what=$1; shift
    heartbeat "$what" &
    local hb=$!
    local rc=0
    "$@" || rc=$?
    kill "$hb" 2>/dev/null || true
    wait "$hb" 2>/dev/null || true
    return "$rc"
}

PY=${PYTHON:-python3}
"$PY" -c 'import sys; assert sys.version_info >= (3, 11), sys.version' \
    || { echo "setup: Python >= 3.11 is required (set PYTHON=...)" >&2; exit 1; }
VENV=${VENV:-.venv}
extras_given=${EXTRAS:-}
EXTRAS=${EXTRAS:-test,ray,tensorboard}
if [ ! -x "$VENV/bin/python" ]; then
    echo "setup: creating the virtual environment $VENV" >&2
    run_with_heartbeat "creating $VENV" "$PY" -m venv "$VENV"
fi
stamp=$VENV/.danctl-installed
want=$( (cat pyproject.toml scripts/constraints.txt; echo "$extras_given") | sha256sum | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    echo "setup: installing danctl and its dependencies into $VENV (a few minutes on a fresh machine;" \
         "pip's progress follows)" >&2
    # torch's CPU wheel, not PyPI's multi-GB CUDA build: PyTorch's CPU index as an index option,
    # when it answers within 5 s (TORCH_INDEX= to skip it; a machine without it uses pip's own sources).
    TORCH_INDEX=${TORCH_INDEX-https://download.pytorch.org/whl/cpu}
    index_opt=()
    if [ -n "$TORCH_INDEX" ] && "$PY" -c 'import sys, urllib.request; urllib.request.urlopen(sys.argv[1] + "/torch/", timeout=5)' \
            "$TORCH_INDEX" >/dev/null 2>&1; then
        index_opt=(--extra-index-url "$TORCH_INDEX")
    else
        echo "setup: PyTorch's CPU index is not reachable; torch comes from pip's configured sources" >&2
    fi
    # Not -q: a silent install of torch, mujoco and the rest looked hung for minutes.
    # The ray extra too, so the tests of `danctl gen --executor ray` run (in CI as well).
    run_with_heartbeat "installing (pip is silent while it unpacks packages)" \
        "$VENV/bin/python" -m pip install --disable-pip-version-check --progress-bar on "${index_opt[@]}" \
        -c scripts/constraints.txt -e ".[$EXTRAS]" >&2 || true
    mods="dan, torch, mujoco, zarr, gymnasium"
    case ",$EXTRAS," in *,ray,*) mods="$mods, ray" ;; esac
    "$VENV/bin/python" -c "import $mods" || { echo "setup: installation failed" >&2; exit 1; }
    "$VENV/bin/python" -c "import torch; print('setup: torch', torch.__version__, 'CUDA build' if torch.version.cuda else 'CPU build')" >&2
    echo "$want" > "$stamp"
fi
