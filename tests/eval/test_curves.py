"""Training curves (dan/eval/curves.py, `danctl show curves`): the picture follows the numbers;
bad run directories are one line."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from dan.errors import DanError
from dan.eval.curves import COLORS, Curve, draw_curves, read_curve
from tests.conftest import one_error_line


def _curve(val, stages=None, label="X"):
    n = len(val)
    stages = stages or ["full"] * n
    return Curve(label, tuple(stages), tuple(range(1, n + 1)), tuple(v * 1.1 for v in val), tuple(val),
                 tuple(["improved"] * n))


def _val_rows(img, x):
    """Rows where column x has the first run's validation colour."""
    col = img[:, x].astype(int)
    return np.nonzero(np.abs(col - np.array(COLORS[0])).sum(1) < 40)[0]


def test_the_validation_line_falls_where_the_loss_falls():
    img = draw_curves([_curve([0.8, 0.4, 0.2, 0.1])], width=400, height=300)
    L, R, n = 78, 40 + 8 * 1, 4     # the right margin holds the legend ("X")
    xs = [int(round(L + (400 - L - R) * (i + 0.5) / n)) for i in range(n)]
    ys = [float(np.median(_val_rows(img, x))) for x in xs]
    assert all(len(_val_rows(img, x)) for x in xs)
    assert ys[0] < ys[1] < ys[2] < ys[3]  # lower loss lower in the picture
    # log scale: equal ratios give equal steps
    assert abs((ys[1] - ys[0]) - (ys[3] - ys[2])) <= 3


def test_a_non_finite_loss_leaves_a_gap_and_no_losses_is_an_error():
    img = draw_curves([_curve([0.5, math.nan, math.nan, math.nan, 0.3, 0.2])], width=400, height=300)
    x_gap = int(round(78 + (400 - 78 - 48) * 2.5 / 6))
    assert len(_val_rows(img, x_gap)) == 0
    with pytest.raises(DanError, match="no finite losses"):
        draw_curves([_curve([math.nan])])


def test_show_curves_draws_a_trained_run_and_refuses_what_is_not_one(b4_run, tmp_path, danctl):
    out = tmp_path / "curves.png"
    code, stdout, err = danctl("show", "curves", b4_run, "-o", out, "--title", "B4 toy")
    assert code == 0, err
    img = cv2.imread(str(out))
    assert img is not None and img.shape == (540, 960, 3)
    c = read_curve(b4_run)
    assert set(c.stage) == {"observed", "certain", "subsets"} and stdout.strip() == f"wrote {out}: 1 run(s), {len(c.val)} epochs"
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "metrics.csv").write_text("stage,epoch\nfull,1\n")
    for run, needle in ((tmp_path / "nope", "no metrics.csv"), (tmp_path / "bad", "missing column")):
        code, _, err = danctl("show", "curves", run, "-o", tmp_path / "c.png")
        assert code == 2 and needle in one_error_line(err), err
    assert not (tmp_path / "c.png").exists()


def test_select_s_closed_loop_success_is_drawn_on_its_own_scale(tmp_path):
    run = tmp_path / "run"
    (run / "select_val").mkdir(parents=True)
    (run / "metrics.csv").write_text("stage,epoch,train/loss,val/loss,event\n"
                                     + "".join(f"full,{e},0.5,0.4,wait\n" for e in (1, 2, 3, 4)))
    (run / "select_val" / "candidates.csv").write_text(
        "checkpoint,stage,epoch,success_rate\nsnapshots/full-0002.pt,full,2,0.0\nsnapshots/full-0004.pt,full,4,1.0\n")
    (run / "select_val" / "selection.json").write_text('{"chosen": {"stage": "full", "epoch": 4}}')
    c = read_curve(run)
    assert c.success[1] == 0.0 and c.success[3] == 1.0 and math.isnan(c.success[0]) and c.chosen == 3
    img = draw_curves([c], width=400, height=300)
    L, R, T, B, n = 78, 40 + 8 * len(c.label), 44, 56, 4
    xs = [int(round(L + (400 - L - R) * (i + 0.5) / n)) for i in range(n)]
    assert 300 - B in _val_rows(img, xs[1]) or 300 - B - 1 in _val_rows(img, xs[1])   # 0 % at the bottom
    assert T in _val_rows(img, xs[3]) or T + 1 in _val_rows(img, xs[3])                 # 100 % at the top
    plain = draw_curves([dataclasses.replace(c, success=(), chosen=None)], width=400, height=300)
    assert T not in _val_rows(plain, xs[3]) and T + 1 not in _val_rows(plain, xs[3])
    (run / "select_val" / "candidates.csv").write_text("stage,epoch\nfull,x\n")
    with pytest.raises(DanError, match="candidates.csv is damaged"):
        read_curve(run)
