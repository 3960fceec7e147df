"""Which geoms can appear in a state's image: 2D visibility in the maze, then the view wedge.

Each image costs MuJoCo a few microseconds per geom in the scene, seen or not, so the renderer
draws only the geoms a state can see. This is exact, not a heuristic, because of the scene's
shape: the camera (0.5 m) is below every wall top (>= 1 m) and a ceiling closes the walls, so a
wall cell hides everything behind it and what a state sees is what a 2D ray from its cell centre
reaches. Rays are cast 2° apart (0.94 m apart at 27 m, the grid's diagonal) and the cells they
reach are dilated by one cell, which over-includes a little. Checked: culled images equal
unculled ones bit for bit on every state of 25 train worlds (17,132 images; even 90 rays were
exact there), and ``tests/render/test_visibility.py`` keeps checking it.
"""

from __future__ import annotations

from functools import lru_cache

import mujoco
import numpy as np

from dan.render.camera import CameraSpec

_N_RAYS = 180
_WEDGE_MARGIN_DEG = 7.0  # on top of the widest ground-plane angle of the frustum


@lru_cache(maxsize=4)
def _ray_offsets(n_rays: int, n_steps: int) -> np.ndarray:
    """(n_rays, n_steps, 2) int: the cell offsets (dx, dy) a 2D ray from a cell centre crosses,
    in order (grid traversal, Amanatides & Woo). The same for every cell: origins are centres."""
    ang = (np.arange(n_rays) + 0.5) * (2 * np.pi / n_rays)   # never exactly axis-aligned
    dx, dy = np.cos(ang), np.sin(ang)
    sx, sy = np.sign(dx).astype(np.int64), np.sign(dy).astype(np.int64)
    t_dx, t_dy = np.abs(1.0 / dx), np.abs(1.0 / dy)
    t_x, t_y = 0.5 * t_dx, 0.5 * t_dy
    cx, cy = np.zeros(n_rays, np.int64), np.zeros(n_rays, np.int64)
    out = np.empty((n_rays, n_steps, 2), np.int64)
    for k in range(n_steps):
        go_x = t_x < t_y
        cx, cy = cx + np.where(go_x, sx, 0), cy + np.where(go_x, 0, sy)
        t_x, t_y = t_x + np.where(go_x, t_dx, 0), t_y + np.where(go_x, 0, t_dy)
        out[:, k, 0], out[:, k, 1] = cx, cy
    return out


def visible_cells(walls: np.ndarray, cells: np.ndarray, n_rays: int = _N_RAYS) -> np.ndarray:
    """(k, n*n) bool [y*n + x]: cells a 2D ray from each cell centre (x, y) in ``cells`` (k, 2)
    reaches, the first wall cell on each ray included, dilated by one cell (8-neighbourhood)."""
    n_y, n_x = walls.shape
    k = len(cells)
    off = _ray_offsets(n_rays, n_x + n_y)                              # (R, L, 2)
    seen = np.zeros((k, n_y * n_x), bool)
    cells = np.asarray(cells, np.int64)
    owner = np.repeat(np.arange(k), n_rays)                             # one (cell, ray) pair each
    ray = np.tile(np.arange(n_rays), k)
    chunk = 6  # steps per round; only rays not yet blocked go on, so the work follows ray lengths
    for s0 in range(0, off.shape[1], chunk):
        if not len(owner):
            break
        o = off[ray, s0:s0 + chunk]                                     # (pairs, chunk, 2)
        x = cells[owner, 0, None] + o[..., 0]
        y = cells[owner, 1, None] + o[..., 1]
        inside = (x >= 0) & (x < n_x) & (y >= 0) & (y < n_y)
        xc, yc = np.clip(x, 0, n_x - 1), np.clip(y, 0, n_y - 1)
        blocked = ~inside | walls[yc, xc]
        ended = blocked.any(-1)
        first = np.where(ended, blocked.argmax(-1), chunk)              # the first wall on each ray
        upto = (np.arange(o.shape[1])[None] <= first[:, None]) & inside
        seen[np.broadcast_to(owner[:, None], upto.shape)[upto], (yc * n_x + xc)[upto]] = True
        owner, ray = owner[~ended], ray[~ended]
    seen[np.arange(k), cells[:, 1] * n_x + cells[:, 0]] = True
    grid = seen.reshape(k, n_y, n_x)
    pad = np.pad(grid, ((0, 0), (1, 1), (1, 1)))
    dil = np.zeros_like(grid)
    for oy in range(3):
        for ox in range(3):
            dil |= pad[:, oy:oy + n_y, ox:ox + n_x]
    return dil.reshape(k, -1)


def wedge_half_angle(cam: CameraSpec) -> float:
    """The widest horizontal angle (deg) from the view axis at which the frustum sees anything
    (its bottom corners, for a camera pitched down), plus a margin."""
    p = np.deg2rad(cam.pitch_deg)
    tv = np.tan(np.deg2rad(cam.fovy_deg) / 2)
    th = tv * cam.aspect
    forward = min(np.cos(p) - tv * np.sin(p), np.cos(p) + tv * np.sin(p))  # bottom / top corner rays
    return float(np.rad2deg(np.arctan2(th, max(forward, 1e-6)))) + _WEDGE_MARGIN_DEG


@lru_cache(maxsize=8)
def _wedge_table(n_y: int, n_x: int, half_angle_deg: float) -> np.ndarray:
    """(4, 2 n_y - 1, 2 n_x - 1) bool over cell offsets (dy, dx) from the robot's cell: the offset
    cell's square overlaps the view wedge of heading θ (the angles its corners span reach into
    [-half, +half]); the 3 x 3 cells around the robot always count. Translation-invariant, so
    one table serves every state."""
    dy, dx = np.mgrid[-(n_y - 1):n_y, -(n_x - 1):n_x]
    corners = np.stack([np.stack([dx + a - 0.5, dy + b - 0.5], -1) for a in (0, 1) for b in (0, 1)])
    wrap = lambda a: (a + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    centre = np.arctan2(dy, dx)
    # Corner directions relative to the square's centre direction: no wrap-around (a square
    # away from the origin spans < 180 deg).
    spread = wrap(np.arctan2(corners[..., 1], corners[..., 0]) - centre)           # (4, H, W)
    h = np.deg2rad(half_angle_deg)
    near = (np.abs(dx) <= 1) & (np.abs(dy) <= 1)
    out = []
    for theta in range(4):
        rel = wrap(centre - theta * np.pi / 2)
        out.append(((rel + spread.max(0) >= -h) & (rel + spread.min(0) <= h)) | near)
    return np.stack(out)


def in_wedge(n_y: int, n_x: int, xyt: np.ndarray, half_angle_deg: float) -> np.ndarray:
    """(k, n_y * n_x) bool: cells whose square overlaps the view wedge of each state (x, y, θ)."""
    table = _wedge_table(n_y, n_x, round(float(half_angle_deg), 6))
    gy, gx = np.mgrid[0:n_y, 0:n_x]
    oy = gy.ravel()[None] - xyt[:, 1:2] + n_y - 1
    ox = gx.ravel()[None] - xyt[:, 0:1] + n_x - 1
    return table[xyt[:, 2:3], oy, ox]


def geom_cells(model: mujoco.MjModel, data: mujoco.MjData, n_y: int, n_x: int) -> np.ndarray:
    """(ngeom, n*n) bool: the cells each geom's xy bounding box overlaps; planes (floor,
    ceiling) are marked everywhere (always drawn)."""
    out = np.zeros((model.ngeom, n_y * n_x), bool)
    for g in range(model.ngeom):
        t, size = model.geom_type[g], model.geom_size[g]
        if t == mujoco.mjtGeom.mjGEOM_PLANE:
            out[g] = True
            continue
        if t in (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_ELLIPSOID):
            half = size
        elif t == mujoco.mjtGeom.mjGEOM_CYLINDER or t == mujoco.mjtGeom.mjGEOM_CAPSULE:
            half = np.array([size[0], size[0], size[1] + (size[0] if t == mujoco.mjtGeom.mjGEOM_CAPSULE else 0)])
        else:  # sphere and anything else: the bounding sphere
            half = np.full(3, model.geom_rbound[g])
        ext = np.abs(data.geom_xmat[g].reshape(3, 3)) @ half
        lo, hi = data.geom_xpos[g][:2] - ext[:2], data.geom_xpos[g][:2] + ext[:2]
        x0, y0 = max(int(np.floor(lo[0] + 1e-6)), 0), max(int(np.floor(lo[1] + 1e-6)), 0)
        x1, y1 = min(int(np.ceil(hi[0] - 1e-6)), n_x), min(int(np.ceil(hi[1] - 1e-6)), n_y)
        mask = np.zeros((n_y, n_x), bool)
        mask[y0:max(y1, y0 + 1), x0:max(x1, x0 + 1)] = True
        out[g] = mask.ravel()
    return out
