"""The histogram (Bayes) filter over the 4 x n x n states (SPEC §4), as pure torch functions.

b'(s') ∝ Z(o | s') · Σ_s T(s' | s, a) b(s), with T given as local kernels (see the package
docstring for the layouts). Beliefs are (B, 4, n, n) ``[θ, y, x]``. Mass a kernel pushes
outside the grid is dropped (the outer ring is a wall, valid beliefs never reach it); the
normalisation absorbs it.

``hf_step`` is the reference; ``hf_rollout`` runs a whole segment with fewer, bigger ops (all
four actions' predictions in one convolution, then the action taken is gathered) and is
tested to equal the loop of ``hf_step``.
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

# Normalisation guard: a belief whose mass is all zero (an observation the model says is
# impossible everywhere) stays zero instead of becoming NaN; the guard is the smallest normal
# number of the dtype, so it never changes a belief with any mass left.
def _normalise(post: Tensor) -> Tensor:
    total = post.sum((-3, -2, -1), keepdim=True)
    return post / total.clamp_min(torch.finfo(post.dtype).tiny)


def predict(belief: Tensor, K_a: Tensor) -> Tensor:
    """Push ``belief`` (B, 4, n, n) forward with the kernel of the action taken: homogeneous
    (B, 4, 4, 3, 3) ``[b, θ, θ', dy+1, dx+1]`` or heterogeneous (B, 4, n, n, 4, 3, 3)
    ``[b, θ, y, x, θ', dy+1, dx+1]`` (told apart by ndim). Not normalised."""
    B, _, n, _ = belief.shape
    if K_a.ndim == 5:
        # One transposed convolution, one group per batch row: out[θ', y+dy, x+dx] += b[θ, y, x] K[θ, θ', dy, dx].
        out = F.conv_transpose2d(belief.reshape(1, B * 4, n, n), K_a.reshape(B * 4, 4, 3, 3), padding=1, groups=B)
        return out.view(B, 4, n, n)
    if K_a.ndim == 7:
        # Mass leaving each cell towards each of its 36 successors, then summed into place by fold.
        m = (K_a.reshape(B, 4, n * n, 36) * belief.reshape(B, 4, n * n, 1)).sum(1)     # (B, n·n, 36)
        return F.fold(m.transpose(1, 2), (n, n), 3, padding=1).view(B, 4, n, n)
    raise ValueError(f"kernel must be (B,4,4,3,3) or (B,4,n,n,4,3,3), got {tuple(K_a.shape)}")


def correct(belief: Tensor, Z_o: Tensor) -> Tensor:
    """Multiply by the observation likelihoods Z_o (B, 4, n, n) (>= 0) and normalise."""
    return _normalise(belief * Z_o)


def hf_step(belief: Tensor, K_a: Tensor | None, Z_o: Tensor) -> Tensor:
    """One filter step: predict with ``K_a`` (skipped when None: at step 0 the robot observes
    before its first action), then correct with ``Z_o``."""
    prior = belief if K_a is None else predict(belief, K_a)
    return correct(prior, Z_o)


def readout_bel(belief: Tensor) -> Tensor:
    """HF-bel (and HF inside a DAN): the belief itself."""
    return belief


def readout_ml(belief: Tensor) -> Tensor:
    """HF-ml: one-hot (B, 4, n, n) of the most likely state (lowest state index among ties).
    It carries no gradient (it is only used by independently trained rows)."""
    flat = belief.detach().flatten(1)
    return F.one_hot(flat.argmax(1), flat.shape[1]).to(belief.dtype).view_as(belief)


KernelSource = Tensor | Callable[[Tensor], Tensor]


def hf_rollout(b0: Tensor, kernels: KernelSource, Z_seq: Tensor, prev_actions: Tensor,
               first: bool | Tensor = False) -> Tensor:
    """Beliefs (B, L, 4, n, n) after each step of a segment.

    ``b0`` (B, 4, n, n): the belief before the segment (the initial belief when ``first``).
    ``Z_seq`` (B, L, 4, n, n): likelihoods of the observation at each step. ``prev_actions``
    (B, L) long: the action taken just before step t's observation (the policy's
    ``prev_action``); at t = 0 of a trajectory (``first`` True, or True in a (B,) bool tensor
    for the rows that start here) it is ignored and only the correction is applied.
    ``kernels``: the homogeneous kernels of all actions (A, 4, 4, 3, 3), shared by the batch;
    heterogeneous (B, A, 4, n, n, 4, 3, 3); or a callable ``a (B,) -> kernel of the action taken``
    (any form :func:`predict` takes).
    """
    B, L = Z_seq.shape[:2]
    n = b0.shape[-1]
    first_rows = None if isinstance(first, bool) else first.to(torch.bool).view(B, 1, 1, 1)
    a_seq = prev_actions.clamp_min(0)                  # -1 marks "no action yet"; it is never used
    rows = torch.arange(B, device=b0.device)
    if callable(kernels):
        push = lambda b, a: predict(b, kernels(a))
    elif kernels.ndim == 5:
        A = kernels.shape[0]
        # All actions in one transposed conv: W[θ, a·4 + θ', i, j] = K[a, θ, θ', i, j].
        W = kernels.permute(1, 0, 2, 3, 4).reshape(4, A * 4, 3, 3)
        push = lambda b, a: F.conv_transpose2d(b, W, padding=1).view(B, A, 4, n, n)[rows, a]
    elif kernels.ndim == 8:
        push = lambda b, a: predict(b, kernels[rows, a])
    else:
        raise ValueError(f"kernels must be (A,4,4,3,3), (B,A,4,n,n,4,3,3) or a callable, got {tuple(kernels.shape)}")
    b = b0
    out = []
    for t in range(L):
        if t == 0 and first is True:
            prior = b0
        else:
            prior = push(b, a_seq[:, t])
            if t == 0 and first_rows is not None:
                prior = torch.where(first_rows, b0, prior)
        b = _normalise(prior * Z_seq[:, t])
        out.append(b)
    return torch.stack(out, 1)


__all__ = ["predict", "correct", "hf_step", "readout_bel", "readout_ml", "hf_rollout"]
