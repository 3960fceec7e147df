"""The documentation a user reads: the README's shape, every `danctl` command line of the README and
docs/ (it must parse: an unknown option, a missing required argument or a bad value fails here),
docs/cli.md equal to the --help texts, and no machine paths or words about how the project is
worked on in anything a user reads."""

from __future__ import annotations

import importlib.util
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import typer
import typer.main
from typer.testing import CliRunner

from dan.cli.main import app

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
COMMAND_DOCS = [d for d in DOCS if d.name != "cli.md"]  # cli.md is --help output, not commands


# --- the README -----------------------------------------------------------------------------------
def test_readme_is_short_and_opens_with_the_two_commands():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert 120 <= len(lines) <= 200, f"README.md has {len(lines)} lines; keep it to 120-200, details go in docs/"
    opening = [ln.strip() for ln in lines[1:6] if ln.strip()]
    assert opening[0].startswith("bash scripts/demo.sh") and opening[1].startswith("bash scripts/test.sh")


def test_every_page_the_readme_links_exists():
    text = (ROOT / "README.md").read_text()
    links = re.findall(r"\]\(((?:docs|benchmarks)/[^)#]+|CHANGELOG\.md)(?:#[^)]*)?\)", text)
    assert len(links) >= 15
    assert not [p for p in links if not (ROOT / p).exists()]
    pages = {p.name for p in (ROOT / "docs").glob("*.md")}
    assert pages <= {Path(p).name for p in links}, "every docs/ page is in the README's index"


def test_every_relative_link_of_the_docs_resolves():
    pages = [*DOCS, ROOT / "benchmarks" / "README.md", ROOT / "CHANGELOG.md"]
    broken = [f"{p.relative_to(ROOT)}: {m.group(1)}" for p in pages
              for m in re.finditer(r"\]\(([^)#:]+)(?:#[^)]*)?\)", p.read_text())
              if not (p.parent / m.group(1)).exists()]
    assert not broken, broken


# --- every danctl command line of the docs --------------------------------------------------------
def _command_lines(text: str) -> list[str]:
    """`danctl ...` lines of code blocks (fenced or indented), continuations joined, comments cut;
    `torchrun ... -m dan.cli.main ARGS` counts as `danctl ARGS`."""
    out, in_fence = [], False
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        raw = lines[i]
        if raw.lstrip().startswith("```"):
            in_fence = not in_fence
            i += 1
            continue
        line = raw.strip()
        if (in_fence or raw.startswith("    ")) and line:
            while line.endswith("\\") and i + 1 < len(lines):
                i += 1
                line = line[:-1] + " " + lines[i].strip()
            line = line.removeprefix("$ ")
            if " -m dan.cli.main " in line:
                line = "danctl " + line.split(" -m dan.cli.main ", 1)[1]
            if line.startswith("danctl "):
                out.append(line)
        i += 1
    return out


COMMANDS = sorted({(d.name, c) for d in COMMAND_DOCS for c in _command_lines(d.read_text())})


def test_the_docs_have_commands_to_check():
    names = {d for d, _ in COMMANDS}
    assert len(COMMANDS) >= 60 and {"README.md", "quickstart.md", "training.md", "evaluation.md"} <= names


def _resolve(args: list[str]):
    """The click command of ``danctl ARGS`` and the arguments left for it."""
    cmd = typer.main.get_command(app)
    path = []
    while hasattr(cmd, "commands") and args and args[0] in cmd.commands:
        path.append(args[0])
        cmd, args = cmd.commands[args[0]], args[1:]
    return cmd, path, args


def _rules(path: list[str], params: dict) -> str | None:
    """What the commands check in their bodies, before any work (the parser cannot see it)."""
    if path == ["train"] and not params.get("list_"):
        if params.get("data") is None:
            return "train needs --data DIR"
        if (params.get("arch") is None) == (params.get("arch_file") is None):
            return "train needs exactly one of --arch and --arch-file"
    if path == ["eval"]:
        from dan.eval.config import EvalConfig
        from dan.errors import DanError
        try:
            EvalConfig(**{k: v for k, v in params.items() if k not in ("progress", "restart")}).validate()
        except DanError as e:
            return str(e)
    return None


@pytest.mark.parametrize("doc,line", COMMANDS, ids=[f"{d}:{c[:60]}" for d, c in COMMANDS])
def test_a_documented_command_parses(doc, line):
    args = shlex.split(line, comments=True)[1:]
    r = CliRunner().invoke(app, [*args, "--help"], prog_name="danctl")
    assert r.exit_code == 0, f"{doc}: `{line} --help` exited {r.exit_code}: {r.output[-500:]}"
    if args == ["--version"]:
        return
    cmd, path, rest = _resolve(args)
    assert not hasattr(cmd, "commands"), f"{doc}: `{line}` names a group, not a command"
    try:
        ctx = cmd.make_context(" ".join(["danctl", *path]), list(rest))
    except Exception as e:  # the parser's findings: a missing argument, an extra one, a bad value
        pytest.fail(f"{doc}: `{line}`: {getattr(e, 'format_message', e.__str__)()}")
    problem = _rules(path, ctx.params)
    assert problem is None, f"{doc}: `{line}`: {problem}"


def test_the_check_catches_what_the_introduction_once_showed():
    for bad in ("danctl train --regime e2e --arch D10", "danctl eval --split test500",
                "danctl gen --no-such-flag", "danctl eval --policy expert"):
        args = shlex.split(bad)[1:]
        cmd, path, rest = _resolve(args)
        try:
            params = cmd.make_context("danctl", list(rest)).params
        except Exception:
            continue
        assert _rules(path, params), bad


@pytest.mark.slow
def test_the_readme_quickstart_runs_as_written(tmp_path):
    """The README's quickstart block, verbatim, in a fresh directory (a few minutes)."""
    text = (ROOT / "README.md").read_text()
    block = text.split("## Quickstart", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    danctl = Path(sys.executable).with_name("danctl")
    script = "set -euo pipefail\n" + block.replace("danctl ", f"{danctl} ")
    r = subprocess.run(["bash", "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "B4" in r.stdout and "B3" in r.stdout


# --- the CLI reference ----------------------------------------------------------------------------
def _reference_module():
    spec = importlib.util.spec_from_file_location("cli_reference", ROOT / "scripts" / "cli_reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_cli_reference_equals_the_help_texts():
    mod = _reference_module()
    assert (ROOT / "docs" / "cli.md").read_text() == mod.render(), \
        "docs/cli.md is out of date: run python scripts/cli_reference.py"


# --- no machine paths and no words about how the project is worked on -----------------------------
# Words that speak of the people and process behind the code rather than of the product.
PROCESS = re.compile(r"\b(sessions?|agents?|helpers?|the lead|landed|lent|issues? #?\d+)\b|(?-i:\bSPEC\b)", re.I)
MACHINE_PATH = re.compile(r"(?<![\w.~])/(work|home|root|tmp)/")
# pytest's fixture scope, and Ray's name for one of its daemons
ALLOWED = re.compile(r"""scope=["']session["']|session-scoped|pytest session|runtime[-_ ]env agent""")


def _user_facing_files() -> list[Path]:
    files = [*DOCS, ROOT / "benchmarks" / "README.md", ROOT / "pyproject.toml",
             *sorted((ROOT / "scripts").glob("*")), *sorted((ROOT / "dan").rglob("*.py")),
             *sorted((ROOT / "dan").rglob("*.c")), *sorted((ROOT / "tests").rglob("*.py"))]
    return [f for f in files if f.is_file() and f != Path(__file__).resolve()]


def _findings(path: Path) -> list[tuple[int, str]]:
    """(line number, what was found) for each process word or machine path in the file."""
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        for m in (PROCESS.search(ALLOWED.sub("", line)), MACHINE_PATH.search(line)):
            if m:
                out.append((n, m.group(0)))
    return out


def test_no_process_words_or_machine_paths_where_a_user_reads():
    found = [f"{p.relative_to(ROOT)}:{n}: {w!r}" for p in _user_facing_files() for n, w in _findings(p)]
    assert not found, "say it in the product's terms, with relative paths:\n" + "\n".join(found[:50])


def test_the_help_texts_are_plain():
    paths = _reference_module().commands()
    bad = []
    for path in paths:
        r = CliRunner().invoke(app, [*path, "--help"], prog_name="danctl", env={"COLUMNS": "200"})
        for pat in (PROCESS, MACHINE_PATH, re.compile("``")):
            if m := pat.search(r.output):
                bad.append(f"danctl {' '.join(path)} --help: {m.group(0)!r}")
    assert len(paths) >= 15 and not bad, bad


def test_the_guard_finds_what_it_is_for(tmp_path):
    p = tmp_path / "x.py"
    p.write_text('"""As measured in session 6, see /work/data/run."""\n'
                 "# the lead's run\n"
                 "# issue 13 asked for it\n"
                 '@pytest.fixture(scope="session")\n'
                 "cache = Path.home() / '.cache'  # a relative path: runs/B4__e2e__s0\n")
    assert [n for n, _ in _findings(p)] == [1, 1, 2, 3]
