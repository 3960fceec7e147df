"""`danctl check`, `info` and `export` (dan/cli/data.py) on a real toy dataset: their output and
their one-line refusals. (What they compute: tests/datasets/test_storage.py, test_export.py; a
damaged dataset through every command: tests/datasets/test_reliability.py.)"""

from __future__ import annotations

import json

import h5py
import pytest

from tests.conftest import one_error_line


def test_check_info_export_cli(toy_noimg_dataset, tmp_path, danctl):
    code, out, err = danctl("check", toy_noimg_dataset)
    assert code == 0 and out.startswith("ok "), err
    code, out, _ = danctl("info", toy_noimg_dataset)
    assert code == 0 and "train: 6 envs" in out
    code, out, _ = danctl("info", toy_noimg_dataset, "--json")
    assert code == 0 and json.loads(out)["splits"]["train"]["envs"] == 6
    h5 = tmp_path / "b.hdf5"
    code, out, err = danctl("export", toy_noimg_dataset, "--format", "hdf5", "--task", "B", "-o", h5)
    assert code == 0, err
    with h5py.File(h5, "r") as f:
        assert json.loads(f["data"].attrs["env_args"])["env_kwargs"]["task"] == "B"
        assert f["data/demo_0/actions"].shape[1] == 4


@pytest.mark.parametrize("args,needle", [
    (["export", "{ds}", "--format", "csv", "-o", "{tmp}/c.csv"], "'csv' is not one of 'hdf5', 'lerobot'"),
    (["export", "{ds}", "--task", "C", "-o", "{tmp}/c.hdf5"], "no images"),
    (["check", "{tmp}"], "not a danctl dataset"),
    (["info", "{tmp}/nope"], "does not exist"),
])
def test_bad_input_is_one_line_and_writes_nothing(toy_noimg_dataset, tmp_path, danctl, args, needle):
    code, out, err = danctl(*(a.format(ds=toy_noimg_dataset, tmp=tmp_path) for a in args))
    assert code == 2 and needle in one_error_line(err), err
    assert out == "" and list(tmp_path.iterdir()) == []
