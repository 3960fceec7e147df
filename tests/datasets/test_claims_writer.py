"""Documented claims of the dataset writer, each broken on purpose here:

- "A worker builds a whole shard in a temp directory, reads it back and compares it ... and only
  then writes its done marker": what is on disk is changed between the write and the comparison,
  and the shard must not be published;
- "a lock refuses a second `gen` on the same directory": a second real `danctl gen` while the
  first holds its directory.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from dan.datasets import writer
from dan.datasets.shards import padding
from dan.datasets.config import GenConfig
from dan.datasets.records import shard_arrays
from dan.datasets.schema import INFO_PATH, done_path, shard_path
from tests.conftest import sim_env_data

CFG = GenConfig(envs=2, val=1, test=1, traj_per_env=2, shard_envs=2, images=False)


def _shard_inputs(stream: str | None = None):
    """Arrays of a real 2-env train shard; ``stream``: that array given as row blocks (streamed)."""
    data = [sim_env_data("train", i, n_traj=2) for i in range(2)]
    arrays, attrs, _, _ = shard_arrays(data, 2, False, "train", 0, *padding(CFG))
    if stream is not None:
        a = arrays[stream]
        arrays[stream] = [a[: len(a) // 2].copy(), a[len(a) // 2:].copy()]
    return arrays, attrs


def _corrupting(original, victim: str):
    """Wrap a writer function: after it has written ``victim``, change one element of it on disk."""
    def wrapped(group, path, *args, **kw):
        out = original(group, path, *args, **kw)
        if path == victim:
            arr = group[path]
            first = arr[0:1]
            arr[0:1] = first + 1 if first.dtype != bool else ~first
        return out
    return wrapped


def _nothing_published(root: Path) -> None:
    assert not (root / done_path("train", 0)).exists()
    assert not (root / shard_path("train", 0)).exists()
    assert not [p for p in (root / shard_path("train", 0)).parent.glob("*")]  # no temp dir left either


@pytest.mark.parametrize("victim,streamed", [("BC/data/action", False), ("envs/start", False),
                                             ("D/data/state", True)])
def test_a_shard_that_does_not_read_back_equal_is_not_published(tmp_path, monkeypatch, victim, streamed):
    arrays, attrs = _shard_inputs(victim if streamed else None)
    name = "_write_pieces" if streamed else "_write_array"
    monkeypatch.setattr(writer, name, _corrupting(getattr(writer, name), victim))
    (tmp_path / "shards/train").mkdir(parents=True)
    with pytest.raises(RuntimeError, match=f"array {victim} did not read back equal"):
        writer.publish_shard(tmp_path, "train", 0, arrays, attrs, {})
    _nothing_published(tmp_path)


def test_an_uncorrupted_shard_is_published_and_reads_back_exactly(tmp_path):
    arrays, attrs = _shard_inputs("D/data/state")
    want = {k: (np.concatenate(v) if isinstance(v, list) else v.copy()) for k, v in arrays.items()}
    (tmp_path / "shards/train").mkdir(parents=True)
    marker = writer.publish_shard(tmp_path, "train", 0, arrays, attrs, {})
    assert (tmp_path / done_path("train", 0)).exists()
    g = zarr.open_group(str(tmp_path / marker["path"]), mode="r")
    for k, v in want.items():
        got = g[k][...]
        assert got.dtype == v.dtype and np.array_equal(got, v, equal_nan=v.dtype.kind == "f"), k
    assert writer.tree_checksum(tmp_path / marker["path"])[0] == marker["sha256"]


def _gen_args(root: Path) -> list[str]:
    return [sys.executable, "-m", "dan.cli.main", "gen", "--out", str(root), "--workers", "1", "--no-images",
            "--envs", "2", "--val", "1", "--test", "1", "--traj-per-env", "2", "--shard-envs", "1"]


def _holds_exclusive_flock(pid: int) -> bool:
    return any(f[1:4] == ["FLOCK", "ADVISORY", "WRITE"] and f[4] == str(pid)
               for f in (line.split() for line in Path("/proc/locks").read_text().splitlines()))


def test_a_second_gen_on_the_same_directory_is_refused(tmp_path):
    root = tmp_path / "ds"
    first = subprocess.Popen(_gen_args(root), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        # Wait until the first gen holds an exclusive flock (the kernel's table says so), then stop
        # it there: it holds the directory for as long as the second one runs.
        deadline = time.time() + 120
        while not _holds_exclusive_flock(first.pid) and first.poll() is None and time.time() < deadline:
            time.sleep(0.01)
        os.kill(first.pid, signal.SIGSTOP)
        assert first.poll() is None and not (root / INFO_PATH).exists(), "the first gen ended before the test"
        second = subprocess.run(_gen_args(root), capture_output=True, text=True, timeout=300)
        assert second.returncode == 2, second.stderr[-2000:]
        assert second.stderr.startswith("danctl: error: ") and second.stderr.count("\n") == 1, second.stderr
        assert "another `danctl gen` is writing" in second.stderr
    finally:
        os.kill(first.pid, signal.SIGCONT)
    assert first.wait(timeout=300) == 0, first.stderr.read()[-2000:]
    from dan.datasets import check_dataset
    check_dataset(root, progress=False)  # the first run was not disturbed
