"""Generated tables inside Markdown files (``danctl table --write FILE --block NAME``, ``--check FILE``).

A block is the text between two marker lines, which name it and record what it was made from::

    <!-- danctl table headline: zoo/A3 zoo/A4 --layout headline -->
    *date, commit, hardware; `the command`*

    | task | id | ... |
    <!-- /danctl table headline -->

Writing replaces the block's text with the table the runs give now, headed by one line of
metadata (:func:`metadata`). Checking rebuilds every block of a file from the
paths and options on its first marker and calls it *stale* where the table differs from what is
written, so a page whose figures were edited by hand, or whose runs gained a seed or were
evaluated again, is found. The metadata line is left out of the comparison: the same runs give
the same table on another day, commit or machine. Paths are relative to the working directory,
as on the command line.
"""

from __future__ import annotations

import glob
import os
import platform
import re
import shlex
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from dan.errors import DanError

Layout = Literal["full", "headline", "pairs"]
LAYOUTS: tuple[str, ...] = ("full", "headline", "pairs")
_NAME = r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}"
_BEGIN = re.compile(rf"^<!-- danctl table (?P<name>{_NAME})(?:: (?P<args>.*?))? -->$")
MAX_DOC_BYTES = 4 << 20


@dataclass(frozen=True)
class Block:
    name: str
    paths: tuple[str, ...]           # as given on the command line
    layout: str = "full"
    contrasts: bool = False

    def marker(self) -> str:
        args = [*self.paths, *(["--layout", self.layout] if self.layout != "full" else []),
                *(["--contrasts"] if self.contrasts else [])]
        return f"<!-- danctl table {self.name}: {shlex.join(args)} -->"

    def end(self) -> str:
        return f"<!-- /danctl table {self.name} -->"


@dataclass(frozen=True)
class Stale:
    file: Path
    name: str
    why: str
    command: str                     # the command that rewrites it


def check_name(name: str) -> str:
    if not re.fullmatch(_NAME, name or ""):
        raise DanError(f"--block takes a name of letters, digits, '.', '_' and '-' (e.g. headline), got {name!r}")
    return name


def parse_marker(line: str, file: Path) -> Block | None:
    """The block a begin marker opens (None: not a marker); a marker whose arguments do not parse
    is one line."""
    m = _BEGIN.match(line.strip())
    if not m:
        return None
    try:
        args = shlex.split(m["args"] or "")
    except ValueError:
        raise DanError(f"{file}: the marker of block {m['name']} does not parse: {line.strip()!r}") from None
    paths, layout, contrasts, it = [], "full", False, iter(args)
    for a in it:
        if a == "--layout":
            layout = next(it, "")
            if layout not in LAYOUTS:
                raise DanError(f"{file}: block {m['name']} asks for layout {layout!r}; one of {', '.join(LAYOUTS)}")
        elif a == "--contrasts":
            contrasts = True
        elif a.startswith("-"):
            raise DanError(f"{file}: block {m['name']} has an unknown option {a!r} on its marker")
        else:
            paths.append(a)
    return Block(m["name"], tuple(paths), layout, contrasts)


def _spans(lines: list[str], file: Path) -> list[tuple[Block, int, int | None]]:
    """(block, index of its begin marker, index of its end marker or None) for each block of a file."""
    out, names = [], set()
    for i, line in enumerate(lines):
        b = parse_marker(line, file)
        if b is None:
            continue
        if b.name in names:
            raise DanError(f"{file} has two blocks named {b.name}; give one a new name")
        names.add(b.name)
        end = next((j for j in range(i + 1, len(lines)) if lines[j].strip() == b.end()), None)
        nxt = next((j for j in range(i + 1, len(lines)) if parse_marker(lines[j], file) is not None), None)
        if end is not None and nxt is not None and nxt < end:
            raise DanError(f"{file}: block {b.name} holds another block's marker before its end {b.end()}")
        out.append((b, i, end))
    return out


def _read(file: Path) -> str:
    from dan.safeio import read_regular
    try:
        return read_regular(file, MAX_DOC_BYTES, "Markdown file").decode("utf-8")
    except UnicodeDecodeError:
        raise DanError(f"{file} is not UTF-8 text") from None


def expand(paths, where: str = "") -> list[Path]:
    """Paths with each pattern (``zoo/*``, quoted on the command line) expanded and sorted; a
    pattern that matches nothing is one line (``where`` names whose pattern it is)."""
    out: list[Path] = []
    for p in map(str, paths):
        if glob.has_magic(p) and not Path(p).exists():
            hits = sorted(glob.glob(p))
            if not hits:
                raise DanError(f"{where}{p} matches nothing")
            out += map(Path, hits)
        else:
            out.append(Path(p))
    return out


def run_paths(block: Block) -> list[Path]:
    """The block's paths, patterns expanded each time the block is built: a run added to ``zoo/``
    is then a stale block."""
    out = expand(block.paths, f"block {block.name}: ")
    if not out:
        raise DanError(f"block {block.name} names no runs")
    return out


def table_text(block: Block) -> str:
    """The block's table as the runs on its marker give it now (no metadata line)."""
    from dan.eval import contrasts as con
    from dan.eval.table import results_table, to_markdown
    paths = run_paths(block)
    if block.layout == "pairs":
        text = con.to_pairs(con.contrasts(paths), results_table(paths)).rstrip() + "\n"
    else:
        text = to_markdown(results_table(paths), block.layout).rstrip() + "\n"
    if block.contrasts:
        text += "\n**Each DAN against its independent twin**\n\n" + con.to_markdown(con.contrasts(paths)).rstrip() + "\n"
    return text


def render(block: Block, command: str) -> str:
    """The whole block: begin marker, metadata line, table, end marker."""
    return f"{block.marker()}\n{metadata(command)}\n\n{table_text(block)}{block.end()}\n"


def write_block(file: Path, block: Block, command: str) -> str:
    """Put ``block`` into ``file`` (created when missing): its text replaced where the file has
    the block (or only its begin marker, where it is placed first). Returns what was done."""
    text = render(block, command)          # every run read before the file is touched
    file = Path(file)
    if not file.exists():
        replace_file(file, text)
        return f"wrote {file} with block {block.name}"
    lines = _read(file).splitlines(keepends=True)
    span = next(((i, j) for b, i, j in _spans([ln.rstrip("\n") for ln in lines], file) if b.name == block.name), None)
    if span is None:
        raise DanError(f"{file} has no block {block.name}: put the line `<!-- danctl table {block.name} -->` where "
                       f"the table goes, then run this again")
    i, j = span
    new = lines[:i] + [text] + (lines[j + 1:] if j is not None else lines[i + 1:])
    replace_file(file, "".join(new))
    return f"rewrote block {block.name} of {file}"


def check_file(file: Path) -> list[Stale]:
    """Every stale block of ``file``; a file without blocks is one line (nothing would be checked)."""
    file = Path(file)
    lines = _read(file).splitlines()
    spans = _spans(lines, file)
    if not spans:
        raise DanError(f"{file} holds no `<!-- danctl table NAME: ... -->` block to check")
    stale = []
    for b, i, j in spans:
        cmd = f"danctl table {shlex.join([*b.paths, *_opts(b)])} --write {shlex.quote(str(file))} --block {b.name}"
        if j is None:
            stale.append(Stale(file, b.name, f"it has no end marker {b.end()} (never written)", cmd))
            continue
        body = lines[i + 1:j]
        if body and _is_metadata(body[0]):
            body = body[1:]
        try:
            want = table_text(b).splitlines()
        except DanError as e:
            stale.append(Stale(file, b.name, f"its runs give no table ({e})", cmd))
            continue
        have = _strip_blank(body)
        if have != _strip_blank(want):
            stale.append(Stale(file, b.name, _first_difference(have, _strip_blank(want)), cmd))
    return stale


def _opts(b: Block) -> list[str]:
    return [*(["--layout", b.layout] if b.layout != "full" else []), *(["--contrasts"] if b.contrasts else [])]


def _is_metadata(line: str) -> bool:
    return len(line) > 2 and line.startswith("*") and line.endswith("*") and ", commit " in line


def _strip_blank(lines: list[str]) -> list[str]:
    lo, hi = 0, len(lines)
    while lo < hi and not lines[lo].strip():
        lo += 1
    while hi > lo and not lines[hi - 1].strip():
        hi -= 1
    return [ln.rstrip() for ln in lines[lo:hi]]


def _first_difference(have: list[str], want: list[str]) -> str:
    for k in range(max(len(have), len(want))):
        a = have[k] if k < len(have) else None
        b = want[k] if k < len(want) else None
        if a != b:
            if a is None:
                return f"the runs give a line more: {_short(b)}"
            if b is None:
                return f"it has a line the runs do not give: {_short(a)}"
            return f"its line {k + 1} of the table reads {_short(a)} where the runs give {_short(b)}"
    return "it differs"


def _short(line: str, n: int = 120) -> str:
    return repr(line if len(line) <= n else line[:n - 1] + "…")


def metadata(command: str) -> str:
    """One line: date, commit, hardware, the command."""
    import torch
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return (f"*{time.strftime('%Y-%m-%d %H:%M %Z')}, commit {commit()}, {cpu_model()} ({os.cpu_count()} cores), "
            f"{gpu}; `{command}`*")


def commit() -> str:
    """The short commit of the checkout danctl runs from (+ "with local changes"), or its version."""
    import dan
    root = Path(dan.__file__).resolve().parents[1]
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return f"unknown (danctl {dan.__version__})"
    if sha.returncode != 0 or not sha.stdout.strip():
        return f"unknown (danctl {dan.__version__})"
    return sha.stdout.strip() + (" with local changes" if dirty.stdout.strip() else "")


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def replace_file(path: Path, text: str) -> None:
    """Write ``path`` through a temp file beside it; an OSError is one line."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(text)
        tmp.replace(path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise DanError(f"cannot write {path}: {e.strerror}") from None


__all__ = ["Block", "Stale", "LAYOUTS", "Layout", "check_name", "parse_marker", "expand", "table_text", "render", "write_block",
           "check_file", "metadata", "commit", "cpu_model", "replace_file"]
