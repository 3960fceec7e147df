"""``danctl expert solve`` and ``danctl expert export-pomdp``: thin wrappers over dan.expert.solve."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from dan.cli.common import check_writable
from dan.errors import DanError

app = typer.Typer(no_args_is_help=True, add_completion=False, help="The clairvoyant expert: solve, export.")


def _kind(belief: str) -> str:
    if belief not in ("full", "subset"):
        raise DanError(f"unknown belief kind {belief!r}; choose full or subset")
    return belief


@app.command()
def solve(split: str = typer.Option("test500", help="train | val | test500"),
          index: int = typer.Option(0, help="world index in the split"),
          belief: str = typer.Option("full", help="full (all free states) | subset"),
          expert: str = typer.Option("pomdp", help="pomdp (set-belief expert) | qmdp (weak baseline)"),
          solver: str = typer.Option("search", help="search (bounded AO*, gap <= epsilon) | rollout (fast)"),
          epsilon: float = typer.Option(0.001, help="search: stop at this relative bound gap"),
          max_nodes: int = typer.Option(60_000, help="search: node budget"),
          as_json: bool = typer.Option(False, "--json", help="print one JSON object")) -> None:
    """Solve the Task B/C expert at the episode's initial belief and roll it out."""
    from dan.expert import SolverConfig
    from dan.expert.solve import solve_env

    if expert not in ("pomdp", "qmdp"):
        raise DanError(f"unknown expert {expert!r}; choose pomdp or qmdp")
    cfg = SolverConfig(solver=solver, epsilon=epsilon, max_nodes=max_nodes)  # type: ignore[arg-type]
    cfg.validate()
    r = solve_env(split, index, _kind(belief), expert, cfg)  # type: ignore[arg-type]
    if as_json:
        print(json.dumps(r.as_dict()))
        return
    print(f"{split}[{index}] belief={belief} (|b0|={r.belief_size}) expert={expert} ({r.solver}): "
          f"value in [{r.lower_bound:.4f}, {r.upper_bound:.4f}] (gap {100 * r.gap:.2f}%, QMDP bound "
          f"{r.qmdp_bound:.4f}), solved in {r.solve_time:.3f}s; roll-out: "
          f"{'success' if r.success else 'FAILURE'} in {r.steps} steps, return {r.discounted_return:.3f}, "
          f"{r.collisions} collisions")


@app.command("export-pomdp")
def export_pomdp(split: str = typer.Option("test500", help="train | val | test500"),
                 index: int = typer.Option(0, help="world index in the split"),
                 belief: str = typer.Option("full", help="full | subset"),
                 out: Path = typer.Option(..., "-o", "--out", help="output .pomdp file")) -> None:
    """Write the POMDP and initial belief that ``solve`` uses, in Cassandra's .pomdp format."""
    from dan.expert.solve import export_pomdp as run

    check_writable(out)
    n_states, n_b0 = run(split, index, _kind(belief), out)  # type: ignore[arg-type]
    print(f"wrote {out}: {n_states} states ({n_b0} in b0), 4 actions, 8 observations; "
          "its value at start is 0.99 x ours at b0")
