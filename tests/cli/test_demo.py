import subprocess
import sys

import cv2
import pytest


def run(*args):
    return subprocess.run([sys.executable, "-m", "dan.cli.main", "demo", *args], capture_output=True, text=True)


@pytest.mark.parametrize("name,needles", [
    ("puddle-mdp", ["horizon 4, true model: ADG", "trained on the optimal path: ABCFIHG", "right from A"]),
    ("puddle-pomdp", ["filter + ML planner, true model: right down", "learned failure probability of right: 0.8"]),
])
def test_demo_prints_claims_and_plots(tmp_path, name, needles):
    out = tmp_path / "p.png"
    r = run(name, "--plot", str(out))
    assert r.returncode == 0, r.stderr
    for n in needles:
        assert n in r.stdout
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 200


@pytest.mark.parametrize("args,needle", [
    (["--plot", "{tmp}/p.gif"], "unsupported image extension"),
    (["--plot", "{tmp}/nodir/p.png"], "does not exist"),
    (["--seed", "-1"], "seed must be"),
])
def test_demo_bad_input(tmp_path, args, needle):
    r = run("puddle-mdp", *[a.format(tmp=tmp_path) for a in args])
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr
    assert r.stderr.count("\n") == 1 and list(tmp_path.iterdir()) == []
