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

FORMAT = "danctl-checkpoint"
VERSION = 1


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
    if not path.is_file():
        raise DanError(f"checkpoint {path} does not exist")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        if "unsupported global" in str(e).lower():  # the safe unpickler met a global it will not build
            raise DanError(f"{path} is not a danctl checkpoint (it holds objects other than tensors and "
                           f"plain data; refused to unpickle)") from None
        raise DanError(f"{path} is damaged or not a checkpoint (UnpicklingError)") from None
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile, AttributeError) as e:
        raise DanError(f"{path} is damaged or not a checkpoint ({type(e).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise DanError(f"{path} is not a danctl checkpoint (no {FORMAT!r} format tag)")
    if data.get("version") != VERSION:
        raise DanError(f"{path}: checkpoint version {data.get('version')!r} is not supported (this danctl "
                       f"reads version {VERSION})")
    if arch is not None and data.get("arch") != arch:
        raise DanError(f"{path} is a checkpoint of architecture {data.get('arch')!r}, not {arch!r}")
    if kind is not None and data.get("kind") != kind:
        raise DanError(f"{path} is a {data.get('kind')!r} checkpoint, expected {kind!r}")
    if model is not None:
        check_state_dict(path, data.get("model"), model)
    return data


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
