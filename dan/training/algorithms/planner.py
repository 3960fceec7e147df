"""Value iteration over the 4 x n x n grid and the QMDP read-out (SPEC §4 "Planner").

Q_h(s, a) = R(s, a) + γ Σ_{s'} T(s' | s, a) V_{h-1}(s'),  V_h = backup(Q_h),  V_0 = 0,
returning Q_H. Terminal states (the goal) have V = 0 and Q = R there (the expected-next term
is dropped, as for the absorbing goal of the domain, whose true R is 0).

Backups:
- ``"max"``: V = max_a Q (the exact Bellman backup).
- ``"softmax"`` (ours, inside a DAN): the Boltzmann average V = Σ_a softmax(Q/τ)_a Q_a. It is
  never above the max and tends to it as τ → 0, at a rate set by the gaps between action values
  (a gap of g costs about g·e^(-g/τ)). We do not use τ·logsumexp(Q/τ): it overshoots the max by up
  to τ·log 4 at every state and sweep, so far-from-goal states gain up to τ·log 4 / (1 - γ) —
  with the domain's −0.1 step cost that bonus can beat reaching the goal. Default
  τ = ``SOFTMAX_TEMPERATURE`` = 0.1: the true model's value gaps between the best and the next
  action are 0.15-0.6 (one extra step of −0.1 plus the discount of the +20), so at τ = 0.1 the
  backup is close to the max for the true reward, while a learned R (whose scale is free) can
  sharpen or soften it.

Kernels: homogeneous (A, 4, 4, 3, 3) ``[a, θ, θ', dy+1, dx+1]`` shared by the batch (one
16 x 4 x 3 x 3 conv2d per sweep), per-row homogeneous (B, A, 4, 4, 3, 3), or heterogeneous
(B, A, 4, n, n, 4, 3, 3) (unfold, multiply, sum). Q depends only on the map, goal and the
parameters: callers compute it once per distinct map, not once per trajectory or segment.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from dan.sim import GAMMA

SOFTMAX_TEMPERATURE = 0.1
Backup = Literal["max", "softmax"]


def _hom_weight(K: Tensor) -> Tensor:
    """(A, 4, 4, 3, 3) -> conv2d weight (A·4, 4, 3, 3): out channel a·4 + θ reads V[θ'] at y+dy, x+dx."""
    return K.reshape(K.shape[0] * 4, 4, 3, 3)


def expected_next(V: Tensor, K: Tensor) -> Tensor:
    """Σ_{s'} T(s' | s, a) V(s') as (B, A, 4, n, n), for V (B, 4, n, n) and kernels K:
    homogeneous (A, 4, 4, 3, 3), per-row homogeneous (B, A, 4, 4, 3, 3) or heterogeneous
    (B, A, 4, n, n, 4, 3, 3). Successors outside the grid count as V = 0."""
    B, _, n, _ = V.shape
    if K.ndim == 5:
        A = K.shape[0]
        return F.conv2d(V, _hom_weight(K), padding=1).view(B, A, 4, n, n)
    if K.ndim == 6:
        A = K.shape[1]
        out = F.conv2d(V.reshape(1, B * 4, n, n), K.reshape(B * A * 4, 4, 3, 3), padding=1, groups=B)
        return out.view(B, A, 4, n, n)
    if K.ndim == 8:
        A = K.shape[1]
        U = F.unfold(V, 3, padding=1).transpose(1, 2)               # (B, n·n, 36): V at each successor
        E = torch.einsum("bcsk,bsk->bcs", K.reshape(B, A * 4, n * n, 36), U)
        return E.view(B, A, 4, n, n)
    raise ValueError(f"kernels must be (A,4,4,3,3), (B,A,4,4,3,3) or (B,A,4,n,n,4,3,3), got {tuple(K.shape)}")


def backup_values(Q: Tensor, backup: Backup = "max", temperature: float = SOFTMAX_TEMPERATURE) -> Tensor:
    """V (B, 4, n, n) from Q (B, A, 4, n, n) by the max or the Boltzmann (soft-max) backup."""
    if backup == "max":
        return Q.max(1).values
    if backup == "softmax":
        return (torch.softmax(Q / temperature, 1) * Q).sum(1)
    raise ValueError(f"unknown backup {backup!r}; choose max or softmax")


def value_iteration(R: Tensor, K: Tensor, terminal: Tensor, H: int, gamma: float = GAMMA,
                    backup: Backup = "max", temperature: float = SOFTMAX_TEMPERATURE) -> Tensor:
    """Q_H (B, A, 4, n, n) after ``H`` sweeps from V_0 = 0. R (B, A, 4, n, n); K as in
    :func:`expected_next`; terminal (B, 4, n, n) bool (V = 0 and Q = R there)."""
    if H < 1:
        raise ValueError(f"H must be >= 1, got {H}")
    if backup not in ("max", "softmax"):
        raise ValueError(f"unknown backup {backup!r}; choose max or softmax")
    if backup == "softmax" and not temperature > 0:
        raise ValueError(f"softmax temperature must be > 0, got {temperature}")
    live = (~terminal).to(R.dtype)                                   # (B, 4, n, n)
    glive = gamma * live.unsqueeze(1)                                # γ folded into the mask
    Q = R
    for _ in range(H - 1):
        V = backup_values(Q, backup, temperature) * live
        Q = R + glive * expected_next(V, K)
    return Q


def qmdp(belief: Tensor, Q: Tensor) -> Tensor:
    """Σ_s b(s) Q(s, a): belief (B, 4, n, n) -> (B, A), or a segment (B, L, 4, n, n) -> (B, L, A)."""
    Qf = Q.flatten(2)                                                # (B, A, S)
    if belief.ndim == 4:
        return torch.einsum("bs,bas->ba", belief.flatten(1), Qf)
    if belief.ndim == 5:
        return torch.bmm(belief.flatten(2), Qf.transpose(1, 2))
    raise ValueError(f"belief must be (B,4,n,n) or (B,L,4,n,n), got {tuple(belief.shape)}")


__all__ = ["SOFTMAX_TEMPERATURE", "expected_next", "backup_values", "value_iteration", "qmdp"]
