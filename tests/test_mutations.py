"""Smoke test of benchmarks/mutations.py (the full mutation check is a benchmark script)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks/mutations.py"


def _module():
    spec = importlib.util.spec_from_file_location("dan_mutations", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def test_every_mutation_still_applies_to_the_code():
    """Each break's old text occurs exactly once: code that moved makes its entry stale here."""
    mod = _module()
    stale = {m.name: why for m in mod.MUTATIONS if (why := mod.stale(m))}
    assert not stale, f"stale mutations (rewrite them against the code as it is now): {stale}"
    assert len({m.name for m in mod.MUTATIONS}) == len(mod.MUTATIONS)
    assert all(m.tests for m in mod.MUTATIONS)


def test_a_stale_mutation_is_reported_and_fails(tmp_path):
    mod = _module()
    gone = mod.Mutation(0, "gone", "dan/sim/pomdp.py", "no such text in the file", "x", "none", ("tests",))
    twice = mod.Mutation(0, "twice", "dan/sim/pomdp.py", "import", "x", "none", ("tests",))
    assert mod.stale(gone) == "STALE (old text found 0 times)"
    assert mod.stale(twice).startswith("STALE (old text found")
    moved = mod.Mutation(0, "moved", "dan/sim/pomdp.py", "frozen = is_goal | ~valid", "x", "none",
                         ("tests/sim/test_pomdp.py::test_no_such_test",))
    assert mod.stale(moved) == "STALE (test tests/sim/test_pomdp.py::test_no_such_test missing)"
    out = mod.run([gone], first_only=True, timeout=60, verbose=False)
    assert out[0].status.startswith("STALE") and "**STALE" in mod.table(out)


def test_one_break_is_caught_in_a_copy_and_the_tree_is_untouched():
    target = ROOT / "dan/sim/pomdp.py"
    before = target.read_bytes()
    r = subprocess.run([sys.executable, str(SCRIPT), "--only", "sim-collision-flag"], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr[-2000:]
    assert "| `sim-collision-flag` (dan/sim/pomdp.py) |" in r.stdout
    assert "test_collision_geometry.py::test_forward_collides_exactly_when_the_box_meets_the_front_cell" in r.stdout
    assert "1 of 1 breaks caught" in r.stdout
    assert target.read_bytes() == before
