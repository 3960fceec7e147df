"""``danctl table``: the results table from eval summaries. Thin: ``dan.eval.table`` -> stdout (+ CSV)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dan.errors import DanError


def table(paths: Annotated[list[Path], typer.Argument(help="run dirs, eval dirs or summary.json files (e.g. runs/*)")],
          csv: Annotated[Path | None, typer.Option("--csv", help="also write the table as CSV here")] = None,
          contrasts: Annotated[bool, typer.Option("--contrasts", help="also each DAN row against its independent "
                                                                     "twin: intervals over seeds that resample whole "
                                                                     "test environments")] = False) -> None:
    """Print the results table (paper layout) as Markdown; seeds of one row merged (mean ± sd)."""
    from dan.cli.common import check_writable
    from dan.eval.table import results_table, to_csv, to_markdown

    if csv is not None:
        check_writable(csv)
    rows = results_table(paths)
    if csv is not None:
        tmp = csv.with_name(f".{csv.name}.tmp")
        try:
            tmp.write_text(to_csv(rows))
            tmp.replace(csv)
        except OSError as e:
            tmp.unlink(missing_ok=True)
            raise DanError(f"cannot write {csv}: {e.strerror}") from None
    print(to_markdown(rows), end="")
    if contrasts:
        from dan.eval import contrasts as con
        print("\n" + con.to_markdown(con.contrasts(paths)), end="")
