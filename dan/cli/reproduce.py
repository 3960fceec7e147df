"""``danctl reproduce``: the results table in one resumable command. Thin: flags ->
:class:`~dan.reproduce.run.ReproduceConfig` -> the plan (``--dry-run``) or ``reproduce(cfg)``."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Annotated, Literal

import typer

from dan.errors import DanError

# Flag defaults and choices are the config's (dan/reproduce/run.py imports torch; they are restated
# here and checked equal by tests/cli/test_reproduce.py).
ROWS, SCALE, SEEDS, OUT, EVAL_ENVS = "all", "full", 1, Path("runs"), 500
Scale = Literal["full", "reduced"]
Device = Literal["auto", "cpu", "cuda"]


def reproduce(
    rows: Annotated[str, typer.Option(help="A | B | C | D | U (blocks), all, or row ids, comma-separated "
                                           "(e.g. A4,B4)")] = ROWS,
    scale: Annotated[Scale, typer.Option(help="full: A, B at the paper's scale, C, D on a CPU capped; reduced: a "
                                              "tenth of the data, short stages")] = SCALE,
    seeds: Annotated[int, typer.Option(help="seeds 0..N-1 of every row")] = SEEDS,
    contrast_seeds: Annotated[int | None, typer.Option(help="seeds of the six DAN-versus-twin rows (A3-A8, B3, B4, "
                                                            "C3, C5, D4, D10) when more than --seeds")] = None,
    data: Annotated[Path | None, typer.Option(help="dataset every row trains on (danctl gen); required but for "
                                                   "--dry-run")] = None,
    out: Annotated[Path, typer.Option("-o", "--output", "--out", help="directory of the run directories "
                                                                      "(<row>__<regime>__s<seed>) and the table")] = OUT,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="print the plan, in order, with each run's estimated "
                                                            "CPU time and state; run nothing")] = False,
    device: Annotated[Device, typer.Option(help="where to train (auto: cuda if present; the image rows' scale "
                                                "follows it)")] = "auto",
    eval_envs: Annotated[int, typer.Option(help="test500 envs each run is evaluated in")] = EVAL_ENVS,
    eval_workers: Annotated[int, typer.Option(help="eval processes")] = 1,
    threads: Annotated[int, typer.Option(help="torch threads of training and of each eval process")] = 1,
    markdown: Annotated[Path | None, typer.Option("--md", help="the table as Markdown (default <out>/results.md)")]
    = None,
    csv: Annotated[Path | None, typer.Option("--csv", help="the table as CSV (default <out>/results.csv)")] = None,
    envs: Annotated[int | None, typer.Option(help="override: train environments of every row")] = None,
    max_epochs: Annotated[int | None, typer.Option(help="override: epoch cap per stage / model")] = None,
    epoch_batches: Annotated[int | None, typer.Option(help="override: training batches per epoch")] = None,
    val_envs: Annotated[int | None, typer.Option(help="override: validation environments")] = None,
    search_epochs: Annotated[int | None, typer.Option(help="override: unstructured rows' epochs per search point")]
    = None,
    search_envs: Annotated[int | None, typer.Option(help="override: unstructured rows' envs per search point")] = None,
    search_grid: Annotated[str | None, typer.Option(help="override: unstructured rows' N:L:D grid")] = None,
) -> None:
    """Train, evaluate and tabulate rows of the results table in dependency order; rerun to resume."""
    from dan.reproduce.run import ReproduceConfig, describe, make_plan
    from dan.reproduce.run import reproduce as run

    args = sys.argv[sys.argv.index("reproduce") + 1:] if "reproduce" in sys.argv else []
    command = " ".join(["danctl reproduce", *map(shlex.quote, args)])
    cfg = ReproduceConfig(rows=rows, scale=scale, seeds=seeds, contrast_seeds=contrast_seeds, data=data, out=out,
                          device=device, eval_envs=eval_envs, eval_workers=eval_workers, threads=threads,
                          markdown=markdown, csv=csv, command=command, envs=envs, max_epochs=max_epochs,
                          epoch_batches=epoch_batches, val_envs=val_envs, search_epochs=search_epochs,
                          search_envs=search_envs, search_grid=search_grid)
    if dry_run:
        typer.echo(describe(cfg, make_plan(cfg)), nl=False)
        return
    if data is None:
        raise DanError("--data DIR is required (the dataset every row trains on; --dry-run needs none)")
    run(cfg, log=lambda line: typer.echo(line))
