"""``RunContext``: what every training phase of one run reads, in one typed value.

The orchestration (:mod:`dan.training.runner`) builds it once a run is prepared and opened;
each phase (independent models, the C / C* controller, the e2e curriculum) takes it whole
instead of seven loose arguments.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dan.training.archs import ArchSpec
from dan.training.config import Derived, TrainConfig
from dan.training.distributed import LOCAL, Dist
from dan.training.harness import Run
from dan.training.network import Network


@dataclass(frozen=True)
class RunContext:
    """One run as its phases see it."""

    cfg: TrainConfig            # the run's configuration, as given
    spec: ArchSpec              # the architecture row it trains
    net: Network                # the network (a DAN or an unstructured baseline), on ``device``
    run: Run                    # rows, checkpoints and the phase being trained
    device: torch.device        # where the network lives
    d: Derived                  # the settings resolved from the task and row (lr, batch size, BPTT, out)
    dist: Dist = LOCAL          # this process's place in a torchrun job (one process by default)

    @property
    def task(self) -> str:
        return self.spec.task


__all__ = ["RunContext"]
