"""Shared test factories (keep them small: a few real worlds, short real rollouts)."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import pytest

from dan.rng import make_rng
from dan.sim import GAMMA, NavPOMDP, sample_initial_belief
from dan.worldgen import world_for

# The tests compare the C kernels with the torch code they replace: they take C wherever it can
# run (DANCTL_NATIVE=1), not whichever path a timing on a loaded machine picks; the choice's own
# tests set the variable themselves.
os.environ.setdefault("DANCTL_NATIVE", "1")

# Property-based tests run, by default, a quarter of each test's examples, the same ones every
# run (derandomized: the suite's time budget, and no result that changes from run to run);
# DANCTL_FUZZ=full runs all of them with fresh random draws (after changing what a test fuzzes).
FUZZ_FULL = os.environ.get("DANCTL_FUZZ", "") == "full"


def fuzz_settings(examples: int, **kw):
    """hypothesis ``settings`` of a fuzz test written for ``examples`` examples (see FUZZ_FULL)."""
    from hypothesis import settings

    if FUZZ_FULL:
        return settings(max_examples=examples, deadline=None, **kw)
    return settings(max_examples=max(5, examples // 4), deadline=None, derandomize=True, database=None, **kw)


@dataclass
class SimTrajectory:
    """A real rollout through ``dan.sim``'s tables under a random policy (storage-layer test data)."""

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    collided: np.ndarray
    action_values: np.ndarray
    unexpected: np.ndarray
    success: bool
    discounted_return: float
    lower_bound: float = float("nan")
    upper_bound: float = float("nan")
    solve_time: float = 0.0


def sim_rollout(pomdp: NavPOMDP, start: int, rng: np.random.Generator, max_steps: int = 30) -> SimTrajectory:
    states, actions, rewards, collided = [start], [], [], []
    s = start
    for _ in range(max_steps):
        a = int(rng.choice(4, p=[0.55, 0.2, 0.2, 0.05]))
        actions.append(a)
        rewards.append(pomdp.reward[s, a])
        collided.append(pomdp.collision[s, a])
        s = int(pomdp.next_state[s, a])
        states.append(s)
        if pomdp.is_goal[s]:
            break
    T = len(actions)
    r = np.asarray(rewards, np.float32)
    return SimTrajectory(states=np.asarray(states, np.int64), actions=np.asarray(actions, np.int64), rewards=r,
                         collided=np.asarray(collided, bool), action_values=rng.normal(size=(T, 4)).astype(np.float32),
                         unexpected=rng.random(T) < 0.1, success=bool(pomdp.is_goal[s]),
                         discounted_return=float(np.sum(r * GAMMA ** np.arange(T))))


def sim_env_data(split: str, index: int, n_traj: int = 2, seed: int = 0, max_steps: int = 30):
    """An EnvData of a real world with real rollouts (no images) for every trajectory kind."""
    from dan.datasets.records import EnvData
    from dan.datasets.schema import TRAJ_KINDS

    world = world_for(split, index, seed)
    pomdp = NavPOMDP.from_world(world)
    rng = make_rng([seed, 7, index])
    draws = [sample_initial_belief(rng, pomdp) for _ in range(n_traj)]
    beliefs = np.stack([b for b, _ in draws])
    starts = np.array([s for _, s in draws])
    trajs = {k: [sim_rollout(pomdp, int(s), rng, max_steps) for s in starts] for k in TRAJ_KINDS}
    return EnvData(split=split, index=index, world=world, beliefs=beliefs, starts=starts, trajs=trajs, images=None)


@pytest.fixture
def sim_envs():
    """Factory: ``sim_envs(split, start, stop)`` -> list of EnvData."""
    return lambda split="train", start=0, stop=3, **kw: [sim_env_data(split, i, **kw) for i in range(start, stop)]


@pytest.fixture
def danctl(capsys, monkeypatch):
    """Run ``danctl ARGS`` in this process (no interpreter start-up): (exit code, stdout, stderr)."""
    import sys

    from dan.cli.main import main

    def run(*args) -> tuple[int, str, str]:
        capsys.readouterr()
        monkeypatch.setattr(sys, "argv", ["danctl", *map(str, args)])
        try:
            main()
            code = 0
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        out, err = capsys.readouterr()
        return code, out, err
    return run


def one_error_line(err: str) -> str:
    """The single ``danctl: error:`` line of a failed command's stderr (progress bars aside)."""
    assert "Traceback" not in err, err
    import re
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip() and not re.search(r"\d+%\|", ln)]
    errors = [ln for ln in lines if ln.startswith("danctl: error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], err[-2000:]
    return errors[0]


def build_toy_dataset(root, envs=6, val=2, images=False, shard_envs=3):
    """`danctl gen` at toy size: real worlds, real experts; 5 trajectories per env."""
    from dan.datasets import GenConfig, generate

    cfg = GenConfig(envs=envs, val=val, test=1, traj_per_env=5, out=root, workers=1, images=images,
                    shard_envs=shard_envs)
    generate(cfg)
    return root


@pytest.fixture(scope="session")
def toy_noimg_dataset(tmp_path_factory):
    """6 train + 2 val environments of expert trajectories (Tasks A, B/C, D), no images. Read only."""
    return build_toy_dataset(tmp_path_factory.mktemp("toy") / "ds")


@pytest.fixture(scope="session")
def toy_image_dataset(tmp_path_factory):
    """2 train + 1 val environments with images (Tasks C, D). Read only."""
    return build_toy_dataset(tmp_path_factory.mktemp("toyimg") / "ds", envs=2, val=1, images=True, shard_envs=2)


# Eval's dataset (tests/eval, tests/cli): its test500 episodes are what eval must reproduce.
GEN_N_TEST, GEN_N_TRAJ = 4, 2


@pytest.fixture(scope="session")
def gen_dataset(tmp_path_factory):
    """1 train + 1 val + the first 4 test500 envs, 2 trajectories each, generated by `danctl gen`'s
    library call (no images). Read only."""
    from dan.datasets import GenConfig, generate

    root = tmp_path_factory.mktemp("gen") / "ds"
    generate(GenConfig(envs=1, val=1, test=GEN_N_TEST, traj_per_env=GEN_N_TRAJ, out=root, images=False, workers=1))
    return root


@pytest.fixture(scope="session")
def b4_run(gen_dataset, tmp_path_factory):
    """B4 trained for 2 batches on ``gen_dataset`` by danctl train's library call. Read only."""
    from dan.training.config import TrainConfig
    from dan.training.train import train

    out = tmp_path_factory.mktemp("runs") / "B4__e2e__s0"
    train(TrainConfig(arch="B4", regime="e2e", data=gen_dataset, out=out, max_epochs=1, epoch_batches=2, val_envs=1,
                      progress=False))
    return out
