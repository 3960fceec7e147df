"""The camera sees the three observed cells: analytic projection, and the renderer agrees with it."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dan.render import CAMERA, build_scene, project
from dan.sim import front_cells

from .conftest import empty_world


def _inside(uvd: np.ndarray) -> np.ndarray:
    u, v, d = uvd.T
    return (d > 0) & (u >= 0) & (u <= CAMERA.width) & (v >= 0) & (v <= CAMERA.image_height)


@pytest.mark.parametrize("theta", range(4))
def test_observed_cells_project_into_image(theta):
    x, y = 5, 7
    fl, f, fr = front_cells(x, y, theta)
    (hx, hy) = f - np.array([x, y])  # forward unit step
    for cell, side in ((fl, +1), (f, 0), (fr, -1)):
        cx, cy = cell
        corners = np.array([[cx + a, cy + b, 0.0] for a in (0, 1) for b in (0, 1)])
        centre = np.array([[cx + 0.5, cy + 0.5, 0.0]])
        uvd = project(np.concatenate([corners, centre]), x, y, theta)
        seen = _inside(uvd)
        assert seen[-1], f"centre of cell {tuple(cell)} not in view"
        # the near outer corner of a side cell is 72 deg off axis; everything else must be in view
        lateral = (corners[:, :2] - np.array([x + 0.5, y + 0.5])) @ np.array([-hy, hx])
        ahead = (corners[:, :2] - np.array([x + 0.5, y + 0.5])) @ np.array([hx, hy])
        blind = (side != 0) & (np.abs(lateral) > 1.4) & (ahead < 0.6)
        assert blind.sum() == (1 if side else 0)
        assert seen[:4][~blind].all(), f"cell {tuple(cell)} corners {corners[~seen[:4]]} out of view"


def test_a_wall_one_cell_ahead_fills_the_view_top_to_bottom():
    # facing a wall face 0.5 m ahead, the top row sees it below the lowest wall height (1 m)
    x, y, theta = 5, 7, 0
    top = project(np.array([[x + 1.0, y + 0.5, 0.99]]), x, y, theta)[0]
    assert top[1] < 0  # the wall's top is above the image


def test_renderer_matches_projection(renderer):
    """Small markers at the observed cells' floor corners show up where ``project`` puts them."""
    world = empty_world()
    x, y, theta = 3, 4, 1
    pts = []
    for cell in front_cells(x, y, theta):
        pts += [[cell[0] + a, cell[1] + b, 0.05] for a in (0.1, 0.9) for b in (0.1, 0.9)]
    pts = np.array(pts)
    uvd = project(pts, x, y, theta)
    spec = build_scene(world)
    for i, p in enumerate(pts):
        spec.worldbody.add_geom(name=f"marker{i}", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.03, 0, 0], pos=p,
                                rgba=[1, 0, 1, 1])
    renderer.set_scene(spec, world)
    seg = renderer.segment(np.array([[x, y, theta]]))[0]
    checked = 0
    for i, (u, v, _) in enumerate(uvd):
        gid = mujoco.mj_name2id(renderer.model, mujoco.mjtObj.mjOBJ_GEOM, f"marker{i}")
        pix = np.argwhere(seg == gid)
        if not (1 <= u <= CAMERA.width - 1 and 1 <= v <= CAMERA.image_height - 1):
            continue
        assert len(pix), f"marker {i} at {pts[i]} expected at (u, v) = ({u:.1f}, {v:.1f}) is not visible"
        vv, uu = pix.mean(0) + 0.5  # pixel centres
        assert abs(uu - u) < 1.5 and abs(vv - v) < 1.5, (i, (uu, vv), (u, v))
        checked += 1
    assert checked >= 8


def test_camera_poses_match_camera_pose():
    from dan.render import camera_pose, camera_poses
    xyt = np.array([[1, 2, 0], [3, 4, 1], [5, 6, 2], [7, 8, 3]])
    pos, fwd, up = camera_poses(xyt)
    for k, s in enumerate(xyt):
        p1, f1, u1 = camera_pose(*s)
        assert np.array_equal(p1, pos[k]) and np.array_equal(f1, fwd[k]) and np.array_equal(u1, up[k])
        assert np.isclose(f1 @ u1, 0) and np.isclose(np.linalg.norm(f1), 1)
