"""`export --format lerobot`: a LeRobot v3.0 dataset. Read back with plain pyarrow always (frames
equal the robomimic export's, metadata consistent), and with LeRobot's own ``LeRobotDataset``
where the ``lerobot`` package is installed."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest

from dan.datasets.export import export_hdf5
from dan.datasets.lerobot import export_lerobot
from dan.errors import DanError


def _frames(root):
    info = json.loads((root / "meta" / "info.json").read_text())
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    return info, eps, files


def test_lerobot_export_is_a_v3_dataset_of_the_same_frames(gen_dataset, tmp_path):
    out = tmp_path / "lr"
    res = export_lerobot(gen_dataset, out, task="B", splits=("train", "val", "test500"), progress=False,
                         frames_per_file=30)       # small files: episodes never span two
    export_hdf5(gen_dataset, tmp_path / "x.hdf5", task="B", splits=("train", "val", "test500"), progress=False)
    info, eps, files = _frames(out)
    assert info["codebase_version"] == "v3.0" and info["fps"] == 4 and len(files) > 1
    assert info["total_episodes"] == res["demos"] == len(eps) and info["total_frames"] == res["steps"]
    assert set(info["splits"]) == {"train", "val", "test500"}
    want_cols = {"observation.map", "observation.goal", "observation.belief", "observation.bits", "action",
                 "next.reward", "next.done", "timestamp", "frame_index", "episode_index", "index", "task_index"}
    assert set(info["features"]) == want_cols
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert set(stats) == want_cols and stats["index"]["max"] == [info["total_frames"] - 1]
    tasks = pq.read_table(out / "meta" / "tasks.parquet").to_pylist()
    assert [t["task_index"] for t in tasks] == [0] and "3 occupancy bits" in tasks[0]["task"]
    assert "LeRobot" in (out / "README.md").read_text()
    seen = 0
    with h5py.File(tmp_path / "x.hdf5", "r") as f:
        for e in eps:
            path = out / info["data_path"].format(chunk_index=e["data/chunk_index"], file_index=e["data/file_index"])
            t = pq.read_table(path).to_pydict()
            rows = [i for i, k in enumerate(t["episode_index"]) if k == e["episode_index"]]
            assert len(rows) == e["length"] == e["dataset_to_index"] - e["dataset_from_index"]
            assert [t["index"][i] for i in rows] == list(range(e["dataset_from_index"], e["dataset_to_index"]))
            assert [t["frame_index"][i] for i in rows] == list(range(e["length"]))
            assert t["timestamp"][rows[1]] == pytest.approx(0.25)
            d = f["data"][f"demo_{e['episode_index']}"]
            assert (d.attrs["env"], d.attrs["traj"], d.attrs["split"]) == (e["env"], e["traj"], e["split"])
            for k in ("map", "goal", "belief", "bits"):
                got = np.array([t[f"observation.{k}"][i] for i in rows])
                assert np.array_equal(got.reshape(d["obs"][k].shape), d["obs"][k][()]), k
            assert np.array_equal(np.array([t["action"][i] for i in rows]), d["actions"][()])
            assert np.allclose([t["next.reward"][i] for i in rows], d["rewards"][()])
            seen += len(rows)
    assert seen == info["total_frames"]


def test_lerobot_image_features_are_pngs_of_the_stored_images(toy_image_dataset, tmp_path):
    """Task D from a dataset with images: observation.image holds each frame's PNG."""
    import cv2

    from dan.datasets.reader import DatasetReader
    root = toy_image_dataset
    out = tmp_path / "lr"
    export_lerobot(root, out, task="D", splits=("test500",), progress=False)
    info, eps, files = _frames(out)
    assert info["features"]["observation.image"]["dtype"] == "image"
    t = pq.read_table(files[0]).to_pydict()
    ds = DatasetReader(root)
    stored = ds.read("test500", 0, "D/data/image")
    got = np.stack([cv2.imdecode(np.frombuffer(im["bytes"], np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
                    for im in t["observation.image"]])
    assert np.array_equal(got, stored[:len(got)])
    stats = json.loads((out / "meta" / "stats.json").read_text())["observation.image"]
    assert np.array(stats["mean"]).shape == (3, 1, 1) and 0 <= np.min(stats["min"]) <= np.max(stats["max"]) <= 1


def test_lerobot_export_bad_input(gen_dataset, tmp_path):
    (tmp_path / "there").mkdir()
    with pytest.raises(DanError, match="exists"):
        export_lerobot(gen_dataset, tmp_path / "there", task="B", progress=False)
    with pytest.raises(DanError, match="no images"):
        export_lerobot(gen_dataset, tmp_path / "c", task="C", progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["there"]


HAVE_LEROBOT = importlib.util.find_spec("lerobot") is not None
LEROBOT_SCRIPT = """
import json, sys
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("danctl/maze", root=sys.argv[1])
item = ds[3]
print(json.dumps({"n": len(ds), "episodes": ds.num_episodes, "fps": ds.fps, "keys": sorted(item),
                  "map": list(item["observation.map"].shape), "task": item["task"],
                  "episode": int(item["episode_index"]), "frame": int(item["frame_index"])}))
"""


@pytest.mark.skipif(not HAVE_LEROBOT, reason="the lerobot package is not installed here (optional: pip install lerobot)")
def test_lerobot_dataset_loads_the_export(gen_dataset, tmp_path):
    out = tmp_path / "lr"
    res = export_lerobot(gen_dataset, out, task="B", splits=("test500",), progress=False)
    r = subprocess.run([sys.executable, "-c", LEROBOT_SCRIPT, str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["n"] == res["steps"] and got["episodes"] == res["demos"] and got["fps"] == 4
    assert {"observation.map", "observation.bits", "action", "task"} <= set(got["keys"])
    assert got["map"] == [19, 19] and "occupancy bits" in got["task"]
