"""Checkpoints: written whole then renamed, loaded without running code, validated.

A checkpoint is a ``torch.save`` of plain containers and tensors::

    {"format": "danctl-checkpoint", "version": 1, "arch": <arch id>, "kind": "last" | "best",
     "model": state_dict, ...everything the trainer needs to resume exactly: optimizer and
     early-stopping state, the RNG states (torch, numpy generator, python), the data-stream
     position, the metrics rows so far}

``save_checkpoint`` writes to a temporary file in the same directory, fsyncs it, renames it
over the old one and fsyncs the directory: a crash at any moment leaves either the previous
checkpoint or the new one, never a torn file. ``load_checkpoint`` uses
``torch.load(..., weights_only=True)``, whose unpickler only builds tensors and plain
containers, so a file crafted to run code (a pickle with ``__reduce__``) is refused, not run.
Before that, the file must be a regular file (no link, no FIFO) whose unpacked size is bounded
(by the model's own size when the caller gives the model: a small deflated zip of zeros cannot
make the loader allocate gigabytes); after it, only the keys danctl writes, dense tensors only.
"""

from __future__ import annotations

import os
import pickle
import random
import tempfile
import zipfile
from pathlib import Path
from typing import Any, BinaryIO, Callable

import numpy as np
import torch

from dan.errors import DanError
from dan.safeio import open_regular

FORMAT = "danctl-checkpoint"
VERSION = 1
MAX_BYTES = 4 << 30          # a checkpoint without a model to size it by (the largest rows are ~100 MB)
# Everything a checkpoint holds besides the tensors' bytes: pickled rows, RNG states, zip headers.
SLACK_BYTES = 64 << 20
# The keys best.pt holds (harness.Run writes them); anything else is refused, not ignored.
# (a snapshot, snapshots/<phase>-<epoch>.pt, is a best-kind file that also records its val loss)
KEYS = {"best": frozenset({"format", "version", "arch", "kind", "model", "stage", "epoch", "val_loss"})}
# last.pt holds the model, the phase's best copy and the optimizer's state (Adam: 2 tensors a parameter)
COPIES = {"best": 1, "last": 5}


def save_checkpoint(path: str | Path, payload: dict[str, Any], arch: str, kind: str = "last") -> None:
    """Write ``payload`` (plus the format tag) atomically to ``path``."""
    path = Path(path)
    data = {"format": FORMAT, "version": VERSION, "arch": arch, "kind": kind, **payload}
    write_atomic(path, lambda f: torch.save(data, f))


def load_checkpoint(path: str | Path, arch: str | None = None, model: torch.nn.Module | None = None,
                    kind: str | None = None) -> dict[str, Any]:
    """Load and validate; any damage or mismatch is a one-line DanError.

    ``arch``: the architecture id the file must hold; ``model``: a module whose state_dict
    keys and shapes the file's ``model`` must match exactly; ``kind``: "last" or "best".
    """
    path = Path(path)
    if not path.exists() and not path.is_symlink():
        raise DanError(f"checkpoint {path} does not exist")
    limit = MAX_BYTES
    if model is not None:
        own = sum(t.numel() * t.element_size() for t in model.state_dict().values())
        limit = min(limit, COPIES.get(kind or "last", COPIES["last"]) * own + SLACK_BYTES)
    with open_regular(path, limit, "checkpoint") as f:
        _check_unpacked_size(path, f, limit)
        data = _load(path, f)
    _check_contents(path, data, kind)
    if arch is not None and data.get("arch") != arch:
        raise DanError(f"{path} is a checkpoint of architecture {data.get('arch')!r}, not {arch!r}")
    if kind is not None and data.get("kind") != kind:
        raise DanError(f"{path} is a {data.get('kind')!r} checkpoint, expected {kind!r}")
    if model is not None:
        check_state_dict(path, data.get("model"), model)
    return data


def _check_unpacked_size(path: Path, f: BinaryIO, limit: int) -> None:
    """A zip checkpoint's members may be deflated: their unpacked sizes, not the file's, are
    what loading allocates."""
    if not zipfile.is_zipfile(f):
        f.seek(0)
        return
    f.seek(0)
    try:
        with zipfile.ZipFile(f) as z:
            total = sum(i.file_size for i in z.infolist())
    except (zipfile.BadZipFile, OSError, ValueError):
        raise DanError(f"{path} is damaged or not a checkpoint (BadZipFile)") from None
    f.seek(0)
    if total > limit:
        raise DanError(f"{path} unpacks to {total} bytes, more than a checkpoint of this model can hold "
                       f"({limit}); refusing to load it")


def _load(path: Path, f: BinaryIO) -> Any:
    try:
        return torch.load(f, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        if "unsupported global" in str(e).lower():  # the safe unpickler met a global it will not build
            raise DanError(f"{path} is not a danctl checkpoint (it holds objects other than tensors and "
                           f"plain data; refused to unpickle)") from None
        raise DanError(f"{path} is damaged or not a checkpoint (UnpicklingError)") from None
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile, AttributeError, TypeError,
            IndexError, KeyError, MemoryError) as e:
        raise DanError(f"{path} is damaged or not a checkpoint ({type(e).__name__})") from None


def _check_contents(path: Path, data: Any, kind: str | None) -> None:
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise DanError(f"{path} is not a danctl checkpoint (no {FORMAT!r} format tag)")
    version = data.get("version")
    if type(version) is not int or version != VERSION:      # True == 1 in Python; not a version
        raise DanError(f"{path}: checkpoint version {version!r} is not supported (this danctl "
                       f"reads version {VERSION})")
    # best.pt is what travels (eval, reuse by another row): only what danctl writes there
    known = KEYS["best"] if (kind or data.get("kind")) == "best" else None
    if known is not None:
        extra = sorted(map(str, set(data) - known))
        if extra:
            raise DanError(f"{path}: checkpoint holds unknown entries ({', '.join(extra[:3])}); not one danctl wrote")
    model = data.get("model")
    tensors = list(model.values()) if isinstance(model, dict) else []
    if isinstance(data.get("best_model"), dict):
        tensors += list(data["best_model"].values())
    for t in tensors:
        if isinstance(t, torch.Tensor) and (t.layout != torch.strided or t.is_quantized or t.is_meta):
            raise DanError(f"{path}: checkpoint holds a {t.layout} tensor; danctl saves dense tensors only")


def check_state_dict(path: str | Path, state: Any, model: torch.nn.Module) -> None:
    """The file's parameters must be exactly the model's names and shapes."""
    if not isinstance(state, dict):
        raise DanError(f"{path}: checkpoint has no model state")
    want = model.state_dict()
    missing = sorted(set(want) - set(state))
    extra = sorted(set(state) - set(want))
    if missing or extra:
        what = f"missing {missing[0]!r}" if missing else f"unexpected {extra[0]!r}"
        raise DanError(f"{path}: checkpoint does not fit this architecture ({what}, "
                       f"{len(missing)} missing, {len(extra)} unexpected tensors)")
    for k, v in want.items():
        got = state[k]
        if isinstance(got, torch.Tensor) and (got.layout != torch.strided or got.dtype != v.dtype):
            raise DanError(f"{path}: checkpoint tensor {k!r} is {got.layout} {got.dtype}, the architecture needs "
                           f"dense {v.dtype}")
        if not isinstance(got, torch.Tensor) or tuple(got.shape) != tuple(v.shape):
            shape = tuple(got.shape) if isinstance(got, torch.Tensor) else type(got).__name__
            raise DanError(f"{path}: checkpoint tensor {k!r} has shape {shape}, the architecture needs "
                           f"{tuple(v.shape)}")


# --- RNG state ------------------------------------------------------------------------------
def rng_state(np_rng: np.random.Generator | None = None) -> dict[str, Any]:
    """Every random state a run draws from: torch (CPU and CUDA), python, numpy's generator."""
    state: dict[str, Any] = {"torch": torch.get_rng_state(), "python": random.getstate(),
                             "numpy_global": _np_global_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    if np_rng is not None:
        state["numpy"] = np_rng.bit_generator.state
    return state


def set_rng_state(state: dict[str, Any], np_rng: np.random.Generator | None = None) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate(_tuplify(state["python"]))
    kind, keys, pos, has_gauss, cached = state["numpy_global"]
    np.random.set_state((kind, np.asarray(keys, np.uint32), pos, has_gauss, cached))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    if np_rng is not None and "numpy" in state:
        np_rng.bit_generator.state = state["numpy"]


def _np_global_state() -> tuple:
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return kind, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(cached)


def _tuplify(x: Any) -> Any:
    return tuple(_tuplify(v) for v in x) if isinstance(x, (list, tuple)) else x


def write_atomic(path: Path, write: Callable[[BinaryIO], object]) -> None:
    """Write ``path`` whole, then publish it: a temp file beside it, fsync, rename, fsync the
    directory. A crash leaves either the previous file or the new one, never a torn one."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:  # some filesystems do not allow opening directories
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
