"""``danctl gen``: build (or resume) a dataset. Thin: config -> ``dan.datasets.generate(cfg)`` -> one line."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated, Literal

import typer

from dan.datasets.config import GenConfig
from dan.errors import DanError


def _workers(text: str) -> int | str:
    if text == "auto":
        return "auto"
    try:
        return int(text)
    except ValueError:
        raise DanError(f"--workers must be a positive integer or 'auto', got {text!r}") from None


_D = GenConfig()  # every flag's default is the config's (stated once, in dan/datasets/config.py)


def gen(
    envs: Annotated[int, typer.Option(help="train environments")] = _D.envs,
    val: Annotated[int | None, typer.Option(help="val environments (default envs/10, at least 1)")] = _D.val,
    test: Annotated[int, typer.Option(help="keep the first K of the 500 fixed test500 worlds")] = _D.test,
    traj_per_env: Annotated[int, typer.Option(help="trajectories per environment")] = _D.traj_per_env,
    output: Annotated[Path, typer.Option("-o", "--output", "--out",
                                         help="dataset directory (resumed if it holds the same config)")] = _D.out,
    workers: Annotated[str, typer.Option(help="worker processes, or auto (= core count)")] = str(_D.workers),
    expert: Annotated[Literal["pomdp", "qmdp"], typer.Option(help="expert for Tasks B/C and D")] = _D.expert,
    images: Annotated[bool, typer.Option("--images/--no-images", help="render Task C/D images")] = _D.images,
    seed: Annotated[int, typer.Option(help="root seed of train/val worlds and beliefs (test500 is fixed)")] = _D.seed,
    shard_envs: Annotated[int, typer.Option(help="environments per shard (memory per worker grows with it)")] = _D.shard_envs,
    solver: Annotated[Literal["search", "rollout"], typer.Option(help="B/C expert's solve at b0: search (bounded AO*) or rollout (faster)")] = _D.solver.solver,
    gap: Annotated[float, typer.Option(help="search: stop when the bound gap at b0 is this fraction of |lower|")] = _D.solver.epsilon,
    epsilon: Annotated[float | None, typer.Option("--epsilon", hidden=True, help="old name of --gap")] = None,
    d_bounds: Annotated[bool, typer.Option("--d-bounds/--no-d-bounds", help="Task D: also report bounds at b0 (slower)")] = _D.d_bounds,
    executor: Annotated[Literal["local", "ray"], typer.Option(help="local (a process pool) or ray (Ray tasks; pip install 'danctl\\[ray]')")] = _D.executor,
    address: Annotated[str | None, typer.Option(help="ray: the cluster to join, auto | HOST:PORT (default: start a local one with --workers CPUs)")] = _D.address,
    ray_timeout: Annotated[float, typer.Option(help="ray: seconds to start the local cluster or reach --address's (a busy machine starts one slowly)")] = _D.ray_timeout,
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="a progress bar on stderr")] = True,
) -> None:
    """Generate train/val/test500: worlds, expert trajectories (Tasks A, B/C, D), images."""
    from dan.datasets import generate

    cfg = GenConfig(envs=envs, val=val, test=test, traj_per_env=traj_per_env, out=output, workers=_workers(workers),
                    expert=expert, images=images, seed=seed, shard_envs=shard_envs,
                    solver=replace(_D.solver, solver=solver, epsilon=gap if epsilon is None else epsilon), d_bounds=d_bounds,
                    executor=executor, address=address, ray_timeout=ray_timeout)
    info = generate(cfg, progress=progress)
    splits = ", ".join(f"{k} {v['n_envs']}" for k, v in info["splits"].items())
    steps = sum(sum(v["n_steps"].values()) for v in info["splits"].values())
    frames = sum(v["n_frames"] for v in info["splits"].values())
    mib = sum(s["bytes"] for s in info["shards"]) / 2**20
    st = info["stats"]
    resumed = ""
    if st["shards_kept_verified"]:  # a resume: say what was trusted, and on what grounds
        resumed = f"; resumed: {st['shards_kept_verified']} finished shards kept (checksums verified)"
    if st["shards_rebuilt_damaged"]:
        resumed += (f", {len(st['shards_rebuilt_damaged'])} damaged shard(s) rebuilt "
                    f"({', '.join(st['shards_rebuilt_damaged'])})")
    print(f"wrote {output}: envs {splits}; {steps} steps, {frames} frames, {len(info['shards'])} shards, "
          f"{mib:.1f} MiB in {st['wall_s_last_run']:.1f} s{resumed}")
