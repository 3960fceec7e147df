"""`danctl gen --executor ray`: a local Ray cluster (2 CPUs, a 100 MiB object store) builds the
same bytes as the process pool, also when one of its workers is killed mid-shard."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from dan.datasets import GenConfig, check_dataset, generate
from dan.datasets.schema import EPISODES_INDEX_PATH, ENVS_INDEX_PATH, INFO_PATH, done_path, shard_path

ray = pytest.importorskip("ray", reason="the Ray executor's tests need the extra: pip install 'danctl[ray]'")

TOY = dict(envs=3, val=1, test=1, traj_per_env=2, shard_envs=2)


def _gen(root: Path, **kw) -> dict:
    return generate(GenConfig(**{**TOY, **kw}, out=root))


def _shards(root: Path) -> dict[str, str]:
    return {s["path"]: s["sha256"] for s in json.loads((root / INFO_PATH).read_text())["shards"]}


def _same_index(a: Path, b: Path) -> bool:
    """The index tables agree, except the expert's solve time (a timing, different in every run)."""
    for rel in (EPISODES_INDEX_PATH, ENVS_INDEX_PATH):
        ta, tb = pq.read_table(a / rel), pq.read_table(b / rel)
        if ta.schema != tb.schema or ta.num_rows != tb.num_rows:
            return False
        for c in ta.column_names:
            x, y = ta.column(c).to_numpy(zero_copy_only=False), tb.column(c).to_numpy(zero_copy_only=False)
            if c != "solve_time" and not np.array_equal(x, y, equal_nan=x.dtype.kind == "f"):
                return False
    return True


def _temps(root: Path) -> list[Path]:
    return sorted(root.glob("shards/*/.tmp-*"))


# The next two run before any test that takes the module's cluster (`ray_cluster`): the gen
# starts or joins one itself only when Ray is not up in this process.

def test_an_unreachable_address_is_one_line_and_writes_nothing(tmp_path, danctl):
    """Nothing listens there: one line at once (Ray alone retried a refused port for 14 min), and
    the cluster is reached before the output directory is created."""
    from tests.conftest import one_error_line

    t0 = time.monotonic()
    code, _, err = danctl("gen", "--envs", "1", "--no-images", "--executor", "ray", "--address", "127.0.0.1:1",
                          "-o", tmp_path / "ds")
    assert code == 2 and time.monotonic() - t0 < 60
    line = one_error_line(err)
    assert line.startswith("danctl: error: --address 127.0.0.1:1: no Ray cluster answers there (Connection refused)")
    assert not (tmp_path / "ds").exists() and not ray.is_initialized()


def test_a_local_cluster_that_does_not_start_in_time_is_one_line_and_leaves_nothing(tmp_path, danctl):
    """--ray-timeout 0.01: Ray's wait for its GCS gets 0 s and fails; the start is not retried past
    the timeout, the attempt's daemons are stopped, the output directory is not created."""
    from dan.datasets.ray_exec import child_pids
    from tests.conftest import one_error_line

    before = child_pids()
    code, _, err = danctl("gen", "--envs", "1", "--no-images", "--executor", "ray", "--ray-timeout", "0.01",
                          "-o", tmp_path / "ds")
    assert code == 2
    line = one_error_line(err)
    assert line.startswith("danctl: error: a local Ray cluster did not start within --ray-timeout 0.01 s (1 attempt; "
                           "Ray: "), line
    assert line.endswith("the machine is busy: raise --ray-timeout, or use the process pool (--executor local)")
    assert not (tmp_path / "ds").exists() and not ray.is_initialized()
    assert not child_pids() - before, "the failed start's Ray daemons are stopped"


def test_the_gens_own_local_cluster_builds_the_pool_bytes_and_is_stopped(pool_noimg, tmp_path):
    """`--executor ray` alone: the gen starts a local cluster whose workers inherit the tasks'
    environment (no runtime_env, so Ray's prestarted workers run the shards), then stops it."""
    from dan.datasets.ray_exec import child_pids

    before = child_pids()
    info = _gen(tmp_path / "ray", images=False, executor="ray", workers=2)
    assert _shards(tmp_path / "ray") == _shards(pool_noimg) and _same_index(tmp_path / "ray", pool_noimg)
    assert info["stats"]["worker_nice_max"] == os.nice(0)
    assert not ray.is_initialized()
    deadline = time.time() + 30
    while child_pids() - before and time.time() < deadline:
        time.sleep(0.2)
    assert not child_pids() - before, "the gen's local cluster is stopped"


@pytest.fixture(scope="module")
def ray_cluster():
    for attempt in range(3):  # Ray gives its node 30 s to start: a busy machine can miss that
        try:
            ray.init(num_cpus=2, object_store_memory=100 * 2**20, include_dashboard=False, log_to_driver=False)
            break
        except Exception as e:
            if "timed out during startup" not in str(e) or attempt == 2:
                raise
            ray.shutdown()
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def pool_noimg(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ray") / "pool"
    _gen(root, images=False, workers=2)
    return root


def test_ray_gen_is_byte_identical_to_the_process_pool(ray_cluster, tmp_path):
    """With images: each Ray worker renders in its own GL context, as each pool worker does, at
    the gen's priority."""
    _gen(tmp_path / "pool", workers=2)
    info = _gen(tmp_path / "ray", executor="ray")
    assert _shards(tmp_path / "ray") == _shards(tmp_path / "pool")
    assert _same_index(tmp_path / "ray", tmp_path / "pool")
    assert info["stats"]["frames_built_last_run"] > 0 and not _temps(tmp_path / "ray")
    # Ray raises its workers' niceness by 15 by default; shard tasks run at the gen's, as pool workers do
    assert info["stats"]["worker_nice_max"] == os.nice(0)
    check_dataset(tmp_path / "ray", progress=False)


def test_a_ray_worker_killed_mid_shard_is_retried_and_the_result_is_identical(ray_cluster, pool_noimg, tmp_path):
    root = tmp_path / "killed"
    result: dict = {}
    t = threading.Thread(target=lambda: result.update(info=_gen(root, images=False, executor="ray")), daemon=True)
    t.start()
    killed = None
    deadline = time.time() + 120
    while killed is None and t.is_alive() and time.time() < deadline:
        # A temp shard is named .tmp-shard-XXXXX-<host>-<pid>.zarr: its writer is a Ray worker,
        # caught between building the shard and publishing it.
        for p in _temps(root):
            pid = int(p.stem.rsplit("-", 1)[1])
            if pid != os.getpid():
                os.kill(pid, signal.SIGKILL)
                killed = (p.parent.name, p.name, pid)
                break
        time.sleep(0.002)
    t.join(timeout=180)
    assert killed is not None, "the kill should land while a worker publishes a shard"
    assert "info" in result, "the run should finish: Ray reruns the killed worker's task"
    assert _shards(root) == _shards(pool_noimg)
    assert _same_index(root, pool_noimg)
    assert not _temps(root), "the dead attempt's temp shard is removed"
    check_dataset(root, progress=False)


def test_a_shard_whose_workers_keep_dying_is_one_line_and_nothing_half_written_is_published(
        ray_cluster, pool_noimg, tmp_path, danctl):
    """Every attempt at train/0 is killed while it publishes: after Ray's retries the gen stops with
    one line (exit 2); train/0 is not published, what is published verifies, and a resume by the
    process pool gives the pool's bytes."""
    from dan.datasets.ray_exec import MAX_RETRIES
    from dan.datasets.writer import tree_checksum
    from tests.conftest import one_error_line

    root = tmp_path / "dying"
    killed: set[int] = set()
    stop = threading.Event()

    def killer() -> None:
        while not stop.is_set():
            for p in root.glob("shards/train/.tmp-shard-00000-*"):
                pid = int(p.stem.rsplit("-", 1)[1])
                if pid not in killed and pid != os.getpid():
                    killed.add(pid)
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except ProcessLookupError:  # it already finished this attempt (the test fails below)
                        pass
            time.sleep(0.002)

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    try:
        code, _, err = danctl("gen", "-o", root, "--no-images", "--executor", "ray",
                              *(f"--{k.replace('_', '-')}={v}" for k, v in TOY.items()))
    finally:
        stop.set()
        t.join()
    assert len(killed) == MAX_RETRIES + 1, killed
    assert code == 2
    assert one_error_line(err) == (f"danctl: error: shard train/0: its Ray worker died {MAX_RETRIES + 1} times "
                                   f"(WorkerCrashedError); rerun the same command to resume, perhaps with a "
                                   f"smaller --shard-envs")
    assert not (root / shard_path("train", 0)).exists() and not (root / done_path("train", 0)).exists()
    assert not (root / INFO_PATH).exists()
    for m in root.glob("shards/*/*.done.json"):  # what looks finished is finished
        marker = json.loads(m.read_text())
        assert tree_checksum(root / marker["path"])[0] == marker["sha256"]
    _gen(root, images=False, workers=2)
    assert _shards(root) == _shards(pool_noimg) and not _temps(root)


def test_executor_ray_without_ray_is_one_line(tmp_path):
    out = tmp_path / "ds"
    code = ("import sys; sys.modules['ray'] = None; from dan.cli.main import main; "
            f"main(['gen', '--envs', '1', '--no-images', '--executor', 'ray', '-o', {str(out)!r}])")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip() == ("danctl: error: --executor ray needs Ray, an optional extra: "
                                "pip install 'danctl[ray]'")
    assert not out.exists()


def test_address_needs_executor_ray(tmp_path, danctl):
    from tests.conftest import one_error_line

    code, _, err = danctl("gen", "--envs", "1", "--address", "auto", "-o", tmp_path / "ds")
    assert code == 2 and "--address names a Ray cluster; it needs --executor ray" in one_error_line(err)
    assert not (tmp_path / "ds").exists()


def _ray_processes() -> list[int]:
    """Pids of the Ray daemons on this machine (the test compares before and after its own run)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes()
            except OSError:
                continue
            if b"raylet" in cmd or b"gcs_server" in cmd:
                out.append(int(d.name))
    return out


@pytest.mark.slow
def test_killed_ray_gen_then_resume_equals_uninterrupted(pool_noimg, tmp_path):
    """kill -9 of the gen (the Ray driver, which started its own local cluster) mid-shard; what
    looks finished is finished; its cluster goes away; a resume (here by the process pool) gives
    the same bytes."""
    from dan.datasets.writer import tree_checksum

    root = tmp_path / "driver-killed"
    before = set(_ray_processes())
    args = [sys.executable, "-m", "dan.cli.main", "gen", "-o", str(root), "--no-images", "--executor", "ray",
            "--workers", "2", *(f"--{k.replace('_', '-')}={v}" for k, v in TOY.items())]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not _temps(root) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.005)
    assert proc.poll() is None, "the kill should land mid-run"
    proc.kill()
    proc.wait()
    for m in root.glob("shards/*/*.done.json"):  # whatever looks finished is finished
        marker = json.loads(m.read_text())
        assert tree_checksum(root / marker["path"])[0] == marker["sha256"]
    deadline = time.time() + 60
    while set(_ray_processes()) - before and time.time() < deadline:
        time.sleep(0.5)
    assert not set(_ray_processes()) - before, "the dead driver's local Ray cluster stops"
    assert not (root / INFO_PATH).exists()
    _gen(root, images=False, workers=2)
    assert _shards(root) == _shards(pool_noimg) and not _temps(root)
    check_dataset(root, progress=False)
