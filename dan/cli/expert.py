"""``danctl expert solve`` and ``danctl expert export-pomdp``: thin wrappers over dan.expert.solve."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Literal

import typer

from dan.cli.common import check_writable, epilog
from dan.errors import DanError
from dan.expert.trajectory import SolverConfig

_D = SolverConfig()  # the flags' defaults are the config's

app = typer.Typer(no_args_is_help=True, help="The clairvoyant expert: solve, export.")


def _episode(split: str, index: int, episode: int, belief: str | None, seed: int):
    """The stored dataset episode ``episode`` of the env, or with --belief the probe episode of that kind."""
    from dan.sim import episode as dataset_episode
    from dan.sim import probe_episode

    if belief is not None:
        if episode != 0:
            raise DanError(f"--belief {belief} gives the expert benchmark's probe episode; --episode {episode} "
                           f"picks a dataset episode: give one of them")
        return probe_episode(split, index, belief, seed)  # type: ignore[arg-type]
    return dataset_episode(split, index, episode, seed)


EpisodeOpt = typer.Option(0, help="dataset episode k of the env (what `danctl gen` stores as trajectory k)")
BeliefOpt = typer.Option(None, help="instead of --episode: the expert benchmark's episode of this belief kind "
                                    "(full: all free states)")
SeedOpt = typer.Option(0, help="root seed of the train/val worlds and episodes, as in gen (test500 is fixed)")


@app.command(epilog=epilog("expert solve"))
def solve(split: Literal["test500", "train", "val"] = typer.Option("test500", help="the world's split"),
          index: int = typer.Option(0, help="world index in the split"),
          episode: int = EpisodeOpt,
          belief: Literal["full", "subset"] | None = BeliefOpt,
          seed: int = SeedOpt,
          expert: Literal["pomdp", "qmdp"] = typer.Option("pomdp", help="pomdp (set-belief expert) or qmdp (weak baseline)"),
          solver: Literal["search", "rollout"] = typer.Option(_D.solver, help="search (bounded AO*, to the --gap) or rollout (fast)"),
          gap: float = typer.Option(_D.epsilon, help="search: stop when the bound gap at b0 is this fraction of |lower|"),
          epsilon: float | None = typer.Option(None, "--epsilon", hidden=True, help="old name of --gap"),
          max_nodes: int = typer.Option(_D.max_nodes, help="search: node budget"),
          as_json: bool = typer.Option(False, "--json", help="print one JSON object")) -> None:
    """Solve the Task B/C expert at the episode's initial belief and roll it out."""
    from dan.expert.solve import solve_env

    if expert not in ("pomdp", "qmdp"):
        raise DanError(f"unknown expert {expert!r}; choose pomdp or qmdp")
    cfg = replace(_D, solver=solver, epsilon=gap if epsilon is None else epsilon, max_nodes=max_nodes)
    cfg.validate()
    r = solve_env(_episode(split, index, episode, belief, seed), expert, cfg)  # type: ignore[arg-type]
    if as_json:
        print(json.dumps(r.as_dict()))
        return
    print(f"{r.episode} (|b0|={r.belief_size}) expert={expert} ({r.solver}): "
          f"value in [{r.lower_bound:.4f}, {r.upper_bound:.4f}] (gap {100 * r.gap:.2f}%, QMDP bound "
          f"{r.qmdp_bound:.4f}), solved in {r.solve_time:.3f}s; roll-out: "
          f"{'success' if r.success else 'FAILURE'} in {r.steps} steps, return {r.discounted_return:.3f}, "
          f"{r.collisions} collisions")


@app.command("export-pomdp", epilog=epilog("expert export-pomdp"))
def export_pomdp(split: Literal["test500", "train", "val"] = typer.Option("test500", help="the world's split"),
                 index: int = typer.Option(0, help="world index in the split"),
                 episode: int = EpisodeOpt,
                 belief: Literal["full", "subset"] | None = BeliefOpt,
                 seed: int = SeedOpt,
                 output: Path = typer.Option(..., "-o", "--output", "--out", help="output .pomdp file")) -> None:
    """Write the POMDP and initial belief that `danctl expert solve` uses, in Cassandra's .pomdp format."""
    from dan.expert.solve import export_pomdp as run
    from dan.sim import GAMMA

    check_writable(output)
    n_states, n_b0 = run(_episode(split, index, episode, belief, seed), output)
    print(f"wrote {output}: {n_states} states ({n_b0} in b0), 4 actions, 8 observations; "
          f"its value at start is {GAMMA} x ours at b0")
