"""The robot's 80 x 40 camera in MuJoCo, off-screen and batched (SPEC §1, image).

Importing this package sets ``MUJOCO_GL=egl`` when the user has not set it, *before* it imports
``mujoco``: MuJoCo's own ``mujoco.Renderer`` reads that variable once, at ``import mujoco``.
``CameraRenderer`` picks its backend itself (``MUJOCO_GL`` if set, else egl then osmesa), so it
works even when ``mujoco`` was imported earlier.
"""

from dan.render import gl as _gl

_gl.set_default_backend()

from dan.render.camera import CAMERA, CameraSpec, camera_pose, camera_poses, project  # noqa: E402
from dan.render.renderer import CameraRenderer, render_views  # noqa: E402
from dan.render.scene import SceneOptions, build_scene  # noqa: E402

__all__ = ["CAMERA", "CameraSpec", "camera_pose", "camera_poses", "project", "CameraRenderer", "render_views",
           "SceneOptions", "build_scene"]
