"""The independent regime: T and R recover the true tables; the windowed T loss is exact."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dan.datasets import DatasetReader
from dan.datasets.loaders import IndependentTuples
from dan.sim import NavPOMDP
from dan.sim.kernels import true_kernels, true_reward_map
from dan.training.checkpoint import load_checkpoint
from dan.training.config import TrainConfig
from dan.training.dan import build
from dan.training.independent import successor_index, transition_log_probs
from dan.training.models import HeterogeneousTransition
from dan.training.rundir import read_metrics
from dan.training.train import train


def test_windowed_transition_log_probs_equal_the_full_map_ones():
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    model = HeterogeneousTransition()
    maps = torch.rand(6, 19, 19, generator=g) < 0.3
    states = torch.randint(0, 1444, (6,), generator=g)
    actions = torch.randint(0, 4, (6,), generator=g)
    states[0], states[1] = 0, 1443  # corners: the window reaches beyond the grid
    got = transition_log_probs(model, maps, states, actions)
    full = model(maps).flatten(-3)  # (B, A, 4, n, n, 36)
    th, y, x = states // 361, (states // 19) % 19, states % 19
    want = full[torch.arange(6), actions, th, y, x]
    assert torch.allclose(got.exp(), want, atol=1e-6)


def test_successor_index_matches_the_true_kernels(toy_noimg_dataset):
    reader = DatasetReader(toy_noimg_dataset)
    g = reader.shard("train", 0)
    occ = g["envs/occupied"][0]
    walls = g["envs/walls"][0]
    goal = tuple(int(v) for v in g["envs/goal"][0])
    K = true_kernels(NavPOMDP.from_maps(occ, walls, goal))  # (A, 4, n, n, 4, 3, 3) one-hot
    ends = g["A/meta/episode_ends"][...]
    env = g["A/meta/episode_env"][...]
    n_steps = int(ends[np.flatnonzero(env == 0)[-1]])
    s = torch.from_numpy(g["A/data/state"][:n_steps].astype(np.int64))
    a = torch.from_numpy(g["A/data/action"][:n_steps].astype(np.int64))
    s2 = torch.from_numpy(g["A/data/next_state"][:n_steps].astype(np.int64))
    idx = successor_index(s, s2, 19)
    th, y, x = s // 361, (s // 19) % 19, s % 19
    flat = torch.from_numpy(K).flatten(-3)[a, th, y, x]   # (N, 36)
    assert torch.equal(flat.argmax(1), idx) and bool((flat.max(1).values == 1).all())


def test_independent_T_and_R_recover_the_true_tables(toy_noimg_dataset, tmp_path):
    cfg = TrainConfig(arch="A1", regime="independent", data=toy_noimg_dataset, out=tmp_path / "run", max_epochs=25,
                      epoch_batches=8, ind_batch_size=128, ind_lr=1e-2, progress=False, patience=5,
                      later_patience=2, decays=2)
    train(cfg)
    rows = read_metrics(tmp_path / "run")
    assert rows[0]["stage"] == "T" and rows[-1]["stage"] == "R"
    net = build("A1")
    net.load_state_dict(load_checkpoint(tmp_path / "run" / "best.pt", arch="A1", model=net)["model"])
    net.eval()
    # Unseen validation worlds, at the states the expert visits, every action, against dan.sim's
    # exact tables: forward into a wall included, which the expert never does.
    with torch.no_grad():
        b = next(iter(IndependentTuples(toy_noimg_dataset, "T", "val", task="A", batch_size=10**6, shuffle=False)))
        p = transition_log_probs(net.models["transition"], b["occupied"], b["state"], None).exp()  # (N, A, 36)
        th, y, x = b["state"] // 361, (b["state"] // 19) % 19, b["state"] % 19
        truth = torch.stack([torch.from_numpy(_true(b, j)[0]).flatten(-3)[:, th[j], y[j], x[j]]
                             for j in range(len(th))])
        tv = 0.5 * (p - truth).abs().sum(2)
        acc = (p.argmax(2) == truth.argmax(2)).float().mean()
        blocked = _blocked(b)
        r = next(iter(IndependentTuples(toy_noimg_dataset, "R", "val", task="A", batch_size=10**6, shuffle=False)))
        R = net.models["reward"](r["occupied"], r["goal"])
        pred = R.flatten(2)[torch.arange(len(r["state"])), :, r["state"]]                        # (N, A)
        true_r = torch.stack([torch.from_numpy(_true(r, j)[1].reshape(4, -1)[:, r["state"][j]]).float()
                              for j in range(len(r["state"]))])
        err = (pred - true_r).abs()
    print(f"\nT: argmax accuracy {acc:.4f}, mean total variation {tv.mean():.2e} "
          f"(blocked moves {tv[blocked].mean():.2e}, {int(blocked.sum())}); "
          f"R: mean |error| {err.mean():.4f}, max {err.max():.3f} ({len(tv)} val states x 4 actions)")
    assert blocked.any() and acc == 1.0 and tv.mean() < 0.02 and tv[blocked].mean() < 0.1
    taken = true_r[torch.arange(len(r["state"])), r["action"]]
    assert torch.allclose(taken, r["reward"])  # the oracle agrees with the stored rewards
    assert err.mean() < 0.1 and err.max() < 2.0 and err[_blocked(r)].mean() < 1.0


def _blocked(b) -> torch.Tensor:
    return torch.stack([torch.from_numpy(_true(b, j)[2][:, b["state"][j]]) for j in range(len(b["state"]))])


_CACHE: dict = {}


def _true(b, j):
    """(true kernels, true reward map, collision table (A, S)) of tuple j's world (from its stored maps and goal)."""
    key = (b["occupied"][j].numpy().tobytes(), tuple(b["goal"][j].tolist()))
    if key not in _CACHE:
        p = NavPOMDP.from_maps(b["occupied"][j].numpy(), b["walls"][j].numpy(), tuple(b["goal"][j].tolist()))
        _CACHE[key] = (true_kernels(p), true_reward_map(p), p.collision.T)
    return _CACHE[key]
