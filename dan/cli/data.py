"""``danctl check | info | export``: inspect and convert a dataset. Thin wrappers over dan.datasets."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated, Literal

import typer

from dan.errors import DanError

class Split(str, Enum):   # an Enum: typer takes no list of Literal values (repeatable --split)
    train = "train"
    val = "val"
    test500 = "test500"


DirArg = Annotated[Path, typer.Argument(help="dataset directory (made by danctl gen)")]


def check(root: DirArg) -> None:
    """Verify schema, counts and per-shard checksums; name any corrupted shard."""
    from dan.datasets import check_dataset

    r = check_dataset(root)
    print(f"ok {root}: {r['shards']} shards, {r['episodes']} episodes, {r['bytes'] / 2**20:.1f} MiB verified")


def info(root: DirArg,
         as_json: Annotated[bool, typer.Option("--json", help="print the summary as JSON")] = False) -> None:
    """Summarise envs, trajectories, steps, sizes and expert statistics."""
    from dan.datasets import dataset_info, format_info

    s = dataset_info(root)
    print(json.dumps(s, indent=1) if as_json else format_info(s))


def export(root: DirArg,
           output: Annotated[Path, typer.Option("-o", "--output", help="file (hdf5, e.g. out.hdf5) or new directory "
                                                                        "(lerobot) to write")],
           format: Annotated[Literal["hdf5", "lerobot"], typer.Option("--format", help="hdf5: robomimic's layout; "
                                                                         "lerobot: a LeRobot v3.0 dataset")] = "hdf5",
           task: Annotated[Literal["A", "B", "C", "D"], typer.Option(help="the task (C and D include images)")] = "B",
           split: Annotated[list[Split], typer.Option(help="splits to include (repeatable)")] = [Split.train, Split.val],  # noqa: B006
           limit: Annotated[int | None, typer.Option(help="at most this many trajectories")] = None,
           env_split: Annotated[Literal["train", "val", "test500"] | None, typer.Option(
               help="hdf5: the split whose worlds env_args builds (default: the first --split)")] = None,
           progress: Annotated[bool, typer.Option("--progress/--no-progress", help="a progress bar on stderr")] = True,
           ) -> None:
    """Export one task's trajectories: robomimic's HDF5 (data/demo_N) or a LeRobot v3.0 dataset."""
    if format == "lerobot":
        from dan.datasets.lerobot import export_lerobot

        if env_split is not None:
            raise DanError("--env-split is for --format hdf5 (robomimic's env_args)")
        r = export_lerobot(root, output, task=task, splits=tuple(Split(s).value for s in split), limit=limit, progress=progress)
        print(f"wrote {r['path']}: {r['demos']} episodes, {r['steps']} frames (task {task}, LeRobot v3.0)")
        return
    from dan.datasets.export import export_hdf5

    r = export_hdf5(root, output, task=task, splits=tuple(Split(s).value for s in split), limit=limit, progress=progress, env_split=env_split)
    print(f"wrote {r['path']}: {r['demos']} demos, {r['steps']} steps (task {task}, robomimic layout)")
