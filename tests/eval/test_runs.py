"""Training runs under eval: a real (tiny) trained B4 row (``b4_run``, tests/conftest.py) evaluates
deterministically, and a bad run directory is a one-line DanError. (`danctl eval --run` and
`danctl show run` on it: tests/cli/test_eval.py, tests/cli/test_show_run.py.)"""

from __future__ import annotations

import json
import shutil

import cv2

import pytest

from dan.errors import DanError
from dan.eval.evaluate import EvalConfig, evaluate
from dan.eval.runs import open_run, table_row


def test_trained_row_evaluates_deterministically(b4_run, tmp_path):
    a = evaluate(EvalConfig(run=b4_run, envs=3, episodes_per_env=2, out=tmp_path / "a"))
    b = evaluate(EvalConfig(run=b4_run, envs=3, episodes_per_env=2, batch=1, out=tmp_path / "b"))
    assert a.rows == b.rows and len(a.rows) == 6
    row = a.summary["row"]
    assert (row["id"], row["task"], row["regime"], row["reference"]) == ("B4", "B", "e2e", False)
    assert "envs" in row["train_scale"]


def test_the_training_column_says_the_epochs_the_metrics_hold_where_no_cap_is_recorded(b4_run, tmp_path):
    run = tmp_path / "B4__e2e__s0"
    shutil.copytree(b4_run, run)
    assert "≤ 1 epochs of 2 batches" in table_row(open_run(run))["train_scale"]
    record = json.loads((run / "config.json").read_text())
    record["config"]["max_epochs"] = None
    (run / "config.json").write_text(json.dumps(record))
    assert table_row(open_run(run))["train_scale"].endswith(", 1 epochs of 2 batches")
    lines = (run / "metrics.csv").read_text().splitlines()
    (run / "metrics.csv").write_text("\n".join(lines + [lines[-1].replace(",improved,", ",stop,").replace(",wait,", ",stop,")
                                                         .replace(",1,", ",7,", 1)]) + "\n")
    assert table_row(open_run(run))["train_scale"].endswith(", to early stop, epochs of 2 batches")




def bad_runs(b4_run, tmp_path) -> list[tuple]:
    """(run directory, the refusal's words) for each way a run directory can be unusable."""
    no_model = tmp_path / "no_model"
    shutil.copytree(b4_run, no_model)
    (no_model / "best.pt").unlink()
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    damaged = tmp_path / "damaged"
    shutil.copytree(b4_run, damaged)
    (damaged / "config.json").write_text(json.dumps({"nothing": 1}))
    return [(tmp_path / "nope", "does not exist"), (foreign, "not a training run"), (damaged, "damaged"),
            (no_model, "no trained model")]


def test_bad_runs(b4_run, tmp_path):
    for path, needle in bad_runs(b4_run, tmp_path):
        with pytest.raises(DanError, match=needle):
            open_run(path)
    with pytest.raises(DanError, match="B4 is a Task B row.*cannot run Task A"):
        open_run(b4_run, "A")


SMALL_CAMERA = dict(width=48, image_height=24, fovy_deg=80.0)


@pytest.fixture(scope="session")
def small_camera_run(tmp_path_factory):
    """C3 trained briefly on a dataset rendered with a non-default 48 x 24 camera."""
    from dan.datasets import GenConfig, generate
    from dan.render.settings import CameraSpec
    from dan.training.config import TrainConfig
    from dan.training.train import train
    root = tmp_path_factory.mktemp("cam")
    generate(GenConfig(envs=1, val=1, test=1, traj_per_env=2, out=root / "ds", images=True, workers=1,
                       camera=CameraSpec(**SMALL_CAMERA)))
    out = root / "C3__independent__s0"
    train(TrainConfig(arch="C3", regime="independent", data=root / "ds", out=out, max_epochs=1, epoch_batches=1,
                      val_envs=1, ind_batch_size=32, progress=False, vision_dir=root / "vision"))
    return out


def test_a_run_evaluates_with_its_datasets_camera(small_camera_run, tmp_path):
    """The camera recorded in the dataset's manifest reaches the run, sizes its vision input, and
    is what eval renders with (the default 80 x 40 camera would not fit the trained CNN)."""
    from dan.eval.runs import load_policy
    from dan.render.settings import CameraSpec
    info = open_run(small_camera_run)
    assert info.camera == CameraSpec(**SMALL_CAMERA)
    assert json.loads((small_camera_run / "config.json").read_text())["camera"]["width"] == 48
    assert load_policy(info).models["vision"].image_shape == (24, 48, 3)
    res = evaluate(EvalConfig(run=small_camera_run, envs=1, video=1, max_steps=6, out=tmp_path / "ev"))
    assert res.summary["frames_rendered"] > 0
    assert json.loads((tmp_path / "ev" / "config.json").read_text())["camera"]["image_height"] == 24
    assert cv2.imread(str(tmp_path / "ev" / "videos" / "env000_ep0.png")) is not None


def test_a_run_without_a_recorded_camera_takes_the_default_and_reads_no_dataset(small_camera_run, tmp_path):
    """Runs written before train recorded the camera have the default one (all datasets before
    schema v1.1 used it): eval reads the run alone, never its dataset's manifest."""
    from dan.render.settings import CameraSpec
    old = tmp_path / "old"
    shutil.copytree(small_camera_run, old)
    rec = json.loads((old / "config.json").read_text())
    rec.pop("camera"), rec.pop("scene")
    (old / "config.json").write_text(json.dumps(rec))
    assert open_run(old).camera == CameraSpec()
