"""``danctl check`` (schema, counts, checksums) and ``danctl info`` (a summary)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from dan.datasets.reader import DatasetReader
from dan.datasets.schema import TRAJ_KINDS, render_settings, step_features
from dan.datasets.writer import tree_checksum
from dan.errors import DanError


def _decodes(ds: DatasetReader, split: str, shard: int, path: str, n_rows: int) -> None:
    """Decode every chunk of one array (through the reader: damage is a DanError naming the shard).

    The checksum covers the bytes; this covers a damaged chunk whose checksum was remade too.
    """
    step = max(1, DECODE_ROWS)
    for a in range(0, max(1, n_rows), step):
        ds.read(split, shard, path, slice(a, a + step))


DECODE_ROWS = 4096  # rows per read while decoding (images: ~40 MB)


def _check_shard(ds: DatasetReader, entry: dict) -> str | None:
    """None if the shard is sound, else why not (one phrase)."""
    split, shard = entry["split"], entry["shard"]
    path = ds.shard_dir(split, shard)
    if not path.is_dir():
        return "missing"
    digest, nbytes, nfiles = tree_checksum(path)
    if digest != entry["sha256"]:
        return f"checksum mismatch ({nfiles} files, {nbytes} bytes; manifest: {entry['files']}, {entry['bytes']})"
    ds.mark_verified(split, shard)
    n = ds.info["grid"]
    n_env = entry["env_stop"] - entry["env_start"]
    for name, spec in ds.info["features"].items():
        if not name.startswith("envs/"):
            continue
        meta = ds.array_meta(split, shard, name)
        if meta is None:
            return f"{name} is missing"
        want = ((n_env, *spec["shape"]), spec["dtype"])
        if meta != want:
            return f"{name} has shape {meta[0]} {meta[1]}, expected {want[0]} {want[1]}"
        _decodes(ds, split, shard, name, n_env)
    if not np.array_equal(ds.read(split, shard, "envs/env_index"), np.arange(entry["env_start"], entry["env_stop"])):
        return "envs/env_index disagrees with the manifest's env range"
    for kind in TRAJ_KINDS:
        ds.shard_rows(split, shard, kind)  # the index's rows equal the shard's own episode table
        ends = ds.read(split, shard, f"{kind}/meta/episode_ends")
        features = dict(step_features(n))
        if ds.has_images(kind):
            features["image"] = None
        for name, f in features.items():
            meta = ds.array_meta(split, shard, f"{kind}/data/{name}")
            shape = (int(ends[-1]), *(render_settings(ds.info).camera.image_shape if f is None else f.shape))
            dtype = "uint8" if f is None else f.dtype
            if meta != (shape, dtype):
                got = "missing" if meta is None else f"shape {meta[0]} {meta[1]}"
                return f"{kind}/data/{name} is {got}, expected {shape} {dtype}"
            _decodes(ds, split, shard, f"{kind}/data/{name}", shape[0])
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
            why = _check_shard(ds, entry)
        except DanError as e:
            why = str(e).removeprefix(f"{ds.root}: ")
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
    rs = render_settings(ds.info)
    out["camera"] = rs.camera.as_dict() if rs.recorded else None  # None: v1.0, not recorded (v1.0 defaults)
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
    if info["images"]:
        c = info.get("camera")
        lines.append(f"  camera: {c['width']} x {c['image_height']}, fovy {c['fovy_deg']}°, pitch {c['pitch_deg']}°, "
                     f"{c['height']} m up" if c else "  camera: not recorded (schema v1.0: rendered with the v1.0 "
                     "default camera)")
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
