"""The plan of ``danctl reproduce``: which runs, at what scale, in what order.

A plan is a list of :class:`Step`, one per (row, seed), each a run directory
``<out>/<row>__<regime>__s<seed>`` (the name ``danctl train`` gives it). The order puts every run
a row reuses before it (C1 after B1, D7 after D5, D8 after D6: ``ArchSpec.reused``), seeds in
turn (every row's seed 0 first, so one sitting gives a whole table); the shared vision CNN of a
task and seed (``<out>/vision-<heads>__s<seed>``) is trained by the first step that needs it and
loaded by the others. Nothing here trains or reads a dataset's shards.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

from dan.errors import DanError
from dan.eval.contrasts import CONTRASTS
from dan.sim import TASK_SPECS, task_spec
from dan.training.archs import ARCHS, ArchSpec
from dan.training.config import run_name
from dan.training.policy import bit_heads
from dan.training.train import admitted_regime

# A block per task (its rows A1..., the baselines apart as U), named by the task's letter.
BLOCKS = {t: [r for r in ARCHS if r[0] == t] for t in TASK_SPECS} | {"U": [r for r in ARCHS if r.startswith("U-")]}
MAX_SEEDS = 100
Scale = Literal["full", "reduced"]
SCALES: tuple[str, ...] = get_args(Scale)


@dataclass(frozen=True)
class RowScale:
    """How much one row trains; every field maps onto ``danctl train``'s flag of the same name."""

    envs: int | None                 # train environments (None: all the dataset holds)
    max_epochs: int | None           # cap per stage / model (None: to the early stop)
    epoch_batches: int = 100
    val_envs: int = 200
    search_epochs: int = 10          # unstructured rows: the search's epoch cap per point
    search_envs: int | None = None
    search_grid: str | None = None   # None: the paper's 27 points


# (ours) The profiles. "full": Task A and B rows at the paper's scale, to their early stops (the
# independently trained models at most INDEPENDENT_CAP epochs each); the
# image rows (C, D) on a CPU capped at 10 epochs of 20 batches a stage (an image batch is 10-16
# CPU s, an early stop at least 17 CPU hours a row: docs/training.md), at the paper's scale on a
# GPU; the unstructured search on 8 of its 27 points, 5 epochs each, on at most 1,000 envs (the
# chosen point is then retrained like the DAN rows). U-A on a CPU as the image rows: its CNN
# re-encodes the map at every step (the location is one of its channels), 35-45 CPU s a batch of
# 64 trajectories at N = 3, so an early stop is weeks of CPU; its search then on the 4 points of
# N = 3 (N = 5 doubles the cost), one epoch each. "reduced": a tenth of the data and short stages
# everywhere (the scale of docs/results.md's ablation).
_GRID8 = "3,5:128,512:512,2048"
_GRID4 = "3:128,512:512,2048"
# (ours) Independently trained T, R and Z never reach their early stop at full scale: their
# validation NLL keeps halving (T's 5e-5 at epoch 30), so patience never runs out and a row would
# train for days; 30 epochs a model is what the shipped zoo's independent rows had.
INDEPENDENT_CAP = 30
PROFILES: dict[tuple[str, str], RowScale] = {
    ("full", "nonimage"): RowScale(None, None, search_epochs=5, search_envs=1000, search_grid=_GRID8),
    ("full", "image-cpu"): RowScale(None, 10, epoch_batches=20, val_envs=50, search_epochs=3, search_envs=200,
                                    search_grid=_GRID8),
    ("full", "image-gpu"): RowScale(None, None, search_epochs=5, search_envs=1000, search_grid=_GRID8),
    ("full", "per-step-map-cpu"): RowScale(None, 10, epoch_batches=20, val_envs=50, search_epochs=1,
                                           search_envs=1000, search_grid=_GRID4),
    ("reduced", "nonimage"): RowScale(1000, 30, epoch_batches=20, val_envs=100, search_epochs=3, search_envs=200,
                                      search_grid="3:128,512:512"),
    ("reduced", "image-cpu"): RowScale(200, 3, epoch_batches=5, val_envs=20, search_epochs=1, search_envs=50,
                                       search_grid="3:128:512"),
    ("reduced", "image-gpu"): RowScale(1000, 10, epoch_batches=20, val_envs=50, search_epochs=3, search_envs=200,
                                       search_grid="3:128,512:512"),
    ("reduced", "per-step-map-cpu"): RowScale(1000, 3, epoch_batches=5, val_envs=20, search_epochs=1,
                                              search_envs=200, search_grid="3:128:512"),
}


@dataclass(frozen=True)
class Step:
    """One run of the plan: a row at one seed."""

    spec: ArchSpec
    seed: int
    out: Path                        # its run directory
    scale: RowScale
    reuse: tuple[tuple[str, Path], ...] = ()   # (row, run directory) of each reused part
    vision: Path | None = None       # the shared vision CNN it loads (None: no pre-trained vision)
    trains_vision: bool = False      # the first step of the plan that needs ``vision``
    why: str = "requested"           # or "needed by C1"

    @property
    def row(self) -> str:
        return self.spec.id

    @property
    def evaluated_here(self) -> bool:
        """A requested row is evaluated and tabulated; a prerequisite (B1 for C1, trained on C1's
        dataset) is only trained: its row belongs to the plan that requests it."""
        return self.why == "requested"

    @property
    def regime(self) -> str:
        return admitted_regime(self.spec)

    @property
    def name(self) -> str:
        return self.out.name


def parse_rows(text: str) -> list[str]:
    """``--rows``: A, B, C, D, U (blocks), all, or row ids, comma-separated -> row ids in table order."""
    items = [t.strip() for t in str(text).split(",")]
    if not text or not all(items):
        raise DanError(f"--rows takes A, B, C, D, U, all or row ids separated by commas (e.g. A4,B4), got {text!r}")
    want: set[str] = set()
    for t in items:
        if t.lower() == "all":
            want |= set(ARCHS)
        elif t.upper() in BLOCKS:
            want |= set(BLOCKS[t.upper()])
        elif t in ARCHS:
            want.add(t)
        elif t.upper() in ARCHS:
            want.add(t.upper())
        else:
            raise DanError(f"--rows: unknown row {t!r}; choose A, B, C, D, U, all or ids of `danctl train --list` "
                           f"({', '.join(ARCHS)})")
    return [r for r in ARCHS if r in want]


def needs_images(spec: ArchSpec) -> bool:
    return task_spec(spec.task).observation == "image"


def encodes_map_per_step(spec: ArchSpec) -> bool:
    """U-A: its CNN reads the observed location as a channel, so the map is encoded every step."""
    return spec.unstructured is not None and task_spec(spec.task).observation == "state"


def profile_kind(spec: ArchSpec, device: str) -> str:
    """The key of :data:`PROFILES` a row trains under on ``device``, beside the scale."""
    if needs_images(spec):
        return "image-gpu" if device == "cuda" else "image-cpu"
    if encodes_map_per_step(spec) and device != "cuda":
        return "per-step-map-cpu"
    return "nonimage"


def row_scale(spec: ArchSpec, scale: str, device: str, overrides: dict | None = None,
              train_envs: int | None = None) -> RowScale:
    """The profile of ``spec`` (``PROFILES``), the overrides (flag -> value, None left out) and the
    dataset's size applied."""
    if scale not in SCALES:
        raise DanError(f"--scale must be one of {', '.join(SCALES)}, got {scale!r}")
    s = PROFILES[(scale, profile_kind(spec, device))]
    if s.max_epochs is None and admitted_regime(spec) == "independent":
        s = dataclasses.replace(s, max_epochs=INDEPENDENT_CAP)
    s = dataclasses.replace(s, **{k: v for k, v in (overrides or {}).items() if v is not None})
    if train_envs is not None:   # never more than the dataset holds (the row records what it had)
        s = dataclasses.replace(s, envs=None if s.envs is None or s.envs >= train_envs else s.envs,
                                search_envs=None if s.search_envs is None or s.search_envs >= train_envs
                                else s.search_envs)
    return s


def vision_dir(out: Path, spec: ArchSpec, seed: int) -> Path | None:
    """Where the shared vision CNN of a row's task and seed lives (None: the row pre-trains none)."""
    if spec.vision is None or "V" not in spec.pretrained:
        return None
    return out / f"vision-{'-'.join(bit_heads(spec.task))}__s{seed}"


def build_plan(rows: list[str], seeds: int, out: Path, scale: str = "full", device: str = "cpu",
               contrast_seeds: int | None = None, overrides: dict | None = None,
               train_envs: int | None = None) -> list[Step]:
    """The steps for ``rows`` (ids, as :func:`parse_rows` gives) at seeds 0..seeds-1 (the rows of a
    contrast at 0..contrast_seeds-1 when that is more), each reused run added and placed first."""
    if not isinstance(seeds, int) or not 1 <= seeds <= MAX_SEEDS:
        raise DanError(f"--seeds must be an integer in 1..{MAX_SEEDS}, got {seeds!r}")
    if contrast_seeds is not None and not (isinstance(contrast_seeds, int) and 1 <= contrast_seeds <= MAX_SEEDS):
        raise DanError(f"--contrast-seeds must be an integer in 1..{MAX_SEEDS}, got {contrast_seeds!r}")
    in_contrast = {r for pair in CONTRASTS for r in pair}
    top = max(seeds, contrast_seeds or 0)
    out = Path(out)
    steps: list[Step] = []
    placed: dict[tuple[str, int], Step] = {}
    vision_owner: set[Path] = set()

    def place(row: str, seed: int, why: str, chain: tuple[str, ...] = ()) -> Step:
        if (row, seed) in placed:
            return placed[(row, seed)]
        if row in chain:
            raise DanError(f"rows reuse each other in a cycle: {' -> '.join(chain + (row,))}")
        spec = ARCHS[row]
        reuse = tuple((dep, place(dep, seed, f"needed by {row}", chain + (row,)).out) for _, dep in spec.reused)
        vdir = vision_dir(out, spec, seed)
        first = vdir is not None and vdir not in vision_owner
        if first:
            vision_owner.add(vdir)
        step = Step(spec, seed, out / run_name(row, admitted_regime(spec), seed),
                    row_scale(spec, scale, device, overrides, train_envs), reuse, vdir, first, why)
        placed[(row, seed)] = step
        steps.append(step)
        return step

    for seed in range(top):
        for row in rows:
            if seed < seeds or (row in in_contrast and contrast_seeds is not None and seed < contrast_seeds):
                place(row, seed, "requested")
    return steps


__all__ = ["BLOCKS", "INDEPENDENT_CAP", "PROFILES", "RowScale", "Step", "Scale", "SCALES", "parse_rows", "build_plan", "row_scale",
           "vision_dir", "needs_images", "encodes_map_per_step", "profile_kind"]
