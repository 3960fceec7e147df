"""The process's one off-screen OpenGL context: backend choice and lazy creation.

Backend: ``MUJOCO_GL`` if the user set it (``egl`` or ``osmesa``), else ``egl`` then
``osmesa``. MuJoCo's own ``mujoco.Renderer`` reads ``MUJOCO_GL`` once, when ``mujoco`` is first
imported, so ``dan.render`` sets ``os.environ.setdefault("MUJOCO_GL", "egl")`` before it imports
``mujoco`` (see ``dan/render/__init__.py``); our renderer does not depend on that: it imports
``mujoco.egl`` / ``mujoco.osmesa`` itself, so it works whatever was imported first.

One context per process, created on first use and shared by every ``CameraRenderer`` of the
process (a context is per process: worker processes started with ``spawn`` each make their own).
"""

from __future__ import annotations

import atexit
import importlib
import os
import sys
import weakref
from typing import Any

from dan.errors import DanError

# Set beside MUJOCO_GL when dan (not the user) chose it, so that spawned children, which
# inherit both, still fall back from egl to osmesa.
_DEFAULT_MARK = "DAN_MUJOCO_GL_DEFAULT"
# What the user asked for, read before dan.render sets its default (see set_default_backend).
USER_GL: str | None = (None if os.environ.get(_DEFAULT_MARK) == os.environ.get("MUJOCO_GL")
                       else os.environ.get("MUJOCO_GL"))
PACKAGES = {"egl": "libegl1 libgl1-mesa-dri", "osmesa": "libosmesa6"}
_CONTEXT: dict[str, Any] = {}  # the process's context: {"backend": str, "ctx": GLContext}
_USERS: "weakref.WeakSet[Any]" = weakref.WeakSet()  # objects with a close() to call before it goes
# What ``import mujoco`` accepts on Linux (it raises RuntimeError on anything else).
_MUJOCO_ACCEPTS = ("", "disable", "disabled", "off", "false", "0", "enable", "enabled", "on", "true", "1", "glfw",
                   "glx", "egl", "osmesa")


def set_default_backend() -> None:
    """Default MUJOCO_GL to egl for code that reads it at ``import mujoco`` (mujoco.Renderer);
    a value ``import mujoco`` would reject becomes a one-line DanError instead."""
    if "MUJOCO_GL" not in os.environ:
        os.environ["MUJOCO_GL"] = os.environ[_DEFAULT_MARK] = "egl"
    elif os.environ["MUJOCO_GL"].strip().lower() not in _MUJOCO_ACCEPTS:
        raise DanError(f"MUJOCO_GL={os.environ['MUJOCO_GL']!r} is not a MuJoCo GL backend; "
                       "set it to egl or osmesa (or unset it)")


def register_user(obj: Any) -> None:
    """``obj.close()`` is called at exit, before the context is freed (a renderer left open)."""
    _USERS.add(obj)


@atexit.register
def _free_at_exit() -> None:
    # OSMesa raises if its context is garbage-collected during interpreter shutdown: free
    # everything explicitly while the interpreter still works.
    for obj in list(_USERS):
        try:
            obj.close()
        except Exception:  # noqa: BLE001 - best effort at exit
            pass
    ctx = _CONTEXT.pop("ctx", None)
    if ctx is not None:
        ctx.free()


def backend_order() -> tuple[str, ...]:
    """Backends to try, in order; raises DanError for a MUJOCO_GL we cannot use."""
    if USER_GL is None or USER_GL.strip() == "":
        return ("egl", "osmesa")
    want = USER_GL.strip().lower()
    if want not in PACKAGES:
        raise DanError(f"MUJOCO_GL={USER_GL!r} cannot render off-screen; set it to egl or osmesa (or unset it)")
    return (want,)


def _try_backend(name: str) -> Any:
    """A fresh GLContext of backend ``name``; raises whatever the backend raises."""
    if name == "osmesa" and os.environ.get("PYOPENGL_PLATFORM", "").lower() == "egl" and \
            "mujoco.egl" not in sys.modules:
        os.environ.pop("PYOPENGL_PLATFORM")  # a failed egl import left its platform choice behind
    if name == "osmesa" and "mujoco.egl" in sys.modules and "OpenGL.platform" in sys.modules:
        # PyOpenGL fixes its platform at first import; drop a half-loaded egl one before osmesa.
        for mod in [m for m in sys.modules if m == "OpenGL" or m.startswith("OpenGL.") or m.startswith("mujoco.egl")]:
            del sys.modules[mod]
        os.environ.pop("PYOPENGL_PLATFORM", None)
    module = importlib.import_module(f"mujoco.{name}")
    ctx = module.GLContext(64, 64)  # the size is unused: we render into MuJoCo's own FBO
    ctx.make_current()
    return ctx


def gl_context() -> tuple[str, Any]:
    """(backend, context) of this process, made current; created on the first call."""
    if "ctx" in _CONTEXT:
        _CONTEXT["ctx"].make_current()
        return _CONTEXT["backend"], _CONTEXT["ctx"]
    # (ours) no llvmpipe rasteriser threads: on 80 x 40 images they gave no consistent gain (see
    # docs/render.md), and with one worker process per core the default pool (a thread per core
    # in every process) oversubscribes. Mesa reads this at the first context; the user's wins.
    os.environ.setdefault("LP_NUM_THREADS", "0")
    errors = []
    for name in backend_order():
        try:
            ctx = _try_backend(name)
        except Exception as e:  # noqa: BLE001 - any failure means "this backend does not work here"
            errors.append(f"{name}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}".rstrip(": "))
            continue
        _CONTEXT.update(backend=name, ctx=ctx)
        if USER_GL is None:  # spawned children inherit the choice that worked
            os.environ["MUJOCO_GL"] = os.environ[_DEFAULT_MARK] = name
        return name, ctx
    need = " or ".join(f"{PACKAGES[n]} (for {n})" for n in backend_order())
    raise DanError(f"no off-screen OpenGL backend works ({'; '.join(errors)}); "
                   f"install the Debian packages {need}, or set MUJOCO_GL")
