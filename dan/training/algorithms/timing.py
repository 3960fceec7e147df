"""The timing behind :mod:`dan.training.algorithms.choice`: each fused kernel's C and torch
paths run on a small fixed problem, forward and backward, alternating, and the faster one taken
by the median of the per-repetition ratios (``choice``'s docstring says why).

It runs the kernels themselves (``filter``, ``fused``, ``planner``), which ask ``choice`` which
path to take: so it sits above them, and the package hands it to ``choice``
(:func:`~dan.training.algorithms.choice.measure_with`) instead of ``choice`` importing it.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch

from dan.training.algorithms.choice import forced
from dan.training.algorithms.filter import hf_rollout
from dan.training.algorithms.fused import hf_qmdp_trajectories
from dan.training.algorithms.planner import value_iteration
from dan.worldgen import GRID

REPS, MIN_REPS, BUDGET_S = 7, 3, 0.3     # repetitions per kernel; stop adding them past the budget


def problems() -> dict[str, Callable[[], None]]:
    """Per kernel, one forward + backward on a small fixed problem (a few ms each): B4's and A4's
    sizes (19 x 19 maps, 4 actions) with fewer rows, steps and sweeps. Inputs from a local
    generator: the global random state is untouched."""
    g = torch.Generator().manual_seed(0)
    n, B, L = GRID, 8, 4

    def kernels():
        return torch.randn(16, 36, generator=g).softmax(-1).view(4, 4, 4, 3, 3)

    b0 = torch.rand(B, 4, n, n, generator=g)
    b0 /= b0.sum((1, 2, 3), keepdim=True)
    K = kernels().requires_grad_()
    Z = (torch.rand(B, L, 4, n, n, generator=g) + 0.01).requires_grad_()
    act = torch.randint(0, 4, (B, 2 * L), generator=g)
    P = (torch.rand(8, 4, n, n, generator=g) + 0.01).requires_grad_()
    zidx = torch.randint(0, 8, (B, 2 * L), generator=g)
    Qv = torch.randn(2, 4, 4, n, n, generator=g).requires_grad_()
    qidx, lengths = torch.arange(B) % 2, torch.full((B,), 2 * L)
    R = torch.randn(2, 4, 4, n, n, generator=g).requires_grad_()
    terminal = torch.zeros(2, 4, n, n, dtype=torch.bool)
    terminal[:, :, n // 2, n // 2] = True
    Kh = (torch.randn(1, 4, 4, 36, n, n, generator=g).softmax(3).view(1, 4, 4, 4, 3, 3, n, n)
          .permute(0, 1, 2, 6, 7, 3, 4, 5).requires_grad_())

    def hf():
        hf_rollout(b0, K, Z, act[:, :L], first=False).square().sum().backward()

    def hfq():
        hf_qmdp_trajectories(b0, K, P, zidx, Qv, qidx, act, lengths, cut=L).square().sum().backward()

    def vi_hom():
        value_iteration(R, K, terminal, 12, backup="softmax").square().sum().backward()

    def vi_het():
        value_iteration(R[:1], Kh, terminal[:1], 4, backup="softmax").square().sum().backward()

    return {"hf": hf, "hfq": hfq, "vi_hom": vi_hom, "vi_het": vi_het}


def _timed(fn: Callable[[], None], path: str) -> float:
    with forced(path):
        t0 = time.perf_counter()
        fn()
        return time.perf_counter() - t0


def measure(reps: int = REPS, budget_s: float = BUDGET_S) -> dict[str, dict]:
    """Time each kernel's C and torch paths (:func:`problems`), alternating, and take the faster
    by the median of the per-repetition ratios; fewer repetitions (at least ``MIN_REPS``) once
    ``budget_s`` is spent. Runs with gradients on whatever mode the caller is in (the first use
    may come inside an autograd function's forward)."""
    out = {}
    with torch.inference_mode(False), torch.enable_grad():
        jobs = problems()
        per = budget_s / len(jobs)
        for k, fn in jobs.items():
            _timed(fn, "c"), _timed(fn, "torch")              # warm-up: first-call allocations
            tc, tt = [], []
            t_start = time.perf_counter()
            for r in range(reps):
                first, second = ("c", "torch") if r % 2 == 0 else ("torch", "c")
                a, b = _timed(fn, first), _timed(fn, second)
                tc.append(a if first == "c" else b)
                tt.append(b if first == "c" else a)
                if r + 1 >= MIN_REPS and time.perf_counter() - t_start > per:
                    break
            ratio = statistics.median(t / c for t, c in zip(tt, tc))
            out[k] = {"path": "c" if ratio > 1.0 else "torch", "why": f"c measured {ratio:.2f}x torch",
                      "c_ms": round(1e3 * statistics.median(tc), 3), "torch_ms": round(1e3 * statistics.median(tt), 3)}
    return out


__all__ = ["problems", "measure", "REPS", "MIN_REPS", "BUDGET_S"]
