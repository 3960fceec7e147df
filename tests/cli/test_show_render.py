"""``danctl show view`` / ``danctl show views``: end to end at toy size, and bad input."""

from __future__ import annotations

import subprocess
import sys

import cv2
import pytest


def run(*args, env=None):
    return subprocess.run([sys.executable, "-m", "dan.cli.main", "show", *args], capture_output=True, text=True,
                          env=env)


def test_view_writes_the_camera_image(tmp_path):
    out = tmp_path / "view.png"
    r = run("view", "--split", "test500", "--index", "0", "--state", "10,15,E", "--zoom", "1", "-o", str(out))
    assert r.returncode == 0, r.stderr
    img = cv2.imread(str(out))
    assert img.shape == (40, 80, 3) and img.std() > 3


def test_views_writes_a_contact_sheet(tmp_path):
    out = tmp_path / "sheet.png"
    r = run("views", "--index", "6", "--start", "17,6,S", "--steps", "4", "-o", str(out))
    assert r.returncode == 0, r.stderr
    img = cv2.imread(str(out))
    assert img.shape[0] >= 380 and img.shape[1] > 380 + 2 * 160
    assert "4 views" in r.stdout


@pytest.mark.parametrize("args,needle", [
    (["view", "--state", "0,0,E"], "inside a wall"),
    (["view", "--state", "40,3,N"], "outside"),
    (["view", "--state", "3,3"], "x,y,theta"),
    (["view", "--state", "10,15,E", "--split", "nope"], "'nope' is not one of"),
    (["view", "--state", "10,15,E", "--index", "500"], "out of range"),
    (["views", "--states", "10,15,E 0,0,N"], "inside a wall"),
    (["views", "--steps", "0"], "steps"),
])
def test_bad_input_is_one_line_exit_2(tmp_path, args, needle):
    out = tmp_path / "x.png"
    r = run(*args, "-o", str(out))
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.count("\n") == 1 and not out.exists()
