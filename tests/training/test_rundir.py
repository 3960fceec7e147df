"""Run directories: creation, refusal of foreign --out, resume identity, metrics rewrite."""

from __future__ import annotations

import json

import pytest

from dan.errors import DanError
from dan.training.rundir import CONFIG, LAST, RunDir, dataset_fingerprint, read_metrics

IDENT = {"spec": {"id": "B4"}, "config": {"seed": 0}, "data": "abc"}


def _start(path, ident=IDENT, resume=False):
    rd = RunDir(path, ident, resume=resume)
    rd.start({"device": "cpu", "package_version": "0.1.0"})
    return rd


def test_fresh_run_writes_config_log_and_metrics(tmp_path):
    rd = _start(tmp_path / "run")
    rd.info("hello")
    rd.write_metrics([{"stage": "s1", "epoch": 1, "val/loss": 0.25, "lr": 1e-3, "extra": 1}])
    rd.close()
    doc = json.loads((tmp_path / "run" / CONFIG).read_text())
    assert doc["identity"] == IDENT and doc["device"] == "cpu" and doc["format"] == "danctl-run"
    rows = read_metrics(tmp_path / "run")
    assert rows[0]["stage"] == "s1" and float(rows[0]["val/loss"]) == 0.25 and rows[0]["train/loss"] == ""
    assert "hello" in (tmp_path / "run" / "train.log").read_text()


def _files(out):
    """Every file under ``out`` (TensorBoard's tb/ too, where it is installed), or the file itself."""
    if not out.is_dir():
        return out.read_bytes()
    return {str(p.relative_to(out)): p.read_bytes() for p in out.rglob("*") if p.is_file()}


@pytest.mark.parametrize("case", ["other_run", "same_run", "not_a_run", "a_file", "damaged"])
def test_out_that_holds_something_else_is_refused_and_untouched(tmp_path, case):
    out = tmp_path / "run"
    if case in ("other_run", "same_run"):
        _start(out, IDENT if case == "same_run" else {**IDENT, "config": {"seed": 1}}).close()
    elif case == "not_a_run":
        out.mkdir()
        (out / "notes.txt").write_text("mine")
    elif case == "damaged":
        out.mkdir()
        (out / CONFIG).write_text("{")
    else:
        out.write_text("x")
    before = _files(out)
    msg = {"other_run": "holds another run .*config.seed: 1 there, 0 now", "same_run": "pass --resume",
           "not_a_run": "not empty and holds no run", "a_file": "is a file", "damaged": "damaged"}[case]
    with pytest.raises(DanError, match=msg) as e:
        RunDir(out, IDENT, resume=False)
    assert "\n" not in str(e.value)
    assert _files(out) == before


def test_resume_needs_the_same_identity_and_a_checkpoint(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(DanError, match="holds no run"):
        RunDir(out, IDENT, resume=True)
    assert not out.exists()
    _start(out).close()
    RunDir(out, IDENT, resume=True)   # stopped before its first checkpoint: it starts again (train sees no last.pt)
    (out / LAST).write_bytes(b"")
    with pytest.raises(DanError, match="another configuration .*data"):
        RunDir(out, {**IDENT, "data": "def"}, resume=True)
    rd = _start(out, resume=True)  # same identity: opens, keeps config.json
    rd.close()
    assert json.loads((out / CONFIG).read_text())["identity"] == IDENT


def test_a_resume_under_another_epoch_cap_records_the_cap_in_force(tmp_path):
    # a run started uncapped and resumed with --max-epochs 30 was bounded by 30: config.json says so
    out = tmp_path / "run"
    rd = RunDir(out, IDENT, resume=False)
    rd.start({"config": {"seed": 0, "max_epochs": None}, "device": "cpu"})
    rd.close()
    (out / LAST).write_bytes(b"")
    for cap in (30, 30, None):
        rd = RunDir(out, IDENT, resume=True)
        rd.start({"config": {"seed": 0, "max_epochs": cap}, "device": "cpu"})
        rd.close()
        doc = json.loads((out / CONFIG).read_text())
        assert doc["config"] == {"seed": 0, "max_epochs": cap} and doc["identity"] == IDENT


def test_empty_out_directory_is_accepted(tmp_path):
    (tmp_path / "run").mkdir()
    _start(tmp_path / "run").close()


def test_dataset_fingerprint(tmp_path):
    info = tmp_path / "meta" / "info.json"
    info.parent.mkdir()
    info.write_text(json.dumps({"shards": {"a": "c0ffee"}, "stats": {"wall_s_last_run": 648.2}}))
    a = dataset_fingerprint(tmp_path)
    info.write_text(json.dumps({"stats": {"wall_s_last_run": 0.1}, "shards": {"a": "c0ffee"}}))
    assert dataset_fingerprint(tmp_path) == a and len(a) == 64, "the stats and the key order do not enter"
    info.write_text(json.dumps({"shards": {"a": "c0ffef"}, "stats": {"wall_s_last_run": 648.2}}))
    assert dataset_fingerprint(tmp_path) != a
    info.write_text("[1, 2]")
    with pytest.raises(DanError, match="damaged"):
        dataset_fingerprint(tmp_path)
    with pytest.raises(DanError, match="not a finished danctl dataset"):
        dataset_fingerprint(tmp_path / "nope")
