"""Which path each fused kernel takes, C (``native``) or torch: the faster one, measured.

Why (ours): the C kernels are compiled for the machine at hand and usually run 2-15x faster
than the torch code they replace, but on a CPU or a ``-march`` target they were not tuned for
they can lose (a build for 16-float vectors ran 5x slower than torch on an AVX2 machine). So
at first use per machine the C and torch paths of each kernel are timed on a small fixed
problem, forward and backward, and the faster one is taken, per kernel:

    hf       the filter over a segment (``filter.hf_rollout`` with homogeneous kernels)
    hfq      whole trajectories of the filter with the QMDP read-out (``fused``)
    vi_hom   soft-max VI with homogeneous kernels (B4's planner)
    vi_het   soft-max VI with heterogeneous kernels (A4's VI-short)

The timing takes about 0.1-0.3 s in all: every kernel's two paths alternate over several
repetitions and the decision is the median of the per-repetition ratios, so a change in the
machine's load hits both paths alike. The decisions are cached beside the build (its name
carries the build's key, plus the CPU, the torch version and torch's thread count) and reused
by later processes.

``DANCTL_NATIVE`` forces the choice: ``0`` torch everywhere (nothing is built), ``1`` C wherever
it can run (float32 CPU tensors, the library loaded); unset or ``auto``: measured. Float64
tensors (gradcheck) and other devices always take the torch path. :func:`decisions` says, per
kernel, the path and why (the trainer records it in ``config.json`` and its log).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import torch
from torch import Tensor

from dan.cbuild import cpu_key
from dan.errors import DanError
from dan.training.algorithms import native

KERNELS = ("hf", "hfq", "vi_hom", "vi_het")
MODE_ENV = "DANCTL_NATIVE"


class _State(threading.local):
    forced: str | None = None             # "c" / "torch" while :func:`forced` is active


_STATE = _State()
_LOCK = threading.RLock()
_MEASURED: dict[tuple, dict] = {}         # per (build, threads): the decisions, measured or read once
_TIMING: list[Callable[[], dict[str, dict]]] = []  # the one timing function (:func:`measure_with`)


def mode() -> str:
    """``DANCTL_NATIVE``: "0", "1" or "auto" (unset)."""
    m = os.environ.get(MODE_ENV, "").strip() or "auto"
    if m not in ("0", "1", "auto"):
        raise DanError(f"{MODE_ENV}={m!r}: use 0 (torch everywhere), 1 (the C kernels everywhere) or auto "
                       f"(the faster, measured)")
    return m


@contextmanager
def forced(path: str) -> Iterator[None]:
    """Within the block (this thread), every kernel takes ``path`` ("c" where it can run, or
    "torch"), whatever was decided: for the measurement itself, benchmarks and tests."""
    if path not in ("c", "torch"):
        raise ValueError(f"path must be 'c' or 'torch', got {path!r}")
    before, _STATE.forced = _STATE.forced, path
    try:
        yield
    finally:
        _STATE.forced = before


def use(kernel: str, *tensors: Tensor) -> bool:
    """Whether ``kernel`` runs in C for these tensors: float32 on the CPU, the library loaded,
    and C forced or measured the faster."""
    if not all(t.dtype == torch.float32 and t.device.type == "cpu" for t in tensors):
        return False
    if _STATE.forced is not None:
        return _STATE.forced == "c" and native.library() is not None
    if native.library() is None:
        return False
    return decisions()[kernel]["path"] == "c"


def decisions(device: torch.device | str = "cpu") -> dict[str, dict]:
    """Per kernel ``{"path": "c" | "torch", "why": ...}`` (measured ones also carry the medians
    ``c_ms``, ``torch_ms`` and whether they were read from the cache) for tensors on ``device``."""
    if torch.device(device).type != "cpu":
        return {k: {"path": "torch", "why": f"the C kernels are CPU-only (device {device})"} for k in KERNELS}
    m = mode()
    if native.library() is None:
        return {k: {"path": "torch", "why": f"no C kernels: {native.reason()}"} for k in KERNELS}
    if m == "1":
        return {k: {"path": "c", "why": f"forced by {MODE_ENV}=1"} for k in KERNELS}
    key = (native.march(), str(native.build().artifact()), torch.get_num_threads())
    with _LOCK:
        if key not in _MEASURED:
            _MEASURED[key] = _cached_or_measured(_cache_file())
        return _MEASURED[key]


def summary(d: dict[str, dict]) -> str:
    """One line for a log: ``hf c (c measured 3.1x torch), ...``."""
    return ", ".join(f"{k} {v['path']} ({v['why']}{', cached' if v.get('cached') else ''})" for k, v in d.items())


def _cache_file() -> Path | None:
    so = native.build().artifact()
    if so is None:
        return None
    # The timing depends on the machine even where the build does not (a named -march target).
    key = cpu_key() + f"|torch {torch.__version__}|threads {torch.get_num_threads()}".encode()
    return so.with_name(f"{so.stem}.paths-{hashlib.sha256(key).hexdigest()[:12]}.json")


def _cached_or_measured(path: Path | None) -> dict[str, dict]:
    if path is not None:
        try:
            d = json.loads(path.read_text())["kernels"]
            if all(d.get(k, {}).get("path") in ("c", "torch") for k in KERNELS):
                return {k: d[k] | {"cached": True} for k in KERNELS}
        except (OSError, ValueError, KeyError, TypeError):
            pass                              # absent or damaged: measure again
    d = measure()
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile("w", dir=path.parent, suffix=".tmp", delete=False) as f:
                json.dump({"kernels": d, "measured": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "torch": torch.__version__,
                           "threads": torch.get_num_threads(), "march": native.march()}, f, indent=1)
            os.replace(f.name, path)          # whole or not at all: processes may race
        except OSError:
            pass                              # a read-only cache: measured again next time
    return {k: v | {"cached": False} for k, v in d.items()}


def measure_with(fn: Callable[[], dict[str, dict]]) -> None:
    """Set how the kernels are timed (:func:`dan.training.algorithms.timing.measure`, set by
    the package when it is first imported): the timing runs the kernels, which ask :func:`use`,
    so it sits above them and is handed down rather than imported."""
    _TIMING[:] = [fn]


def measure() -> dict[str, dict]:
    """Per kernel, the measured path and why (the timing set by :func:`measure_with`)."""
    if not _TIMING:
        raise RuntimeError("no kernel timing set: import dan.training.algorithms first")
    return _TIMING[0]()


__all__ = ["KERNELS", "mode", "forced", "use", "decisions", "summary", "measure", "measure_with"]
