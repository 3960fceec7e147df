"""``danctl demo``: the paper's two illustrative examples, each a few seconds on CPU.
Thin: ``dan.demos.puddle`` computes the evidence; this prints one line per claim (and draws)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dan.cli.common import epilog

from dan.errors import DanError

app = typer.Typer(no_args_is_help=True, help="The paper's two illustrative examples: why DANs work.")

PlotOpt = Annotated[Path | None, typer.Option("--plot", help="also draw the paths and learned models (.png or .jpg)")]
SeedOpt = Annotated[int, typer.Option(help="seed of the model initialisation, demonstrations and evaluation episodes")]


def _check(plot: Path | None, seed: int) -> None:
    from dan.cli.common import check_writable

    if not 0 <= seed < 2**31:
        raise DanError(f"seed must be in 0..2^31-1, got {seed}")
    if plot is not None:
        check_writable(plot)
        if plot.suffix.lower() not in (".png", ".jpg", ".jpeg"):
            raise DanError(f"unsupported image extension {plot.suffix!r}; use .png or .jpg")


@app.command("puddle-mdp", epilog=epilog("demo puddle-mdp"))
def puddle_mdp(plot: PlotOpt = None, seed: SeedOpt = 0) -> None:
    """3x3 Puddle-MDP: horizon-4 VI with the true model vs a horizon-4 VI DAN trained on demonstrations."""
    from dan.cli.common import write_image
    from dan.demos.puddle import draw_mdp, mdp_report
    from dan.demos.puddle import puddle_mdp as run

    _check(plot, seed)
    res = run(seed)
    print("\n".join(mdp_report(res)))
    if plot is not None:
        write_image(plot, draw_mdp(res))
        print(f"wrote {plot}")


@app.command("puddle-pomdp", epilog=epilog("demo puddle-pomdp"))
def puddle_pomdp(plot: PlotOpt = None, seed: SeedOpt = 0) -> None:
    """2x2 Puddle-POMDP: filter + most-likely-state planner with the true model vs the same system trained as a DAN."""
    from dan.cli.common import write_image
    from dan.demos.puddle import draw_pomdp, pomdp_report
    from dan.demos.puddle import puddle_pomdp as run

    _check(plot, seed)
    res = run(seed)
    print("\n".join(pomdp_report(res)))
    if plot is not None:
        write_image(plot, draw_pomdp(res))
        print(f"wrote {plot}")
