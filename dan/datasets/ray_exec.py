"""``danctl gen --executor ray``: the generator's shard work units as Ray tasks.

The unit of work is the process pool's: ``build_shard(identity, root, split, shard, start, stop)``,
a pure function of its arguments that builds one shard whole in a temp directory, verifies it
and publishes it (rename, then done marker). So a Ray run writes the same bytes as a local one,
and what the local pool guarantees carries over:

- **worker death** (kill -9, out of memory, a lost node): Ray reruns the task on another worker
  (``max_retries``); the dead attempt left at most a temp directory, named by host and pid so no
  two attempts share one, removed once every shard is done (or by the next resume);
- **the driver's death** (the ``gen`` process): the directory's gen lock is released with it;
  every task checks before each env and before publishing that the lock is still held, and
  stops otherwise; Ray also stops a dead driver's tasks itself;
- **a later gen** waits for, then refuses, tasks of an earlier run: each task holds the
  workers' lock shared while it runs, like a pool worker for its life.

The output directory must be one path on a filesystem shared by every node, with working
``flock`` (local disk, NFSv4, Lustre/CephFS with locks); danctl must be installed on every node.
Each Ray worker process keeps one renderer (its GL context) across the tasks it runs.
"""

from __future__ import annotations

import fcntl
import os
import signal
import socket
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from dan.datasets.config import RAY_INSTALL, GenConfig
from dan.datasets.shards import ShardBuilder
from dan.datasets.schema import LOCK_PATH, SHARD_DIR, TMP_PREFIX, WORKERS_LOCK_PATH
from dan.datasets.writer import remove_stale
from dan.errors import DanError

MAX_RETRIES = 3                   # reruns of a shard whose worker died (Ray's own default for tasks)
# Ray's core worker raises every worker's niceness by RAY_worker_niceness (default 15) so its own
# daemons stay responsive; a shard task is the pool worker's work and gets the pool worker's
# priority. At 15 a loaded machine starved our tasks (publishing a shard: 21 s instead of 2 s).
WORKER_NICENESS = "0"
LOCAL_OBJECT_STORE = 256 * 2**20  # a local cluster's object store: tasks return only small done markers
PROBE_S = 10.0                    # --address: a TCP connect to its GCS port, before Ray's own (slow) attempts
JOIN_ATTEMPT_S = 40               # one of Ray's GCS connect attempts to an address that does not answer (measured)
REGISTER_MIN_S = 60               # Ray's default worker_register_timeout_seconds: never lowered


class DriverGone(RuntimeError):
    """Raised in a task whose gen is no longer running (not retried: nobody waits for it)."""


class _TaskBuilder(ShardBuilder):
    """A Ray worker's builder: 'orphaned' means the directory's gen lock is no longer held."""

    def __init__(self, root: str):
        super().__init__()
        self.gen_lock = Path(root) / LOCK_PATH

    def exit_if_orphaned(self) -> None:
        with open(self.gen_lock, "a") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                return  # held exclusively: the gen is alive
        raise DriverGone(f"the `danctl gen` writing {self.gen_lock.parents[1]} is gone; not publishing")


# One per Ray worker process (the process-level state a task can keep: its renderer).
_BUILDERS: dict[str, _TaskBuilder] = {}


def build_shard_task(identity: dict, root: str, split: str, shard: int, start: int, stop: int) -> dict:
    """The Ray task body: one shard, holding the workers' lock shared while it runs."""
    builder = _BUILDERS.get(root) or _BUILDERS.setdefault(root, _TaskBuilder(root))
    with open(Path(root) / WORKERS_LOCK_PATH, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_SH)
        marker = builder.build_shard(identity, root, split, shard, start, stop)
    marker["stats"]["host"], marker["stats"]["pid"] = os.uname().nodename, os.getpid()
    return marker


def _ray():
    try:
        import ray
    except ImportError:
        raise DanError(f"--executor ray needs Ray, an optional extra: {RAY_INSTALL}") from None
    return ray


@dataclass(frozen=True)
class Cluster:
    """The Ray cluster of one gen: ``started`` — a local one we started (and stop at the end);
    ``inherits_env`` — its workers inherit :func:`task_env` from our environment, so tasks need no
    runtime_env (whose workers Ray would start apart from the ones it prestarts, once Ray's
    runtime-env agent is up, which delays the first task by seconds)."""

    started: bool
    inherits_env: bool


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())[:200] or type(e).__name__


@contextmanager
def cluster(cfg: GenConfig) -> Iterator[Cluster]:
    """Join ``cfg.address``'s cluster, or start a local one (unless Ray is up in this process),
    for the duration of the block; one line (DanError) if that fails within ``cfg.ray_timeout``.
    The gen enters it before it writes anything, so a cluster it cannot reach leaves no trace."""
    ray = _ray()
    if ray.is_initialized():  # the caller's (a test's, a notebook's) cluster: used as it is
        yield Cluster(started=False, inherits_env=False)
        return
    if cfg.address is not None:
        _join(ray, cfg.address, cfg.ray_timeout)
        info = Cluster(started=False, inherits_env=False)
    else:
        _start_local(ray, cfg)
        info = Cluster(started=True, inherits_env=True)
    try:
        yield info
    finally:
        ray.shutdown()


RAY_TESTED = (2, 61)   # the Ray whose private address resolver is used (resolve_address)


def resolve_address(address: str) -> str:
    """HOST:PORT of ``address`` (``auto``: ``RAY_ADDRESS``, else the cluster ``ray start`` left in
    ``ray_current_cluster`` under the temp directory's ``ray``). On the tested Ray this is Ray's own
    resolver, a private function; on another version, or where it is gone, the rules above."""
    import ray

    if _version(ray.__version__)[:2] == RAY_TESTED:
        try:
            from ray._private.services import canonicalize_bootstrap_address_or_die
            return canonicalize_bootstrap_address_or_die(address)
        except ImportError:
            pass
    if address == "auto":
        address = os.environ.get("RAY_ADDRESS", "")
        if not address:
            try:
                address = (Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster").read_text().strip()
            except OSError:
                raise ConnectionError("no running Ray cluster found (RAY_ADDRESS unset, none started here)") from None
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"address {address!r} is not HOST:PORT")
    return f"{host}:{port}"


def _version(text: str) -> tuple[int, ...]:
    parts = []
    for p in text.split("."):
        digits = "".join(ch for ch in p if ch.isdigit())
        if not digits:
            break
        parts.append(int(digits))
    return tuple(parts)


def _join(ray, address: str, timeout: float) -> None:
    """Connect to a running cluster. Ray itself tries a dead address for minutes (20 attempts of
    ~40 s each: 14 min measured for a refused port), so its GCS port is probed first (TCP, at most
    10 s) and Ray's attempts (RAY_gcs_server_port_wait_time_s) are bounded by ``timeout``."""
    hint = "start one with `ray start --head` or check the address"
    try:
        host, _, port = resolve_address(address).rpartition(":")
        socket.create_connection((host.strip("[]"), int(port)), timeout=min(timeout, PROBE_S)).close()
    except (ConnectionError, ValueError, OSError) as e:
        why = e.strerror if isinstance(e, OSError) and e.strerror else _one_line(e)
        raise DanError(f"--address {address}: no Ray cluster answers there ({why}); {hint}") from None
    env = {"RAY_gcs_server_port_wait_time_s": str(max(1, int(timeout // JOIN_ATTEMPT_S)))}
    try:
        with _environ(env):
            ray.init(address=address, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as e:  # a GCS that does not answer, a version mismatch
        ray.shutdown()
        raise DanError(f"--address {address}: cannot join its Ray cluster ({_one_line(e)}); {hint}") from None


def _start_local(ray, cfg: GenConfig) -> None:
    """Start a local cluster of ``cfg.n_workers()`` CPUs within ``cfg.ray_timeout`` seconds.

    Ray waits 30 s for its GCS to publish its port (RAY_gcs_server_port_wait_time_s: set to what
    is left of the timeout) and a fixed 30 s for its raylet to register (``raylet_start_wait_time_s``
    in ray/_private/node.py, not configurable in Ray 2.61), and a worker 60 s to register
    (``RAY_worker_register_timeout_seconds``: set to the timeout). On a busy machine the raylet can
    miss its 30 s: the attempt's processes are stopped and the start retried until the timeout.
    Each variable is set only where the environment has none (an explicit one wins)."""
    deadline = time.monotonic() + cfg.ray_timeout
    # Set while the cluster starts: its daemons, and the workers they start, inherit them.
    env = {**task_env(), "RAY_worker_register_timeout_seconds": str(max(REGISTER_MIN_S, int(cfg.ray_timeout)))}
    attempt = 0
    while True:
        attempt += 1
        left = deadline - time.monotonic()
        before = child_pids()
        try:
            with _environ({**env, "RAY_gcs_server_port_wait_time_s": str(max(0, int(left)))}):
                ray.init(num_cpus=cfg.n_workers(), object_store_memory=LOCAL_OBJECT_STORE,
                         include_dashboard=False, log_to_driver=False)
            return
        except Exception as e:  # noqa: BLE001  (Ray raises bare Exception for its start-up timeout)
            ray.shutdown()
            _stop(child_pids() - before)  # a failed start leaves its daemons running
            timed_out = isinstance(e, TimeoutError) or "timed out" in str(e).lower()
            if not timed_out:
                raise DanError(f"cannot start a local Ray cluster ({_one_line(e)}); "
                               f"use the process pool (--executor local)") from None
            if time.monotonic() >= deadline:
                raise DanError(f"a local Ray cluster did not start within --ray-timeout {cfg.ray_timeout:g} s "
                               f"({attempt} attempt{'s' if attempt > 1 else ''}; Ray: {_one_line(e)}); the machine "
                               f"is busy: raise --ray-timeout, or use the process pool (--executor local)") from None


@contextmanager
def _environ(env: dict[str, str]) -> Iterator[None]:
    """``env`` set in os.environ for the block (what was there is restored; an explicit value wins)."""
    old = {k: os.environ.get(k) for k in env}
    os.environ.update({k: v for k, v in env.items() if old[k] is None})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def child_pids() -> set[int]:
    """Pids of this process's descendants (Ray's daemons are children of its driver)."""
    tick_parent: dict[int, int] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                tick_parent[int(d)] = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    out, todo = set(), [os.getpid()]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in tick_parent.items() if pp == p]
        out.update(kids)
        todo += kids
    return out


def _stop(pids: set[int]) -> None:
    """SIGKILL the given processes (those a failed start left behind) and reap them."""
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    for pid in pids:
        try:
            os.waitpid(pid, 0)
        except ChildProcessError:  # not our direct child (a grandchild): init reaps it
            pass


def task_env() -> dict[str, str]:
    """The shard tasks' environment variables: our GL backend (a joined cluster's workers do not
    inherit it) and the niceness increment of their worker processes (an explicit
    ``RAY_worker_niceness`` in our environment wins)."""
    env = {k: os.environ[k] for k in ("MUJOCO_GL", "PYOPENGL_PLATFORM") if k in os.environ}
    env["RAY_worker_niceness"] = os.environ.get("RAY_worker_niceness", WORKER_NICENESS)
    return env


def remove_temps(root: Path, splits) -> None:
    """Temp shards of attempts that died (called once no task is running)."""

    for split in splits:
        d = root / SHARD_DIR.format(split=split)
        for p in d.iterdir() if d.is_dir() else ():
            if p.name.startswith(TMP_PREFIX):
                remove_stale(root, p)


def run_shards(cfg: GenConfig, root: Path, todo, on_env: Callable[[int, int], None],
               on_done: Callable[[dict], None], where: Cluster) -> None:
    """Build the shards of ``todo`` as Ray tasks on ``where`` (entered with :func:`cluster`);
    ``on_env(frames, envs)`` per finished shard."""
    ray = _ray()
    # The env vars are set when Ray starts the worker process, before its core worker applies the niceness:
    # inherited on a cluster we started, else a runtime_env of the task (not of ray.init, which a cluster
    # already initialized by the caller would not get).
    opts = {} if where.inherits_env else {"runtime_env": {"env_vars": task_env()}}
    task = ray.remote(num_cpus=1, max_retries=MAX_RETRIES, retry_exceptions=False, **opts)(build_shard_task)
    identity = cfg.identity()
    refs: dict = {}
    try:
        refs = {task.remote(identity, str(root), *job): job for job in todo}
        pending = list(refs)
        while pending:
            finished, pending = ray.wait(pending, num_returns=1, timeout=0.5)
            for ref in finished:
                split, shard, a, b = refs[ref]
                try:
                    marker = ray.get(ref)
                except ray.exceptions.RayTaskError as e:  # the task raised: re-raise its error here
                    cause = e.cause
                    if isinstance(cause, (DanError, OSError)):
                        raise cause from None
                    raise
                except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError,
                        ray.exceptions.OutOfMemoryError) as e:
                    raise DanError(f"shard {split}/{shard}: its Ray worker died {MAX_RETRIES + 1} times "
                                   f"({type(e).__name__}); rerun the same command to resume, perhaps with a smaller "
                                   f"--shard-envs") from None
                on_env(marker["n_frames"], b - a)
                on_done(marker)
        remove_temps(root, cfg.split_sizes())
    except BaseException:
        for ref in refs:
            try:
                ray.cancel(ref, force=True)
            except Exception:  # already finished or gone: nothing to stop
                pass
        raise
