"""``generate(cfg)``: build (or resume) a dataset with a spawn-safe process pool.

Determinism: a shard is a pure function of (config identity, split, shard index): its worlds,
initial beliefs and starts come from ``dan.sim.env_episodes(split, index, traj_per_env, seed)``
(the one episode source), and nothing depends on which process builds it or when.
So the bytes are identical whatever ``--workers`` is (tested).
"""

from __future__ import annotations

import atexit
import ctypes
import errno
import fcntl
import json
import os
import resource
import shutil
import signal
import sys
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from tqdm import tqdm

import dan
from dan.datasets.config import GenConfig, shard_plan
from dan.datasets.index import write_index
from dan.datasets.manifest import confined
from dan.datasets.records import EnvData, jsonable, shard_arrays
from dan.datasets.schema import (CONFIG_PATH, FORMAT_NAME, IMAGE_KINDS, INFO_PATH, LOCK_PATH, SCHEMA_VERSION,
                                 SHARD_DIR, TMP_PREFIX, TRAJ_KINDS, WORKERS_LOCK_PATH, done_path, env_features,
                                 image_feature, shard_path, step_features)
from dan.datasets.writer import publish_shard, tree_checksum, write_json_atomic
from dan.errors import DanError
from dan.expert import ExpertCache, expert_trajectory
from dan.sim import env_episodes
from dan.worldgen import CATALOG

PR_SET_PDEATHSIG = 1  # linux/prctl.h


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


# The pool's worker processes each hold one builder, made by the pool initializer: the only
# process-level state, because a ProcessPoolExecutor hands a worker nothing else between jobs.
_WORKER_BUILDER: ShardBuilder | None = None


def _init_worker(queue, parent_pid: int, workers_lock: str) -> None:
    global _WORKER_BUILDER
    builder = _WORKER_BUILDER = ShardBuilder(queue.put, parent_pid)
    # A worker dies with its gen: if only the parent is killed (kill -9 of its pid, not its group),
    # the kernel kills the workers too, instead of leaving them to publish shards with no lock held.
    if sys.platform.startswith("linux"):
        try:
            zero = ctypes.c_ulong(0)  # prctl is variadic: pass the kernel's unsigned longs explicitly
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, ctypes.c_ulong(signal.SIGKILL), zero, zero,
                                                    zero)
        except (OSError, AttributeError):
            pass
    builder.exit_if_orphaned()  # the parent may have died before prctl took effect
    # Held shared for the worker's life: a later gen takes it exclusively to know no worker of an
    # earlier run is still alive (the portable half of the guarantee; prctl is Linux only).
    builder.workers_lock = open(workers_lock, "a")
    fcntl.flock(builder.workers_lock, fcntl.LOCK_SH)
    # Ctrl-C: the parent reports it; a worker just stops (its temp shard is cleaned on resume).
    signal.signal(signal.SIGINT, lambda *_: os._exit(130))


def _build_shard_in_worker(*job) -> dict:
    assert _WORKER_BUILDER is not None, "runs only in a pool worker made with _init_worker"
    return _WORKER_BUILDER.build_shard(*job)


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


# --- directory management -----------------------------------------------------------------

def prepare_dir(cfg: GenConfig) -> Path:
    """Create a new dataset dir or accept one made by the same config; refuse anything else."""
    root = Path(cfg.out)
    if root.exists() and not root.is_dir():
        raise DanError(f"{root} exists and is not a directory; choose another --out")
    cfg_file = root / CONFIG_PATH
    if root.is_dir() and any(root.iterdir()):
        if not cfg_file.is_file():
            raise DanError(f"{root} is not empty and is not a danctl dataset (no {CONFIG_PATH}); choose another --out")
        try:
            old = GenConfig.upgrade_identity(json.loads(cfg_file.read_text())["identity"])
        except (ValueError, KeyError, OSError, TypeError):
            raise DanError(f"{root}/{CONFIG_PATH} is damaged; delete {root} or choose another --out") from None
        new = jsonable(cfg.identity())
        if old != new:
            diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            raise DanError(f"{root} holds a dataset generated with a different config (differs in: "
                           f"{', '.join(diff)}); use the same options to resume, or another --out")
        return root
    try:
        (root / "meta").mkdir(parents=True, exist_ok=True)
        write_json_atomic(cfg_file, {"format": FORMAT_NAME, "schema_version": list(SCHEMA_VERSION),
                                     "identity": jsonable(cfg.identity()), "identity_hash": cfg.identity_hash()})
    except OSError as e:
        raise DanError(f"cannot create dataset directory {root}: {e.strerror}") from None
    return root


def _marker_ok(root: Path, split: str, shard: int, cfg_hash: str) -> dict | None:
    """The shard's marker if it was finished: marker present, same config, files as recorded.

    Its files are re-hashed too: one whose sha256 differs (damaged after it was finished) comes
    back with ``damaged`` set, to be rebuilt and reported rather than trusted.
    """
    mpath = confined(root, done_path(split, shard))
    try:
        marker = json.loads(mpath.read_text())
    except (OSError, ValueError):
        return None
    d = confined(root, shard_path(split, shard))
    if (not isinstance(marker, dict) or marker.get("config_hash") != cfg_hash or not d.is_dir()
            or marker.get("path") != shard_path(split, shard)):
        return None
    files = [p for p in d.rglob("*") if p.is_file()]
    if len(files) != marker.get("files") or sum(p.stat().st_size for p in files) != marker.get("bytes"):
        return None
    if tree_checksum(d)[0] != marker.get("sha256"):
        marker["damaged"] = True
    return marker


def _remove(root: Path, p: Path) -> None:
    """Remove a stale temp or unfinished shard; one line if something keeps writing into it."""
    for attempt in range(5):
        try:
            if p.is_symlink() or not p.is_dir():
                p.unlink(missing_ok=True)  # a link is removed, never followed
            else:
                shutil.rmtree(p)
            return
        except FileNotFoundError:
            return
        except OSError:  # ENOTEMPTY: a dying writer's last files arrived while we removed it
            time.sleep(0.2 * (attempt + 1))
    raise DanError(f"cannot remove {p.relative_to(root).as_posix()} under {root}: another process keeps "
                   f"writing into it; stop it and rerun the same command")


def _no_live_workers(root: Path) -> None:
    """Refuse to start while a worker of an earlier gen on ``root`` is still alive.

    Workers hold the workers' lock shared for their lives; they die with their parent (Linux),
    so a short wait covers one killed a moment ago.
    """
    with open(root / WORKERS_LOCK_PATH, "a") as f:
        for _ in range(20):
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                fcntl.flock(f, fcntl.LOCK_UN)
                return
            except BlockingIOError:
                time.sleep(0.25)
    raise DanError(f"worker processes of an earlier `danctl gen` are still writing {root}; stop them "
                   f"(`fuser -k {root / WORKERS_LOCK_PATH}`) and rerun the same command")


def _clean_unfinished(root: Path, cfg: GenConfig, plan) -> tuple[dict[tuple[str, int], dict], list[str]]:
    """Remove temp dirs, unmarked and damaged shards; return the finished shards' markers and
    the paths of the damaged ones (finished once, their bytes changed since: rebuilt)."""
    for split in cfg.split_sizes():
        d = confined(root, SHARD_DIR.format(split=split))
        d.mkdir(parents=True, exist_ok=True)
        for p in d.iterdir():
            if p.name.startswith(TMP_PREFIX):
                _remove(root, p)
    done, damaged = {}, []
    h = cfg.identity_hash()
    for split, shard, _, _ in plan:
        final = confined(root, shard_path(split, shard))  # a shard replaced by a link: one line
        m = _marker_ok(root, split, shard, h)
        if m is not None and not m.get("damaged"):
            done[(split, shard)] = m
            continue
        if m is not None:
            damaged.append(shard_path(split, shard))
        _remove(root, root / done_path(split, shard))
        _remove(root, final)
    return done, damaged


def _run(cfg: GenConfig, root: Path, todo, on_env, on_done, where=None) -> None:
    if cfg.executor == "ray":
        from dan.datasets.ray_exec import run_shards
        run_shards(cfg, root, todo, on_env, on_done, where)
        return
    identity = cfg.identity()
    workers = min(cfg.n_workers(), max(1, len(todo)))
    ctx = get_context("spawn")  # fork would copy GL and thread state; spawn is safe everywhere
    if workers == 1:
        builder = ShardBuilder(on_env)
        try:
            for split, shard, a, b in todo:
                on_done(builder.build_shard(identity, str(root), split, shard, a, b))
        finally:
            builder.close()
        return
    queue = ctx.SimpleQueue()
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                             initargs=(queue, os.getpid(), str(root / WORKERS_LOCK_PATH))) as pool:
        futures = {pool.submit(_build_shard_in_worker, identity, str(root), *job) for job in todo}
        try:
            while futures:
                finished, futures = wait(futures, timeout=0.5, return_when=FIRST_COMPLETED)
                while not queue.empty():
                    on_env(queue.get())
                for f in finished:
                    on_done(f.result())  # re-raises a worker's error here
        except BrokenProcessPool:
            raise DanError("a gen worker process died (out of memory?); rerun the same command to resume, "
                           "perhaps with fewer --workers or a smaller --shard-envs") from None
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def generate(cfg: GenConfig, progress: bool = True) -> dict:
    """Build (or resume) the dataset of ``cfg`` under ``cfg.out``; returns the manifest.
    ``progress``: a bar on stderr (not part of the config: it changes no byte written)."""
    cfg.validate()
    if cfg.executor == "ray":  # the cluster first: one that cannot be started or reached writes nothing
        from dan.datasets.ray_exec import cluster
        with cluster(cfg) as where:
            return _generate(cfg, where, progress)
    return _generate(cfg, progress=progress)


def _generate(cfg: GenConfig, where=None, progress: bool = True) -> dict:
    root = prepare_dir(cfg)
    lock = open(root / LOCK_PATH, "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise DanError(f"another `danctl gen` is writing {root}; wait for it to finish") from None
    try:
        return _generate_locked(cfg, root, where, progress)
    except KeyboardInterrupt:
        raise DanError(f"interrupted; finished shards are kept, rerun the same command to resume {root}") from None
    except OSError as e:
        if e.errno in (errno.ENOSPC, errno.EDQUOT) or "No space left" in str(e):  # pyarrow drops errno
            raise DanError(f"disk full while writing {root}; free space and rerun the same command to resume") from None
        raise
    finally:
        lock.close()


def _generate_locked(cfg: GenConfig, root: Path, where=None, progress: bool = True) -> dict:
    t0 = time.perf_counter()
    plan = shard_plan(cfg)
    _no_live_workers(root)  # before touching temp shards: none may still be written into
    done, damaged = _clean_unfinished(root, cfg, plan)
    todo = [job for job in plan if (job[0], job[1]) not in done]
    kept = len(done)
    if todo:  # a finished dataset that lost or damaged a shard is unfinished until it is rebuilt
        _remove(root, root / INFO_PATH)
    total_envs = sum(b - a for _, _, a, b in plan)
    resumed = sum(b - a for s, i, a, b in plan if (s, i) in done)
    frames = 0
    bar = tqdm(total=total_envs, initial=resumed, unit="env", desc=f"gen {root.name}", dynamic_ncols=True,
               disable=not progress)
    stats = []

    def on_env(n_frames: int, n_envs: int = 1) -> None:
        nonlocal frames
        frames += n_frames
        bar.update(n_envs)
        bar.set_postfix(frames_per_s=f"{frames / max(1e-9, time.perf_counter() - t0):.0f}",
                        shards=f"{len(done)}/{len(plan)}", refresh=False)

    def on_done(marker: dict) -> None:
        done[(marker["split"], marker["shard"])] = marker
        stats.append(marker.get("stats", {}))

    try:
        _run(cfg, root, todo, on_env, on_done, where)
    finally:
        bar.close()
    markers = [done[(s, i)] for s, i, _, _ in plan]
    return finalize(cfg, root, markers, {
        "wall_s_last_run": time.perf_counter() - t0, "envs_built_last_run": total_envs - resumed,
        "frames_built_last_run": frames, "shards_kept_verified": kept, "shards_rebuilt_damaged": damaged,
        "peak_rss_mb_max": max((s.get("peak_rss_mb", 0.0) for s in stats), default=None),
        "worker_nice_max": max((s.get("nice", 0) for s in stats), default=None)})


def finalize(cfg: GenConfig, root: Path, markers: list[dict], stats: dict | None = None) -> dict:
    """Publish the index, then the manifest (last: its presence means the dataset is complete)."""
    write_index(root, markers)
    info = manifest(cfg, markers)
    info["stats"] = stats or {}
    write_json_atomic(Path(root) / INFO_PATH, info)
    return info


def manifest(cfg: GenConfig, markers: list[dict]) -> dict:
    """meta/info.json: schema, config, package version, features, shards with checksums."""
    n = cfg.world.size
    mf, mr = padding(cfg)
    features = {f"envs/{k}": {"dtype": f.dtype, "shape": list(f.shape), "doc": f.doc}
                for k, f in env_features(n, cfg.traj_per_env, mf, mr).items()}
    for k, f in step_features(n).items():
        features[f"{{kind}}/data/{k}"] = {"dtype": f.dtype, "shape": list(f.shape), "doc": f.doc}
    if cfg.images:
        f = image_feature(cfg.camera)
        features["{BC,D}/data/image"] = {"dtype": f.dtype, "shape": list(f.shape), "doc": f.doc}
    splits = {}
    for split, n_envs in cfg.split_sizes().items():
        ms = [m for m in markers if m["split"] == split]
        splits[split] = {"n_envs": n_envs, "n_shards": len(ms),
                         "n_steps": {k: sum(m["n_steps"][k] for m in ms) for k in TRAJ_KINDS},
                         "n_frames": sum(m["n_frames"] for m in ms)}
    shards = [{k: m[k] for k in ("split", "shard", "path", "env_start", "env_stop", "sha256", "bytes", "files",
                                 "n_steps", "n_frames")} for m in markers]
    return {"format": FORMAT_NAME, "schema_version": list(SCHEMA_VERSION), "package_version": dan.__version__,
            "config": jsonable(cfg.identity()), "config_hash": cfg.identity_hash(),
            "images": cfg.images, "image_kinds": list(IMAGE_KINDS) if cfg.images else [],
            "camera": cfg.camera.as_dict(), "scene": cfg.scene.as_dict(),
            "traj_kinds": list(TRAJ_KINDS), "grid": n, "n_states": 4 * n * n, "traj_per_env": cfg.traj_per_env,
            "splits": splits, "features": features, "shards": shards}
