"""One shard built from nothing but (config identity, split, shard index): its environments
(worlds, beliefs, expert trajectories, images), their arrays, verified and published.

Every executor runs this code: gen's own process pool (:mod:`dan.datasets.generator`) and Ray
tasks (:mod:`dan.datasets.ray_exec`); neither knows the other.
"""

from __future__ import annotations

import atexit
import os
import resource
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from dan.datasets.config import GenConfig
from dan.datasets.records import EnvData, shard_arrays
from dan.datasets.schema import IMAGE_KINDS, TRAJ_KINDS
from dan.datasets.writer import publish_shard
from dan.expert import ExpertCache, expert_trajectory
from dan.sim import env_episodes
from dan.worldgen import CATALOG


class ShardBuilder:
    """What one process needs to build shards: where its per-env progress goes, its renderer
    (one per process, made on first use and remade if the render settings change) and, in a
    pool worker, the pid of the gen that started it and its hold on the workers' lock."""

    def __init__(self, progress: Callable[[int], None] | None = None, parent_pid: int | None = None):
        self.progress = progress
        self.parent_pid = parent_pid
        self.workers_lock = None
        self._renderer = None
        self._settings: tuple | None = None

    def renderer(self, cfg: GenConfig):
        if self._renderer is None or self._settings != (cfg.camera, cfg.scene):
            from dan.render import CameraRenderer
            self.close()
            self._renderer, self._settings = CameraRenderer(cfg.camera, cfg.scene), (cfg.camera, cfg.scene)
            atexit.register(self._renderer.close)  # its GL context must be released before interpreter teardown
        return self._renderer

    def exit_if_orphaned(self) -> None:
        """In a worker: stop at once if the gen that started it is gone (before writing anything more)."""
        if self.parent_pid is not None and os.getppid() != self.parent_pid:
            os._exit(1)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = None

    def build_shard(self, identity: dict, root: str, split: str, shard: int, start: int, stop: int) -> dict:
        return build_shard(identity, root, split, shard, start, stop, self)


def padding(cfg: GenConfig) -> tuple[int, int]:
    """(max furniture pieces, max rectangles per piece) that the env arrays are padded to."""
    return cfg.world.furniture_max, max(len(t.rects) for t in CATALOG)


def build_env(cfg: GenConfig, split: str, index: int, renderer=None) -> EnvData:
    """World, beliefs, the three kinds of expert trajectories, and their images, of one env.
    ``renderer``: a ``CameraRenderer`` with ``cfg``'s camera to reuse (default: a one-off one)."""
    eps = env_episodes(split, index, cfg.traj_per_env, cfg.seed, cfg.belief, cfg.world)
    world, beliefs, starts = eps.world, eps.beliefs, eps.starts
    cache = ExpertCache(world)  # the world's MDP and set-belief tables, shared by its trajectories
    trajs = {kind: [expert_trajectory(world, kind, b, int(s), expert=cfg.expert, max_steps=cfg.max_steps,
                                      config=cfg.solver, bounds=cfg.d_bounds, cache=cache)
                    for b, s in zip(beliefs, starts)] for kind in TRAJ_KINDS}
    images = None
    if cfg.images:
        # An image is a function of (world, state): render each distinct state once.
        seen = np.unique(np.concatenate([np.asarray(t.states[:-1]) for k in IMAGE_KINDS for t in trajs[k]]))
        if renderer is None:
            from dan.render import render_views
            views = render_views(world, seen, cfg.camera, cfg.scene)
        else:
            renderer.set_world(world)
            views = renderer.render(seen)
        images = {k: [views[np.searchsorted(seen, np.asarray(t.states[:-1]))] for t in trajs[k]] for k in IMAGE_KINDS}
    return EnvData(split=split, index=index, world=world, beliefs=beliefs, starts=starts, trajs=trajs, images=images)


def build_shard(identity: dict, root: str, split: str, shard: int, start: int, stop: int,
                builder: ShardBuilder | None = None) -> dict:
    """Build, verify and publish one shard; returns its done marker."""
    cfg = GenConfig.from_identity(identity, out=Path(root))
    builder = builder or ShardBuilder()
    renderer = builder.renderer(cfg) if cfg.images else None
    t0 = time.perf_counter()
    envs = []
    for i in range(start, stop):
        builder.exit_if_orphaned()
        envs.append(build_env(cfg, split, i, renderer))
        if builder.progress is not None:  # per-env progress for the parent's bar
            imgs = envs[-1].images
            builder.progress(sum(len(x) for v in imgs.values() for x in v) if imgs else 0)
    t_build = time.perf_counter() - t0
    arrays, attrs, episodes, env_rows = shard_arrays(envs, cfg.traj_per_env, cfg.images, split, shard, *padding(cfg))
    del envs  # their images have moved into ``arrays`` (streamed into the store, piece by piece)
    n_steps = {k: int(arrays[f"{k}/meta/episode_ends"][-1]) for k in TRAJ_KINDS}
    n_frames = sum(len(p) for k in IMAGE_KINDS for p in arrays.get(f"{k}/data/image", []))
    marker = {"config_hash": cfg.identity_hash(), "env_start": start, "env_stop": stop, "n_steps": n_steps,
              "n_frames": n_frames, "episodes": episodes, "envs": env_rows}
    builder.exit_if_orphaned()  # never publish for a gen that is gone: its successor may be writing this shard
    marker = publish_shard(Path(root), split, shard, arrays, attrs, marker)
    marker["stats"] = {"build_s": t_build, "total_s": time.perf_counter() - t0,
                       "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                       "nice": os.nice(0),  # the builder's priority (Ray raises its workers' unless told not to)
                       "solve_s": float(sum(e["solve_time"] for e in episodes))}
    return marker


__all__ = ["ShardBuilder", "padding", "build_env", "build_shard"]
