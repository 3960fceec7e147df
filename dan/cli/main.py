"""``danctl`` entry point: registers each stage's sub-commands and turns DanError into exit 2."""

from __future__ import annotations

import sys

import typer

import dan
from dan.cli.common import epilog, plain_flags_in_help
from dan.errors import DanError
from dan.procs import exit_on_sigterm

plain_flags_in_help()
# Shell completion: `danctl --install-completion` (choices typed as Literal complete too).
app = typer.Typer(no_args_is_help=True, add_completion=True, pretty_exceptions_enable=False,
                  help="Differentiable Algorithm Networks: generate datasets, train, evaluate.")


def _version(value: bool) -> None:
    if value:
        print(f"danctl {dan.__version__}")
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="print danctl's version and exit")) -> None:
    """Differentiable Algorithm Networks: generate datasets, train, evaluate."""


def _register() -> None:
    # Each stage module owns a typer sub-app or commands; registering here keeps main thin.
    from dan.cli import show
    from dan.cli import show_render  # noqa: F401  (registers show view / show views)
    from dan.cli import show_run  # noqa: F401  (registers show run)
    app.add_typer(show.app, name="show")
    from dan.cli import expert as expert_cli
    app.add_typer(expert_cli.app, name="expert")
    from dan.cli import data as data_cli
    from dan.cli import gen as gen_cli
    app.command("gen", epilog=epilog("gen"))(gen_cli.gen)
    app.command("check", epilog=epilog("check"))(data_cli.check)
    app.command("info", epilog=epilog("info"))(data_cli.info)
    app.command("export", epilog=epilog("export"))(data_cli.export)
    from dan.cli import train as train_cli
    app.command("train", epilog=epilog("train"))(train_cli.train)
    from dan.cli import eval as eval_cli
    app.command("eval", epilog=epilog("eval"))(eval_cli.eval_cmd)
    from dan.cli import select as select_cli
    app.command("select", epilog=epilog("select"))(select_cli.select_cmd)
    from dan.cli import table as table_cli
    app.command("table", epilog=epilog("table"))(table_cli.table)
    from dan.cli import reproduce as reproduce_cli
    app.command("reproduce", epilog=epilog("reproduce"))(reproduce_cli.reproduce)
    from dan.cli import demo as demo_cli
    app.add_typer(demo_cli.app, name="demo")


# A stage module's import can fail on the user's environment (e.g. a bad MUJOCO_GL, checked
# when dan.render is first imported): report it in main() as the one-line error it is.
_STARTUP_ERROR: DanError | None = None
try:
    _register()
except DanError as e:
    _STARTUP_ERROR = e


def _fail(message: str) -> None:
    print(f"danctl: error: {message}", file=sys.stderr)
    sys.exit(2)


def main(argv: list[str] | None = None) -> None:
    """Run ``danctl``; a user's mistake, whoever finds it, is one line on stderr and exit 2.
    SIGTERM ends a command as Ctrl-C would, cleaning up (workers, temporary outputs, locks)."""
    exit_on_sigterm()
    try:
        if _STARTUP_ERROR is not None:
            raise _STARTUP_ERROR
        rc = app(args=argv, prog_name="danctl", standalone_mode=False)
    except DanError as e:
        _fail(str(e))
    except typer.TyperException as e:  # the argument parser's own findings: a bad value, an unknown option
        ctx = getattr(e, "ctx", None)
        if type(e).__name__ == "NoArgsIsHelpError":  # a bare `danctl` or `danctl show`: the help, as before
            print(e.format_message(), file=sys.stderr)
            sys.exit(2)
        where = f" (see `{ctx.command_path} --help`)" if ctx is not None else ""
        _fail(" ".join(e.format_message().split()) + where)
    except typer.Abort:
        _fail("aborted")
    sys.exit(rc if isinstance(rc, int) else 0)  # an int here is typer.Exit's code (--help: 0); commands return None


if __name__ == "__main__":
    main()
