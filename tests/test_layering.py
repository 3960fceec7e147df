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


# --- the module graph: every import inside dan, function-local ones included ----------------------
def _module(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


MODULES = {_module(p): p for p in ROOT.rglob("*.py")}


def _face_source(package: str, name: str, seen: frozenset = frozenset()) -> str:
    """The module that defines ``name`` which ``package``'s __init__ hands on (itself if it defines it)."""
    path = MODULES[package]
    if path.name != "__init__.py" or package in seen:
        return package
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 and node.module in MODULES:
            if any((a.asname or a.name) == name for a in node.names):
                target = f"{node.module}.{name}"
                return target if target in MODULES else _face_source(node.module, name, seen | {package})
    return package


def imports(path: Path) -> list[tuple[str, str, int]]:
    """(module imported, name taken or "", line) for every import of a dan module in ``path``."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(a.name, "", node.lineno) for a in node.names if a.name in MODULES]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0 and node.module in MODULES:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                out.append((sub if sub in MODULES else _face_source(node.module, a.name), a.name, node.lineno))
    return out


def graph() -> dict[str, set[str]]:
    return {m: {t for t, _, _ in imports(p) if t != m} for m, p in MODULES.items()}


def circles(g: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(g.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))
    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def test_the_modules_of_dan_import_each_other_in_no_circle():
    assert circles(graph()) == []


def test_the_circle_count_sees_a_circle():
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_private_name_is_imported_from_another_module():
    bad = [f"{p.relative_to(ROOT.parent)}:{line}: {name} from {mod}" for m, p in MODULES.items()
           for mod, name, line in imports(p)
           if name.startswith("_") and not name.startswith("__") and mod != m]
    assert not bad, "\n".join(bad)


# What may never be, beyond the ranks: (importing modules' prefix, imported modules' prefix, why).
NEVER = [
    ("dan.eval", "dan.datasets", "eval needs no dataset: a run's config.json holds what it was trained on"),
    ("dan.render", "dan.expert", "rendering draws a world; it knows no expert"),
    ("dan.expert", "dan.render", "the expert plans on the POMDP; it sees no image"),
    ("dan.sim", "dan.training", "the simulator is the domain; learning settings are training's"),
    # the phases and their shared loop sit below the orchestration that runs them
    *[(f"dan.training.{low}", f"dan.training.{high}", "a phase never reaches back up to what runs it")
      for low in ("loop", "context", "independent", "controllers", "e2e", "reuse")
      for high in ("runner", "train", "search")],
    ("dan.training.loop", "dan.training.e2e", "the shared loop imports no phase"),
    ("dan.training.loop", "dan.training.controllers", "the shared loop imports no phase"),
    ("dan.training.loop", "dan.training.independent", "the shared loop imports no phase"),
]


def _under(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def test_the_never_rules_hold():
    bad = [f"{p.relative_to(ROOT.parent)}:{line}: imports {mod} ({why})"
           for m, p in MODULES.items() for mod, _, line in imports(p)
           for low, high, why in NEVER if _under(m, low) and _under(mod, high)]
    assert not bad, "\n".join(bad)


def test_eval_reads_no_dataset_file():
    """Eval opens no dataset's manifest or index (its runs record what they need)."""
    bad = [str(p.relative_to(ROOT.parent)) for p in (ROOT / "eval").rglob("*.py")
           if "info.json" in p.read_text() or "index.parquet" in p.read_text()]
    assert not bad, bad
