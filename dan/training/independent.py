"""The independent regime: each model trained alone on labelled tuples, then composed.

One linear loop, run once per model, each with its own early stop (a *phase* of the run):

    T       (s, a, s', map)   NLL of the successor under the kernel at (s, a): 36 local outcomes
    R       (s, a, r, map)    squared error of R(s, a) (a unit-variance Gaussian NLL, up to constants)
    Z       (state, bits, map) NLL of the observed bits (8 outcomes) at the state
    vision  (image, bits)     binary cross-entropy per head, plus L2 on the conv layers

The map is the task's (full, or walls only in Task D) and Z reads the task's bit variant, so
each model learns what it will be given when composed.

T's and R's tuples (ours, ``ind_actions = "all"``): at each state the expert visited, every
action, answered by the world (``dan.sim.step_all_actions`` on the env's true map), not only the
action the expert took. The expert never collides, so its own tuples never show a blocked move:
T trained on them alone put P(stay | forward into a wall) = 0.000 and VI planned through walls
(A3 0.0 % success, 91.6 % collisions; B3 1.4 %). ``ind_actions = "taken"`` is the paper's
reading, kept for the ablation. The optimiser is Adam (ours,
``ind_lr``); an epoch is ``epoch_batches`` batches of ``ind_batch_size`` tuples.

Vision is pre-trained once per dataset, seed and head set (``vision_dir``) and reused by every
row that needs it (C and D rows, both regimes); see :func:`pretrained_vision`.

The heterogeneous T is trained on 5x5 windows of the map around each tuple's cell (padded with
obstacles beyond the grid, as the model pads the whole map): its 3x3 receptive field makes the
centre kernels exactly the full-map ones (tested), at 1/14 of the cost.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm import tqdm

from dan.datasets.loaders import IndependentTuples
from dan.errors import DanError
from dan.sim import task_spec
from dan.training.checkpoint import load_checkpoint
from dan.training.context import RunContext
from dan.training.harness import BatchStream, Phase, Run
from dan.training.loop import early_stopping, n_envs, to_device
from dan.training.models import VisionCNN
from dan.training.rundir import BEST, RunDir

WINDOW = 5  # map window of the windowed T loss: covers any receptive field up to 5x5


# --- per-model losses: (loss, number correct or None, batch size) ----------------------------
def transition_log_probs(model: nn.Module, map_: Tensor, state: Tensor, action: Tensor | None) -> Tensor:
    """(B, 36) log-probabilities of the kernel at (state, action) of each tuple, layout [θ', dy+1, dx+1];
    with ``action`` None, (B, A, 36): every action's kernel at the tuple's state."""
    n = map_.shape[-1]
    s = state.long()
    th, y, x = s // (n * n), (s // n) % n, s % n
    B = s.shape[0]
    rows = torch.arange(B, device=s.device)
    if hasattr(model, "kernels"):  # homogeneous: one kernel per (action, heading)
        K = model.kernels()[:, th].transpose(0, 1)          # (B, A, 4, 3, 3)
    else:
        K = _windowed_kernels(model, map_, y, x, th)
    lp = K.flatten(2).clamp_min(1e-30).log()               # (B, A, 36)
    return lp if action is None else lp[rows, action.long()]


def _windowed_kernels(model: nn.Module, map_: Tensor, y: Tensor, x: Tensor, th: Tensor) -> Tensor:
    """(B, A, 4, 3, 3) kernels of a heterogeneous T at each tuple's cell, from its 5x5 map window."""
    B = y.shape[0]
    rows = torch.arange(B, device=y.device)
    r = WINDOW // 2
    padded = F.pad(map_.float(), (r, r, r, r), value=1.0)   # beyond the grid = obstacle, as the model pads
    iy = y.view(B, 1, 1) + torch.arange(WINDOW, device=y.device).view(1, WINDOW, 1)
    ix = x.view(B, 1, 1) + torch.arange(WINDOW, device=y.device).view(1, 1, WINDOW)
    win = padded[rows.view(B, 1, 1), iy, ix]                # (B, 5, 5) centred on (y, x)
    return model(win)[rows, :, th, r, r]                    # model: (B, A, 4, 5, 5, 4, 3, 3)


def successor_index(state: Tensor, next_state: Tensor, n: int) -> Tensor:
    """Index in [θ', dy+1, dx+1] (36) of s' relative to s; deterministic moves are within one cell."""
    s, s2 = state.long(), next_state.long()
    y, x, y2, x2 = (s // n) % n, s % n, (s2 // n) % n, s2 % n
    dy, dx = y2 - y, x2 - x
    if bool(((dy.abs() > 1) | (dx.abs() > 1)).any()):
        raise DanError("a transition tuple moves more than one cell; the dataset is not a navigation dataset")
    return (s2 // (n * n)) * 9 + (dy + 1) * 3 + (dx + 1)


def _map(batch: dict, task: str) -> Tensor:
    return batch["walls"] if task_spec(task).map == "walls" else batch["occupied"]


def loss_T(net, batch: dict, task: str) -> tuple[Tensor, Tensor | None]:
    """NLL of the successor; with ``next_state_all`` in the batch, of every action's successor
    at the tuple's state (correct: states whose every action's likeliest successor is right)."""
    m = _map(batch, task)
    if "next_state_all" in batch:
        lp = transition_log_probs(net.models["transition"], m, batch["state"], None)   # (B, A, 36)
        s = batch["state"].unsqueeze(1).expand_as(batch["next_state_all"])
        target = successor_index(s, batch["next_state_all"], m.shape[-1])              # (B, A)
        nll = -lp.gather(2, target.unsqueeze(2)).mean()
        return nll, (lp.argmax(2) == target).all(1).sum()
    lp = transition_log_probs(net.models["transition"], m, batch["state"], batch["action"])
    target = successor_index(batch["state"], batch["next_state"], m.shape[-1])
    return F.nll_loss(lp, target), (lp.argmax(1) == target).sum()


def loss_R(net, batch: dict, task: str) -> tuple[Tensor, Tensor | None]:
    """Squared error of R(s, a); with ``reward_all`` in the batch, of every action's reward at s."""
    m = _map(batch, task)
    R = net.models["reward"](m, batch["goal"])              # (B, A, 4, n, n)
    B = R.shape[0]
    rows = torch.arange(B, device=R.device)
    if "reward_all" in batch:
        pred = R.flatten(2)[rows, :, batch["state"].long()]  # (B, A)
        return (pred - batch["reward_all"].float()).pow(2).mean(), None
    pred = R.flatten(2)[rows, batch["action"].long(), batch["state"].long()]
    return (pred - batch["reward"].float()).pow(2).mean(), None


def obs_index(bits: Tensor) -> Tensor:
    """(B, 3) bits (front-left, front, front-right) -> packed o = 4·fl + 2·f + fr (dan.sim)."""
    b = bits.long()
    return 4 * b[:, 0] + 2 * b[:, 1] + b[:, 2]


def loss_Z(net, batch: dict, task: str) -> tuple[Tensor, Tensor | None]:
    z = net.models["z"]
    M = z.map_features(_map(batch, task))                   # (B, 4, n, n, 8) log P(o | s)
    o = obs_index(batch[f"bits_{task_spec(task).bits_variant}"])
    lp = z.log_prob(M, batch["state"], o)
    B = M.shape[0]
    pred = M.reshape(B, -1, M.shape[-1])[torch.arange(B), batch["state"].long()].argmax(-1)
    return -lp.mean(), (pred == o).sum()


def loss_vision(cnn, batch: dict, l2: float) -> tuple[Tensor, Tensor | None]:
    """BCE of each head on its bit variant (heads in the model's order) + L2 on conv weights."""
    logits = cnn(batch["image"])                            # (B, H, 3)
    target = torch.stack([batch[f"bits_{h}"] for h in cnn.heads], 1).float()
    loss = F.binary_cross_entropy_with_logits(logits, target)
    reg = sum(p.pow(2).sum() for p in cnn.conv_parameters())
    correct = ((logits > 0) == target.bool()).all(-1).all(-1).sum()
    return loss + l2 * reg, correct


# --- which models a row trains alone ------------------------------------------------------------
def independent_models(net) -> list[tuple[str, str]]:
    """(phase name, tuple kind) of every learned model the row trains alone, in training order.
    Vision is handled by :func:`pretrained_vision` (shared across rows)."""
    spec, models = net.spec, net.models
    todo = []
    pre = spec.pretrained if spec.joint else spec.learned
    trained_alone = {name for name in models if net.parts_of[name] & pre and not net.parts_of[name] & spec.joint}
    trained_alone -= net.reused_models()  # copied from another row's run, never retrained
    for name, kind in (("transition", "T"), ("reward", "R"), ("z", "Z")):
        if name in trained_alone:
            todo.append((kind, kind))
    # The C / C* controllers are trained alone by dan.training.controllers, after these.
    unsupported = trained_alone - {"transition", "reward", "z", "vision", "controller"}
    if unsupported:
        raise DanError(f"architecture {spec.id}: training {', '.join(sorted(unsupported))} alone is not "
                       f"implemented yet (f-HF's Z, the f-LSTM)")
    return todo


LOSSES = {"T": loss_T, "R": loss_R, "Z": loss_Z}
MODEL_OF = {"T": "transition", "R": "reward", "Z": "z"}


def train_independent(ctx: RunContext, first_phase: int = 0) -> int:
    """Train each of the network's independent models to its own early stop; returns the next phase index."""
    cfg, spec, net, run, device = ctx.cfg, ctx.spec, ctx.net, ctx.run, ctx.device
    task = spec.task
    index = first_phase
    for name, kind in independent_models(net):
        if run.phase_finished(index):
            index += 1
            continue
        model = net.models[MODEL_OF[kind]]
        model.requires_grad_(True)
        params = [p for p in model.parameters() if p.requires_grad]
        opt = torch.optim.Adam(params, lr=cfg.ind_lr)
        train_ds = IndependentTuples(cfg.data, kind, "train", task=task, batch_size=cfg.ind_batch_size,
                                     seed=cfg.seed * 7919 + index, envs=cfg.envs,
                                     all_actions=kind in ("T", "R") and cfg.ind_actions == "all")
        val = _val_batches(cfg, kind, task)
        ph = run.begin(Phase(index, name, opt, early_stopping(cfg), BatchStream(train_ds, cfg.workers), cfg.ind_lr))
        loss_fn = LOSSES[kind]
        while run.epochs_left(ph):
            t0 = time.perf_counter()
            net.train()
            tot, correct, count = 0.0, 0, 0
            bar = tqdm(ph.stream.take(cfg.epoch_batches), total=cfg.epoch_batches or None, leave=False,
                       desc=f"{spec.id} {name} epoch {ph.stopping.epoch + 1}", disable=not cfg.progress)
            for batch in bar:
                batch = to_device(batch, device)
                loss, ok = loss_fn(net, batch, task)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                run.steps += 1
                B = len(batch["state"])
                tot, count = tot + loss.item() * B, count + B
                correct += int(ok) if ok is not None else 0
            train_m = {"loss": tot / max(count, 1), "acc": correct / count if kind != "R" else None}
            val_m = _evaluate(net, val, loss_fn, task, device, kind)
            run.end_epoch(ph, train_m, val_m, time.perf_counter() - t0)
        model.requires_grad_(not (spec.joint and not net.parts_of[MODEL_OF[kind]] & spec.joint))
        index += 1
    return index


def _evaluate(net, batches, loss_fn, task, device, kind) -> dict[str, float]:
    net.eval()
    tot, correct, count = 0.0, 0, 0
    with torch.no_grad():
        for b in batches:
            b = to_device(b, device)
            loss, ok = loss_fn(net, b, task)
            B = len(b["state"])
            tot, count = tot + loss.item() * B, count + B
            correct += int(ok) if ok is not None else 0
    return {"loss": tot / max(count, 1), "acc": correct / max(count, 1) if kind != "R" else None}


def _val_batches(cfg, kind: str, task: str) -> list[dict]:
    ds = IndependentTuples(cfg.data, kind, "val", task=task, batch_size=4096, shuffle=False,
                           envs=min(cfg.val_envs, n_envs(cfg.data, "val")),
                           all_actions=kind in ("T", "R") and cfg.ind_actions == "all")
    return list(ds)


# --- shared vision pre-training -------------------------------------------------------------------
def vision_dir(cfg, heads: tuple[str, ...], fingerprint: str) -> Path:
    """Where the shared CNN for this dataset, seed and head set lives."""
    if cfg.vision_dir is not None:
        return Path(cfg.vision_dir)
    return Path("runs") / f"vision-{'-'.join(heads)}__{fingerprint[:12]}__s{cfg.seed}"


def pretrained_vision(cfg, net, device: torch.device, fingerprint: str, log=print):
    """The vision CNN of ``net``'s head set, trained once (its own run directory, resumable) and
    loaded by every row that needs it. Returns the trained :class:`VisionCNN`."""
    heads = net.models["vision"].heads
    task = net.spec.task  # its images and bit variants; rows of one task share the head set
    path = vision_dir(cfg, heads, fingerprint)
    with torch.random.fork_rng(devices=[]):  # its initial weights from the run's seed, the caller's state untouched
        torch.manual_seed(cfg.seed)
        cnn = VisionCNN(heads, out=3, image_shape=net.models["vision"].image_shape)
    cnn = cnn.to(device)
    holder = nn.Module()
    holder.models = nn.ModuleDict({"vision": cnn})
    arch = f"vision-{'-'.join(heads)}"
    done = path / BEST
    if done.is_file() and (path / "complete").is_file():
        ck = load_checkpoint(done, arch=arch, model=holder, kind="best")
        holder.load_state_dict(ck["model"])
        log(f"vision: reusing the pre-trained CNN in {path}")
        return cnn
    identity = {"vision": {"heads": list(heads), "l2": cfg.vision_l2, "lr": cfg.ind_lr,
                           "batch": cfg.ind_batch_size, "epoch_batches": cfg.epoch_batches, "seed": cfg.seed,
                           "envs": cfg.envs, "val_envs": cfg.val_envs, "workers": cfg.workers,
                           "patience": [cfg.patience, cfg.later_patience, cfg.decays, cfg.decay]},
                "data": fingerprint}
    resume = (path / "config.json").is_file() and (path / "last.pt").is_file()
    rd = RunDir(path, identity, resume=resume)
    rd.start({"kind": "shared vision pre-training", "data": str(cfg.data), "task": task})
    run = Run(rd, arch, holder, cfg.max_epochs)
    if resume:
        run.load()
    if not run.phase_finished(0):
        opt = torch.optim.Adam(cnn.parameters(), lr=cfg.ind_lr)
        train_ds = IndependentTuples(cfg.data, "vision", "train", task=task, batch_size=cfg.ind_batch_size,
                                     seed=cfg.seed * 7919 + 99, envs=cfg.envs)
        val_ds = IndependentTuples(cfg.data, "vision", "val", task=task, batch_size=cfg.ind_batch_size,
                                   shuffle=False, envs=min(cfg.val_envs, n_envs(cfg.data, "val")))
        ph = run.begin(Phase(0, "vision", opt, early_stopping(cfg), BatchStream(train_ds, cfg.workers), cfg.ind_lr))
        while run.epochs_left(ph):
            t0 = time.perf_counter()
            cnn.train()
            tot, correct, count = 0.0, 0, 0
            for batch in ph.stream.take(cfg.epoch_batches):
                batch = to_device(batch, device)
                loss, ok = loss_vision(cnn, batch, cfg.vision_l2)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                run.steps += 1
                B = len(batch["image"])
                tot, correct, count = tot + loss.item() * B, correct + int(ok), count + B
            cnn.eval()
            vt, vc, vn = 0.0, 0, 0
            with torch.no_grad():
                for b in val_ds:
                    b = to_device(b, device)
                    loss, ok = loss_vision(cnn, b, 0.0)  # validation: the data term only
                    vt, vc, vn = vt + loss.item() * len(b["image"]), vc + int(ok), vn + len(b["image"])
            run.end_epoch(ph, {"loss": tot / max(count, 1), "acc": correct / max(count, 1)},
                          {"loss": vt / max(vn, 1), "acc": vc / max(vn, 1)}, time.perf_counter() - t0)
    run.complete()
    (path / "complete").write_text("done\n")
    rd.close()
    log(f"vision: pre-trained CNN in {path}")
    return cnn


__all__ = ["train_independent", "pretrained_vision", "transition_log_probs", "successor_index", "loss_T", "loss_R",
           "loss_Z", "loss_vision", "independent_models", "vision_dir", "obs_index"]
