import numpy as np
import pytest

from dan.rng import make_rng
from dan.sim import (FORWARD, LEFT, N_ACTIONS, R_COLLISION, R_GOAL, R_STEP, RIGHT, STAY, NavPOMDP, pack_bits,
                     state_index, state_xyt)
from dan.sim.pomdp import step_all_actions
from dan.worldgen import world_for


@pytest.fixture(scope="module")
def worlds():
    return [world_for("train", i) for i in range(20)]


@pytest.fixture(scope="module")
def pomdps(worlds):
    return [NavPOMDP.from_world(w) for w in worlds]


def test_state_count_and_indexing(pomdps):
    p = pomdps[0]
    assert p.n_states == 1444 == 19 * 19 * 4
    s = np.arange(1444)
    assert np.array_equal(state_index(*state_xyt(s)), s)
    assert state_index(3, 5, 2) == 2 * 361 + 5 * 19 + 3


def _box_hits(world, cx, cy):
    """Brute force: does the 0.8 x 0.8 box centred in cell (cx, cy) meet a wall square or a footprint?"""
    n = world.walls.shape[0]
    if not (0 <= cx < n and 0 <= cy < n):
        return True
    bx0, by0, bx1, by1 = cx + 0.1, cy + 0.1, cx + 0.9, cy + 0.9
    for wy, wx in np.argwhere(world.walls):
        if wx < bx1 and wx + 1 > bx0 and wy < by1 and wy + 1 > by0:
            return True
    return any(x0 < bx1 and x1 > bx0 and y0 < by1 and y1 > by0 for f in world.furniture for x0, y0, x1, y1 in f.rects)


def test_bits_equal_geometric_check(worlds, pomdps):
    for w, p in list(zip(worlds, pomdps))[:3]:
        rng = make_rng(0)
        for s in rng.choice(np.flatnonzero(p.valid), 60, replace=False):
            x, y, t = (int(v) for v in state_xyt(s))
            ang = t * np.pi / 2
            fwd = np.array([np.cos(ang), np.sin(ang)]).round().astype(int)
            left = np.array([np.cos(ang + np.pi / 2), np.sin(ang + np.pi / 2)]).round().astype(int)
            expect = []
            for lat in (1, 0, -1):  # front-left, front, front-right
                cx, cy = np.array([x, y]) + fwd + lat * left
                expect.append(_box_hits(w, cx, cy))
            assert list(p.bits_all[s]) == [int(e) for e in expect], (w.seed, x, y, t)
            walls_expect = [bool(w.walls[cy, cx]) for cx, cy in
                            (np.array([x, y]) + fwd + lat * left for lat in (1, 0, -1))]
            assert list(p.bits_walls[s]) == [int(e) for e in walls_expect]
    assert pack_bits(np.array([1, 0, 1])) == 5


def test_forward_into_obstacle_collides_and_stays(pomdps):
    for p in pomdps:
        s = np.flatnonzero(p.start_states)
        x, y, t = state_xyt(s)
        front_blocked = p.bits_all[s, 1] == 1
        assert np.array_equal(p.collision[s, FORWARD], front_blocked)
        assert np.array_equal(p.next_state[s[front_blocked], FORWARD], s[front_blocked])
        assert (p.reward[s[front_blocked], FORWARD] == R_COLLISION).all()
        moved = p.next_state[s[~front_blocked], FORWARD]
        mx, my, mt = state_xyt(moved)
        assert (np.abs(mx - x[~front_blocked]) + np.abs(my - y[~front_blocked]) == 1).all()
        assert p.valid[moved].all() and (mt == t[~front_blocked]).all()


def test_turns_never_collide(pomdps):
    for p in pomdps:
        assert not p.collision[:, [LEFT, RIGHT, STAY]].any()
        s = np.flatnonzero(p.start_states)
        x, y, t = state_xyt(s)
        assert np.array_equal(p.next_state[s, LEFT], state_index(x, y, (t + 1) % 4))
        assert np.array_equal(p.next_state[s, RIGHT], state_index(x, y, (t + 3) % 4))
        assert np.array_equal(p.next_state[s, STAY], s)


def test_reward_table(pomdps):
    for p in pomdps:
        live = p.start_states
        assert set(np.unique(p.reward[live])) <= {R_GOAL, R_COLLISION, R_STEP}
        into_goal = p.is_goal[p.next_state] & live[:, None]
        assert np.array_equal(p.reward[live] == R_GOAL, into_goal[live])
        assert into_goal.any()
        assert (p.reward[p.is_goal] == 0).all() and (p.next_state[p.is_goal] == np.flatnonzero(p.is_goal)[:, None]).all()
        assert (p.reward[live, STAY] == R_STEP).all()


def test_every_action_at_states_of_many_worlds_is_each_world_s_table_row(worlds, pomdps):
    rng = make_rng(3)
    k = 40
    occ = np.concatenate([np.repeat(w.occupied[None], k, 0) for w in worlds])
    goal = np.concatenate([np.repeat(np.array(w.goal)[None], k, 0) for w in worlds])
    # every world's goal state and a wall-facing start state among random ones (stepped, frozen, blocked)
    states = np.concatenate([np.r_[np.flatnonzero(p.is_goal)[0], np.flatnonzero(p.collision[:, FORWARD] & p.valid)[0],
                                   rng.integers(0, p.n_states, k - 2)] for p in pomdps])
    nxt, collision, reward = step_all_actions(occ, goal, states)
    rows = np.arange(len(states)) // k
    for name, got in (("next_state", nxt), ("collision", collision), ("reward", reward)):
        want = np.stack([getattr(pomdps[r], name)[s] for r, s in zip(rows, states)])
        assert np.array_equal(got, want), name
    assert collision.any() and (reward == R_GOAL).any()
    with pytest.raises(ValueError, match="need"):
        step_all_actions(occ[0], goal[:1], states[:1])


def test_dense_and_sparse_tables(pomdps):
    p = pomdps[0]
    T = p.transition_dense()
    assert T.shape == (N_ACTIONS, 1444, 1444) and np.allclose(T.sum(-1), 1)
    a, s, s2, prob = p.transition_sparse()
    assert np.array_equal(np.argwhere(T > 0), np.stack([a, s, s2], 1)[np.lexsort((s2, s, a))])
    Z = p.observation_dense("walls")
    assert Z.shape == (1444, 8) and np.array_equal(Z.argmax(1), p.obs("walls"))
    assert np.array_equal(p.reward_dense(), p.reward)


def _bfs_distance(p: NavPOMDP, s: int) -> int:
    """Plain forward BFS from s to the goal (the oracle for goal_distance)."""
    seen, frontier, d = {s}, [s], 0
    while frontier:
        if any(p.is_goal[u] for u in frontier):
            return d
        nxt = {int(v) for u in frontier for v in p.next_state[u]} - seen
        seen |= nxt
        frontier, d = list(nxt), d + 1
    return -1


def test_goal_distance_is_the_shortest_path(pomdps):
    for p in pomdps[:3]:
        d = p.goal_distance
        for s in range(0, p.n_states, 11):
            assert d[s] == _bfs_distance(p, s), s
        assert (d[p.is_goal] == 0).all() and (d[~p.valid] == -1).all() and (d[p.start_states] > 0).all()


def test_domain_constants_are_defined_once():
    """−0.1, −10, +20, 0.99, the heading letters, the 238-step limit and the grid's size (19, 361
    cells, 1444 states) live in dan.sim / dan.worldgen only: the learning half imports them too."""
    import ast
    from pathlib import Path

    dan = Path(__file__).resolve().parents[2] / "dan"
    homes = {"dan/sim/pomdp.py", "dan/worldgen/world.py"}
    found = []
    for path in dan.rglob("*.py"):
        rel = str(path.relative_to(dan.parent))
        if rel in homes:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub) and isinstance(node.operand, ast.Constant):
                if node.operand.value in (0.1, 10, 10.0):
                    found.append(f"{rel}:{node.lineno}")
            elif isinstance(node, ast.Constant) and (node.value in (0.99, "ENWS") and not isinstance(node.value, bool)):
                found.append(f"{rel}:{node.lineno}")
            elif isinstance(node, ast.Constant) and type(node.value) is int and node.value in (19, 238, 361, 1444):
                found.append(f"{rel}:{node.lineno}")
    assert found == []


def test_no_module_redefines_a_domain_constant():
    """dan.sim's and dan.worldgen's constants (N_ACTIONS, N_OBS, GAMMA, MAX_STEPS, R_*, the action
    ids, GRID, ...) are imported where they are used, never assigned again under their name."""
    import ast
    from pathlib import Path

    import dan.sim
    import dan.worldgen

    names = {n for mod in (dan.sim, dan.worldgen) for n in dir(mod)
             if n.isupper() and isinstance(getattr(mod, n), (int, float, str, tuple))}
    assert {"N_ACTIONS", "N_OBS", "GAMMA", "MAX_STEPS", "R_STEP", "STAY", "GRID"} <= names
    dan_root = Path(__file__).resolve().parents[2] / "dan"
    found = []
    for path in dan_root.rglob("*.py"):
        rel = str(path.relative_to(dan_root.parent))
        if rel.startswith(("dan/sim/", "dan/worldgen/")):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(
                node, (ast.AnnAssign, ast.AugAssign)) else []
            found += [f"{rel}:{node.lineno} {t.id}" for t in targets if isinstance(t, ast.Name) and t.id in names]
    assert found == []
