"""`danctl train` speed: trajectories/s of a full training step per task and regime,
the loader alone beside it (it must not be the bottleneck), the wall time of one epoch, and the
two e2e update schedules compared by validation loss per wall-clock minute.

A full training step = draw the batch from the loader stream, forward, backward, update: the
same ``train_batch`` / independent loss code the trainer runs. An epoch is ``epoch_batches``
(100) batches of 100 trajectories whatever the dataset size (dan/training/config.py), so its
wall time at 10,000 environments is 100 such steps plus one validation pass over 200 envs.

    python benchmarks/train.py --data DIR [--image-data DIR] [--batches 5] [--minutes 3] [--out f.json]
    python benchmarks/train.py --data DIR --skip-rates --minutes 0 --trained B4=runs/B4 --trained A4=runs/A4
    python benchmarks/train.py --data DIR --skip-rates --minutes 0 --trained B4=runs/B4 --baseline-rev main~3

``--baseline-rev REV`` times (instead of denormals kept vs flushed) a trained row's training step (CPU s per batch, whole-env
batches, denormals flushed, the process settings of the trainer) with the package as it is at
git revision REV against the working tree, in alternating child processes, and prints the ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

from dan.datasets.loaders import IndependentTuples, TrajectorySegments
from dan.training.config import TrainConfig, derived
from dan.training.dan import build
from dan.training.e2e import evaluate, stage_parameters, train_batch
from dan.training.harness import BatchStream
from dan.training.independent import LOSSES, MODEL_OF
from dan.training.train import denormals_flushed


def loader_rate(ds, n: int, workers: int) -> float:
    """Batches/s of the loader alone (decode + collate), the same stream the trainer draws from,
    after one warm-up batch (as the timed training steps), over at least 20 batches."""
    s = BatchStream(ds, workers)
    next(s.take(1))
    t0 = time.perf_counter()
    k = sum(1 for _ in s.take(max(n, 20)))
    return k / (time.perf_counter() - t0)


def e2e_rate(arch: str, data: Path, n: int, update: str, stage_index: int, batch: int, workers: int,
             group: bool = True) -> dict:
    net = build(arch, seed=0)
    spec = net.spec
    stage = spec.curriculum[stage_index]
    cfg = TrainConfig(arch=arch, data=data, update=update, progress=False, batch_size=batch, group_envs=group)
    d = derived(cfg, arch, spec.task)
    params = stage_parameters(net, stage)
    opt = torch.optim.RMSprop(params, lr=d.lr, alpha=0.9)
    ds = TrajectorySegments(data, "train", spec.task, batch_size=batch, segment_len=d.bptt, seed=1, group_envs=group)
    stream = BatchStream(ds, workers)
    train_batch(net, next(stream.take(1)), stage, opt, params, cfg, spec.task, bptt=d.bptt)  # warm-up
    t0, c0 = time.perf_counter(), time.process_time()
    trajs = steps = updates = 0
    for b in stream.take(n):
        _, s, _, u, _ = train_batch(net, b, stage, opt, params, cfg, spec.task, bptt=d.bptt)
        trajs, steps, updates = trajs + len(b["length"]), steps + s, updates + u
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    lr = loader_rate(TrajectorySegments(data, "train", spec.task, batch_size=batch, segment_len=d.bptt, seed=2),
                     n, workers)
    return {"arch": arch, "regime": "e2e", "update": update, "group_envs": group, "stage": stage.name, "batches": n,
            "batch": batch, "traj_per_s": trajs / dt, "traj_per_cpu_s": trajs / cpu, "steps_per_s": steps / dt, "s_per_batch": dt / n,
            "updates_per_batch": updates / n, "loader_batches_per_s": lr, "loader_traj_per_s": lr * batch,
            "loader_share": (1 / lr) / (dt / n)}


def independent_rate(arch: str, data: Path, n: int, batch: int, workers: int) -> list[dict]:
    net = build(arch, seed=0)
    out = []
    for kind in ("T", "R", "Z"):
        if MODEL_OF[kind] not in net.models:
            continue
        model = net.models[MODEL_OF[kind]]
        model.requires_grad_(True)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        ds = IndependentTuples(data, kind, "train", task=net.spec.task, batch_size=batch, seed=1)
        stream = BatchStream(ds, workers)
        t0, count = None, 0
        for i, b in enumerate(stream.take(n + 1)):
            if i == 1:
                t0 = time.perf_counter()
            loss, _ = LOSSES[kind](net, b, net.spec.task)
            opt.zero_grad()
            loss.backward()
            opt.step()
            count += len(b["state"]) if i else 0
        dt = time.perf_counter() - t0
        lr = loader_rate(IndependentTuples(data, kind, "train", task=net.spec.task, batch_size=batch, seed=2), n,
                         workers)
        out.append({"arch": arch, "regime": "independent", "model": kind, "batch": batch, "batches": n,
                    "tuples_per_s": count / dt, "s_per_batch": dt / n, "loader_tuples_per_s": lr * batch,
                    "loader_share": (1 / lr) / (dt / n)})
    return out


def val_seconds(arch: str, data: Path, stage_index: int, batch: int) -> tuple[float, int]:
    net = build(arch, seed=0)
    stage = net.spec.curriculum[stage_index]
    cfg = TrainConfig(arch=arch, data=data, progress=False)
    bptt = derived(cfg, arch, net.spec.task, unstructured=net.spec.unstructured is not None).bptt
    val = list(TrajectorySegments(data, "val", net.spec.task, batch_size=batch, shuffle=False, segment_len=bptt))
    t0 = time.perf_counter()
    evaluate(net, val, stage, cfg, net.spec.task, bptt=bptt)
    return time.perf_counter() - t0, sum(len(b["length"]) for b in val)


def _frozen_step(arch: str, data: Path, weights: Path | None, n: int, batch: int | None, group: bool):
    """The row's last stage without images from fresh or trained (``best.pt``) weights, an
    optimizer with lr 0 (every timed step sees the same weights) and ``n`` training batches."""
    from dan.training.checkpoint import load_checkpoint
    net = build(arch, seed=0)
    if weights is not None:
        net.load_state_dict(load_checkpoint(weights, arch=arch, model=net, kind="best")["model"])
    spec = net.spec
    stage = [st for st in spec.curriculum if st.observation != "image"][-1]
    cfg = TrainConfig(arch=arch, data=data, progress=False)
    d = derived(cfg, arch, spec.task)
    params = stage_parameters(net, stage)
    opt = torch.optim.SGD(params, lr=0.0)
    it = iter(TrajectorySegments(data, "train", spec.task, batch_size=batch or d.batch_size, segment_len=d.bptt,
                                 seed=1, group_envs=group))
    batches = [next(it) for _ in range(n)]
    return (lambda b: train_batch(net, b, stage, opt, params, cfg, spec.task, bptt=d.bptt)), batches


def denormal_rate(arch: str, data: Path, n: int, weights: Path | None, repeats: int = 2) -> dict:
    """CPU seconds per training batch (one update per batch, the row's last stage
    without images) with denormal floats kept and flushed to zero, alternating ``repeats`` times
    on the same batches, from fresh weights or from a trained run's ``best.pt`` (denormals appear
    as training sharpens the soft-max backups and the beliefs). The learning rate is 0, so every
    timed step sees the same weights. Its batches are random ones (about 78 maps per batch, not
    the trainer's whole environments), as when the README's figures were measured."""
    step, batches = _frozen_step(arch, data, weights, n, None, group=False)
    cpu = {False: 0.0, True: 0.0}
    for _ in range(repeats):
        for flush in (False, True):
            with denormals_flushed(flush):
                step(batches[0])  # warm-up
                c0 = time.process_time()
                for b in batches:
                    step(b)
                cpu[flush] += time.process_time() - c0
    per = {k: v / (repeats * n) for k, v in cpu.items()}
    return {"arch": arch, "weights": str(weights) if weights else "fresh", "batches": n, "repeats": repeats,
            "cpu_s_per_batch_kept": per[False], "cpu_s_per_batch_flushed": per[True], "ratio": per[False] / per[True]}


def step_cpu(arch: str, data: Path, n: int, weights: Path | None, batch: int | None) -> dict:
    """CPU seconds per training step of the row's last stage without images, as the trainer runs
    it: its process settings (whatever this checkout's ``train`` applies), denormals flushed,
    batches of whole environments, one update per batch (lr 0: every step sees the same weights),
    after one warm-up step. Runs in a child process of :func:`baseline_ratio`, so it uses only
    names every compared revision has."""
    import resource

    import dan.training.train as trainer
    getattr(trainer, "keep_freed_memory", lambda: False)()
    step, batches = _frozen_step(arch, data, weights, n + 1, batch, group=True)
    with denormals_flushed(True):
        step(batches[0])  # warm-up
        f0, c0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.process_time()
        for b in batches[1:]:
            step(b)
        cpu = (time.process_time() - c0) / n
    return {"cpu_s_per_batch": cpu, "page_faults_per_batch": (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / n}


def baseline_ratio(arch: str, data: Path, n: int, weights: Path | None, rev: str, rounds: int,
                   batch: int | None) -> dict:
    """:func:`step_cpu` of the package at git revision ``rev`` (``git archive`` into a temporary
    directory) and of the working tree, alternating ``rounds`` times (the order flips each round,
    so slow phases of a shared machine hit both); medians and their ratio."""
    import statistics
    import subprocess
    import sys
    import tempfile
    repo = Path(__file__).resolve().parents[1]
    out: dict[str, list[dict]] = {"baseline": [], "ours": []}
    with tempfile.TemporaryDirectory(prefix="dan-baseline-") as tmp:
        arc = subprocess.run(["git", "-C", str(repo), "archive", rev, "dan"], check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=arc, check=True)
        trees = {"baseline": tmp, "ours": str(repo)}
        for r in range(rounds):
            for side in (("baseline", "ours") if r % 2 == 0 else ("ours", "baseline")):
                cmd = [sys.executable, __file__, "--data", str(data), "--step-child", arch, "--batches", str(n)]
                cmd += ["--step-weights", str(weights)] if weights is not None else []
                cmd += ["--step-batch", str(batch)] if batch else []
                env = dict(os.environ, PYTHONPATH=trees[side])
                res = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
                out[side].append(json.loads(res.stdout.strip().splitlines()[-1]))
    med = {k: statistics.median(x["cpu_s_per_batch"] for x in v) for k, v in out.items()}
    return {"arch": arch, "weights": str(weights) if weights else "fresh", "baseline_rev": rev, "batches": n,
            "rounds": rounds, "batch": batch, "runs": out, "cpu_s_per_batch_baseline": med["baseline"],
            "cpu_s_per_batch_ours": med["ours"], "ratio": med["baseline"] / med["ours"]}


RACE = (("segment", False), ("segment", True), ("trajectory", True))  # (update, whole envs per batch)


def schedule_race(arch: str, data: Path, minutes: float, batch: int, every_s: float) -> dict:
    """Train the row's full-task stage under each (schedule, batching) for the same CPU time:
    the paper's per-segment updates on random batches, the same on batches of whole
    environments, and one update per batch of whole environments. Validation loss (excluded
    from the clock) every ``every_s`` CPU seconds of training. The clock is this process's CPU
    time (one thread), so other load on a shared machine does not favour either side."""
    out = {}
    for update, group in RACE:
        torch.manual_seed(0)
        net = build(arch, seed=0)
        spec = net.spec
        stage = [st for st in spec.curriculum if st.observation != "image"][-1]  # the full task without images
        cfg = TrainConfig(arch=arch, data=data, update=update, progress=False, batch_size=batch, group_envs=group)
        d = derived(cfg, arch, spec.task)
        params = stage_parameters(net, stage)
        opt = torch.optim.RMSprop(params, lr=d.lr, alpha=0.9)
        stream = BatchStream(TrajectorySegments(data, "train", spec.task, batch_size=batch, segment_len=d.bptt,
                                                seed=1, group_envs=group))
        val = list(TrajectorySegments(data, "val", spec.task, batch_size=batch, shuffle=False, envs=200, segment_len=d.bptt))
        curve = [(0.0, 0, evaluate(net, val, stage, cfg, spec.task, bptt=d.bptt)["loss"], 0.0)]
        clock, wall, next_eval, batches = 0.0, 0.0, every_s, 0
        while clock < minutes * 60:
            b = next(stream.take(1))
            net.train()
            t0, w0 = time.process_time(), time.perf_counter()
            train_batch(net, b, stage, opt, params, cfg, spec.task, bptt=d.bptt)
            clock += time.process_time() - t0
            wall += time.perf_counter() - w0
            batches += 1
            if clock >= next_eval:
                curve.append((clock, batches, evaluate(net, val, stage, cfg, spec.task, bptt=d.bptt)["loss"], wall))
                next_eval += every_s
        curve.append((clock, batches, evaluate(net, val, stage, cfg, spec.task, bptt=d.bptt)["loss"], wall))
        out[f"{update}/{'envs' if group else 'random'}"] = curve
        print(f"{arch} {update:10s} {'whole envs' if group else 'random':10s} val loss by training CPU time: "
              + ", ".join(f"{t / 60:.1f} min: {v:.4f}" for t, _, v, _ in curve)
              + f" ({curve[-1][1]} batches, {curve[-1][3] / 60:.1f} wall min)", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="dataset without images (A, B rows)")
    ap.add_argument("--image-data", type=Path, help="dataset with images: also time the image rows' epoch (optional)")
    ap.add_argument("--image-rows", default="C5,D10", help="image rows to time with --image-data (comma-separated)")
    ap.add_argument("--image-batch", type=int, default=100, help="batch of the image rows (the trainer's: 100)")
    ap.add_argument("--batches", type=int, default=5, help="timed batches per configuration")
    ap.add_argument("--minutes", type=float, default=3.0, help="wall minutes per schedule in the race (0: skip)")
    ap.add_argument("--segment-batch", type=int, default=20,
                    help="batch size when timing the per-segment schedule (its cost per trajectory hardly depends on it)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--workers", type=int, default=0, help="loader worker processes")
    ap.add_argument("--race-rows", default="B4,A4", help="rows of the schedule race (comma-separated)")
    ap.add_argument("--skip-rates", action="store_true", help="only the schedule race (and --trained, --image-data)")
    ap.add_argument("--trained", action="append", default=[], metavar="ROW=RUN_DIR",
                    help="also time denormals kept vs flushed with a trained run's best.pt (repeatable); "
                         "fresh weights are timed for each row named")
    ap.add_argument("--baseline-rev", metavar="REV",
                    help="with --trained: also time each trained row's step at git revision REV vs the working tree")
    ap.add_argument("--rounds", type=int, default=3, help="alternating child runs per side for --baseline-rev")
    ap.add_argument("--step-batch", type=int, help="trajectories per batch for --baseline-rev (default the row's; "
                                                   "50 = one of two DDP ranks' share)")
    ap.add_argument("--step-child", help=argparse.SUPPRESS)
    ap.add_argument("--step-weights", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help="write the figures as JSON")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.step_child:  # a child of baseline_ratio: one side's figure as a JSON line
        print(json.dumps(step_cpu(a.step_child, a.data, a.batches, a.step_weights, a.step_batch)))
        return
    torch.set_flush_denormal(True)  # as the trainer runs (TrainConfig.flush_denormal); --trained compares both
    res: dict = {"threads": a.threads, "workers": a.workers, "cpus": os.cpu_count(), "load_avg": os.getloadavg(),
                 "data": str(a.data), "rates": []}
    rows = [] if a.skip_rates else [("A4", 0, 100), ("B4", 1, 100)]
    combos = (("trajectory", False), ("trajectory", True), ("segment", True))  # random batches = the old form
    for arch, st, bs in rows:
        for update, group in combos:
            b = bs if update == "trajectory" else a.segment_batch
            r = e2e_rate(arch, a.data, a.batches, update, st, b, a.workers, group)
            res["rates"].append(r)
            print(f"{arch} e2e {update:10s} {'whole envs' if group else 'random':10s} stage {r['stage']:8s}: "
                  f"{r['traj_per_s']:7.1f} traj/s wall, {r['traj_per_cpu_s']:7.1f} per CPU s "
                  f"({r['s_per_batch']:.2f} s/batch of {b}, {r['updates_per_batch']:.1f} updates); loader alone "
                  f"{r['loader_traj_per_s']:.0f} traj/s = {100 * r['loader_share']:.1f} % of the step", flush=True)
        old = next(x for x in res["rates"] if x["arch"] == arch and x["update"] == "trajectory" and not x["group_envs"])
        new = next(x for x in res["rates"] if x["arch"] == arch and x["update"] == "trajectory" and x["group_envs"])
        print(f"{arch}: whole-env batches {new['traj_per_cpu_s'] / old['traj_per_cpu_s']:.2f}x the random batches' "
              f"trajectories per CPU second (one update per batch)", flush=True)
    for arch in () if a.skip_rates else ("A1", "B3"):
        for r in independent_rate(arch, a.data, a.batches, 256, a.workers):
            res["rates"].append(r)
            print(f"{arch} independent {r['model']}: {r['tuples_per_s']:7.0f} tuples/s ({r['s_per_batch']:.3f} s/batch "
                  f"of 256); loader alone {r['loader_tuples_per_s']:.0f} tuples/s = {100 * r['loader_share']:.1f} %",
                  flush=True)
    if a.image_data is not None:
        # Image rows cannot train at full scale on this CPU: their epoch's cost, measured at the
        # trainer's batch (100 trajectories of 20 whole envs) on the stage that reads images.
        res["image_epoch"] = {}
        for arch in a.image_rows.split(","):
            st = next(i for i, s in enumerate(build(arch, seed=0).spec.curriculum) if s.observation == "image")
            r = e2e_rate(arch, a.image_data, a.batches, "trajectory", st, a.image_batch, a.workers)
            res["rates"].append(r)
            vs, vt = val_seconds(arch, a.image_data, st, a.image_batch)
            cpu_batch = a.image_batch / r["traj_per_cpu_s"]
            epoch_wall = 100 * r["s_per_batch"] + vs * 1000 / vt
            res["image_epoch"][arch] = {"cpu_s_per_batch": cpu_batch, "wall_s_per_batch": r["s_per_batch"],
                                        "val_wall_s_per_1000_traj": vs * 1000 / vt, "epoch_wall_s": epoch_wall}
            print(f"{arch} e2e stage {r['stage']} (images): {cpu_batch:.2f} CPU s / {r['s_per_batch']:.2f} wall s per "
                  f"batch of {a.image_batch}; loader {100 * r['loader_share']:.1f} % of the step; one epoch (100 batches "
                  f"+ val on 1,000 trajectories) ~ {epoch_wall / 60:.1f} wall min at this load, "
                  f"{100 * cpu_batch / 60:.1f} CPU min of training", flush=True)
    # One epoch = 100 training batches + validation on 200 val envs (1,000 trajectories).
    res["epoch"] = {}
    for arch, st, _ in rows:
        vs, vt = val_seconds(arch, a.data, st, 100)
        for update, group in combos:
            r = next(x for x in res["rates"] if x["arch"] == arch and x.get("update") == update
                     and x.get("group_envs") == group)
            epoch = 100 * 100 / r["traj_per_s"] + vs * 1000 / vt  # 100 batches of 100 trajectories
            key = f"{update}/{'envs' if group else 'random'}"
            res["epoch"][f"{arch}/{key}"] = epoch
            print(f"{arch} {key}: one epoch (100 batches + val on 1,000 trajectories) ~ {epoch / 60:.1f} min; "
                  f"early stop needs >= 41 epochs per stage", flush=True)
    if a.minutes > 0:
        res["race"] = {}
        for arch in a.race_rows.split(","):
            race = schedule_race(arch, a.data, a.minutes, 100, every_s=a.minutes * 60 / 6)
            res["race"][arch] = race
            final = {k: c[-1][2] for k, c in race.items()}
            best = min(final, key=final.get)
            print(f"{arch}: after {a.minutes} CPU min, val loss " + ", ".join(f"{k} {v:.4f}" for k, v in final.items())
                  + f"; lowest: {best} (trajectory/envs vs segment/random: "
                  f"{final['trajectory/envs'] / final['segment/random']:.3f})", flush=True)
    res["denormals"] = []
    for item in a.trained:
        arch, _, run = item.partition("=")
        for w in () if a.baseline_rev else (None, Path(run) / "best.pt"):
            r = denormal_rate(arch, a.data, a.batches, w)
            res["denormals"].append(r)
            print(f"{arch} ({r['weights']}): {r['cpu_s_per_batch_kept']:.3f} CPU s per batch with denormals, "
                  f"{r['cpu_s_per_batch_flushed']:.3f} flushed to zero: {r['ratio']:.2f}x", flush=True)
        if a.baseline_rev:
            r = baseline_ratio(arch, a.data, a.batches, Path(run) / "best.pt", a.baseline_rev, a.rounds, a.step_batch)
            res.setdefault("baseline", []).append(r)
            print(f"{arch} (trained, flushed, whole envs, batch {a.step_batch or 'default'}): "
                  f"{r['cpu_s_per_batch_baseline']:.3f} CPU s per batch at {a.baseline_rev}, "
                  f"{r['cpu_s_per_batch_ours']:.3f} here: {r['ratio']:.2f}x (medians of {a.rounds} alternating runs "
                  f"each)", flush=True)
    if a.out:
        a.out.write_text(json.dumps(res, indent=1, default=float))


if __name__ == "__main__":
    main()
