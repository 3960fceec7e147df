"""``danctl check`` (schema, counts, checksums) and ``danctl info`` (a summary)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from dan.datasets.reader import DatasetReader
from dan.datasets.schema import IMAGE_SHAPE, TRAJ_KINDS, step_features
from dan.datasets.writer import tree_checksum
from dan.errors import DanError


def _check_shard(ds: DatasetReader, entry: dict, episodes: dict[str, np.ndarray]) -> str | None:
    """None if the shard is sound, else why not (one phrase)."""
    path = ds.root / entry["path"]
    if not path.is_dir():
        return "missing"
    digest, nbytes, nfiles = tree_checksum(path)
    if digest != entry["sha256"]:
        return f"checksum mismatch ({nfiles} files, {nbytes} bytes; manifest: {entry['files']}, {entry['bytes']})"
    ds._verified.add((entry["split"], entry["shard"]))
    n = ds.info["grid"]
    sel = (episodes["split"] == entry["split"]) & (episodes["shard"] == entry["shard"])
    n_env = entry["env_stop"] - entry["env_start"]
    g = ds.shard(entry["split"], entry["shard"])
    for name, spec in ds.info["features"].items():
        if not name.startswith("envs/"):
            continue
        if name not in g:
            return f"{name} is missing"
        arr = g[name]
        if str(arr.dtype) != spec["dtype"] or tuple(arr.shape) != (n_env, *spec["shape"]):
            return f"{name} has shape {arr.shape} {arr.dtype}, expected {(n_env, *spec['shape'])} {spec['dtype']}"
    if not np.array_equal(g["envs/env_index"][...], np.arange(entry["env_start"], entry["env_stop"])):
        return "envs/env_index disagrees with the manifest's env range"
    for kind in TRAJ_KINDS:
        rows = np.flatnonzero(sel & (episodes["task"] == kind))
        if len(rows) != n_env * ds.info["traj_per_env"]:
            return f"index has {len(rows)} {kind} episodes, expected {n_env * ds.info['traj_per_env']}"
        ends = ds.read(entry["split"], entry["shard"], f"{kind}/meta/episode_ends")
        lengths = episodes["length"][rows]
        if not np.array_equal(ends, np.cumsum(lengths)) or not np.array_equal(episodes["offset"][rows], ends - lengths):
            return f"{kind} episode ends disagree with the index"
        features = dict(step_features(n))
        if ds.has_images(kind):
            features["image"] = None
        for name, f in features.items():
            arr = g[f"{kind}/data/{name}"]
            shape = (int(ends[-1]), *(IMAGE_SHAPE if f is None else f.shape))
            if tuple(arr.shape) != shape or (f is not None and str(arr.dtype) != f.dtype):
                return f"{kind}/data/{name} has shape {arr.shape} {arr.dtype}, expected {shape}"
        if int(ends[-1]) != entry["n_steps"][kind]:
            return f"{kind} has {int(ends[-1])} steps, manifest says {entry['n_steps'][kind]}"
    return None


def check_dataset(root: str | Path, progress: bool = True) -> dict:
    """Verify the whole dataset; raise DanError naming every bad shard. Returns counts."""
    ds = DatasetReader(root, verify=False)
    ep = ds.episodes
    expected_eps = sum(s["n_envs"] for s in ds.info["splits"].values()) * ds.info["traj_per_env"] * len(TRAJ_KINDS)
    if len(ep["env"]) != expected_eps:
        raise DanError(f"{ds.root}: index/episodes.parquet has {len(ep['env'])} rows, expected {expected_eps}")
    n_envs = sum(s["n_envs"] for s in ds.info["splits"].values())
    if len(ds.envs["env"]) != n_envs:
        raise DanError(f"{ds.root}: index/envs.parquet has {len(ds.envs['env'])} rows, expected {n_envs}")
    expected_shards = {split: s["n_shards"] for split, s in ds.info["splits"].items()}
    for split, k in expected_shards.items():
        if len(ds.shards_of(split)) != k:
            raise DanError(f"{ds.root}: manifest lists {len(ds.shards_of(split))} {split} shards, expected {k}")
    bad = []
    for entry in tqdm(ds.info["shards"], desc="check", unit="shard", disable=not progress):
        try:
            why = _check_shard(ds, entry, ep)
        except DanError as e:
            why = str(e)
        if why:
            bad.append(f"{entry['path']}: {why}")
    if bad:
        more = f" (and {len(bad) - 3} more)" if len(bad) > 3 else ""
        raise DanError(f"{ds.root}: {len(bad)} corrupted shard(s): {'; '.join(bad[:3])}{more}")
    return {"shards": len(ds.info["shards"]), "episodes": len(ep["env"]),
            "bytes": sum(s["bytes"] for s in ds.info["shards"])}


def dataset_info(root: str | Path) -> dict:
    """Envs, trajectories, steps, frames, sizes and expert statistics per split and kind."""
    ds = DatasetReader(root, verify=False)
    ep = ds.episodes
    out = {"root": str(ds.root), "schema_version": ds.info["schema_version"],
           "package_version": ds.info["package_version"], "expert": ds.info["config"]["expert"],
           "seed": ds.info["config"]["seed"], "images": ds.info["images"],
           "bytes": sum(s["bytes"] for s in ds.info["shards"]), "files": sum(s["files"] for s in ds.info["shards"]),
           "shards": len(ds.info["shards"]), "splits": {}}
    order = [s for s in ("train", "val", "test500") if s in ds.info["splits"]]  # JSON keys come back sorted
    for split in order + sorted(set(ds.info["splits"]) - set(order)):
        s = ds.info["splits"][split]
        kinds = {}
        for kind in TRAJ_KINDS:
            m = (ep["split"] == split) & (ep["task"] == kind)
            if not m.any():
                continue
            L = ep["length"][m]
            kinds[kind] = {"episodes": int(m.sum()), "steps": int(L.sum()), "mean_length": float(L.mean()),
                           "success": float(ep["success"][m].mean()),
                           "discounted_return": float(ep["discounted_return"][m].mean()),
                           "collision_rate": float((ep["n_collisions"][m] > 0).mean()),
                           "unexpected_steps": int(ep["n_unexpected"][m].sum()),
                           "solve_s_mean": _finite_mean(ep["solve_time"][m])}  # None: not solved at b0 (D by default)
            lo, hi = ep["lower_bound"][m], ep["upper_bound"][m]
            kinds[kind]["bound_gap_mean"] = _finite_mean(hi - lo)
            kinds[kind]["bound_gap_rel_mean"] = _finite_mean((hi - lo) / np.maximum(np.abs(lo), 1e-9))
        size = sum(sh["bytes"] for sh in ds.info["shards"] if sh["split"] == split)
        out["splits"][split] = {"envs": s["n_envs"], "frames": s["n_frames"], "bytes": size, "kinds": kinds}
    return out


def _finite_mean(x: np.ndarray) -> float | None:
    """Mean over the finite entries; None when there are none (NaN is not valid JSON)."""
    x = x[np.isfinite(x)]
    return float(x.mean()) if len(x) else None


def format_info(info: dict) -> str:
    """A short human-readable table of :func:`dataset_info`."""
    lines = [f"{info['root']}: schema v{'.'.join(map(str, info['schema_version']))}, danctl "
             f"{info['package_version']}, expert {info['expert']}, seed {info['seed']}, images "
             f"{'yes' if info['images'] else 'no'}; {info['shards']} shards, {info['files']} files, "
             f"{info['bytes'] / 2**20:.1f} MiB"]
    for split, s in info["splits"].items():
        lines.append(f"  {split}: {s['envs']} envs, {s['frames']} image frames, {s['bytes'] / 2**20:.1f} MiB")
        for kind, k in s["kinds"].items():
            lines.append(f"    {kind:>2}: {k['episodes']} traj, {k['steps']} steps (mean {k['mean_length']:.1f}), "
                         f"success {100 * k['success']:.1f}%, disc. return {k['discounted_return']:.2f}, "
                         f"collisions {100 * k['collision_rate']:.1f}%, unexpected steps {k['unexpected_steps']}"
                         + (f", solve {k['solve_s_mean'] * 1000:.1f} ms/traj" if k["solve_s_mean"] is not None else "")
                         + (f", bound gap {k['bound_gap_mean']:.3f} ({100 * k['bound_gap_rel_mean']:.2f}%)"
                            if k["bound_gap_mean"] is not None else ""))
    return "\n".join(lines)
