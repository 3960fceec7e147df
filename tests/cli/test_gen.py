"""`danctl gen`'s command line: its one summary line, what a rerun says, and every bad argument
as one line that writes nothing. (The generator itself — bytes, kill -9 and resume, locks, disk
full — is tested in tests/datasets/test_generate.py, some of it through a real `danctl gen`
process because only a process can be killed.)"""

from __future__ import annotations

import re

import pytest

from tests.conftest import one_error_line

TINY = ["--envs", "1", "--val", "1", "--test", "1", "--traj-per-env", "1", "--shard-envs", "1", "--no-images",
        "--workers", "1"]


def test_gen_prints_one_line_and_a_rerun_says_what_it_kept(tmp_path, danctl):
    root = tmp_path / "ds"
    code, out, err = danctl("gen", "-o", root, *TINY)
    assert code == 0, err[-2000:]
    line = out.strip().splitlines()[-1]
    assert re.fullmatch(rf"wrote {re.escape(str(root))}: envs train 1, val 1, test500 1; \d+ steps, 0 frames, "
                        r"3 shards, [\d.]+ MiB in [\d.]+ s", line), line
    code, out, err = danctl("gen", "--output", root, *TINY)  # the same config again: nothing left to do
    assert code == 0, err[-2000:]
    assert out.strip().splitlines()[-1].endswith("; resumed: 3 finished shards kept (checksums verified)")


def test_gen_refuses_a_foreign_directory_in_one_line(tmp_path, danctl):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    code, _, err = danctl("gen", "--out", foreign, "--envs", "1")
    assert code == 2 and "not a danctl dataset" in one_error_line(err)
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"] and (foreign / "notes.txt").read_text() == "mine"


# (args, the error's words, new: a bound added with the hardening of the options)
GEN_CASES = [
    (["--envs", "abc"], "Invalid value for '--envs'", True),
    (["--bogus"], "No such option: --bogus", True),
    (["--envs", "1.5"], "Invalid value for '--envs'", True),
    (["--envs", "1000000000000"], "--envs must be at most 100000", True),
    (["--traj-per-env", "1000000000"], "--traj-per-env must be at most 100", True),
    (["--seed", str(10**20)], "--seed must be at most 9223372036854775807", True),
    (["--shard-envs", "1000000"], "--shard-envs must be at most 1000", True),
    (["--shard-envs", "1000", "--traj-per-env", "10"], "--shard-envs x --traj-per-env must be at most", True),
    (["--envs", "100000", "--traj-per-env", "20"], "trajectories fit one dataset's index", True),
    (["--val", str(10**9)], "--val must be at most 100000", True),
    (["--workers", "100000"], "--workers must be at most", True),
    (["--gap", "nan"], "--gap must be in (0, 1]", True),
    (["--gap", "5"], "--gap must be in (0, 1]", True),
    (["--seed", "-1"], "--seed must be", False),
    (["--envs", "0"], "--envs must be a positive integer", False),
    (["--envs", "-3"], "--envs must be a positive integer", False),
    (["--traj-per-env", "0"], "--traj-per-env must be", False),
    (["--val", "0"], "--val must be", False),
    (["--test", "501"], "at most 500", False),
    (["--expert", "sarsop"], "'sarsop' is not one of 'pomdp', 'qmdp'", False),
    (["--workers", "many"], "--workers must be", False),
    (["--solver", "sarsop"], "'sarsop' is not one of 'search', 'rollout'", False),
    (["--ray-timeout", "0"], "--ray-timeout must be in (0, 3600] seconds", False),
    (["--ray-timeout", "nan"], "--ray-timeout must be in (0, 3600] seconds", False),
]


@pytest.mark.parametrize("args,needle,new", GEN_CASES, ids=[" ".join(c[0]) for c in GEN_CASES])
def test_gen_bad_arguments_are_one_line_and_write_nothing(tmp_path, danctl, args, needle, new):
    code, out, err = danctl("gen", "--out", tmp_path / "d", *args)
    assert code == 2 and needle in one_error_line(err), err
    assert not (tmp_path / "d").exists()
