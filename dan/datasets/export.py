"""``danctl export --format hdf5``: one task's trajectories in robomimic's HDF5 layout.

robomimic layout (https://robomimic.github.io/docs/datasets/overview.html)::

    data                      attrs: total (steps), env_args (JSON: the Gym env dan/Maze-v0), danctl_source (JSON)
    data/demo_N               attrs: num_samples, + ours: split, env, traj, task, success
    data/demo_N/obs/<key>     (T, ...) observations at s_t. First the env's own keys, exactly what
                              dan/Maze-v0 observes (so a policy trained on them runs in the env;
                              danctl_source's env_obs_keys lists them):
                              map (T, n, n) int8, goal (T, 2) int64, belief (T, 4, n, n) float32, and
                              the task's state (T, 1) int64 (A) | bits (T, 3) int8 (B) | image
                              (T, H, W, 3) uint8 (C, D). Then extras the env keeps in info:
                              state, state_xyt (T, 3), bits_all (T, 3), bits_walls (T, 3)
    data/demo_N/next_obs/<key>  the same at s_{t+1} (image and bits: the next step's, last one repeated)
    data/demo_N/actions       (T, 4) float32, one-hot of the discrete action (robomimic wants floats)
    data/demo_N/rewards       (T,) float32
    data/demo_N/dones         (T,) uint8, 1 where s_{t+1} is the goal
    data/demo_N/states        (T, 1) int64 true state (the simulator state robomimic resets to)
    data/demo_N/env/...       ours: occupied, walls, goal, init_belief (robomimic ignores it)
    mask/<name>               names of the demos of each split: train, valid (robomimic's name for
                              the validation split; also written as val), test500

``env_args`` builds the env the demos were recorded in: the task, ``env_split`` (default: the
first exported split), the dataset's seed, camera and scene, and its env and episode counts.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from dan.datasets.reader import DatasetReader
from dan.datasets.schema import TMP_PREFIX, env_features, render_settings, step_features
from dan.errors import DanError
from dan.sim import state_xyt
from dan.sim.tasks import task_spec

FORMATS = ("hdf5", "lerobot")
MASK_NAMES = {"val": ("valid", "val")}   # robomimic's configs filter validation demos by "valid"


def env_observation(task: str, occupied: np.ndarray, walls: np.ndarray, goal: np.ndarray,
                    init_belief: np.ndarray, n: int) -> dict[str, np.ndarray]:
    """The constant part of dan/Maze-v0's observation in an episode: map, goal, belief, computed
    as the env computes them (dan.eval.env), so exported and live observations are equal."""
    spec = task_spec(task)
    bel = np.asarray(init_belief).reshape(1, -1).astype(np.float32)
    bel = (bel / bel.sum(1, keepdims=True)).reshape(4, n, n)
    return {"map": spec.robot_map(occupied, walls).astype(np.int8), "goal": np.asarray(goal, np.int64),
            "belief": bel}


def env_obs_keys(task: str) -> list[str]:
    """The keys of dan/Maze-v0's observation in ``task``, in the export's obs/ (the rest are extras)."""
    return ["map", "goal", "belief", task_spec(task).observation]


def env_args(ds: DatasetReader, task: str, split: str) -> dict:
    """robomimic's ``env_args``: its gym env type (EnvType.GYM_TYPE = 2) calls
    ``make(env_name, **env_kwargs)``; the "module:" prefix makes Gymnasium import dan.eval, which
    registers the env. The kwargs rebuild the dataset's worlds of ``split`` and its camera."""
    rs = render_settings(ds.info)
    n_envs = int(ds.info["splits"][split]["n_envs"]) if split in ds.info.get("splits", {}) else None
    kwargs = {"task": task, "split": split, "root_seed": int(ds.info["config"]["seed"]),
              "camera": rs.camera.as_dict(), "scene": rs.scene.as_dict(),
              "episodes_per_env": int(ds.info["traj_per_env"])}
    if n_envs and split != "test500":
        kwargs["n_envs"] = n_envs
    return {"env_name": "dan.eval:dan/Maze-v0", "type": 2, "env_kwargs": kwargs}


def _load_block(ds: DatasetReader, split: str, shard: int, kind: str, with_image: bool) -> dict[str, np.ndarray]:
    """One shard's arrays for export, checked before use: the index rows against the shard's own
    episode table, every array's shape against the schema, and the values used as indices in range.

    A dataset may come from elsewhere with a consistent checksum; a bad row or value here would
    otherwise be an IndexError or, worse, silently wrong data in the HDF5 file.
    """
    ds.shard_rows(split, shard, kind)
    entry = ds.entry(split, shard)
    n, K = ds.info["grid"], ds.info["traj_per_env"]
    n_env, n_steps = entry["env_stop"] - entry["env_start"], entry["n_steps"][kind]
    steps = step_features(n)
    want = {k: (n_steps, *steps[k].shape) for k in ("state", "next_state", "action", "reward", "bits_all",
                                                     "bits_walls")}
    if with_image:
        want["image"] = (n_steps, *render_settings(ds.info).camera.image_shape)
    envf = env_features(n, K, 1, 1)
    block = {k: ds.read(split, shard, f"{kind}/data/{k}") for k in want}
    for k in ("occupied", "walls", "goal", "init_belief"):
        want[f"env_{k}"] = (n_env, *envf[k].shape)
        block[f"env_{k}"] = ds.read(split, shard, f"envs/{k}")
    for k, shape in want.items():
        if block[k].shape != shape:
            raise DanError(f"{ds.root}: shard {split}/{shard} array {k.removeprefix('env_')} has shape "
                           f"{block[k].shape}, expected {shape}; run `danctl check {ds.root}`")
    for k, hi in (("action", 4), ("state", 4 * n * n), ("next_state", 4 * n * n), ("env_goal", n)):
        v = block[k]
        if v.size and (v.min() < 0 or v.max() >= hi):
            raise DanError(f"{ds.root}: shard {split}/{shard} has {k.removeprefix('env_')} values outside "
                           f"0..{hi - 1}; run `danctl check {ds.root}`")
    return block


def select_rows(ds: DatasetReader, task: str, splits: tuple[str, ...], limit: int | None) -> tuple[np.ndarray, bool]:
    """The episode rows to export (storage order) and whether they carry images; DanError on a
    bad task, split or limit, or an image task of a dataset made with --no-images."""
    if limit is not None and limit < 1:
        raise DanError(f"--limit must be a positive integer, got {limit}")
    rows = np.concatenate([ds.episode_rows(s, task) for s in splits])  # validates task and splits
    spec = task_spec(task)
    if limit is not None:
        rows = rows[:limit]
    with_image = spec.needs_images and ds.has_images(spec.traj_kind)
    if spec.needs_images and not with_image:
        raise DanError(f"{ds.root} has no images (generated with --no-images); export task B or A instead")
    return rows, with_image


def iter_demos(ds: DatasetReader, rows: np.ndarray, task: str, with_image: bool):
    """Each row's demo: obs and next_obs (the env's keys, then extras; see the module docstring),
    actions (T,) int64, rewards, dones, states, its env's arrays and attributes."""
    spec = task_spec(task)
    ep = ds.episodes
    n_grid = ds.info["grid"]
    cache: dict[tuple[str, int], dict[str, np.ndarray]] = {}
    for r in rows:
        split, shard = str(ep["split"][r]), int(ep["shard"][r])
        if (split, shard) not in cache:
            cache.clear()  # rows come shard by shard: keep one decoded shard
            cache[(split, shard)] = _load_block(ds, split, shard, spec.traj_kind, with_image)
        b = cache[(split, shard)]
        a, T = int(ep["offset"][r]), int(ep["length"][r])
        sl = slice(a, a + T)
        s, s1 = b["state"][sl].astype(np.int64), b["next_state"][sl].astype(np.int64)
        local, traj = int(ep["local"][r]), int(ep["traj"][r])
        goal = b["env_goal"][local]
        const = env_observation(task, b["env_occupied"][local], b["env_walls"][local], goal,
                                b["env_init_belief"][local, traj], n_grid)
        obs = {k: np.broadcast_to(v, (T, *v.shape)) for k, v in const.items()}
        nobs = dict(obs)
        # Bits and images exist at stored steps; the next step's are the following row's.
        stepped = {k: b[k][sl] for k in ("bits_all", "bits_walls") + (("image",) if with_image else ())}
        if spec.observation == "bits":
            stepped["bits"] = stepped[f"bits_{spec.bits_variant}"].astype(np.int8)
        for g, st in ((obs, s), (nobs, s1)):
            g["state"] = st[:, None]
        for k, v in stepped.items():
            obs[k], nobs[k] = v, np.concatenate([v[1:], v[-1:]])
        for g, st in ((obs, s), (nobs, s1)):
            g["state_xyt"] = np.stack(state_xyt(st, n_grid), 1)
        x1, y1, _ = state_xyt(s1, n_grid)
        yield {"obs": obs, "next_obs": nobs, "actions": b["action"][sl].astype(np.int64),
               "rewards": b["reward"][sl].astype(np.float32),
               "dones": ((x1 == goal[0]) & (y1 == goal[1])).astype(np.uint8), "states": s[:, None],
               "env": {"occupied": b["env_occupied"][local], "walls": b["env_walls"][local], "goal": goal,
                       "init_belief": b["env_init_belief"][local, traj]},
               "attrs": {"num_samples": T, "split": split, "env": int(ep["env"][r]), "traj": traj, "task": task,
                         "success": bool(ep["success"][r])}}


def source_info(ds: DatasetReader, task: str) -> dict:
    """Where an export came from and how to read it (written beside the data by every format)."""
    return {"grid": ds.info["grid"], "task": task, "env_obs_keys": env_obs_keys(task),
            "expert": ds.info["config"]["expert"], "seed": ds.info["config"]["seed"],
            "action_encoding": "one-hot of 0 fwd, 1 left, 2 right, 3 stay", "source": str(ds.root),
            "schema_version": ds.info["schema_version"]}


def export_hdf5(root: str | Path, out: str | Path, task: str = "B", splits: tuple[str, ...] = ("train", "val"),
                limit: int | None = None, progress: bool = True, env_split: str | None = None) -> dict:
    """Write ``out`` (atomically); returns {"demos", "steps"}. ``env_split``: the split whose
    worlds ``env_args`` builds (default the first of ``splits``)."""
    ds = DatasetReader(root)
    out = Path(out)
    if out.is_dir():
        raise DanError(f"output path {out} is a directory; give a file name like out.hdf5")
    if not out.parent.is_dir():
        raise DanError(f"output directory {out.parent} does not exist")
    rows, with_image = select_rows(ds, task, splits, limit)
    args = env_args(ds, task, env_split or splits[0])
    tmp = out.with_name(f"{TMP_PREFIX}{out.name}.{os.getpid()}")
    total = 0
    masks: dict[str, list[bytes]] = {}
    try:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            demos = iter_demos(ds, rows, task, with_image)
            for n, d in enumerate(tqdm(demos, total=len(rows), desc="export", unit="demo", disable=not progress)):
                demo = data.create_group(f"demo_{n}")
                for group in ("obs", "next_obs"):
                    g = demo.create_group(group)
                    for k, v in d[group].items():
                        g.create_dataset(k, data=v, compression="gzip" if v.ndim > 2 else None)
                T = len(d["actions"])
                acts = np.zeros((T, 4), np.float32)
                acts[np.arange(T), d["actions"]] = 1
                demo["actions"] = acts
                for k in ("rewards", "dones", "states"):
                    demo[k] = d[k]
                env = demo.create_group("env")
                for k, v in d["env"].items():
                    env[k] = v
                demo.attrs.update(d["attrs"])
                for name in MASK_NAMES.get(d["attrs"]["split"], (d["attrs"]["split"],)):
                    masks.setdefault(name, []).append(f"demo_{n}".encode())
                total += T
            data.attrs["total"] = total
            data.attrs["env_args"] = json.dumps(args)
            data.attrs["danctl_source"] = json.dumps(source_info(ds, task))
            mask = f.create_group("mask")
            for split, names in masks.items():
                mask.create_dataset(split, data=np.array(names, dtype="S"))
        os.replace(tmp, out)
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        raise DanError(f"cannot write {out}: {e.strerror or e}") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return {"demos": len(rows), "steps": total, "path": str(out)}
