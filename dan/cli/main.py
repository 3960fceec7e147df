"""``danctl`` entry point: registers each stage's sub-commands and turns DanError into exit 2."""

from __future__ import annotations

import sys

import typer

from dan.errors import DanError

app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
                  help="Differentiable Algorithm Networks: generate datasets, train, evaluate.")


def _register() -> None:
    # Each stage module owns a typer sub-app or commands; registering here keeps main thin.
    from dan.cli import show
    from dan.cli import show_render  # noqa: F401  (registers show view / show views)
    app.add_typer(show.app, name="show")
    from dan.cli import expert as expert_cli
    app.add_typer(expert_cli.app, name="expert")
    from dan.cli import data as data_cli
    from dan.cli import gen as gen_cli
    app.command("gen")(gen_cli.gen)
    app.command("check")(data_cli.check)
    app.command("info")(data_cli.info)
    app.command("export")(data_cli.export)
    from dan.cli import eval as eval_cli
    app.command("eval")(eval_cli.eval_cmd)
    from dan.cli import table as table_cli
    app.command("table")(table_cli.table)


_register()


def main() -> None:
    try:
        app()
    except DanError as e:
        print(f"danctl: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
