"""Training's inputs from elsewhere and its interruptions: arch files whose id would leave the runs
directory, unbounded sizes and counts, a resume by another spelling of the dataset, a run killed
before its first checkpoint, two trainers on one directory, unbounded episode indices."""

from __future__ import annotations

import json
import os

import pytest

from dan.errors import DanError
from dan.training.config import TrainConfig
from dan.training.rundir import CONFIG, LAST, RunDir
from dan.training.train import train
from tests.conftest import one_error_line


def _cfg(data, out, **kw):
    base = dict(arch="B4", regime="e2e", data=data, out=out, max_epochs=1, epoch_batches=1, batch_size=10,
                val_envs=1, progress=False)
    base.update(kw)
    return TrainConfig(**base)


def test_an_arch_id_that_leaves_the_runs_directory_is_refused(toy_noimg_dataset, tmp_path, monkeypatch, danctl):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "a.json").write_text(json.dumps({"base": "B4", "id": "../../../../elsewhere/x"}))
    code, _, err = danctl("train", "--arch-file", "a.json", "--data", toy_noimg_dataset, "--max-epochs", "1")
    assert code == 2 and "arch id must be" in one_error_line(err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


@pytest.mark.parametrize("args,needle", [
    (["--workers", "100000"], "--workers must be an integer in 0.."),
    (["--seed", str(10**23)], "--seed must be an integer in 0..4294967295"),
    (["--threads", str(10**12)], "--threads must be an integer in 1..256"),
    (["--search-grid", "3:1000000:512"], "--search-grid"),
])
def test_unbounded_counts_are_one_line(toy_noimg_dataset, tmp_path, danctl, args, needle):
    code, _, err = danctl("train", "--arch", "U-B", "--data", toy_noimg_dataset, "-o", tmp_path / "r", *args)
    assert code == 2 and needle in one_error_line(err)
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("spec,needle", [
    ({"unstructured": {"n_conv": 10**7}}, "unstructured.n_conv must be an integer in 1..32"),
    ({"unstructured": {"hidden": 10**10}}, "unstructured.hidden must be an integer in 1..16384"),
    ({"unstructured": {"search_lstm": [128, 128]}}, "distinct"),
])
def test_crafted_sizes_in_an_arch_file_are_refused_before_building(tmp_path, spec, needle):
    from dan.training.archs import load_arch_file
    (tmp_path / "u.json").write_text(json.dumps({"base": "U-B", "id": "U-X", **spec}))
    with pytest.raises(DanError, match=needle):
        load_arch_file(tmp_path / "u.json")


def test_a_duplicate_or_misplaced_search_grid_is_refused(toy_noimg_dataset, tmp_path):
    with pytest.raises(DanError, match="lists a value twice"):
        _cfg(toy_noimg_dataset, tmp_path / "r", arch="U-B", search_grid="3,3:128:512").validate()
    with pytest.raises(DanError, match="unstructured rows"):
        train(_cfg(toy_noimg_dataset, tmp_path / "r", search_grid="3:128:512"))
    assert not (tmp_path / "r").exists()


def test_the_c_value_iteration_never_runs_a_horizon_it_cannot_count():
    from dan.training.algorithms.tabular import check_vi_args
    with pytest.raises(ValueError, match="2\\*\\*31"):
        check_vi_args(2**32 + 1, "max", 1.0)


def test_resume_accepts_another_spelling_of_the_same_dataset(toy_noimg_dataset, tmp_path, monkeypatch):
    monkeypatch.chdir(toy_noimg_dataset.parent)
    out = tmp_path / "run"
    train(_cfg(type(toy_noimg_dataset)(toy_noimg_dataset.name), out))
    s = train(_cfg(toy_noimg_dataset.resolve(), out, resume=True))
    assert s["already_complete"]


def test_a_run_killed_before_its_first_checkpoint_resumes_from_the_start(toy_noimg_dataset, tmp_path, danctl):
    out = tmp_path / "run"
    args = ["train", "--arch", "B4", "--data", toy_noimg_dataset, "-o", out, "--max-epochs", "1", "--epoch-batches",
            "1", "--no-progress"]
    assert danctl(*args)[0] == 0
    for name in (LAST, "best.pt", "metrics.csv"):       # what a kill in set-up or the first epoch leaves
        (out / name).unlink()
    code, _, err = danctl(*args)
    assert code == 2 and "pass --resume" in one_error_line(err)
    code, out_text, err = danctl(*args, "--resume")
    assert code == 0, err
    assert (out / LAST).is_file() and (out / "best.pt").is_file()


def test_a_second_trainer_in_the_same_directory_is_refused(tmp_path):
    ident = {"spec": {"id": "B4"}, "config": {"seed": 0}, "data_fingerprint": "f"}
    first = RunDir(tmp_path / "run", ident, resume=False)
    first.start({"device": "cpu"})
    second = RunDir(tmp_path / "run", ident, resume=True)
    with pytest.raises(DanError, match="another danctl train is running"):
        second.start({"device": "cpu"})
    first.close()                                        # (the kernel releases it on any death too)
    second.start({"device": "cpu"})
    second.close()
    assert json.loads((tmp_path / "run" / CONFIG).read_text())["identity"] == ident


def test_a_linked_checkpoint_is_refused(toy_noimg_dataset, tmp_path):
    out = tmp_path / "run"
    train(_cfg(toy_noimg_dataset, out))                  # one epoch a stage: a finished run and its last.pt
    os.replace(out / LAST, tmp_path / "elsewhere.pt")
    (out / LAST).symlink_to(tmp_path / "elsewhere.pt")
    with pytest.raises(DanError, match="symbolic link"):
        train(_cfg(toy_noimg_dataset, out, resume=True))


@pytest.mark.parametrize("cmd", [["show", "env", "--split", "train", "--index", "0", "--episode", "1000000000000"],
                                 ["expert", "solve", "--split", "train", "--index", "0", "--episode", "1000000000"]])
def test_an_episode_index_is_bounded(tmp_path, danctl, cmd):
    code, _, err = danctl(*cmd, *(["-o", tmp_path / "e.png"] if cmd[0] == "show" else []))
    assert code == 2 and "episode must be a non-negative integer, at most 100000" in one_error_line(err)


def test_episode_k_is_the_k_th_of_the_env_s_episodes():
    import numpy as np

    from dan.sim import episode
    from dan.sim.episodes import env_episodes
    many = env_episodes("train", 3, 5)
    for k in (0, 4):
        e = episode("train", 3, k)
        assert np.array_equal(e.belief, many[k].belief) and e.start == many[k].start and e.name == many[k].name


def test_expert_solve_refuses_belief_with_episode(danctl):
    code, _, err = danctl("expert", "solve", "--split", "train", "--index", "0", "--belief", "full", "--episode", "3")
    assert code == 2 and "give one of them" in one_error_line(err)
