"""``reproduce(cfg)``: train, evaluate and tabulate the rows of a plan, resuming what is there.

Each step is ``danctl train`` (``dan.training.train.train``) into its run directory, then
``danctl eval`` (``dan.eval.evaluate.evaluate``) on test500. The run directory is the step's
checkpoint: a run that is complete and evaluated at this scale is skipped, one with a
config.json is continued with ``--resume`` (exactly, from its last checkpoint; a run that finished
training but was never evaluated is only evaluated), and after every step the table of every
evaluated run under ``out`` is written again (``danctl table``'s Markdown and CSV, with the
contrasts of :mod:`dan.eval.contrasts` and one line of metadata), so a stopped plan leaves a
table of what it finished and the next sitting goes on from there.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

from dan.errors import DanError
from dan.safeio import read_json
from dan.reproduce.blocks import metadata, replace_file
from dan.reproduce.estimate import estimate, measured_rates
from dan.reproduce.plan import SCALES, Scale, Step, build_plan, needs_images, parse_rows

SPLIT = "test500"
Device = Literal["auto", "cpu", "cuda"]
OVERRIDES = ("envs", "max_epochs", "epoch_batches", "val_envs", "search_epochs", "search_envs", "search_grid")


@dataclass(frozen=True)
class ReproduceConfig:
    """`danctl reproduce`. The overrides (None: the profile's) apply to every row of the plan."""

    rows: str = "all"                  # A, B, C, D, U, all or row ids, comma-separated
    scale: Scale = "full"              # dan.reproduce.plan.PROFILES
    seeds: int = 1                     # seeds 0..N-1 of every row
    contrast_seeds: int | None = None  # seeds of the rows of the six contrasts, when more than ``seeds``
    data: Path | None = None           # the dataset every row trains on (danctl gen)
    out: Path = Path("runs")           # one run directory per row and seed, and the shared vision CNNs
    device: Device = "auto"            # the image rows' profile follows it
    eval_envs: int = 500               # test500 envs each row is evaluated in
    eval_workers: int = 1              # eval processes
    threads: int = 1                   # torch threads of training and of each eval process
    markdown: Path | None = None       # the table as Markdown (default <out>/results.md)
    csv: Path | None = None            # and as CSV (default <out>/results.csv; contrasts beside it)
    command: str = "danctl reproduce"  # the command line, for the table's metadata
    envs: int | None = None
    max_epochs: int | None = None
    epoch_batches: int | None = None
    val_envs: int | None = None
    search_epochs: int | None = None
    search_envs: int | None = None
    search_grid: str | None = None

    def validate(self) -> None:
        from dan.eval.env import check_split
        if self.scale not in SCALES:
            raise DanError(f"--scale must be one of {', '.join(SCALES)}, got {self.scale!r}")
        if self.device not in get_args(Device):
            raise DanError(f"--device must be one of {', '.join(get_args(Device))}, got {self.device!r}")
        size = check_split(SPLIT)
        if not isinstance(self.eval_envs, int) or not 1 <= self.eval_envs <= size:
            raise DanError(f"--eval-envs must be an integer in 1..{size}, got {self.eval_envs!r}")
        if not isinstance(self.eval_workers, int) or not 1 <= self.eval_workers <= 64:
            raise DanError(f"--eval-workers must be an integer in 1..64, got {self.eval_workers!r}")
        if not isinstance(self.threads, int) or not 1 <= self.threads <= 64:
            raise DanError(f"--threads must be an integer in 1..64, got {self.threads!r}")
        for name in OVERRIDES[:-1]:
            v, lo = getattr(self, name), 0 if name in ("epoch_batches", "search_epochs") else 1
            if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < lo):
                raise DanError(f"--{name.replace('_', '-')} must be an integer >= {lo}, got {v!r}")
        if self.search_grid is not None:
            from dan.training.config import parse_grid
            parse_grid(self.search_grid)

    @property
    def markdown_path(self) -> Path:
        return self.markdown if self.markdown is not None else Path(self.out) / "results.md"

    @property
    def csv_path(self) -> Path:
        return self.csv if self.csv is not None else Path(self.out) / "results.csv"


def device_type(name: str) -> str:
    """``auto`` -> cuda when a GPU is visible, else cpu (a missing cuda is one line)."""
    from dan.training.config import resolve_device
    return resolve_device(name).type


def make_plan(cfg: ReproduceConfig) -> list[Step]:
    """The plan for ``cfg``; with a dataset, checked against it (size, images) before anything runs."""
    cfg.validate()
    rows = parse_rows(cfg.rows)
    train_envs = None
    if cfg.data is not None:
        from dan.datasets import DatasetReader
        info = DatasetReader(cfg.data, verify=False).info
        train_envs = int(info["splits"]["train"]["n_envs"]) if "train" in info["splits"] else 0
        if not train_envs or "val" not in info["splits"]:
            raise DanError(f"{cfg.data} has no train or val split; make it with danctl gen")
        if not info.get("image_kinds"):
            img = [r for r in rows if needs_images(_spec(r))]
            if img:
                raise DanError(f"{cfg.data} has no images (generated with --no-images); rows {', '.join(img)} need "
                               f"them: leave them out of --rows or give a dataset with images")
    overrides = {k: getattr(cfg, k) for k in OVERRIDES}
    return build_plan(rows, cfg.seeds, Path(cfg.out), cfg.scale, device_type(cfg.device), cfg.contrast_seeds,
                      overrides, train_envs)


def _spec(row: str):
    from dan.training.archs import ARCHS
    return ARCHS[row]


# --- state of a step on disk -------------------------------------------------------------------
def evaluated(step: Step, eval_envs: int) -> bool:
    """Trained and evaluated in ``eval_envs`` test500 envs since its best.pt was written."""
    summary, best = step.out / f"eval_{SPLIT}" / "summary.json", step.out / "best.pt"
    if not (summary.is_file() and best.is_file()):
        return False
    try:
        s = read_json(summary, "eval summary")
        envs = s["scale"]["eval_envs"]
    except (DanError, KeyError, TypeError):
        return False
    return envs == eval_envs and summary.stat().st_mtime >= best.stat().st_mtime


def status(step: Step, eval_envs: int) -> str:
    """done | to evaluate | resumes | new (from the files alone; training decides the rest). A
    prerequisite that is only trained is done once trained."""
    if step.evaluated_here and evaluated(step, eval_envs):
        return "done"
    if (step.out / "config.json").is_file():
        log = step.out / "train.log"
        try:
            complete = log.is_file() and "run complete" in log.read_text(errors="replace")[-4000:]
        except OSError:
            complete = False
        if complete and (step.out / "best.pt").is_file():
            return "to evaluate" if step.evaluated_here else "done"
        return "resumes"
    return "new"


# --- the dry run -------------------------------------------------------------------------------
def scale_text(step: Step) -> str:
    sc = step.scale
    envs = "all envs" if sc.envs is None else f"{sc.envs} envs"
    epochs = "to early stop" if sc.max_epochs is None else f"≤ {sc.max_epochs} epochs"
    size = f"{sc.epoch_batches} batches" if sc.epoch_batches else "one pass"
    text = f"{envs}, {epochs} ({size} an epoch), val {sc.val_envs} envs"
    if step.spec.unstructured is not None:
        grid = sc.search_grid or "the paper's 27 points"
        text += (f"; search {grid}, ≤ {sc.search_epochs} epochs on "
                 f"{'all' if sc.search_envs is None else sc.search_envs} envs")
    return text


def describe(cfg: ReproduceConfig, steps: list[Step]) -> str:
    """The plan in order, one line a step: run, why, scale, estimated CPU time and its basis, state."""
    zoo = Path(__file__).resolve().parents[2] / "zoo"
    rates = measured_rates([Path(cfg.out)] + ([zoo] if zoo.is_dir() else []))
    lines = [f"plan: {len(steps)} runs in {cfg.out} ({cfg.scale} scale, device {device_type(cfg.device)}, "
             f"eval on {cfg.eval_envs} {SPLIT} envs); estimated CPU time from measured throughput:"]
    total = 0.0
    for i, st in enumerate(steps, 1):
        est = estimate(st, rates, cfg.eval_envs)
        state = status(st, cfg.eval_envs)
        left = 0.0 if state == "done" else est.cpu_s
        total += left
        extra = [] if st.why == "requested" else [st.why]
        if st.trains_vision:
            extra.append(f"trains the shared vision CNN {st.vision.name} first")
        elif st.vision is not None:
            extra.append(f"loads {st.vision.name}")
        if st.reuse:
            extra.append("reuses " + ", ".join(f"{r}'s run" for r, _ in st.reuse))
        lines.append(f"{i:>3}. {st.name:<22} {state:<11} ~{_hours(left):>8} CPU (training {est.basis}, "
                     f"eval {est.eval_basis})  {scale_text(st)}"
                     + (f"  [{'; '.join(extra)}]" if extra else ""))
    lines.append(f"total: ~{_hours(total)} CPU (on one core; training uses --threads {cfg.threads}, eval "
                 f"--eval-workers {cfg.eval_workers})")
    return "\n".join(lines) + "\n"


def _hours(s: float) -> str:
    return f"{s / 3600:.1f} h" if s >= 360 else f"{s / 60:.1f} min"


# --- running it --------------------------------------------------------------------------------
def train_config(cfg: ReproduceConfig, step: Step):
    """The ``danctl train`` configuration of a step."""
    from dan.training.config import TrainConfig
    sc = step.scale
    search = {}
    if step.spec.unstructured is not None:
        search = {"search_epochs": sc.search_epochs, "search_envs": sc.search_envs, "search_grid": sc.search_grid}
    return TrainConfig(arch=step.row, regime=step.regime, data=Path(cfg.data), out=step.out, device=cfg.device,
                       seed=step.seed, envs=sc.envs, val_envs=sc.val_envs, max_epochs=sc.max_epochs,
                       epoch_batches=sc.epoch_batches, resume=(step.out / "config.json").is_file(),
                       threads=cfg.threads, progress=False, vision_dir=step.vision,
                       reuse=tuple(f"{row}={path}" for row, path in step.reuse), **search)


def reproduce(cfg: ReproduceConfig, log: Callable[[str], None] = print) -> list[Step]:
    """Run the plan (resuming), evaluate each run, and write the table after each step."""
    if cfg.data is None:
        raise DanError("--data DIR is required (the dataset every row trains on; --dry-run needs none)")
    steps = make_plan(cfg)
    for path in (cfg.markdown_path, cfg.csv_path):   # checked before hours of training, not after
        if path.is_dir():
            raise DanError(f"table output {path} is a directory")
        if path.parent != Path(cfg.out) and not path.parent.is_dir():
            raise DanError(f"output directory {path.parent} does not exist")
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    from dan.eval.config import EvalConfig
    from dan.eval.evaluate import evaluate
    from dan.training.train import train
    for i, st in enumerate(steps, 1):
        where = f"[{i}/{len(steps)}] {st.name}"
        if st.evaluated_here and evaluated(st, cfg.eval_envs):
            log(f"{where}: done (trained and evaluated), skipped")
            continue
        tc = train_config(cfg, st)
        log(f"{where}: {'resuming' if tc.resume else 'training'} ({scale_text(st)})")
        t0 = time.perf_counter()
        s = train(tc)
        log(f"{where}: {'already trained' if s['already_complete'] else 'trained'}, "
            f"{s['epochs']} epochs, {(time.perf_counter() - t0) / 60:.1f} min")
        if not st.evaluated_here:
            log(f"{where}: {st.why}, not evaluated here")
            continue
        res = evaluate(EvalConfig(run=st.out, split=SPLIT, envs=cfg.eval_envs, workers=cfg.eval_workers,
                                  threads=cfg.threads))
        v = res.summary["success_rate"]["value"]
        log(f"{where}: {SPLIT} success {'n/a' if v is None else f'{100 * v:.1f} %'} in {cfg.eval_envs} envs")
        write_tables(cfg)
    write_tables(cfg)
    log(f"wrote {cfg.markdown_path} and {cfg.csv_path}")
    return steps


# --- the table ---------------------------------------------------------------------------------
def evaluated_runs(out: Path) -> list[Path]:
    """Run directories under ``out`` with a test500 evaluation."""
    return sorted(p for p in Path(out).iterdir() if (p / f"eval_{SPLIT}" / "summary.json").is_file())


def write_tables(cfg: ReproduceConfig) -> bool:
    """The table (and contrasts) of every evaluated run under ``out``, as Markdown and CSV; False
    when there is none yet."""
    from dan.eval import contrasts as con
    from dan.eval.table import results_table, to_csv
    from dan.reproduce.blocks import Block, render
    runs = evaluated_runs(Path(cfg.out))
    if not runs:
        return False
    rows = results_table(runs)
    items = con.contrasts(runs, SPLIT)
    # The table is a block (dan.reproduce.blocks): `danctl table --check` finds it stale when a run
    # changes, and `danctl table --write` puts the same block into another page.
    block = Block("results", tuple(str(r) for r in runs), contrasts=True)
    replace_file(cfg.markdown_path, f"# Results: `{cfg.command}`\n\n{render(block, cfg.command)}")
    replace_file(cfg.csv_path, to_csv(rows))
    replace_file(cfg.csv_path.with_name(cfg.csv_path.stem + "_contrasts.csv"), con.to_csv(items))
    return True


__all__ = ["ReproduceConfig", "make_plan", "describe", "reproduce", "status", "evaluated", "write_tables",
           "train_config", "metadata"]
