"""``danctl train``: the architectures of the results table (``--list``) and training one of them.

Thin (STYLE.md pattern 8): flags -> :class:`~dan.training.config.TrainConfig` ->
``dan.training.train.train(cfg)`` -> one summary line.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Literal

import typer

from dan.errors import DanError
from dan.training.config import FLAGS, TrainConfig, config_from, read_config_file

_D = TrainConfig()  # flag defaults are the config's, never retyped


def train(ctx: typer.Context,
          list_: Annotated[bool, typer.Option("--list", help="print the architectures (id, task, architecture, V, F, P, C)")]
          = False,
          regime: Annotated[Literal["e2e", "independent"], typer.Option(help="end to end, or each model on its own")] = _D.regime,
          arch: Annotated[str | None, typer.Option(help="architecture id of the table (see --list)")] = _D.arch,
          arch_file: Annotated[Path | None, typer.Option(help="or a JSON/TOML architecture file")] = _D.arch_file,
          data: Annotated[Path | None, typer.Option(help="dataset directory (danctl gen); required")] = None,
          out: Annotated[Path | None, typer.Option("-o", "--output", "--out",
                                                   help="run directory (default runs/<arch>__<regime>__s<seed>)")] = _D.out,
          device: Annotated[Literal["auto", "cpu", "cuda"], typer.Option(help="where to train (auto: cuda if present)")] = _D.device,
          max_epochs: Annotated[int | None, typer.Option(help="cap on epochs per stage / model (default: early stop)")]
          = _D.max_epochs,
          envs: Annotated[int | None, typer.Option(help="train on the first N train environments")] = _D.envs,
          seed: Annotated[int, typer.Option(help="seed of weights, data order and every RNG")] = _D.seed,
          resume: Annotated[bool, typer.Option("--resume", help="continue the run in --out from its last checkpoint "
                                                                 "(a run stopped before its first checkpoint starts "
                                                                 "again from the beginning)")]
          = _D.resume,
          workers: Annotated[int, typer.Option(help="loader worker processes (fixed per run: part of the data order; "
                                                          "at most 4 per core, 64)")]
          = _D.workers,
          update: Annotated[Literal["trajectory", "segment"], typer.Option(help="e2e updates: trajectory (one per batch, ours) or "
                                                   "segment (per BPTT segment, the paper's)")] = _D.update,
          group_envs: Annotated[bool, typer.Option("--group-envs/--no-group-envs",
                                                   help="e2e batches of whole environments (Q once per map)")] = _D.group_envs,
          epoch_batches: Annotated[int, typer.Option(help="training batches per epoch (0: one pass)")] = _D.epoch_batches,
          batch_size: Annotated[int | None, typer.Option(help="e2e trajectories per batch (default 100, unstructured 64)")]
          = _D.batch_size,
          lr: Annotated[float | None, typer.Option(help="e2e RMSProp learning rate (default 1e-3, Task D 5e-4, "
                                                         "unstructured 5e-4)")] = _D.lr,
          bptt: Annotated[int | None, typer.Option(help="e2e BPTT segment length (default 4; Task D and unstructured 8)")]
          = _D.bptt,
          val_envs: Annotated[int, typer.Option(help="validate on the first N val environments")] = _D.val_envs,
          threads: Annotated[int, typer.Option(help="torch intra-op threads")] = _D.threads,
          flush_denormal: Annotated[bool, typer.Option("--flush-denormal/--no-flush-denormal",
                                                       help="flush denormal floats to zero while training "
                                                            "(about 1.8x faster trained steps on x86)")] = _D.flush_denormal,
          progress: Annotated[bool, typer.Option("--progress/--no-progress", help="tqdm bar per epoch (each epoch's "
                                                                                   "line is printed either way)")] = _D.progress,
          wandb: Annotated[bool, typer.Option("--wandb", help="also log to Weights & Biases (pip install "
                                                              "'danctl\\[wandb]'; offline unless WANDB_MODE=online)")] = _D.wandb,
          reuse: Annotated[list[str] | None, typer.Option(help="ROW=DIR: the run of a row whose trained part this row "
                                                             "reuses (D7: D5, D8: D6; default: beside --out)")] = _D.reuse,
          search_epochs: Annotated[int, typer.Option(help="unstructured rows: epoch cap of each N x L x D search "
                                                          "point (0: no search)")] = _D.search_epochs,
          search_envs: Annotated[int | None, typer.Option(help="unstructured rows: train environments per search "
                                                               "point (default: as --envs)")] = _D.search_envs,
          search_grid: Annotated[str | None, typer.Option(help="unstructured rows: N:L:D comma lists, e.g. "
                                                               "3,4,5:128,256,512:512,1024,2048 (the paper's grid)")] = _D.search_grid,
          snapshots: Annotated[bool, typer.Option("--snapshots", help="also keep every epoch's model in <out>/snapshots/ "
                                                              "(for danctl select: choose by closed-loop success)")]
          = _D.snapshots,
          ddp: Annotated[bool, typer.Option("--ddp", help="data parallel over the processes torchrun starts (automatic "
                                                        "under torchrun with more than one)")] = _D.ddp,
          config: Annotated[Path | None, typer.Option("--config", help="a JSON or TOML file of train config fields "
                                                      "(the settings without a flag: clip_norm, patience, ind_lr, "
                                                      "...; a flag given wins over the file)")] = None,
          ) -> None:
    """Train an architecture (--regime e2e|independent --arch ID --data DIR), or list them (--list)."""
    if list_:
        from dan.training.archs import format_table

        typer.echo(format_table(), nl=False)
        return
    if arch is None and arch_file is None and config is None:
        typer.echo(ctx.get_help())
        raise typer.Exit(0)
    from dan.training.train import train as run

    # Every flag is the TrainConfig field of its name; only those given override --config FILE.
    given = {k: (v.value if isinstance(v, Enum) else v) for k, v in ctx.params.items()
             if k in FLAGS and ctx.get_parameter_source(k).name != "DEFAULT"}
    if "reuse" in given:
        given["reuse"] = tuple(given["reuse"] or ())
    fields = read_config_file(config) if config is not None else {}
    if "data" not in given and "data" not in fields:
        raise DanError("--data DIR is required (a dataset made by `danctl gen`)")
    cfg = config_from(fields, given, config)
    s = run(cfg)
    if s.get("rank", 0) != 0:  # under torchrun: one summary line, rank 0's
        return
    if s["already_complete"]:
        typer.echo(f"{s['out']}: the run is already complete ({s['epochs']} epochs)")
        return
    arch, regime = cfg.arch or cfg.arch_file, cfg.regime
    if s["epochs"] == 0:   # C1: every model reused or the shared CNN, nothing of its own to train
        typer.echo(f"composed {arch} ({regime}) -> {s['out']}: no model of its own to train "
                   f"(reused or shared, see its config.json), {s['wall_s'] / 60:.1f} min")
        return
    typer.echo(f"trained {arch} ({regime}) -> {s['out']}: {s['epochs']} epochs, {s['updates']} updates, "
               f"best val loss {s['best_val_loss']:.4f} ({s['last_stage']}), {s['wall_s'] / 60:.1f} min"
               + (f"; search chose N={s['search']['n_conv']} L={s['search']['lstm']} D={s['search']['hidden']}"
                  if "search" in s else ""))

