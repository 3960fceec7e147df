"""dan.sim.tasks: the task table, and no second copy of a task rule anywhere in dan/."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pytest

from dan.errors import DanError
from dan.sim import IMAGE_KINDS, TASK_SPECS, TRAJ_KINDS, task_spec
from dan.sim.tasks import TaskSpec

DAN = Path(__file__).resolve().parents[2] / "dan"
LETTERS = {"A", "B", "C", "D"}


def test_table_is_the_spec():
    rows = {t: (s.map, s.observation, s.traj_kind, s.needs_images, s.bits_variant) for t, s in TASK_SPECS.items()}
    assert rows == {"A": ("full", "state", "A", False, "all"), "B": ("full", "bits", "BC", False, "all"),
                    "C": ("full", "image", "BC", True, "all"), "D": ("walls", "image", "D", True, "walls")}
    assert TRAJ_KINDS == ("A", "BC", "D") and IMAGE_KINDS == ("BC", "D")
    assert all(t == s.id for t, s in TASK_SPECS.items())


def test_robot_map():
    assert task_spec("D").robot_map("occupied", "walls") == "walls"
    assert task_spec("B").robot_map("occupied", "walls") == "occupied"


@pytest.mark.parametrize("bad", ["E", "BC", "", None, 3])
def test_unknown_task_is_one_line(bad):
    with pytest.raises(DanError, match="unknown task") as e:
        task_spec(bad)
    assert "\n" not in str(e.value)


def _task_rule_copies() -> list[str]:
    """Places outside dan/sim/tasks.py that decide by a task letter: ``task == "D"``,
    ``task in ("C", "D")`` or a dict keyed by the four tasks. (dan/expert/trajectory.py
    dispatches on trajectory kinds, its own algorithms, not on tasks; dan/training/config.py
    holds how each task is learned, training's hyper-parameters, which are not the domain's.)"""
    found = []
    for path in DAN.rglob("*.py"):
        rel = str(path.relative_to(DAN.parent))
        if rel in ("dan/sim/tasks.py", "dan/expert/trajectory.py", "dan/training/config.py"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Compare):
                left = ast.unparse(node.left)
                lits = set()
                for c in node.comparators:
                    elts = c.elts if isinstance(c, (ast.Tuple, ast.List, ast.Set)) else [c]
                    lits |= {e.value for e in elts if isinstance(e, ast.Constant) and isinstance(e.value, str)}
                if "task" in left.lower() and lits & LETTERS:
                    found.append(f"{rel}:{node.lineno}")
            if isinstance(node, ast.Dict):
                keys = {k.value for k in node.keys if isinstance(k, ast.Constant)}
                if LETTERS <= keys:
                    found.append(f"{rel}:{node.lineno}")
    return found


def test_no_second_copy_of_a_task_rule():
    assert _task_rule_copies() == []


def test_training_defaults_cover_every_task_and_the_domain_holds_none():
    from dan.training.config import TASK_BPTT, TASK_LR

    assert set(TASK_LR) == set(TASK_BPTT) == set(TASK_SPECS)
    fields = {f.name for f in dataclasses.fields(TaskSpec)}
    assert not fields & {"lr", "segment_len", "bptt", "batch_size"}, "learning settings are training's"
