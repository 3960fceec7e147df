"""A killed evaluation resumes: the episodes it finished are kept beside its output.

While ``danctl eval`` runs, ``.<out name>.partial/`` (beside ``out``) holds ``identity.json``
(everything that decides an episode's outcome: the policy — a run's weights and config by
digest and its architecture as resolved, or a reference policy and its seed — the task, split,
step limit, camera, scene, torch threads and danctl's version) and one ``part-NNNNN.json`` per finished batch of episodes, each
written whole (temp file, then rename). A rerun with the same identity evaluates only the
episodes missing and publishes the whole set; ``--envs`` may grow or shrink (an episode is a
pure function of (policy, env, episode), whatever the batch or the number of workers). The
directory goes once ``out`` is published. An eval of another identity refuses to touch it
(``--restart`` discards it); so does a second eval while the first still holds its lock.

Rows B1 and C1 spend up to minutes of solver time per environment (500 envs: hours); this is
what lets their evaluation span several sittings. Videos are not kept: an eval with ``--video``
starts over.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from collections.abc import Iterator

from dan.errors import DanError
from dan.safeio import open_regular, read_json

LOCK = ".lock"
IDENTITY = "identity.json"
MAX_PART_BYTES = 64 << 20             # a part holds one batch: ~150 bytes an episode
MAX_PARTS = 1_000_000
COLUMNS = ("env", "episode", "success", "steps", "collisions", "discounted_return", "unexpected_steps")
# Of an EvalConfig's fields, those that cannot change an episode's outcome (tested for workers, batch).
NOT_IDENTITY = ("envs", "episodes_per_env", "workers", "batch", "video", "out")


def journal_dir(out: Path) -> Path:
    out = Path(out)
    return out.parent / f".{out.name}.partial"


def file_digest(path: Path, max_bytes: int = 4 << 30) -> str:
    """sha256 of a regular file (no link followed), read in chunks."""
    h = hashlib.sha256()
    with open_regular(path, max_bytes, "file") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def identity(cfg_json: dict, files: dict[str, Path], version: str | None, spec: dict | None = None) -> dict:
    """What a journal must match: ``cfg_json`` less :data:`NOT_IDENTITY`, the digests of ``files``
    (a run's best.pt and config.json), danctl's version and the run's architecture as resolved
    (``spec``: a default filled in from the code, such as B1's trial budget, is part of it)."""
    ident = {k: v for k, v in cfg_json.items() if k not in NOT_IDENTITY}
    ident["files"] = {name: file_digest(p) for name, p in sorted(files.items())}
    ident["danctl_version"] = version
    ident["arch"] = spec
    return json.loads(json.dumps(ident))          # as it reads back (tuples -> lists)


class Journal:
    """The finished episodes of one evaluation (see the module doc). ``done`` maps (env, episode)
    to its row, ``frames`` counts the frames the journal's episodes rendered."""

    def __init__(self, path: Path, fd: int):
        self.path, self._fd = path, fd
        self.done: dict[tuple[int, int], dict] = {}
        self.frames = 0
        self._next = 0

    def add(self, rows: list[dict], frames: int) -> None:
        """Keep one finished batch (written whole: a kill mid-write leaves no part)."""
        name = self.path / f"part-{self._next:05d}.json"
        tmp = name.with_suffix(".tmp")
        with open(tmp, "w") as f:
            json.dump({"rows": rows, "frames": int(frames)}, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, name)
        self._next += 1
        for r in rows:
            self.done[(r["env"], r["episode"])] = r
        self.frames += int(frames)

    def load(self, wanted: set[tuple[int, int]]) -> None:
        """Read the parts on disk (validated: a damaged one is a DanError), keeping ``wanted``'s rows."""
        parts = sorted(p for p in self.path.iterdir() if p.name.startswith("part-") and p.suffix == ".json")
        if len(parts) > MAX_PARTS:
            raise DanError(f"{self.path} holds {len(parts)} parts, more than an eval writes; remove it (--restart)")
        for p in parts:
            doc = read_json(p, "partial eval", MAX_PART_BYTES)
            rows, frames = _check_part(p, doc)
            used = [r for r in rows if (r["env"], r["episode"]) in wanted]
            for r in used:
                self.done[(r["env"], r["episode"])] = r
            if rows:                                      # a batch's frames, shared by its episodes
                self.frames += round(frames * len(used) / len(rows))
            try:
                self._next = max(self._next, int(p.stem.split("-", 1)[1]) + 1)
            except ValueError:
                raise DanError(f"{p}: not a part this eval wrote; remove {self.path} (--restart)") from None
        for stale in self.path.glob("part-*.tmp"):       # a write that a kill cut short
            stale.unlink()


def _check_part(path: Path, doc) -> tuple[list[dict], int]:
    bad = DanError(f"{path} is damaged (not a part of an eval); remove {path.parent} (--restart)")
    if not isinstance(doc, dict) or set(doc) != {"rows", "frames"} or not isinstance(doc["rows"], list):
        raise bad
    frames = doc["frames"]
    if not isinstance(frames, int) or isinstance(frames, bool) or frames < 0:
        raise bad
    rows = []
    for r in doc["rows"]:
        if not isinstance(r, dict) or tuple(sorted(r)) != tuple(sorted(COLUMNS)):
            raise bad
        for k in COLUMNS:
            v = r[k]
            if k == "success":
                ok = isinstance(v, bool)
            elif k == "discounted_return":
                ok = isinstance(v, (int, float)) and not isinstance(v, bool)
            else:
                ok = isinstance(v, int) and not isinstance(v, bool) and v >= 0
            if not ok:
                raise bad
        rows.append(r)
    return rows, frames


@contextmanager
def open_journal(out: Path, ident: dict, wanted: set[tuple[int, int]], restart: bool = False) -> Iterator[Journal]:
    """The journal of the eval publishing ``out``, locked for this process, holding the episodes of
    ``wanted`` it already has. Kept when the block raises (a rerun resumes); the caller calls
    :func:`discard` once ``out`` is published."""
    import fcntl

    path = journal_dir(out)
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        raise DanError(f"{path} is not a directory this eval wrote; remove it")
    path.mkdir(exist_ok=True)
    fd = os.open(path / LOCK, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | getattr(os, "O_NOFOLLOW", 0), 0o600)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise DanError(f"another eval is writing {out} (it holds {path}); wait for it to finish") from None
        j = Journal(path, fd)
        ident_path = path / IDENTITY
        if restart:
            for p in path.iterdir():
                if p.name != LOCK:
                    p.unlink() if not p.is_dir() or p.is_symlink() else shutil.rmtree(p)
        if ident_path.exists() or ident_path.is_symlink():
            if read_json(ident_path, "partial eval's identity") != ident:
                raise DanError(f"{path} holds part of an eval of another policy or setting; rerun with the same "
                               f"settings to resume it, or --restart to discard it")
            j.load(wanted)
        else:
            tmp = ident_path.with_suffix(".tmp")
            tmp.write_text(json.dumps(ident, indent=2) + "\n")
            os.replace(tmp, ident_path)
        yield j
    finally:
        os.close(fd)


def episodes_done(out: Path) -> int:
    """How many episodes a killed eval of ``out`` kept (0 without a journal); read-only, for plans.
    A damaged journal counts as none (the eval itself will say what is wrong)."""
    path = journal_dir(out)
    if path.is_symlink() or not path.is_dir():
        return 0
    n = 0
    try:
        for p in path.glob("part-*.json"):
            n += len(_check_part(p, read_json(p, "partial eval", MAX_PART_BYTES))[0])
    except DanError:
        return 0
    return n


def discard(out: Path) -> None:
    """Remove the journal of the eval that published ``out``."""
    shutil.rmtree(journal_dir(out), ignore_errors=True)


__all__ = ["Journal", "open_journal", "discard", "episodes_done", "identity", "journal_dir", "file_digest"]
