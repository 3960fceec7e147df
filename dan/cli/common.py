"""Functions shared by the CLI modules: argument parsing and safe output."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from dan.errors import DanError
from dan.worldgen import HEADINGS


TYPER_TESTED = ((0, 12), (0, 30))   # typer versions whose help hook this patches [from, to)


def plain_flags_in_help() -> bool:
    """Show boolean flags (``--json``, ``--help``, ``--images/--no-images``) without typer's
    ``<bool>`` value placeholder: they take no value. Idempotent; True if applied.

    It replaces ``TyperOption.display_type_rich``, an internal hook of typer's rich help, so only
    on the typer versions it was tested with; elsewhere help keeps typer's own placeholder."""
    import typer
    from typer.core import TyperOption

    v = tuple(int(p) for p in typer.__version__.split(".")[:2] if p.isdigit())
    if not (TYPER_TESTED[0] <= v < TYPER_TESTED[1]) or not hasattr(TyperOption, "display_type_rich"):
        return False
    if getattr(TyperOption.display_type_rich, "_dan_plain_flags", False):
        return True
    original = TyperOption.display_type_rich

    def display_type_rich(self, ctx):
        return None if self.is_flag else original(self, ctx)

    display_type_rich._dan_plain_flags = True
    TyperOption.display_type_rich = display_type_rich
    return True


# Example lines at the end of each command's --help (docs/cli.md shows them; tests/test_docs.py parses them).
EXAMPLES = {
    "gen": ["danctl gen --envs 20 --val 2 --test 10 -o data/toy",
            "danctl gen --envs 10000 -o data/dan10k --no-progress"],
    "check": ["danctl check data/toy"],
    "info": ["danctl info data/toy --json"],
    "export": ["danctl export data/toy --task B -o toy_b.hdf5",
               "danctl export data/toy --format lerobot --task D -o toy_d_lerobot"],
    "train": ["danctl train --list",
              "danctl train --regime e2e --arch B4 --data data/toy --max-epochs 3 --no-progress"],
    "eval": ["danctl eval --run runs/B4__e2e__s0 --envs 10 --video 1",
             "danctl eval --policy expert --task B --envs 10 -o runs/ref_expert_B/eval_test500"],
    "select": ["danctl train --arch A4 --data data/toy --max-epochs 3 --snapshots -o runs/A4_snap",
               "danctl select --run runs/A4_snap --envs 100 && danctl eval --run runs/A4_snap"],
    "table": ["danctl table runs/* --contrasts",
              "danctl table 'zoo/*' --layout headline --write README.md --block headline",
              "danctl table --check README.md --check docs/results.md"],
    "reproduce": ["danctl reproduce --dry-run --rows all --seeds 1 --contrast-seeds 3",
                  "danctl reproduce --rows A,B --data data/dan10k-noimg -o runs"],
    "expert solve": ["danctl expert solve --split test500 --index 3 --gap 0.01"],
    "expert export-pomdp": ["danctl expert export-pomdp --index 3 -o env3.pomdp"],
    "show env": ["danctl show env --split test500 --index 7 --belief subset -o env.png"],
    "show view": ["danctl show view --split test500 --index 0 --state 10,15,E -o view.png"],
    "show views": ["danctl show views --split test500 --index 6 --start 17,6,S --steps 12 -o sheet.png"],
    "show run": ["danctl show run runs/B4__e2e__s0 -o model.png --index 2"],
    "show curves": ["danctl show curves runs/A4__e2e__s0 runs/B4__e2e__s0 -o c.png"],
    "demo puddle-mdp": ["danctl demo puddle-mdp"],
    "demo puddle-pomdp": ["danctl demo puddle-pomdp"],
}


def epilog(name: str) -> str:
    """The command's example lines, shown at the end of its --help (one paragraph each)."""
    return "Examples:\n\n" + "\n\n".join(f"  $ {e}" for e in EXAMPLES[name])


def check_writable(path: Path) -> Path:
    """Fail early (before any work) when ``path`` cannot be written."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise DanError(f"output path {path} is a directory")
    if not parent.is_dir():
        raise DanError(f"output directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise DanError(f"output directory {parent} is not writable")
    return path


def write_image(path: Path, image_bgr: np.ndarray) -> None:
    """Encode by extension and publish atomically (temp file + rename): never half-written."""
    path = check_writable(path)
    ext = path.suffix.lower() or ".png"
    if ext not in (".png", ".jpg", ".jpeg"):
        raise DanError(f"unsupported image extension {ext!r}; use .png or .jpg")
    ok, buf = cv2.imencode(ext, image_bgr)
    if not ok:
        raise DanError(f"could not encode image as {ext}")
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(buf.tobytes())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def parse_state(text: str) -> tuple[int, int, int]:
    """'x,y,θ' with θ an int 0..3 or one of E N W S."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise DanError(f"state {text!r} must be x,y,theta (e.g. 3,5,E)")
    try:
        x, y = int(parts[0]), int(parts[1])
    except ValueError:
        raise DanError(f"state {text!r}: x and y must be integers") from None
    t = parts[2].upper()
    theta = HEADINGS.index(t) if t in HEADINGS else (int(t) if t.lstrip("-").isdigit() else -1)
    if theta not in range(4):
        raise DanError(f"state {text!r}: theta must be 0..3 or one of E, N, W, S")
    return x, y, theta


def parse_states(text: str) -> list[tuple[int, int, int]]:
    """'x,y,θ x,y,θ ...' (spaces or semicolons between states)."""
    items = [s for s in text.replace(";", " ").split() if s]
    if not items:
        raise DanError("empty state list")
    return [parse_state(s) for s in items]
