"""Parts copied from another row's trained run (``ArchSpec.reused``): D7 <- D5's C, D8 <- D6's C*,
C1 <- B1's P (its independently learned T, Z, R, which C1's point-based solver plans with).

A row that reuses part X of row R finds R's run directory — ``--reuse R=DIR``, or by default
``<--out's parent>/<R>__<R's regime>__s<seed>`` (the name ``danctl train`` gives R's run beside
ours) — and copies the weights of every model of part X from R's final ``best.pt``. Everything is
checked before anything is written, each failure one line: the directory holds a finished run
(``best.pt`` of the final composed model, written when the run completed) of row R on the same
dataset, its part X is the one this row says (C: its ``control`` and ``control_training``, fully
observed or behind fixed HF and VI; P: its ``planner`` and ``transition``), and the checkpoint loads with ``weights_only=True`` and fits our
models' shapes. The reused run's path and the sha256 of its ``best.pt`` go into config.json; the
fingerprint is part of the run's identity, so ``--resume`` against a changed reused run is refused.

Reused models are not trained again: the independent regime skips them and the e2e regime keeps
them frozen (they are outside ``DAN(...)``). A row may be left with nothing to train (C1: its CNN
is the shared pre-trained one); its run then has no phase (``dan.training.harness.Run.complete``).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from dan.errors import DanError
from dan.safeio import read_json
from dan.training.archs import admitted_regime, get_arch
from dan.training.checkpoint import load_checkpoint
from dan.training.config import parse_reuse, run_name
from dan.training.rundir import BEST, CONFIG

# Per reusable part: its name in messages and the spec fields the reused run must share with ours.
PART_FIELDS = {"C": ("controller", ("control", "control_training")),
               "P": ("planner", ("planner", "transition"))}
SUPPORTED_PARTS = frozenset(PART_FIELDS)


@dataclass(frozen=True)
class Reused:
    """One reused part, validated: where it came from and the weights to copy."""

    part: str
    row: str
    path: Path
    fingerprint: str                     # sha256 of the reused run's best.pt
    state: dict[str, torch.Tensor]       # keys relative to ``net.models`` ("controller.lstm.weight_ih_l0", ...)

    def record(self) -> dict[str, Any]:
        return {"part": self.part, "row": self.row, "path": str(self.path.resolve()), "best_sha256": self.fingerprint}


def default_dir(row: str, out: Path, seed: int) -> Path:
    return Path(out).parent / run_name(row, admitted_regime(get_arch(row)), seed)


def resolve(cfg, spec, net, out: Path, fingerprints: tuple[str, ...]) -> list[Reused]:
    """Find and validate every reused part of ``spec`` (nothing is written). A reused run must have
    been trained on this dataset: its recorded fingerprint is one of ``fingerprints`` (the
    dataset's, then its :func:`~dan.training.rundir.legacy_fingerprint`)."""
    given: dict[str, Path] = {}
    for item in cfg.reuse:
        row, path = parse_reuse(item)
        if row in given:
            raise DanError(f"--reuse names {row} twice")
        given[row] = path
    wanted = {row for _, row in spec.reused}
    extra = sorted(set(given) - wanted)
    if extra:
        raise DanError(f"--reuse {extra[0]}=...: {spec.id} reuses nothing from {extra[0]}"
                       + (f" (it reuses {', '.join(sorted(wanted))})" if wanted else ""))
    out_list = []
    for part, row in spec.reused:
        if part not in SUPPORTED_PARTS:
            raise DanError(f"{spec.id} reuses {part} from {row}; reusing part {part} is not implemented yet")
        path = given.get(row) or default_dir(row, out, cfg.seed)
        out_list.append(_load(spec, net, part, row, path, fingerprints, row in given))
    return out_list


def _load(spec, net, part: str, row: str, path: Path, fingerprints: tuple[str, ...], explicit: bool) -> Reused:
    how = "" if explicit else f" (the default place beside --out; or pass --reuse {row}=DIR)"
    what = f"{spec.id} reuses {part} from {row}"
    if not (path / CONFIG).is_file():
        raise DanError(f"{what}: {path} holds no run{how}; train {row} first")
    try:
        rec = read_json(path / CONFIG, "run config")
        their = rec["spec"]
        their_data = rec["data"]["fingerprint"]
    except (DanError, KeyError, TypeError):
        raise DanError(f"{what}: {path / CONFIG} is damaged or not a danctl run config") from None
    if not isinstance(their, dict) or not isinstance(their_data, str):
        raise DanError(f"{what}: {path / CONFIG} is damaged or not a danctl run config")
    if their.get("id") != row:
        raise DanError(f"{what}: {path} is a run of {their.get('id')!r}, not {row}")
    noun, fields = PART_FIELDS[part]
    for k in fields:
        if their.get(k) != getattr(spec, k):
            raise DanError(f"{what}: that run's {noun} has {k} {their.get(k)!r}, {spec.id} needs {getattr(spec, k)!r}")
    if their_data not in fingerprints:
        raise DanError(f"{what}: {path} was trained on another dataset (fingerprint {their_data[:12]}, "
                       f"ours {fingerprints[0][:12]})")
    best = path / BEST
    if not best.is_file():
        raise DanError(f"{what}: {path} has no {BEST}; finish training {row} first (--resume)")
    ck = load_checkpoint(best, arch=row, kind="best")  # weights_only: a crafted pickle is refused
    if ck.get("stage") != "final":
        raise DanError(f"{what}: {path} is not finished ({BEST} is the best of stage {ck.get('stage')!r}); "
                       f"finish training {row} first (--resume)")
    names = net.models_of(part)
    state: dict[str, torch.Tensor] = {}
    model = ck.get("model")
    if not isinstance(model, dict):
        raise DanError(f"{best}: checkpoint has no model state")
    for name in names:
        prefix = f"models.{name}."
        sub = {k[len(prefix):]: v for k, v in model.items() if k.startswith(prefix)}
        mine = net.models[name].state_dict()
        if set(sub) != set(mine) or any(tuple(sub[k].shape) != tuple(mine[k].shape) for k in mine):
            raise DanError(f"{what}: {best} has no {name} of the shape {spec.id} needs")
        state.update({f"{name}.{k}": v for k, v in sub.items()})
    return Reused(part, row, path, hashlib.sha256(best.read_bytes()).hexdigest(), state)


def apply(net, reused: list[Reused]) -> None:
    """Copy the reused weights into ``net`` and keep them from being trained again."""
    for r in reused:
        for name in net.models_of(r.part):
            prefix = f"{name}."
            net.models[name].load_state_dict({k[len(prefix):]: v for k, v in r.state.items() if k.startswith(prefix)})
            net.models[name].requires_grad_(False)


__all__ = ["Reused", "resolve", "apply", "default_dir", "SUPPORTED_PARTS", "PART_FIELDS"]
