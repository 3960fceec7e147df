"""scripts/learned_loops.py: the learned and the true MDP's values of a SARSOP row's model."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "learned_loops.py"


def _module():
    spec = importlib.util.spec_from_file_location("learned_loops", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_values_are_the_mdp_values_a_reward_loop_included():
    from dan.sim import GAMMA
    # action 0: 0 -> 1 -> 0 pays 1 a step (a loop), 2 -> goal 3 pays 20 once; action 1: 0 -> 2 pays 0,
    # 1 and 2 stay (1 pays -1); 3 is terminal. Values stop at a change below 1e-4, so V is within
    # ~0.01 of 1 / (1 - gamma).
    T = np.zeros((2, 4, 4))
    T[0, 0, 1] = T[0, 1, 0] = T[0, 2, 3] = T[0, 3, 3] = 1.0
    T[1, 0, 2] = T[1, 1, 1] = T[1, 2, 2] = T[1, 3, 3] = 1.0
    R = np.array([[1.0, 0.0], [1.0, -1.0], [20.0, 0.0], [5.0, 5.0]])
    V, Q = _module().values(T, R, np.array([3]))
    assert V[0] == pytest.approx(1 / (1 - GAMMA), rel=1e-3) and V[2] == pytest.approx(20.0) and V[3] == 0.0
    assert Q.shape == (4, 2) and Q[0, 1] == pytest.approx(GAMMA * 20.0) and Q[2, 1] == pytest.approx(GAMMA * 20.0)


def test_the_script_reads_a_trained_b1_and_refuses_another_row(gen_dataset, b4_run, tmp_path, monkeypatch, capsys):
    from dan.training.config import TrainConfig
    from dan.training.train import train

    train(TrainConfig(arch="B1", regime="independent", data=gen_dataset, out=tmp_path / "B1", max_epochs=1,
                      epoch_batches=1, ind_batch_size=32, progress=False))
    mod = _module()
    capsys.readouterr()
    monkeypatch.setattr(sys, "argv", ["learned_loops.py", str(tmp_path / "B1"), "--worlds", "0"])
    mod.main()
    out = capsys.readouterr().out
    assert out.startswith("test500/0 (goal ") and "in the learned model" in out
    monkeypatch.setattr(sys, "argv", ["learned_loops.py", str(b4_run)])
    with pytest.raises(SystemExit, match="not a SARSOP row"):
        mod.main()


def test_a_sarsop_row_hands_its_solver_the_model_it_shows(monkeypatch):
    """DAN.learned_pomdp is what B1's reset solves: the solver is called on exactly those arrays."""
    import torch

    from dan.errors import DanError
    from dan.sim import probe_episode
    from dan.training import dan as dan_module
    from dan.training.algorithms import sarsop
    from dan.training.policy import EpisodeContext, normalise_belief

    net = dan_module.build(dan_module.get_arch("B1"), seed=0)
    ep = probe_episode("test500", 0, "subset")
    ctx = EpisodeContext(map=torch.from_numpy(ep.world.occupied)[None], goal=torch.tensor([ep.world.goal]),
                         init_belief=normalise_belief(torch.from_numpy(ep.belief).view(1, 4, 19, 19)), task="B")
    K, Z, R, term = net.learned_pomdp(ctx)
    given = {}

    def record(k, z, r, b, **kw):
        given.update(K=k, Z=z, R=r, term=kw["terminal"])
        raise KeyboardInterrupt        # the model is what is compared, not the plan
    monkeypatch.setattr(sarsop, "solve_kernels_world", record)
    with pytest.raises(KeyboardInterrupt):
        net.reset(ctx)
    for a, b in ((K[0], given["K"]), (Z[0], given["Z"]), (R[0], given["R"]), (term[0], given["term"])):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(DanError, match="not SARSOP"):
        dan_module.build(dan_module.get_arch("B4"), seed=0).learned_pomdp(ctx)
