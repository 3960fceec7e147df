"""Contact sheets: the robot's views along a trajectory beside the top-down map, for people."""

from __future__ import annotations

import cv2
import numpy as np

from dan.errors import DanError
from dan.render.renderer import CameraRenderer, as_states
from dan.sim import NavPOMDP, state_index, state_xyt
from dan.worldgen import HEADING_DXY, HEADINGS, World

_PATH_RGB = (230, 40, 40)


def path_to_goal(world: World, start: tuple[int, int, int], max_len: int = 12) -> np.ndarray:
    """(k, 3) states of a shortest action sequence from ``start`` towards the goal, at most
    ``max_len`` states, ``start`` first: down ``NavPOMDP.goal_distance``, the first action (in
    action order) that gets one step closer (the lexicographically first shortest sequence)."""
    start_xyt = as_states(world, np.asarray([start]))[0]
    pomdp = NavPOMDP.from_world(world)
    dist = pomdp.goal_distance
    s = int(state_index(*start_xyt, pomdp.n))
    if dist[s] < 0:  # cannot happen in a generated world (free space is connected)
        raise DanError(f"the goal cannot be reached from state {tuple(start_xyt)}")
    path = [s]
    while dist[s] > 0 and len(path) < max_len:
        nxt = pomdp.next_state[s]
        s = int(nxt[np.argmax(dist[nxt] == dist[s] - 1)])
        path.append(s)
    return np.stack(state_xyt(np.asarray(path), pomdp.n), axis=1)


def _label(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.4) -> None:
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)


def contact_sheet(world: World, states, renderer: CameraRenderer | None = None, map_size: int = 380,
                  zoom: int = 2, cols: int = 3) -> np.ndarray:
    """RGB uint8 picture: the rendered top-down map with the trajectory (numbered poses, an arrow
    per heading), beside the robot's view of each state, numbered the same, ``zoom``-fold enlarged."""
    if not 1 <= zoom <= 8 or cols < 1:
        raise DanError("contact sheet zoom must be in 1..8 and cols >= 1")
    xyt = as_states(world, states)
    own = renderer is None
    r = CameraRenderer() if own else renderer
    try:
        r.set_world(world)
        views = r.render(xyt)
        top = r.top_down(map_size)
    finally:
        if own:
            r.close()
    n = world.walls.shape[0]
    top = np.ascontiguousarray(top)
    scale = map_size / n

    def px(x: float, y: float) -> tuple[int, int]:
        return int(round(x * scale)), int(round((n - y) * scale))

    # outline the walls: textured wall tops and floors can look alike from above
    walls = world.walls
    for y in range(n):
        for x in range(n):
            if not walls[y, x]:
                continue
            for dx, dy, a, b in ((1, 0, (x + 1, y), (x + 1, y + 1)), (-1, 0, (x, y), (x, y + 1)),
                                 (0, 1, (x, y + 1), (x + 1, y + 1)), (0, -1, (x, y), (x + 1, y))):
                if 0 <= x + dx < n and 0 <= y + dy < n and not walls[y + dy, x + dx]:
                    cv2.line(top, px(*a), px(*b), (20, 20, 20), 2)
    gx, gy = world.goal
    cv2.rectangle(top, px(gx + 0.15, gy + 0.85), px(gx + 0.85, gy + 0.15), (40, 200, 40), 2)
    _label(top, "G", px(gx + 0.3, gy + 0.3), 0.35)
    centres = [px(x + 0.5, y + 0.5) for x, y, _ in xyt]
    for a, b in zip(centres[:-1], centres[1:]):
        cv2.line(top, a, b, _PATH_RGB, 1, cv2.LINE_AA)
    for x, y, t in xyt:
        d = HEADING_DXY[t] * 0.38
        cv2.arrowedLine(top, px(x + 0.5, y + 0.5), px(x + 0.5 + d[0], y + 0.5 + d[1]), _PATH_RGB, 2,
                        cv2.LINE_AA, tipLength=0.45)
    for k, (x, y, _) in enumerate(xyt):
        _label(top, str(k), px(x + 0.05, y + 0.62), 0.3)
    vh, vw = views.shape[1] * zoom, views.shape[2] * zoom
    rows = -(-len(views) // cols)
    pad, strip = 4, 14  # the caption strip above each view
    cell_h = vh + strip + pad
    grid = np.full((max(map_size, rows * cell_h + pad), cols * (vw + pad) + pad, 3), 255, np.uint8)
    for k, v in enumerate(views):
        rr, cc = divmod(k, cols)
        y0, x0 = pad + rr * cell_h, pad + cc * (vw + pad)
        x, y, t = xyt[k]
        cv2.putText(grid, f"{k}: ({x}, {y}, {HEADINGS[t]})", (x0 + 1, y0 + 10), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    (0, 0, 0), 1, cv2.LINE_AA)
        grid[y0 + strip:y0 + strip + vh, x0:x0 + vw] = cv2.resize(v, (vw, vh), interpolation=cv2.INTER_NEAREST)
    h = max(map_size, grid.shape[0])
    left = np.full((h, map_size + pad, 3), 255, np.uint8)
    left[:map_size, :map_size] = top
    right = np.full((h, grid.shape[1], 3), 255, np.uint8)
    right[:grid.shape[0]] = grid
    return np.concatenate([left, right], axis=1)
