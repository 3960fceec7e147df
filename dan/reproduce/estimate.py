"""CPU time of a plan's steps, from measured throughput.

A step's training is its phases (the models trained alone, T, R, Z, its C or C*, then its
curriculum's stages), each ``epochs x epoch_batches`` batches; its evaluation is test500's envs.
The CPU seconds per batch of each (task, phase) come, best first, from: the run directories
already in ``out`` and the shipped ``zoo/`` (``metrics.csv``'s ``cpu_s`` per epoch, times the
run's processes), then the figures of ``benchmarks/README.md`` (one thread, batch 100), then an
assumption, and each estimate says which. A phase with no epoch cap is counted at
:data:`EARLY_STOP_EPOCHS`.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass
from pathlib import Path

from dan.errors import DanError
from dan.eval.journal import episodes_done
from dan.safeio import read_json
from dan.sim import task_spec
from dan.training.archs import DEFAULT_SARSOP_TRIALS
from dan.training.rundir import read_metrics

from dan.reproduce.plan import Step

# Measured at full scale: A4 stopped after 217 epochs, B4 (two stages) after 466 (docs/results.md).
EARLY_STOP_EPOCHS = 220
# CPU s per training batch (batch 100; the independent models 256 tuples), 1 thread: (figure, source).
BENCHMARKS: dict[str, tuple[float, str]] = {
    "e2e-state": (0.094, "benchmark"),        # A4, whole batch fused: 0.047 per 50 trajectories
    "e2e-bits": (0.104, "benchmark"),         # B4, whole batch fused: 0.052 per 50
    "e2e-bits-loop": (0.42, "benchmark"),     # B4 through the segment loop (LSTM controllers, f-HF)
    "e2e-image-C": (10.2, "benchmark"),       # C5's image stage
    "e2e-image-D": (15.8, "benchmark"),       # D10's image stage
    "alone": (0.14, "benchmark"),             # T, R, Z: zoo/B3's 13-15 CPU s per epoch of 100 batches
    "controller": (0.42, "assumed"),          # C / C* alone: an LSTM over bits, as the segment loop
    "vision": (3.0, "assumed"),               # the shared CNN, 256 images a batch
    "unstructured-state": (40.0, "assumed"),  # U-A re-encodes the map every step: 35-45 s at N = 3 (a probe)
    "unstructured-bits": (1.4, "assumed"),    # U-B, its map encoded once a trajectory: 7.5 s for 5 batches (a probe)
    "unstructured-image": (10.2, "assumed"),  # as C5's image stage
}
# Eval CPU s per test environment (one episode): (figure, source); SARSOP rows add their solve time.
EVAL_PER_ENV: dict[str, tuple[float, str]] = {"state": (0.02, "benchmark"), "bits": (0.02, "benchmark"),
                                              "image": (2.4, "benchmark")}   # image: D1-D6 on test500, 20-28 min
# B1/C1's solve per test env at the default budget (DEFAULT_SARSOP_TRIALS): B1's learned model,
# the mean over test500 worlds 0-4 (68-157 s; docs/architectures.md); other budgets scale it linearly.
SARSOP_CPU_PER_ENV = 101.0


@dataclass(frozen=True)
class Phase:
    name: str
    kind: str            # a key of BENCHMARKS


VISION = Phase("vision-pretraining", "vision")   # the shared CNN, as its own run's metrics name it "vision"


@dataclass(frozen=True)
class Estimate:
    train_cpu_s: float
    eval_cpu_s: float
    basis: str           # of the training figure: "measured", "benchmark", "assumed" (its weakest phase's)
    eval_basis: str
    epochs_done: int = 0

    @property
    def cpu_s(self) -> float:
        return self.train_cpu_s + self.eval_cpu_s


def phases(step: Step) -> list[Phase]:
    """The phases a step trains, in order, named as its ``metrics.csv`` names them."""
    return spec_phases(step.spec, step.trains_vision)


def spec_phases(spec, trains_vision: bool = False) -> list[Phase]:
    """The phases a row of ``spec`` trains (the shared vision CNN first when ``trains_vision``)."""
    obs = task_spec(spec.task).observation
    reused = {p for p, _ in spec.reused}
    pre = spec.pretrained - reused
    out: list[Phase] = []
    if trains_vision:
        out.append(VISION)
    if "P" in pre:
        out += [Phase("T", "alone"), Phase("R", "alone")]
    if "F" in pre or ("P" in pre and spec.planner == "sarsop"):
        out.append(Phase("Z", "alone"))
    if "C" in pre:
        out.append(Phase("C*" if spec.control_training == "behind_fixed" else "C", "controller"))
    if spec.joint:
        for st in spec.curriculum:
            if spec.unstructured is not None:
                kind = f"unstructured-{st.observation}"
            elif st.observation == "image":
                kind = f"e2e-image-{'D' if task_spec(spec.task).map == 'walls' else 'C'}"
            elif st.observation == "state" or obs == "state":
                kind = "e2e-state"
            else:
                fused = spec.control is None and spec.filter == "hf"   # B4-like: the whole batch in one call
                kind = "e2e-bits" if fused else "e2e-bits-loop"
            out.append(Phase(st.name, kind))
    return out


def measured_rates(dirs: list[Path]) -> dict[tuple[str, str, str], float]:
    """(task, phase kind, phase name) -> median CPU s per training batch over the runs in ``dirs``
    (each a run directory or a directory of them) that hold config.json and metrics.csv. The kind
    (a key of :data:`BENCHMARKS`) keeps rows apart whose stages share a name but not a cost (U-A's
    stage "full" and A4's)."""
    from dan.training.archs import spec_from_dict
    samples: dict[tuple[str, str, str], list[float]] = {}
    runs: list[Path] = []
    for d in dirs:
        d = Path(d)
        if (d / "config.json").is_file():
            runs.append(d)
        elif d.is_dir():
            runs += sorted(p for p in d.iterdir() if (p / "config.json").is_file())
    for run in runs:
        try:
            rec = read_json(run / "config.json", "run config")
            rows = read_metrics(run) if (run / "metrics.csv").is_file() else []
            if rec.get("kind") == "shared vision pre-training":
                task, rename = rec.get("task"), {"vision": VISION.name}
                kinds = {VISION.name: VISION.kind}
                batches, world = int(rec["identity"]["vision"]["epoch_batches"]), 1
            else:
                task, rename = rec["spec"]["task"], {}
                kinds = {ph.name: ph.kind for ph in spec_phases(spec_from_dict(rec["spec"]))}
                batches, world = int(rec["scale"]["epoch_batches"]), int(rec.get("world_size", 1))
        except (DanError, KeyError, TypeError, ValueError, AttributeError):
            continue   # not a run this can read: no measurement from it
        if batches <= 0:
            continue
        prev = 0.0
        for r in rows:
            try:
                cpu = float(r["cpu_s"])
            except (KeyError, TypeError, ValueError):
                break
            name = rename.get(r["stage"], r["stage"])
            if cpu > prev and math.isfinite(cpu) and name in kinds:
                samples.setdefault((task, kinds[name], name), []).append((cpu - prev) * world / batches)
            prev = cpu
    return {k: statistics.median(v) for k, v in samples.items()}


def estimate(step: Step, rates: dict[tuple[str, str], float], eval_envs: int) -> Estimate:
    """The step's training and evaluation CPU seconds (what is left of them, for a run in progress)."""
    spec, sc = step.spec, step.scale
    done = _epochs_done(step.out)
    train, bases = 0.0, set()
    for ph in phases(step):
        rate = rates.get((spec.task, ph.kind, ph.name))
        if rate is not None:
            bases.add("measured")
        else:
            rate, src = BENCHMARKS[ph.kind]
            bases.add(src)
        epochs = sc.max_epochs if sc.max_epochs is not None else EARLY_STOP_EPOCHS
        left = max(0, epochs - done.get(ph.name, 0)) if ph != VISION else epochs
        if ph == VISION and step.vision is not None and (step.vision / "complete").is_file():
            left = 0
        batches = sc.epoch_batches or 100
        train += left * batches * rate
        if spec.unstructured is not None and sc.search_epochs > 0:   # the search's points, before the retrain
            train += _grid_points(step) * sc.search_epochs * batches * rate
    obs = task_spec(spec.task).observation
    per_env, eval_src = EVAL_PER_ENV[obs]
    ev = max(0, eval_envs - episodes_done(step.out / "eval_test500")) * (per_env + _solve_seconds(spec))
    if (step.out / "eval_test500" / "summary.json").is_file() or not step.evaluated_here:
        ev = 0.0
    basis = "assumed" if "assumed" in bases else ("benchmark" if "benchmark" in bases else "measured")
    return Estimate(train, ev, basis, eval_src, sum(done.values()))


def _solve_seconds(spec) -> float:
    """CPU seconds of one env's SARSOP solve (B1, C1): the budget's, within the time bound."""
    if spec.planner != "sarsop":
        return 0.0
    if not spec.sarsop_trials:
        return spec.sarsop_seconds
    return min(spec.sarsop_seconds, SARSOP_CPU_PER_ENV * spec.sarsop_trials / DEFAULT_SARSOP_TRIALS)


def _grid_points(step: Step) -> int:
    from dan.training.config import parse_grid
    if step.scale.search_grid is not None:
        n, l, d = parse_grid(step.scale.search_grid)
    else:
        u = step.spec.unstructured
        n, l, d = u.search_n_conv, u.search_lstm, u.search_hidden
    return len(n) * len(l) * len(d)


def _epochs_done(out: Path) -> dict[str, int]:
    """Epochs per phase already in a run directory's metrics.csv (none for a new run)."""
    if not (out / "metrics.csv").is_file():
        return {}
    try:
        rows = read_metrics(out)
    except DanError:
        return {}
    done: dict[str, int] = {}
    for r in rows:
        done[r.get("stage", "")] = done.get(r.get("stage", ""), 0) + 1
    return done


__all__ = ["EARLY_STOP_EPOCHS", "BENCHMARKS", "Estimate", "Phase", "phases", "spec_phases", "measured_rates",
           "estimate"]
