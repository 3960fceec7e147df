"""``danctl show view`` and ``danctl show views``: the robot camera's images, for people to judge."""

from __future__ import annotations

from typing import Annotated

import typer

from dan.cli.common import check_writable, epilog, parse_state, parse_states, write_image
from dan.cli.show import IndexOpt, OutOpt, SeedOpt, SplitOpt, app
from dan.errors import DanError


@app.command("view", epilog=epilog("show view"))
def show_view(
    output: OutOpt,
    state: Annotated[str, typer.Option(help="robot state x,y,θ (θ: 0..3 or E N W S)")],
    split: SplitOpt = "test500",
    index: IndexOpt = 0,
    seed: SeedOpt = 0,
    zoom: Annotated[int, typer.Option(help="enlarge the 80 x 40 image this many times (1: as rendered)")] = 4,
) -> None:
    """The robot camera's 80 x 40 image at one state."""
    import cv2

    from dan.render import render_views
    from dan.worldgen import world_for

    check_writable(output)
    if not 1 <= zoom <= 16:
        raise DanError(f"zoom must be in 1..16, got {zoom}")
    xyt = parse_state(state)
    world = world_for(split, index, seed)
    img = render_views(world, [xyt])[0]
    img = cv2.resize(img, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_NEAREST)
    write_image(output, img[..., ::-1])
    print(f"wrote {output}: {split}[{index}] world {world.fingerprint()}, view from {xyt}, "
          f"{img.shape[1]} x {img.shape[0]} pixels")


@app.command("views", epilog=epilog("show views"))
def show_views(
    output: OutOpt,
    split: SplitOpt = "test500",
    index: IndexOpt = 0,
    seed: SeedOpt = 0,
    states: Annotated[str, typer.Option(help="trajectory to show, e.g. '1,1,E 2,1,E 2,1,N' "
                                              "(default: a shortest path from --start to the goal)")] = "",
    start: Annotated[str, typer.Option(help="start x,y,θ of the default path (default: the true start of "
                                            "dataset episode --episode)")] = "",
    steps: Annotated[int, typer.Option(help="states of the default path")] = 12,
    episode: Annotated[int, typer.Option(help="dataset episode k whose true start begins the default path")] = 0,
    zoom: Annotated[int, typer.Option(help="enlarge each view this many times")] = 2,
) -> None:
    """Contact sheet: the views along a trajectory beside the top-down map."""
    import numpy as np

    from dan.render.sheet import contact_sheet, path_to_goal
    from dan.sim import episode as dataset_episode
    from dan.sim import state_xyt
    from dan.worldgen import world_for

    check_writable(output)
    if not 1 <= steps <= 60:
        raise DanError(f"steps must be in 1..60, got {steps}")
    world = world_for(split, index, seed)
    if states:
        path = np.asarray(parse_states(states))
        if len(path) > 60:
            raise DanError(f"at most 60 states fit a contact sheet, got {len(path)}")
    else:
        if start:
            s0 = parse_state(start)
        else:
            s0 = tuple(int(v) for v in state_xyt(dataset_episode(split, index, episode, seed).start))
        path = path_to_goal(world, s0, steps)
    sheet = contact_sheet(world, path, zoom=zoom)
    write_image(output, sheet[..., ::-1])
    print(f"wrote {output}: {split}[{index}] world {world.fingerprint()}, {len(path)} views "
          f"from {tuple(int(v) for v in path[0])}")
