"""Dataset-test fixtures: a small dataset of sim rollouts (storage layer without the expert)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from dan.datasets import GenConfig
from dan.datasets.config import shard_plan
from dan.datasets.generator import finalize, prepare_dir
from dan.datasets.shards import padding
from dan.datasets.records import shard_arrays
from dan.datasets.schema import TRAJ_KINDS
from dan.datasets.writer import publish_shard
from tests.conftest import sim_env_data


def build_sim_dataset(root: Path, envs=3, val=2, test=1, shard_envs=2, n_traj=2) -> GenConfig:
    """A dataset whose trajectories are sim rollouts: exercises the storage layer alone."""
    cfg = GenConfig(envs=envs, val=val, test=test, traj_per_env=n_traj, shard_envs=shard_envs, out=root, images=False)
    prepare_dir(cfg)
    markers = []
    for split, shard, a, b in shard_plan(cfg):
        data = [sim_env_data(split, i, n_traj=n_traj) for i in range(a, b)]
        arrays, attrs, eps, env_rows = shard_arrays(data, n_traj, False, split, shard, *padding(cfg))
        n_steps = {k: int(arrays[f"{k}/meta/episode_ends"][-1]) for k in TRAJ_KINDS}
        markers.append(publish_shard(root, split, shard, arrays, attrs, {
            "config_hash": cfg.identity_hash(), "env_start": a, "env_stop": b, "n_steps": n_steps,
            "n_frames": 0, "episodes": eps, "envs": env_rows}))
    finalize(cfg, root, markers)
    return cfg


@pytest.fixture(scope="session")
def _sim_dataset_once(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim") / "ds"
    build_sim_dataset(root)
    return root


@pytest.fixture
def sim_dataset(tmp_path, _sim_dataset_once):
    """A fresh copy per test (tests may damage it)."""
    shutil.copytree(_sim_dataset_once, tmp_path / "ds")
    return tmp_path / "ds"
