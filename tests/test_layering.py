"""Imports inside dan only go one way: worldgen -> sim -> {render, expert} -> datasets -> training -> {eval, demos} -> reproduce -> cli."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "dan"
RANK = {"errors": 0, "rng": 0, "cbuild": 0, "safeio": 0, "procs": 0, "worldgen": 1, "sim": 2, "render": 3, "expert": 3, "datasets": 4,
        "training": 5, "eval": 6, "demos": 6, "reproduce": 7, "cli": 8}


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "dan" and len(parts) > 1 else None


def test_no_upward_imports():
    bad = []
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT).parts
        here = rel[0].removesuffix(".py") if len(rel) > 1 or rel[0] != "__init__.py" else None
        if here not in RANK:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            for name in names:
                there = _layer(name)
                if there is None or there == here:
                    continue
                if there not in RANK:
                    bad.append(f"{path}: imports unknown layer {name}")
                elif RANK[there] > RANK[here] or (RANK[there] == RANK[here] and RANK[here] > 0):
                    bad.append(f"{path}: {here} imports {name}")
    assert not bad, "\n".join(bad)


def test_every_layer_exists():
    for layer in RANK:
        assert (ROOT / layer).is_dir() or (ROOT / f"{layer}.py").is_file(), layer
