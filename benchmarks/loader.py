"""Windows/s of our BPTT loader vs naive per-segment zarr reads, in the same run.

    python benchmarks/loader.py [--data DIR] [--envs 12] [--task C] [--batch 32] [--naive-traj 300] [--out bench_loader.json]

A window is one (trajectory, segment) pair: L consecutive steps of every per-step array
(image included for C/D). "naive" opens each shard once and reads every window of every
trajectory with its own zarr slice per array (what a map-style dataset indexing single
segments would do); "ours" is ``TrajectorySegments`` (whole-shard decodes, chunk-aware
batches), in-process and with ``DataLoader(num_workers=2)``. Without ``--data`` a small
dataset is generated first (not timed).
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import zarr
from torch.utils.data import DataLoader

from dan.datasets import DatasetReader, GenConfig, generate
from dan.datasets.loaders import STEP_KEYS, TrajectorySegments, segments
from dan.sim import task_spec
from dan.training.config import TASK_BPTT


def naive(root: Path, split: str, task: str, L: int, max_traj: int) -> tuple[int, float]:
    ds = DatasetReader(root)
    ep, kind = ds.episodes, task_spec(task).traj_kind
    keys = STEP_KEYS + (("image",) if task in ("C", "D") else ())
    t0 = time.perf_counter()
    windows = 0
    groups: dict[int, zarr.Group] = {}
    for r in ds.episode_rows(split, task)[:max_traj]:
        shard = int(ep["shard"][r])
        if shard not in groups:
            groups[shard] = zarr.open_group(str(root / f"shards/{split}/shard-{shard:05d}.zarr"), mode="r")
        g = groups[shard]
        a, n = int(ep["offset"][r]), int(ep["length"][r])
        for t in range(0, n, L):
            for k in keys:
                _ = g[f"{kind}/data/{k}"][a + t:a + min(n, t + L)]
            windows += 1
    return windows, time.perf_counter() - t0


def ours(root: Path, split: str, task: str, L: int, batch: int, workers: int) -> tuple[int, float]:
    ds = TrajectorySegments(root, split, task, batch_size=batch, segment_len=L)  # checksums included
    it = DataLoader(ds, batch_size=None, num_workers=workers) if workers else ds
    t0 = time.perf_counter()
    windows = 0
    for b in it:
        for seg in segments(b, L):
            windows += int(seg["mask"].any(1).sum())  # windows holding at least one real step
    return windows, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="")
    ap.add_argument("--envs", type=int, default=12)
    ap.add_argument("--task", default="C")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--naive-traj", type=int, default=300, help="trajectories the (slow) naive reader times")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    tmp = None
    root = Path(args.data) if args.data else None
    if root is None:
        tmp = Path(tempfile.mkdtemp(prefix="bench_loader_"))
        root = tmp / "ds"
        generate(GenConfig(envs=args.envs, val=1, test=1, shard_envs=max(1, args.envs // 2), out=root))
    try:
        L = TASK_BPTT[args.task]                      # the e2e rows' BPTT length (training's default)
        res = {"data": str(root), "task": args.task, "segment_len": L, "batch": args.batch}
        n_naive, t_naive = naive(root, "train", args.task, L, args.naive_traj)
        res["naive_windows_per_s"] = n_naive / t_naive
        for w in (0, 2):
            n, t = ours(root, "train", args.task, L, args.batch, w)
            res[f"ours_workers{w}_windows_per_s"] = n / t
        res["windows"] = n
        print(f"task {args.task}, {n} windows of {L} steps (naive timed on {n_naive}): "
              f"naive {res['naive_windows_per_s']:.0f}/s, "
              f"ours {res['ours_workers0_windows_per_s']:.0f}/s in-process "
              f"({res['ours_workers0_windows_per_s'] / res['naive_windows_per_s']:.0f}x), "
              f"{res['ours_workers2_windows_per_s']:.0f}/s with 2 DataLoader workers")
        if args.out:
            Path(args.out).write_text(json.dumps(res, indent=1))
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
