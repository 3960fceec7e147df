"""Schema, shard publishing, index, reader version check and `check`, on real worlds and real sim rollouts."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr

from dan.datasets import DatasetReader, check_dataset, dataset_info, format_info
from dan.datasets.schema import INFO_PATH, TRAJ_KINDS
from dan.errors import DanError
from dan.sim import NavPOMDP


def test_layout_is_plain_zarr_and_parquet(sim_dataset):
    info = json.loads((sim_dataset / INFO_PATH).read_text())
    assert info["schema_version"][0] == 1 and len(info["shards"]) == 2 + 1 + 1
    ep = pq.read_table(sim_dataset / "index/episodes.parquet").to_pydict()
    assert len(ep["env"]) == (3 + 2 + 1) * 2 * 3
    row = 0  # the first episode, read with plain zarr only
    g = zarr.open_group(str(sim_dataset / "shards" / ep["split"][row] / f"shard-{ep['shard'][row]:05d}.zarr"), mode="r")
    kind, off, L = ep["task"][row], ep["offset"][row], ep["length"][row]
    actions = g[f"{kind}/data/action"][off:off + L]
    assert len(actions) == L and g[f"{kind}/meta/episode_ends"][0] == L
    assert g["envs/walls"].shape == (2, 19, 19) and g["envs/init_belief"].shape == (2, 2, 1444)
    assert "image" not in g["BC/data"]
    assert g.attrs["appearance"][0]["wall_texture"] in ("checker", "gradient", "flat")
    n_files = sum(1 for p in sim_dataset.rglob("*") if p.is_file())
    assert n_files < 4 * 130, n_files  # a bounded number of files per shard


def test_resimulating_stored_actions_reproduces_next_states_bits_rewards(sim_dataset):
    ds = DatasetReader(sim_dataset)
    for split in ("train", "val"):
        for shard in ds.shards_of(split):
            g = ds.shard(split, shard)
            occ, walls, goal = g["envs/occupied"][...], g["envs/walls"][...], g["envs/goal"][...]
            for kind in TRAJ_KINDS:
                ends = g[f"{kind}/meta/episode_ends"][...]
                env_of = g[f"{kind}/meta/episode_env"][...]
                d = {k: g[f"{kind}/data/{k}"][...] for k in ("state", "action", "next_state", "reward", "collided",
                                                             "bits_all", "bits_walls")}
                starts = np.concatenate([[0], ends[:-1]])
                for e, (a, b) in enumerate(zip(starts, ends)):
                    p = NavPOMDP.from_maps(occ[env_of[e]], walls[env_of[e]], tuple(goal[env_of[e]]))
                    s, act = d["state"][a:b].astype(np.int64), d["action"][a:b].astype(np.int64)
                    assert np.array_equal(p.next_state[s, act], d["next_state"][a:b])
                    assert np.array_equal(s[1:], d["next_state"][a:b - 1])  # consecutive steps chain
                    assert np.allclose(p.reward[s, act], d["reward"][a:b])
                    assert np.array_equal(p.collision[s, act], d["collided"][a:b])
                    assert np.array_equal(p.bits_all[s], d["bits_all"][a:b])
                    assert np.array_equal(p.bits_walls[s], d["bits_walls"][a:b])


def test_check_passes_then_names_a_flipped_byte(sim_dataset):
    report = check_dataset(sim_dataset, progress=False)
    assert report["shards"] == 4
    victim = sorted((sim_dataset / "shards/val/shard-00000.zarr/BC/data/action").rglob("*"))
    victim = [p for p in victim if p.is_file() and p.name != "zarr.json"][0]
    raw = bytearray(victim.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    victim.write_bytes(bytes(raw))
    with pytest.raises(DanError, match=r"1 corrupted shard\(s\): shards/val/shard-00000.zarr: checksum"):
        check_dataset(sim_dataset, progress=False)
    ds = DatasetReader(sim_dataset)
    ds.shard("train", 0)  # untouched shards still open
    with pytest.raises(DanError, match="corrupted"):
        ds.shard("val", 0)


def test_info_summarises(sim_dataset):
    info = dataset_info(sim_dataset)
    assert info["splits"]["train"]["envs"] == 3 and info["splits"]["train"]["kinds"]["A"]["episodes"] == 6
    text = format_info(info)
    assert "train: 3 envs" in text and "BC:" in text


def test_unknown_major_version_is_refused(sim_dataset):
    p = sim_dataset / INFO_PATH
    info = json.loads(p.read_text())
    info["schema_version"] = [2, 0]
    p.write_text(json.dumps(info))
    with pytest.raises(DanError, match=r"schema v2.0 .* reads v1.x; upgrade danctl"):
        DatasetReader(sim_dataset)
    info["schema_version"] = [0, 3]
    p.write_text(json.dumps(info))
    with pytest.raises(DanError, match=r"schema v0.3 .* no converter from v0 exists; regenerate it"):
        DatasetReader(sim_dataset)
    info["schema_version"] = [1, 7]  # a newer minor version is additive: readable, with a warning
    p.write_text(json.dumps(info))
    with pytest.warns(UserWarning, match="newer"):
        DatasetReader(sim_dataset)


@pytest.mark.parametrize("damage", ["no_info", "bad_json", "not_dataset", "missing_dir"])
def test_damaged_or_foreign_dirs_are_refused(tmp_path, sim_dataset, damage):
    root = sim_dataset
    if damage == "no_info":
        (root / INFO_PATH).unlink()
        match = "unfinished dataset"
    elif damage == "bad_json":
        (root / INFO_PATH).write_text("{not json")
        match = "damaged"
    elif damage == "not_dataset":
        root = tmp_path / "other"
        root.mkdir()
        (root / "x.txt").write_text("hi")
        match = "not a danctl dataset"
    else:
        root = tmp_path / "nope"
        match = "does not exist"
    with pytest.raises(DanError, match=match):
        check_dataset(root, progress=False)
    with pytest.raises(DanError, match=match):
        dataset_info(root)


def test_check_names_a_missing_shard(sim_dataset):
    import shutil
    shutil.rmtree(sim_dataset / "shards/train/shard-00001.zarr")
    with pytest.raises(DanError, match=r"shards/train/shard-00001.zarr: missing"):
        check_dataset(sim_dataset, progress=False)
