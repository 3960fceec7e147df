"""Wall time of closed-loop eval in test500, lockstep batches vs one env at a time, same run.

    python benchmarks/eval.py [--envs 500] [--tasks B D] [--policy expert | --run DIR] [--batch 50] [--workers 1]
                              [--baseline-envs N] [--out bench_eval.json]

For each task: ``evaluate`` on envs 0..N-1 (1 episode each, images rendered online for C/D)
with ``--batch`` envs stepped in lockstep per process ("ours"), then the same with batch 1
("one env at a time": a 1-env vector env per episode, the policy reset per episode). Both
write their episodes; the script checks they are identical and prints the ratio. The policy is
a reference one (``expert`` by default: the dataset's clairvoyant expert, which solves each
episode at reset, so its solve time is in both figures; ``random`` stresses the env: 238 steps);
``--run DIR`` evaluates a trained row instead (its task only). ``--baseline-envs N`` runs the
one-at-a-time baseline on the first N envs only (it can take hours for a trained row) and
compares seconds per episode; the episodes it shares with the lockstep run must be identical.
Targets: Task B <= 2 min, Task D with rendering <= 10 min for all 500 envs.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from dan.eval.evaluate import EvalConfig, evaluate


def one(task: str, policy: str | None, run: Path | None, envs: int, batch: int, workers: int,
        tmp: Path) -> tuple[float, float, dict]:
    """(wall s, CPU s of this process, result). CPU time is the fairer figure on a shared machine
    (with --workers 1 all work is in this process)."""
    cfg = EvalConfig(policy=policy, run=run, task=task, envs=envs, batch=batch, workers=workers,
                     out=tmp / f"{task}_{policy or 'run'}_b{batch}")
    t0, c0 = time.perf_counter(), time.process_time()
    res = evaluate(cfg)
    return time.perf_counter() - t0, time.process_time() - c0, res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", type=int, default=500)
    ap.add_argument("--tasks", nargs="+", default=["B", "D"])
    ap.add_argument("--policy", default="expert")
    ap.add_argument("--run", type=Path, help="a trained run directory (overrides --policy; its own task)")
    ap.add_argument("--baseline-envs", type=int, help="envs of the one-at-a-time baseline (default: --envs)")
    ap.add_argument("--batch", type=int, default=50)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    policy = None if a.run else a.policy
    if a.run:
        from dan.eval.runs import open_run
        a.tasks = [open_run(a.run).task]
    who = str(a.run) if a.run else a.policy
    nb = a.baseline_envs or a.envs
    report = {"envs": a.envs, "baseline_envs": nb, "policy": who, "batch": a.batch, "workers": a.workers, "tasks": {}}
    with tempfile.TemporaryDirectory() as d:
        for task in a.tasks:
            t_ours, c_ours, r_ours = one(task, policy, a.run, a.envs, a.batch, a.workers, Path(d))
            t_base, c_base, r_base = one(task, policy, a.run, nb, 1, a.workers, Path(d))
            same = r_ours.rows[:nb] == r_base.rows
            measured = {"one_at_a_time_measured_s": t_base, "one_at_a_time_measured_cpu_s": c_base}
            t_base, c_base = t_base * a.envs / nb, c_base * a.envs / nb     # per the same number of episodes
            s = r_ours.summary
            steps = sum(r["steps"] for r in r_ours.rows)
            row = {"lockstep_s": t_ours, "one_at_a_time_s": t_base, "speedup": t_base / t_ours,
                   "lockstep_cpu_s": c_ours, "one_at_a_time_cpu_s": c_base, "cpu_speedup": c_base / c_ours,
                   "same_episodes": same, **measured,
                   "steps": steps, "frames_rendered": s["frames_rendered"],
                   "success_rate": s["success_rate"]["value"], "mean_discounted_return": s["mean_discounted_return"]["value"]}
            report["tasks"][task] = row
            print(f"task {task} ({who}, {a.envs} envs; baseline on {nb}, scaled to {a.envs}, {steps} steps, {s['frames_rendered']} frames): "
                  f"lockstep batch {a.batch}: {t_ours:.1f} s wall ({c_ours:.1f} s CPU); one env at a time: {t_base:.1f} s "
                  f"wall ({c_base:.1f} s CPU); ratio {t_base / t_ours:.2f}x wall, {c_base / c_ours:.2f}x CPU; "
                  f"identical episodes: {same}; success {100 * row['success_rate']:.1f}%",
                  flush=True)
    if a.out:
        a.out.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
