"""The e2e regime: the modules inside ``DAN(...)`` trained jointly by imitation.

One linear loop over the curriculum stages of the row (``spec.curriculum``), each trained to
its own early stop (a *phase*): B's (0, ours) the state observed, the planner alone on Q at the
true state (``observed_values``), (1) initial belief certain at the true state, both imitating the
fully observed expert from the same start (``Stage.demos``), (2) the episode's initial belief,
imitating the task's expert; C adds images through the vision module; D has (1), (2) and images.

Per batch of whole trajectories (``TrajectorySegments``): truncated BPTT over consecutive
segments **from the first step**, the belief starting at the true initial belief (or, in
stage 1, one-hot at the true start) and carried with the LSTM state into the next segment,
detached. The loss is the NLL of the expert action under a softmax over the action values at
every real step, ×``unexpected_weight`` on Task D's unexpected-obstacle steps, normalised by
the number of real steps. RMSProp (decay 0.9), global gradient-norm clipping.

Two update schedules (``update``, each a function of :mod:`dan.training.loop`):
- ``segment`` (the paper's): one optimizer step per segment; after it the parameter-dependent
  caches (Q, kernels, Z map features) are recomputed from the new parameters (``net.refresh``)
  while belief and LSTM state carry on detached;
- ``trajectory`` (ours, the default): the segments' losses are summed and one step is taken per
  batch; Q is computed once per batch and the gradient of every segment flows into it (the
  recurrent state is still cut between segments). ``benchmarks/train.py`` races the two by
  validation loss per CPU minute; this one reaches the lower loss (benchmarks/README.md).

Rows run longest first and each segment computes only the trajectories still running
(``longest_first``, ``DANState.head``): the same loss and gradient, about a third of the work.
Under ``trajectory``, a row with a fused whole-batch path (``DAN.trajectory_values``: B4's filter
and QMDP read-out in one C call) takes it instead of the segment loop, in training and in
validation: the same loss and gradient (tested against the loop).
"""

from __future__ import annotations

import time

import torch
from torch import Tensor
from tqdm import tqdm

from dan.datasets.loaders import TrajectorySegments, segments
from dan.errors import DanError
from dan.training import algorithms as alg
from dan.training.context import RunContext
from dan.training.distributed import LOCAL, Dist
from dan.training.harness import BatchStream, Phase
from dan.training.loop import (Piece, Tally, early_stopping, head_rows, imitation, longest_first, n_envs, piece,
                               rollouts, segment_updates, trajectory_update)
from dan.training.policy import EpisodeContext, observations, shift_actions


def train_batch(net, batch: dict, stage, opt, params, cfg, task: str, dist: Dist = LOCAL, call=None, *,
                bptt: int) -> Tally:
    """One batch of trajectories under the configured update schedule (``cfg.update``), cut into
    BPTT segments of ``bptt`` steps (the run's, ``Derived.bptt``: what its loader pads to); its
    :class:`~dan.training.loop.Tally` on this rank. Batches stay on the CPU: the DAN moves what
    it reads. Under DDP (``dist``, ``call = dist.wrap(net)``) this rank trains on its share of
    the batch and each loss is normalised by the real steps of all ranks."""
    call = call or (lambda fn: fn(net))
    batch = longest_first(dist.shard(batch))
    w = cfg.unexpected_weight
    if stage.belief == "observed":                      # the planner alone: one forward, one update
        n_all = sum(dist.sum([float(batch["mask"].sum())]))
        return trajectory_update(lambda net_: [piece(observed_values(net_, batch, task), batch, w)], call, opt,
                                 params, cfg.clip_norm, dist.world, n_all)
    ctx = EpisodeContext.from_batch(batch, task, certain=stage.belief == "true_state")
    segs = list(segments(batch, bptt))
    n_all = dist.sum([float(seg["mask"].sum()) for seg in segs])  # real steps per segment, all ranks
    if not segs:
        return Tally()

    def rollout(net_, i: int, state) -> Piece:
        """Segment ``i`` from ``state`` (None: the batch's reset)."""
        seg = segs[i]
        # Rows are longest first: the trajectories still running are a prefix, and only they are
        # computed (a batch's mean length is about a third of its longest). At least one row: a
        # DDP rank whose share has ended still takes part in the step (its mask adds nothing).
        alive = max(1, int((batch["length"] > seg["t0"]).sum()))
        seg, prev = head_rows(seg, alive), shift_actions(batch["action"])[:alive]
        if state is None:
            state = net_.reset(ctx).head(alive)
        elif cfg.update == "trajectory":
            state = state.head(alive).detach(recurrent_only=True)
        else:
            state = net_.refresh(state.head(alive).detach())
        L = seg["mask"].shape[1]
        values, state = net_.rollout(state, observations(seg, task, stage.observation),
                                     prev[:, seg["t0"]:seg["t0"] + L])
        return piece(values, seg, w, state)

    if cfg.update == "segment":
        return segment_updates(net, rollout, n_all, None, call, opt, params, cfg.clip_norm, dist.world)

    def forward(net_) -> list[Piece]:
        """The whole batch: in one fused call where the row has one (``DAN.trajectory_values``),
        else segment after segment from the batch's reset."""
        state = None
        state = net_.reset(ctx)
        values = net_.trajectory_values(state, observations(batch, task, stage.observation),
                                        shift_actions(batch["action"]), batch["length"], bptt)
        if values is not None:
            return [piece(values, batch, w)]
        return rollouts(net_, rollout, len(segs), state)
    return trajectory_update(forward, call, opt, params, cfg.clip_norm, dist.world, sum(n_all))


@torch.no_grad()
def evaluate(net, batches, stage, cfg, task: str, dist: Dist = LOCAL, *, bptt: int) -> dict[str, float]:
    """Validation: each trajectory from its first step to its end; nothing is updated, so the
    segments (those of training, ``bptt`` steps) change nothing but which rows are still computed. Under DDP
    each rank rolls out its share; the sums are over all ranks, the same on every rank."""
    net.eval()
    w = cfg.unexpected_weight
    tot, steps, correct = 0.0, 0, 0
    for batch in batches:
        batch = longest_first(dist.shard(batch))
        if stage.belief == "observed":
            loss_sum, n, ok = imitation(observed_values(net, batch, task), batch, w)
            tot, steps, correct = tot + loss_sum.item(), steps + int(n), correct + int(ok)
            continue
        ctx = EpisodeContext.from_batch(batch, task, certain=stage.belief == "true_state")
        state = net.reset(ctx)
        prev_all = shift_actions(batch["action"])
        values = net.trajectory_values(state, observations(batch, task, stage.observation), prev_all,
                                       batch["length"], bptt)
        if values is not None:                                   # the whole batch in one fused call
            loss_sum, n, ok = imitation(values, batch, w)
            tot, steps, correct = tot + loss_sum.item(), steps + int(n), correct + int(ok)
            continue
        for seg in segments(batch, bptt):  # segments only to drop ended trajectories, as in training
            alive = max(1, int((batch["length"] > seg["t0"]).sum()))  # >= 1: a DDP share may have ended
            seg, state, prev_all = head_rows(seg, alive), state.head(alive), prev_all[:alive]
            L = seg["mask"].shape[1]
            values, state = net.rollout(state, observations(seg, task, stage.observation),
                                        prev_all[:, seg["t0"]:seg["t0"] + L])
            loss_sum, n, ok = imitation(values, seg, w)
            tot, steps, correct = tot + loss_sum.item(), steps + int(n), correct + int(ok)
    tot, steps, correct = dist.sum([tot, steps, correct])
    return {"loss": tot / max(steps, 1), "acc": correct / max(steps, 1)}


def observed_values(net, batch: dict, task: str) -> Tensor:
    """(B, T, A) the planner's values read at the true state of every step: a stage where the state
    is observed (``Stage.belief == "observed"``) trains the planner alone, no filter."""
    state = net.reset(EpisodeContext.from_batch(batch, task))
    if state.q is None:
        raise DanError(f"{net.spec.id}: a stage with the state observed needs a value-iteration planner")
    return alg.q_at_states(state.q, state.q_index, batch["state"].to(state.q.device))


def stage_data(cfg, d, task: str, stage, split: str, index: int = 0) -> TrajectorySegments:
    """The demonstrations stage ``stage`` (phase ``index``) learns from on ``split``: the trajectory
    kind it imitates (``Stage.demos``), images only when it observes them; training batches shuffled
    by the run's seed, validation (its early stop) in order over the first ``val_envs`` envs."""
    data = dict(batch_size=d.batch_size, segment_len=d.bptt, kind=stage.traj_kind, images=stage.observation == "image")
    if split == "train":
        return TrajectorySegments(cfg.data, "train", task, seed=cfg.seed * 7919 + index, envs=cfg.envs,
                                  group_envs=cfg.group_envs, **data)
    return TrajectorySegments(cfg.data, split, task, shuffle=False, envs=min(cfg.val_envs, n_envs(cfg.data, split)),
                              **data)


def stage_parameters(net, stage) -> list[torch.nn.Parameter]:
    """What this stage trains: the models inside DAN(...) that its observation uses (with the state
    observed, the planner's only)."""
    mods = net.trainable_modules(stage.observation)
    if stage.belief == "observed":
        mods = {k: m for k, m in mods.items() if "P" in net.parts_of[k]}
    if stage.trains is not None:
        mods = {k: m for k, m in mods.items() if net.parts_of[k] & set(stage.trains)}
    return [p for m in mods.values() for p in m.parameters() if p.requires_grad]


def train_e2e(ctx: RunContext, first_phase: int = 0) -> int:
    """Every curriculum stage of the row to its own early stop; returns the next phase index.
    Under torchrun (``ctx.dist``) each rank trains on its share of every batch."""
    cfg, spec, net, run, d, dist = ctx.cfg, ctx.spec, ctx.net, ctx.run, ctx.d, ctx.dist
    task = spec.task
    index = first_phase
    for stage in spec.curriculum:
        if run.phase_finished(index):
            index += 1
            continue
        params = stage_parameters(net, stage)
        opt = torch.optim.RMSprop(params, lr=d.lr, alpha=cfg.rmsprop_decay, eps=cfg.rmsprop_eps)
        train_ds = stage_data(cfg, d, task, stage, "train", index)
        val_ds = stage_data(cfg, d, task, stage, "val", index)
        # Without images the validation set is small: decode it once per stage.
        val = list(val_ds) if stage.observation != "image" else val_ds
        ph = run.begin(Phase(index, stage.name, opt, early_stopping(cfg), BatchStream(train_ds, cfg.workers), d.lr))
        call = dist.wrap(net)  # per stage: DDP registers the parameters that require gradients now
        while run.epochs_left(ph):
            t0 = time.perf_counter()
            net.train()
            tot, steps, correct, skipped, taken = 0.0, 0, 0, 0, 0
            bar = tqdm(ph.stream.take(cfg.epoch_batches), total=cfg.epoch_batches or None, leave=False,
                       desc=f"{spec.id} {stage.name} epoch {ph.stopping.epoch + 1}",
                       disable=not (cfg.progress and dist.main))
            for batch in bar:
                t, n, c, u, k = train_batch(net, batch, stage, opt, params, cfg, task, dist, call, bptt=d.bptt)
                tot, steps, correct, skipped, taken = tot + t, steps + n, correct + c, skipped + k, taken + u
                run.steps += u
                bar.set_postfix(loss=f"{tot / max(steps, 1):.4f}")
            if skipped and not taken:  # no step could be taken: more epochs would only burn patience
                raise DanError(f"{spec.id} stage {stage.name} epoch {ph.stopping.epoch + 1}: every update had a "
                               f"non-finite gradient ({skipped} skipped); the last checkpoint is kept")
            if skipped:
                run.rd.info(f"{stage.name} epoch {ph.stopping.epoch + 1}: {skipped} updates skipped (non-finite gradient)")
            val_m = evaluate(net, val, stage, cfg, task, dist, bptt=d.bptt)
            tot, steps, correct = dist.sum([tot, steps, correct])
            run.end_epoch(ph, {"loss": tot / max(steps, 1), "acc": correct / max(steps, 1), "skipped": skipped},
                          val_m, time.perf_counter() - t0)
        index += 1
    return index


__all__ = ["train_e2e", "train_batch", "evaluate", "observed_values", "stage_data", "stage_parameters"]
