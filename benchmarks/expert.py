"""Expert quality and speed on test500, ours beside QMDP on the same episodes.

    python benchmarks/expert.py [--envs 50] [--kinds full subset] [--pomdp-time 60] [--out bench_expert.json]

For each env and belief kind (the episode ``danctl expert solve`` uses): the search expert's
solve time at b0 (fresh tables, MDP VI included), its lower bound (exact value of its policy)
and upper bound, then its success rate and mean steps over *every* start in b0 (each member
rolled out; not timed); the same for the one-pass rollout expert and for QMDP (its exact value
with the 238-step cut). Claims: median <= 0.5 s, p99 <= 5 s, 100 % success, gap reported.

Then the generic point-based solver, per model -- Tiger and Hallway from
``shared/pomdp`` beside the repository, the classic problems bundled in ``tests/data/pomdp``
(``--classic``; Hallway2, Tiger-Grid, MIT, Pentagon, ...), and the navigation POMDP exported from the first
``--nav-worlds`` test500 worlds (full and subset b0): lower / upper bound at b0 after 1, 10 and
60 (navigation: 30) s of CPU, ours and the earlier solver's (``baseline_pointbased.py``) in the
same run, SARSOP's when a ``pomdpsol`` binary is on PATH (else "skipped"); for navigation also
the expert's value, the CPU time to reach 1 % of it and our policy's success from every start.
Then the B1/C1 path (``dan.expert.learned``) on the true models of ``--b1-worlds`` worlds.

Single-threaded (OMP/OPENBLAS/MKL_NUM_THREADS=1, set below) and every limit in process CPU
seconds, not wall seconds: the machine is shared with other jobs, so wall time would measure
them too. Wall seconds are recorded in the JSON beside.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from dan.expert import ExpertCache, SolverConfig, expert_trajectory  # noqa: E402
from dan.expert.setbelief import evaluate_traced, lookahead_chooser, qmdp_chooser, root_classes  # noqa: E402
from dan.sim import MAX_STEPS, probe_episode  # noqa: E402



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
    ep = probe_episode("test500", index, kind)
    world, mask = ep.world, ep.belief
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


def _shared_pomdp() -> Path | None:
    for up in Path(__file__).resolve().parents:
        if (up / "shared" / "pomdp" / "Tiger.pomdp").exists():
            return up / "shared" / "pomdp"
    return None


def _baseline_cpu():
    """The earlier solver (benchmarks/baseline_pointbased.py) with its time limit read from the
    process CPU clock instead of the wall clock, so both solvers get equal CPU on a shared machine."""
    import importlib.util
    import types

    spec = importlib.util.spec_from_file_location("baseline_pointbased", Path(__file__).with_name("baseline_pointbased.py"))
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod                      # dataclasses look their module up there
    spec.loader.exec_module(mod)
    mod.time = types.SimpleNamespace(perf_counter=time.process_time)
    return mod.solve_pomdp


def _solver_at(rev: str):
    """``solve_pomdp`` of the point-based solver as it was at git revision ``rev`` (e.g. main, to
    measure a change against the code before it in the same run, on the same models and limits):
    the package ``dan/expert/pointbased/`` loaded as ``pointbased_rev``, or the single file
    ``dan/expert/pointbased.py`` of revisions before the package."""
    import importlib.util
    import subprocess

    root = Path(__file__).resolve().parents[1]

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", "-C", str(root), *args], check=True, capture_output=True, text=True).stdout
        except subprocess.CalledProcessError as e:
            sys.exit(f"expert.py: error: --baseline-rev {rev}: {e.stderr.strip().splitlines()[-1] if e.stderr else e}")

    tmp = Path(tempfile.mkdtemp(prefix="dan-rev-"))
    package = subprocess.run(["git", "-C", str(root), "cat-file", "-t", f"{rev}:dan/expert/pointbased"],
                             capture_output=True, text=True).stdout.strip() == "tree"
    if package:
        where = tmp / "pointbased_rev"
        where.mkdir()
        for name in git("ls-tree", "--name-only", f"{rev}:dan/expert/pointbased").split():
            if name.endswith(".py"):   # its own modules under the new name; the rest of dan stays today's
                src = git("show", f"{rev}:dan/expert/pointbased/{name}").replace("dan.expert.pointbased", "pointbased_rev")
                (where / name).write_text(src)
        spec = importlib.util.spec_from_file_location("pointbased_rev", where / "__init__.py",
                                                      submodule_search_locations=[str(where)])
    else:
        path = tmp / "pointbased_rev.py"
        path.write_text(git("show", f"{rev}:dan/expert/pointbased.py"))
        spec = importlib.util.spec_from_file_location("pointbased_rev", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod.solve_pomdp


def sarsop_rows(text: str) -> np.ndarray:
    """The rows of pomdpsol's progress table (Time, #Trial, #Backup, LBound, UBound, Precision,
    #Alphas, #Beliefs) as an (n, 8) array; Time is its CPU clock (``std::clock``) since start."""
    rows = []
    for line in text.splitlines():
        parts = line.split()
        if len(parts) != 8:
            continue
        try:
            rows.append([float(x) for x in parts])
        except ValueError:
            continue
    return np.array(rows, dtype=float).reshape(-1, 8)


def sarsop_bounds_at(rows: np.ndarray, mark: float) -> tuple[float, float]:
    """SARSOP's (lower, upper) at b0 as its table stood after ``mark`` CPU seconds: the last row
    printed at or before the mark (it prints one every ~50 backups), else its first."""
    k = max(int(np.searchsorted(rows[:, 0], mark, side="right")) - 1, 0)
    return float(rows[k, 3]), float(rows[k, 4])


def _sarsop(path: Path, seconds: float, marks: list[float]) -> dict | None:
    """SARSOP's bounds at b0 after each of ``marks`` CPU seconds (one run of ``seconds``) if a
    ``pomdpsol`` binary is on PATH (never shipped with danctl; README, Performance, says how to
    build one for this comparison). Single-threaded by construction; its time limit and table
    count CPU seconds, as ours do here."""
    import shutil
    import subprocess

    exe = shutil.which("pomdpsol")
    if exe is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        r = subprocess.run([exe, str(path), "--timeout", str(seconds), "--precision", "1e-3", "-o",
                            str(Path(tmp) / "out.policy")], capture_output=True, text=True, timeout=seconds * 3 + 60)
        wall = time.perf_counter() - t0
    rows = sarsop_rows(r.stdout)
    err = next((ln.strip() for ln in r.stdout.splitlines() + r.stderr.splitlines() if "ERROR" in ln), None)
    if err is not None or r.returncode != 0 or not len(rows):
        return {"error": err or f"exit {r.returncode}", "wall_s": wall}
    return {"at": [sarsop_bounds_at(rows, x) for x in marks], "final": [rows[-1, 3], rows[-1, 4]],
            "cpu_s": rows[-1, 0], "wall_s": wall, "trials": int(rows[-1, 1]), "backups": int(rows[-1, 2]),
            "alphas": int(rows[-1, 6]), "beliefs": int(rows[-1, 7])}


CLASSIC = Path(__file__).resolve().parents[1] / "tests" / "data" / "pomdp"
# The classic problems of the point-based literature bundled in tests/data/pomdp (see its README).
CLASSIC_NAMES = ("4x3.95", "4x4.95", "cheese.95", "network", "shuttle.95", "tiger-grid", "hallway2", "aloha.10",
                 "mit", "pentagon")


def pomdp_models(nav_worlds: int, classic_names=CLASSIC_NAMES,
                 shared_names=("Tiger", "Hallway")) -> list[tuple[str, object, Path | None]]:
    """(name, PomdpModel, plain-text file for SARSOP) for Tiger and Hallway from ``shared/pomdp``
    beside the repository, the bundled classic problems ``classic_names``, and the navigation
    POMDP exported from the first ``nav_worlds`` test500 worlds with full and subset b0 (what
    ``export-pomdp`` writes)."""
    import gzip

    from dan.expert.pomdp_io import read_pomdp, write_pomdp
    from dan.expert.solve import nav_pomdp_model
    from dan.sim import NavPOMDP

    out = []
    tmp = Path(tempfile.mkdtemp(prefix="dan-bench-"))
    shared = _shared_pomdp()
    for name in shared_names:
        if shared is not None:
            out.append((name, read_pomdp(shared / f"{name}.pomdp"), shared / f"{name}.pomdp"))
    for name in classic_names:
        path = CLASSIC / f"{name}.pomdp"
        if not path.exists():
            gz = CLASSIC / f"{name}.pomdp.gz"
            path = tmp / f"{name}.pomdp"                 # pomdpsol reads plain text
            path.write_bytes(gzip.decompress(gz.read_bytes()))
        out.append((name, read_pomdp(path), path))
    for i in range(nav_worlds):
        for kind in ("full", "subset"):
            ep = probe_episode("test500", i, kind)
            world, mask = ep.world, ep.belief
            model = nav_pomdp_model(NavPOMDP.from_world(world), mask)
            path = tmp / f"nav{i}_{kind}.pomdp"
            write_pomdp(path, model)
            out.append((f"nav test500/{i} {kind}", model, path))
    return out


def classic(seconds: float, nav_worlds: int, nav_seconds: float, old: bool = True,
            classic_names=CLASSIC_NAMES, shared_names=("Tiger", "Hallway"), baseline_rev: str | None = None) -> dict:
    """Per model: lower/upper bound at b0 after 1, 10 and ``seconds`` of single-threaded CPU, ours
    (one solve, read from its trace) and the earlier solver's (one solve per mark); SARSOP's when
    ``pomdpsol`` is on PATH. Navigation models: ``nav_seconds``, the expert's value beside, the
    CPU time to reach 1 % of it, and our policy rolled out from every start of b0. With
    ``baseline_rev``, the solver as it was at that git revision too, same limits, one solve
    (``rev``), and both solvers' CPU milliseconds per backup."""
    from dan.expert.learned import BeliefPolicy, rollout
    from dan.expert.pointbased import solve_pomdp
    from dan.expert.solve import solve_env
    from dan.sim import GAMMA, NavPOMDP, probe_episode

    old_solve = _baseline_cpu() if old else None
    rev_solve = _solver_at(baseline_rev) if baseline_rev else None
    out = {}
    for name, m, path in pomdp_models(nav_worlds, classic_names, shared_names):
        nav = name.startswith("nav")
        limit = nav_seconds if nav else seconds
        marks = [x for x in (1.0, 10.0, limit) if x <= limit]
        marks = sorted(set(marks))
        rec = {"states": m.T.shape[1], "actions": m.T.shape[0], "observations": m.Z.shape[2], "marks_cpu_s": marks}
        sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=limit, epsilon=1e-3, clock="cpu")
        rec["ours"] = {"at": [sol.bounds_at(x) for x in marks], "final": [sol.lower_bound, sol.upper_bound],
                       "cpu_s": sol.cpu_time, "wall_s": sol.solve_time, "trials": sol.trials, "nodes": sol.nodes,
                       "alphas": len(sol.alphas), "setup": sol.setup, "backups": sol.backups}
        if rev_solve is not None:
            r = rev_solve(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=limit, epsilon=1e-3, clock="cpu")
            rec["rev"] = {"rev": baseline_rev, "at": [r.bounds_at(x) for x in marks], "cpu_s": r.cpu_time,
                          "trials": r.trials, "backups": r.backups, "nodes": r.nodes}
        if old_solve is not None:
            rec["old"] = {"at": []}
            for x in marks:
                c0 = time.process_time()
                o = old_solve(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=x, epsilon=1e-3)
                rec["old"]["at"].append((o.lower_bound, o.upper_bound))
                rec["old"].setdefault("cpu_s", []).append(time.process_time() - c0)
        sar = _sarsop(path, limit, marks) if path is not None else None
        if sar is not None and "error" in sar:
            # SARSOP stops on rows it does not renormalise (4x4.95's start sums to 1.000005: "min_ratio > 1
            # in upperBoundInternal"); give it the model as we read it, renormalised, and say so.
            from dan.expert.pomdp_io import write_pomdp

            with tempfile.TemporaryDirectory() as tmp:
                write_pomdp(Path(tmp) / "renormalised.pomdp", m)
                sar = {**(_sarsop(Path(tmp) / "renormalised.pomdp", limit, marks) or {}),
                       "input": f"renormalised copy; on the file itself: {sar['error']}"}
        rec["sarsop"] = sar if sar is not None else "skipped: no pomdpsol on PATH"
        if nav:
            i, kind = int(name.split("/")[1].split()[0]), name.split()[-1]
            ep = probe_episode("test500", i, kind)
            world, mask = ep.world, ep.belief
            pomdp = NavPOMDP.from_world(world)
            ex = solve_env(ep)
            ref = GAMMA * ex.lower_bound
            rows = sol.trace[sol.trace[:, 2] >= ref - 0.01 * abs(ref)]
            runs = [rollout(BeliefPolicy(m, sol, np.flatnonzero(pomdp.valid)), pomdp, int(s)) for s in np.flatnonzero(mask)]
            rec["nav"] = {"expert_lower": ref, "expert_upper": GAMMA * ex.upper_bound,
                          "cpu_s_to_1pct": float(rows[0, 1]) if len(rows) else None,
                          "success": float(np.mean([r.success for r in runs])),
                          "collisions": int(sum(r.collisions for r in runs)),
                          "policy_value": GAMMA * float(np.mean([r.discounted_return for r in runs]))}
        out[name] = rec
        print(_classic_row(name, rec), flush=True)
    return out


def _classic_row(name: str, rec: dict) -> str:
    def fmt(pairs):
        return " · ".join(f"{lo:.4f} / {hi:.4f}" for lo, hi in pairs)

    old = fmt(rec["old"]["at"]) if "old" in rec else "-"
    sar = s = rec["sarsop"]
    if not isinstance(s, str):
        sar = (fmt(s["at"]) if "at" in s else f"failed: {s.get('error')}") + (f" ({s['input']})" if "input" in s else "")
    extra = ""
    if "nav" in rec:
        n = rec["nav"]
        t1 = "not reached" if n["cpu_s_to_1pct"] is None else f"{n['cpu_s_to_1pct']:.1f} s"
        extra = (f" | expert {n['expert_lower']:.3f} / {n['expert_upper']:.3f}, 1 % at {t1}, "
                 f"success {100 * n['success']:.0f} %, policy value {n['policy_value']:.3f}")
    if "rev" in rec:
        r, o = rec["rev"], rec["ours"]
        ms_r, ms_o = 1e3 * r["cpu_s"] / max(r["backups"], 1), 1e3 * o["cpu_s"] / max(o["backups"], 1)
        extra += (f" | at {r['rev']}: {fmt(r['at'])}, {r['trials']} trials, {ms_r:.2f} ms per backup; "
                  f"ours {o['trials']} trials, {ms_o:.2f} ms per backup ({ms_r / ms_o:.2f}x)")
    return (f"| {name} ({rec['states']} states) | {' · '.join(f'{x:g}' for x in rec['marks_cpu_s'])} s | "
            f"{fmt(rec['ours']['at'])} | {old} | {sar}{extra} |")


def b1_true_models(n_worlds: int, seconds: float) -> dict:
    """The B1/C1 path on the true models of the first test500 worlds: success from every start of
    the episode's b0, beside the set-belief expert's."""
    from dan.expert.learned import rollout, solve_world
    from dan.expert.solve import solve_env
    from dan.sim import NavPOMDP, probe_episode

    out = {}
    for i in range(n_worlds):
        for kind in ("full", "subset"):
            ep = probe_episode("test500", i, kind)
            world, mask = ep.world, ep.belief
            p = NavPOMDP.from_world(world)
            c0 = time.process_time()
            pol = solve_world(p.transition_dense(), p.observation_dense(), p.reward_dense(), mask.astype(float),
                              time_limit=seconds)
            cpu = time.process_time() - c0
            runs = [rollout(pol, p, int(s)) for s in np.flatnonzero(mask)]
            ex = solve_env(ep)
            cache = ExpertCache(world)
            ex_ok = np.mean([expert_trajectory(world, "BC", mask, int(s), cache=cache).success for s in np.flatnonzero(mask)])
            out[f"{i} {kind}"] = {"cpu_s": cpu, "lower": pol.lower_bound, "upper": pol.upper_bound,
                                  "success": float(np.mean([r.success for r in runs])),
                                  "mean_steps": float(np.mean([r.steps for r in runs])),
                                  "expert_lower": ex.lower_bound, "expert_success": float(ex_ok)}
            r = out[f"{i} {kind}"]
            print(f"| B1 path, true models, test500/{i} {kind} | {r['cpu_s']:.1f} s | [{r['lower']:.3f}, {r['upper']:.3f}] | "
                  f"expert {r['expert_lower']:.3f} | success {100 * r['success']:.0f} % (expert {100 * r['expert_success']:.0f} %) |",
                  flush=True)
    return out


def b1_learned(run: Path, n_worlds: int, seconds: float, kinds=("subset",), trials: int = 0,
               sweeps: tuple[str, ...] = ("trials",)) -> dict:
    """The B1 row's planner path on learned models (``DAN.reset`` ->
    ``sarsop.solve_kernels_world`` on the run's learned T, Z, R, ``seconds`` of CPU per world,
    conversion and setup included; ``trials`` > 0: that trial budget within the bound, as the row
    runs) on the first ``n_worlds`` test500 worlds, its policy rolled
    out with its own filter from every start of b0 in the true world; beside it the same path on
    the true models (``solve_world``, same limit) and the expert's success. ``sweeps``: the
    solver's sweep work under the budget (``sarsop.SWEEP_WORK``, the row's: trials); with both,
    each world is solved both ways and the CPU ratio printed."""
    import dataclasses

    import torch

    from dan.eval.runs import RunInfo, load_policy, open_run
    from dan.expert.learned import rollout, solve_world
    from dan.sim import NavPOMDP, probe_episode
    from dan.training.policy import EpisodeContext, normalise_belief

    from dan.training.algorithms import sarsop

    row_sweeps = sarsop.SWEEP_WORK
    info = open_run(run, "B")
    if info.spec.planner != "sarsop":
        raise SystemExit(f"{run} is a run of {info.spec.id}, not a SARSOP row")
    net = load_policy(RunInfo(info.path, info.record, dataclasses.replace(info.spec, sarsop_seconds=seconds,
                                                                          sarsop_trials=trials)))
    out = {}
    for i in range(n_worlds):
        for kind in kinds:
            ep = probe_episode("test500", i, kind)
            world, mask = ep.world, ep.belief
            p = NavPOMDP.from_world(world)
            members = np.flatnonzero(mask)
            ctx = EpisodeContext(map=torch.from_numpy(world.occupied)[None], goal=torch.tensor([world.goal]),
                                 init_belief=normalise_belief(torch.from_numpy(mask).view(1, 4, 19, 19)), task="B")
            per_mode = {}
            for mode in sweeps:
                sarsop.SWEEP_WORK = mode
                try:
                    c0 = time.process_time()
                    with torch.no_grad():
                        pol = net.reset(ctx).sarsop[0]
                    learned_cpu = time.process_time() - c0
                finally:        # the module's default comes back even when a solve fails
                    sarsop.SWEEP_WORK = row_sweeps
                runs = [rollout(pol, p, int(s)) for s in members]
                per_mode[mode] = {**pol.stats, "reset_cpu_s": learned_cpu,
                                  "success": float(np.mean([x.success for x in runs])),
                                  "collisions": int(sum(x.collisions for x in runs)),
                                  "mean_steps": float(np.mean([x.steps for x in runs]))}
            true = solve_world(p.transition_dense(), p.observation_dense(), p.reward_dense(), mask.astype(float),
                               time_limit=seconds)
            truns = [rollout(true, p, int(s)) for s in members]
            cache = ExpertCache(world)
            ex_ok = np.mean([expert_trajectory(world, "BC", mask, int(s), cache=cache).success for s in members])
            r = out[f"{i} {kind}"] = {
                "b0": len(members), "learned": per_mode[sweeps[0]], "sweeps": per_mode,
                "true": {**true.stats, "success": float(np.mean([x.success for x in truns])),
                         "collisions": int(sum(x.collisions for x in truns)),
                         "mean_steps": float(np.mean([x.steps for x in truns]))},
                "expert_success": float(ex_ok)}
            tr = r["true"]
            for mode, lr in per_mode.items():
                print(f"| B1, test500/{i} {kind} ({len(members)} starts) | learned, {mode} sweeps: {lr['used_s']:.1f} s "
                      f"of {seconds:g}, {lr['trials']} trials{f' of {trials}' if trials else ''}, "
                      f"[{lr['lower_bound']:.2f}, {lr['upper_bound']:.2f}], success {100 * lr['success']:.1f} %, "
                      f"{lr['collisions']} collisions | true: {tr['used_s']:.1f} s, [{tr['lower_bound']:.2f}, "
                      f"{tr['upper_bound']:.2f}], success {100 * tr['success']:.0f} % | expert {100 * ex_ok:.0f} % |",
                      flush=True)
    if len(sweeps) == 2 and out:
        a, b = (sum(r["sweeps"][m]["used_s"] for r in out.values()) for m in sweeps)
        print(f"B1 solve CPU, {sweeps[0]} sweeps / {sweeps[1]} sweeps: {a:.1f} s / {b:.1f} s = {a / b:.2f}x", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--envs", type=int, default=50)
    ap.add_argument("--kinds", nargs="+", default=["full", "subset"])
    ap.add_argument("--pomdp-time", type=float, default=60.0, help="CPU seconds for Tiger and Hallway (SARSOP's time); 0 skips")
    ap.add_argument("--nav-worlds", type=int, default=3, help="test500 worlds whose exported POMDP (full, subset) is solved")
    ap.add_argument("--nav-time", type=float, default=30.0, help="CPU seconds per navigation model")
    ap.add_argument("--no-old", action="store_true", help="skip the earlier solver (the baseline)")
    ap.add_argument("--classic", nargs="*", default=list(CLASSIC_NAMES),
                    help="bundled classic problems (tests/data/pomdp) to solve; none: only Tiger, Hallway")
    ap.add_argument("--shared", nargs="*", default=["Tiger", "Hallway"],
                    help="models from shared/pomdp beside the repository to solve (default Tiger Hallway)")
    ap.add_argument("--baseline-rev", metavar="REV",
                    help="also run the point-based solver as of this git revision (e.g. main), same limits")
    ap.add_argument("--b1-worlds", type=int, default=3, help="test500 worlds for the B1/C1 path on true models")
    ap.add_argument("--b1-run", type=Path, default=None,
                    help="a trained B1 run (danctl train --regime independent --arch B1): its learned models")
    ap.add_argument("--b1-seconds", type=float, default=20.0, help="CPU seconds per world for the B1 path")
    ap.add_argument("--b1-trials", type=int, default=0, help="the B1 path's trial budget (0: the seconds alone)")
    ap.add_argument("--b1-sweeps", nargs="+", default=["trials"], choices=["whole", "trials"],
                    help="the solver's sweep work under the budget; 'whole trials' times both and prints the ratio")
    ap.add_argument("--out", type=Path, default=Path("bench_expert.json"))
    args = ap.parse_args()
    recs = {k: [one_env(i, k) for i in tqdm(range(args.envs), desc=f"test500 {k}")] for k in args.kinds} if args.envs else {}
    if args.pomdp_time > 0:
        print("| model | CPU marks | ours: lower / upper at each mark | earlier solver, same marks | SARSOP |")
        print("|---|---|---|---|---|")
    result = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, one thread",
              "command": "python benchmarks/expert.py " + " ".join(
                  f"--{k.replace('_', '-')}" if v is True else
                  f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}"
                  for k, v in vars(args).items() if v is not False and v is not None),
              "summary": {k: {w: summary(r, w) for w in ("search", "rollout", "qmdp")} for k, r in recs.items()},
              "classic": classic(args.pomdp_time, args.nav_worlds, args.nav_time, not args.no_old, args.classic,
                                 args.shared, args.baseline_rev) if args.pomdp_time > 0 else {},
              "b1_true_models": b1_true_models(args.b1_worlds, args.nav_time) if args.b1_worlds and not args.b1_run else {},
              "b1_learned": b1_learned(args.b1_run, args.b1_worlds, args.b1_seconds,
                                                trials=args.b1_trials, sweeps=tuple(args.b1_sweeps)) if args.b1_run else {},
              "envs": recs}
    args.out.write_text(json.dumps(result, indent=1, default=float))
    if not recs:
        return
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


if __name__ == "__main__":
    main()
