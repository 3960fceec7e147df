"""Real processes, real signals: workers die with the command that started them, and what a
killed command left behind is cleaned by the next one. Each command leads its own process group,
so the test can see every process it started (whatever reparented them) and kill them all in a
``finally``, pass or fail."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dan.eval.evaluate import EvalConfig, evaluate

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
# How long a worker may take to end once its parent is dead (generous: a loaded machine runs
# these at low priority; a worker that is not told never ends).
GRACE = 30.0


def _group(pgid: int) -> dict[int, tuple[int, str]]:
    """pid -> (ppid, command line) of the live processes of process group ``pgid`` (zombies aside)."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if fields[0] != "Z" and int(fields[2]) == pgid:
            out[int(d.name)] = (int(fields[1]), cmd)
    return out


def _danctl(*args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-c", "from dan.cli.main import main; main()", *args], env=env,
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _wait_for(cond, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def _all_ended(p: subprocess.Popen, grace: float) -> None:
    """Every process of ``p``'s group ends within ``grace`` seconds of ``p``'s death."""
    deadline = time.monotonic() + grace
    while (left := _group(p.pid)) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not left, f"still running {grace} s after the parent died: {left}"


def _kill_group(p: subprocess.Popen) -> None:
    try:
        os.killpg(p.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    p.wait()
    if p.stderr:
        p.stderr.close()


def _children(p: subprocess.Popen, n: int, needle: str = ""):
    return lambda: (len(kids := [c for c, (pp, cmd) in _group(p.pid).items() if pp == p.pid and needle in cmd]) >= n
                    and kids)


EVAL = ("eval", "--policy", "stay", "--task", "A", "--envs", "40", "--batch", "1", "--workers", "2")


def test_killing_only_eval_s_parent_takes_its_workers_and_tracker_along_and_the_next_eval_cleans_up(tmp_path):
    p = _danctl(*EVAL, "--out", str(tmp_path / "ev"))
    try:
        # two pool workers and the resource tracker, all started by the parent; kill it at once,
        # while the workers may still be starting
        _wait_for(_children(p, 3), 120, "eval's workers")
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        _all_ended(p, GRACE)
    finally:
        _kill_group(p)
    # nothing cleaned up after the parent: its temporary output is left beside --out ...
    assert list(tmp_path.glob(".ev.tmp-*")), "the kill left nothing to clean; kill earlier"
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "keep").write_text("")
    stale = next(tmp_path.glob(".ev.tmp-*"))
    (stale / "link").symlink_to(tmp_path / "elsewhere")      # removing it must not follow links
    # ... and the next eval removes it
    evaluate(EvalConfig(policy="stay", task="A", envs=1, out=tmp_path / "ev"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["elsewhere", "ev"]
    assert (tmp_path / "elsewhere" / "keep").is_file()


TRAIN = ("train", "--arch", "B4", "--workers", "2", "--max-epochs", "1000", "--val-envs", "1", "--no-progress")


def _proc(pid: int, name: str) -> str:
    try:
        return (Path("/proc") / str(pid) / name).read_text()
    except OSError:
        return ""


def _stop_started_workers(p: subprocess.Popen) -> list[int]:
    """Stop (SIGSTOP) every loader worker of ``p`` that has sent a batch (so it is past its
    start-up, where the parent-death signal is asked for); those now stopped."""
    kids = [c for c, (pp, cmd) in _group(p.pid).items() if pp == p.pid and "dan.cli.main" in cmd]
    for w in kids:
        io = dict(ln.split(":", 1) for ln in _proc(w, "io").splitlines() if ":" in ln)
        if int(io.get("wchar", "0")) > 0:
            os.kill(w, signal.SIGSTOP)
    time.sleep(0.05)
    return [w for w in kids if (st := _proc(w, "stat")) and st[st.rindex(")") + 2] == "T"]


def test_train_s_loader_workers_die_with_it_by_sigkill(toy_noimg_dataset, tmp_path):
    p = _danctl(*TRAIN, "--data", str(toy_noimg_dataset), "-o", str(tmp_path / "r"))
    try:
        # Stopped workers cannot notice by themselves that their parent died (torch's own
        # watchdog polls every 5 s): only the kernel's parent-death signal can end them.
        _wait_for(lambda: _stop_started_workers(p), 120, "a loader worker's first batch")
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        _all_ended(p, GRACE)
    finally:
        _kill_group(p)


def test_train_s_loader_workers_end_with_it_on_sigterm(toy_noimg_dataset, tmp_path):
    p = _danctl(*TRAIN, "--data", str(toy_noimg_dataset), "-o", str(tmp_path / "r"))
    try:
        _wait_for(_children(p, 2, "dan.cli.main"), 120, "train's loader workers")
        os.kill(p.pid, signal.SIGTERM)
        assert p.wait(timeout=120) == 143, p.stderr.read().decode()[-2000:]
        _all_ended(p, GRACE)
    finally:
        _kill_group(p)
