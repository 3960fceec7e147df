"""``danctl expert solve`` / ``export-pomdp`` end to end, and the exported model's meaning."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from dan.expert import ExpertCache, expert_trajectory
from dan.expert.pomdp_io import read_pomdp
from dan.expert.solve import episode
from dan.sim import GAMMA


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
    world, mask, start = episode("test500", 3, "subset")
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


@pytest.mark.parametrize("args,needle", [
    (["solve", "--belief", "some"], "unknown belief"),
    (["solve", "--index", "500"], "out of range"),
    (["solve", "--expert", "sarsop"], "unknown expert"),
    (["solve", "--solver", "x"], "unknown solver"),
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
