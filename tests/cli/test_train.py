"""`danctl train` end to end at toy size: a run, its summary line, and one-line refusals (exit 2)."""

from __future__ import annotations

import subprocess
import sys

from dan.training.archs import ARCHS, format_table
from dan.training.rundir import read_metrics
from tests.conftest import one_error_line


def run(*args):
    return subprocess.run([sys.executable, "-m", "dan.cli.main", "train", *args], capture_output=True, text=True)


def test_train_a_row_then_resume_says_complete(toy_noimg_dataset, tmp_path):
    out = tmp_path / "run"
    args = ["--arch", "A4", "--data", str(toy_noimg_dataset), "--out", str(out), "--max-epochs", "1",
            "--epoch-batches", "1", "--update", "trajectory", "--no-progress"]
    r = run(*args)
    assert r.returncode == 0, r.stderr
    assert "trained A4 (e2e)" in r.stdout and "1 epochs" in r.stdout
    assert {p.name for p in out.iterdir()} >= {"config.json", "metrics.csv", "best.pt", "last.pt", "train.log"}
    assert len(read_metrics(out)) == 1
    r = run(*args, "--resume")
    assert r.returncode == 0 and "already complete" in r.stdout


def test_bad_input_is_one_line_exit_2(toy_noimg_dataset, tmp_path):
    for args, needle in ((["--arch", "NOPE", "--data", str(toy_noimg_dataset)], "unknown architecture"),
                         (["--arch", "B4", "--regime", "joint", "--data", str(toy_noimg_dataset)], "'joint' is not one of 'e2e'"),
                         (["--arch", "B4"], "--data DIR is required"),
                         (["--arch", "B4", "--data", str(toy_noimg_dataset), "--device", "tpu"], "'tpu' is not one of 'auto'"),
                         (["--arch", "D7", "--data", str(toy_noimg_dataset), "--reuse", "D5"], "--reuse takes ROW=DIR"),
                         (["--arch", "U-B", "--data", str(toy_noimg_dataset), "--search-grid", "3:x"],
                          "--search-grid takes N:L:D")):
        r = run(*args, "--out", str(tmp_path / "x"))
        assert r.returncode == 2, (args, r.stderr)
        assert r.stderr.startswith("danctl: error: ") and needle in r.stderr and r.stderr.count("\n") == 1
        assert not (tmp_path / "x").exists()


def test_train_list_prints_the_33_rows():
    r = subprocess.run([sys.executable, "-m", "dan.cli.main", "train", "--list"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].split() == ["id", "task", "architecture", "V", "F", "P", "C"]
    assert [ln.split()[0] for ln in lines[1:]] == list(ARCHS)
    assert r.stdout == format_table()
    assert "V+DAN(F+P)+C*" in r.stdout and "LSTM (C*: trained alone behind fixed HF, VI)" in r.stdout


def test_c1_reuses_b1_beside_it_then_evaluates(toy_image_dataset, tmp_path, monkeypatch, danctl):
    """B1, then C1 finding B1's run beside its --out (or at --reuse B1=DIR): C1 has no model of its
    own to train; its run resumes as complete and `danctl eval` runs it. (C1q: C1 with a 1 s solve
    per env, so eval fits the suite; the reuse is the same.) Bad --reuse: one line, exit 2."""
    monkeypatch.chdir(tmp_path)                        # the shared CNN goes to ./runs/vision-...
    common = ["--regime", "independent", "--data", toy_image_dataset, "--max-epochs", "1", "--epoch-batches", "1",
              "--no-progress"]
    code, out, err = danctl("train", "--arch", "B1", "--out", "runs/B1__independent__s0", *common)
    assert code == 0, err
    code, out, err = danctl("train", "--arch", "C1", "--out", "runs/C1__independent__s0", *common)
    assert code == 0, err
    assert "composed C1 (independent) -> runs/C1__independent__s0: no model of its own to train" in out
    assert read_metrics(tmp_path / "runs/C1__independent__s0") == []
    code, out, err = danctl("train", "--arch", "C1", "--out", "runs/C1__independent__s0", "--resume", *common)
    assert code == 0 and "already complete (0 epochs)" in out, err
    (tmp_path / "c1q.json").write_text('{"base": "C1", "id": "C1q", "sarsop_seconds": 1}')
    code, out, err = danctl("train", "--arch-file", "c1q.json", "--out", "elsewhere/C1q", "--reuse",
                            "B1=runs/B1__independent__s0", *common)
    assert code == 0, err
    code, out, err = danctl("eval", "--run", "elsewhere/C1q", "--envs", "1", "--episodes-per-env", "1", "-o", "ev")
    assert code == 0, err
    assert out.strip().splitlines()[-1].startswith("wrote ev: 1 episodes, success ")
    for args, needle in ((["--out", "fresh/C1", "--reuse", "B1=nowhere"],
                          "C1 reuses P from B1: nowhere holds no run; train B1 first"),
                         (["--out", "fresh/C1", "--reuse", "B1=runs/C1__independent__s0"], "is a run of 'C1', not B1"),
                         (["--out", "fresh/C1"], "holds no run (the default place beside --out; or pass --reuse B1=DIR)")):
        code, out, err = danctl("train", "--arch", "C1", *args, *common)
        assert code == 2 and needle in one_error_line(err) and err.count("\n") == 1, (args, err)
        assert not (tmp_path / "fresh").exists()


def _train_command():
    from typer.main import get_command

    from dan.cli.main import app

    return get_command(app).commands["train"]


def test_every_train_flag_is_the_config_field_it_names():
    """The flags are TrainConfig's fields (FLAGS, nothing more, nothing less), each spelled
    --field-name; the fields without a flag come from --config FILE."""
    import dataclasses

    from dan.training.config import FLAGS, TrainConfig

    params = {p.name: p for p in _train_command().params if p.name not in ("list_", "config")}
    assert set(params) == FLAGS <= {f.name for f in dataclasses.fields(TrainConfig)}
    for name, p in params.items():
        assert f"--{name.replace('_', '-')}" in p.opts, (name, p.opts)


def test_config_messages_name_only_flags_that_exist():
    import re

    import pytest

    from dan.errors import DanError
    from dan.training.config import TrainConfig

    opts = {o for p in _train_command().params for o in p.opts}
    bad = {"clip_norm": -1.0, "rmsprop_eps": 0.0, "ind_lr": 0.0, "unexpected_weight": 0, "lr": -1.0,
           "rmsprop_decay": 1.5, "decay": 0.0, "vision_l2": -1.0, "val_envs": 0, "epoch_batches": -1,
           "ind_batch_size": 0, "patience": 0, "later_patience": 0, "decays": -1, "bptt": 0, "batch_size": 0,
           "envs": 0, "max_epochs": 0, "threads": 0, "seed": -1, "workers": -1, "search_epochs": -1,
           "search_envs": 0}
    for field, v in bad.items():
        with pytest.raises(DanError) as e:
            TrainConfig(arch="B4", **{field: v}).validate()
        msg = str(e.value)
        named = set(re.findall(r"--[a-z][a-z-]*", msg))
        assert named <= opts | {"--config"}, (field, msg)
        assert named or field in msg, (field, msg)


def test_a_config_file_sets_the_fields_without_a_flag_and_a_flag_wins(tmp_path):
    from dan.training.config import config_from, read_config_file

    f = tmp_path / "c.toml"
    f.write_text('clip_norm = 0.5\npatience = 3\nseed = 4\ndata = "d"\n')
    cfg = config_from(read_config_file(f), {"seed": 7, "arch": "B4"}, f)
    assert (cfg.clip_norm, cfg.patience, cfg.seed, str(cfg.data), cfg.arch) == (0.5, 3, 7, "d", "B4")
    f.write_text("clip = 1\n")
    r = run("--arch", "B4", "--data", str(tmp_path), "--config", str(f))
    assert r.returncode == 2 and "unknown train config fields clip" in one_error_line(r.stderr)
