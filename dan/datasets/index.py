"""The parquet index: one row per episode (env, split, trajectory, task, offsets, ...), one per env."""

from __future__ import annotations

import os
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from dan.datasets.schema import ENVS_INDEX_PATH, EPISODES_INDEX_PATH, TMP_PREFIX

EPISODE_SCHEMA = pa.schema([
    ("split", pa.string()), ("shard", pa.int32()), ("env", pa.int64()), ("local", pa.int32()),
    ("traj", pa.int16()), ("task", pa.string()), ("offset", pa.int64()), ("length", pa.int32()),
    ("start", pa.int32()), ("final_state", pa.int32()), ("belief_size", pa.int32()), ("success", pa.bool_()),
    ("discounted_return", pa.float64()), ("return", pa.float64()), ("n_collisions", pa.int32()),
    ("n_unexpected", pa.int32()), ("lower_bound", pa.float64()), ("upper_bound", pa.float64()),
    ("solve_time", pa.float64()),
])
ENV_SCHEMA = pa.schema([
    ("split", pa.string()), ("shard", pa.int32()), ("env", pa.int64()), ("local", pa.int32()),
    ("seed_root", pa.int64()), ("seed_split", pa.int64()), ("seed_index", pa.int64()), ("goal_x", pa.int32()),
    ("goal_y", pa.int32()), ("n_furniture", pa.int32()), ("n_free", pa.int32()), ("fingerprint", pa.string()),
])


def _write(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{TMP_PREFIX}{path.name}.{os.getpid()}")
    pq.write_table(table, tmp, compression="zstd")
    os.replace(tmp, path)


def write_index(root: Path, markers: list[dict]) -> None:
    """Both index tables from the shards' done markers (in plan order), published atomically."""
    episodes = [r for m in markers for r in m["episodes"]]
    envs = [r for m in markers for r in m["envs"]]
    _write(pa.Table.from_pylist(episodes, schema=EPISODE_SCHEMA), Path(root) / EPISODES_INDEX_PATH)
    _write(pa.Table.from_pylist(envs, schema=ENV_SCHEMA), Path(root) / ENVS_INDEX_PATH)
