"""One CLI convention for every command: version, output option, flags, defaults."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import typer.main

import dan
from dan.cli.main import app
from tests.conftest import one_error_line


def run(*args):
    return subprocess.run([sys.executable, "-m", "dan.cli.main", *args], capture_output=True, text=True,
                          env=dict(os.environ, COLUMNS="160"))


def _commands(group=None, prefix=()):
    group = group or typer.main.get_command(app)
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):
            yield from _commands(cmd, (*prefix, name))
        else:
            yield (*prefix, name), cmd


def test_version():
    r = run("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"danctl {dan.__version__}"


def test_every_output_option_is_output_dash_o():
    for path, cmd in _commands():
        for p in cmd.params:
            if any(o in ("-o", "--out", "--output") for o in p.opts + p.secondary_opts):
                assert "-o" in p.opts and "--output" in p.opts, (path, p.opts)


@pytest.mark.parametrize("command", [["--help"], ["gen", "--help"], ["expert", "solve", "--help"],
                                     ["info", "--help"], ["show", "env", "--help"]])
def test_flags_show_no_value_placeholder(command):
    r = run(*command)
    assert r.returncode == 0 and "<bool>" not in r.stdout and "--help" in r.stdout, r.stdout


# Every command built from a config dataclass: (module, class, {flag parameter: the field it sets,
# "a.b" inside a nested config}, {parameters that are no field of it}). Any other parameter must be
# a field of the same name whose default the flag shows unchanged.
CONFIGS = {
    ("gen",): ("dan.datasets.config", "GenConfig", {"output": "out", "gap": "solver.epsilon", "solver": "solver.solver"},
               {"epsilon", "progress"}),   # --epsilon: --gap's hidden old name; --progress: no config field
    ("train",): ("dan.training.config", "TrainConfig", {}, {"list_", "data", "config"}),  # --data is required; --config FILE
    ("eval",): ("dan.eval.config", "EvalConfig", {}, {"progress", "restart"}),  # --restart: what evaluate() does
    # the episode flags pick dan.sim.episode's arguments; SolverConfig holds the solver's
    ("expert", "solve"): ("dan.expert.trajectory", "SolverConfig", {"gap": "epsilon"},
                          {"split", "index", "episode", "belief", "seed", "expert", "as_json", "epsilon"}),
}


@pytest.mark.parametrize("path", list(CONFIGS), ids=[" ".join(p) for p in CONFIGS])
def test_flag_defaults_are_the_config_defaults(path):
    """Each flag's default is read from its config dataclass, never retyped."""
    import importlib
    from functools import reduce

    module, name, renamed, not_fields = CONFIGS[path]
    config = getattr(importlib.import_module(module), name)()
    params = {p.name: p.default for p in dict(_commands())[path].params}
    assert not_fields <= set(params), "a parameter listed as no config field is gone: update CONFIGS"
    checked = 0
    for param, default in params.items():
        if param in not_fields:
            continue
        field = renamed.get(param, param)
        value = reduce(getattr, field.split("."), config)  # AttributeError: a flag with no config field
        if isinstance(default, str) and not isinstance(value, str):
            value = str(value)  # a flag that also takes a word (gen --workers auto)
        assert default == value, f"danctl {' '.join(path)} --{param.replace('_', '-')}: {default!r} != {name}.{field}"
        checked += 1
    assert checked >= 3


def test_help_imports_no_torch():
    """Every command's --help (and so each flag default) is read without importing torch."""
    code = ("import sys\nfrom dan.cli.main import main\n"
            "for cmd in sys.argv[1:]:\n"
            "    sys.argv = ['danctl', *cmd.split(), '--help']\n"
            "    try:\n        main()\n    except SystemExit as e:\n        assert e.code == 0, (cmd, e.code)\n"
            "print(sorted(m for m in ('torch', 'dan.training.dan', 'dan.eval.evaluate') if m in sys.modules))\n")
    cmds = [" ".join(p) for p, _ in _commands()]
    r = subprocess.run([sys.executable, "-c", code, *cmds], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "[]", r.stdout[-500:]


@pytest.mark.parametrize("args,needle", [
    (["check"], "Missing argument"),
    (["info", "a", "b"], "unexpected extra argument"),
    (["export", "somewhere"], "Missing option '-o'"),
    (["show", "env", "--index", "x", "-o", "x.png"], "Invalid value for '--index'"),
    (["nosuchcommand"], "No such command"),
    (["expert", "solve", "--epsilon", "abc"], "Invalid value for '--epsilon'"),
])
def test_parser_errors_are_one_line(danctl, tmp_path, args, needle):
    code, out, err = danctl(*args)
    assert code == 2 and needle in one_error_line(err), err
    assert out == ""


def test_no_help_text_loses_brackets_to_rich_markup():
    # typer renders help through rich, which swallows an unescaped "[word]" as a style tag
    # ("pip install 'danctl[ray]'" printed as "pip install 'danctl'").
    import re
    for path, cmd in _commands():
        for p in cmd.params:
            text = getattr(p, "help", None) or ""
            assert not re.search(r"(?<!\\)\[[a-z/ ]+\]", text), (path, p.name, text)
    assert "'danctl[ray]'" in run("gen", "--help").stdout
