"""Reading files of directories made elsewhere (run directories, eval outputs): regular files
only, no link followed, a size bound checked before anything is read. Imports nothing from dan
but its errors.

A run directory may come from another machine or another user: a ``config.json`` linked to a
file elsewhere would be read as if it were the run's, and a FIFO in its place would block the
reader forever. :func:`open_regular` opens with ``O_NOFOLLOW | O_NONBLOCK`` (a link is refused by
the kernel, a FIFO opens without waiting for a writer) and then checks, on the open descriptor,
that it is a regular file no larger than the bound.
"""

from __future__ import annotations

import errno
import json
import os
import stat
from pathlib import Path
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, BinaryIO

from dan.errors import DanError

MAX_JSON_BYTES = 16 << 20          # far above any config.json or summary.json danctl writes (a few kB)
MAX_JSON_DEPTH = 64                # danctl's own documents nest 4 levels deep


def open_regular(path: str | Path, max_bytes: int, what: str = "file") -> BinaryIO:
    """``path`` opened for reading if it is a regular file (not a link, FIFO, device or directory)
    of at most ``max_bytes``; else a one-line DanError. The caller closes it."""
    path = Path(path)
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except OSError as e:
        if e.errno == errno.ELOOP or path.is_symlink():
            raise DanError(f"{path} is a symbolic link; a {what} must be a regular file inside its directory "
                           f"(replace the link with the file itself)") from None
        if e.errno == errno.ENOENT:
            raise DanError(f"{path} does not exist") from None
        raise DanError(f"cannot read {path}: {e.strerror or e}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = "a FIFO" if stat.S_ISFIFO(st.st_mode) else "a directory" if stat.S_ISDIR(st.st_mode) else \
                "not a regular file"
            raise DanError(f"{path} is {kind}; a {what} must be a regular file")
        if st.st_size > max_bytes:
            raise DanError(f"{path} is {st.st_size} bytes, more than a {what} may be ({max_bytes}); refusing to read it")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_regular(path: str | Path, max_bytes: int, what: str = "file") -> bytes:
    """The bytes of ``path`` (see :func:`open_regular`); reads at most ``max_bytes`` + 1, so a file
    that grows after the check is refused too."""
    with open_regular(path, max_bytes, what) as f:
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise DanError(f"{path} is more than {max_bytes} bytes; refusing to read it")
    return data


def read_json(path: str | Path, what: str = "file", max_bytes: int = MAX_JSON_BYTES) -> Any:
    """A JSON document from a regular file: UTF-8, bounded in size and depth, plain numbers (NaN and
    infinities are refused as JSON refuses them). Damage is a one-line DanError naming the file."""
    data = read_regular(path, max_bytes, what)
    try:
        doc = json.loads(data.decode("utf-8"), parse_constant=_no_constant)
    except (UnicodeDecodeError, ValueError, RecursionError):
        raise DanError(f"{path} is damaged (not a UTF-8 JSON {what})") from None
    if _depth(doc) > MAX_JSON_DEPTH:
        raise DanError(f"{path} nests deeper than {MAX_JSON_DEPTH} levels; not a {what}")
    return doc


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not JSON")


def _depth(doc: Any) -> int:
    """Nesting depth, without recursion (a crafted document could exhaust the stack)."""
    best, stack = 0, [(doc, 1)]
    while stack:
        x, d = stack.pop()
        best = max(best, d)
        if d > MAX_JSON_DEPTH:
            return d
        if isinstance(x, dict):
            stack.extend((v, d + 1) for v in x.values())
        elif isinstance(x, list):
            stack.extend((v, d + 1) for v in x)
    return best


# --- temporary output directories that a killed process leaves behind --------------------------
TEMP_LOCK = ".lock"


def claim_temp_dir(parent: Path, prefix: str) -> tuple[Path, int]:
    """A fresh ``parent/<prefix>XXXX/`` holding an flocked ``.lock`` (the descriptor is returned;
    the kernel releases the lock when the process ends, however it ends). First removes the
    directories of that prefix whose lock nobody holds: what an earlier process killed before it
    published or cleaned up left there."""
    import fcntl
    import shutil
    import tempfile

    for old in Path(parent).glob(f"{prefix}*"):
        if _abandoned(old):
            shutil.rmtree(old, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(dir=parent, prefix=prefix))
    fd = os.open(tmp / TEMP_LOCK, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
    fcntl.flock(fd, fcntl.LOCK_EX)
    return tmp, fd


def release_temp_dir(tmp: Path, fd: int) -> None:
    """Drop the claim (before publishing ``tmp`` by rename, so the lock file does not go with it)."""
    try:
        (Path(tmp) / TEMP_LOCK).unlink(missing_ok=True)
    finally:
        os.close(fd)


@contextmanager
def published_dir(out: Path, parent: Path | None = None) -> Iterator[Path]:
    """A claimed temp dir beside ``out`` (in ``parent``, default ``out``'s) to write into; when the
    block ends it replaces ``out`` by rename (an earlier ``out`` removed first); when it raises, the
    temp dir is removed and ``out`` is left as it was."""
    import shutil

    out = Path(out)
    tmp, claim = claim_temp_dir(out.parent if parent is None else parent, f".{out.name}.tmp-")
    try:
        yield tmp
        if out.exists():
            shutil.rmtree(out)
        release_temp_dir(tmp, claim)
        claim = None
        os.replace(tmp, out)
    except BaseException:
        if claim is not None:
            release_temp_dir(tmp, claim)
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _abandoned(d: Path) -> bool:
    import fcntl

    if d.is_symlink() or not d.is_dir():
        return False
    try:
        fd = os.open(d / TEMP_LOCK, os.O_RDWR | getattr(os, "O_NOFOLLOW", 0) | os.O_CLOEXEC)
    except OSError:
        return False                      # no lock file: not one of ours, or being created
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except OSError:
        return False                      # its process is alive
    finally:
        os.close(fd)
