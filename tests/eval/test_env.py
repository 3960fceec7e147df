"""dan/Maze-v0: Gymnasium's own checker, observations per task, dynamics as dan.sim's tables."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dan.eval  # noqa: F401  (registers dan/Maze-v0)
from dan.errors import DanError
from dan.eval.env import MazeEnv, MazeVectorEnv
from dan.sim import GAMMA, MAX_STEPS, STAY, episode


@pytest.mark.parametrize("task", ["A", "B", "C", "D"])
def test_check_env_passes(task):
    env = gym.make("dan/Maze-v0", task=task, split="test500")
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("task,key", [("A", "state"), ("B", "bits"), ("C", "image"), ("D", "image")])
def test_observation_carries_what_the_task_gives(task, key):
    env = MazeEnv(split="test500", task=task)
    obs, info = env.reset(options={"index": 4, "episode": 1})
    ep = episode("test500", 4, 1)
    assert set(obs) == {"map", "goal", "belief", key}
    mapped = ep.world.walls if task == "D" else ep.world.occupied
    assert np.array_equal(obs["map"], mapped.astype(np.int8))
    assert tuple(obs["goal"]) == ep.world.goal
    assert np.allclose(obs["belief"].reshape(-1), ep.belief / ep.belief.sum())
    assert info["state"] == ep.start
    if key == "state":
        assert obs["state"] == ep.start
    elif key == "bits":
        assert np.array_equal(obs["bits"], ep.pomdp.bits_all[ep.start])
    else:
        assert obs["image"].shape == (40, 80, 3) and obs["image"].std() > 5
    if task == "D":   # the furniture is missing from the walls-only map
        assert (ep.world.occupied & ~ep.world.walls).any()
    env.close()


def test_images_come_from_the_camera_given():
    """A non-default camera (as a spec or as the dict JSON env kwargs hold) sizes the space and
    renders the images, equal to dan.render's own render of the same states."""
    from dan.render import render_views
    from dan.render.settings import CameraSpec
    cam = CameraSpec(width=48, image_height=24, fovy_deg=80.0)
    env = gym.make("dan/Maze-v0", task="D", split="test500", camera=cam.as_dict())
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(options={"index": 2, "episode": 0})
    assert env.observation_space["image"].shape == (24, 48, 3)
    obs2, *_, info2 = env.step(1)
    ep = episode("test500", 2, 0)
    want = render_views(ep.world, np.array([info["state"], info2["state"]]), cam)
    assert np.array_equal(obs["image"], want[0]) and np.array_equal(obs2["image"], want[1])
    env.close()
    vec = MazeVectorEnv(2, split="test500", task="C", camera=cam)
    o, _ = vec.reset(options={"index": np.array([2, 3]), "episode": np.array([0, 0])})
    assert o["image"].shape == (2, 24, 48, 3) and vec.single_observation_space["image"].shape == (24, 48, 3)
    vec.close()
    with pytest.raises(DanError, match="camera"):
        MazeEnv(split="test500", task="C", camera={"width": 0})
    with pytest.raises(DanError, match="camera or scene"):
        MazeEnv(split="test500", task="C", camera={"lens": 1})


def test_stay_is_truncated_at_238_with_the_step_penalty():
    env = MazeEnv(split="test500", task="B")
    env.reset(options={"index": 0, "episode": 0})
    total, n = 0.0, 0
    while True:
        _, r, term, trunc, _ = env.step(STAY)
        total += GAMMA ** n * r
        n += 1
        if term or trunc:
            break
    assert (n, term, trunc) == (MAX_STEPS, False, True)
    assert total == pytest.approx(-0.1 * (1 - GAMMA ** MAX_STEPS) / (1 - GAMMA), abs=1e-9)
    with pytest.raises(RuntimeError):
        env.step(STAY)


def test_vector_form_equals_single_envs_step_by_step():
    pairs = [(0, 0), (1, 0), (1, 1), (5, 2)]
    rng = np.random.default_rng(3)
    actions = rng.integers(4, size=(60, len(pairs)))
    vec = MazeVectorEnv(len(pairs), split="test500", task="C")
    vobs, vinfo = vec.reset(options={"index": [p[0] for p in pairs], "episode": [p[1] for p in pairs]})
    singles = [MazeEnv(split="test500", task="C") for _ in pairs]
    sobs = [e.reset(options={"index": i, "episode": k})[0] for e, (i, k) in zip(singles, pairs)]
    done = np.zeros(len(pairs), bool)
    for t in range(len(actions)):
        for j, e in enumerate(singles):
            if not done[j]:
                assert np.array_equal(vobs["image"][j], sobs[j]["image"])
                assert vinfo["state"][j] == e._engine.state[0]
        vobs, vr, vterm, vtrunc, vinfo = vec.step(actions[t])
        for j, e in enumerate(singles):
            if done[j]:
                assert vr[j] == 0.0
                continue
            sobs[j], r, term, trunc, info = e.step(int(actions[t, j]))
            assert (vr[j], vterm[j], vtrunc[j], vinfo["collided"][j]) == (r, term, trunc, info["collided"])
            done[j] = term or trunc
    vec.close()
    for e in singles:
        e.close()


def test_collisions_follow_the_tables():
    env = MazeEnv(split="test500", task="B")
    env.reset(options={"index": 2, "episode": 0})
    p = env.episode.pomdp
    s = env.episode.start
    for _ in range(40):                                  # forward until blocked, then it collides
        _, r, term, _, info = env.step(0)
        assert info["collided"] == p.collision[s, 0] and r == p.reward[s, 0]
        s = int(p.next_state[s, 0])
        assert info["state"] == s
        if term:
            break
    assert p.collision[s, 0] or term


def test_reset_without_options_is_seeded():
    env = MazeEnv(split="test500", task="B")
    a = env.reset(seed=11)[1]
    b = env.reset(seed=11)[1]
    c = env.reset(seed=12)[1]
    assert (a["env_index"], a["episode_index"]) == (b["env_index"], b["episode_index"])
    assert (a["env_index"], a["episode_index"], a["state"]) != (c["env_index"], c["episode_index"], c["state"])


def test_bad_arguments_are_one_line_errors():
    with pytest.raises(DanError, match="unknown split"):
        MazeEnv(task="B", split="nope")
    with pytest.raises(DanError, match="unknown task"):
        MazeEnv(split="test500", task="E")
    env = MazeEnv(split="test500", task="B")
    with pytest.raises(DanError, match="out of range"):
        env.reset(options={"index": 500})
    with pytest.raises(DanError, match="episode"):
        env.reset(options={"index": 0, "episode": -1})


def test_task_d_counts_revealed_furniture():
    """Walking the optimal path of a Task D episode reveals furniture cells missing from its map."""
    from dan.expert import ExpertCache, expert_trajectory
    seen_any = False
    for i in range(6):
        env = MazeEnv(split="test500", task="D")
        _, info = env.reset(options={"index": i, "episode": 0})
        ep = env.episode
        tr = expert_trajectory(ep.world, "D", ep.belief, ep.start, bounds=False, cache=ExpertCache(ep.world))
        total = info["revealed"]
        for a in tr.actions:
            _, _, term, trunc, info = env.step(int(a))
            total += info["revealed"]
        assert term
        seen_any |= total > 0
        # every revealed cell is furniture: occupied, not a wall
        assert env._engine.seen[0].sum() - ep.world.walls.sum() == total
        assert not (env._engine.seen[0] & ~ep.world.occupied).any()
    assert seen_any


def test_hdf5_export_names_an_env_gymnasium_can_build(gen_dataset, tmp_path):
    """robomimic's gym env type calls make(env_name, **env_kwargs) from the file's env_args; a
    fresh process that never imported dan.eval builds and steps the env from them alone."""
    import json
    import subprocess
    import sys

    import h5py

    from dan.datasets.export import export_hdf5
    out = tmp_path / "b.hdf5"
    export_hdf5(gen_dataset, out, task="B", splits=("test500",), limit=2, progress=False)
    with h5py.File(out, "r") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        first = f["data/demo_0"]
        start, env_index, traj = int(first["states"][0, 0]), int(first.attrs["env"]), int(first.attrs["traj"])
    kw = env_args["env_kwargs"]
    assert env_args["type"] == 2 and (kw["task"], kw["split"]) == ("B", "test500")
    code = ("import json, sys, gymnasium as gym\n"
            "a = json.loads(sys.argv[1])\n"
            "assert 'dan.eval' not in sys.modules\n"
            "env = gym.make(a['env_name'], **a['env_kwargs'])\n"
            "obs, info = env.reset(options={'index': int(sys.argv[2]), 'episode': int(sys.argv[3])})\n"
            "env.step(0)\n"
            "print(info['state'], sorted(obs))\n")
    r = subprocess.run([sys.executable, "-c", code, json.dumps(env_args), str(env_index), str(traj)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[0] == str(start) and "bits" in r.stdout
