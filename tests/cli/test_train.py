"""`danctl train` end to end at toy size: a run, its summary line, and one-line refusals (exit 2)."""

from __future__ import annotations

import subprocess
import sys

from dan.training.archs import ARCHS, format_table
from dan.training.rundir import read_metrics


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
                         (["--arch", "B4", "--regime", "joint", "--data", str(toy_noimg_dataset)], "unknown regime"),
                         (["--arch", "B4"], "--data DIR is required"),
                         (["--arch", "B4", "--data", str(toy_noimg_dataset), "--device", "tpu"], "unknown device"),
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
