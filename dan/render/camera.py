"""The robot camera's geometry: where it sits, where it looks, and how points project.

(ours) The camera is at the centre of the robot's cell, ``height`` metres up, looking along θ
and pitched down by ``pitch_deg``; ``fovy_deg`` is the vertical field of view and the image is
80 wide x 40 high (horizontal half-angle atan(2 tan(fovy/2)) = 55.5°). With these values the
three observed cells (front-left, front, front-right) are in view: the front cell's whole floor
square, and each side cell's floor except its near outer corner (72° off axis at 0.5 m: no
sensible pinhole sees it); and a picture on a wall one cell ahead shows from 0 to 0.74 m, one
two cells ahead up to 1.2 m. ``tests/render/test_camera.py`` checks it by projecting corners.
"""

from __future__ import annotations

import numpy as np

from dan.render.settings import CAMERA, HEIGHT, WIDTH, CameraSpec  # noqa: F401  (re-exported)
from dan.worldgen import CELL_SIZE, HEADING_DXY, cell_to_xy


def camera_pose(x: float, y: float, theta: int, cam: CameraSpec = CAMERA) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pos, forward, up) in world coordinates of the camera of state (x, y, θ)."""
    px, py = cell_to_xy(x, y)
    hx, hy = (float(v) for v in HEADING_DXY[int(theta) % 4])
    p = np.deg2rad(cam.pitch_deg)
    pos = np.array([px, py, cam.height])
    forward = np.array([np.cos(p) * hx, np.cos(p) * hy, -np.sin(p)])
    up = np.array([np.sin(p) * hx, np.sin(p) * hy, np.cos(p)])
    return pos, forward, up


def camera_poses(xyt: np.ndarray, cam: CameraSpec = CAMERA) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``camera_pose`` of many states: (N, 3) arrays pos, forward, up for (N, 3) rows (x, y, θ)."""
    xyt = np.asarray(xyt)
    h = HEADING_DXY[xyt[:, 2] % 4].astype(np.float64)
    p = np.deg2rad(cam.pitch_deg)
    pos = np.stack([(xyt[:, 0] + 0.5) * CELL_SIZE, (xyt[:, 1] + 0.5) * CELL_SIZE, np.full(len(xyt), cam.height)], 1)
    forward = np.concatenate([np.cos(p) * h, np.full((len(xyt), 1), -np.sin(p))], 1)
    up = np.concatenate([np.sin(p) * h, np.full((len(xyt), 1), np.cos(p))], 1)
    return pos, forward, up


def project(points: np.ndarray, x: float, y: float, theta: int, cam: CameraSpec = CAMERA) -> np.ndarray:
    """(k, 3) world points -> (k, 3) (u, v, depth): u from the left, v from the top, in pixels.

    The pinhole model MuJoCo renders with: vertical half-extent tan(fovy/2), horizontal
    ``aspect`` times that. A point is in the image when depth > 0, 0 <= u <= width, 0 <= v <= height.
    """
    pos, fwd, up = camera_pose(x, y, theta, cam)
    right = np.cross(fwd, up)
    d = np.asarray(points, dtype=np.float64) - pos
    depth, xr, yu = d @ fwd, d @ right, d @ up
    t = np.tan(np.deg2rad(cam.fovy_deg) / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (1 + xr / (depth * t * cam.aspect)) * cam.width / 2
        v = (1 - yu / (depth * t)) * cam.image_height / 2
    return np.stack([u, v, depth], axis=-1)
