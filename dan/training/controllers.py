"""LSTM controllers trained alone (rows D5 and D6): *C* and *C**.

Both are trained by the imitation loss (NLL of the expert action at every step, Task D's
unexpected steps x10, as in the e2e regime), the rest of the row fixed, with the e2e regime's
optimiser (RMSProp, the task's lr and batch, truncated BPTT over consecutive segments from each
trajectory's first step, the LSTM state carried detached) and its own early stop: one phase,
after the row's independently trained T, R and Z.

- **C** (``control_training = "fully_observed"``): the robot's state is known. (ours) The
  controller's planner input is the row's own independently trained VI (on the task's partial,
  walls-only map) read at the **true state**, Q(s_t, ·); no filter runs.
- **C*** (``"behind_fixed"``): the controller sits behind the row's fixed, independently trained
  HF (HF-bel from the episode's initial belief) and VI — the composed row, with only the
  controller's weights trained.

(ours) Both read the ground-truth bits while trained (walls-only for the filter, all-obstacles
for the controller): vision is trained alone on those bits and joins only when the row is
composed. Q is computed once per batch without gradients (nothing it depends on is trained here).
"""

from __future__ import annotations

import time
from dataclasses import replace

import torch
from torch import Tensor
from tqdm import tqdm

from dan.datasets.loaders import TrajectorySegments, segments
from dan.errors import DanError
from dan.training import algorithms as alg
from dan.training.context import RunContext
from dan.training.distributed import LOCAL, Dist
from dan.training.harness import BatchStream, Phase
from dan.training.loop import Piece, early_stopping, head_rows, imitation, longest_first, n_envs, piece, rollouts, \
    segment_updates, trajectory_update
from dan.training.policy import EpisodeContext, observations, shift_actions

PHASE_NAMES = {"fully_observed": "C", "behind_fixed": "C*"}


def controller_phase(net) -> str | None:
    """The phase name ("C" or "C*") when ``net``'s row trains its LSTM controller alone, else None
    (a controller inside DAN(...), a reused one, SM or none)."""
    spec = net.spec
    names = [k for k in ("controller", "controller_f") if k in net.models]
    if not names or "C" in spec.joint or "C" not in (spec.pretrained if spec.joint else spec.learned):
        return None
    if set(names) <= net.reused_models():
        return None
    if "controller_f" in names:
        raise DanError(f"architecture {spec.id}: training the f-LSTM controller alone is not implemented "
                       f"(it reads CNN-f features; train it inside DAN(...))")
    return PHASE_NAMES[spec.control_training]


def controller_values(net, state, seg: dict, prev: Tensor, fully_observed: bool):
    """The controller's action values over a segment (B, L, 4) and the next state."""
    obs = observations(seg, net.spec.task, "bits")
    if not fully_observed:
        return net.rollout(state, obs, prev)
    dev = net.device
    v = alg.q_at_states(state.q, state.q_index, seg["state"].to(dev).long())   # (B, L, 4) at the true states
    values, lstm = net.models["controller"].rollout(obs[..., net.ctrl_head, :].to(dev), v, prev.to(dev).long(),
                                                   state.lstm)
    return values, replace(state, lstm=lstm, last_action=prev[:, -1].to(dev).long(), t=state.t + prev.shape[1])


def controller_batch(net, batch: dict, fully_observed: bool, opt, params, cfg, dist: Dist = LOCAL,
                     call=None, *, bptt: int) -> tuple[float, int, int, int]:
    """One batch of whole trajectories in BPTT segments of ``bptt`` steps: (loss sum, real steps,
    correct argmaxes, updates), this rank's share. Under DDP (``call = dist.wrap(net)``) as the e2e loop: this rank's share of the
    batch, each loss normalised by the real steps of all ranks."""
    call = call or (lambda fn: fn(net))
    batch = longest_first(dist.shard(batch))  # longest first: only the trajectories still running are computed
    with torch.no_grad():
        state = net.reset(EpisodeContext.from_batch(batch, net.spec.task))
    prev_all = shift_actions(batch["action"])
    segs = list(segments(batch, bptt))
    n_all = dist.sum([float(seg["mask"].sum()) for seg in segs])  # real steps per segment, all ranks

    def rollout(net_, i: int, state) -> Piece:
        seg = segs[i]
        alive = max(1, int((batch["length"] > seg["t0"]).sum()))  # a rank whose share ended still takes part
        seg, state, prev = head_rows(seg, alive), state.head(alive), prev_all[:alive]
        if not seg["first"]:
            state = state.detach(recurrent_only=True)
        L = seg["mask"].shape[1]
        values, state = controller_values(net_, state, seg, prev[:, seg["t0"]:seg["t0"] + L], fully_observed)
        return piece(values, seg, cfg.unexpected_weight, state)

    if cfg.update == "segment":
        t = segment_updates(net, rollout, n_all, state, call, opt, params, cfg.clip_norm, dist.world)
    elif segs:
        t = trajectory_update(lambda net_: rollouts(net_, rollout, len(segs), state), call, opt, params,
                              cfg.clip_norm, dist.world, sum(n_all))
    else:
        return 0.0, 0, 0, 0
    return t.loss, t.steps, t.correct, t.updates


@torch.no_grad()
def evaluate_controller(net, batches, fully_observed: bool, cfg, dist: Dist = LOCAL) -> dict[str, float]:
    """Validation loss and accuracy over ``batches``; under DDP each rank its share, summed."""
    net.eval()
    tot, steps, correct = 0.0, 0, 0
    for batch in batches:
        batch = dist.shard(batch)
        state = net.reset(EpisodeContext.from_batch(batch, net.spec.task))
        values, _ = controller_values(net, state, batch, shift_actions(batch["action"]), fully_observed)
        loss_sum, n, ok = imitation(values, batch, cfg.unexpected_weight)
        tot, steps, correct = tot + loss_sum.item(), steps + int(n), correct + int(ok)
    tot, steps, correct = dist.sum([tot, steps, correct])
    return {"loss": tot / max(steps, 1), "acc": correct / max(steps, 1)}


def train_controller(ctx: RunContext, first_phase: int) -> int:
    """The C / C* phase of the row (if it has one) to its own early stop; returns the next phase
    index. Under torchrun (``ctx.dist``) data parallel as the e2e regime (each rank its share of
    every batch)."""
    cfg, spec, net, run, d, dist = ctx.cfg, ctx.spec, ctx.net, ctx.run, ctx.d, ctx.dist
    name = controller_phase(net)
    if name is None:
        return first_phase
    index = first_phase
    if run.phase_finished(index):
        return index + 1
    fully = spec.control_training == "fully_observed"
    ctrl = net.models["controller"]
    flags = {k: p.requires_grad for k, p in net.named_parameters()}
    net.requires_grad_(False)          # everything but the controller is fixed
    ctrl.requires_grad_(True)
    params = list(ctrl.parameters())
    call = dist.wrap(net)  # after requires_grad is set: DDP registers the parameters that require gradients
    opt = torch.optim.RMSprop(params, lr=d.lr, alpha=cfg.rmsprop_decay, eps=cfg.rmsprop_eps)
    train_ds = TrajectorySegments(cfg.data, "train", spec.task, batch_size=d.batch_size, segment_len=d.bptt,
                                  seed=cfg.seed * 7919 + index, envs=cfg.envs, group_envs=cfg.group_envs)
    val = list(TrajectorySegments(cfg.data, "val", spec.task, batch_size=d.batch_size, segment_len=d.bptt,
                                  shuffle=False, envs=min(cfg.val_envs, n_envs(cfg.data, "val"))))
    ph = run.begin(Phase(index, name, opt, early_stopping(cfg), BatchStream(train_ds, cfg.workers), d.lr))
    while run.epochs_left(ph):
        t0 = time.perf_counter()
        net.train()
        tot, steps, correct = 0.0, 0, 0
        bar = tqdm(ph.stream.take(cfg.epoch_batches), total=cfg.epoch_batches or None, leave=False,
                   desc=f"{spec.id} {name} epoch {ph.stopping.epoch + 1}", disable=not (cfg.progress and dist.main))
        for batch in bar:
            t, n, c, u = controller_batch(net, batch, fully, opt, params, cfg, dist, call, bptt=d.bptt)
            tot, steps, correct = tot + t, steps + n, correct + c
            run.steps += u
            bar.set_postfix(loss=f"{tot / max(steps, 1):.4f}")
        val_m = evaluate_controller(net, val, fully, cfg, dist)
        tot, steps, correct = dist.sum([tot, steps, correct])
        run.end_epoch(ph, {"loss": tot / max(steps, 1), "acc": correct / max(steps, 1)}, val_m,
                      time.perf_counter() - t0)
    for k, p in net.named_parameters():
        p.requires_grad_(flags[k])
    return index + 1


__all__ = ["controller_phase", "controller_values", "controller_batch", "evaluate_controller", "train_controller",
           "PHASE_NAMES"]
