"""``danctl expert solve`` / ``export-pomdp`` end to end, and the exported model's meaning."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from dan.expert import ExpertCache, expert_trajectory
from dan.expert.pomdp_io import read_pomdp
from dan.sim import GAMMA, episode, probe_episode


def run(*args):
    return subprocess.run([sys.executable, "-m", "dan.cli.main", "expert", *args], capture_output=True, text=True)


def test_solve_json():
    r = run("solve", "--split", "test500", "--index", "3", "--belief", "subset", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["success"] and out["collisions"] == 0
    assert out["lower_bound"] <= out["upper_bound"] <= out["qmdp_bound"] + 1e-9
    assert out["gap"] <= 0.0101


def test_export_pomdp_is_the_solved_model(tmp_path):
    out = tmp_path / "env.pomdp"
    r = run("export-pomdp", "--index", "3", "--belief", "subset", "-o", str(out))
    assert r.returncode == 0, r.stderr
    model = read_pomdp(out)
    ep = probe_episode("test500", 3, "subset")
    world, mask = ep.world, ep.belief
    n_b0 = int(mask.sum())
    assert model.b0[-n_b0:].sum() == pytest.approx(1.0) and model.gamma == GAMMA
    # The expert's policy, followed in the exported model from each pre-state, earns γ x its value.
    cache = ExpertCache(world)
    valid = np.flatnonzero(cache.pomdp.valid)
    S = model.T.shape[1]
    total = 0.0
    for k, s in enumerate(np.flatnonzero(mask)):
        tr = expert_trajectory(world, "BC", mask, int(s), cache=cache)
        x = S - n_b0 + k
        ret, disc = model.R[x].max(), GAMMA                  # the pre step: reward 0
        x = int(np.argmax(model.T[0, x]))
        assert valid[x] == s
        for a in tr.actions:
            ret += disc * model.R[x, a]
            x = int(np.argmax(model.T[a, x]))
            disc *= GAMMA
        total += ret
    assert total / n_b0 == pytest.approx(GAMMA * tr.lower_bound, abs=1e-6)


@pytest.mark.parametrize("index,k", [(0, 0), (7, 4)])
def test_solve_solves_the_stored_episode(index, k):
    """`expert solve --episode k` reads dan.sim.episodes, as gen does (its test pins gen's to it)."""
    r = run("solve", "--index", str(index), "--episode", str(k), "--solver", "rollout", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    ep = episode("test500", index, k)
    assert (out["episode"], out["start"], out["belief_size"]) == (ep.name, ep.start, int(ep.belief.sum()))


def test_seed_moves_train_episodes_only():
    outs = {}
    for split, seed in (("train", "0"), ("train", "5"), ("test500", "0"), ("test500", "5")):
        r = run("solve", "--split", split, "--index", "2", "--seed", seed, "--solver", "rollout", "--json")
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout)
        outs[split, seed] = (out["start"], out["belief_size"], out["lower_bound"])
    assert outs["train", "0"] != outs["train", "5"] and outs["test500", "0"] == outs["test500", "5"]


@pytest.mark.parametrize("args,needle", [
    (["solve", "--belief", "some"], "'some' is not one of 'full', 'subset'"),
    (["solve", "--episode", "-1"], "non-negative"),
    (["solve", "--index", "500"], "out of range"),
    (["solve", "--expert", "sarsop"], "'sarsop' is not one of 'pomdp', 'qmdp'"),
    (["solve", "--solver", "x"], "'x' is not one of 'search', 'rollout'"),
    (["export-pomdp", "-o", "/nonexistent/dir/x.pomdp"], "does not exist"),
])
def test_bad_input(args, needle):
    r = run(*args)
    assert r.returncode == 2 and needle in r.stderr and r.stderr.count("\n") == 1, r.stderr


def test_solve_is_a_pure_function_of_its_inputs():
    import os

    outs = []
    for seed in ("1", "2"):
        env = dict(os.environ, PYTHONHASHSEED=seed)
        r = subprocess.run([sys.executable, "-m", "dan.cli.main", "expert", "solve", "--index", "5", "--json"],
                           capture_output=True, text=True, env=env)
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout)
        out.pop("solve_time")
        outs.append(out)
    assert outs[0] == outs[1]
