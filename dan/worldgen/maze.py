"""Maze walls on the odd-cell lattice, with loops knocked in."""

from __future__ import annotations

import numpy as np

from dan.worldgen.world import GRID


def carve_maze(rng: np.random.Generator, size: int = GRID, knockout: float = 0.3) -> np.ndarray:
    """(size, size) bool wall grid [y, x].

    Passages are the cells with both coordinates odd; a randomized depth-first search
    (recursive backtracker) opens the walls between them into a spanning tree, so every
    free cell is connected. Then a ``knockout`` fraction of the remaining interior walls that
    separate two passages is removed to make loops. The outer ring always stays.
    """
    if size < 5 or size % 2 == 0:
        raise ValueError(f"maze size must be odd and >= 5, got {size}")
    walls = np.ones((size, size), dtype=bool)
    n = (size - 1) // 2  # lattice cells per side
    seen = np.zeros((n, n), dtype=bool)
    start = (int(rng.integers(n)), int(rng.integers(n)))
    stack = [start]
    seen[start] = True
    walls[2 * start[0] + 1, 2 * start[1] + 1] = False
    steps = ((0, 1), (1, 0), (0, -1), (-1, 0))
    while stack:
        i, j = stack[-1]
        nbrs = [(i + di, j + dj) for di, dj in steps
                if 0 <= i + di < n and 0 <= j + dj < n and not seen[i + di, j + dj]]
        if not nbrs:
            stack.pop()
            continue
        ni, nj = nbrs[int(rng.integers(len(nbrs)))]
        seen[ni, nj] = True
        walls[2 * ni + 1, 2 * nj + 1] = False
        walls[i + ni + 1, j + nj + 1] = False  # the wall cell between the two passages
        stack.append((ni, nj))
    # Interior walls between two passages: exactly one coordinate even, not on the ring.
    yy, xx = np.mgrid[0:size, 0:size]
    between = walls & ((yy % 2) != (xx % 2)) & (yy > 0) & (xx > 0) & (yy < size - 1) & (xx < size - 1)
    candidates = np.flatnonzero(between)
    k = int(round(knockout * len(candidates)))
    if k:
        walls.flat[rng.choice(candidates, size=k, replace=False)] = False
    return walls
