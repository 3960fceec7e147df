"""``dan/Maze-v0`` for the legacy ``gym`` package, in the old API robomimic 0.3.0 drives.

robomimic 0.3.0 builds the env of a dataset from its ``env_args`` (our HDF5 export writes
``{"env_name": "dan.eval:dan/Maze-v0", "type": 2, "env_kwargs": {"task": ..., "split": ..., ...}}``,
the kwargs naming the dataset's worlds and camera: ``dan.datasets.export.env_args``):
type 2 is its ``EnvGym``, which calls the *legacy* ``gym.make(env_name, **env_kwargs)`` and then
the pre-0.26 API: ``reset() -> obs``, ``step(a) -> (obs, reward, done, info)``, a continuous
``action_space.shape[0]``, and ``unwrapped._check_success()`` for its success rate. ``gym.make``
imports ``dan.eval`` (the "module:" prefix), whose import calls :func:`register_legacy` when
``gym`` is already imported (it is: the caller is gym), so gym's registry gets ``dan/Maze-v0`` as
:class:`LegacyMazeEnv`. We never import ``gym`` ourselves (it is not a dependency, and its import
prints a deprecation banner); a program that imported ``dan.eval`` before ``gym`` calls
``register_legacy()`` itself.

The action is the export's: a one-hot (or any score vector) over the 4 actions, argmax taken.
"""

from __future__ import annotations

import functools
import sys

import numpy as np

ENTRY_POINT = "dan.eval.gym_compat:LegacyMazeEnv"


def register_legacy() -> bool:
    """Register ``dan/Maze-v0`` with the legacy ``gym`` if it is imported; True if registered."""
    gym = sys.modules.get("gym")
    if gym is None or not hasattr(gym, "register"):
        return False
    from dan.eval.env import ENV_ID
    if ENV_ID not in gym.envs.registry:
        gym.register(id=ENV_ID, entry_point=ENTRY_POINT, disable_env_checker=True)
    return True


class LegacyMazeEnv:
    """:class:`dan.eval.env.MazeEnv` behind the old gym API (subclassing ``gym.Env`` at import)."""

    def __new__(cls, *args, **kwargs):
        return _legacy_class()(*args, **kwargs)


@functools.cache
def _legacy_class():
    """The gym.Env subclass, made on first use so that this module imports without gym."""
    import gym

    from dan.eval.env import MazeEnv

    class _Legacy(gym.Env):
        metadata = {"render_modes": []}

        def __init__(self, **kwargs):
            self._env = MazeEnv(**kwargs)
            self.observation_space = self._env.observation_space   # a Gymnasium Dict (robomimic does not read it)
            self.action_space = gym.spaces.Box(0.0, 1.0, (4,), np.float32)
            self._terminated = False
            self._seed = None

        def seed(self, seed=None):
            self._seed = seed
            return [seed]

        def reset(self, **kwargs):
            seed, self._seed = kwargs.pop("seed", self._seed), None
            obs, _ = self._env.reset(seed=seed, options=kwargs.pop("options", None))
            self._terminated = False
            return obs

        def step(self, action):
            a = int(np.argmax(np.asarray(action, np.float64).reshape(-1))) if np.ndim(action) else int(action)
            obs, reward, terminated, truncated, info = self._env.step(a)
            self._terminated = terminated
            info = dict(info, is_success=terminated, **({"TimeLimit.truncated": True} if truncated else {}))
            return obs, reward, terminated or truncated, info

        def _check_success(self):
            return {"task": bool(self._terminated)}

        def close(self):
            self._env.close()

    return _Legacy
