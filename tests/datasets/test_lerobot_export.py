"""`export --format lerobot`: a LeRobot v3.0 dataset. Read back with plain pyarrow always (frames
equal the robomimic export's, metadata consistent), and with LeRobot's own ``LeRobotDataset``
where the ``lerobot`` package is installed."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pyarrow as pa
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
# A fresh process (lerobot's import sets up logging and the hub's constants from the environment):
# LeRobotDataset reads each export from its local root, every frame through its own __getitem__,
# and once more with delta_timestamps, where it pads past the episode bounds it read from
# meta/episodes. Frames go to an .npz beside the metadata it parsed, for the test to compare.
LEROBOT_SCRIPT = """
import json, sys
import numpy as np, torch
import lerobot
from lerobot.datasets.lerobot_dataset import LeRobotDataset
out = {"version": lerobot.__version__, "datasets": []}
for root, npz in zip(sys.argv[1::2], sys.argv[2::2]):
    ds = LeRobotDataset("danctl/maze", root=root)
    items = [ds[i] for i in range(len(ds))]
    keys = [k for k, v in items[0].items() if isinstance(v, torch.Tensor)]
    arrays = {k: torch.stack([it[k] for it in items]).numpy() for k in keys}
    near = LeRobotDataset("danctl/maze", root=root, delta_timestamps={"action": [-0.25, 0.0, 0.25]})
    arrays["near.action"] = torch.stack([near[i]["action"] for i in range(len(near))]).numpy()
    arrays["near.action_is_pad"] = torch.stack([near[i]["action_is_pad"] for i in range(len(near))]).numpy()
    for k, s in ds.meta.stats.items():
        for q in ("mean", "std", "min", "max"):
            arrays[f"stats.{k}.{q}"] = np.asarray(s[q])
    np.savez(npz, **arrays)
    out["datasets"].append({
        "n": len(ds), "episodes": ds.num_episodes, "fps": ds.fps, "camera_keys": ds.meta.camera_keys,
        "features": {k: [v["dtype"], list(v["shape"])] for k, v in ds.meta.features.items()},
        "tasks": sorted({it["task"] for it in items}),
        "bounds": [[int(e["dataset_from_index"]), int(e["dataset_to_index"])] for e in ds.meta.episodes]})
print(json.dumps(out))
"""


def _lerobot_load(pairs: list[tuple], tmp_path) -> dict:
    """Run LEROBOT_SCRIPT on (export dir, npz path) pairs, offline, its hub cache under tmp_path."""
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_HOME=str(tmp_path / "hf"), HF_DATASETS_OFFLINE="1")
    r = subprocess.run([sys.executable, "-c", LEROBOT_SCRIPT, *(str(x) for p in pairs for x in p)],
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def _columns(root) -> dict[str, np.ndarray]:
    """Every frame column of an export, read with plain pyarrow (the files in index order)."""
    info, _, files = _frames(root)
    t = pa.concat_tables(pq.read_table(f) for f in files).to_pydict()
    return {k: (t[k] if info["features"][k]["dtype"] == "image" else np.array(t[k])) for k in info["features"]}


@pytest.mark.skipif(not HAVE_LEROBOT, reason="the lerobot package is not installed here (its releases for Python "
                                             "3.11 require a torch < 2.11: bash scripts/ecosystem_venv.sh DIR "
                                             "makes an environment where this runs)")
def test_lerobot_dataset_loads_the_export(gen_dataset, toy_image_dataset, tmp_path):
    import cv2
    b, d = tmp_path / "b", tmp_path / "d"
    res = export_lerobot(gen_dataset, b, task="B", splits=("train", "val", "test500"), progress=False,
                         frames_per_file=30)       # several data files
    export_lerobot(toy_image_dataset, d, task="D", splits=("test500",), limit=3, progress=False)
    got = _lerobot_load([(b, tmp_path / "b.npz"), (d, tmp_path / "d.npz")], tmp_path)
    assert got["version"].startswith("0.4.")        # the 0.4 series reads format v3.0
    for root, meta in zip((b, d), got["datasets"]):
        info, eps, _ = _frames(root)
        cols, arr = _columns(root), np.load(tmp_path / f"{root.name}.npz")
        assert meta["n"] == info["total_frames"] and meta["episodes"] == info["total_episodes"] and meta["fps"] == 4
        assert meta["features"] == {k: [v["dtype"], v["shape"]] for k, v in info["features"].items()}
        assert meta["tasks"] == [pq.read_table(root / "meta" / "tasks.parquet").to_pylist()[0]["task"]]
        assert meta["bounds"] == [[e["dataset_from_index"], e["dataset_to_index"]] for e in eps]
        # every frame as LeRobot hands it to a policy equals the frame written
        for k, v in cols.items():
            if info["features"][k]["dtype"] == "image":
                want = np.stack([cv2.imdecode(np.frombuffer(im["bytes"], np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
                                 for im in v])
                assert meta["camera_keys"] == [k]
                assert np.array_equal(np.rint(arr[k] * 255).astype(np.uint8).transpose(0, 2, 3, 1), want)
            else:
                assert np.array_equal(arr[k].reshape(v.shape), v), k
        # episode bounds as LeRobot reads them: the neighbouring actions are padded exactly there
        pad = arr["near.action_is_pad"]
        assert np.array_equal(pad[:, 0], cols["frame_index"] == 0)
        last = np.zeros(len(pad), bool)
        last[[e["dataset_to_index"] - 1 for e in eps]] = True
        assert np.array_equal(pad[:, 2], last) and not pad[:, 1].any()
        inner = ~last
        assert np.array_equal(arr["near.action"][inner, 2], cols["action"][1:][inner[:-1]])
        # stats.json as LeRobot parsed it: the statistics of the frames it served
        for k in ("action", "observation.belief", "observation.goal", "next.reward"):
            x = arr[k].astype(np.float64).reshape(meta["n"], -1)
            shape = arr[f"stats.{k}.mean"].shape
            assert np.allclose(arr[f"stats.{k}.mean"], x.mean(0).reshape(shape), atol=1e-6), k
            assert np.allclose(arr[f"stats.{k}.std"], x.std(0).reshape(shape), atol=1e-6), k
            assert np.array_equal(arr[f"stats.{k}.max"], x.max(0).reshape(shape)), k
    assert got["datasets"][0]["n"] == res["steps"]
