"""Top-down schematic pictures of a world with opencv (BGR uint8), for people to look at."""

from __future__ import annotations

import colorsys

import cv2
import numpy as np

from dan.worldgen.catalog import CATALOG
from dan.worldgen.world import HEADING_DXY, World

_WALL = (70, 70, 70)
_FLOOR = (235, 235, 235)
_BLOCKED = (205, 205, 225)   # free of walls but occupied for the robot box
_GOAL = (40, 170, 40)
_BELIEF = (230, 150, 60)
_PATH = (40, 40, 220)
_LEGEND_W = 190


def type_color(type_id: int) -> tuple[int, int, int]:
    """A distinct BGR colour per furniture type (golden-angle hues), independent of appearance."""
    h = (type_id * 0.618033988749895) % 1.0
    r, g, b = colorsys.hsv_to_rgb(h, 0.65 if type_id % 2 else 0.9, 0.9 if type_id % 3 else 0.7)
    return int(b * 255), int(g * 255), int(r * 255)


def abbreviation(name: str) -> str:
    words = name.split()
    return (words[0][:2] + words[1][0]).upper() if len(words) > 1 else name[:3].upper()


def draw_world(world: World, belief: np.ndarray | None = None, trajectory: np.ndarray | None = None,
               scale: int = 36, legend: bool = True) -> np.ndarray:
    """Walls, cells blocked for the robot, furniture footprints coloured and labelled by type,
    the goal, the initial-belief states (a tick per heading) and a trajectory of (x, y, θ).

    ``belief``: (4, n, n) or (S,) bool/float, states with mass are drawn. North is up.
    """
    n = world.walls.shape[0]
    H = n * scale
    img = np.full((H, H + (_LEGEND_W if legend else 0), 3), 255, np.uint8)

    def px(x: float, y: float) -> tuple[int, int]:  # world -> pixel (north up)
        return int(round(x * scale)), int(round((n - y) * scale))

    for y in range(n):
        for x in range(n):
            c = _WALL if world.walls[y, x] else (_BLOCKED if world.occupied[y, x] else _FLOOR)
            cv2.rectangle(img, px(x, y + 1), px(x + 1, y), c, -1)
    for i in range(n + 1):  # faint grid
        cv2.line(img, px(i, 0), px(i, n), (210, 210, 210), 1)
        cv2.line(img, px(0, i), px(n, i), (210, 210, 210), 1)
    gx, gy = world.goal
    cv2.rectangle(img, px(gx + 0.1, gy + 0.9), px(gx + 0.9, gy + 0.1), _GOAL, -1)
    cv2.putText(img, "G", px(gx + 0.3, gy + 0.25), cv2.FONT_HERSHEY_SIMPLEX, scale / 45, (255, 255, 255), 2)

    if belief is not None:
        b = np.asarray(belief).reshape(4, n, n) > 0
        for t, y, x in np.argwhere(b):
            cx, cy = x + 0.5, y + 0.5
            dx, dy = HEADING_DXY[t] * 0.32
            cv2.line(img, px(cx + dx * 0.3, cy + dy * 0.3), px(cx + dx, cy + dy), _BELIEF, max(1, scale // 14))

    for f in world.furniture:
        col = type_color(f.type_id)
        for x0, y0, x1, y1 in f.rects:
            cv2.rectangle(img, px(x0, y1), px(x1, y0), col, -1)
            cv2.rectangle(img, px(x0, y1), px(x1, y0), (30, 30, 30), 1)
        r = f.rects[np.argmax((f.rects[:, 2] - f.rects[:, 0]) * (f.rects[:, 3] - f.rects[:, 1]))]
        org = px(r[0] + 0.04, (r[1] + r[3]) / 2 - 0.12)
        cv2.putText(img, abbreviation(f.type), org, cv2.FONT_HERSHEY_SIMPLEX, scale / 110, (0, 0, 0), 1, cv2.LINE_AA)

    if trajectory is not None and len(trajectory):
        tr = np.asarray(trajectory).reshape(-1, 3)
        pts = [px(x + 0.5, y + 0.5) for x, y, _ in tr]
        for a, b_ in zip(pts[:-1], pts[1:]):
            cv2.line(img, a, b_, _PATH, max(2, scale // 12), cv2.LINE_AA)
        cv2.circle(img, pts[0], scale // 5, _PATH, -1)
        x, y, t = tr[-1]
        dx, dy = HEADING_DXY[int(t)] * 0.4
        cv2.arrowedLine(img, px(x + 0.5, y + 0.5), px(x + 0.5 + dx, y + 0.5 + dy), _PATH, 2, tipLength=0.5)

    if legend:
        _draw_legend(img, world, H)
    return img


def _draw_legend(img: np.ndarray, world: World, x0: int) -> None:
    present = sorted({f.type_id for f in world.furniture})
    y = 22
    cv2.putText(img, "furniture", (x0 + 10, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    for tid in present:
        y += 22
        cv2.rectangle(img, (x0 + 10, y - 12), (x0 + 26, y + 2), type_color(tid), -1)
        name = CATALOG[tid].name
        cv2.putText(img, f"{abbreviation(name)} {name}", (x0 + 32, y), cv2.FONT_HERSHEY_SIMPLEX, 0.42,
                    (0, 0, 0), 1, cv2.LINE_AA)
    for label, col in (("goal", _GOAL), ("wall", _WALL), ("blocked for robot", _BLOCKED),
                       ("initial belief", _BELIEF), ("trajectory", _PATH)):
        y += 22
        cv2.rectangle(img, (x0 + 10, y - 12), (x0 + 26, y + 2), col, -1)
        cv2.putText(img, label, (x0 + 32, y), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
