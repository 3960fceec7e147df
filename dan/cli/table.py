"""``danctl table``: the results table from eval summaries. Thin: ``dan.eval.table`` -> stdout (+ CSV),
or a block of a Markdown file written or checked (``dan.reproduce.blocks``)."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Annotated, Literal

import typer

from dan.errors import DanError


def table(paths: Annotated[list[Path] | None, typer.Argument(help="run dirs, eval dirs or summary.json files "
                                                                   "(e.g. runs/*)")] = None,
          csv: Annotated[Path | None, typer.Option("--csv", help="also write the table as CSV here")] = None,
          contrasts: Annotated[bool, typer.Option("--contrasts", help="also each DAN row against its independent "
                                                                     "twin: intervals that resample whole test "
                                                                     "environments, then each row's seeds")] = False,
          layout: Annotated[Literal["full", "headline", "pairs"], typer.Option(
              help="full: the paper's layout, every metric; headline: success alone; pairs: each DAN row beside "
                   "its independent twin, success alone (the README's)")] = "full",
          write: Annotated[Path | None, typer.Option("--write", help="put the table, with its metadata line, into "
                                                                     "this Markdown file's --block (its text between "
                                                                     "the block's markers replaced)")] = None,
          block: Annotated[str | None, typer.Option(help="with --write: the block's name (e.g. headline)")] = None,
          check: Annotated[list[Path] | None, typer.Option(help="rebuild every block of this Markdown file from "
                                                                "the runs on its marker; exit 2 if one is stale "
                                                                "(repeatable)")] = None) -> None:
    """Print the results table (paper layout) as Markdown; seeds of one row merged (mean ± sd, range)."""
    from dan.cli.common import check_writable

    if check:
        if paths or write or csv:
            raise DanError("--check takes no run paths, --write or --csv: it reads them from each block's marker")
        _check(check)
        return
    if not paths:
        raise DanError("give run dirs, eval dirs or summary.json files (e.g. runs/*), or --check FILE")
    if (write is None) != (block is None):
        raise DanError("--write FILE and --block NAME go together")
    if write is None:          # a quoted pattern ('zoo/*') is expanded here as in a block
        from dan.reproduce.blocks import expand
        paths = expand(paths)
    if csv is not None:
        check_writable(csv)
    if write is not None:
        from dan.reproduce.blocks import Block, check_name, write_block
        args = sys.argv[sys.argv.index("table") + 1:] if "table" in sys.argv else []
        command = " ".join(["danctl table", *map(shlex.quote, args)])
        b = Block(check_name(block), tuple(map(str, paths)), layout, contrasts)
        typer.echo(write_block(write, b, command))
        return
    from dan.eval.table import results_table, to_csv, to_markdown
    rows = results_table(paths)
    if csv is not None:
        from dan.reproduce.blocks import replace_file
        replace_file(csv, to_csv(rows))
    if layout == "pairs":
        from dan.eval import contrasts as con
        print(con.to_pairs(con.contrasts(paths), rows), end="")
    else:
        print(to_markdown(rows, layout), end="")
    if contrasts:
        from dan.eval import contrasts as con
        print("\n" + con.to_markdown(con.contrasts(paths)), end="")


def _check(files: list[Path]) -> None:
    from dan.reproduce.blocks import check_file
    stale = [s for f in files for s in check_file(f)]
    if stale:   # one line: the first stale block in full, the others by name
        s = stale[0]
        more = f" (also stale: {', '.join(f'{x.file}:{x.name}' for x in stale[1:])})" if len(stale) > 1 else ""
        raise DanError(f"{s.file}: block {s.name} is stale: {s.why}; rewrite it with `{s.command}`{more}")
    typer.echo(f"{', '.join(map(str, files))}: every table block matches its runs")
