"""``danctl eval``: closed loop in test500. Thin: config -> ``dan.eval.evaluate.evaluate(cfg)`` -> one line."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import typer

from dan.eval.config import EvalConfig

_D = EvalConfig()  # every flag's default is the config's (stated once, in dan/eval/config.py; no torch)


def eval_cmd(
    split: Annotated[Literal["test500", "val", "train"], typer.Option(help="split whose fixed episodes are evaluated")] = _D.split,
    run: Annotated[Path | None, typer.Option(help="training run directory (runs/<arch>__<regime>__s<seed>)")] = _D.run,
    policy: Annotated[Literal["expert", "optimal", "qmdp", "stay", "random"] | None, typer.Option(help="reference policy (qmdp: exact belief, true model)")] = _D.policy,
    task: Annotated[Literal["A", "B", "C", "D"] | None, typer.Option(help="the task (with --run: the run's own task)")] = _D.task,
    envs: Annotated[int, typer.Option(help="evaluate envs 0..N-1 of the split")] = _D.envs,
    episodes_per_env: Annotated[int, typer.Option(help="fixed episodes 0..K-1 of each env")] = _D.episodes_per_env,
    workers: Annotated[int, typer.Option(help="worker processes")] = _D.workers,
    batch: Annotated[int | None, typer.Option(help="envs stepped in lockstep per process (default 50; "
                                                  "5 for B1 and C1, which solve a POMDP per env)")] = _D.batch,
    video: Annotated[int, typer.Option(help="write the first K episodes as VP9 WebM videos (camera, belief map, action)")] = _D.video,
    out: Annotated[Path | None, typer.Option("-o", "--output", "--out",
                                             help="output directory (default <run>/eval_<split> or "
                                                  "runs/ref_<policy>_<task>/eval_<split>)")] = _D.out,
    seed: Annotated[int, typer.Option(help="seed of the random policy")] = _D.seed,
    threads: Annotated[int, typer.Option(help="torch threads per process")] = _D.threads,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="a progress bar on stderr")] = True,
    restart: Annotated[bool, typer.Option("--restart", help="discard what a killed eval of this output finished "
                                                             "(by default a rerun resumes it)")] = False,
) -> None:
    """Evaluate a trained run or a reference policy in closed loop; per-episode CSV + summary JSON."""
    from dan.eval.evaluate import evaluate

    cfg = EvalConfig(split=split, task=task, policy=policy, run=run, envs=envs, episodes_per_env=episodes_per_env,
                     workers=workers, batch=batch, video=video, out=out, seed=seed,
                     threads=threads)
    res = evaluate(cfg, progress=progress, restart=restart)
    s = res.summary

    def pct(m):
        return "n/a" if s[m]["value"] is None else f"{100 * s[m]['value']:.1f}%"

    steps = s["mean_steps"]["value"]
    resumed = f" ({s['resumed_episodes']} of them from a killed eval)" if s.get("resumed_episodes") else ""
    print(f"wrote {res.out}: {len(res.rows)} episodes{resumed}, success {pct('success_rate')}, "
          f"steps {'n/a' if steps is None else f'{steps:.1f}'}, collisions {pct('collision_rate')}, "
          f"reward {s['mean_discounted_return']['value']:.2f} in {s['wall_s']:.1f} s")
