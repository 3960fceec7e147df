"""``danctl check | info | export``: inspect and convert a dataset. Thin wrappers over dan.datasets."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from dan.errors import DanError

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
           output: Annotated[Path, typer.Option("-o", "--output", help="file to write, e.g. out.hdf5")],
           format: Annotated[str, typer.Option("--format", help="hdf5 (robomimic layout)")] = "hdf5",
           task: Annotated[str, typer.Option(help="A | B | C | D (C and D include images)")] = "B",
           split: Annotated[list[str], typer.Option(help="splits to include (repeatable)")] = ["train", "val"],  # noqa: B006
           limit: Annotated[int | None, typer.Option(help="at most this many trajectories")] = None) -> None:
    """Export one task's trajectories (robomimic's data/demo_N layout)."""
    from dan.datasets.export import FORMATS, export_hdf5

    if format not in FORMATS:
        raise DanError(f"unknown export format {format!r}; choose one of {', '.join(FORMATS)}")
    r = export_hdf5(root, output, task=task, splits=tuple(split), limit=limit)
    print(f"wrote {r['path']}: {r['demos']} demos, {r['steps']} steps (task {task}, robomimic layout)")
