"""``generate(cfg)``: build (or resume) a dataset with a spawn-safe process pool.

Determinism: a shard is a pure function of (config identity, split, shard index): its worlds,
initial beliefs and starts come from ``dan.sim.env_episodes(split, index, traj_per_env, seed)``
(the one episode source), and nothing depends on which process builds it or when.
So the bytes are identical whatever ``--workers`` is (tested).
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import json
import os
import signal
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from pathlib import Path

from tqdm import tqdm

import dan
from dan.datasets.config import GenConfig, shard_plan
from dan.datasets.index import write_index
from dan.datasets.manifest import confined
from dan.datasets.records import jsonable
from dan.datasets.schema import (CONFIG_PATH, FORMAT_NAME, IMAGE_KINDS, INFO_PATH, LOCK_PATH, SCHEMA_VERSION,
                                 SHARD_DIR, TMP_PREFIX, TRAJ_KINDS, WORKERS_LOCK_PATH, done_path, env_features,
                                 image_feature, shard_path, step_features)
from dan.datasets.shards import ShardBuilder, padding
from dan.datasets.writer import remove_stale, tree_checksum, write_json_atomic
from dan.errors import DanError

PR_SET_PDEATHSIG = 1  # linux/prctl.h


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
                remove_stale(root, p)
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
        remove_stale(root, root / done_path(split, shard))
        remove_stale(root, final)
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
        remove_stale(root, root / INFO_PATH)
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
