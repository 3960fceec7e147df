"""``train(cfg)``: the one entry of `danctl train` (both regimes, fresh or resumed).

It refuses what the configuration alone rules out, then runs the row: the unstructured
baselines first search N x L x D (:mod:`dan.training.search`); every other row is prepared and
executed as one run (:mod:`dan.training.runner`: every refusal before anything is written, then
the independent models, the C / C* controller and the e2e curriculum).
"""

from __future__ import annotations

import ctypes
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch

from dan.errors import DanError
from dan.training import distributed
from dan.training.archs import admitted_regime
from dan.training.config import TrainConfig, resolve_device
from dan.training.runner import Prepared, execute, load_spec, prepare
from dan.training.search import train_with_search


@contextmanager
def denormals_flushed(on: bool) -> Iterator[None]:
    """Run the block with denormal floats flushed to zero (``TrainConfig.flush_denormal``), then
    restore the process default (off): numpy and the simulators use the same CPU flags, and the
    datasets' bytes are defined without flushing. The flag is per thread; torch's intra-op
    threads inherit it when they are created (at the run's first parallel op)."""
    torch.set_flush_denormal(on)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


def keep_freed_memory() -> bool:
    """Ask the C library's allocator (glibc malloc) to keep freed memory for reuse: no trimming
    of the heap back to the OS, and blocks up to 32 MiB (glibc's largest threshold) from the heap
    instead of fresh mmaps. A training step allocates and frees about the same memory every batch;
    handing it back and page-faulting it in again cost ~10 % of a trained B4 step (measured,
    benchmarks/train.py --baseline-rev). Results are unchanged; the process keeps its peak
    memory. Returns False where the allocator is not glibc's (nothing is changed there)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3            # glibc's malloc.h
    return bool(mallopt(M_TRIM_THRESHOLD, 1 << 30)) and bool(mallopt(M_MMAP_THRESHOLD, 32 << 20))


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Train (or resume) one run; returns a summary (run directory, epochs, best validation loss)."""
    cfg.validate()
    keep_freed_memory()
    with denormals_flushed(cfg.flush_denormal):
        return _train(cfg)


def _train(cfg: TrainConfig) -> dict[str, Any]:
    spec = load_spec(cfg)
    if spec.unstructured is None and (cfg.search_grid is not None or cfg.search_envs is not None):
        raise DanError(f"--search-grid / --search-envs are for the unstructured rows (U-A ... U-D); {spec.id} has "
                       f"no N x L x D search")
    want = admitted_regime(spec)
    if cfg.regime != want:
        raise DanError(f"architecture {spec.id} ({spec.architecture}) trains with --regime {want}, not {cfg.regime}")
    ddp = cfg.ddp or distributed.torchrun_env()
    if ddp and cfg.regime != "e2e":
        raise DanError("data-parallel training (torchrun, --ddp) is for --regime e2e; the independent regime's "
                       "models are small: train them in one process")
    if spec.unstructured is not None and cfg.search_epochs > 0:
        if ddp:
            raise DanError(f"{spec.id}: the unstructured search runs in one process; run it without torchrun/--ddp")
        return train_with_search(cfg, spec)
    dist = distributed.setup(cfg.ddp, resolve_device(cfg.device))  # one process unless torchrun started several
    try:
        return execute(prepare(cfg, spec, dist=dist))
    finally:
        distributed.teardown(dist)


__all__ = ["train", "prepare", "execute", "Prepared", "load_spec", "admitted_regime", "denormals_flushed"]
