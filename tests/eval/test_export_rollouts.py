"""The robomimic export rolls out in the env its own ``env_args`` build: at every step of every
demo, the env observes exactly the exported ``obs/`` values under the env's keys, and replaying
the demo's actions earns its rewards and reaches the goal. Through Gymnasium always; through
robomimic's own ``create_env_from_metadata`` where robomimic is installed."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys

import gymnasium as gym
import h5py
import numpy as np
import pytest

import dan.eval  # noqa: F401  (registers dan/Maze-v0)
from dan.datasets.export import export_hdf5


def replay_policy(demo: h5py.Group, keys: list[str]):
    """A policy that reads exactly ``keys`` of each observation: it checks them against the
    demo's exported obs at its step and answers the demo's action there (one-hot)."""
    want = {k: demo["obs"][k][()] for k in keys}
    actions = demo["actions"][()]
    t = 0

    def act(obs: dict) -> np.ndarray:
        nonlocal t
        assert sorted(obs) == sorted(keys), (sorted(obs), keys)
        for k in keys:
            got = np.asarray(obs[k]).reshape(want[k].shape[1:])
            assert got.dtype == want[k].dtype and np.array_equal(got, want[k][t]), (k, t)
        t += 1
        return actions[t - 1]
    return act


@pytest.mark.parametrize("task,splits", [("B", ("test500",)), ("A", ("train", "val"))])
def test_export_replays_in_the_env_its_env_args_build(gen_dataset, tmp_path, task, splits):
    out = tmp_path / "x.hdf5"
    export_hdf5(gen_dataset, out, task=task, splits=splits, progress=False)
    with h5py.File(out, "r") as f:
        args = json.loads(f["data"].attrs["env_args"])
        keys = json.loads(f["data"].attrs["danctl_source"])["env_obs_keys"]
        assert "valid" in f["mask"] if "val" in splits else "test500" in f["mask"]
        kw = args["env_kwargs"]
        assert kw["split"] == splits[0] and kw["camera"]["width"] == 80 and "scene" in kw
        env = gym.make(args["env_name"], **kw)
        for name in (f["mask"][splits[0]][()] if splits[0] != "val" else f["mask"]["valid"][()]):
            d = f["data"][name.decode()]
            policy = replay_policy(d, keys)
            obs, info = env.reset(options={"index": int(d.attrs["env"]), "episode": int(d.attrs["traj"])})
            rewards, term = [], False
            for _ in range(int(d.attrs["num_samples"])):
                obs, r, term, trunc, info = env.step(int(np.argmax(policy(obs))))
                rewards.append(r)
            assert rewards == pytest.approx(d["rewards"][()].tolist()) and term == bool(d.attrs["success"])
            assert info["is_success"] == term
        env.close()


HAVE_ROBOMIMIC = importlib.util.find_spec("robomimic") is not None and importlib.util.find_spec("gym") is not None

# A fresh process: robomimic imports the legacy gym, whose make imports dan.eval (the env_name's module).
ROBOMIMIC_SCRIPT = """
import json, sys
import h5py, numpy as np
import robomimic.utils.env_utils as EnvUtils
path = sys.argv[1]
with h5py.File(path, "r") as f:                  # what robomimic's get_env_metadata_from_dataset reads
    meta = json.loads(f["data"].attrs["env_args"])
assert "dan.eval" not in sys.modules
env = EnvUtils.create_env_from_metadata(meta)
assert env.action_dimension == 4 and env.name == meta["env_name"]
out = []
with h5py.File(path, "r") as f:
    keys = json.loads(f["data"].attrs["danctl_source"])["env_obs_keys"]
    for name in f["mask"]["train"][()]:
        d = f["data"][name.decode()]
        want = {k: d["obs"][k][()] for k in keys}
        env.reset()
        # EnvGym has no reset options: pick the demo's own episode on the gym env it wraps
        ob = {"flat": env.env.reset(options={"index": int(d.attrs["env"]), "episode": int(d.attrs["traj"])})}
        rewards = []
        for t, a in enumerate(d["actions"][()]):
            obs = ob["flat"]                      # EnvGym hands the env's observation on under "flat"
            obs = obs.item() if isinstance(obs, np.ndarray) and obs.dtype == object else obs
            assert sorted(obs) == sorted(keys)
            for k in keys:                        # the policy reads exactly the exported keys
                assert np.array_equal(np.asarray(obs[k]).reshape(want[k].shape[1:]), want[k][t]), (k, t)
            ob, r, done, info = env.step(a)
            rewards.append(float(r))
        out.append({"rewards": rewards, "want": d["rewards"][()].tolist(), "success": env.is_success()["task"],
                    "stored": bool(d.attrs["success"])})
print(json.dumps(out))
"""


@pytest.mark.skipif(not HAVE_ROBOMIMIC, reason="robomimic and the legacy gym are not installed here (optional: "
                                              "pip install robomimic==0.3.0 --no-deps gym termcolor)")
def test_robomimic_rolls_out_the_export_in_the_env_of_its_metadata(gen_dataset, tmp_path):
    out = tmp_path / "b.hdf5"
    export_hdf5(gen_dataset, out, task="B", splits=("train",), progress=False)
    r = subprocess.run([sys.executable, "-c", ROBOMIMIC_SCRIPT, str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    demos = json.loads(r.stdout.strip().splitlines()[-1])
    assert demos
    for d in demos:
        assert d["rewards"] == pytest.approx(d["want"]) and d["success"] == d["stored"]
