"""The plain-numpy description of one environment, and the only grid <-> world converters.

Conventions (used everywhere in dan):
- A grid array is indexed ``[y, x]``; x grows east, y grows north. Cell (x, y) covers the
  square [x, x+1] x [y, y+1] in world units (metres, ``CELL_SIZE`` = 1).
- Headings: 0 = E (+x), 1 = N (+y), 2 = W (-x), 3 = S (-y); turning left adds 1 (mod 4).
- Furniture rectangles are ``(x0, y0, x1, y1)`` in world units, axis-aligned.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

GRID = 19
CELL_SIZE = 1.0
ROBOT_BOX = 0.8  # side of the robot's square bounding box, in cells (paper)
HEADINGS = ("E", "N", "W", "S")
# Unit step of each heading, as (dx, dy).
HEADING_DXY = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=np.int64)


def cell_to_xy(x: float, y: float) -> tuple[float, float]:
    """World coordinates of the centre of cell (x, y)."""
    return ((x + 0.5) * CELL_SIZE, (y + 0.5) * CELL_SIZE)


def xy_to_cell(px: float, py: float) -> tuple[int, int]:
    """The cell (x, y) containing world point (px, py)."""
    return (int(np.floor(px / CELL_SIZE)), int(np.floor(py / CELL_SIZE)))


@dataclass(frozen=True, eq=False)
class Furniture:
    """One placed piece: its catalogue type and its footprint in world units."""

    type: str                 # catalogue name, e.g. "dining table"
    type_id: int              # index into CATALOG
    rects: np.ndarray         # (k, 4) float64 rectangles (x0, y0, x1, y1)
    height: float             # metres
    color: np.ndarray         # (3,) float RGB in [0, 1]
    rotation: int             # quarter turns applied to the catalogue footprint
    cells: np.ndarray         # (m, 2) int cells (x, y) this piece makes occupied


@dataclass(frozen=True, eq=False)
class Picture:
    """A picture hung on the face of a wall cell that looks onto a free cell."""

    cell: tuple[int, int]     # the wall cell (x, y)
    side: int                 # heading of the face's outward normal (0..3)
    offset: float             # centre along the face, in [0, 1] of its length
    z: float                  # centre height, metres
    size: tuple[float, float]  # (width, height), metres
    rgb1: np.ndarray          # (3,) two colours of its procedural pattern
    rgb2: np.ndarray
    pattern: str              # "checker" | "gradient" | "flat"


@dataclass(frozen=True, eq=False)
class Appearance:
    """Everything visual that is not geometry; a pure function of the world's seed."""

    wall_texture: str         # MuJoCo builtin texture: "checker" | "gradient" | "flat"
    wall_rgb1: np.ndarray
    wall_rgb2: np.ndarray
    wall_height: float
    floor_texture: str
    floor_rgb1: np.ndarray
    floor_rgb2: np.ndarray
    floor_repeat: float       # texture repeats per cell
    pictures: tuple[Picture, ...]
    light_dir: np.ndarray     # (3,) unit vector, pointing from the light into the scene
    light_diffuse: np.ndarray  # (3,)
    light_ambient: np.ndarray  # (3,)
    headlight: float          # intensity of the camera headlight


@dataclass(frozen=True, eq=False)
class World:
    """One environment. ``occupied`` is the full map, ``walls`` the walls-only map."""

    seed: tuple[int, ...]     # SeedSequence entropy it was generated from
    walls: np.ndarray         # (19, 19) bool, [y, x]
    occupied: np.ndarray      # (19, 19) bool: the 0.8 x 0.8 robot box would hit something
    furniture: tuple[Furniture, ...]
    goal: tuple[int, int]     # goal cell (x, y)
    appearance: Appearance
    config: dict = field(default_factory=dict)  # the WorldConfig it came from, as a dict

    @property
    def free(self) -> np.ndarray:
        """(19, 19) bool: cells the robot can stand in."""
        return ~self.occupied

    def fingerprint(self) -> str:
        """A short hash of the geometry, for equality checks and logs."""
        import hashlib

        h = hashlib.sha256()
        h.update(self.walls.tobytes())
        h.update(self.occupied.tobytes())
        h.update(np.asarray(self.goal, np.int64).tobytes())
        for f in self.furniture:
            h.update(f.type.encode())
            h.update(np.round(f.rects, 9).tobytes())
        return h.hexdigest()[:16]
