"""Map inputs shared by the models that read the 19x19 grid (one place for the padding rule)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def map_input(map_: Tensor, goal: Tensor | None = None) -> Tensor:
    """(B, C, n+2, n+2) float: the occupancy map (B, n, n) padded with obstacles (beyond the grid
    counts as occupied, as in ``dan.sim``), plus a one-hot goal channel padded with 0 when
    ``goal`` (B, 2) = (x, y) is given. Models then convolve without padding, so a 3x3 conv sees
    exactly the 3x3 neighbourhood of every cell."""
    m = F.pad(map_.float(), (1, 1, 1, 1), value=1.0).unsqueeze(1)
    if goal is None:
        return m
    g = goal_channel(goal, map_.shape[-1]).to(m.dtype)
    return torch.cat([m, F.pad(g, (1, 1, 1, 1)).unsqueeze(1)], 1)


def goal_channel(goal: Tensor, n: int) -> Tensor:
    """(B, n, n) one-hot of the goal cells (B, 2) = (x, y)."""
    goal = goal.long()
    out = torch.zeros(goal.shape[0], n, n, device=goal.device)
    out[torch.arange(goal.shape[0], device=goal.device), goal[:, 1], goal[:, 0]] = 1.0
    return out
