"""`danctl reproduce` end to end at toy size (6 train envs, 1 epoch of 1 batch, 1 test world):
the dry run, refusals, a plan finished over two sittings, and a kill -9 mid-plan then resumed."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time

import pytest

from dan.errors import DanError
from dan.reproduce.run import ReproduceConfig
from tests.conftest import one_error_line

TOY = ["--max-epochs", "1", "--epoch-batches", "1", "--val-envs", "1", "--eval-envs", "1"]


def test_the_flag_defaults_and_choices_are_the_config_s():
    from typing import get_args

    from dan.cli import reproduce as cli
    from dan.reproduce import run
    d = ReproduceConfig()
    assert (cli.ROWS, cli.SCALE, cli.SEEDS, cli.OUT, cli.EVAL_ENVS) == (d.rows, d.scale, d.seeds, d.out, d.eval_envs)
    assert get_args(cli.Scale) == get_args(run.Scale) == ("full", "reduced")
    assert get_args(cli.Device) == get_args(run.Device) == ("auto", "cpu", "cuda")
    for bad, needle in (({"scale": "huge"}, "--scale must be one of full, reduced"),
                        ({"device": "tpu"}, "--device must be one of auto, cpu, cuda")):
        with pytest.raises(DanError, match=needle):
            ReproduceConfig(**bad).validate()


def test_dry_run_prints_every_requested_run_in_order_and_writes_nothing(tmp_path, danctl):
    code, out, err = danctl("reproduce", "--dry-run", "--rows", "all", "--seeds", "2", "-o", tmp_path / "runs")
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0].startswith("plan: 66 runs in ") and lines[-1].startswith("total: ~")
    names = [ln.split()[1] for ln in lines[1:-1]]
    from dan.training.archs import ARCHS
    assert names == [f"{r}__{'e2e' if ARCHS[r].joint else 'independent'}__s{s}" for s in (0, 1) for r in ARCHS]
    assert all(" CPU (training " in ln and " new " in ln for ln in lines[1:-1])
    assert "reuses B1's run" in lines[13] and "trains the shared vision CNN vision-all__s0 first" in lines[13]
    code, out, err = danctl("reproduce", "--dry-run", "--rows", "B4,A4", "-o", tmp_path / "runs")
    assert code == 0 and [ln.split()[1] for ln in out.splitlines()[1:-1]] == ["A4__e2e__s0", "B4__e2e__s0"]
    assert not (tmp_path / "runs").exists()


def test_bad_input_is_one_line_exit_2_and_writes_nothing(toy_noimg_dataset, tmp_path, danctl):
    out = tmp_path / "runs"
    for args, needle in ((["--rows", "A4,B9"], "--rows: unknown row 'B9'"),
                         (["--rows", ""], "--rows takes A, B, C, D, U, all or row ids"),
                         (["--rows", "C5"], "has no images (generated with --no-images); rows C5 need them"),
                         (["--rows", "A4", "--seeds", "0"], "--seeds must be an integer in 1..100"),
                         (["--rows", "A4", "--scale", "huge"], "'huge' is not one of 'full', 'reduced'"),
                         (["--rows", "A4", "--device", "tpu"], "'tpu' is not one of 'auto', 'cpu', 'cuda'"),
                         (["--rows", "A4", "--eval-envs", "501"], "--eval-envs must be an integer in 1..500"),
                         (["--rows", "A4", "--search-grid", "3:x"], "--search-grid takes N:L:D")):
        code, stdout, err = danctl("reproduce", "--data", toy_noimg_dataset, "-o", out, *args)
        assert code == 2 and needle in one_error_line(err), (args, err)
    code, stdout, err = danctl("reproduce", "--rows", "A4", "-o", out)
    assert code == 2 and "--data DIR is required" in one_error_line(err)
    assert not out.exists()


def test_a_plan_finished_over_two_sittings_skips_what_is_done(toy_noimg_dataset, tmp_path, danctl):
    out = tmp_path / "runs"
    code, stdout, err = danctl("reproduce", "--rows", "A4", "--data", toy_noimg_dataset, "-o", out, *TOY)
    assert code == 0, err
    assert "[1/1] A4__e2e__s0: training" in stdout and f"wrote {out / 'results.md'}" in stdout
    best = (out / "A4__e2e__s0" / "best.pt").read_bytes()
    code, stdout, err = danctl("reproduce", "--rows", "A3,A4", "--data", toy_noimg_dataset, "-o", out, *TOY)
    assert code == 0, err
    assert "[2/2] A4__e2e__s0: done (trained and evaluated), skipped" in stdout
    assert "[1/2] A3__independent__s0: training" in stdout
    assert (out / "A4__e2e__s0" / "best.pt").read_bytes() == best
    md = (out / "results.md").read_text()
    assert md.splitlines()[2].startswith("<!-- danctl table results: ") and md.splitlines()[2].endswith(" --contrasts -->")
    assert md.splitlines()[3].startswith("*") and ", commit " in md.splitlines()[3]
    assert "`danctl reproduce --rows A3,A4 --data " in md.splitlines()[3]
    code, stdout, err = danctl("table", "--check", out / "results.md")   # the table is a block its runs rebuild
    assert code == 0, err
    assert "| A3 |" in md and "| A4 |" in md and "| A4 | A3 | 1 / 1 | 1 |" in md
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert [r["id"] for r in rows] == ["A3", "A4"] and all(r["device"] == "cpu" for r in rows)
    assert all(float(r["train_wall_s"]) > 0 for r in rows)
    assert "≤ 1 epochs of 1 batches" in md
    code, stdout, err = danctl("reproduce", "--dry-run", "--rows", "A3,A4,A5", "--data", toy_noimg_dataset, "-o", out,
                               *TOY)
    states = {ln.split()[1]: ln.split()[2] for ln in stdout.splitlines()[1:-1]}
    assert states == {"A3__independent__s0": "done", "A4__e2e__s0": "done", "A5__independent__s0": "new"}


@pytest.mark.slow
def test_kill_9_mid_plan_then_rerun_resumes_the_row_it_was_training(toy_noimg_dataset, tmp_path):
    """(slow: two interpreters and four toy rows, about 40 s on two loaded cores)"""
    out = tmp_path / "runs"
    cmd = [sys.executable, "-m", "dan.cli.main", "reproduce", "--rows", "A4,B3,B4", "--data", str(toy_noimg_dataset),
           "-o", str(out), *TOY]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    started = out / "B3__independent__s0" / "config.json"    # the second row has begun training
    deadline = time.monotonic() + 300
    while not started.exists() and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert started.exists() and p.returncode == -signal.SIGKILL
    assert not (out / "B3__independent__s0" / "eval_test500").exists() and not (out / "B4__e2e__s0").exists()
    first = (out / "A4__e2e__s0" / "best.pt").read_bytes()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert "[1/3] A4__e2e__s0: done (trained and evaluated), skipped" in r.stdout
    assert "[2/3] B3__independent__s0: resuming" in r.stdout and "[3/3] B4__e2e__s0: training" in r.stdout
    assert (out / "A4__e2e__s0" / "best.pt").read_bytes() == first
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert [x["id"] for x in rows] == ["A4", "B3", "B4"]
