"""Run directories, summaries and env calls from elsewhere: one line `danctl: error: ...`, exit 2,
nothing written, nothing read through a link, no FIFO waited on, sizes bounded before building;
plus the wrong answers that were (a summary counted twice). The fuzz at the end damages run
directories and summary.json files at random and asserts that promise for each."""

from __future__ import annotations

import json
import os
import shutil
import string
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given
from hypothesis import strategies as st

from dan.errors import DanError
from dan.eval.evaluate import EvalConfig, evaluate
from dan.eval.runs import open_run
from dan.eval.table import find_summaries, results_table, to_markdown
from tests.conftest import fuzz_settings, one_error_line


@pytest.fixture(scope="module")
def summary(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("ev") / "ref"
    evaluate(EvalConfig(policy="stay", task="B", envs=2, out=out))
    return json.loads((out / "summary.json").read_text())


def _copy_run(b4_run: Path, dst: Path) -> Path:
    shutil.copytree(b4_run, dst, ignore=shutil.ignore_patterns("eval_*"))
    return dst


# --- links and FIFOs inside a run directory ---------------------------------------------------
@pytest.mark.parametrize("name", ["config.json", "best.pt"])
def test_a_linked_run_file_is_refused_not_followed(b4_run, tmp_path, danctl, name):
    run = _copy_run(b4_run, tmp_path / "run")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    os.replace(run / name, elsewhere / name)
    (run / name).symlink_to(elsewhere / name)
    code, _, err = danctl("eval", "--run", run, "--envs", "1", "--out", tmp_path / "ev")
    assert code == 2 and "symbolic link" in one_error_line(err)
    assert not (tmp_path / "ev").exists()


def test_a_fifo_as_config_is_refused_at_once(b4_run, tmp_path, danctl):
    run = _copy_run(b4_run, tmp_path / "run")
    (run / "config.json").unlink()
    os.mkfifo(run / "config.json")
    code, _, err = danctl("eval", "--run", run, "--envs", "1", "--out", tmp_path / "ev")   # would block forever
    assert code == 2 and "FIFO" in one_error_line(err)


def test_eval_run_given_a_file_says_so(b4_run, tmp_path, danctl):
    code, _, err = danctl("eval", "--run", b4_run / "config.json", "--envs", "1", "--out", tmp_path / "ev")
    assert code == 2 and "is a file, not a run directory" in one_error_line(err)


# --- crafted config.json / best.pt ------------------------------------------------------------
def _edit_config(run: Path, edit) -> None:
    doc = json.loads((run / "config.json").read_text())
    edit(doc)
    (run / "config.json").write_text(json.dumps(doc))


@pytest.mark.parametrize("edit,needle", [
    (lambda d: d.update(spec="B4"), "no architecture spec"),
    (lambda d: d.update(spec=[1]), "no architecture spec"),
    (lambda d: d.update(spec=None), "no architecture spec"),
    (lambda d: d.update(config="x"), "config is not a table"),
    (lambda d: d.update(scale=7), "scale is not a table"),
    (lambda d: d["camera"].update(width="80"), "malformed camera"),
    (lambda d: d["camera"].update(width=10**9, image_height=10**9), "malformed camera"),
    (lambda d: d["spec"].update(horizon=10**12), "horizon must be an integer in 1..10000"),
    (lambda d: d["spec"].update(horizon=2**32 + 1), "horizon must be an integer in 1..10000"),
    (lambda d: d["spec"].update(id="../../../../elsewhere/x"), "arch id must be"),
])
def test_crafted_config_values_are_one_line_before_building(b4_run, tmp_path, danctl, edit, needle):
    run = _copy_run(b4_run, tmp_path / "run")
    _edit_config(run, edit)
    code, _, err = danctl("eval", "--run", run, "--envs", "1", "--out", tmp_path / "ev")
    assert code == 2 and needle in one_error_line(err)
    assert not (tmp_path / "ev").exists()


def _resave_best(run: Path, change) -> None:
    import torch
    ck = torch.load(run / "best.pt", weights_only=True)
    change(ck)
    torch.save(ck, run / "best.pt")


@pytest.mark.parametrize("change,needle", [
    (lambda ck: ck.update(junk=__import__("torch").zeros(8)), "unknown entries"),
    (lambda ck: ck.update(version=True), "version True"),
    (lambda ck: ck["model"].update({k: v.to_sparse() for k, v in list(ck["model"].items())[:1]}), "sparse"),
])
def test_a_best_pt_with_more_than_danctl_writes_is_refused(b4_run, tmp_path, danctl, change, needle):
    run = _copy_run(b4_run, tmp_path / "run")
    _resave_best(run, change)
    code, _, err = danctl("eval", "--run", run, "--envs", "1", "--out", tmp_path / "ev")
    assert code == 2 and needle in one_error_line(err)


def test_a_deflated_best_pt_that_unpacks_to_far_more_than_the_model_is_refused(b4_run, tmp_path):
    import zipfile

    import torch
    run = _copy_run(b4_run, tmp_path / "run")
    ck = torch.load(run / "best.pt", weights_only=True)
    raw = tmp_path / "raw.pt"
    torch.save({**ck, "stage": "final"}, raw)
    # repack every member deflated, with 128 MiB of zeros added: a small file, a big unpack
    with zipfile.ZipFile(raw) as src, zipfile.ZipFile(run / "best.pt", "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info.filename))
        prefix = src.infolist()[0].filename.split("/")[0]
        dst.writestr(f"{prefix}/data/zeros", bytes(128 << 20))
    assert (run / "best.pt").stat().st_size < 4 << 20
    with pytest.raises(DanError, match="unpacks to"):
        from dan.eval.runs import load_policy
        load_policy(open_run(run))


# --- table ----------------------------------------------------------------------------------
def test_one_summary_given_twice_counts_once(tmp_path, summary):
    ev = tmp_path / "run" / "eval_test500"
    ev.mkdir(parents=True)
    (ev / "summary.json").write_text(json.dumps(summary))
    assert len(find_summaries([tmp_path / "run", ev / "summary.json", ev])) == 1
    assert results_table([tmp_path / "run", ev / "summary.json"])[0]["seeds"] == 1


def test_a_pipe_or_newline_in_a_field_stays_in_its_cell(tmp_path, summary):
    s = json.loads(json.dumps(summary))
    s["row"]["architecture"] = "a|b\nc"
    (tmp_path / "summary.json").write_text(json.dumps(s))
    lines = to_markdown(results_table([tmp_path / "summary.json"])).splitlines()
    assert lines[2].count("|") - lines[2].count("\\|") == lines[0].count("|") and "a\\|b c" in lines[2]


def _damaged_summaries(s: dict) -> list[tuple[str, object]]:
    def w(f):
        d = json.loads(json.dumps(s))
        f(d)
        return d
    deep: object = 1
    for _ in range(100_000):
        deep = [deep]
    return [
        ("non-numeric value", w(lambda d: d["success_rate"].update(value="0.5"))),
        ("missing metric", w(lambda d: d.pop("mean_steps"))),
        ("null metric", w(lambda d: d.update(mean_steps=None))),
        ("short ci95", w(lambda d: d["success_rate"].update(ci95=[0.1]))),
        ("ci95 strings", w(lambda d: d["success_rate"].update(ci95=["a", "b"]))),
        ("scale {}", w(lambda d: d.update(scale={}))),
        ("scale null", w(lambda d: d.update(scale=None))),
        ("row list", w(lambda d: d.update(row=[1]))),
        ("seed string", w(lambda d: d["row"].update(seed="0"))),
        ("seed float", w(lambda d: d["row"].update(seed=0.5))),
        ("id number", w(lambda d: d["row"].update(id=4))),
        ("split null", w(lambda d: d.update(split=None))),
        ("not a dict", [1, 2]),
        ("deep nesting", deep),
    ]


def test_malformed_summaries_are_one_line(tmp_path, summary, danctl):
    ok = tmp_path / "ok"
    ok.mkdir()
    (ok / "summary.json").write_text(json.dumps(summary))
    for name, doc in _damaged_summaries(summary):
        d = tmp_path / name.replace(" ", "_")
        d.mkdir()
        (d / "summary.json").write_text(json.dumps(doc) if name != "deep nesting" else "[" * 100_000 + "]" * 100_000)
        code, out, err = danctl("table", ok, d)
        assert code == 2 and "summary" in one_error_line(err), name
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    (mixed / "summary.json").write_text(json.dumps({**summary, "row": {**summary["row"], "seed": None}}))
    code, out, err = danctl("table", ok, mixed)    # None and int seeds sort together
    assert code == 0, err


# --- show curves ----------------------------------------------------------------------------
@pytest.mark.parametrize("damage", ["non-utf8", "huge field", "extreme floats"])
def test_show_curves_on_damaged_metrics(b4_run, tmp_path, danctl, damage):
    run = _copy_run(b4_run, tmp_path / "run")
    m = run / "metrics.csv"
    text = m.read_text()
    head, first = text.splitlines()[:2]
    if damage == "non-utf8":
        m.write_bytes(text.encode() + b"\xff\xfe\n")
    elif damage == "huge field":
        m.write_text(head + "\n" + first.replace(first.split(",")[0], "s" * (128 << 10), 1) + "\n")
    else:
        cols = head.split(",")
        rows = []
        for i, v in enumerate(("5e-324", "1.7e308", "1e-300", "1e300")):
            r = dict(zip(cols, first.split(",")))
            r.update({"epoch": str(i + 1), "val/loss": v, "train/loss": v})
            rows.append(",".join(r[c] for c in cols))
        m.write_text("\n".join([head, *rows]) + "\n")
    code, _, err = danctl("show", "curves", run, "-o", tmp_path / "c.png")
    if damage == "extreme floats":
        assert code == 0 and (tmp_path / "c.png").is_file(), err
    else:
        assert code == 2 and one_error_line(err) and not (tmp_path / "c.png").exists()


# --- env ------------------------------------------------------------------------------------
@pytest.mark.parametrize("options", [{"index": "3"}, {"index": 2.5}, {"index": True}, {"index": 0, "epsiode": 1},
                                     [1], {"episode": 1}])
def test_env_reset_refuses_what_it_would_misread(options):
    from dan.eval.env import MazeEnv
    env = MazeEnv(task="A", split="test500")
    with pytest.raises(DanError):
        env.reset(options=options)


@pytest.mark.parametrize("action", [1.5, "0", True])
def test_env_step_refuses_a_non_integer_action(action):
    from dan.eval.env import MazeEnv
    env = MazeEnv(task="A", split="test500")
    env.reset(options={"index": 0, "episode": 0})
    with pytest.raises(DanError):
        env.step(action)
    env.step(np.int64(1))                           # numpy integers are integers


# --- eval's temporary output ---------------------------------------------------------------
def test_an_abandoned_temporary_output_is_removed_by_the_next_eval(tmp_path):
    out = tmp_path / "ev"
    stale = tmp_path / ".ev.tmp-dead"
    stale.mkdir()
    (stale / ".lock").write_text("")                # its process is gone: nobody holds the lock
    (stale / "episodes.csv").write_text("partial")
    evaluate(EvalConfig(policy="stay", task="A", envs=1, out=out))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ev"]
    assert ".lock" not in [p.name for p in out.iterdir()]


# --- the fuzz -------------------------------------------------------------------------------
RUN_FILES = ("config.json", "best.pt", "metrics.csv")


def _mutate_bytes(data: bytes, draw) -> bytes:
    how = draw(st.sampled_from(["truncate", "flip", "insert", "empty", "garbage"]))
    if how == "truncate":
        return data[:draw(st.integers(0, max(0, len(data) - 1)))]
    if how == "flip":
        i = draw(st.integers(0, max(0, len(data) - 1)))
        return data[:i] + bytes([data[i] ^ draw(st.integers(1, 255))]) + data[i + 1:] if data else b"\x00"
    if how == "insert":
        i = draw(st.integers(0, len(data)))
        return data[:i] + draw(st.binary(min_size=1, max_size=64)) + data[i:]
    if how == "empty":
        return b""
    return draw(st.binary(max_size=256))


JSON = st.recursive(st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=False)
                    | st.text(string.printable, max_size=20),
                    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(string.ascii_letters, max_size=8), c,
                                                                         max_size=4), max_leaves=12)


@st.composite
def damaged_run(draw):
    """A list of edits to a copy of a good run directory."""
    edits = []
    for _ in range(draw(st.integers(1, 3))):
        name = draw(st.sampled_from(RUN_FILES))
        kind = draw(st.sampled_from(["bytes", "json_field", "link", "fifo", "remove", "dir"]))
        if kind == "bytes":
            edits.append((name, kind, lambda data, d=draw: _mutate_bytes(data, d)))
        elif kind == "json_field":
            key = draw(st.sampled_from(["spec", "config", "scale", "camera", "scene", "data", "format"]))
            sub = draw(st.sampled_from([None, "id", "horizon", "task", "width", "image_height", "unstructured"]))
            edits.append(("config.json", kind, (key, sub, draw(JSON))))
        else:
            edits.append((name, kind, None))
    return edits


def _apply(run: Path, edits, outside: Path) -> None:
    for name, kind, arg in edits:
        p = run / name
        if kind == "bytes" and p.is_file() and not p.is_symlink():
            p.write_bytes(arg(p.read_bytes()))
        elif kind == "json_field" and p.is_file() and not p.is_symlink():
            try:
                doc = json.loads(p.read_text())
            except ValueError:
                continue
            key, sub, value = arg
            if sub is not None and isinstance(doc, dict) and isinstance(doc.get(key), dict):
                doc[key][sub] = value
            elif isinstance(doc, dict):
                doc[key] = value
            p.write_text(json.dumps(doc))
        elif kind in ("link", "fifo", "remove", "dir"):
            if p.is_symlink() or p.is_file() or p.exists() and not p.is_dir():
                if kind == "link":
                    target = outside / name
                    if not target.exists() and p.is_file() and not p.is_symlink():   # not a FIFO an earlier edit made
                        shutil.copyfile(p, target)
                p.unlink()
            elif p.is_dir():
                shutil.rmtree(p)
            if kind == "link":
                p.symlink_to(outside / name if (outside / name).exists() else outside / "missing")
            elif kind == "fifo":
                os.mkfifo(p)
            elif kind == "dir":
                p.mkdir()


@fuzz_settings(25, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(edits=damaged_run())
def test_fuzz_damaged_run_directories_keep_the_promise(b4_run, tmp_path_factory, edits):
    """eval --run and show curves on a damaged copy: success, or one line and exit 2 with
    nothing written; never a traceback, a hang on a FIFO, or a read through a link."""
    import sys

    from dan.cli.main import main

    root = tmp_path_factory.mktemp("fz")
    run, outside = root / "run", root / "outside"
    outside.mkdir()
    _copy_run(b4_run, run)
    _apply(run, edits, outside)
    linked = {e[0] for e in edits if e[1] == "link"}
    for argv, out in ((["eval", "--run", str(run), "--envs", "1", "--out", str(root / "ev")], root / "ev"),
                      (["show", "curves", str(run), "-o", str(root / "c.png")], root / "c.png")):
        code = _run_main(main, argv, sys)
        assert code in (0, 2), (argv, edits, code)
        if code == 2:
            assert not out.exists()
        if code == 0 and argv[0] == "eval":
            assert not linked & {"config.json", "best.pt"}, "a linked file was read"
            shutil.rmtree(out)
    assert sorted(p.name for p in root.iterdir() if p.name not in ("ev", "c.png")) == ["outside", "run"]


def _run_main(main, argv, sys) -> int:
    import io
    from contextlib import redirect_stderr, redirect_stdout
    old = sys.argv
    err = io.StringIO()
    sys.argv = ["danctl", *argv]
    try:
        with redirect_stderr(err), redirect_stdout(io.StringIO()):
            main()
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    finally:
        sys.argv = old
    if code == 2:
        one_error_line(err.getvalue())
    return code


@fuzz_settings(60, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_damaged_summaries_keep_the_promise(summary, tmp_path_factory, data):
    """danctl table on a damaged summary.json beside a good one: a table, or one line and exit 2."""
    import sys

    from dan.cli.main import main

    root = tmp_path_factory.mktemp("fzs")
    (root / "ok").mkdir()
    (root / "ok" / "summary.json").write_text(json.dumps(summary))
    (root / "bad").mkdir()
    if data.draw(st.booleans()):
        doc = json.loads(json.dumps(summary))
        path = data.draw(st.sampled_from([("row",), ("scale",), ("split",), ("success_rate",), ("success_rate", "value"),
                                          ("success_rate", "ci95"), ("mean_steps", "value"), ("row", "seed"),
                                          ("row", "id"), ("scale", "eval_envs")]))
        target = doc
        for k in path[:-1]:
            target = target[k]
        target[path[-1]] = data.draw(JSON)
        raw = json.dumps(doc).encode()
    else:
        raw = _mutate_bytes(json.dumps(summary).encode(), data.draw)
    (root / "bad" / "summary.json").write_bytes(raw)
    code = _run_main(main, ["table", str(root / "ok"), str(root / "bad"), "--csv", str(root / "t.csv")], sys)
    assert code in (0, 2)
    assert (root / "t.csv").exists() == (code == 0)
