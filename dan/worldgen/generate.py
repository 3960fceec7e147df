"""``generate_world``: maze, goal, furniture and appearance, a pure function of the seed."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from dan.errors import DanError
from dan.rng import Seed, make_rng
from dan.worldgen.catalog import CATALOG, rotated_rects
from dan.worldgen.maze import carve_maze
from dan.worldgen.world import GRID, HEADING_DXY, ROBOT_BOX, Appearance, Furniture, Picture, World

_EPS = 1e-9
_MARGIN = (1.0 - ROBOT_BOX) / 2  # free strip the robot box leaves at each side of its cell
_POKE = 0.08                      # how far (< _MARGIN) a piece may reach into a neighbour cell
_CLEARANCE = 0.02                 # minimum gap between two pieces


@dataclass(frozen=True)
class WorldConfig:
    """How worlds are drawn. Defaults are ours (the paper gives only the 19 x 19 size)."""

    size: int = GRID                       # cells per side (odd); the paper's is 19
    knockout: float = 0.3                  # fraction of interior maze walls removed to make loops
    furniture_min: int = 5                 # pieces attempted per world, drawn uniformly in [min, max]
    furniture_max: int = 10
    placement_tries: int = 40              # rejected placements before a piece is skipped
    pictures_min: int = 4                  # pictures on walls, uniformly in [min, max]
    pictures_max: int = 10

    def validate(self) -> None:
        if self.size < 5 or self.size % 2 == 0:
            raise DanError(f"world size must be odd and >= 5, got {self.size}")
        if not 0.0 <= self.knockout <= 1.0:
            raise DanError(f"knockout must be in [0, 1], got {self.knockout}")
        for lo, hi, what in ((self.furniture_min, self.furniture_max, "furniture"),
                             (self.pictures_min, self.pictures_max, "pictures")):
            if lo < 0 or hi < lo:
                raise DanError(f"{what} count range must satisfy 0 <= min <= max, got [{lo}, {hi}]")
        if self.placement_tries < 1:
            raise DanError(f"placement_tries must be >= 1, got {self.placement_tries}")


def generate_world(seed: Seed, config: WorldConfig = WorldConfig()) -> World:
    """The world of ``seed`` (an int or a sequence of ints); same seed, same world."""
    config.validate()
    rng = make_rng(seed)
    walls = carve_maze(rng, config.size, config.knockout)
    free_cells = np.argwhere(~walls)                    # (n, 2) as (y, x)
    gy, gx = free_cells[int(rng.integers(len(free_cells)))]
    goal = (int(gx), int(gy))
    furniture, occupied = _place_furniture(rng, walls, goal, config)
    appearance = _sample_appearance(rng, walls, config)
    seed_t = (int(seed),) if isinstance(seed, (int, np.integer)) else tuple(int(s) for s in seed)
    return World(seed=seed_t, walls=walls, occupied=occupied, furniture=tuple(furniture),
                 goal=goal, appearance=appearance, config=dataclasses.asdict(config))


def occupied_cells(rects: np.ndarray, size: int) -> np.ndarray:
    """(m, 2) cells (x, y) whose centred robot box overlaps any of ``rects`` (k, 4)."""
    cells = set()
    for x0, y0, x1, y1 in rects:
        xs = range(max(0, int(np.floor(x0 - 1 + _MARGIN))), min(size, int(np.ceil(x1 - _MARGIN)) + 1))
        ys = range(max(0, int(np.floor(y0 - 1 + _MARGIN))), min(size, int(np.ceil(y1 - _MARGIN)) + 1))
        for cx in xs:
            if not (cx + _MARGIN < x1 - _EPS and cx + 1 - _MARGIN > x0 + _EPS):
                continue
            for cy in ys:
                if cy + _MARGIN < y1 - _EPS and cy + 1 - _MARGIN > y0 + _EPS:
                    cells.add((cx, cy))
    return np.array(sorted(cells), dtype=np.int64).reshape(-1, 2)


def touched_cells(rects: np.ndarray) -> set[tuple[int, int]]:
    """Cells (x, y) whose open square intersects any rectangle's interior."""
    out = set()
    for x0, y0, x1, y1 in rects:
        for cx in range(int(np.floor(x0 + _EPS)), int(np.ceil(x1 - _EPS))):
            for cy in range(int(np.floor(y0 + _EPS)), int(np.ceil(y1 - _EPS))):
                out.add((cx, cy))
    return out


def _overlaps(a: np.ndarray, b: np.ndarray, gap: float) -> bool:
    """Any rectangle of a within ``gap`` of any of b."""
    return bool(np.any((a[:, None, 0] < b[None, :, 2] + gap) & (a[:, None, 2] > b[None, :, 0] - gap)
                       & (a[:, None, 1] < b[None, :, 3] + gap) & (a[:, None, 3] > b[None, :, 1] - gap)))


def is_connected(free: np.ndarray) -> bool:
    """All True cells form one 4-connected component."""
    n, _ = cv2.connectedComponents(free.astype(np.uint8), connectivity=4)
    return n == 2  # background + one component


def _place_furniture(rng: np.random.Generator, walls: np.ndarray, goal: tuple[int, int],
                     config: WorldConfig) -> tuple[list[Furniture], np.ndarray]:
    size = config.size
    occupied = walls.copy()
    placed: list[Furniture] = []
    placed_rects = np.zeros((0, 4))
    n_pieces = int(rng.integers(config.furniture_min, config.furniture_max + 1))
    for _ in range(n_pieces):
        for _try in range(config.placement_tries):
            type_id = int(rng.integers(len(CATALOG)))
            ftype = CATALOG[type_id]
            rotation = int(rng.integers(4))
            local = rotated_rects(ftype, rotation)
            w, h = local[:, 2].max(), local[:, 3].max()
            free_now = np.argwhere(~occupied)
            ay, ax = free_now[int(rng.integers(len(free_now)))]
            ox = rng.uniform(-_POKE, np.ceil(w) - w + _POKE)
            oy = rng.uniform(-_POKE, np.ceil(h) - h + _POKE)
            rects = local + np.array([ax + ox, ay + oy, ax + ox, ay + oy])
            if rects[:, :2].min() < 1 or rects[:, 2].max() > size - 1 or rects[:, 3].max() > size - 1:
                continue
            touched = touched_cells(rects)
            if goal in touched or any(walls[cy, cx] for cx, cy in touched):
                continue
            if len(placed_rects) and _overlaps(rects, placed_rects, _CLEARANCE):
                continue
            cells = occupied_cells(rects, size)
            if len(cells) == 0 or not (~occupied[cells[:, 1], cells[:, 0]]).any():
                continue  # a piece must block at least one cell nothing else blocks yet
            trial = occupied.copy()
            trial[cells[:, 1], cells[:, 0]] = True
            if not is_connected(~trial):
                continue
            lo, hi = np.asarray(ftype.color_lo), np.asarray(ftype.color_hi)
            placed.append(Furniture(
                type=ftype.name, type_id=type_id, rects=rects, height=float(rng.uniform(*ftype.height)),
                color=lo + (hi - lo) * rng.random(3), rotation=rotation, cells=cells))
            placed_rects = np.concatenate([placed_rects, rects])
            occupied = trial
            break
    return placed, occupied


_TEXTURES = ("checker", "gradient", "flat")


def _sample_appearance(rng: np.random.Generator, walls: np.ndarray, config: WorldConfig) -> Appearance:
    size = walls.shape[0]
    # Wall faces that look onto a non-wall cell: (x, y, side).
    faces = []
    for d, (dx, dy) in enumerate(HEADING_DXY):
        ys, xs = np.nonzero(walls)
        nx, ny = xs + dx, ys + dy
        ok = (nx >= 0) & (nx < size) & (ny >= 0) & (ny < size)
        ok[ok] = ~walls[ny[ok], nx[ok]]
        faces += [(int(x), int(y), d) for x, y in zip(xs[ok], ys[ok])]
    n_pics = min(len(faces), int(rng.integers(config.pictures_min, config.pictures_max + 1)))
    pictures = []
    for i in rng.choice(len(faces), size=n_pics, replace=False):
        x, y, side = faces[int(i)]
        w, h = rng.uniform(0.3, 0.7), rng.uniform(0.25, 0.5)
        pictures.append(Picture(cell=(x, y), side=side, offset=float(rng.uniform(0.35, 0.65)),
                                z=float(rng.uniform(0.45, 0.7)), size=(float(w), float(h)),
                                rgb1=rng.random(3), rgb2=rng.random(3),
                                pattern=_TEXTURES[int(rng.integers(3))]))
    elev, azim = rng.uniform(np.pi / 5, np.pi / 2.2), rng.uniform(0, 2 * np.pi)
    light_dir = -np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    tint = rng.uniform(0.85, 1.0, 3)
    return Appearance(
        wall_texture=_TEXTURES[int(rng.integers(3))], wall_rgb1=rng.uniform(0.3, 0.95, 3),
        wall_rgb2=rng.uniform(0.2, 0.9, 3), wall_height=float(rng.uniform(1.0, 1.3)),
        floor_texture=_TEXTURES[int(rng.integers(3))], floor_rgb1=rng.uniform(0.1, 0.7, 3),
        floor_rgb2=rng.uniform(0.1, 0.7, 3), floor_repeat=float(rng.choice([0.5, 1.0, 2.0])),
        pictures=tuple(pictures), light_dir=light_dir,
        light_diffuse=tint * rng.uniform(0.5, 0.9), light_ambient=tint * rng.uniform(0.2, 0.4),
        headlight=float(rng.uniform(0.1, 0.3)))
