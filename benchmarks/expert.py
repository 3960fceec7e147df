"""Expert quality and speed on test500 (issue 4), ours beside QMDP on the same episodes.

    python benchmarks/expert.py [--envs 50] [--kinds full subset] [--pomdp-time 60] [--out bench_expert.json]

For each env and belief kind (the episode ``danctl expert solve`` uses): the search expert's
solve time at b0 (fresh tables, MDP VI included), its lower bound (exact value of its policy)
and upper bound, then its success rate and mean steps over *every* start in b0 (each member
rolled out; not timed); the same for the one-pass rollout expert and for QMDP (its exact value
with the 238-step cut). Then our point-based solver on ``../shared/pomdp/`` Tiger and Hallway
at SARSOP's time. Single-threaded numpy (one core). Claims: median <= 0.5 s, p99 <= 5 s,
100 % success, gap reported (aim <= 1 %).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from dan.expert import ExpertCache, SolverConfig, expert_trajectory  # noqa: E402
from dan.expert.setbelief import evaluate_traced, lookahead_chooser, qmdp_chooser, root_classes  # noqa: E402
from dan.expert.solve import episode  # noqa: E402
from dan.sim import MAX_STEPS  # noqa: E402

SARSOP = {"Tiger": (19.371, 19.372, 0.1), "Hallway": (0.994, 1.206, 60.0)}  # ../shared/pomdp/README.md


def _rollouts(world, mask, cache, config):
    lens, ok, coll = [], 0, 0
    for s in np.flatnonzero(mask):
        tr = expert_trajectory(world, "BC", mask, int(s), config=config, cache=cache)
        ok += tr.success
        coll += int(tr.collided.sum())
        if tr.success:
            lens.append(tr.length)
    return tr, ok / mask.sum(), float(np.mean(lens)) if lens else float("nan"), coll


def _arrival_stats(arr: np.ndarray) -> tuple[float, float]:
    done = (arr > 0) & (arr <= MAX_STEPS)
    return float(done.mean()), float(arr[done].mean()) if done.any() else float("nan")


def one_env(index: int, kind: str) -> dict:
    world, mask, _ = episode("test500", index, kind)
    members = np.flatnonzero(mask)
    rec = {"index": index, "kind": kind, "b0": int(mask.sum())}
    # Ours (search): solve at b0 on fresh tables, then every member's own trajectory.
    cache = ExpertCache(world)
    first = expert_trajectory(world, "BC", mask, int(members[0]), cache=cache)
    _, succ, steps, coll = _rollouts(world, mask, cache, SolverConfig())
    rec["search"] = {"time": first.solve_time, "lower": first.lower_bound, "upper": first.upper_bound,
                     "gap": (first.upper_bound - first.lower_bound) / abs(first.lower_bound),
                     "success": succ, "steps": steps, "collisions": coll}
    # The Task D replanning expert from every start (its own walls-only solve at b0 not timed).
    cache = ExpertCache(world)
    t0 = time.perf_counter()
    lens, ok, coll, unexp, steps_total = [], 0, 0, 0, 0
    for s in members:
        d = expert_trajectory(world, "D", mask, int(s), cache=cache, bounds=False)
        ok += d.success
        coll += int(d.collided.sum())
        unexp += int(d.unexpected.sum())
        steps_total += d.length
        if d.success:
            lens.append(d.length)
    rec["task_d"] = {"seconds_per_trajectory": (time.perf_counter() - t0) / len(members),
                     "success": ok / len(members), "steps": float(np.mean(lens)) if lens else float("nan"),
                     "collisions": coll, "unexpected_rate": unexp / max(steps_total, 1)}
    # The one-pass rollout expert and QMDP: one exact batched evaluation over all members each.
    for name, chooser, horizon in (("rollout", lookahead_chooser(1), 4 * 1444), ("qmdp", qmdp_chooser, MAX_STEPS)):
        cache = ExpertCache(world)
        t0 = time.perf_counter()
        m = cache.model
        cls, K = root_classes(m, members)
        L, U, tr = evaluate_traced(m, members, cls, chooser, K, horizon=horizon)
        seconds = time.perf_counter() - t0
        lo, hi = float(L.sum() / len(members)), float(U.sum() / len(members))
        succ, steps = _arrival_stats(tr.arrival)
        rec[name] = {"time": seconds, "lower": lo, "upper": hi, "gap": (hi - lo) / abs(lo), "success": succ,
                     "steps": steps, "collisions": tr.collisions}
    return rec


def summary(recs: list[dict], who: str) -> dict:
    t = np.array([r[who]["time"] for r in recs])
    out = {"envs": len(recs), "median_s": float(np.median(t)), "p99_s": float(np.percentile(t, 99)),
           "max_s": float(t.max()), "lower": float(np.mean([r[who]["lower"] for r in recs])),
           "upper": float(np.mean([r[who]["upper"] for r in recs])),
           "success": float(np.mean([r[who]["success"] for r in recs])),
           "steps": float(np.nanmean([r[who]["steps"] for r in recs])),
           "collisions": int(sum(r[who]["collisions"] for r in recs))}
    out["gap_mean"] = float(np.mean([r[who]["gap"] for r in recs]))
    out["gap_max"] = float(np.max([r[who]["gap"] for r in recs]))
    return out


def classic(seconds: float) -> dict:
    from dan.expert.pointbased import solve_pomdp
    from dan.expert.pomdp_io import read_pomdp

    shared = Path(__file__).resolve().parents[2] / "shared" / "pomdp"
    out = {}
    for name, (lo, hi, t_sarsop) in SARSOP.items():
        path = shared / f"{name}.pomdp"
        if not path.exists():
            continue
        m = read_pomdp(path)
        # Tiger: until the gap is 1e-3 (SARSOP: < 0.1 s; ours is slower); Hallway: SARSOP's 60 s.
        limit = min(seconds, 20.0) if name == "Tiger" else seconds
        sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=limit, epsilon=1e-3)
        out[name] = {"ours_lower": sol.lower_bound, "ours_upper": sol.upper_bound, "ours_s": sol.solve_time,
                     "sarsop_lower": lo, "sarsop_upper": hi, "sarsop_s": t_sarsop}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--envs", type=int, default=50)
    ap.add_argument("--kinds", nargs="+", default=["full", "subset"])
    ap.add_argument("--pomdp-time", type=float, default=60.0, help="seconds for Hallway (SARSOP's time)")
    ap.add_argument("--out", type=Path, default=Path("bench_expert.json"))
    args = ap.parse_args()
    recs = {k: [one_env(i, k) for i in tqdm(range(args.envs), desc=f"test500 {k}")] for k in args.kinds}
    result = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, one thread",
              "command": "python benchmarks/expert.py " + " ".join(f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}"
                                                                  for k, v in vars(args).items()),
              "summary": {k: {w: summary(r, w) for w in ("search", "rollout", "qmdp")} for k, r in recs.items()},
              "classic": classic(args.pomdp_time) if args.pomdp_time > 0 else {}, "envs": recs}
    args.out.write_text(json.dumps(result, indent=1))
    print(f"| belief | expert | median s | p99 s | max s | lower | upper | gap mean (max) | success | mean steps | collisions |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for k, per in result["summary"].items():
        for w, s in per.items():
            gap = f"{100 * s['gap_mean']:.2f} % ({100 * s['gap_max']:.2f} %)" if "gap_mean" in s else "-"
            print(f"| {k} | {w} | {s['median_s']:.3f} | {s['p99_s']:.3f} | {s['max_s']:.3f} | {s['lower']:.3f} | "
                  f"{s['upper']:.3f} | {gap} | {100 * s['success']:.1f} % | {s['steps']:.1f} | {s['collisions']} |")
    print("| belief | Task D: s / trajectory | success | mean steps | collisions | unexpected steps |")
    print("|---|---|---|---|---|---|")
    for k, r in recs.items():
        d = [e["task_d"] for e in r]
        print(f"| {k} | {np.mean([x['seconds_per_trajectory'] for x in d]):.4f} | "
              f"{100 * np.mean([x['success'] for x in d]):.1f} % | {np.nanmean([x['steps'] for x in d]):.1f} | "
              f"{sum(x['collisions'] for x in d)} | {100 * np.mean([x['unexpected_rate'] for x in d]):.2f} % |")
    for name, c in result["classic"].items():
        print(f"{name}: ours [{c['ours_lower']:.3f}, {c['ours_upper']:.3f}] in {c['ours_s']:.1f} s; "
              f"SARSOP [{c['sarsop_lower']:.3f}, {c['sarsop_upper']:.3f}] in {c['sarsop_s']} s")


if __name__ == "__main__":
    main()
