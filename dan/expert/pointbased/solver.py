"""The point-based solver's driver: :func:`solve_pomdp` checks the model, builds the solver
(``dan.expert.pointbased.tree``) and spends its budget (:class:`SolverOptions`) on trials,
sweeps and policy-graph rounds; :class:`PomdpSolution` is what it returns.

Both bounds are valid at every moment (every α ever made is the value of a policy; every
sawtooth point is a backed-up upper bound), so an interrupted solve reports a correct bracket,
and the returned policy, executed with the exact filter, is worth at least the lower bound.
Time limits count wall seconds by default or process CPU seconds (``clock="cpu"``); numpy's
BLAS may use several threads, so compare single-threaded (OMP/OPENBLAS/MKL_NUM_THREADS=1).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from dan.errors import DanError
from dan.expert.pointbased.graph import PolicyGraph
from dan.expert.pointbased.tree import PointBasedSolver
from dan.expert.pointbased.trials import Sweeps, trial
from dan.expert.pomdp_io import validate_model


@dataclass
class PomdpSolution:
    """Bounds at b0 and the lower-bound policy (α-vectors, each with its action)."""

    lower_bound: float
    upper_bound: float
    alphas: np.ndarray        # (K, S)
    alpha_actions: np.ndarray  # (K,)
    solve_time: float          # wall seconds
    trials: int
    backups: int
    cpu_time: float = float("nan")   # process CPU seconds (all threads)
    nodes: int = 0                   # belief-tree nodes
    # (n, 4) rows (wall s, cpu s, lower, upper) at b0, recorded as the solve went
    trace: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    time_limit: float = float("nan")  # the limit it ran under, in seconds of ``clock``
    clock: str = "wall"
    # the initial bounds: how far each got before the deadline ("upper": rmax / mdp / mdp
    # converged / fib / fib converged; iteration counts) and when the setup ended (wall_s, cpu_s)
    setup: dict = field(default_factory=dict)
    sweeps: int = 0                  # PBVI sweeps run (a sweep cut by the clock and resumed counts twice)
    graph_rounds: int = 0            # policy-graph rounds run (improve_graph) and their value iterations
    graph_iterations: int = 0

    def action(self, belief: np.ndarray) -> int:
        """The lower-bound policy's action at ``belief``."""
        return int(self.alpha_actions[np.argmax(self.alphas @ np.asarray(belief, float))])

    def value(self, belief: np.ndarray) -> float:
        return float(np.max(self.alphas @ np.asarray(belief, float)))

    def bounds_at(self, seconds: float, clock: Literal["wall", "cpu"] = "cpu") -> tuple[float, float]:
        """(lower, upper) at b0 as they stood after ``seconds`` of the solve (NaN before the first
        record); the trace is what the benchmark's 1 / 10 / 60 s columns read."""
        col = 0 if clock == "wall" else 1
        rows = self.trace[self.trace[:, col] <= seconds]
        return (float(rows[-1, 2]), float(rows[-1, 3])) if len(rows) else (float("nan"), float("nan"))



class BackOff:
    """Skip 1, 3, 7, ... occasions (at most ``cap``) after each step that gained too little, none
    after one that gained: for the solver's optional steps (sweeps, policy-graph rounds)."""

    def __init__(self, cap: int):
        self.cap, self.skip, self.wait = cap, 0, 0

    def due(self) -> bool:
        if self.wait > 0:
            self.wait -= 1
            return False
        return True

    def record(self, gained: bool) -> None:
        self.skip = 0 if gained else min(2 * self.skip + 1, self.cap)
        self.wait = self.skip



@dataclass(frozen=True)
class SolverOptions:
    """How :func:`solve_pomdp` spends its budget (each field as its docstring describes)."""

    time_limit: float = 10.0                     # seconds of ``clock`` for the whole call
    epsilon: float = 1e-3                        # stop at this gap at b0
    max_depth: int = 40                          # (ours) cap on a trial's depth
    clock: Literal["wall", "cpu"] = "wall"
    max_trials: int | None = None                # a budget independent of machine speed
    sweep_every: int = 25                        # a PBVI sweep every this many trials
    zeta: float = 0.9                            # each trial's aimed gap shrink
    trial_horizon: int = 30
    max_nodes: int = 300_000                     # the belief tree's size cap (memory)
    setup_share: float = 0.5                     # share of the time limit the initial bounds may take
    sweep_seconds: float = 0.5                   # under a time limit, a sweep at least this often
    graph: bool | None = None                    # policy-graph rounds; None: where 1 / (1 - γ) > 200
    graph_iterations: int = 50
    native: bool = True                          # the C sawtooth kernel where it loads
    deep_every: int = 32                         # every this many trials aims deeper (0: never)
    sweep_work: Literal["whole", "trials"] = "whole"   # under max_trials: whole sweeps, or the trials' backups
    deep_zeta: float = 0.5


def solve_pomdp(T: np.ndarray, Z: np.ndarray, R: np.ndarray, gamma: float, b0: np.ndarray,
                options: SolverOptions | None = None, **fields) -> PomdpSolution:
    """Point-based solve of a finite POMDP (belief tree, HSVI2 trials and backups, PBVI sweeps,
    sawtooth/FIB upper bound; see the package doc). T (A, S, S) = P(s'|s,a); Z (A, S, O) = P(o|s',a), or (S, O)
    shared by all actions; R (S, A); b0 (S,). Stops at gap <= ``epsilon`` at b0, after
    ``time_limit`` seconds of ``clock`` ("wall" or process "cpu" time) or after ``max_trials``
    trials (a budget that makes the result independent of machine speed), or once the belief
    tree holds ``max_nodes`` nodes (memory: a node keeps its sparse belief, an expanded one its
    successors'; dense beliefs of noisy learned models cost up to ~S x 16 bytes each). Every
    ``sweep_every`` trials (and, under a time limit, every ``sweep_seconds`` of trials) a PBVI
    sweep backs up all nodes: under a time limit for at most the time the trials since the last
    one took; under ``max_trials`` a whole pass, or with ``sweep_work="trials"`` at most as many
    backups as those trials did (the same balance counted in work, so still independent of the
    machine; a cut sweep resumes next time).

    The time limit bounds the whole call, checks and setup included: the initial bounds
    (blind-policy α-vectors, the MDP and FIB upper bounds) stop after ``setup_share`` of it
    with what they have (valid, looser bounds; ``solution.setup`` says how far they got), and a
    trial or sweep in progress at the limit finishes its current backup only.
    Each trial aims to shrink the gap at b0 by a factor ζ = max(``zeta``, γ^``trial_horizon``).
    ``graph`` turns the policy-graph rounds on (each after a sweep; ``graph_iterations`` value
    iterations per evaluation under ``max_trials``, else the time the trials took); by default
    (None) they run where the horizon 1 / (1 - γ) exceeds 200 steps (aloha.10, γ = 0.999);
    elsewhere they cost more trials than they gained (MIT, Pentagon at γ = 0.99: 0.804 / 0.667
    with them at 10 s of CPU, 0.832 / 0.689 without, trials then up to 200 deep).
    ``deep_every`` (32; 0 turns it off) makes every ``deep_every``-th trial aim at ζ = ``deep_zeta``:
    at 60 s of CPU it lowers Tiger-Grid's upper bound from 2.532 to 2.512 and Hallway2's from 0.848
    to 0.843, and costs network's upper bound ~1 at 1 s (benchmarks/README.md).
    ``max_depth`` (40; ours) caps a trial: at γ = 0.99 trials ran ~50-90 steps deep on MIT and
    Pentagon, expanding ~100 successors a step, and the sweeps carry values back over the tree
    anyway (10 s of CPU: MIT 0.847, Pentagon 0.747 with the cap, 0.811, 0.669 without).

    The settings are a :class:`SolverOptions` (``options``), each field also accepted by name
    (``time_limit=5.0``), a name given winning over ``options``."""
    try:
        o = dataclasses.replace(options or SolverOptions(), **fields)
    except TypeError:
        unknown = sorted(set(fields) - {f.name for f in dataclasses.fields(SolverOptions)})
        raise DanError(f"unknown solver option(s) {', '.join(unknown)}") from None
    time_limit, epsilon, max_depth, clock, max_trials = o.time_limit, o.epsilon, o.max_depth, o.clock, o.max_trials
    sweep_every, zeta, trial_horizon, max_nodes, setup_share = (o.sweep_every, o.zeta, o.trial_horizon, o.max_nodes,
                                                                o.setup_share)
    sweep_seconds, graph, graph_iterations, native = o.sweep_seconds, o.graph, o.graph_iterations, o.native
    deep_every, deep_zeta, sweep_work = o.deep_every, o.deep_zeta, o.sweep_work
    if sweep_work not in ("whole", "trials"):
        raise DanError(f"sweep_work must be whole or trials, got {sweep_work!r}")
    w0, c0 = time.perf_counter(), time.process_time()
    now = (lambda: time.perf_counter() - w0) if clock == "wall" else (lambda: time.process_time() - c0)
    if clock not in ("wall", "cpu"):
        raise DanError(f"clock must be wall or cpu, got {clock!r}")
    if not time_limit > 0:
        raise DanError(f"time_limit must be positive, got {time_limit}")
    if not 0 < setup_share <= 1:
        raise DanError(f"setup_share must be in (0, 1], got {setup_share}")
    if max_trials is not None and max_trials < 0:
        raise DanError(f"max_trials must be >= 0, got {max_trials}")
    T = np.asarray(T, float)
    Z = np.asarray(Z, float)
    if Z.ndim == 2:
        Z = np.broadcast_to(Z, (T.shape[0],) + Z.shape)
    R, b0 = np.asarray(R, float), np.asarray(b0, float)
    validate_model(T, Z, R, gamma, b0)
    if gamma >= 1:
        raise DanError("the point-based solver needs a discount below 1")
    if graph is None:
        graph = 1.0 / (1.0 - gamma) > 200
    setup_end = setup_share * time_limit
    sv = PointBasedSolver(T, Z, R, gamma, stop=lambda: now() >= setup_end, use_native=native)
    pg, sweeper = PolicyGraph(sv), Sweeps(sv)
    idx = np.flatnonzero(b0 > 0)
    p = b0[idx] / b0[idx].sum()
    root = sv.node(idx, p, 0)
    sv.refresh_self(root)
    trace = []

    def record() -> None:
        trace.append((time.perf_counter() - w0, time.process_time() - c0, sv.nL.a[root], sv.nU.a[root]))

    record()
    setup = dict(sv.setup, wall_s=trace[0][0], cpu_s=trace[0][1])
    trials, trial_time, mark = 0, 0.0, sv.backups     # mark: the backups count at the last sweep
    graph_backoff, sweep_backoff, sweeps = BackOff(31), BackOff(15), 0
    pass_low = sv.nL.a[root]
    # Adaptive precision (ours): each trial aims to shrink the gap at b0 by (1 - zeta); at
    # γ ~ 1 by less, so that it ends within ~trial_horizon steps where the gap stays as wide
    # as at b0 (aloha.10 at 5 s of CPU: 535.2 / 545.4 with ζ = 0.97, 534.6 / 545.9 with 0.9).
    zeta = max(zeta, gamma ** trial_horizon)
    while now() < time_limit and (max_trials is None or trials < max_trials) and len(sv.nodes) < max_nodes:
        if sv.nU.a[root] - sv.nL.a[root] <= epsilon:
            break
        t0 = now()
        # (ours) Every ``deep_every``-th trial aims deeper (ζ = ``deep_zeta``):
        # the short trials leave the bounds of beliefs far from b0 where they are, where
        # Tiger-Grid's and Hallway2's upper bounds stall; it costs network's upper bound.
        z = deep_zeta if deep_every and trials % deep_every == deep_every - 1 else zeta
        trial(sv, root, max(epsilon, z * (sv.nU.a[root] - sv.nL.a[root])), max_depth,
              time_limit if max_trials is None else np.inf, now)
        trial_time += now() - t0
        trials += 1
        if trials % sweep_every == 0 or (max_trials is None and trial_time >= sweep_seconds):
            # (ours) Sweeps get at most the time the trials since the last one took, so on a
            # large tree they never starve the trials (a cut sweep resumes next time); under a
            # time limit they also come every ``sweep_seconds`` of trials (long trials, γ ~ 1).
            if sweep_backoff.due():
                # (ours) Sweeps back off (1, 3, 7, 15 occasions skipped) while the bound at b0 rose
                # by under 0.01 % of the gap since the last whole pass: where the lower bound has
                # converged (network) they only took time from the trials that lower the upper one.
                if max_trials is None:
                    done = sweeper.sweep(min(time_limit, now() + trial_time), now)
                elif sweep_work == "trials":
                    # the time limit's balance counted in work: at most the trials' backups since the last sweep
                    done = sweeper.sweep(np.inf, now, max_backups=max(1, sv.backups - mark))
                else:
                    while not sweeper.sweep(np.inf, now):
                        pass
                    done = True
                sweeps += 1
                if done:
                    sv.refresh_self(root, upper=False)
                    low = sv.nL.a[root]
                    sweep_backoff.record(low - pass_low >= 1e-4 * (sv.nU.a[root] - low))
                    pass_low = low
            if graph and graph_backoff.due():
                # (ours) Policy-graph rounds get the trials' time too, and back off (1, 3, 7, ...
                # rounds skipped) while they raise the bound at b0 by under 2 % of the gap.
                before, gap = sv.nL.a[root], sv.nU.a[root] - sv.nL.a[root]
                lim, clk, cap = (min(time_limit, now() + trial_time), now, 100_000) if max_trials is None else \
                    (np.inf, lambda: 0.0, graph_iterations)
                pg.improve(root, lim, clk, cap)
                graph_backoff.record(sv.nL.a[root] - before >= 0.02 * gap)
            sv.refresh_self(root)
            trial_time, mark = 0.0, sv.backups
        if trace[-1][0] + 0.05 <= time.perf_counter() - w0:
            record()
    sv.refresh_self(root)
    alphas, acts = sv.policy(b0)
    lower = float(np.max(alphas @ b0))
    upper = float(sv.nU.a[root])
    trace.append((time.perf_counter() - w0, time.process_time() - c0, lower, upper))
    return PomdpSolution(lower_bound=lower, upper_bound=upper, alphas=alphas, alpha_actions=acts,
                         solve_time=time.perf_counter() - w0, trials=trials, backups=sv.backups,
                         cpu_time=time.process_time() - c0, nodes=len(sv.nodes), trace=np.array(trace),
                         time_limit=float(time_limit), clock=clock, setup=setup,
                         graph_rounds=pg.rounds, graph_iterations=pg.iterations, sweeps=sweeps)


__all__ = ["PomdpSolution", "SolverOptions", "solve_pomdp"]
