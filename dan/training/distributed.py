"""Data-parallel training under ``torchrun`` (DistributedDataParallel; gloo on CPU, NCCL on GPU).

Every rank reads the same stream of global batches (same seed, same position: resume is
unchanged) and trains on its own share of each batch's trajectories, whole environments
balanced by length (:meth:`Dist.shard`), so N ranks at batch B see exactly the batches one process sees at batch
B. The imitation loss is normalised by the **global** number of real steps times N (DDP
averages gradients over the ranks), so the update equals the single-process one up to float
rounding. Metrics and the validation loss are summed over ranks and rank 0's result is
broadcast, so every rank takes the same early-stopping and lr decisions; only rank 0 writes the
run directory (checkpoints, metrics, log).

The training step runs through :class:`Unit`, a module whose ``forward`` calls a function on
the DAN: DDP syncs gradients only for computation done inside its ``forward``, and a DAN step
(reset, rollout, refresh over several segments) is not one ``net(x)`` call.
"""

from __future__ import annotations

import datetime
import os
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.distributed as tdist
from torch import Tensor, nn

from dan.errors import DanError

# The process group's timeout: rank 0 alone pre-trains a shared vision CNN while the others wait.
TIMEOUT = datetime.timedelta(hours=24)
TORCHRUN_HINT = "torchrun --nproc-per-node N -m dan.cli.main train ..."


@dataclass(frozen=True)
class Dist:
    """This process's place in the job; ``world == 1``: one process, every method a no-op."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def shard(self, batch: dict) -> dict:
        """This rank's share of a batch's trajectories (:func:`balanced_shares`; tensors whose
        first dimension is the batch's). A rank whose share is empty (a last batch smaller than the world) gets
        the first trajectory with its mask cleared: it takes part in every collective but adds
        no loss and no steps."""
        if self.world == 1:
            return batch
        B = int(batch["mask"].shape[0])
        rows = balanced_shares(batch, self.world)[self.rank]
        empty = len(rows) == 0
        if empty:
            rows = torch.zeros(1, dtype=torch.long)
        out = {k: (v[rows] if isinstance(v, Tensor) and v.dim() > 0 and v.shape[0] == B else v)
               for k, v in batch.items()}
        if empty:
            out["mask"] = torch.zeros_like(out["mask"])
        return out

    def sum(self, values: list[float]) -> list[float]:
        """Sums over ranks (float64), the same bits on every rank (rank 0's, broadcast)."""
        if self.world == 1:
            return list(values)
        t = torch.tensor(values, dtype=torch.float64, device=self.device)
        tdist.all_reduce(t)
        tdist.broadcast(t, src=0)
        return t.tolist()

    def barrier(self) -> None:
        if self.world > 1:
            tdist.barrier()

    def wrap(self, net: nn.Module) -> Callable[[Callable[[nn.Module], Tensor]], Tensor]:
        """``call(fn) -> fn(net)``; with several ranks through DDP, so the gradients of what
        ``fn`` computes are averaged over the ranks in ``backward``. Make one per phase: DDP
        registers the parameters that require gradients when it is built."""
        if self.world == 1:
            return lambda fn: fn(net)
        ddp = nn.parallel.DistributedDataParallel(
            Unit(net), device_ids=[self.device.index] if self.device.type == "cuda" else None,
            find_unused_parameters=True)  # a stage trains some parts; a later segment skips Z (correction at t = 0)
        return lambda fn: ddp(fn)


class Unit(nn.Module):
    """``forward(fn) = fn(net)``: lets DDP see a whole DAN training step as one forward."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, fn: Callable[[nn.Module], Tensor]) -> Tensor:
        return fn(self.net)


LOCAL = Dist()


def balanced_shares(batch: dict, world: int) -> list[Tensor]:
    """Each rank's rows of a batch: whole environments (consecutive rows with the same ``env``;
    each row its own group without it), about as many per rank (what is computed once per map
    costs the same on every rank), dealt longest total first to the least loaded rank that has
    room, so the ranks' real steps — the filter's work, and the wait at each gradient sync —
    come out about equal (contiguous halves of 20 environments differed by ~13 % of a rank's
    steps on B4's batches, dealt by length ~1 %). Rows keep their order within a share;
    deterministic. Which rank computes which trajectory changes nothing but float rounding:
    the loss is a sum over all ranks."""
    B = int(batch["mask"].shape[0])
    env = batch.get("env")
    length = batch["mask"].sum(1) if "length" not in batch else batch["length"]
    if env is None or len(env) != B:
        env = torch.arange(B)
    starts = [0] + [i for i in range(1, B) if int(env[i]) != int(env[i - 1])]
    groups = [(a, b) for a, b in zip(starts, starts[1:] + [B])]
    load = [int(length[a:b].sum()) for a, b in groups]
    cap = -(-len(groups) // world)
    owner, tot, cnt = [0] * len(groups), [0] * world, [0] * world
    for g in sorted(range(len(groups)), key=lambda g: (-load[g], g)):
        r = min((r for r in range(world) if cnt[r] < cap), key=lambda r: (tot[r], r))
        owner[g], tot[r], cnt[r] = r, tot[r] + load[g], cnt[r] + 1
    return [torch.tensor([i for g, (a, b) in enumerate(groups) if owner[g] == r for i in range(a, b)],
                         dtype=torch.long) for r in range(world)]


def torchrun_env() -> bool:
    """True when launched by torchrun (or any launcher that sets its variables) with > 1 process."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def setup(ddp: bool, device: torch.device) -> Dist:
    """Join the torchrun job (``--ddp`` or torchrun's environment with WORLD_SIZE > 1); else
    one process. ``device``: cuda becomes this rank's GPU (LOCAL_RANK)."""
    if not (ddp or torchrun_env()):
        return Dist(device=device)
    missing = [k for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT") if k not in os.environ]
    if missing:
        raise DanError(f"--ddp: start the processes with torchrun ({TORCHRUN_HINT}); {missing[0]} is not set")
    rank, world, local = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"]), int(os.environ["LOCAL_RANK"])
    if device.type == "cuda":
        if local >= torch.cuda.device_count():
            raise DanError(f"rank {rank}: LOCAL_RANK {local} but only {torch.cuda.device_count()} CUDA devices here")
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    if not tdist.is_initialized():
        tdist.init_process_group("nccl" if device.type == "cuda" else "gloo", timeout=TIMEOUT)
    return Dist(rank=rank, world=world, local_rank=local, device=device)


def teardown(d: Dist) -> None:
    if d.world > 1 and tdist.is_initialized():
        tdist.destroy_process_group()


__all__ = ["Dist", "LOCAL", "Unit", "balanced_shares", "setup", "teardown", "torchrun_env"]
