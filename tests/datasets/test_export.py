"""`export --format hdf5` reads back with h5py in robomimic's layout and matches the store."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from dan.datasets import DatasetReader
from dan.datasets.export import export_hdf5
from dan.errors import DanError


def test_hdf5_export_robomimic_layout(sim_dataset, tmp_path):
    out = tmp_path / "out.hdf5"
    res = export_hdf5(sim_dataset, out, task="B", progress=False)
    ds = DatasetReader(sim_dataset)
    ep = ds.episodes
    rows = np.concatenate([ds.episode_rows(s, "B") for s in ("train", "val")])
    assert res["demos"] == len(rows)
    with h5py.File(out, "r") as f:
        data = f["data"]
        assert data.attrs["total"] == ep["length"][rows].sum() == res["steps"]
        assert json.loads(data.attrs["env_args"])["env_kwargs"]["task"] == "B"
        assert sorted(f["mask"]) == ["train", "val", "valid"]   # valid: robomimic's name; val kept
        assert list(f["mask/valid"]) == list(f["mask/val"])
        assert len(f["mask/train"]) == (ep["split"][rows] == "train").sum()
        for n, r in enumerate(rows):
            demo = data[f"demo_{n}"]
            T = int(ep["length"][r])
            assert demo.attrs["num_samples"] == T and demo.attrs["env"] == ep["env"][r]
            assert demo["actions"].shape == (T, 4) and demo["rewards"].shape == (T,) and demo["dones"].shape == (T,)
            assert set(demo["obs"]) == {"map", "goal", "belief", "bits",                  # the env's keys
                                        "state", "state_xyt", "bits_all", "bits_walls"} == set(demo["next_obs"])
            assert np.array_equal(demo["obs/bits"], demo["obs/bits_all"])                 # task B's variant
            acts = ds.read(str(ep["split"][r]), int(ep["shard"][r]), "BC/data/action")[ep["offset"][r]:ep["offset"][r] + T]
            assert np.array_equal(demo["actions"][...].argmax(1), acts)
            assert np.array_equal(demo["next_obs/state"][:-1], demo["obs/state"][1:])
            assert demo["dones"][-1] == int(ep["success"][r]) and demo["dones"][:-1].sum() == 0


def test_export_bad_input(sim_dataset, tmp_path):
    with pytest.raises(DanError, match="no images"):
        export_hdf5(sim_dataset, tmp_path / "x.hdf5", task="C", progress=False)
    with pytest.raises(DanError, match="is a directory"):
        export_hdf5(sim_dataset, tmp_path, task="B", progress=False)
    with pytest.raises(DanError, match="does not exist"):
        export_hdf5(sim_dataset, tmp_path / "no" / "x.hdf5", task="B", progress=False)
    assert not list(tmp_path.glob("*.hdf5*"))
