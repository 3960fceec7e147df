"""The four tasks as data: the one table every stage reads.

Which map a task gives the robot, what the robot observes, which stored trajectory kind it
learns from and whether it needs images are decided here and nowhere else; the dataset
schema, loaders, export, experts, training and eval import them. How a task is learned (the
learning rate, the BPTT length) is training's (``dan.training.config``), not the domain's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from dan.errors import DanError

TrajKind = Literal["A", "BC", "D"]
MapKind = Literal["full", "walls"]
ObservationKind = Literal["state", "bits", "image"]
BitsVariant = Literal["all", "walls"]


@dataclass(frozen=True)
class TaskSpec:
    """One task's rules."""

    id: str                                      # "A" | "B" | "C" | "D"
    map: MapKind                                 # the map given to the robot: full (walls + furniture) or walls only
    observation: ObservationKind                 # what the robot observes at each step
    traj_kind: TrajKind                          # the stored expert trajectories it learns from (B and C share BC)
    needs_images: bool                           # reads the camera images of its trajectories
    # The bit variant the robot's filter / observation model reads (Task D's walls-only head,
    # as in the paper; for A the bits are labels only). The expert and the SM controller always act on
    # the all-obstacle bits, whatever the task.
    bits_variant: BitsVariant

    def robot_map(self, occupied: np.ndarray, walls: np.ndarray) -> np.ndarray:
        """The map this task gives the robot, picked from an env's full and walls-only maps."""
        return walls if self.map == "walls" else occupied


TASK_SPECS: dict[str, TaskSpec] = {s.id: s for s in (
    TaskSpec("A", map="full", observation="state", traj_kind="A", needs_images=False,
             bits_variant="all"),
    TaskSpec("B", map="full", observation="bits", traj_kind="BC", needs_images=False,
             bits_variant="all"),
    TaskSpec("C", map="full", observation="image", traj_kind="BC", needs_images=True,
             bits_variant="all"),
    TaskSpec("D", map="walls", observation="image", traj_kind="D", needs_images=True,
             bits_variant="walls"),
)}

# Derived, in table order: the stored trajectory kinds and those stored with images.
TRAJ_KINDS: tuple[str, ...] = tuple(dict.fromkeys(s.traj_kind for s in TASK_SPECS.values()))
IMAGE_KINDS: tuple[str, ...] = tuple(dict.fromkeys(s.traj_kind for s in TASK_SPECS.values() if s.needs_images))


def task_spec(task: str) -> TaskSpec:
    """The spec of ``task``; a one-line DanError for an unknown one."""
    try:
        return TASK_SPECS[task]
    except (KeyError, TypeError):
        raise DanError(f"unknown task {task!r}; choose one of {', '.join(TASK_SPECS)}") from None
