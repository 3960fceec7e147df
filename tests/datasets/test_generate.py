"""`danctl gen` end to end with the real expert and renderer, at toy size."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from dan.datasets import DatasetReader, GenConfig, check_dataset, generate
from dan.datasets.loaders import IndependentTuples, TrajectorySegments, segments
from dan.datasets.schema import INFO_PATH, TRAJ_KINDS
from dan.errors import DanError
from dan.sim import NavPOMDP
from dan.worldgen import world_for

TOY = dict(envs=3, val=1, test=1, traj_per_env=2, shard_envs=2)


def _gen(root: Path, workers: int = 1, **kw) -> dict:
    return generate(GenConfig(**{**TOY, **kw}, out=root, workers=workers))


def _arrays_digest(root: Path) -> dict[str, str]:
    return {f"{s['split']}/{s['shard']}": s["sha256"] for s in json.loads((root / INFO_PATH).read_text())["shards"]}


def _run_cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "dan.cli.main", *args], capture_output=True, text=True, **kw)


@pytest.fixture(scope="module")
def image_dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("gen") / "img"
    _gen(root)
    return root


@pytest.fixture(scope="module")
def noimg_w1(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("gen") / "w1"
    _gen(root, images=False)
    return root


def test_small_gen_end_to_end(image_dataset):
    check_dataset(image_dataset, progress=False)
    ds = DatasetReader(image_dataset)
    assert ds.info["images"] and ds.info["splits"]["train"]["n_envs"] == 3
    g = ds.shard("train", 0)
    assert g["BC/data/image"].shape == (g["BC/meta/episode_ends"][-1], 40, 80, 3)
    assert "image" not in g["A/data"]
    ep = ds.episodes
    assert set(ep["task"]) == set(TRAJ_KINDS)
    # A, BC and D of one trajectory share the true start and the initial belief.
    starts = g["envs/start"][...]
    for kind in TRAJ_KINDS:
        ends = g[f"{kind}/meta/episode_ends"][...]
        first = g[f"{kind}/data/state"].get_orthogonal_selection((np.concatenate([[0], ends[:-1]]),))
        env, traj = g[f"{kind}/meta/episode_env"][...], g[f"{kind}/meta/episode_traj"][...]
        assert np.array_equal(first, starts[env, traj])


def test_expert_reaches_the_goal_in_every_stored_episode(image_dataset):
    """Documented: the expert reaches the goal 100 % without a collision (every kind, every split);
    read from the stored steps and the stored goal, not only the index's success column."""
    ds = DatasetReader(image_dataset)
    assert ds.episodes["success"].all() and (ds.episodes["n_collisions"] == 0).all()
    n = 0
    for split in ("train", "val", "test500"):
        for shard in ds.shards_of(split):
            g = ds.shard(split, shard)
            goal = g["envs/goal"][...]
            for kind in TRAJ_KINDS:
                ends, env = g[f"{kind}/meta/episode_ends"][...], g[f"{kind}/meta/episode_env"][...]
                last = g[f"{kind}/data/next_state"][...][ends - 1].astype(np.int64)
                assert np.array_equal(np.stack([last % 19, last // 19 % 19], 1), goal[env]), (split, shard, kind)
                assert not g[f"{kind}/data/collided"][...].any()
                n += len(ends)
    assert n == len(ds.episodes["success"]) == (3 + 1 + 1) * 2 * 3
    # gen's B/C search stops at a 1 % bound gap (docs/expert.md: "1 % in `danctl gen`")
    bc = ds.episodes["task"] == "BC"
    lo, hi = ds.episodes["lower_bound"][bc], ds.episodes["upper_bound"][bc]
    assert (lo <= hi).all() and (hi - lo <= 0.01 * np.abs(lo)).all()


def test_stored_images_are_renders_of_the_stored_states(image_dataset):
    from dan.render import CameraRenderer

    ds = DatasetReader(image_dataset)
    g = ds.shard("val", 0)
    world = world_for("val", 0, 0)
    assert np.array_equal(g["envs/occupied"][0], world.occupied)
    with CameraRenderer() as r:
        r.set_world(world)
        # Images are rendered one at a time at the buffer's origin, so a fresh renderer, another
        # batch and another process give the stored bytes exactly.
        for kind in ("BC", "D"):
            states = g[f"{kind}/data/state"][...].astype(np.int64)
            assert np.array_equal(r.render(states), g[f"{kind}/data/image"][...]), kind


def test_env_images_do_not_depend_on_what_the_worker_rendered_before():
    from dan.datasets.shards import build_env

    cfg = GenConfig(**TOY)
    from dan.render import CameraRenderer

    with CameraRenderer(cfg.camera, cfg.scene) as r:
        first = build_env(cfg, "val", 0, r).images
        build_env(cfg, "train", 1, r)
        again = build_env(cfg, "val", 0, r).images
    for kind in first:
        for a, b in zip(first[kind], again[kind]):
            assert np.array_equal(a, b)


def test_resimulating_expert_actions_reproduces_the_store(image_dataset):
    ds = DatasetReader(image_dataset)
    for split in ("train", "test500"):
        for shard in ds.shards_of(split):
            g = ds.shard(split, shard)
            for kind in TRAJ_KINDS:
                ends = g[f"{kind}/meta/episode_ends"][...]
                env_of = g[f"{kind}/meta/episode_env"][...]
                d = {k: g[f"{kind}/data/{k}"][...] for k in ("state", "action", "next_state", "reward", "bits_all",
                                                             "bits_walls", "collided")}
                for e, (a, b) in enumerate(zip(np.concatenate([[0], ends[:-1]]), ends)):
                    j = env_of[e]
                    p = NavPOMDP.from_maps(g["envs/occupied"][j], g["envs/walls"][j], tuple(g["envs/goal"][j]))
                    s, act = d["state"][a:b].astype(np.int64), d["action"][a:b].astype(np.int64)
                    assert np.array_equal(p.next_state[s, act], d["next_state"][a:b])
                    assert np.array_equal(s[1:], d["next_state"][a:b - 1])
                    assert np.allclose(p.reward[s, act], d["reward"][a:b])
                    assert np.array_equal(p.collision[s, act], d["collided"][a:b])
                    assert np.array_equal(p.bits_all[s], d["bits_all"][a:b])
                    assert np.array_equal(p.bits_walls[s], d["bits_walls"][a:b])


def test_image_loaders(image_dataset):
    for task in ("C", "D"):
        L = 4 if task == "C" else 8
        batch = next(iter(TrajectorySegments(image_dataset, "train", task, batch_size=3, segment_len=L)))
        assert batch["image"].shape[2:] == (40, 80, 3) and batch["image"].shape[1] % L == 0
        assert all(s["image"].shape[1] == L for s in segments(batch, L))
        if task == "D":
            assert torch_equal(batch["map"], batch["walls"])
    b = next(iter(IndependentTuples(image_dataset, "vision", batch_size=8)))
    assert b["image"].shape == (8, 40, 80, 3) and b["bits_all"].shape == (8, 3)


def torch_equal(a, b) -> bool:
    return bool((a == b).all())


def test_workers_1_and_2_give_identical_bytes(noimg_w1, tmp_path):
    _gen(tmp_path / "w2", workers=2, images=False)
    assert _arrays_digest(noimg_w1) == _arrays_digest(tmp_path / "w2")
    from dan.training.rundir import dataset_fingerprint
    assert dataset_fingerprint(noimg_w1) == dataset_fingerprint(tmp_path / "w2"), "the same dataset to a run"
    info = json.loads((noimg_w1 / INFO_PATH).read_text())
    assert info["images"] is False and info["image_kinds"] == []
    assert "image" not in zarr.open_group(str(noimg_w1 / "shards/train/shard-00000.zarr"), mode="r")["BC/data"]


def test_workers_1_and_2_give_identical_images(image_dataset, tmp_path):
    _gen(tmp_path / "w2img", workers=2)  # GL in two fresh worker processes vs one in-process renderer
    assert _arrays_digest(image_dataset) == _arrays_digest(tmp_path / "w2img")


def _content_digest(root: Path) -> dict[str, str]:
    """Per shard, a hash of every decoded array (name, dtype, shape, values): the dataset's
    content, independent of the compressor's version."""
    import hashlib

    def arrays(g, prefix=""):
        for k, v in g.members():
            yield from ([prefix + k] if isinstance(v, zarr.Array) else arrays(v, prefix + k + "/"))

    out = {}
    for sh in json.loads((root / INFO_PATH).read_text())["shards"]:
        g = zarr.open_group(str(root / sh["path"]), mode="r")
        h = hashlib.sha256()
        for name in sorted(arrays(g)):
            a = np.ascontiguousarray(g[name][...])
            for part in (name, str(a.dtype), str(a.shape)):
                h.update(part.encode())
            h.update(a.tobytes())
        out[sh["path"]] = h.hexdigest()[:16]
    return out


# Recorded from the TOY datasets generated by the code before the episodes moved to
# dan.sim.episodes (542cb06): existing datasets' content must not change.
TOY_CONTENT_BEFORE = {
    "img": {"shards/train/shard-00000.zarr": "9e2aa0d147bb82c0", "shards/train/shard-00001.zarr": "9505dfe82819d43d",
            "shards/val/shard-00000.zarr": "71d09a6c804b053c", "shards/test500/shard-00000.zarr": "ceec7843e4c81ae5"},
    "noimg": {"shards/train/shard-00000.zarr": "afd56d1744b03a95", "shards/train/shard-00001.zarr": "6cf492c5831c442c",
              "shards/val/shard-00000.zarr": "6e71c8aeca872fd6", "shards/test500/shard-00000.zarr": "369058171b87e88e"},
}


def test_dataset_content_is_unchanged_since_before_the_episode_source(image_dataset, noimg_w1):
    assert _content_digest(image_dataset) == TOY_CONTENT_BEFORE["img"]
    assert _content_digest(noimg_w1) == TOY_CONTENT_BEFORE["noimg"]


def test_stored_episodes_are_the_episode_source(noimg_w1):
    from dan.sim import episode

    ds = DatasetReader(noimg_w1)
    for split in ("train", "val", "test500"):
        g = ds.shard(split, 0)
        for local, index in enumerate(g["envs/env_index"][...]):
            for k in range(TOY["traj_per_env"]):
                ep = episode(split, int(index), k)
                assert np.array_equal(g["envs/init_belief"][local, k], ep.belief)
                assert int(g["envs/start"][local, k]) == ep.start


def test_test500_ignores_seed_but_train_does_not(noimg_w1, tmp_path):
    _gen(tmp_path / "s1", images=False, seed=1)
    a, b = _arrays_digest(noimg_w1), _arrays_digest(tmp_path / "s1")
    assert a["test500/0"] == b["test500/0"] and a["train/0"] != b["train/0"] and a["val/0"] != b["val/0"]


def _done_markers(root: Path) -> set[Path]:
    return set((root / "shards").glob("*/*.done.json")) if (root / "shards").is_dir() else set()


def _temp_shards(root: Path) -> list[Path]:
    return list((root / "shards").glob("*/.tmp-*")) if (root / "shards").is_dir() else []


def test_kill_9_then_resume_equals_uninterrupted(noimg_w1, tmp_path):
    """Documented: "tested: kill three times, resume, bytes equal an uninterrupted run"."""
    from dan.datasets.writer import tree_checksum

    root = tmp_path / "killed"
    args = [sys.executable, "-m", "dan.cli.main", "gen", "--out", str(root), "--workers", "1", "--no-images",
            *(f"--{k.replace('_', '-')}={v}" for k, v in TOY.items())]
    n_shards = 2 + 1 + 1
    # Three kills, each of a run resuming the last, at three moments: while the first shard is
    # being written (its temp dir exists), right after a shard was published, and 0.1 s into the
    # next shard. A run publishes at most one new shard before its kill, so with 4 shards every
    # kill lands in an unfinished run (asserted). Then one run to the end.
    moments = [lambda m, before: _temp_shards(root) or m > before, lambda m, before: m > before,
               lambda m, before: m > before]
    for i, reached in enumerate(moments):
        before = len(_done_markers(root))
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        deadline = time.time() + 300
        while not reached(len(_done_markers(root)), before) and time.time() < deadline:
            assert proc.poll() is None, f"run {i + 1} ended before its kill (rc {proc.returncode})"
            time.sleep(0.005)
        if i == 2:
            time.sleep(0.1)
        assert proc.poll() is None, f"run {i + 1} ended before its kill"
        os.killpg(proc.pid, signal.SIGKILL)
        assert proc.wait() == -signal.SIGKILL
        assert not (root / INFO_PATH).exists() and len(_done_markers(root)) < n_shards
        # Whatever looks finished is finished: every marker's shard matches its checksum.
        for m in _done_markers(root):
            marker = json.loads(m.read_text())
            assert tree_checksum(root / marker["path"])[0] == marker["sha256"]
        with pytest.raises(DanError, match="unfinished"):
            DatasetReader(root)
    r = _run_cli(*args[3:])
    assert r.returncode == 0, r.stderr
    assert not _temp_shards(root)
    assert _arrays_digest(root) == _arrays_digest(noimg_w1)
    check_dataset(root, progress=False)


def test_resume_refuses_other_config_and_foreign_dirs(noimg_w1, tmp_path):
    with pytest.raises(DanError, match=r"different config \(differs in: seed\)"):
        _gen(noimg_w1, images=False, seed=1)
    again = _gen(noimg_w1, images=False, workers=2)  # same config (workers is not part of it): all done
    assert again["stats"]["envs_built_last_run"] == 0
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(DanError, match="not a danctl dataset"):  # the CLI's line: tests/cli/test_gen.py
        _gen(foreign, images=False)
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"] and (foreign / "notes.txt").read_text() == "mine"


def test_hdf5_export_carries_the_images(image_dataset, tmp_path):
    """Tasks C and D export their camera images (the command line: tests/cli/test_data.py)."""
    import h5py

    from dan.datasets.export import export_hdf5

    out = tmp_path / "c.hdf5"
    res = export_hdf5(image_dataset, out, task="C", progress=False)
    with h5py.File(out, "r") as f:
        assert f["data/demo_0/obs/image"].shape[1:] == (40, 80, 3) and f["data/demo_0/obs/image"].dtype == np.uint8
        assert sum(len(f[f"data/demo_{n}/obs/image"]) for n in range(res["demos"])) == res["steps"]


def test_disk_full_is_one_line_and_leaves_nothing_half_written(tmp_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=600k", "tmpfs", str(mnt)],
                                           capture_output=True).returncode != 0:
        pytest.skip("disk-full test needs root and a mountable tmpfs (mount -t tmpfs); CI runs as root and runs it")
    try:
        r = _run_cli("gen", "--out", str(mnt / "ds"), "--workers", "1", "--no-images",
                     *(f"--{k.replace('_', '-')}={v}" for k, v in TOY.items()))
        assert r.returncode == 2 and "disk full" in r.stderr.strip().splitlines()[-1], r.stderr[-3000:]
        assert not list((mnt / "ds" / "shards").glob("*/.tmp-*"))
        from dan.datasets.writer import tree_checksum
        for m in (mnt / "ds").rglob("*.done.json"):  # shards that fitted are whole
            marker = json.loads(m.read_text())
            assert tree_checksum(mnt / "ds" / marker["path"])[0] == marker["sha256"]
        assert not (mnt / "ds" / INFO_PATH).exists()
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


def test_docs_snippet_reads_the_dataset_without_dan(image_dataset):
    text = (Path(__file__).resolve().parents[2] / "docs/datasets.md").read_text()
    code = text.split("```python\nimport json, pyarrow")[1].split("```")[0]
    code = "import json, pyarrow" + code.replace('root = "data/dan"', f'root = "{image_dataset}"')
    code += "\nimport sys\nassert images.shape == (len(actions), 40, 80, 3) and belief.any()\n"
    code += "assert not any(m == 'dan' or m.startswith('dan.') for m in sys.modules)\n"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd="/")
    assert r.returncode == 0, r.stderr


# --- crash safety with a killed parent, a damaged finished shard, a symlinked shard ---

def _children(pid: int) -> list[int]:
    """Pids whose parent is ``pid`` (Linux /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:  # a zombie (dead, not yet reaped by whoever adopted it) counts as dead
        return (Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]) != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process tree from /proc")
def test_parent_only_kill_9_with_2_workers_then_resume_equals_uninterrupted(noimg_w1, tmp_path):
    root = tmp_path / "orphans"
    args = [sys.executable, "-m", "dan.cli.main", "gen", "--out", str(root), "--workers", "2", "--no-images",
            *(f"--{k.replace('_', '-')}={v}" for k, v in TOY.items())]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    kids: list[int] = []
    try:
        deadline = time.time() + 120
        # Kill when a worker is mid-publish (its temp shard exists): 2 workers, 4 shards, work left.
        while not list(root.glob("shards/*/.tmp-*")) and time.time() < deadline and proc.poll() is None:
            time.sleep(0.01)
        kids = _children(proc.pid)
        assert proc.poll() is None and len(kids) >= 2, "the kill should land while the workers run"
        os.kill(proc.pid, signal.SIGKILL)  # the parent only, not its process group
        proc.wait()
        deadline = time.time() + 10
        while any(_alive(k) for k in kids) and time.time() < deadline:
            time.sleep(0.05)
        assert not [k for k in kids if _alive(k)], "workers (and the resource tracker) die with their parent"
    finally:
        for k in kids:  # never leave an orphan behind, whatever failed above
            if _alive(k):
                os.kill(k, signal.SIGKILL)
    assert not (root / INFO_PATH).exists()
    r = _run_cli(*args[3:])
    assert r.returncode == 0, r.stderr[-3000:]
    assert _arrays_digest(root) == _arrays_digest(noimg_w1)
    assert not list(root.glob("shards/*/.tmp-*"))
    check_dataset(root, progress=False)


def _copy(src: Path, dst: Path) -> Path:
    import shutil
    shutil.copytree(src, dst)
    return dst


def test_resume_catches_a_shard_damaged_after_it_was_finished(noimg_w1, tmp_path, danctl):
    root = _copy(noimg_w1, tmp_path / "damaged")
    victim = sorted(p for p in (root / "shards/train/shard-00001.zarr/BC/data/action").rglob("*")
                    if p.is_file() and p.name != "zarr.json")[0]
    raw = bytearray(victim.read_bytes())
    raw[len(raw) // 2] ^= 0x01  # same size, same file count: only the checksum can tell
    victim.write_bytes(bytes(raw))
    code, out, err = danctl("gen", "--out", root, "--workers", "1", "--no-images",
                            *(f"--{k.replace('_', '-')}={v}" for k, v in TOY.items()))
    assert code == 0, err[-3000:]
    assert "3 finished shards kept (checksums verified), 1 damaged shard(s) rebuilt " \
           "(shards/train/shard-00001.zarr)" in out.strip().splitlines()[-1]
    assert _arrays_digest(root) == _arrays_digest(noimg_w1)
    check_dataset(root, progress=False)


def test_resume_refuses_a_shard_replaced_by_a_symlink(noimg_w1, tmp_path, danctl):
    from tests.conftest import one_error_line

    root = _copy(noimg_w1, tmp_path / "linked")
    elsewhere = tmp_path / "elsewhere.zarr"
    (root / "shards/val/shard-00000.zarr").rename(elsewhere)
    (root / "shards/val/shard-00000.zarr").symlink_to(elsewhere)
    before = sorted(p.relative_to(elsewhere) for p in elsewhere.rglob("*"))
    code, _, err = danctl("gen", "--out", root, "--workers", "1", "--no-images",
                          *(f"--{k.replace('_', '-')}={v}" for k, v in TOY.items()))
    assert code == 2
    assert "shards/val/shard-00000.zarr is a symbolic link" in one_error_line(err)
    assert sorted(p.relative_to(elsewhere) for p in elsewhere.rglob("*")) == before  # never followed


def test_gen_refuses_while_a_worker_of_an_earlier_run_is_alive(noimg_w1, tmp_path, danctl):
    """Where no PR_SET_PDEATHSIG kills an orphan, the workers' lock still keeps it from writing beside us."""
    import fcntl

    from dan.datasets.schema import WORKERS_LOCK_PATH
    from tests.conftest import one_error_line

    root = _copy(noimg_w1, tmp_path / "orphaned")
    (root / INFO_PATH).unlink()  # unfinished: a resume would have work to do
    with open(root / WORKERS_LOCK_PATH, "a") as orphan:
        fcntl.flock(orphan, fcntl.LOCK_SH)  # what a live worker of an earlier gen holds
        code, _, err = danctl("gen", "--out", root, "--workers", "1", "--no-images",
                              *(f"--{k.replace('_', '-')}={v}" for k, v in TOY.items()))
    assert code == 2 and "worker processes of an earlier `danctl gen` are still writing" in one_error_line(err)
    assert not (root / INFO_PATH).exists()


# --- the camera is part of a dataset's identity (schema v1.1) ---------------------------------

def test_config_hash_of_default_camera_datasets_is_unchanged():
    # Recorded before the camera joined the identity (main at 542cb06): older datasets resume.
    assert GenConfig().identity_hash() == "1640edf10d01cded"
    assert GenConfig(seed=3).identity_hash() == "0b86ed2e6635a97d"
    from dan.render import CameraSpec

    assert GenConfig(camera=CameraSpec(pitch_deg=12.0)).identity_hash() != GenConfig().identity_hash()


def test_manifest_records_the_camera(image_dataset):
    from dan.datasets import format_info
    from dan.datasets.check import dataset_info
    from dan.datasets.schema import render_settings
    from dan.render import CAMERA, SceneOptions

    info = json.loads((image_dataset / INFO_PATH).read_text())
    assert info["schema_version"] == [1, 1] and info["features"]["{BC,D}/data/image"]["shape"] == [40, 80, 3]
    rs = render_settings(info)
    assert rs.recorded and rs.camera == CAMERA and rs.scene == SceneOptions()
    assert "camera: 80 x 40, fovy 72.0°" in format_info(dataset_info(image_dataset))


def test_v1_0_dataset_is_readable_says_what_it_lacks_and_resumes(noimg_w1, tmp_path):
    import shutil

    from dan.datasets import format_info
    from dan.datasets.check import dataset_info
    from dan.datasets.schema import CONFIG_PATH, render_settings

    root = tmp_path / "v10"
    shutil.copytree(noimg_w1, root)
    info = json.loads((root / INFO_PATH).read_text())
    info["schema_version"] = [1, 0]
    for k in ("camera", "scene"):
        info.pop(k)
        info["config"].pop(k)
    (root / INFO_PATH).write_text(json.dumps(info))
    cfg_json = json.loads((root / CONFIG_PATH).read_text())
    for k in ("camera", "scene"):
        cfg_json["identity"].pop(k)
    (root / CONFIG_PATH).write_text(json.dumps(cfg_json))
    assert not render_settings(info).recorded
    check_dataset(root, progress=False)
    s = dataset_info(root)
    assert s["camera"] is None
    markers = {p: p.stat().st_mtime_ns for p in (root / "shards").glob("*/*.done.json")}
    _gen(root, images=False)  # same config: every shard is kept, none rebuilt
    assert {p: p.stat().st_mtime_ns for p in markers} == markers
    assert json.loads((root / INFO_PATH).read_text())["schema_version"] == [1, 1]
    assert "not recorded" in format_info({**s, "images": True})


def test_another_camera_is_another_dataset(tmp_path):
    from dan.render import CameraSpec

    cam = CameraSpec(width=40, image_height=20)
    root = tmp_path / "small-cam"
    generate(GenConfig(envs=1, val=1, test=1, traj_per_env=1, out=root, workers=1, camera=cam))
    ds = DatasetReader(root)
    assert ds.shard("train", 0)["BC/data/image"].shape[1:] == (20, 40, 3)
    check_dataset(root, progress=False)
    with pytest.raises(DanError, match="differs in: camera"):
        generate(GenConfig(envs=1, val=1, test=1, traj_per_env=1, out=root, workers=1))
