"""Shell completion is on, and completes typed choices and commands (bash's protocol, as
`danctl --install-completion` sets it up)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest


def _complete(words: str) -> list[str]:
    env = {**os.environ, "_DANCTL_COMPLETE": "complete_bash", "COMP_WORDS": words,
           "COMP_CWORD": str(len(words.split()) - (0 if words.endswith(" ") else 1))}
    code = "import sys; sys.argv[0] = 'danctl'; from dan.cli.main import main; main()"
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return r.stdout.split()


@pytest.mark.parametrize("words,want", [
    ("danctl gen --expert ", ["pomdp", "qmdp"]),
    ("danctl export data --format ", ["hdf5", "lerobot"]),
    ("danctl train --regime ", ["e2e", "independent"]),
    ("danctl eval --policy ", ["expert", "optimal", "qmdp", "stay", "random"]),
    ("danctl tr", ["train"]),
])
def test_completion_lists_the_choices(words, want):
    assert _complete(words) == want


@pytest.mark.parametrize("path", [["gen"], ["expert", "solve"]])
def test_gap_is_one_name_and_epsilon_a_hidden_alias(path):
    """The same knob is --gap in gen and expert solve; the old --epsilon still parses, unlisted."""
    import typer.main

    from dan.cli.main import app
    cmd = typer.main.get_command(app)
    for name in path:
        cmd = cmd.commands[name]
    params = cmd.make_context("danctl", ["--epsilon", "0.05"]).params
    gap_default = next(p.default for p in cmd.params if p.name == "gap")
    assert params["epsilon"] == 0.05 and params["gap"] == gap_default
    opts = {o for p in cmd.params if not getattr(p, "hidden", False) for o in p.opts}
    assert "--gap" in opts and "--epsilon" not in opts
