"""dan/Maze-v0 under Gymnasium's standard wrappers and vector forms, as CleanRL/SB3-style loops
build it: each wrapper runs a few hundred random steps (resetting when an episode ends)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import FlattenObservation, RecordEpisodeStatistics, TimeLimit

import dan.eval  # noqa: F401  (registers dan/Maze-v0)
from dan.sim import MAX_STEPS

STEPS = 300


def _run(env: gym.Env, steps: int = STEPS, seed: int = 0) -> list[tuple[bool, dict]]:
    """Random actions for ``steps`` steps; (terminated, info) of every finished episode."""
    env.action_space.seed(seed)
    obs, info = env.reset(seed=seed)
    assert env.observation_space.contains(obs)
    ends = []
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)
        if term or trunc:
            ends.append((term, info))
            obs, info = env.reset()
    env.close()
    return ends


def test_registration_follows_gymnasiums_conventions():
    spec = gym.spec("dan/Maze-v0")
    assert spec.max_episode_steps == MAX_STEPS == 238
    env = gym.make("dan/Maze-v0", task="B")
    assert env.unwrapped.split == "train"          # a bare make never plays the test worlds
    _, info = env.reset(seed=0)
    assert {"env_index", "episode_index", "is_success"} <= set(info) and "episode" not in info
    env.close()


def test_record_episode_statistics_counts_each_episode():
    # max_steps 40: short episodes, so some end within the run (random walks rarely reach the goal)
    env = RecordEpisodeStatistics(gym.make("dan/Maze-v0", task="B", max_episode_steps=40))
    ends = _run(env)
    assert len(ends) >= STEPS // 40 - 1
    for term, info in ends:
        assert set(info["episode"]) == {"r", "l", "t"} and 1 <= info["episode"]["l"] <= 40
        assert info["is_success"] == term and info["episode"]["l"] == info["t"]


def test_success_is_reported_where_the_goal_is_reached():
    from dan.sim import episode
    from dan.expert import ExpertCache, expert_trajectory
    env = gym.make("dan/Maze-v0", task="A", split="test500")
    _, info = env.reset(options={"index": 3, "episode": 0})
    assert info["is_success"] is False
    ep = episode("test500", 3, 0)
    tr = expert_trajectory(ep.world, "A", ep.belief, ep.start, bounds=False, cache=ExpertCache(ep.world))
    for a in tr.actions:
        _, _, term, trunc, info = env.step(int(a))
    assert term and not trunc and info["is_success"] is True
    env.close()


@pytest.mark.parametrize("task", ["A", "B", "D"])
def test_flatten_observation_and_time_limit(task):
    env = TimeLimit(FlattenObservation(gym.make("dan/Maze-v0", task=task, split="val",
                                                **({"camera": {"width": 16, "image_height": 8}} if task == "D" else {}))),
                    max_episode_steps=50)
    assert isinstance(env.observation_space, gym.spaces.Box) and len(env.observation_space.shape) == 1
    ends = _run(env, steps=120 if task == "D" else STEPS)
    assert ends and all(i["t"] <= 50 and i["is_success"] == term for term, i in ends)


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_make_vec_with_episode_statistics(mode):
    env = gym.make_vec("dan/Maze-v0", num_envs=2, vectorization_mode=mode, task="B", max_episode_steps=30)
    env = gym.wrappers.vector.RecordEpisodeStatistics(env)
    env.action_space.seed(1)
    obs, infos = env.reset(seed=1)
    lengths = []
    for _ in range(STEPS // 2):
        obs, r, term, trunc, infos = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)
        if "episode" in infos:
            lengths += infos["episode"]["l"][infos["_episode"]].tolist()
    env.close()
    assert len(lengths) >= 2 * (STEPS // 2) // 30 - 2 and all(1 <= n <= 30 for n in lengths)


def test_vector_entry_point_runs_its_lockstep_episodes():
    env = gym.make_vec("dan/Maze-v0", num_envs=3, vectorization_mode="vector_entry_point", task="B")
    env.action_space.seed(2)
    _, infos = env.reset(seed=2)
    assert {"env_index", "episode_index", "is_success"} <= set(infos)
    for _ in range(STEPS):
        obs, r, term, trunc, infos = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)
        if infos["done"].all():
            break
    assert (infos["is_success"] == env.unwrapped.engine.terminated).all()
    env.close()
