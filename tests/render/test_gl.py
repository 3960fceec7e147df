"""GL backend choice: MUJOCO_GL honoured, egl -> osmesa fallback, one clear error otherwise."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from dan.errors import DanError
from dan.render import gl

_PROBE = "from dan.render import CameraRenderer\nwith CameraRenderer() as r:\n    print(r.backend)\n"


def _run(code: str, **env):
    e = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DAN_MUJOCO_GL_DEFAULT", "PYOPENGL_PLATFORM")}
    e.update(env)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=e)


def test_default_is_egl_and_children_inherit_it():
    r = _run(_PROBE + "import os\nprint(os.environ['MUJOCO_GL'])\n")
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["egl", "egl"] and r.stderr == ""


def test_broken_egl_falls_back_to_osmesa_or_names_packages():
    r = _run(_PROBE, MUJOCO_EGL_DEVICE_ID="99")  # no such EGL device: egl fails here
    if r.returncode == 0:
        assert r.stdout.strip() == "osmesa" and r.stderr == ""  # and nothing raised at exit
    else:
        assert "libegl1 libgl1-mesa-dri" in r.stderr and "libosmesa6" in r.stderr


@pytest.mark.parametrize("value,needle", [("bogus", "not a MuJoCo GL backend"), ("glfw", "cannot render off-screen")])
def test_unusable_mujoco_gl_is_a_one_line_error(tmp_path, value, needle):
    out = tmp_path / "v.png"
    e = {k: v for k, v in os.environ.items() if k != "DAN_MUJOCO_GL_DEFAULT"}
    e["MUJOCO_GL"] = value
    r = subprocess.run([sys.executable, "-m", "dan.cli.main", "show", "view", "--state", "10,15,E", "-o", str(out)],
                       capture_output=True, text=True, env=e)
    assert r.returncode == 2 and needle in r.stderr and r.stderr.count("\n") == 1, r.stderr


def test_no_backend_error_names_the_debian_packages(monkeypatch):
    def fail(name):
        raise OSError(f"lib for {name} not found")
    monkeypatch.setattr(gl, "_CONTEXT", {})
    monkeypatch.setattr(gl, "_try_backend", fail)
    monkeypatch.setattr(gl, "USER_GL", None)
    with pytest.raises(DanError) as e:
        gl.gl_context()
    msg = str(e.value)
    assert "libegl1 libgl1-mesa-dri (for egl)" in msg and "libosmesa6 (for osmesa)" in msg and "\n" not in msg
    monkeypatch.setattr(gl, "USER_GL", "osmesa")
    with pytest.raises(DanError, match="libosmesa6") as e:
        gl.gl_context()
    assert "libegl1" not in str(e.value)
