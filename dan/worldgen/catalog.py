"""The furniture catalogue: 23 household types, each a footprint of a few rectangles.

Footprints are in cell units in a local frame whose bounding box starts at (0, 0); the
placer rotates them by quarter turns and shifts them by a random fractional offset, so a
piece may fill only part of a cell, span two cells, or poke a little into a neighbour
without blocking it (the robot box leaves a 0.1 margin at each side of a cell).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np


@dataclass(frozen=True)
class FurnitureType:
    name: str
    rects: tuple[tuple[float, float, float, float], ...]  # (x0, y0, x1, y1), local frame
    height: tuple[float, float]                          # metres, sampled uniformly
    color_lo: tuple[float, float, float]                 # RGB range, sampled per channel
    color_hi: tuple[float, float, float]

    @property
    def extent(self) -> tuple[float, float]:
        r = np.asarray(self.rects)
        return float(r[:, 2].max()), float(r[:, 3].max())


_WOOD = ((0.35, 0.2, 0.08), (0.75, 0.5, 0.3))
_FABRIC = ((0.1, 0.1, 0.1), (0.9, 0.9, 0.9))
_WHITE = ((0.8, 0.8, 0.8), (1.0, 1.0, 1.0))
_DARK = ((0.05, 0.05, 0.05), (0.3, 0.3, 0.3))

CATALOG: tuple[FurnitureType, ...] = (
    FurnitureType("chair", ((0, 0, 0.5, 0.5),), (0.8, 1.0), *_WOOD),
    FurnitureType("table", ((0, 0, 0.8, 0.8),), (0.7, 0.8), *_WOOD),
    FurnitureType("bed", ((0, 0, 0.9, 1.8),), (0.5, 0.7), *_FABRIC),
    FurnitureType("sofa", ((0, 0, 1.6, 0.7),), (0.7, 0.9), *_FABRIC),
    FurnitureType("desk", ((0, 0, 1.2, 0.6), (0, 0.6, 0.5, 1.2)), (0.72, 0.78), *_WOOD),  # L-shaped
    FurnitureType("bookshelf", ((0, 0, 0.9, 0.35),), (1.6, 2.0), *_WOOD),
    FurnitureType("wardrobe", ((0, 0, 0.9, 0.6),), (1.8, 2.1), *_WOOD),
    FurnitureType("armchair", ((0, 0, 0.75, 0.75),), (0.8, 1.0), *_FABRIC),
    FurnitureType("stool", ((0, 0, 0.35, 0.35),), (0.45, 0.65), *_WOOD),
    FurnitureType("bench", ((0, 0, 1.3, 0.4),), (0.4, 0.5), *_WOOD),
    FurnitureType("cabinet", ((0, 0, 0.6, 0.5),), (0.9, 1.2), *_WOOD),
    FurnitureType("dresser", ((0, 0, 0.9, 0.5),), (0.8, 1.1), *_WOOD),
    FurnitureType("nightstand", ((0, 0, 0.45, 0.4),), (0.5, 0.6), *_WOOD),
    FurnitureType("tv stand", ((0, 0, 1.1, 0.4),), (0.45, 0.6), *_DARK),
    FurnitureType("plant", ((0, 0, 0.4, 0.4),), (0.8, 1.5), (0.1, 0.35, 0.05), (0.3, 0.7, 0.25)),
    FurnitureType("lamp", ((0, 0, 0.35, 0.35),), (1.4, 1.8), *_WHITE),
    FurnitureType("piano", ((0, 0, 1.5, 0.6), (0.5, 0.6, 1.0, 0.9)), (1.1, 1.3), *_DARK),  # + bench
    FurnitureType("fridge", ((0, 0, 0.7, 0.7),), (1.7, 1.9), *_WHITE),
    FurnitureType("washing machine", ((0, 0, 0.6, 0.6),), (0.85, 0.9), *_WHITE),
    FurnitureType("bathtub", ((0, 0, 1.7, 0.75),), (0.5, 0.6), *_WHITE),
    FurnitureType("toilet", ((0, 0, 0.4, 0.2), (0.05, 0.2, 0.35, 0.65)), (0.4, 0.8), *_WHITE),  # tank, bowl
    FurnitureType("coffee table", ((0, 0, 0.9, 0.5),), (0.4, 0.45), *_WOOD),
    FurnitureType("dining table", ((0.3, 0, 1.5, 0.8), (0, 0.2, 0.3, 0.6), (1.5, 0.2, 1.8, 0.6)), (0.72, 0.78), *_WOOD),  # + 2 chairs
)
TYPE_NAMES: tuple[str, ...] = tuple(t.name for t in CATALOG)
assert len(CATALOG) == 23 and len(set(TYPE_NAMES)) == 23


@lru_cache(maxsize=None)  # 23 types x 4 turns; placement asks thousands of times per second
def rotated_rects(ftype: FurnitureType, quarter_turns: int) -> np.ndarray:
    """The footprint rotated by 90° * quarter_turns about the origin, shifted back to start at 0.

    The result is cached and read-only: copy before modifying in place.
    """
    r = np.asarray(ftype.rects, dtype=np.float64)
    corners = np.stack([r[:, [0, 1]], r[:, [2, 3]]], axis=1)  # (k, 2, 2)
    for _ in range(quarter_turns % 4):
        corners = np.stack([-corners[..., 1], corners[..., 0]], axis=-1)  # (x, y) -> (-y, x)
    lo, hi = corners.min(axis=1), corners.max(axis=1)
    out = np.concatenate([lo, hi], axis=1)
    out[:, [0, 2]] -= out[:, 0].min()
    out[:, [1, 3]] -= out[:, 1].min()
    out.flags.writeable = False
    return out
