"""Data-parallel training under ``torchrun`` (DistributedDataParallel; gloo on CPU, NCCL on GPU).

Every rank reads the same stream of global batches (same seed, same position: resume is
unchanged) and trains on its own contiguous share of each batch's trajectories
(:meth:`Dist.shard`), so N ranks at batch B see exactly the batches one process sees at batch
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
        """This rank's contiguous share of a batch's trajectories (tensors whose first dimension
        is the batch's). A rank whose share is empty (a last batch smaller than the world) gets
        the first trajectory with its mask cleared: it takes part in every collective but adds
        no loss and no steps."""
        if self.world == 1:
            return batch
        B = int(batch["mask"].shape[0])
        rows = torch.arange(B).tensor_split(self.world)[self.rank]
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


__all__ = ["Dist", "LOCAL", "Unit", "setup", "teardown", "torchrun_env"]
