"""One shard's content as plain numpy arrays and index rows (no I/O here).

An env contributes its world, its trajectories' initial beliefs and starts, and for each
trajectory kind (A, BC, D) one trajectory per start. A trajectory is anything with the fields
of ``dan.expert.ExpertTrajectory`` (states (T+1,), actions, rewards, collided, action_values,
unexpected, success, discounted_return, lower_bound, upper_bound, solve_time).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from dan.datasets.schema import IMAGE_KINDS, TRAJ_KINDS, env_features, step_features
from dan.sim import NavPOMDP
from dan.worldgen import World


class TrajectoryLike(Protocol):
    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    collided: np.ndarray
    action_values: np.ndarray
    unexpected: np.ndarray
    success: bool
    discounted_return: float
    lower_bound: float
    upper_bound: float
    solve_time: float


@dataclass
class EnvData:
    """Everything stored for one environment."""

    split: str
    index: int                              # env index within its split
    world: World
    beliefs: np.ndarray                     # (K, S) bool initial-belief sets
    starts: np.ndarray                      # (K,) true starts
    trajs: dict[str, list[TrajectoryLike]]  # kind -> K trajectories
    images: dict[str, list[np.ndarray]] | None  # kind -> K arrays (T, 40, 80, 3) uint8; None: --no-images


def jsonable(x: Any) -> Any:
    """Numpy-free JSON form of dataclasses/arrays/tuples (for appearance and configs)."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: jsonable(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.integer, np.floating, np.bool_)):
        return x.item()
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    return x


def shard_arrays(envs: list[EnvData], n_traj: int, with_images: bool, split: str, shard: int,
                 max_furniture: int, max_rects: int) -> tuple[dict[str, np.ndarray | list[np.ndarray]], dict,
                                                              list[dict], list[dict]]:
    """(arrays by path in the shard group, group attrs, episode rows, env rows).

    An image array is returned as its list of per-episode pieces (moved out of the envs), which
    the writer streams into the store and releases piece by piece.

    Episode row ``offset`` is the first row of the episode in ``{kind}/data/*`` of the shard.
    """
    n = envs[0].world.walls.shape[0]
    E = len(envs)
    arrays: dict[str, np.ndarray] = {}
    ef = env_features(n, n_traj, max_furniture, max_rects)
    env_arr = {k: np.zeros((E, *f.shape), dtype=f.dtype) for k, f in ef.items()}
    env_arr["furniture_type"][:] = -1
    env_arr["furniture_rects"][:] = np.nan
    appearance, env_rows = [], []
    for j, e in enumerate(envs):
        w = e.world
        if len(w.furniture) > max_furniture or any(len(f.rects) > max_rects for f in w.furniture):
            raise ValueError(f"world {e.split}/{e.index} exceeds the furniture padding {max_furniture}x{max_rects}")
        env_arr["env_index"][j] = e.index
        env_arr["seed"][j] = w.seed
        env_arr["walls"][j] = w.walls
        env_arr["occupied"][j] = w.occupied
        env_arr["goal"][j] = w.goal
        for i, f in enumerate(w.furniture):
            env_arr["furniture_type"][j, i] = f.type_id
            env_arr["furniture_n_rects"][j, i] = len(f.rects)
            env_arr["furniture_rects"][j, i, :len(f.rects)] = f.rects
            env_arr["furniture_height"][j, i] = f.height
            env_arr["furniture_color"][j, i] = f.color
            env_arr["furniture_rotation"][j, i] = f.rotation
        env_arr["init_belief"][j] = e.beliefs
        env_arr["start"][j] = e.starts
        appearance.append(jsonable(w.appearance))
        env_rows.append({"split": split, "shard": shard, "env": e.index, "local": j,
                         "seed_root": int(w.seed[0]), "seed_split": int(w.seed[1]), "seed_index": int(w.seed[2]),
                         "goal_x": int(w.goal[0]), "goal_y": int(w.goal[1]), "n_furniture": len(w.furniture),
                         "n_free": int((~w.occupied).sum()), "fingerprint": w.fingerprint()})
    for k, v in env_arr.items():
        arrays[f"envs/{k}"] = v

    episode_rows: list[dict] = []
    sf = step_features(n)
    for kind in TRAJ_KINDS:
        cols: dict[str, list[np.ndarray]] = {k: [] for k in sf}
        images: list[np.ndarray] = []
        ends, env_of, traj_of = [], [], []
        offset = 0
        for j, e in enumerate(envs):
            pomdp = NavPOMDP.from_maps(e.world.occupied, e.world.walls, e.world.goal)
            for k in range(n_traj):
                t = e.trajs[kind][k]
                states = np.asarray(t.states, np.int64)
                T = len(t.actions)
                assert len(states) == T + 1 and T >= 1, "a trajectory has T actions and T+1 states"
                s = states[:-1]
                cols["state"].append(s)
                cols["action"].append(np.asarray(t.actions))
                cols["reward"].append(np.asarray(t.rewards))
                cols["collided"].append(np.asarray(t.collided))
                cols["next_state"].append(states[1:])
                cols["bits_all"].append(pomdp.bits_all[s])
                cols["bits_walls"].append(pomdp.bits_walls[s])
                cols["action_values"].append(np.asarray(t.action_values).reshape(T, 4))
                cols["unexpected"].append(np.asarray(t.unexpected))
                if with_images and kind in IMAGE_KINDS:
                    img = e.images[kind][k]
                    assert img.ndim == 4 and img.shape[0] == T and img.shape[-1] == 3 and img.dtype == np.uint8, img.shape
                    images.append(img)
                    e.images[kind][k] = None  # moved into the shard's list of pieces
                episode_rows.append({
                    "split": split, "shard": shard, "env": e.index, "local": j, "traj": k, "task": kind,
                    "offset": offset, "length": T, "start": int(states[0]), "final_state": int(states[-1]),
                    "belief_size": int(e.beliefs[k].sum()), "success": bool(t.success),
                    "discounted_return": float(t.discounted_return), "return": float(np.sum(t.rewards)),
                    "n_collisions": int(np.sum(t.collided)), "n_unexpected": int(np.sum(t.unexpected)),
                    "lower_bound": float(t.lower_bound), "upper_bound": float(t.upper_bound),
                    "solve_time": float(t.solve_time)})
                offset += T
                ends.append(offset)
                env_of.append(j)
                traj_of.append(k)
        for name, f in sf.items():
            arrays[f"{kind}/data/{name}"] = np.concatenate(cols[name]).astype(f.dtype, copy=False)
        if images:
            # Kept as pieces (no concatenated copy): the writer streams them into the store.
            arrays[f"{kind}/data/image"] = images
        arrays[f"{kind}/meta/episode_ends"] = np.asarray(ends, np.int64)
        arrays[f"{kind}/meta/episode_env"] = np.asarray(env_of, np.int32)
        arrays[f"{kind}/meta/episode_traj"] = np.asarray(traj_of, np.int16)
    attrs = {"split": split, "shard": shard, "env_start": envs[0].index, "env_stop": envs[-1].index + 1,
             "grid": n, "traj_per_env": n_traj, "images": with_images,
             "appearance": appearance}
    return arrays, attrs, episode_rows, env_rows
