"""``EvalConfig``: one closed-loop evaluation (``danctl eval``). Kept apart from
:mod:`dan.eval.evaluate` and free of torch, so the command line reads its flag defaults from here
without importing torch at ``--help`` time."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from dan.errors import DanError
from dan.eval.env import check_split
from dan.render.settings import CameraSpec, SceneOptions
from dan.sim import MAX_STEPS, task_spec

# The reference rows (dan.eval.reference builds them).
REFERENCE_POLICIES = ("expert", "optimal", "qmdp", "stay", "random")
DEFAULT_BATCH = 50     # envs stepped in lockstep per process (memory: ~5 MB per env with images)
SOLVING_BATCH = 5      # B1, C1 solve a POMDP per env (~1 min of CPU): a killed eval loses one batch at most


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation. Exactly one of ``policy`` and ``run``."""

    split: str = "test500"            # which split's fixed episodes
    task: str | None = None           # A-D; with --run, the run's task (a different one is refused)
    policy: str | None = None         # a reference policy: expert, optimal, qmdp, stay or random
    run: Path | None = None           # a training run directory (runs/<arch>__<regime>__s<seed>)
    envs: int = 500                   # envs 0..envs-1 of the split
    episodes_per_env: int = 1         # fixed episodes 0..K-1 of each env (gen stores 5)
    workers: int = 1                  # processes
    batch: int | None = None          # envs stepped in lockstep per process; None: DEFAULT_BATCH (SOLVING_BATCH for B1, C1)
    video: int = 0                    # write the first K episodes as VP9 WebM
    out: Path | None = None           # output dir (default: <run>/eval_<split>, or runs/ref_<policy>_<task>/eval_<split>)
    seed: int = 0                     # the random policy's seed
    max_steps: int = MAX_STEPS        # step limit (the paper's 238)
    threads: int = 1                  # torch threads per process (ours: more oversubscribe a shared CPU)
    camera: CameraSpec | None = None  # images' camera; None: a run's dataset's (dan.eval.runs), else the default
    scene: SceneOptions | None = None # likewise the scene options

    def validate(self) -> None:
        size = check_split(self.split)
        if (self.policy is None) == (self.run is None):
            raise DanError("give exactly one of --run DIR and --policy " + "|".join(REFERENCE_POLICIES))
        if self.policy is not None:
            if self.policy not in REFERENCE_POLICIES:
                raise DanError(f"unknown policy {self.policy!r}; choose one of {', '.join(REFERENCE_POLICIES)}")
            if self.task is None:
                raise DanError("--policy needs --task A|B|C|D")
        if self.task is not None:
            task_spec(self.task)
        limit = size if size is not None else 1_000_000
        if not 1 <= self.envs <= limit:
            raise DanError(f"--envs must be in 1..{limit} for split {self.split}, got {self.envs}")
        if not 1 <= self.episodes_per_env <= 100:
            raise DanError(f"--episodes-per-env must be in 1..100, got {self.episodes_per_env}")
        if not 1 <= self.workers <= 64:
            raise DanError(f"--workers must be in 1..64, got {self.workers}")
        if self.batch is not None and self.batch < 1:
            raise DanError(f"--batch must be >= 1, got {self.batch}")
        if not 0 <= self.video <= self.envs * self.episodes_per_env:
            raise DanError(f"--video must be in 0..{self.envs * self.episodes_per_env} (the episodes evaluated)")
        if self.max_steps < 1:
            raise DanError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.seed < 0:
            raise DanError(f"--seed must be >= 0, got {self.seed}")
        if not 1 <= self.threads <= 64:
            raise DanError(f"--threads must be in 1..64, got {self.threads}")

    def out_dir(self) -> Path:
        if self.out is not None:
            return Path(self.out)
        if self.run is not None:
            return Path(self.run) / f"eval_{self.split}"
        return Path("runs") / f"ref_{self.policy}_{self.task}" / f"eval_{self.split}"

    def to_json(self) -> dict:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(self).items()}

    def resolved(self) -> "EvalConfig":
        """The run's task, camera and scene filled in, and the batch (a bad run directory is one
        line here)."""
        if self.run is None:
            return self if self.batch is not None else dataclasses.replace(self, batch=DEFAULT_BATCH)
        from dan.eval.runs import open_run
        info = open_run(self.run, self.task)
        batch = self.batch or (SOLVING_BATCH if info.spec.planner == "sarsop" else DEFAULT_BATCH)
        return dataclasses.replace(self, task=info.task, camera=self.camera or info.camera,
                                   scene=self.scene or info.scene, batch=batch)
