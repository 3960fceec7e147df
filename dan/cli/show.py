"""``danctl show``: pictures a person can judge (top-down maps; camera views are in show_render)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import typer

from dan.cli.common import check_writable, epilog, parse_states, write_image
from dan.errors import DanError

app = typer.Typer(no_args_is_help=True, help="Draw environments and views as pictures.")

SplitOpt = Annotated[Literal["test500", "train", "val"], typer.Option(help="the world's split")]
IndexOpt = Annotated[int, typer.Option(help="environment index within the split")]
SeedOpt = Annotated[int, typer.Option(help="root seed of the train/val streams (test500 is fixed)")]
OutOpt = Annotated[Path, typer.Option("-o", "--output", help="picture to write (.png or .jpg)")]


@app.command("env", epilog=epilog("show env"))
def show_env(
    output: OutOpt,
    split: SplitOpt = "test500",
    index: IndexOpt = 0,
    seed: SeedOpt = 0,
    belief: Annotated[Literal["episode", "full", "subset", "none"], typer.Option(
        help="initial belief to draw: episode (dataset episode --episode), full or subset (the expert "
             "benchmark's episodes), none")] = "episode",
    episode: Annotated[int, typer.Option(help="dataset episode k of the env (what `danctl gen` stores)")] = 0,
    trajectory: Annotated[str, typer.Option(help="states to overlay, e.g. '1,1,E 2,1,E 2,1,N'")] = "",
    scale: Annotated[int, typer.Option(help="pixels per cell")] = 36,
) -> None:
    """Top-down picture: maze, furniture by type, goal, initial-belief states, trajectory."""
    from dan.sim import episode as dataset_episode
    from dan.sim import probe_episode
    from dan.worldgen import world_for
    from dan.worldgen.draw import draw_world

    check_writable(output)
    if belief not in ("episode", "full", "subset", "none"):
        raise DanError(f"unknown belief {belief!r}; choose episode, full, subset or none")
    if not 8 <= scale <= 200:
        raise DanError(f"scale must be in 8..200 pixels per cell, got {scale}")
    world = world_for(split, index, seed)
    mask = None
    if belief == "episode":
        mask = dataset_episode(split, index, episode, seed).belief
    elif belief != "none":
        mask = probe_episode(split, index, belief, seed).belief  # type: ignore[arg-type]
    path = None
    if trajectory:
        path = np.array(parse_states(trajectory))
        n = world.walls.shape[0]
        if (path[:, :2] < 0).any() or (path[:, :2] >= n).any():
            raise DanError(f"trajectory leaves the {n} x {n} grid")
    write_image(output, draw_world(world, belief=mask, trajectory=path, scale=scale))
    print(f"wrote {output}: {split}[{index}] world {world.fingerprint()}, {len(world.furniture)} pieces of furniture, "
          f"goal {world.goal}")
