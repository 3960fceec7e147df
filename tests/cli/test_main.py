"""One CLI convention for every command (issue 8): version, output option, flags, defaults."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import typer.main

import dan
from dan.cli.main import app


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


def test_flag_defaults_are_the_config_defaults():
    """gen's and expert solve's defaults come from GenConfig / SolverConfig, not retyped."""
    from dan.datasets import GenConfig
    from dan.expert import SolverConfig

    cmds = dict(_commands())
    gen = {p.name: p.default for p in cmds[("gen",)].params}
    d = GenConfig()
    assert (gen["envs"], gen["test"], gen["traj_per_env"], gen["shard_envs"], gen["seed"], gen["expert"],
            gen["images"], gen["d_bounds"], gen["gap"], gen["solver"]) == (
        d.envs, d.test, d.traj_per_env, d.shard_envs, d.seed, d.expert, d.images, d.d_bounds, d.solver.epsilon,
        d.solver.solver)
    solve = {p.name: p.default for p in cmds[("expert", "solve")].params}
    s = SolverConfig()
    assert (solve["epsilon"], solve["max_nodes"], solve["solver"]) == (s.epsilon, s.max_nodes, s.solver)
