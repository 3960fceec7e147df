"""The point-based solver's sawtooth kernel in C (``sawtooth.c``), called through ctypes; the numpy
code in ``dan.expert.pointbased.sawtooth.Sawtooth.bound_numpy`` is the fallback and the reference (same
bounds, tested).

Why (ours): on small models a trial step is a few dozen numpy calls on arrays of a handful of
entries, and the sawtooth's twenty-odd were about half of it (network: ~100 us a call for five
beliefs and seventy points). Built on first use and cached by ``dan.cbuild``, as
the training kernels are (without torch). No compiler, a failed build or ``DANCTL_NATIVE=0``:
:func:`library` is None and the solver takes its numpy path.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

from dan.cbuild import NativeLibrary

SOURCE = Path(__file__).with_name("sawtooth.c")
FLAGS = ("-O2", "-fno-math-errno", "-shared", "-fPIC")       # no -ffast-math: the bound must stay exact


def _declare(lib: ctypes.CDLL) -> None:
    P, I = ctypes.c_void_p, ctypes.c_int
    lib.dan_sawtooth.argtypes = [I, I, I, I, I] + [P] * 12
    lib.dan_sawtooth.restype = I


_LIB = NativeLibrary(SOURCE, "sawtooth", FLAGS, _declare, timeout=120)
library = _LIB.library      # the loaded kernel, or None (then reason() says why); built once per process
reason = _LIB.reason
