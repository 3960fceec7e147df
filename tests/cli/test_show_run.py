"""`danctl show run DIR -o model.png` (dan/cli/show_run.py) on a real (tiny) trained B4 run."""

from __future__ import annotations

import cv2

from tests.conftest import one_error_line


def test_show_run_draws_the_models(b4_run, tmp_path, danctl):
    out = tmp_path / "model.png"
    code, stdout, err = danctl("show", "run", b4_run, "-o", out, "--index", "1")
    assert code == 0, err
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 500 and img.shape[1] > 1000
    assert stdout.strip() == f"wrote {out}: B4 on test500[1] episode 0, {img.shape[1]} x {img.shape[0]} pixels"


def test_bad_input_is_one_line_and_writes_nothing(b4_run, tmp_path, danctl):
    for args, needle in (([tmp_path / "nope"], "does not exist"), ([b4_run, "--index", "500"], "out of range"),
                         ([b4_run, "--episode", "-1"], "non-negative")):
        code, _, err = danctl("show", "run", *args, "-o", tmp_path / "m.png")
        assert code == 2 and needle in one_error_line(err), err
    assert not (tmp_path / "m.png").exists()
