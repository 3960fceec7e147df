"""``danctl export --format lerobot``: one task's trajectories as a LeRobot v3.0 dataset.

Layout (LeRobot's ``codebase_version`` v3.0; written with pyarrow, no LeRobot needed)::

    meta/info.json            codebase_version, fps, totals, splits, path templates, features
    meta/stats.json           min, max, mean, std, count of every numeric and image feature
    meta/tasks.parquet        one row per task: the task string (the index) and task_index
    meta/episodes/chunk-000/file-000.parquet
                              one row per episode: episode_index, tasks, length, its data file
                              (data/chunk_index, data/file_index), dataset_from_index and
                              dataset_to_index (global frame rows), and ours: split, env, traj, success
    data/chunk-CCC/file-FFF.parquet
                              one row per frame: observation.<key> for each key of dan/Maze-v0's
                              observation (map, goal, belief, and state | bits | image), action
                              (one-hot float32 over 0 fwd, 1 left, 2 right, 3 stay), next.reward,
                              next.done, timestamp, frame_index, episode_index, index, task_index
    README.md                 the dataset card

Images are LeRobot ``image`` features: PNG bytes in the frame rows (lossless, no video decoder
needed to read them). An episode never spans two data files; a file is closed after about
``frames_per_file`` frames. The output is written under a temporary name and renamed at the end.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from dan.datasets.export import env_obs_keys, iter_demos, select_rows, source_info
from dan.datasets.reader import DatasetReader
from dan.datasets.schema import TMP_PREFIX
from dan.errors import DanError
from dan.sim import ACTION_NAMES
from dan.sim.tasks import task_spec

CODEBASE_VERSION = "v3.0"
FPS = 4                      # frames per second of the timestamps (one step = 0.25 s; the videos' rate too)
CHUNKS_SIZE = 1000           # files per chunk directory, as LeRobot's default
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
OBSERVES = {"state": "its state", "bits": "3 occupancy bits in front of it", "image": "its camera image"}


def task_text(task: str) -> str:
    """The LeRobot task string of a danctl task, from its spec (map and observation)."""
    spec = task_spec(task)
    where = "" if spec.map == "full" else " with a walls-only map"
    return f"navigate to the goal{where}; the robot observes {OBSERVES[spec.observation]}"


def _features(task: str, obs: dict[str, np.ndarray]) -> dict[str, dict]:
    """info.json's features of the frame rows (``obs``: one demo's arrays, for shapes and dtypes)."""
    f: dict[str, dict] = {}
    for k in env_obs_keys(task):
        v = obs[k]
        if k == "image":
            f["observation.image"] = {"dtype": "image", "shape": list(v.shape[1:]),
                                      "names": ["height", "width", "channel"]}
        else:
            shape = list(v.shape[1:]) or [1]
            f[f"observation.{k}"] = {"dtype": str(v.dtype), "shape": shape, "names": None}
    f["action"] = {"dtype": "float32", "shape": [4], "names": list(ACTION_NAMES)}
    f["next.reward"] = {"dtype": "float32", "shape": [1], "names": None}
    f["next.done"] = {"dtype": "bool", "shape": [1], "names": None}
    for k, dt in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                  ("index", "int64"), ("task_index", "int64")):
        f[k] = {"dtype": dt, "shape": [1], "names": None}
    return f


def _column(v: np.ndarray, feature: dict) -> pa.Array:
    """(T, ...) values as a parquet column: scalars flat, vectors and grids as nested lists."""
    if feature["dtype"] == "image":
        return pa.array([{"bytes": _png(im), "path": None} for im in v],
                        pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
    v = np.ascontiguousarray(v)
    if feature["shape"] == [1]:
        return pa.array(v.reshape(len(v)))
    arr = pa.array(v.reshape(-1))
    for dim in reversed(v.shape[1:]):
        arr = pa.FixedSizeListArray.from_arrays(arr, dim)
    return arr


def _png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))   # RGB -> opencv's BGR
    if not ok:
        raise DanError("could not encode an image as PNG")
    return buf.tobytes()


class _Stats:
    """Running min, max, sum and sum of squares per feature (per channel in [0, 1] for images,
    shaped (3, 1, 1) as LeRobot stores image statistics)."""

    def __init__(self) -> None:
        self.acc: dict[str, list] = {}

    def add(self, key: str, v: np.ndarray, image: bool = False) -> None:
        x = np.asarray(v, np.float64)
        if image:
            x = x.reshape(-1, 3) / 255.0          # (T*H*W, 3)
        else:
            x = x.reshape(len(x), -1)              # (T, D)
        lo, hi, s, ss, n = x.min(0), x.max(0), x.sum(0), (x * x).sum(0), len(v)
        if key not in self.acc:
            self.acc[key] = [lo, hi, s, ss, n, len(x), image, v.shape[1:]]
        else:
            a = self.acc[key]
            a[0], a[1] = np.minimum(a[0], lo), np.maximum(a[1], hi)
            a[2], a[3], a[4], a[5] = a[2] + s, a[3] + ss, a[4] + n, a[5] + len(x)

    def as_json(self) -> dict:
        out = {}
        for key, (lo, hi, s, ss, n, m, image, shape) in self.acc.items():
            mean = s / m
            std = np.sqrt(np.maximum(ss / m - mean * mean, 0.0))
            shape = (3, 1, 1) if image else (tuple(shape) or (1,))
            out[key] = {k: np.asarray(v).reshape(shape).tolist()
                        for k, v in (("min", lo), ("max", hi), ("mean", mean), ("std", std))}
            out[key]["count"] = [int(n)]
        return out


def _tasks_table(text: str) -> pa.Table:
    """meta/tasks.parquet: the task string as the (pandas) index, and its task_index."""
    meta = {"index_columns": ["task"], "column_indexes": [], "pandas_version": "2.2.0",
            "creator": {"library": "pyarrow", "version": pa.__version__},
            "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                         "numpy_type": "int64", "metadata": None},
                        {"name": "task", "field_name": "task", "pandas_type": "unicode",
                         "numpy_type": "object", "metadata": None}]}
    t = pa.table({"task_index": pa.array([0], pa.int64()), "task": pa.array([text])})
    return t.replace_schema_metadata({b"pandas": json.dumps(meta).encode()})


def _card(task: str, info: dict, src: dict) -> str:
    """README.md: LeRobot's dataset card layout (YAML header for the hub, then the structure)."""
    return (f"---\nlicense: apache-2.0\ntask_categories:\n- robotics\ntags:\n- LeRobot\n- danctl\n"
            f"configs:\n- config_name: default\n  data_files: data/*/*.parquet\n---\n\n"
            f"# danctl maze navigation, task {task}\n\n"
            f"Expert demonstrations of the navigation tasks of *Differentiable Algorithm Networks for "
            f"Composable Robot Learning* (Karkus et al., RSS 2019), exported by `danctl export --format "
            f"lerobot`. Task: {task_text(task)}.\n\n"
            f"- episodes: {info['total_episodes']}, frames: {info['total_frames']}, fps: {info['fps']}\n"
            f"- splits (episode ranges): {', '.join(f'{k} {v}' for k, v in info['splits'].items())}\n"
            f"- observations: {', '.join(k for k in info['features'] if k.startswith('observation.'))} "
            f"(the keys of the Gymnasium env `dan/Maze-v0`, which replays them)\n"
            f"- action: one-hot over {', '.join(ACTION_NAMES)}\n"
            f"- expert: {src['expert']}, dataset seed {src['seed']}, grid {src['grid']}\n\n"
            f"## Dataset Structure\n\n[meta/info.json](meta/info.json):\n```json\n"
            f"{json.dumps(info, indent=4)}\n```\n")


def export_lerobot(root: str | Path, out: str | Path, task: str = "B", splits: tuple[str, ...] = ("train", "val"),
                   limit: int | None = None, progress: bool = True, frames_per_file: int = 100_000) -> dict:
    """Write the LeRobot v3.0 dataset directory ``out`` (atomically); returns {"demos", "steps", "path"}."""
    ds = DatasetReader(root)
    out = Path(out)
    if out.exists():
        raise DanError(f"output path {out} exists; a LeRobot dataset is written to a new directory")
    if not out.parent.is_dir():
        raise DanError(f"output directory {out.parent} does not exist")
    rows, with_image = select_rows(ds, task, splits, limit)
    task_spec(task)
    tmp = out.with_name(f"{TMP_PREFIX}{out.name}.{os.getpid()}")
    try:
        _write(ds, tmp, task, rows, with_image, progress, frames_per_file)
        os.replace(tmp, out)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise DanError(f"cannot write {out}: {e.strerror or e}") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    info = json.loads((out / "meta" / "info.json").read_text())
    return {"demos": info["total_episodes"], "steps": info["total_frames"], "path": str(out)}


def _write(ds: DatasetReader, tmp: Path, task: str, rows: np.ndarray, with_image: bool, progress: bool,
           frames_per_file: int) -> None:
    (tmp / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    stats = _Stats()
    features: dict[str, dict] | None = None
    schema: pa.Schema | None = None
    writer: pq.ParquetWriter | None = None
    file_no, file_rows, index = -1, 0, 0
    episodes: dict[str, list] = {k: [] for k in ("episode_index", "tasks", "length", "data/chunk_index",
                                                 "data/file_index", "dataset_from_index", "dataset_to_index",
                                                 "split", "env", "traj", "success")}
    split_ranges: dict[str, list[int]] = {}
    demos = iter_demos(ds, rows, task, with_image)
    try:
        for e, d in enumerate(tqdm(demos, total=len(rows), desc="export", unit="episode", disable=not progress)):
            T = len(d["actions"])
            if features is None:
                features = _features(task, d["obs"])
            if writer is None or file_rows >= frames_per_file:   # a new file, at an episode boundary
                if writer is not None:
                    writer.close()
                file_no, file_rows = file_no + 1, 0
                path = tmp / DATA_PATH.format(chunk_index=file_no // CHUNKS_SIZE, file_index=file_no % CHUNKS_SIZE)
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = None
            onehot = np.zeros((T, 4), np.float32)
            onehot[np.arange(T), d["actions"]] = 1
            cols = {f"observation.{k}": d["obs"][k] for k in env_obs_keys(task)}
            cols.update({"action": onehot, "next.reward": d["rewards"], "next.done": d["dones"].astype(bool),
                         "timestamp": (np.arange(T) / FPS).astype(np.float32), "frame_index": np.arange(T),
                         "episode_index": np.full(T, e), "index": np.arange(index, index + T),
                         "task_index": np.zeros(T, np.int64)})
            table = pa.table({k: _column(np.asarray(v), features[k]) for k, v in cols.items()})
            if writer is None:
                schema = table.schema
                writer = pq.ParquetWriter(path, schema, compression="zstd")
            writer.write_table(table.cast(schema))
            for k, v in cols.items():
                stats.add(k, np.asarray(v), image=features[k]["dtype"] == "image")
            a = d["attrs"]
            for k, v in (("episode_index", e), ("tasks", [task_text(task)]), ("length", T),
                         ("data/chunk_index", file_no // CHUNKS_SIZE), ("data/file_index", file_no % CHUNKS_SIZE),
                         ("dataset_from_index", index), ("dataset_to_index", index + T), ("split", a["split"]),
                         ("env", a["env"]), ("traj", a["traj"]), ("success", a["success"])):
                episodes[k].append(v)
            r = split_ranges.setdefault(a["split"], [e, e])
            if r[1] != e:
                raise DanError(f"split {a['split']} is not contiguous in the export's rows")
            r[1] = e + 1
            index += T
            file_rows += T
    finally:
        if writer is not None:
            writer.close()
    if features is None:
        raise DanError("no episodes to export")
    n_eps = len(episodes["episode_index"])
    ep_table = pa.table(episodes)
    ep_table = ep_table.append_column("meta/episodes/chunk_index", pa.array(np.zeros(n_eps, np.int64)))
    ep_table = ep_table.append_column("meta/episodes/file_index", pa.array(np.zeros(n_eps, np.int64)))
    pq.write_table(ep_table, tmp / EPISODES_PATH.format(chunk_index=0, file_index=0))
    pq.write_table(_tasks_table(task_text(task)), tmp / "meta" / "tasks.parquet")
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": "danctl_maze", "total_episodes": n_eps,
            "total_frames": index, "total_tasks": 1, "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": 100, "video_files_size_in_mb": 500, "fps": FPS,
            "splits": {k: f"{a}:{b}" for k, (a, b) in split_ranges.items()},
            "data_path": DATA_PATH, "video_path": None, "features": features}
    src = source_info(ds, task)
    (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4) + "\n")
    (tmp / "meta" / "stats.json").write_text(json.dumps(stats.as_json(), indent=4) + "\n")
    (tmp / "meta" / "danctl_source.json").write_text(json.dumps(src, indent=1) + "\n")
    (tmp / "README.md").write_text(_card(task, info, src))
