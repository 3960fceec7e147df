"""What every training phase shares: the imitation loss, the two update schedules, one
optimizer step, early stopping and batches on the device.

The phases (:mod:`dan.training.independent`, :mod:`dan.training.controllers`,
:mod:`dan.training.e2e`) import this module; it imports none of them.

A batch of whole trajectories is cut into BPTT segments (``dan.datasets.loaders.segments``);
a phase says how one segment is computed (a *rollout*: ``rollout(net_, i, state) ->
Piece``, the state carried into segment ``i``) and one schedule drives the rollouts:

- :func:`trajectory_update` (ours, the default): one forward over the whole batch (its
  segments' losses summed, or one fused call) and one update;
- :func:`segment_updates` (the paper's): an update after each segment with a real step on
  some rank.

Each loss is normalised by the real steps of all ranks (``dan.training.distributed``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from dan.datasets import DatasetReader
from dan.training.schedule import EarlyStopping


class Piece(NamedTuple):
    """The imitation loss of part of a batch: (loss sum, real steps, correct argmaxes), and the
    state after it (a segment's rollout; None where nothing follows)."""

    loss: Tensor
    steps: int
    correct: int
    state: Any = None


class Tally(NamedTuple):
    """One batch's totals on this rank: (loss sum, real steps, correct argmaxes, optimizer
    updates taken, updates skipped for a non-finite gradient)."""

    loss: float = 0.0
    steps: int = 0
    correct: int = 0
    updates: int = 0
    skipped: int = 0


Rollout = Callable[[torch.nn.Module, int, Any], Piece]
Call = Callable[[Callable[[torch.nn.Module], Tensor]], Tensor]


def imitation(values: Tensor, seg: dict, weight_unexpected: float | None) -> tuple[Tensor, Tensor, Tensor]:
    """(weighted NLL summed over real steps, number of real steps, number of correct argmaxes).
    Only Task D's trajectories have unexpected-obstacle steps (the flag is False elsewhere), so
    the weight applies to every task without a task rule here."""
    mask = seg["mask"].to(values.device)
    # Only the real steps (a batch's padding is most of its (B, T) grid: rows end at their lengths).
    real = mask.flatten().nonzero().squeeze(1)
    v = values.flatten(0, 1).index_select(0, real)
    action = seg["action"].to(values.device).long().flatten().index_select(0, real)
    nll = F.cross_entropy(v, action, reduction="none")
    if weight_unexpected is not None:
        unexpected = seg["unexpected"].to(values.device).flatten().index_select(0, real).float()
        nll = nll * (1.0 + (weight_unexpected - 1.0) * unexpected)
    return nll.sum(), mask.sum(), (v.argmax(-1) == action).sum()


def piece(values: Tensor, seg: dict, weight_unexpected: float | None, state: Any = None) -> Piece:
    """:func:`imitation` of ``values`` over ``seg`` as a :class:`Piece`."""
    loss_sum, n, ok = imitation(values, seg, weight_unexpected)
    return Piece(loss_sum, int(n), int(ok), state)


def update_step(opt, params, loss: Tensor, clip: float) -> bool:
    """Backward, clip the global gradient norm, step; returns whether the step was taken.

    A non-finite gradient norm (the loss or a backward overflowed) skips the step, as AMP's
    GradScaler does: one bad batch must not turn every weight into NaN. Weights and optimizer
    state stay as they were; the caller counts the skips. Under DDP the gradients are already
    averaged, so every rank makes the same decision."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(params, clip)
    if not bool(torch.isfinite(norm)):
        opt.zero_grad(set_to_none=True)
        return False
    opt.step()
    return True


def trajectory_update(forward: Callable[[torch.nn.Module], list[Piece]], call: Call, opt, params, clip: float,
                      world: int, n_real: float) -> Tally:
    """One forward of the whole batch (``forward(net_)``: its pieces) and one update, the loss
    normalised by ``n_real``, the real steps of the batch on all ranks."""
    pieces: list[Piece] = []

    def whole(net_) -> Tensor:
        pieces[:] = forward(net_)
        return torch.stack([p.loss for p in pieces]).sum()
    ok = update_step(opt, params, call(whole) * world / max(n_real, 1), clip)
    return Tally(sum(p.loss.item() for p in pieces), sum(p.steps for p in pieces),
                 sum(p.correct for p in pieces), int(ok), int(not ok))


def rollouts(net_, rollout: Rollout, n_segs: int, state: Any) -> list[Piece]:
    """Segments ``0 .. n_segs - 1`` in order, each from the state the one before left."""
    out = []
    for i in range(n_segs):
        out.append(rollout(net_, i, state))
        state = out[-1].state
    return out


def segment_updates(net, rollout: Rollout, n_real: list[float], state: Any, call: Call, opt, params, clip: float,
                    world: int) -> Tally:
    """An update after each segment that has a real step on some rank (``n_real``: real steps
    per segment, all ranks), its loss normalised by them; the state carried between segments."""
    loss, steps, correct, updates, skipped = 0.0, 0, 0, 0, 0
    for i, n_all in enumerate(n_real):
        got: list[Piece] = []

        def one(net_, i=i, state=state) -> Tensor:
            got.append(rollout(net_, i, state))
            return got[-1].loss
        # Padding on every rank: no update, so no DDP forward either (DDP expects its backward).
        loss_sum = one(net) if n_all == 0 else call(one)
        p = got[-1]
        state = p.state
        loss, steps, correct = loss + loss_sum.item(), steps + p.steps, correct + p.correct
        if n_all > 0:
            ok = update_step(opt, params, loss_sum * world / n_all, clip)
            updates, skipped = updates + ok, skipped + (not ok)
    return Tally(loss, steps, correct, int(updates), int(skipped))


def longest_first(batch: dict) -> dict:
    """The batch's trajectories reordered by length, longest first (stable: ties keep their order).
    The loss is a sum over trajectories, so the order changes nothing but which rows are a prefix."""
    order = torch.sort(batch["length"], descending=True, stable=True).indices
    if torch.equal(order, torch.arange(len(order))):
        return batch
    return {k: (v[order] if isinstance(v, Tensor) and v.dim() > 0 and v.shape[0] == len(order) else v)
            for k, v in batch.items()}


def head_rows(seg: dict, k: int) -> dict:
    """The first ``k`` rows of a segment (every per-row tensor)."""
    B = seg["mask"].shape[0]
    if k == B:
        return seg
    return {key: (v[:k] if isinstance(v, Tensor) and v.dim() > 0 and v.shape[0] == B else v) for key, v in seg.items()}


def early_stopping(cfg) -> EarlyStopping:
    """A phase's stopping rule, from the run's configuration."""
    return EarlyStopping(cfg.patience, cfg.later_patience, cfg.decays, cfg.decay)


def n_envs(data: Path, split: str) -> int:
    """The number of environments of ``split`` in the dataset at ``data``."""
    return int(DatasetReader(data, verify=False).info["splits"][split]["n_envs"])


def to_device(batch: dict, device: torch.device) -> dict:
    """The batch's tensors on ``device`` (the CPU's stay as they are)."""
    if device.type == "cpu":
        return batch
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


__all__ = ["Piece", "Tally", "imitation", "piece", "update_step", "trajectory_update", "rollouts", "segment_updates",
           "longest_first", "head_rows", "early_stopping", "n_envs", "to_device"]
