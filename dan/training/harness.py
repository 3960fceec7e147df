"""What both regimes' loops share: a resumable batch stream and the per-epoch bookkeeping.

:class:`BatchStream` turns a loader dataset (``TrajectorySegments`` / ``IndependentTuples``)
into an endless stream of shuffled passes; its position (pass, batches taken in that pass) is
saved in every checkpoint, and after a resume the pass is replayed up to that position, so the
data order is exactly the uninterrupted run's. The worker count is part of the order (shards
are split among workers), which is why ``--workers`` is fixed per run.

:class:`Run` holds a run's metrics rows, the best model of the current phase (a curriculum
stage or, in the independent regime, one model), and writes ``last.pt`` after every epoch:
the module, the best state, optimizer, early stopping, stream, RNG states and the rows. A
phase is resumed from the checkpoint if it is the one that was running, skipped if finished.
"""

from __future__ import annotations

import functools
import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from dan.procs import die_with_parent
from dan.training.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from dan.training.rundir import BEST, LAST, SNAPSHOTS, RunDir
from dan.training.schedule import EarlyStopping


class BatchStream:
    """Endless shuffled passes over ``dataset`` (which has ``set_epoch``), resumable exactly."""

    def __init__(self, dataset, workers: int = 0):
        self.dataset, self.workers = dataset, workers
        self.pass_, self.offset = 0, 0
        self._it: Iterator | None = None

    def _open(self) -> None:
        self.dataset.set_epoch(self.pass_)
        # a killed trainer takes its loader workers along (the pid: see die_with_parent)
        init = functools.partial(die_with_parent, os.getpid()) if self.workers else None
        loader = DataLoader(self.dataset, batch_size=None, num_workers=self.workers, worker_init_fn=init)
        self._it = iter(loader)
        for _ in range(self.offset):  # replay to the saved position (resume)
            next(self._it)

    def _next(self) -> dict | None:
        """The next batch of the current pass, or None at its end (then the next pass begins)."""
        if self._it is None:
            self._open()
        try:
            b = next(self._it)
        except StopIteration:
            self.pass_, self.offset, self._it = self.pass_ + 1, 0, None
            return None
        self.offset += 1
        return b

    def take(self, n: int) -> Iterator[dict]:
        """``n`` batches (crossing into the next pass as needed); ``n = 0``: the rest of the
        current pass (a whole pass when it has not begun)."""
        if n == 0:
            while (b := self._next()) is not None:
                yield b
            return
        for _ in range(n):
            b = self._next()
            if b is None:  # the pass ended: the next one begins
                b = self._next()
                if b is None:
                    raise RuntimeError("the training loader yields no batches")
            yield b

    def state_dict(self) -> dict[str, int]:
        return {"pass": self.pass_, "offset": self.offset}

    def load_state_dict(self, d: dict[str, int]) -> None:
        self.pass_, self.offset, self._it = int(d["pass"]), int(d["offset"]), None

    def close(self) -> None:
        self._it = None


@dataclass
class Phase:
    """One trained unit with its own early stop: a curriculum stage or an independent model."""

    index: int
    name: str
    optimizer: torch.optim.Optimizer
    stopping: EarlyStopping
    stream: BatchStream
    base_lr: float
    best_state: dict[str, torch.Tensor] | None = None
    done: bool = False
    t0: float = field(default_factory=time.perf_counter)


class Run:
    """A run's rows, best model and checkpoints over its phases. ``net``: the whole module."""

    def __init__(self, rundir: RunDir, arch: str, net: torch.nn.Module, max_epochs: int | None,
                 np_rng: np.random.Generator | None = None, writer: bool = True, snapshots: bool = False):
        self.rd, self.arch, self.net, self.max_epochs, self.np_rng = rundir, arch, net, max_epochs, np_rng
        self.snapshots = snapshots  # keep each epoch's whole model (snapshots/<phase>-<epoch>.pt)
        self.writer = writer        # False on DDP ranks other than 0: they keep the same state, write nothing
        self.rows: list[dict[str, Any]] = []
        self.steps = 0              # optimizer updates so far (all phases)
        self.wall = 0.0             # training wall seconds before this process (resumes add up)
        self.cpu = 0.0              # and CPU seconds of the training process (the clock load does not stretch)
        self._t_start, self._c_start = time.perf_counter(), time.process_time()
        self._ckpt: dict[str, Any] | None = None
        self.extra: dict[str, Any] = {}  # regime-specific state saved with every checkpoint

    # --- resume -------------------------------------------------------------------------------
    def load(self) -> None:
        """Read last.pt (``--resume``): module weights, rows, counters; phases resume lazily."""
        ck = load_checkpoint(self.rd.path / LAST, arch=self.arch, model=self.net, kind="last")
        self.net.load_state_dict(ck["model"])
        self.rows, self.steps, self.wall = list(ck["rows"]), int(ck["steps"]), float(ck["wall_s"])
        self.cpu = float(ck.get("cpu_s", 0.0))
        self.extra = dict(ck.get("extra", {}))
        self._ckpt = ck
        set_rng_state(ck["rng"], self.np_rng)  # the next phase (if this one was done) starts from here
        if self.writer:
            self.rd.write_metrics(self.rows)  # drop rows written after the checkpoint (none: rows live in it)

    def phase_finished(self, index: int) -> bool:
        ck = self._ckpt
        return ck is not None and (ck["phase"] > index or (ck["phase"] == index and ck["phase_done"]))

    def begin(self, phase: Phase) -> Phase:
        """Restore ``phase`` from the checkpoint when it is the one that was running."""
        ck = self._ckpt
        if ck is not None and ck["phase"] == phase.index and not ck["phase_done"]:
            phase.optimizer.load_state_dict(ck["optimizer"])
            phase.stopping.load_state_dict(ck["early_stop"])
            phase.stream.load_state_dict(ck["stream"])
            phase.best_state = ck["best_model"]
            set_rng_state(ck["rng"], self.np_rng)
            self.rd.info(f"resumed {phase.name} after epoch {phase.stopping.epoch}")
        else:
            self.rd.info(f"phase {phase.name} begins")
        return phase

    def epochs_left(self, phase: Phase) -> bool:
        if phase.stopping.stopped:
            return False
        return self.max_epochs is None or phase.stopping.epoch < self.max_epochs

    # --- one epoch ------------------------------------------------------------------------------
    def end_epoch(self, phase: Phase, train: dict[str, float], val: dict[str, float], epoch_s: float) -> str:
        """Early stopping on ``val["loss"]``, lr decay, best model, metrics row, checkpoint."""
        es = phase.stopping
        event = es.step(val["loss"])
        if event == "improved":
            phase.best_state = _cpu_copy(self.net.state_dict())
        elif event == "decay":
            for g in phase.optimizer.param_groups:
                g["lr"] = phase.base_lr * es.lr_scale
        row = {"stage": phase.name, "epoch": es.epoch, "step": self.steps, "event": event,
               "lr": phase.optimizer.param_groups[0]["lr"], "epoch_s": epoch_s, "wall_s": self.wall_s(),
               "cpu_s": self.cpu_s()}
        row.update({f"train/{k}": v for k, v in train.items()})
        row.update({f"val/{k}": v for k, v in val.items()})
        self.rows.append(row)
        self.rd.info(" ".join(f"{k}={_short(v)}" for k, v in row.items()))
        if self.writer:
            self.rd.epoch_line(row)
        self.rd.scalars(row, self.steps)
        if event == "improved" and self.writer:
            save_checkpoint(self.rd.path / BEST, {"model": phase.best_state, "stage": phase.name,
                                                  "epoch": es.epoch}, self.arch, kind="best")
        if self.snapshots and self.writer:
            # the whole module as this epoch left it: in the last phase a complete model (the earlier
            # phases' best states are loaded), which `danctl select` can drive in closed loop
            (self.rd.path / SNAPSHOTS).mkdir(exist_ok=True)
            save_checkpoint(self.rd.path / SNAPSHOTS / snapshot_name(phase.name, es.epoch),
                            {"model": _cpu_copy(self.net.state_dict()), "stage": phase.name, "epoch": es.epoch,
                             "val_loss": float(val["loss"])}, self.arch, kind="best")
        done = not self.epochs_left(phase)
        if done:
            self._finish(phase)
        self._save(phase, done)
        return event

    def _finish(self, phase: Phase) -> None:
        """Keep the best-validation model of the phase."""
        if phase.best_state is not None:
            self.net.load_state_dict(phase.best_state)
        phase.done = True
        phase.stream.close()
        self.rd.info(f"phase {phase.name} done: best val loss {phase.stopping.best:.6g} at epoch "
                     f"{phase.stopping.best_epoch}")

    def _save(self, phase: Phase | None, done: bool) -> None:
        """last.pt and metrics.csv. ``phase`` None: a run with no phase of its own (see :meth:`complete`)."""
        if not self.writer:
            return
        payload = {"model": self.net.state_dict(), "phase": -1, "phase_name": None, "phase_done": done,
                   "optimizer": None, "early_stop": None, "stream": None, "best_model": None}
        if phase is not None:
            payload.update(phase=phase.index, phase_name=phase.name, optimizer=phase.optimizer.state_dict(),
                           early_stop=phase.stopping.state_dict(), stream=phase.stream.state_dict(),
                           best_model=phase.best_state)
        payload.update(rng=rng_state(self.np_rng), rows=self.rows, steps=self.steps, wall_s=self.wall_s(),
                       cpu_s=self.cpu_s(), extra=self.extra)
        save_checkpoint(self.rd.path / LAST, payload, self.arch, kind="last")
        self.rd.write_metrics(self.rows)

    def complete(self) -> None:
        """The run is over: best.pt = the final composed model (the best of each phase). A run
        that trained no phase (C1: every model reused or shared) gets its checkpoint here, whole."""
        self.extra["complete"] = True
        if not self.writer:
            return
        if (self.rd.path / LAST).is_file():
            ck = load_checkpoint(self.rd.path / LAST, arch=self.arch, kind="last")
            ck["extra"] = self.extra
            save_checkpoint(self.rd.path / LAST, {k: v for k, v in ck.items()
                                                  if k not in ("format", "version", "arch", "kind")}, self.arch)
        else:
            self._save(None, True)
        save_checkpoint(self.rd.path / BEST, {"model": _cpu_copy(self.net.state_dict()), "stage": "final",
                                              "epoch": -1}, self.arch, kind="best")
        self.rd.info(f"run complete: {len(self.rows)} epochs, {self.steps} updates, {self.wall_s():.1f} s")

    @property
    def was_complete(self) -> bool:
        return bool(self.extra.get("complete"))

    def wall_s(self) -> float:
        return self.wall + (time.perf_counter() - self._t_start)

    def cpu_s(self) -> float:
        return self.cpu + (time.process_time() - self._c_start)


def snapshot_name(phase: str, epoch: int) -> str:
    """File name of phase ``phase``'s model after epoch ``epoch`` under snapshots/."""
    return f"{phase}-{epoch:04d}.pt"


def _cpu_copy(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().to("cpu", copy=True) for k, v in state.items()}


def _short(v: Any) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.5g}"
    return str(v)
