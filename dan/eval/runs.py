"""Training runs as policies: ``runs/<arch>__<regime>__s<seed>/`` (written by ``danctl train``).

A run directory holds ``config.json`` (the architecture spec, the TrainConfig, the scale, the
dataset's camera and scene options) and ``best.pt`` (the best-validation model). ``open_run`` checks both before anything is loaded, so a
bad directory is one line; ``load_policy`` builds the row's DAN and loads its weights: the DAN
itself is the policy (``dan.training.policy``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from dan.errors import DanError
from dan.safeio import read_json
from dan.render.settings import CameraSpec, SceneOptions
from dan.sim import task_spec

CONFIG, BEST = "config.json", "best.pt"
SELECTION = "select_{split}"       # `danctl select`'s record (dan.eval.select): best.pt chosen by closed-loop success


@dataclass(frozen=True)
class RunInfo:
    path: Path
    record: dict             # config.json
    spec: object             # dan.training.archs.ArchSpec

    @property
    def task(self) -> str:
        return self.spec.task

    @property
    def render(self) -> tuple[CameraSpec, SceneOptions]:
        """The camera and scene options the run's dataset was rendered with: eval renders and
        sizes the vision input with them."""
        return run_render_settings(self.record)

    @property
    def camera(self) -> CameraSpec:
        return self.render[0]

    @property
    def scene(self) -> SceneOptions:
        return self.render[1]


def run_render_settings(record: dict) -> tuple[CameraSpec, SceneOptions]:
    """From config.json's ``camera``/``scene`` (train copies them from its dataset's manifest);
    a run that predates them has the default camera (all datasets before schema v1.1 used it).
    Eval reads the run alone, never a dataset."""
    cam, scene = record.get("camera"), record.get("scene")
    if not isinstance(cam, dict):
        return CameraSpec(), SceneOptions()
    try:
        return CameraSpec(**cam), SceneOptions(**(scene or {}))
    except TypeError as e:
        raise DanError(f"config.json has a malformed camera or scene entry ({e})") from None


def open_run(path: str | Path, task: str | None = None) -> RunInfo:
    """Validate a run directory (and that its row can run ``task``) without loading weights."""
    try:
        from dan.training.archs import spec_from_dict
        from dan.training.checkpoint import load_checkpoint  # noqa: F401  (load_policy needs them)
        from dan.training.dan import build  # noqa: F401
    except ImportError:
        raise DanError("this danctl has no training stage yet (dan.training); evaluate a --policy instead") from None

    p = Path(path)
    if p.exists() and not p.is_dir():
        raise DanError(f"--run {p} is a file, not a run directory; give the directory danctl train made")
    if not p.is_dir():
        raise DanError(f"run directory {p} does not exist")
    if not (p / CONFIG).exists() and not (p / CONFIG).is_symlink():
        raise DanError(f"{p} is not a training run (no {CONFIG}); give a directory made by danctl train")
    record = read_json(p / CONFIG, "run config")
    damaged = f"{p}/{CONFIG} is damaged"
    if not isinstance(record, dict) or not isinstance(record.get("spec"), dict):
        raise DanError(f"{damaged} (no architecture spec); retrain or pick another run")
    for key in ("config", "scale", "data", "camera", "scene"):
        if record.get(key) is not None and not isinstance(record[key], dict):
            raise DanError(f"{damaged} ({key} is not a table); retrain or pick another run")
    try:
        spec = spec_from_dict(record["spec"])
    except DanError as e:
        raise DanError(f"{damaged} (its architecture: {e})") from None
    try:
        run_render_settings(record)[0].validate()    # sizes the vision input: bounded before building
    except (DanError, TypeError, AttributeError, ValueError, KeyError, OverflowError):
        raise DanError(f"{p}/{CONFIG} (or its dataset's manifest) has a malformed camera entry; retrain or pick "
                       f"another run") from None
    if not (p / BEST).is_file():
        raise DanError(f"{p} has no trained model ({BEST}); finish its training with danctl train, or pick another run")
    if task is not None and task != spec.task:
        own, other = task_spec(spec.task), task_spec(task)
        raise DanError(f"{spec.id} is a Task {spec.task} row (map {own.map}, observes {own.observation}); it cannot "
                       f"run Task {task} (map {other.map}, observes {other.observation})")
    return RunInfo(p, record, spec)


def load_policy(info: RunInfo):
    """The run's DAN with its best weights, in eval mode (a ``dan.training.policy`` Policy)."""
    from dan.training.checkpoint import load_checkpoint
    from dan.training.dan import build

    net = build(info.spec, camera=info.camera)
    ck = load_checkpoint(info.path / BEST, arch=info.spec.id, model=net, kind="best")
    net.load_state_dict(ck["model"])
    return net.eval()


def table_row(info: RunInfo) -> dict:
    """The run's row of ``danctl table``: the paper's columns and the training scale."""
    spec, rec = info.spec, info.record
    rid, task, arch, v, f, p, c = spec.columns()
    t = task_spec(task)
    cfg, scale = rec.get("config") or {}, rec.get("scale") or {}
    train_envs = scale.get("train_envs")
    train = (f"{train_envs} envs × {scale.get('traj_per_env', '?')}" if train_envs else "?")
    cap = cfg.get("max_epochs")
    if cap is not None:
        epochs = f"≤ {cap} epochs"
    elif (trained := epochs_trained(info.path)) is not None:
        # no cap recorded: what metrics.csv says (no count after an early stop: seeds stop apart)
        epochs = "to early stop" if trained[1] else f"{trained[0]} epochs"
    else:
        epochs = ""
    b = scale.get("epoch_batches")
    if isinstance(b, int) and b != 100:                          # 100: the default epoch
        per = f"{b} batches" if b else "one pass"
        epochs = f"{epochs} of {per}" if epochs.endswith("epochs") else \
            ", ".join(x for x in (epochs, f"epochs of {per}") if x)
    if epochs:
        train += f", {epochs}"
    if (sel := selection_of(info.path)) is not None:
        train += f", chosen by success on {sel.get('envs', '?')} val envs"
    device = rec.get("device") if isinstance(rec.get("device"), str) else None
    if device is not None and isinstance(rec.get("world_size"), int) and rec["world_size"] > 1:
        device += f" × {rec['world_size']}"
    return {"task": task, "map": t.map, "observation": t.observation, "id": rid, "architecture": arch, "V": v,
            "F": f, "P": p, "C": c, "regime": cfg.get("regime", ""), "seed": cfg.get("seed"), "train_scale": train,
            "reference": False, "device": device, "train_wall_s": train_wall_s(info.path)}


def epochs_trained(path: Path) -> tuple[int, bool] | None:
    """(the most epochs any stage or model trained, whether an early stop ended one) from the run's
    metrics.csv; None where it is missing or unreadable."""
    from dan.training.rundir import read_metrics

    try:
        rows = read_metrics(path) if (path / "metrics.csv").is_file() else []
        epochs = [int(r["epoch"]) for r in rows]
    except (DanError, KeyError, TypeError, ValueError):
        return None
    return (max(epochs), any(r.get("event") == "stop" for r in rows)) if epochs else None


def train_wall_s(path: Path) -> float | None:
    """Wall seconds a run trained: its metrics.csv's last ``wall_s``, plus the unstructured
    search's points (``search/*/``); None where nothing is recorded."""
    from dan.training.rundir import read_metrics

    total, seen = 0.0, False
    points = sorted(p for p in (path / "search").iterdir() if p.is_dir()) if (path / "search").is_dir() else []
    for d in [path, *points]:
        try:
            rows = read_metrics(d) if (d / "metrics.csv").is_file() else []
            last = float(rows[-1]["wall_s"]) if rows else None
        except (DanError, KeyError, TypeError, ValueError):
            last = None
        if last is not None and math.isfinite(last) and last >= 0:
            total, seen = total + last, True
    return round(total, 1) if seen else None


def selection_of(path: Path, split: str = "val") -> dict | None:
    """The record of `danctl select` that chose the run's best.pt, or None (the validation loss chose it)."""
    p = Path(path) / SELECTION.format(split=split) / "selection.json"
    if p.is_symlink() or not p.is_file():
        return None
    s = read_json(p, "selection record")
    return s if isinstance(s, dict) else None
