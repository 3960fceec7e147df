"""The generic point-based solver: known values (Tiger exactly, a fully observable model, a tiny
map), Hallway against a mark, the lower bound as the value of the returned policy (simulated),
purity, the navigation POMDP exported from test500 worlds, and bad input."""

from __future__ import annotations

import gc
from pathlib import Path

import numpy as np
import pytest

from dan.errors import DanError
from dan.expert.learned import BeliefPolicy
from dan.expert.pointbased import solve_pomdp
from dan.expert.pomdp_io import PomdpModel, read_pomdp
from test_pomdp_io import SHARED, needs_shared, tiger as _tiger

CLASSIC = Path(__file__).resolve().parents[1] / "data" / "pomdp"     # bundled: see its README


def _exact_two_state(m: PomdpModel, iters: int = 400) -> float:
    """Exact value iteration over α-vectors for a 2-state POMDP, pruning to the upper envelope
    (each surviving vector is the maximum somewhere on a fine grid of p = b(s1))."""
    return float(np.max(_exact_two_state_alphas(m, iters) @ m.b0))


def _exact_two_state_alphas(m: PomdpModel, iters: int = 400) -> np.ndarray:
    grid = np.linspace(0, 1, 401)
    B = np.stack([1 - grid, grid], 1)
    alphas = np.zeros((1, 2))
    A, O = m.T.shape[0], m.Z.shape[2]
    for _ in range(iters):
        new = []
        for a in range(A):
            # g[o][k] = sum_s' T(s'|s,a) Z(o|s',a) alpha_k(s')
            g = [alphas @ (m.T[a] * m.Z[a][:, o][None, :]).T for o in range(O)]
            cross = m.R[:, a][None, :]
            for o in range(O):
                cross = (cross[:, None, :] + m.gamma * g[o][None, :, :]).reshape(-1, 2)
                cross = cross[np.unique(np.argmax(B @ cross.T, 1))]
            new.append(cross)
        alphas = np.concatenate(new)
        alphas = alphas[np.unique(np.argmax(B @ alphas.T, 1))]
    return alphas


def test_tiger_matches_exact_solution():
    m = _tiger()
    exact = _exact_two_state(m)
    assert exact == pytest.approx(19.37, abs=0.01)          # the published Tiger value
    sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=20, epsilon=1e-3)
    assert sol.lower_bound - 1e-6 <= exact <= sol.upper_bound + 1e-6
    assert sol.upper_bound - sol.lower_bound <= 1e-3
    assert sol.lower_bound == pytest.approx(exact, abs=1e-3)
    assert sol.action(m.b0) == 0                            # listen first
    assert sol.cpu_time > 0 and sol.trace.shape[1] == 4 and sol.bounds_at(1e9) == (sol.lower_bound, sol.upper_bound)


def test_fully_observable_pomdp_matches_mdp_value():
    """With identity observations the POMDP value is sum_b0 max_a [R + γ T V*] of the MDP's V*."""
    rng = np.random.default_rng(0)
    S, A = 5, 3
    T = rng.dirichlet(np.ones(S) * 0.5, size=(A, S))
    R = rng.normal(size=(S, A))
    Z = np.broadcast_to(np.eye(S), (A, S, S)).copy()
    b0 = rng.dirichlet(np.ones(S))
    V = np.zeros(S)
    for _ in range(3000):
        V = (R + 0.9 * np.einsum("ast,t->sa", T, V)).max(1)
    exact = max(float(b0 @ (R[:, a] + 0.9 * T[a] @ V)) for a in range(A))
    sol = solve_pomdp(T, Z, R, 0.9, b0, time_limit=20, epsilon=1e-4)
    assert sol.lower_bound - 1e-6 <= exact <= sol.upper_bound + 1e-6
    assert sol.upper_bound - sol.lower_bound <= 1e-3


def simulate(m: PomdpModel, sol, episodes: int, horizon: int, seed: int) -> np.ndarray:
    """Discounted returns of the solver's policy (the α-greedy action, as ``BeliefPolicy.act``),
    each episode filtering with its own exact belief, sampled in the model itself; all episodes
    stepped at once."""
    rng = np.random.default_rng(seed)
    S = len(m.b0)
    s = (rng.random(episodes)[:, None] > np.cumsum(m.b0)[None, :]).sum(1)
    B = np.tile(m.b0, (episodes, 1))
    ret, disc = np.zeros(episodes), 1.0
    for _ in range(horizon):
        a = sol.alpha_actions[np.argmax(B @ sol.alphas.T, axis=1)]
        ret += disc * m.R[s, a]
        disc *= m.gamma
        s = np.minimum((rng.random(episodes)[:, None] > np.cumsum(m.T[a, s], 1)).sum(1), S - 1)
        zs = m.Z[a, s]
        o = np.minimum((rng.random(episodes)[:, None] > np.cumsum(zs, 1)).sum(1), m.Z.shape[2] - 1)
        post = np.einsum("es,est->et", B, m.T[a]) * m.Z[a, :, o]
        B = post / post.sum(1, keepdims=True)
    return ret


def test_lower_bound_is_the_value_of_the_returned_policy_tiger():
    m = _tiger()
    sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=1e9, max_trials=60)
    r = simulate(m, sol, episodes=4000, horizon=150, seed=0)
    se = r.std() / np.sqrt(len(r))
    # At least the bound (the policy is worth it), and not far above it (the bound is tight here).
    assert r.mean() >= sol.lower_bound - 3 * se, (r.mean(), se, sol.lower_bound)
    assert r.mean() <= sol.upper_bound + 3 * se


@needs_shared
def test_hallway_passes_the_mark_and_its_policy_is_worth_its_bound():
    m = read_pomdp(SHARED / "Hallway.pomdp")
    sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=1e9, max_trials=40)
    # The mark: 40 trials give [0.7657, 1.2246] (deterministic at equal trials); for scale, SARSOP
    # reaches 0.99 / 1.21 at 60 s (benchmarks/README.md).
    # (With the policy-graph rounds forced on, graph=True: [0.8837, 1.2220] in 6.4 s.)
    assert sol.lower_bound >= 0.76 and sol.upper_bound <= 1.225, (sol.lower_bound, sol.upper_bound)
    r = simulate(m, sol, episodes=600, horizon=110, seed=1)
    se = r.std() / np.sqrt(len(r))
    assert r.mean() >= sol.lower_bound - 3 * se - 0.95 ** 110 * 20, (r.mean(), se, sol.lower_bound)


def test_solve_is_a_pure_function_of_its_inputs():
    m = _tiger()
    rng = np.random.default_rng(3)
    S, A, O = 6, 3, 4
    T = rng.dirichlet(np.ones(S) * 0.3, size=(A, S))
    Z = rng.dirichlet(np.ones(O) * 0.5, size=(A, S))
    R = rng.normal(size=(S, A))
    b0 = rng.dirichlet(np.ones(S))
    for args in ((m.T, m.Z, m.R, m.gamma, m.b0), (T, Z, R, 0.9, b0)):
        copies = [x.copy() if isinstance(x, np.ndarray) else x for x in args]
        one = solve_pomdp(*args, time_limit=1e9, max_trials=25)
        two = solve_pomdp(*copies, time_limit=1e9, max_trials=25)
        for x, y in zip(args, copies):
            np.testing.assert_array_equal(x, y)                 # inputs untouched
        assert (one.lower_bound, one.upper_bound, one.trials, one.backups, one.nodes) == \
            (two.lower_bound, two.upper_bound, two.trials, two.backups, two.nodes)
        np.testing.assert_array_equal(one.alphas, two.alphas)
        np.testing.assert_array_equal(one.alpha_actions, two.alpha_actions)


def test_bad_models():
    m = _tiger()
    with pytest.raises(DanError, match="sums to"):
        solve_pomdp(m.T * 0.5, m.Z, m.R, 0.95, m.b0)
    with pytest.raises(DanError, match="R must be"):
        solve_pomdp(m.T, m.Z, m.R.T, 0.95, m.b0)
    with pytest.raises(DanError, match="initial belief"):
        solve_pomdp(m.T, m.Z, m.R, 0.95, np.array([0.7, 0.7]))
    with pytest.raises(DanError, match="initial belief must be finite"):
        solve_pomdp(m.T, m.Z, m.R, 0.95, np.array([np.nan, 0.5]))
    with pytest.raises(DanError, match="clock must be"):
        solve_pomdp(m.T, m.Z, m.R, 0.95, m.b0, clock="gpu")
    with pytest.raises(DanError, match="discount below 1"):
        solve_pomdp(m.T, m.Z, m.R, 1.0, m.b0)


def test_generic_solver_brackets_the_set_belief_optimum_on_a_tiny_map():
    """Cross-check of the two solvers: the exported tiny navigation POMDP's value is γ x ours."""
    from dan.expert import SetModel
    from dan.expert.solve import nav_pomdp_model
    from dan.sim import GAMMA, NavPOMDP
    from test_setbelief import _exact_optimum

    occ = np.ones((7, 7), bool)
    occ[1, 1:6] = occ[3, 1:6] = occ[5, 1:6] = False
    occ[1:6, 1] = occ[1:6, 5] = False
    occ[2, 3] = False
    p = NavPOMDP.from_maps(occ, occ, (5, 5))
    members = np.flatnonzero(p.start_states)
    opt = GAMMA * _exact_optimum(SetModel.build(p), members)
    model = nav_pomdp_model(p, p.start_states)
    sol = solve_pomdp(model.T, model.Z, model.R, model.gamma, model.b0, time_limit=3)
    assert sol.lower_bound - 1e-6 <= opt <= sol.upper_bound + 1e-6
    print(f"tiny nav map: generic [{sol.lower_bound:.3f}, {sol.upper_bound:.3f}] vs exact {opt:.3f}")


def _nav_check(index: int, kind: str, seconds: float) -> None:
    """The exported navigation POMDP: lower bound within 1 % of the set-belief expert's value
    within ``seconds`` of CPU, and the policy, filtering with its own belief over the exported
    model, reaches the goal from every start of b0 with the value it promised."""
    from dan.expert.learned import rollout
    from dan.expert.solve import nav_pomdp_model, solve_env
    from dan.sim import GAMMA, NavPOMDP, probe_episode

    ep = probe_episode("test500", index, kind)
    world, mask = ep.world, ep.belief
    pomdp = NavPOMDP.from_world(world)
    model = nav_pomdp_model(pomdp, mask)
    expert = solve_env(ep)
    sol = solve_pomdp(model.T, model.Z, model.R, model.gamma, model.b0, time_limit=seconds, clock="cpu",
                      epsilon=1e-3)
    ref = GAMMA * expert.lower_bound                        # the exported model's value is γ x ours
    assert sol.lower_bound >= ref - 0.01 * abs(ref), (sol.lower_bound, ref)
    assert sol.lower_bound <= GAMMA * expert.upper_bound + 1e-6 and sol.upper_bound >= GAMMA * expert.lower_bound - 1e-6
    policy = BeliefPolicy(model, sol, np.flatnonzero(pomdp.valid))
    runs = [rollout(policy, pomdp, int(s)) for s in np.flatnonzero(mask)]
    assert all(r.success for r in runs) and sum(r.collisions for r in runs) == 0
    # Deterministic model: the mean return over b0's members is the policy's exact value at b0.
    value = GAMMA * np.mean([r.discounted_return for r in runs])
    assert value >= sol.lower_bound - 1e-6, (value, sol.lower_bound)


def test_exported_navigation_pomdp_subset_belief():
    _nav_check(3, "subset", seconds=30)


@pytest.mark.slow
@pytest.mark.parametrize("index", [0, 1, 2])
@pytest.mark.parametrize("kind", ["full", "subset"])
def test_exported_navigation_pomdp_more_worlds(index, kind):
    _nav_check(index, kind, seconds=30)


def test_node_cap_stops_the_solve_with_valid_bounds():
    rng = np.random.default_rng(5)
    S, A, O = 30, 3, 5
    T = rng.dirichlet(np.ones(S), size=(A, S))
    Z = rng.dirichlet(np.ones(O), size=(A, S))
    R = rng.normal(size=(S, A))
    b0 = np.full(S, 1 / S)
    capped = solve_pomdp(T, Z, R, 0.95, b0, time_limit=30, max_nodes=200)
    free = solve_pomdp(T, Z, R, 0.95, b0, time_limit=1e9, max_trials=capped.trials + 20)
    assert capped.nodes < 400 and free.nodes > capped.nodes    # checked between trials: one trial may overshoot
    assert capped.lower_bound <= free.upper_bound + 1e-9 and free.lower_bound <= capped.upper_bound + 1e-9


def _slow_chain(S: int = 600, O: int = 10, slip: float = 0.2):
    """A long corridor (left / right / stay, with slip), noisy position bins, γ = 0.999: the
    initial bounds' value iterations need hundreds of sweeps, so setup is long."""
    T = np.zeros((3, S, S))
    s = np.arange(S)
    for a, d in enumerate((-1, 1, 0)):
        np.add.at(T[a], (s, np.clip(s + d, 0, S - 1)), 1 - slip)
        np.add.at(T[a], (s, s), slip / 2)
        np.add.at(T[a], (s, np.minimum(s + 1, S - 1)), slip / 4)
        np.add.at(T[a], (s, np.maximum(s - 1, 0)), slip / 4)
    Z = np.zeros((S, O))
    b = s * O // S
    for d, w in ((0, 0.6), (1, 0.2), (-1, 0.2)):
        np.add.at(Z, (s, (b + d) % O), w)
    R = np.full((S, 3), -0.01)
    R[S - 1, 2], R[:S // 10, 2] = 1.0, 0.05
    b0 = np.where(s < S // 2, 1.0 / (S // 2), 0.0)
    return T, Z, R, b0


def test_the_time_limit_bounds_the_setup_and_the_bounds_stay_valid():
    T, Z, R, b0 = _slow_chain()
    full = solve_pomdp(T, Z, R, 0.999, b0, time_limit=1e9, max_trials=0, clock="cpu")
    assert full.setup["upper"] == "fib converged" and full.setup["cpu_s"] > 0.5     # what the cut saves
    limit = 0.1
    # The solver reads its clock between steps; a collection of the whole test process's heap is
    # not one of them (one took 0.32 s of CPU inside this call late in a one-process suite run).
    gc.collect()
    gc.disable()
    try:
        cut = solve_pomdp(T, Z, R, 0.999, b0, time_limit=limit, clock="cpu")
    finally:
        gc.enable()
    assert cut.cpu_time <= limit + 0.1, cut.cpu_time     # setup included; uncut it alone is > 0.5
    assert cut.setup["upper"] != "fib converged" and cut.setup["cpu_s"] <= 0.5 * limit + 0.02
    assert cut.time_limit == limit and cut.clock == "cpu"
    # Looser but valid: each bracket contains the other's bounds' overlap (both hold V*(b0)).
    assert cut.lower_bound <= full.upper_bound + 1e-9 and full.lower_bound <= cut.upper_bound + 1e-9
    assert cut.upper_bound >= full.upper_bound - 1e-9
    long = solve_pomdp(T, Z, R, 0.999, b0, time_limit=1.5, clock="cpu")
    assert cut.lower_bound <= long.upper_bound + 1e-9 and long.lower_bound <= cut.upper_bound + 1e-9


@pytest.mark.parametrize("name,shape", [
    ("4x3.95.pomdp", (11, 4, 6)), ("4x4.95.pomdp", (16, 4, 2)), ("cheese.95.pomdp", (11, 4, 7)),
    ("network.pomdp", (7, 4, 2)), ("shuttle.95.pomdp", (8, 3, 5)), ("tiger-grid.pomdp.gz", (36, 5, 17)),
    ("hallway2.pomdp.gz", (92, 5, 17)), ("aloha.10.pomdp.gz", (30, 9, 3)), ("mit.pomdp.gz", (204, 4, 28)),
    ("pentagon.pomdp.gz", (212, 4, 28))])
def test_the_bundled_classic_problems_read(name, shape):
    m = read_pomdp(CLASSIC / name)
    assert (m.T.shape[1], m.T.shape[0], m.Z.shape[2]) == shape


@pytest.mark.parametrize("name", ["4x4.95.pomdp", "cheese.95.pomdp", "shuttle.95.pomdp"])
def test_small_classic_problems_are_solved_to_the_gap_and_worth_it(name):
    """Solved to ε = 1e-3 at b0 (measured: 184 / 93 / 53 trials, < 0.5 s of CPU), and the
    policy's simulated return lies inside the closed bracket."""
    m = read_pomdp(CLASSIC / name)
    sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=1e9, max_trials=300, epsilon=1e-3)
    assert sol.upper_bound - sol.lower_bound <= 1e-3
    r = simulate(m, sol, episodes=1500, horizon=150, seed=4)
    se = r.std() / np.sqrt(len(r))
    assert sol.lower_bound - 4 * se <= r.mean() <= sol.upper_bound + 4 * se, (r.mean(), se, sol.lower_bound)


def test_tiger_grid_passes_the_mark_and_its_policy_is_worth_its_bound():
    m = read_pomdp(CLASSIC / "tiger-grid.pomdp.gz")
    sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=1e9, max_trials=40)
    # The mark: 40 trials give [1.6107, 2.5686] (deterministic at equal trials).
    # (graph=True: [2.1068, 2.5689].)
    assert sol.lower_bound >= 1.60 and sol.upper_bound <= 2.569, (sol.lower_bound, sol.upper_bound)
    r = simulate(m, sol, episodes=600, horizon=110, seed=5)
    se = r.std() / np.sqrt(len(r))
    assert r.mean() >= sol.lower_bound - 3 * se - 0.95 ** 110 * 1.0 / (1 - 0.95), (r.mean(), se, sol.lower_bound)


def _greedy_backup_gap(m: PomdpModel, sol, n: int = 300, seed: int = 0) -> float:
    """max over beliefs b (random ones and b0) of V(b) - [R(b, a) + γ Σ_o P(o | b, a) V(b_ao)]
    for the α-greedy action a, V = max α·b of the returned set. At most 0 everywhere means the
    greedy policy is worth V from every belief (by induction on the horizon), whatever γ."""
    rng = np.random.default_rng(seed)
    S = len(m.b0)
    B = np.concatenate([rng.dirichlet(np.full(S, 0.3), size=n), m.b0[None]])
    acts = sol.alpha_actions[np.argmax(B @ sol.alphas.T, 1)]
    worst = -np.inf
    for b, a in zip(B, acts):
        joint = (b @ m.T[a])[:, None] * m.Z[a]                # (s', o)
        P = joint.sum(0)
        live = P > 1e-15
        nxt = (joint[:, live] / P[live]).T
        q = b @ m.R[:, a] + m.gamma * P[live] @ (nxt @ sol.alphas.T).max(1)
        worst = max(worst, float((sol.alphas @ b).max() - q))
    return worst


def test_policy_graph_evaluation_lifts_a_long_horizon_bound_and_keeps_it_achievable():
    # Two states that swap every step, no observation, reward 1 for naming the current state,
    # γ = 0.999: the optimum alternates forever (1000), every blind policy earns half (~500), and
    # a finite plan from trials ends in a blind tail. Evaluating the re-pointed controller (a
    # 2-cycle) exactly closes the gap; value iteration certified by MacQueen's shift did not.
    T = np.zeros((2, 2, 2))
    T[:, 0, 1] = T[:, 1, 0] = 1
    m = PomdpModel(T=T, Z=np.ones((2, 2, 1)), R=np.eye(2), gamma=0.999, b0=np.array([1.0, 0.0]))
    kw = dict(time_limit=1e9, max_trials=8, max_depth=40, sweep_every=4, graph_iterations=300)
    on = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, **kw)
    off = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, graph=False, **kw)
    # Measured: [1000.000, 1000.000] with the rounds, 510.2 without.
    assert on.lower_bound >= 999.99 and off.lower_bound < 520, (on.lower_bound, off.lower_bound)
    assert on.lower_bound <= on.upper_bound + 1e-9 and on.upper_bound <= off.upper_bound + 1e-6
    # The returned set is self-consistent for its greedy policy (so it is worth the bound): a
    # simulation cannot check that at γ = 0.999 in CI time, the Bellman inequality can.
    assert _greedy_backup_gap(m, on) <= 1e-9 * abs(on.lower_bound), _greedy_backup_gap(m, on)


def test_blind_alpha_vectors_are_the_blind_policies_values():
    # aloha.10 (γ = 0.999): before any trial the lower bound at b0 is the best blind policy's
    # value (solved exactly here); the blind loop stops once H_a v - v has a small span, far
    # below that level (126.7 at b0), and MacQueen's shift, up as well as down, lifts it.
    m = read_pomdp(CLASSIC / "aloha.10.pomdp.gz")
    S = len(m.b0)
    exact = max(float(m.b0 @ np.linalg.solve(np.eye(S) - m.gamma * m.T[a], m.R[:, a])) for a in range(len(m.T)))
    sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=1e9, max_trials=0)
    assert exact - 1e-3 <= sol.lower_bound <= exact + 1e-6, (sol.lower_bound, exact)
    assert _greedy_backup_gap(m, sol) <= 1e-9 * abs(sol.lower_bound), _greedy_backup_gap(m, sol)


def test_trials_stay_short_at_a_discount_near_one():
    # aloha.10 (γ = 0.999): a trial's precision target is max(0.9, γ^30) x the gap at b0, so
    # trials end within ~30 steps where the gap stays as wide as at b0; with 0.9 alone they
    # ran ~105 steps or to max_depth (fewer, costlier trials: 534.6 / 545.9 vs 535.2 / 545.4
    # at 5 s of CPU).
    m = read_pomdp(CLASSIC / "aloha.10.pomdp.gz")
    sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=1e9, max_trials=24, graph=False)
    # Measured (upper bounds starting at the FIB of the belief): 431 backups (775
    # with ζ = 0.9), [534.81, 545.86]; before that start, 708 (1889 with ζ = 0.9 and no depth cap).
    assert sol.backups <= 600, sol.backups
    assert 534.0 <= sol.lower_bound <= sol.upper_bound <= 546.2, (sol.lower_bound, sol.upper_bound)


def test_trials_are_capped_at_max_depth():
    # MIT (γ = 0.99): trials ran ~50-90 steps deep, each step expanding ~100 successors; capped
    # at 40 (the default) the same 6 trials make fewer backups for about the same bound at b0.
    m = read_pomdp(CLASSIC / "mit.pomdp.gz")
    sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=1e9, max_trials=6, graph=False)
    # Measured (successors starting at their FIB value): 173 backups, [0.4096,
    # 0.88503]; 227 backups, [0.4130, 0.88503] with max_depth = 200.
    assert sol.backups <= 200, sol.backups
    assert sol.lower_bound >= 0.40 and sol.upper_bound <= 0.88504, (sol.lower_bound, sol.upper_bound)


def _fib_q(m: PomdpModel, tol: float = 1e-9) -> np.ndarray:
    """The fast informed bound's Q(s, a) (Hauskrecht 2000), dense: value iteration on
    Q(s,a) = R(s,a) + γ Σ_o max_a' Σ_s' T(s'|s,a) Z(o|s',a) Q(s',a'), stopped by MacQueen's
    bounds within ``tol`` of the fixed point (its upper end returned)."""
    TZ = np.einsum("ast,ato->aost", m.T, m.Z)                    # (a, o, s, s')
    Q = np.zeros_like(m.R)
    while True:
        nQ = m.R + m.gamma * (TZ @ Q).max(-1).sum(1).T
        d, Q = nQ - Q, nQ
        if (d.max() - d.min()) * m.gamma / (1 - m.gamma) < tol:
            return Q + m.gamma * d.max() / (1 - m.gamma)


def test_the_upper_bound_starts_at_the_fib_value_of_the_belief():
    # Hallway2's b0 spreads over 88 states: the fast informed bound there, max_a b0·Q_a, is
    # tighter than the sawtooth's corner interpolation Σ_s b0(s) max_a Q(s,a) it started from.
    m = read_pomdp(CLASSIC / "hallway2.pomdp.gz")
    Q = _fib_q(m)
    fib, corners = float((m.b0 @ Q).max()), float(m.b0 @ Q.max(1))
    sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=1e9, max_trials=0)
    # Measured: FIB 0.98181, corners 1.03348, the solver's upper bound 0.98181.
    assert corners - fib > 0.05, (fib, corners)
    assert fib - 1e-6 <= sol.upper_bound <= fib + 1e-5, (sol.upper_bound, fib)


@pytest.mark.parametrize("native", [True, False], ids=["C", "numpy"])   # the suite prefers C: check both
def test_the_upper_bound_leaves_the_fib_value_at_a_corner_b0(native):
    # MIT starts at one state, where the FIB is exact for one step: the bound at b0 falls below
    # it only once beliefs a few steps deep are bounded tighter, by their own FIB value (a
    # successor's belief mixes states) and their sawtooth points. Before (corner interpolation
    # below b0), 10 trials left it at the FIB value, 0.885191.
    m = read_pomdp(CLASSIC / "mit.pomdp.gz")
    fib = float((m.b0 @ _fib_q(m)).max())
    sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=1e9, max_trials=10, graph=False, native=native)
    # Measured: FIB 0.885191, the bound after 10 trials 0.885019.
    assert sol.upper_bound <= fib - 1e-4, (sol.upper_bound, fib)
    assert sol.lower_bound <= sol.upper_bound


def test_new_successors_upper_bounds_start_at_their_fib_value():
    # Each belief the tree adds starts at max_a b.Q_a (its FIB value), not at the corners'
    # interpolation b.max_a Q_a, which is looser wherever b mixes states of different best actions.
    from dan.expert.pointbased import PointBasedSolver

    m = read_pomdp(CLASSIC / "mit.pomdp.gz")
    sv = PointBasedSolver(m.T, m.Z, m.R, m.gamma)
    root = sv.node(np.flatnonzero(m.b0), m.b0[m.b0 > 0], 0)
    sv.expand(sv.nodes[root])
    kids = [k for k in np.unique(sv.nodes[root].kids) if k != root]
    fib = np.array([(sv.nodes[k].p @ sv.Qup[sv.nodes[k].idx]).max() for k in kids])
    corners = np.array([sv.nodes[k].p @ sv.Qup[sv.nodes[k].idx].max(1) for k in kids])
    assert len(kids) > 10 and np.allclose(sv.nU.a[kids], fib, atol=1e-9)
    assert (fib < corners - 1e-6).any()      # the claim is not vacuous here


@pytest.mark.parametrize("native", [True, False], ids=["C", "numpy"])
@pytest.mark.parametrize("p", [0.5, 0.3, 0.12, 0.8, 0.03])
def test_the_sawtooth_over_fib_planes_stays_an_upper_bound(p, native):
    # Tiger from beliefs across the simplex, after 1-8 trials (the sawtooth points then decide
    # the successors' bounds; Tiger's two states have different best FIB actions, open left /
    # open right, where the FIB planes are tighter than the corners): the exact value lies in
    # the bracket at every one.
    m = _tiger()
    b = np.array([p, 1 - p])
    exact = float(np.max(_exact_two_state_alphas(m, 300) @ b))
    for k in (1, 2, 4, 8):
        sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, b, time_limit=1e9, max_trials=k, native=native)
        assert sol.lower_bound - 1e-6 <= exact <= sol.upper_bound + 1e-6, (k, sol.lower_bound, exact, sol.upper_bound)


@pytest.mark.parametrize("native", [True, False], ids=["C", "numpy"])
def test_the_sawtooth_over_fib_planes_tightens_hallway2(native):
    # Hallway2's beliefs spread over many states with different best actions: bounding the rest
    # of a belief (b - r b_j) by the FIB planes, max_a (b - r b_j).Q_a, rather than by the
    # corners, (b - r b_j).max_a Q_a, lowers the bound at b0 after the same trials.
    m = read_pomdp(CLASSIC / "hallway2.pomdp.gz")
    sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=1e9, max_trials=40, graph=False, native=native)
    # Measured: 0.88770 after 40 trials, 0.89822 with the corners (73c9634).
    assert sol.upper_bound <= 0.892, sol.upper_bound
    assert sol.lower_bound >= 0.25, sol.lower_bound


def test_the_native_sawtooth_is_the_numpy_sawtooth():
    # The C kernel (dan/expert/sawtooth.c) computes the numpy reference's bound: on beliefs over
    # random state subsets (so some points' top state or support falls outside them) of a
    # Tiger-Grid solve's points, and along whole solves (the same bounds, backups and tree).
    from dan.expert import native
    from dan.expert.pointbased import PointBasedSolver
    from dan.expert.pointbased.trials import trial

    if native.library() is None:
        pytest.skip(f"no sawtooth kernel: {native.reason()}")
    m = read_pomdp(CLASSIC / "tiger-grid.pomdp.gz")
    sv = PointBasedSolver(m.T, m.Z, m.R, m.gamma)
    root = sv.node(np.flatnonzero(m.b0), m.b0[m.b0 > 0], 0)
    sv.refresh_self(root)
    for _ in range(15):
        trial(sv, root, 0.9 * (sv.nU.a[root] - sv.nL.a[root]), 40)
    saw = sv.saw
    assert saw.pts.n > 100
    rng = np.random.default_rng(7)
    S, pid = len(m.b0), np.arange(saw.pts.n)
    for trial in range(40):
        Uc = np.sort(rng.choice(S, size=int(rng.integers(2, S + 1)), replace=False))
        B = rng.dirichlet(np.full(len(Uc), 0.3), size=int(rng.integers(1, 9)))
        B[rng.random(B.shape) < 0.3] = 0.0
        B = B[B.sum(1) > 0]
        B /= B.sum(1, keepdims=True)
        base = B @ sv.corner[Uc]
        sub = saw.pts.a[pid][:, Uc]
        pos = sub > 0
        ok = (pos.sum(1) == saw.pnsup.a[pid]) & np.isin(saw.pmax.a[pid], Uc)
        ref = saw.bound_numpy(B, base, pid[ok], sub[ok], pos[ok], Uc) if ok.any() else \
            np.minimum(base, (B @ sv.Qup[Uc]).max(1))
        got = base.copy()
        saw.bound_native(B, Uc, pid, got)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    for name, k in (("network.pomdp", 60), ("hallway2.pomdp.gz", 15)):
        m = read_pomdp(CLASSIC / name)
        c, py = (solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=1e9, max_trials=k, native=nat)
                 for nat in (True, False))
        assert (c.backups, c.nodes, c.trials) == (py.backups, py.nodes, py.trials)
        assert abs(c.lower_bound - py.lower_bound) <= 1e-9 and abs(c.upper_bound - py.upper_bound) <= 1e-9


def test_sweeps_back_off_while_the_lower_bound_stalls():
    # network's lower bound is converged within ~100 trials (293.185) while its upper bound is far
    # off: sweeps (lower-bound backups of the whole tree) back off there, and the trials get the
    # time; on Hallway2, whose lower bound keeps rising, every 25th trial still sweeps.
    m = read_pomdp(CLASSIC / "network.pomdp")
    sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=1e9, max_trials=400)
    # Measured: 11 sweeps, [293.1850, 302.4355]; 16 sweeps without the back-off.
    assert sol.sweeps <= 12, sol.sweeps
    assert sol.lower_bound >= 293.18 and sol.upper_bound <= 302.5, (sol.lower_bound, sol.upper_bound)
    m = read_pomdp(CLASSIC / "hallway2.pomdp.gz")
    sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=1e9, max_trials=100)
    assert sol.sweeps == 4, sol.sweeps


def test_every_32nd_trial_aims_deeper():
    # Short trials (ζ = 0.9: each aims to shrink the gap at b0 by a tenth) leave the bounds of
    # beliefs far from b0 where they are; Tiger-Grid's upper bound stalled there. One trial in 32
    # at ζ = 0.5 (deep_every, deep_zeta; on by default) reaches them.
    m = read_pomdp(CLASSIC / "tiger-grid.pomdp.gz")
    sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=1e9, max_trials=40)
    # Measured: [1.6611, 2.5413] in 729 backups; [1.6259, 2.5558] in 726 with
    # deep_every=0 (every trial at ζ = 0.9).
    assert sol.upper_bound <= 2.548 and sol.lower_bound >= 1.64, (sol.lower_bound, sol.upper_bound)


def test_solver_options_given_whole_or_by_name_are_the_same_solve():
    """``SolverOptions`` holds the solver's settings; a field given by name wins over it, and an
    unknown name is one line."""
    from dan.expert.pointbased import SolverOptions

    m = read_pomdp(CLASSIC / "4x3.95.pomdp")
    args = (m.T, m.Z, m.R, m.gamma, m.b0)
    whole = solve_pomdp(*args, SolverOptions(time_limit=1e9, max_trials=12, clock="cpu"))
    named = solve_pomdp(*args, time_limit=1e9, max_trials=12, clock="cpu")
    wins = solve_pomdp(*args, SolverOptions(time_limit=1e9, max_trials=40, clock="cpu"), max_trials=12)
    assert whole.trials == named.trials == wins.trials == 12
    assert (whole.lower_bound, whole.upper_bound) == (named.lower_bound, named.upper_bound) \
        == (wins.lower_bound, wins.upper_bound)
    with pytest.raises(DanError, match="unknown solver option.*sweeps"):
        solve_pomdp(*args, sweeps=3)


def test_trial_capped_sweeps_do_less_work_deterministically_and_keep_valid_bounds():
    """sweep_work="trials" (B1/C1's): under a trial budget each sweep backs up at most the trials'
    backups since the last one, not the whole tree; the solve stays a pure function of its inputs."""
    m = read_pomdp(CLASSIC / "hallway2.pomdp.gz")
    kw = dict(time_limit=1e9, max_trials=50)
    whole = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, **kw)
    one, two = (solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, sweep_work="trials", **kw) for _ in range(2))
    assert (one.lower_bound, one.upper_bound, one.backups) == (two.lower_bound, two.upper_bound, two.backups)
    assert one.trials == whole.trials == 50 and one.backups < whole.backups, (one.backups, whole.backups)
    # both bracket the same optimal value
    assert one.lower_bound <= whole.upper_bound + 1e-9 and whole.lower_bound <= one.upper_bound + 1e-9
    with pytest.raises(DanError, match="sweep_work must be whole or trials"):
        solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, sweep_work="half", **kw)
