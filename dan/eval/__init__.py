"""dan.eval: closed-loop evaluation in test500 (SPEC §7).

Importing it registers the Gymnasium environment ``dan/Maze-v0`` (:mod:`dan.eval.env`).
"""

from dan.eval.env import ENV_ID, MazeEnv, MazeVectorEnv, observation_space, register

register()

__all__ = ["ENV_ID", "MazeEnv", "MazeVectorEnv", "observation_space", "register"]
