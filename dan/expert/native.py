"""The point-based solver's sawtooth kernel in C (``sawtooth.c``), called through ctypes; the numpy
code in ``pointbased._Solver._sawtooth`` is the fallback and the reference (same bounds, tested).

Why (ours): on small models a trial step is a few dozen numpy calls on arrays of a handful of
entries, and the sawtooth's twenty-odd were about half of it (network: ~100 us a call for five
beliefs and seventy points). Built on first use with the system's C compiler (``$CC``, else ``cc``
/ ``gcc``), cached in ``$DANCTL_CACHE`` (default ``~/.cache/danctl``) under a hash of the source,
the flags and the compiler, as ``dan.training.algorithms.native`` does (which imports torch; the
expert does not). No compiler, a failed build or ``DANCTL_NATIVE=0``: :func:`library` is None
and the solver takes its numpy path.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

SOURCE = Path(__file__).with_name("sawtooth.c")
FLAGS = ("-O2", "-fno-math-errno", "-shared", "-fPIC")       # no -ffast-math: the bound must stay exact

_lock = threading.Lock()
_state: dict = {}


def _build() -> tuple[ctypes.CDLL | None, str]:
    if os.environ.get("DANCTL_NATIVE", "1") == "0":
        return None, "disabled by DANCTL_NATIVE=0"
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc or not shutil.which(cc):
        return None, "no C compiler ($CC, cc or gcc) on PATH"
    try:
        src = SOURCE.read_bytes()
        version = subprocess.run([cc, "--version"], capture_output=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError) as e:
        return None, f"no kernel source or compiler: {e}"
    key = hashlib.sha256(src + " ".join(FLAGS).encode() + version).hexdigest()[:16]
    cache = Path(os.environ.get("DANCTL_CACHE") or Path.home() / ".cache" / "danctl") / "native"
    so = cache / f"sawtooth-{key}.so"
    if not so.exists():
        try:
            cache.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=cache) as tmp:     # built aside, renamed: processes may race
                out = Path(tmp) / so.name
                res = subprocess.run([cc, *FLAGS, str(SOURCE), "-o", str(out)], capture_output=True, text=True,
                                     timeout=120)
                if res.returncode != 0:
                    return None, f"{cc} failed: {res.stderr.strip().splitlines()[-1:] or res.returncode}"
                os.replace(out, so)
        except (OSError, subprocess.SubprocessError) as e:
            return None, f"build failed: {e}"
    try:
        lib = ctypes.CDLL(str(so))
    except OSError as e:
        return None, f"load failed: {e}"
    P, I = ctypes.c_void_p, ctypes.c_int
    lib.dan_sawtooth.argtypes = [I, I, I, I, I] + [P] * 12
    lib.dan_sawtooth.restype = I
    return lib, "ok"


def library() -> ctypes.CDLL | None:
    """The loaded kernel, or None (then :func:`reason` says why). Built once per process."""
    with _lock:
        if "lib" not in _state:
            _state["lib"], _state["reason"] = _build()
        return _state["lib"]


def reason() -> str:
    library()
    return _state["reason"]
