"""Process hygiene for the commands that start workers. Imports nothing from dan.

:func:`exit_on_sigterm`: SIGTERM (``kill``, a scheduler's stop) becomes ``SystemExit`` in the
main thread, so every ``finally`` runs: worker pools are shut down, temporary outputs removed,
locks released, instead of the process vanishing with its children still running.
:func:`die_with_parent`: called in a worker process, asks Linux to send it SIGKILL when the
process that started it dies (even by SIGKILL, which no handler sees); elsewhere a no-op. Given
the parent's pid, it also ends the worker at once if the parent died before the request was
made (a worker starts, and imports, for seconds: a kill in that window would otherwise orphan it).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading

PR_SET_PDEATHSIG = 1          # linux/prctl.h


def _raise_exit(signum, frame) -> None:
    raise SystemExit(128 + signum)


def exit_on_sigterm() -> None:
    """Install the SIGTERM -> SystemExit(143) handler (main thread only; idempotent)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_exit)


def die_with_parent(parent_pid: int | None = None, *_: object) -> None:
    """Worker initializer (``ProcessPoolExecutor(initializer=..., initargs=(os.getpid(),))``, or a
    DataLoader ``worker_init_fn`` bound to the pid, which also receives the worker id: ignored)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if parent_pid is not None and os.getppid() != parent_pid:   # reparented: the parent is already gone
        os._exit(1)
