"""Scaling out: `danctl gen` with the Ray executor vs the process pool, and DDP
training at 1 vs 2 processes, each pair in one run. One command for a quiet window (defaults:
about 4 min wall on a quiet 2-core machine, README):

    python benchmarks/scale.py --out bench_scale.json
        [--envs 12] [--shard-envs 3] [--workers 2] [--repeats 2] [--arch A4] [--train-batches 8]
        [--train-epochs 2] [--nproc 1 2] [--hogs 0] [--ray-nice15] [--cold-runtime-env] [--skip-cold] [--skip-ddp]

Gen: frames/s of `danctl gen --executor ray` (a local Ray cluster with ``--workers`` CPUs) vs
the process pool with the same workers, on the same config (images on), runs alternating pool,
ray-warm, ray-cold ``--repeats`` times, the bytes of every run checked equal. Warm: a cluster
started before the clock starts (as one joined with ``--address``; its tasks carry a
runtime_env); cold: the gen starts and stops its own cluster (what ``--executor ray`` alone
does), ray.init and the workers' start inside the clock. Each run's CPU seconds count the
driver, its workers and a warm cluster's daemons; an idle cluster's own CPU use is measured once.
``--cold-runtime-env`` adds the cold start as it was before the local cluster's workers inherited
the tasks' environment (ray.init, then tasks with a runtime_env); ``--ray-nice15`` a warm run at
Ray's default worker niceness (15); ``--hogs N`` N busy loops at niceness 0 during the gen runs
(a reproducible stand-in for other jobs).

DDP: `danctl train --arch A4 --update trajectory` on the generated dataset, ``--train-batches``
batches per epoch, ``--train-epochs`` epochs, at each ``--nproc`` (1: one plain process; more:
torchrun --standalone, gloo on CPU). Every process count trains the same global batch (checked:
the runs' recorded batch size and world size), so the weights agree (their largest difference
is printed); samples (trajectories) per second come from the run's own ``epoch_s`` (training
and validation of the epoch, no start-up).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dan.datasets import GenConfig, generate  # noqa: E402
from dan.datasets.schema import INFO_PATH  # noqa: E402


def _shards(root: Path) -> dict[str, str]:
    return {s["path"]: s["sha256"] for s in json.loads((root / INFO_PATH).read_text())["shards"]}


def _cpu_s() -> float:
    """CPU seconds of this process, its live descendants and its reaped children: a pool's workers
    are reaped by the end of a gen; a warm cluster's daemons and workers are still alive."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return _tree_cpu_s() + ru.ru_utime + ru.ru_stime


def _gen(root: Path, args, executor: str, own_cluster: bool = False) -> dict:
    """One gen, timed; ``own_cluster``: start and stop a local cluster inside the clock (the cold
    start before the gen's own cluster inherited the tasks' environment)."""
    import ray

    cfg = GenConfig(envs=args.envs, val=args.val, test=1, shard_envs=args.shard_envs, workers=args.workers,
                    out=root, executor=executor)
    c0, t0 = _cpu_s(), time.perf_counter()
    if own_cluster:
        _ray_init(args.workers)
    try:
        info = generate(cfg)
    finally:
        if own_cluster:
            ray.shutdown()
    wall, cpu = time.perf_counter() - t0, _cpu_s() - c0
    frames = info["stats"]["frames_built_last_run"]
    return {"wall_s": wall, "cpu_s": cpu, "frames": frames, "frames_per_s": frames / wall, "shards": _shards(root)}


def _ray_init(workers: int) -> float:
    """A local cluster as the executor starts one (retried if Ray's fixed 30 s raylet wait is missed
    on a busy machine); returns the seconds it took."""
    import ray

    t0 = time.perf_counter()
    for attempt in range(3):
        try:
            ray.init(num_cpus=workers, object_store_memory=256 * 2**20, include_dashboard=False, log_to_driver=False)
            return time.perf_counter() - t0
        except Exception as e:
            ray.shutdown()
            if "timed out" not in str(e).lower() or attempt == 2:
                raise
    raise AssertionError("unreachable")


_HOGS: set[int] = set()  # --hogs' busy loops: children of ours, but not the cluster's


def _tree_cpu_s() -> float:
    """CPU seconds so far of this process and its live descendants (a local Ray cluster's daemons
    and workers are ours: ray.init starts them as children)."""
    tick = os.sysconf("SC_CLK_TCK")
    procs = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                st = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            procs[int(d)] = (int(st[1]), (int(st[11]) + int(st[12])) / tick)
    todo, total = [os.getpid()], 0.0
    while todo:
        p = todo.pop()
        total += procs.get(p, (0, 0.0))[1]
        todo += [c for c, (pp, _) in procs.items() if pp == p and c not in _HOGS]
    return total


KINDS = ("pool", "ray_warm", "ray_cold", "ray_cold_runtime_env", "ray_warm_nice15")


def bench_gen(args, tmp: Path) -> tuple[dict, Path]:
    import ray

    wanted = {"pool": True, "ray_warm": True, "ray_cold": not args.skip_cold,
              "ray_cold_runtime_env": args.cold_runtime_env, "ray_warm_nice15": args.ray_nice15}
    runs: dict[str, list[dict]] = {k: [] for k in KINDS if wanted[k]}
    keep = None
    idle = None
    init_s = []
    for rep in range(args.repeats):
        for kind in runs:
            root = tmp / f"gen-{kind}-{rep}"
            if kind == "ray_warm_nice15":
                os.environ["RAY_worker_niceness"] = "15"  # the executor passes it on to its tasks
            if kind.startswith("ray_warm"):
                init_s.append(_ray_init(args.workers))
                if idle is None:  # what an idle cluster's daemons cost (once, after it settled)
                    time.sleep(5)
                    c0, t0 = _tree_cpu_s(), time.perf_counter()
                    time.sleep(10)
                    idle = (_tree_cpu_s() - c0) / (time.perf_counter() - t0)
                    print(f"idle local Ray cluster: {idle:.3f} CPU s per s", flush=True)
            try:
                r = _gen(root, args, "local" if kind == "pool" else "ray", own_cluster=kind == "ray_cold_runtime_env")
            finally:
                if kind.startswith("ray_warm"):
                    ray.shutdown()
                os.environ.pop("RAY_worker_niceness", None)
            runs[kind].append(r)
            cold = kind.startswith("ray_cold")
            cpu = "" if cold else f", {r['cpu_s']:.1f} CPU s"  # a stopped cluster's workers: not counted
            print(f"gen {kind:20s} rep {rep}: {r['frames']} frames in {r['wall_s']:.1f} s = "
                  f"{r['frames_per_s']:.1f} frames/s{cpu}", flush=True)
            if keep is None:
                keep = root
            else:
                shutil.rmtree(root)
    ref = runs["pool"][0]["shards"]
    assert all(r["shards"] == ref for rs in runs.values() for r in rs), "every run wrote the same bytes"
    out = {}
    for kind, rs in runs.items():
        frames, wall = sum(r["frames"] for r in rs), sum(r["wall_s"] for r in rs)
        out[kind] = {"frames_per_s": frames / wall, "wall_s": [round(r["wall_s"], 2) for r in rs]}
        if not kind.startswith("ray_cold"):  # CPU seconds per frame, the cluster's daemons included
            out[kind]["cpu_s_per_kframe"] = 1000 * sum(r["cpu_s"] for r in rs) / frames
    for kind in (k for k in runs if k != "pool"):
        out[kind]["overhead_vs_pool"] = out["pool"]["frames_per_s"] / out[kind]["frames_per_s"] - 1
        ratios = sorted(p["wall_s"] / r["wall_s"] for p, r in zip(runs["pool"], runs[kind]))
        out[kind]["median_rep_overhead"] = 1 / ratios[len(ratios) // 2] - 1  # per repetition, pool vs this
        if "cpu_s_per_kframe" in out[kind]:
            out[kind]["cpu_overhead_vs_pool"] = out[kind]["cpu_s_per_kframe"] / out["pool"]["cpu_s_per_kframe"] - 1
    out["ray_idle_cpu_s_per_s"] = idle
    out["warm_cluster_start_s"] = [round(t, 2) for t in init_s]
    return out, keep


def bench_ddp(args, data: Path, tmp: Path) -> dict:
    out = {}
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    first = None
    for n in args.nproc:
        run = tmp / f"ddp-{n}"
        launch = ["-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={n}"] if n > 1 else []
        cmd = [sys.executable, *launch, "-m", "dan.cli.main", "train", "--arch", args.arch, "--data", str(data),
               "-o", str(run), "--update", "trajectory", "--epoch-batches", str(args.train_batches),
               "--max-epochs", str(args.train_epochs), "--no-progress"]
        t0 = time.perf_counter()
        r = subprocess.run(cmd, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if r.returncode != 0:
            raise SystemExit(f"ddp {n}: `{' '.join(cmd)}` failed (exit {r.returncode}):\n{r.stderr[-3000:]}")
        with open(run / "metrics.csv") as f:
            rows = [row for row in csv.DictReader(f) if row["epoch_s"]]
        cfg = json.loads((run / "config.json").read_text())
        assert cfg["world_size"] == n, f"ddp {n}: the run says world size {cfg['world_size']}"
        scale = cfg["scale"]
        n_traj = scale["train_envs"] * scale["traj_per_env"]
        batch = min(scale["batch_size"], n_traj)  # one global batch: the loader's, whatever the process count
        epoch_s = sum(float(row["epoch_s"]) for row in rows)
        import torch
        w = torch.load(run / "last.pt", weights_only=True)["model"]
        if first is None:
            first = (w, batch)
        assert batch == first[1], f"ddp {n}: global batch {batch}, not {first[1]} as at {args.nproc[0]} process(es)"
        out[n] = {"samples_per_s": args.train_batches * batch * len(rows) / epoch_s, "epoch_s": epoch_s,
                  "wall_s": wall, "epochs": len(rows), "global_batch": batch, "world_size": cfg["world_size"],
                  "max_weight_diff": max((w[k] - first[0][k]).abs().max().item() for k in w)}
        print(f"ddp {n} process(es): {out[n]['samples_per_s']:.1f} trajectories/s ({len(rows)} epochs of "
              f"{args.train_batches} x {batch} in {epoch_s:.1f} s; {wall:.1f} s wall with start-up)", flush=True)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--envs", type=int, default=12)
    p.add_argument("--val", type=int, default=1)
    p.add_argument("--shard-envs", type=int, default=3)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--arch", default="A4", help="the row trained at 1 vs 2 processes")
    p.add_argument("--train-batches", type=int, default=8, help="batches per epoch")
    p.add_argument("--train-epochs", type=int, default=2)
    p.add_argument("--nproc", type=int, nargs="+", default=[1, 2])
    p.add_argument("--skip-ddp", action="store_true")
    p.add_argument("--skip-cold", action="store_true", help="no Ray run that starts its own cluster")
    p.add_argument("--cold-runtime-env", action="store_true",
                   help="also the cold start as before: ray.init, then tasks with a runtime_env")
    p.add_argument("--hogs", type=int, default=0, help="busy loops at niceness 0 during the gen runs")
    p.add_argument("--ray-nice15", action="store_true", help="also a warm Ray run at Ray's default worker niceness")
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    res = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
           "load_before": os.getloadavg(), "nice": os.nice(0)}
    t_start, c_start = time.perf_counter(), _cpu_s()
    summary = []
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as d:
        hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.hogs)]
        _HOGS.update(h.pid for h in hogs)
        try:
            gen, data = bench_gen(args, Path(d))
        finally:
            for h in hogs:
                h.kill()
                h.wait()
        res["gen"] = gen
        pool = gen["pool"]
        summary.append(f"gen, {args.repeats} repetition(s), frames/s over all: pool {pool['frames_per_s']:.1f} "
                       f"({pool['cpu_s_per_kframe']:.2f} CPU s per 1000 frames)")
        for kind in (k for k in KINDS if k in gen and k != "pool"):
            g = gen[kind]
            cpu = (f"; {g['cpu_s_per_kframe']:.2f} CPU s per 1000 frames ({100 * g['cpu_overhead_vs_pool']:+.1f} %)"
                   if "cpu_s_per_kframe" in g else "")
            summary.append(f"  {kind:20s} {g['frames_per_s']:.1f} frames/s: pool/this = "
                           f"{pool['frames_per_s'] / g['frames_per_s']:.3f} (overhead {100 * g['overhead_vs_pool']:+.1f} %, "
                           f"median repetition {100 * g['median_rep_overhead']:+.1f} %){cpu}")
        summary.append(f"  warm cluster start (ray.init, outside the warm clock): "
                       f"{', '.join(f'{t:.1f}' for t in gen['warm_cluster_start_s'])} s; idle cluster "
                       f"{gen['ray_idle_cpu_s_per_s']:.3f} CPU s per s")
        if not args.skip_ddp:
            ddp = res["ddp"] = bench_ddp(args, data, Path(d))
            base = ddp[args.nproc[0]]
            for n in args.nproc[1:]:
                summary.append(f"ddp {args.arch}, global batch {ddp[n]['global_batch']}: {ddp[n]['samples_per_s']:.1f} "
                               f"trajectories/s at {n} processes vs {base['samples_per_s']:.1f} at {args.nproc[0]}: "
                               f"{ddp[n]['samples_per_s'] / base['samples_per_s']:.2f}x; weights differ by at most "
                               f"{ddp[n]['max_weight_diff']:.2e}")
    res["load_after"] = os.getloadavg()
    res["total_wall_s"], res["total_cpu_s"] = time.perf_counter() - t_start, _cpu_s() - c_start
    print("\n".join(["--- summary ---", *summary,
                     f"load average before {res['load_before'][0]:.1f}, after {res['load_after'][0]:.1f}; "
                     f"niceness {res['nice']}; {res['total_wall_s']:.0f} s wall, {res['total_cpu_s']:.0f} CPU s in all"]))
    if args.out:
        args.out.write_text(json.dumps(res, indent=1, default=str))


if __name__ == "__main__":
    main()
