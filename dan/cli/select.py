"""``danctl select``: a run's best.pt chosen by closed-loop success on val envs. Thin: -> ``dan.eval.select``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def select_cmd(
    run: Annotated[Path, typer.Option(help="run directory trained with --snapshots")],
    envs: Annotated[int, typer.Option(help="val envs 0..N-1 each snapshot drives in closed loop")] = 100,
    episodes_per_env: Annotated[int, typer.Option(help="fixed episodes 0..K-1 of each env")] = 1,
    workers: Annotated[int, typer.Option(help="worker processes (each evaluates a share of the snapshots)")] = 1,
    threads: Annotated[int, typer.Option(help="torch threads per process")] = 1,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="a progress bar on stderr")] = True,
) -> None:
    """Make the run's best.pt the snapshot that succeeds most on val envs (the loss's choice stays in best_loss.pt)."""
    from dan.eval.select import select

    s = select(run, envs=envs, episodes_per_env=episodes_per_env, workers=workers, threads=threads, progress=progress)
    c, loss = s["chosen"], s["loss_choice"]
    line = (f"selected {run}: {c['stage']} epoch {c['epoch']} of {s['candidates']}, success {100 * c['success_rate']:.1f}% "
            f"on {s['envs']} val envs")
    if loss is not None:
        line += f" (the val loss's choice, epoch {loss['epoch']}: {100 * loss['success_rate']:.1f}%)"
    typer.echo(line)
