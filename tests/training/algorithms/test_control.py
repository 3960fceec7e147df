"""SM local control and the VI-repl map edit, on real worlds."""

import numpy as np
import torch

from dan.sim import FORWARD, LEFT, RIGHT, STAY, NavPOMDP, front_cells, state_xyt
from dan.sim.kernels import terminal_map, true_kernels, true_reward_map
from dan.training.algorithms.control import mark_obstacle, obstacle_cell, sm_controller
from dan.training.algorithms.planner import value_iteration

N = 19


def test_sm_rules():
    q = torch.tensor([[5.0, 1.0, 2.0, 0.0],     # forward best, blocked -> the better turn (right)
                      [5.0, 2.0, 2.0, 0.0],     # blocked, tied turns -> left
                      [5.0, 1.0, 2.0, 0.0],     # forward best, free -> forward
                      [0.0, 3.0, 1.0, 0.0],     # left after right, front free -> forward
                      [0.0, 3.0, 1.0, 0.0],     # left after right, front blocked -> left stands
                      [0.0, 1.0, 3.0, 0.0],     # right after left, free -> forward
                      [0.0, 1.0, 3.0, 0.0],     # right after right -> right
                      [0.0, 1.0, 0.0, 3.0]])    # stay is best -> stay
    blocked = torch.tensor([True, True, False, False, True, False, False, True])
    last = torch.tensor([-1, -1, FORWARD, RIGHT, RIGHT, LEFT, RIGHT, -1])
    a, v = sm_controller(q, blocked, last)
    assert a.tolist() == [RIGHT, LEFT, FORWARD, FORWARD, LEFT, FORWARD, RIGHT, STAY]
    assert torch.equal(v.argmax(1), a) and torch.equal(v.sum(1), torch.ones(8))


def test_sm_never_collides_on_the_true_front_bit(cases):
    """With Q planned on a map that misses furniture, SM reading the true all-obstacles bit
    never moves forward into an occupied cell, and acts as the planner wherever that is free."""
    c = cases[0]
    p = c.pomdp
    walls_only = NavPOMDP.from_maps(c.world.walls, c.world.walls, c.world.goal)
    R = torch.from_numpy(true_reward_map(walls_only))[None]
    K = torch.from_numpy(true_kernels(walls_only))[None]
    Q = value_iteration(R, K, torch.from_numpy(terminal_map(walls_only))[None], 120)[0]
    s = torch.from_numpy(np.flatnonzero(p.start_states))
    q = Q.flatten(1).T[s]                                       # (M, A) planner values at each state
    front = torch.from_numpy(p.bits_all[s.numpy(), 1].astype(bool))
    a, _ = sm_controller(q, front, torch.full((len(s),), -1))
    assert not torch.any(front & (a == FORWARD))
    assert torch.any(front & (q.argmax(1) == FORWARD))          # the planner alone would have collided
    assert torch.equal(a[~front], q.argmax(1)[~front])


def test_obstacle_cell_is_the_front_cell_of_the_most_likely_state(cases):
    c = cases[1]
    g = torch.Generator().manual_seed(0)
    b = torch.rand(6, 4, N, N, generator=g)
    cell = obstacle_cell(b)
    for i in range(6):
        x, y, th = state_xyt(int(b[i].flatten().argmax()))
        assert tuple(cell[i].tolist()) == tuple(front_cells(x, y, th)[1])


def test_mark_obstacle_writes_the_cell_and_replanning_routes_around_it(cases):
    """The VI-repl edit: a furniture cell missing from the walls-only map, written in at the
    front cell of the most likely state, makes Q from the edited map equal Q from the map
    with that obstacle, and the planner stops driving into it."""
    c = cases[0]
    world = c.world
    furn = np.argwhere(world.occupied & ~world.walls)            # (y, x) cells only furniture occupies
    fy, fx = (int(v) for v in furn[0])
    # A free cell next to it, facing it.
    for th, (dx, dy) in enumerate([(1, 0), (0, 1), (-1, 0), (0, -1)]):
        x, y = fx - dx, fy - dy
        if not world.occupied[y, x]:
            break
    b = torch.zeros(2, 4, N, N)
    b[:, th, y, x] = 1.0
    walls = torch.from_numpy(world.walls).float().expand(2, N, N)
    edited = mark_obstacle(walls, obstacle_cell(b), torch.tensor([True, False]))
    assert edited[0, fy, fx] == 1 and walls[0, fy, fx] == 0 and torch.equal(edited[1], walls[1])
    assert torch.equal(edited[0].ne(walls[0]).nonzero(), torch.tensor([[fy, fx]]))
    # Off-grid cells are ignored.
    b2 = torch.zeros(1, 4, N, N)
    b2[0, 2, 5, 0] = 1.0                                          # facing west from x = 0
    assert torch.equal(mark_obstacle(walls[:1], obstacle_cell(b2), torch.tensor([True])), walls[:1])

    def plan(occ):
        pm = NavPOMDP.from_maps(occ, world.walls, world.goal)
        return value_iteration(torch.from_numpy(true_reward_map(pm))[None], torch.from_numpy(true_kernels(pm))[None],
                               torch.from_numpy(terminal_map(pm))[None], 120)[0]
    Q_edit = plan(edited[0].numpy().astype(bool))
    s = th * N * N + y * N + x
    assert Q_edit.flatten(1)[FORWARD, s] < Q_edit.flatten(1)[:, s].max()   # forward now collides
    with_it = world.walls.copy()
    with_it[fy, fx] = True
    torch.testing.assert_close(Q_edit, plan(with_it))
