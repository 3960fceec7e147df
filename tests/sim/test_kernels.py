"""The local kernel tensors against the world's geometry (not only against NavPOMDP's tables)."""

import numpy as np
import pytest

from dan.sim import R_COLLISION, R_GOAL, R_STEP, NavPOMDP
from dan.sim.kernels import terminal_map, true_kernels, true_reward_map
from dan.worldgen import HEADING_DXY, ROBOT_BOX, world_for

WORLDS = [("train", 0), ("train", 7), ("val", 3), ("test500", 11)]


def _box_occupancy(world) -> np.ndarray:
    """(n, n) bool by brute force: the robot box centred in the cell meets a wall square or a footprint."""
    n = world.walls.shape[0]
    m = (1 - ROBOT_BOX) / 2
    occ = world.walls.copy()
    for f in world.furniture:
        for x0, y0, x1, y1 in f.rects:
            for cy in range(n):
                for cx in range(n):
                    if x0 < cx + 1 - m and x1 > cx + m and y0 < cy + 1 - m and y1 > cy + m:
                        occ[cy, cx] = True
    return occ


@pytest.fixture(scope="module", params=WORLDS, ids=lambda w: f"{w[0]}{w[1]}")
def case(request):
    world = world_for(*request.param)
    return world, NavPOMDP.from_world(world), _box_occupancy(world)


def _destination(K):
    """(a, θ, y, x) -> the one successor (θ', y', x') each kernel puts its mass on."""
    A, _, n, _ = K.shape[:4]
    flat = K.reshape(A, 4, n, n, 36)
    assert np.all((flat == 0) | (flat == 1)) and np.all(flat.sum(-1) == 1)
    t2, dy, dx = np.unravel_index(flat.argmax(-1), (4, 3, 3))
    th, y, x = np.meshgrid(np.arange(4), np.arange(n), np.arange(n), indexing="ij")
    return t2, y + dy - 1, x + dx - 1


def test_kernels_move_the_robot_as_the_geometry_says(case):
    world, pomdp, occ = case
    assert any(len(f.cells) for f in world.furniture), "pick worlds with furniture"
    K = true_kernels(pomdp)
    assert K.shape == (4, 4, 19, 19, 4, 3, 3) and K.dtype == np.float64
    t2, y2, x2 = _destination(K)
    n = 19
    gx, gy = world.goal
    for th in range(4):
        for y in range(n):
            for x in range(n):
                frozen = occ[y, x] or (x, y) == (gx, gy)
                dx, dy = HEADING_DXY[th]
                fx, fy = x + dx, y + dy
                blocked = not (0 <= fx < n and 0 <= fy < n) or occ[fy, fx]
                want = {0: (th, y, x) if frozen or blocked else (th, fy, fx),
                        1: (th if frozen else (th + 1) % 4, y, x),
                        2: (th if frozen else (th + 3) % 4, y, x),
                        3: (th, y, x)}
                for a, w in want.items():
                    assert (t2[a, th, y, x], y2[a, th, y, x], x2[a, th, y, x]) == w, (a, th, x, y)


def test_kernels_reproduce_next_state(case):
    _, pomdp, _ = case
    t2, y2, x2 = _destination(true_kernels(pomdp))
    s2 = (t2 * 19 + y2) * 19 + x2                      # (A, 4, n, n) -> flat successor
    assert np.array_equal(s2.reshape(4, -1).T, pomdp.next_state)


def test_reward_map_from_geometry(case):
    world, pomdp, occ = case
    R = true_reward_map(pomdp)
    t2, y2, x2 = _destination(true_kernels(pomdp))
    gx, gy = world.goal
    th, y, x = np.meshgrid(np.arange(4), np.arange(19), np.arange(19), indexing="ij")
    frozen = occ[y, x] | ((x == gx) & (y == gy))
    moved = (y2[0] != y) | (x2[0] != x)
    want = np.full(R.shape, R_STEP)
    want[0][~moved] = R_COLLISION                        # a forward move that stays put collided
    want[0][moved & (x2[0] == gx) & (y2[0] == gy)] = R_GOAL
    want[:, frozen] = 0.0
    assert np.array_equal(R, want)
    assert np.array_equal(R.reshape(4, -1).T, pomdp.reward)


def test_terminal_map(case):
    world, pomdp, occ = case
    gx, gy = world.goal
    want = np.zeros((4, 19, 19), bool)
    want[:, gy, gx] = True
    assert np.array_equal(terminal_map(pomdp), want)
    assert np.array_equal(terminal_map(pomdp, include_invalid=True), want | occ[None])
