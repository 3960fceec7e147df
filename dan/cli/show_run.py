"""``danctl show run DIR -o model.png``: a trained DAN's learned models beside the true ones."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dan.cli.common import check_writable, epilog, write_image
from dan.cli.show import IndexOpt, OutOpt, SplitOpt, app


@app.command("run", epilog=epilog("show run"))
def show_run(
    run: Annotated[Path, typer.Argument(help="training run directory (runs/<arch>__<regime>__s<seed>)")],
    output: OutOpt,
    split: SplitOpt = "test500",
    index: IndexOpt = 0,
    episode: Annotated[int, typer.Option(help="fixed episode k of the env whose belief is shown")] = 0,
) -> None:
    """T kernels per action, R heat maps, Z for one observation and the belief over an episode, learned vs true."""
    import torch

    from dan.eval.runs import load_policy, open_run
    from dan.sim import episode as dataset_episode

    check_writable(output)
    info = open_run(run)
    dataset_episode(split, index, episode)        # a bad split, index or episode fails before any work
    from dan.eval.inspect import model_sheet
    torch.set_num_threads(1)
    img = model_sheet(load_policy(info), split, index, episode, camera=info.camera)
    write_image(output, img)
    print(f"wrote {output}: {info.spec.id} on {split}[{index}] episode {episode}, {img.shape[1]} x {img.shape[0]} pixels")


@app.command("curves", epilog=epilog("show curves"))
def show_curves(
    runs: Annotated[list[Path], typer.Argument(help="training run directories (their metrics.csv)")],
    output: OutOpt,
    title: Annotated[str | None, typer.Option(help="title line of the picture")] = None,
) -> None:
    """Validation (thick) and training (thin) loss per epoch of each run, stages in order, log scale."""
    from dan.eval.curves import draw_curves, read_curve

    check_writable(output)
    curves = [read_curve(r) for r in runs]
    img = draw_curves(curves, title=title)
    write_image(output, img)
    print(f"wrote {output}: {len(curves)} run(s), {max(len(c.val) for c in curves)} epochs")
