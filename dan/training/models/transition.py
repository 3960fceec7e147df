"""Transition models T: local 3x3x4 kernels (TRAINING-DESIGN.md, "Local transition kernels").

A kernel gives, for a source state (θ, y, x) and action a, a distribution over the 36 successors
(θ', y+dy, x+dx), stored as ``[θ', dy+1, dx+1]`` in the world frame (x east, y north).

- :class:`HomogeneousTransition` (used inside a DAN): independent of map and state.
  Since θ is part of the state, the kernel is *egocentric* (ours): one learned 4x3x3
  logit table per action in the robot's frame (heading change Δ, forward/lateral offset),
  rotated by θ·90° into the world frame for each source heading, softmax over its 36 entries.
- :class:`HeterogeneousTransition` (the independent regime): a kernel per cell, action and θ,
  predicted from the map by a small conv net (ours: 3x3 conv, 64 ReLU units, 1x1 conv to the
  4·4·36 logits per cell; a 3x3 receptive field is all the domain's moves depend on).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from dan.sim import FORWARD, LEFT, N_ACTIONS, RIGHT, STAY
from dan.training.models._grid import map_input


def _rotation_index() -> Tensor:
    """(4, 4, 3, 3) long: for source heading θ, entry [θ, θ', dy+1, dx+1] is the flat index
    ``Δ·9 + (ey+1)·3 + (ex+1)`` of the egocentric table, with Δ = θ' - θ (mod 4) and
    (ex, ey) the world offset (dx, dy) rotated back by -θ·90° (so ex is "forward", ey "left")."""
    idx = torch.empty(4, 4, 3, 3, dtype=torch.long)
    for t in range(4):
        for t2 in range(4):
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    ex, ey = dx, dy
                    for _ in range(t):          # rotate by -90°: (x, y) -> (y, -x)
                        ex, ey = ey, -ex
                    idx[t, t2, dy + 1, dx + 1] = ((t2 - t) % 4) * 9 + (ey + 1) * 3 + (ex + 1)
    return idx


# The egocentric successor each action commands, as the flat index Δ·9 + (ey+1)·3 + (ex+1):
# forward one cell ahead (ex = +1), left and right a quarter turn in place (Δ = +1, -1), stay.
_OFFSET = {FORWARD: 0 * 9 + 1 * 3 + 2, LEFT: 1 * 9 + 4, RIGHT: 3 * 9 + 4, STAY: 0 * 9 + 4}
COMMANDED = torch.tensor([_OFFSET[a] for a in range(N_ACTIONS)])     # (A,) indexed by action
MOTION_PRIOR = 0.9   # (ours) the "motion" start's probability of the commanded successor
MOTION_LOGIT = math.log(MOTION_PRIOR * 35 / (1 - MOTION_PRIOR))


class HomogeneousTransition(nn.Module):
    """One egocentric kernel per action; :meth:`kernels` gives the world-frame ``(A, 4, 4, 3, 3)``
    ``[a, θ, θ', dy+1, dx+1]``, each (a, θ) summing to 1 over its last three axes."""

    def __init__(self, init_scale: float = 0.0, init: str = "uniform"):
        super().__init__()
        # "uniform": zero logits, every kernel uniform over its 36 successors (QMDP-net's start).
        # "motion" (ours): the commanded egocentric motion at MOTION_PRIOR, the rest uniform.
        logits = init_scale * torch.randn(N_ACTIONS, 4, 3, 3)
        if init == "motion":
            logits.view(N_ACTIONS, 36)[torch.arange(N_ACTIONS), COMMANDED] += MOTION_LOGIT
        elif init != "uniform":
            raise ValueError(f"init must be 'uniform' or 'motion', got {init!r}")
        self.logits = nn.Parameter(logits)
        self.register_buffer("rot", _rotation_index(), persistent=False)

    def egocentric(self) -> Tensor:
        """(A, 4, 3, 3) probabilities ``[a, Δθ, ey+1, ex+1]`` in the robot's frame (heading east)."""
        return self.logits.flatten(1).softmax(-1).view(N_ACTIONS, 4, 3, 3)

    def kernels(self) -> Tensor:
        p = self.logits.flatten(1).softmax(-1)                  # (A, 36)
        return p[:, self.rot]                                   # (A, 4, 4, 3, 3): a permutation per θ

    def forward(self) -> Tensor:
        return self.kernels()


def commanded_world() -> Tensor:
    """(A, 4) long: for action a and source heading θ, the world-frame flat successor index
    ``θ'·9 + (dy+1)·3 + (dx+1)`` of the motion a commands (the inverse of :func:`_rotation_index`)."""
    rot = _rotation_index().flatten(1)                          # (4, 36): world index -> ego index
    return torch.stack([(rot == int(COMMANDED[a])).int().argmax(1) for a in range(N_ACTIONS)])


class HeterogeneousTransition(nn.Module):
    """``forward(map (B, n, n)) -> (B, A, 4, n, n, 4, 3, 3)`` ``[b, a, θ, y, x, θ', dy+1, dx+1]``."""

    def __init__(self, map_channels: int = 1, hidden: int = 64, init: str = "uniform"):
        super().__init__()
        self.map_channels = map_channels
        self.net = nn.Sequential(nn.Conv2d(map_channels, hidden, 3), nn.ReLU(),
                                 nn.Conv2d(hidden, N_ACTIONS * 4 * 36, 1))
        # "uniform": PyTorch's default conv start, every kernel near uniform over its 36 successors.
        # "motion" (ours): the output bias puts MOTION_PRIOR on the commanded successor in every cell
        # (walls are left for the map features to learn), as HomogeneousTransition's "motion" start.
        if init == "motion":
            with torch.no_grad():
                bias = self.net[2].bias.view(N_ACTIONS, 4, 36)
                a, t = torch.meshgrid(torch.arange(N_ACTIONS), torch.arange(4), indexing="ij")
                bias[a, t, commanded_world()] += MOTION_LOGIT
        elif init != "uniform":
            raise ValueError(f"init must be 'uniform' or 'motion', got {init!r}")

    def forward(self, map_: Tensor) -> Tensor:
        x = map_input(map_) if map_.dim() == 3 else map_
        out = self.net(x)                                       # (B, A·4·36, n, n)
        B, _, n, _ = out.shape
        p = out.view(B, N_ACTIONS, 4, 36, n, n).softmax(3)
        # The contract's layout as a view: storage stays successor-major (B, A, 4, 36, n, n), so
        # algorithms can read K.permute(0, 1, 2, 5, 6, 7, 3, 4) as a contiguous (.., 36, n·n) for free.
        return p.view(B, N_ACTIONS, 4, 4, 3, 3, n, n).permute(0, 1, 2, 6, 7, 3, 4, 5)
