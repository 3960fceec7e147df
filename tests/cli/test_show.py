import subprocess
import sys

import cv2
import pytest

from dan.cli.common import parse_state
from dan.errors import DanError


def run(*args):
    return subprocess.run([sys.executable, "-m", "dan.cli.main", *args], capture_output=True, text=True)


def test_show_env_writes_picture(tmp_path):
    out = tmp_path / "env.png"
    r = run("show", "env", "--split", "test500", "--index", "7", "-o", str(out),
            "--trajectory", "1,1,E 2,1,E 2,1,N")
    assert r.returncode == 0, r.stderr
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] == 19 * 36 and img.shape[1] > img.shape[0]
    assert len(set(map(tuple, img.reshape(-1, 3)[::97]))) > 8  # walls, floor, goal, furniture colours


@pytest.mark.parametrize("args,needle", [
    (["--split", "nope"], "'nope' is not one of"),
    (["--index", "500"], "out of range"),
    (["--index", "-2"], "out of range"),
    (["--belief", "some"], "'some' is not one of 'episode'"),
    (["--episode", "-1"], "non-negative"),
    (["--trajectory", "1,1"], "x,y,theta"),
])
def test_show_env_bad_input(tmp_path, args, needle):
    out = tmp_path / "env.png"
    r = run("show", "env", "-o", str(out), *args)
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr
    assert r.stderr.count("\n") == 1 and not out.exists()


def test_show_env_unwritable(tmp_path):
    r = run("show", "env", "-o", str(tmp_path / "missing" / "env.png"))
    assert r.returncode == 2 and "does not exist" in r.stderr and "Traceback" not in r.stderr


def test_parse_state():
    assert parse_state("3,4,N") == (3, 4, 1) and parse_state("3, 4, 2") == (3, 4, 2)
    for bad in ("3,4", "a,b,E", "1,1,Q", "1,1,7"):
        with pytest.raises(DanError):
            parse_state(bad)


def test_help():
    r = run("--help")
    assert r.returncode == 0 and "show" in r.stdout
