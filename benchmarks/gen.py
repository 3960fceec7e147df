"""Envs/s and frames/s of `danctl gen` at 1 and 2 workers; extrapolated 10k wall time.

    python benchmarks/gen.py [--envs 40] [--shard-envs 20] [--workers 1 2] [--solver search|rollout] [--out bench_gen.json]

Claim: `danctl gen --envs 10000` (10,000 train + 1,000 val + 500 test500 envs,
5 trajectories each, about four million frames) takes <= 45 minutes on a 2-core machine, with
peak RSS per worker <= 1 GiB. Each run builds a fresh dataset of ``--envs`` train envs (no
val/test beyond one env each) in a temp dir; the time per env is split into the expert,
rendering and storage by a single-process profile of a few envs.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

from dan.datasets import GenConfig, generate
from dan.expert import SolverConfig

FULL_ENVS = 10_000 + 1_000 + 500


def _breakdown(n: int, solver: SolverConfig) -> dict:
    """Seconds per env of expert / rendering / storage, in this process (one core)."""
    import dan.datasets.shards as G
    from dan.datasets.records import shard_arrays
    from dan.datasets.writer import publish_shard

    cfg = GenConfig(envs=n, shard_envs=n, solver=solver)
    t = {"expert": 0.0, "render": 0.0}
    orig = G.expert_trajectory

    def timed_expert(*a, **k):
        t0 = time.perf_counter()
        try:
            return orig(*a, **k)
        finally:
            t["expert"] += time.perf_counter() - t0

    G.expert_trajectory = timed_expert  # measurement only: wraps the real expert
    try:
        renderer = G.ShardBuilder().renderer(cfg)  # one per process, as a gen worker holds it
        G.build_env(cfg, "train", 10_000, renderer)  # warm the renderer and imports
        t["expert"] = 0.0
        t0 = time.perf_counter()
        envs = [G.build_env(cfg, "train", i, renderer) for i in range(n)]
        build = time.perf_counter() - t0
    finally:
        G.expert_trajectory = orig
    t["render"] = build - t["expert"]  # worlds, beliefs and rendering
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "shards/train").mkdir(parents=True)
        t0 = time.perf_counter()
        arrays, attrs, eps, rows = shard_arrays(envs, cfg.traj_per_env, True, "train", 0, *G.padding(cfg))
        publish_shard(Path(d), "train", 0, arrays, attrs, {})
        t["storage"] = time.perf_counter() - t0
    return {k: v / n for k, v in t.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=40)
    ap.add_argument("--shard-envs", type=int, default=20)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--no-images", action="store_true")
    ap.add_argument("--solver", default="search", help="B/C expert solve at b0: search | rollout")
    ap.add_argument("--gap", type=float, default=1e-2, help="search: relative bound gap at b0 (gen's default)")
    ap.add_argument("--breakdown", type=int, default=6, help="envs profiled in-process (0: skip)")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    res = {"envs": args.envs, "shard_envs": args.shard_envs, "images": not args.no_images, "solver": args.solver, "gap": args.gap,
           "cpus": os.cpu_count(), "runs": {}}
    for w in args.workers:
        d = Path(tempfile.mkdtemp(prefix="bench_gen_"))
        try:
            cfg = GenConfig(envs=args.envs, val=1, test=1, out=d / "ds", workers=w, shard_envs=args.shard_envs,
                            images=not args.no_images, solver=SolverConfig(solver=args.solver, epsilon=args.gap))
            t0 = time.perf_counter()
            info = generate(cfg)
            wall = time.perf_counter() - t0
            n = args.envs + 2
            frames = sum(s["n_frames"] for s in info["splits"].values())
            size = sum(s["bytes"] for s in info["shards"])
            r = {"wall_s": wall, "envs_per_s": n / wall, "frames_per_s": frames / wall, "frames_per_env": frames / n,
                 "bytes_per_env": size / n, "peak_rss_mb_per_worker": info["stats"]["peak_rss_mb_max"],
                 "extrapolated_10k_min": FULL_ENVS / (n / wall) / 60,
                 "extrapolated_10k_frames": FULL_ENVS * frames / n,
                 "extrapolated_10k_gib": FULL_ENVS * size / n / 2**30}
            res["runs"][str(w)] = r
            print(f"workers={w}: {r['envs_per_s']:.2f} envs/s, {r['frames_per_s']:.0f} frames/s, "
                  f"{r['frames_per_env']:.0f} frames/env, peak RSS/worker {r['peak_rss_mb_per_worker']:.0f} MiB "
                  f"-> gen --envs 10000 ({FULL_ENVS} envs, {r['extrapolated_10k_frames'] / 1e6:.1f}M frames, "
                  f"{r['extrapolated_10k_gib']:.1f} GiB) in {r['extrapolated_10k_min']:.0f} min")
        finally:
            shutil.rmtree(d, ignore_errors=True)
    if args.breakdown:
        res["seconds_per_env"] = b = _breakdown(args.breakdown, SolverConfig(solver=args.solver, epsilon=args.gap))
        print("per env, one process: " + ", ".join(f"{k} {v:.3f} s" for k, v in b.items()))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
