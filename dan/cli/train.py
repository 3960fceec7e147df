"""``danctl train``: the architectures of the results table (training itself is issue 11's)."""

from __future__ import annotations

from typing import Annotated

import typer


def train(ctx: typer.Context,
          list_: Annotated[bool, typer.Option("--list", help="print the architectures (id, task, architecture, V, F, P, C)")]
          = False) -> None:
    """The architectures of the results table (--list); the training options come with the training stage."""
    if not list_:
        typer.echo(ctx.get_help())
        raise typer.Exit(0)
    from dan.training.archs import format_table

    typer.echo(format_table(), nl=False)
