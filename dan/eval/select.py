"""``danctl select``: choose a run's model by closed-loop success on validation envs (ours).

Training keeps the epoch with the lowest validation loss (the paper's early stopping). A run
trained with ``--snapshots`` also keeps every epoch's whole model (``snapshots/<phase>-<epoch>.pt``);
``select`` drives each of the last phase's snapshots in closed loop on the fixed episodes of val
envs 0..N-1 (never test500) and makes the most successful one the run's ``best.pt``:

    select_val/candidates.csv   one row per snapshot: epoch, val loss, success, steps, collisions, return
    select_val/selection.json   what was chosen, by which rule, and the loss's own choice
    best_loss.pt                the model the validation loss chose (kept: nothing is lost)

Ties on success are broken by the mean discounted return, then the lower validation loss, then
the earlier epoch. Rerunning chooses again from the same snapshots (the loss's choice stays in
``best_loss.pt``). A run already evaluated on test500 is refused: those results would describe the
model ``best.pt`` held before.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from dan.errors import DanError
from dan.eval.config import EvalConfig
from dan.eval.journal import journal_dir
from dan.eval.runs import BEST, SELECTION, open_run
from dan.procs import die_with_parent
from dan.training.rundir import SNAPSHOTS
from dan.safeio import published_dir

BEST_LOSS = "best_loss.pt"
MAX_CANDIDATES = 10_000                     # bounded before any is loaded
_NAME = re.compile(r"^(?P<phase>[A-Za-z0-9_]+)-(?P<epoch>\d{4,6})\.pt$")
COLUMNS = ("checkpoint", "stage", "epoch", "val_loss", "success_rate", "mean_steps", "collision_rate",
           "mean_discounted_return", "episodes")


@dataclass(frozen=True)
class Candidate:
    path: Path
    stage: str
    epoch: int
    val_loss: float | None


def out_dir(run: Path, split: str = "val") -> Path:
    return Path(run) / SELECTION.format(split=split)


def candidates(run: Path) -> list[Candidate]:
    """The last phase's snapshots in epoch order (regular files only: no link is followed out)."""
    d = Path(run) / SNAPSHOTS
    if d.is_symlink() or not d.is_dir():
        raise DanError(f"{run} has no {SNAPSHOTS}/ (train it with --snapshots to keep every epoch's model)")
    found: dict[str, list[tuple[int, Path]]] = {}
    for n, entry in enumerate(os.scandir(d)):
        if n >= MAX_CANDIDATES:
            raise DanError(f"{d} holds more than {MAX_CANDIDATES} files; not a snapshot folder of danctl train")
        m = _NAME.match(entry.name)
        if m and entry.is_file(follow_symlinks=False):
            found.setdefault(m["phase"], []).append((int(m["epoch"]), Path(entry.path)))
    if not found:
        raise DanError(f"{d} holds no snapshot (<phase>-<epoch>.pt)")
    losses = _val_losses(Path(run))
    last = list(losses)[-1] if losses else None       # the phase that ran last
    if last not in found:
        raise DanError(f"{d} holds no snapshot of the run's last phase ({last or 'none in metrics.csv'})")
    by_epoch = dict(losses[last])
    return [Candidate(p, last, e, by_epoch.get(e)) for e, p in sorted(found[last])]


def _val_losses(run: Path) -> dict[str, list[tuple[int, float]]]:
    """metrics.csv's validation loss per stage and epoch, in the order the stages ran."""
    from dan.training.rundir import read_metrics

    out: dict[str, list[tuple[int, float]]] = {}
    try:
        for r in read_metrics(run) if (run / "metrics.csv").is_file() else []:
            out.setdefault(str(r["stage"]), []).append((int(r["epoch"]), float(r["val/loss"])))
    except (KeyError, TypeError, ValueError):
        raise DanError(f"{run}/metrics.csv is damaged; select reads each epoch's validation loss from it") from None
    return out


def _loss_choice(cands: list[Candidate]) -> Candidate | None:
    scored = [c for c in cands if c.val_loss is not None]
    return min(scored, key=lambda c: (c.val_loss, c.epoch)) if scored else None


def _evaluate(cfg: EvalConfig, paths: list[str]) -> list[list[dict]]:
    """Each snapshot's episodes (one process: the network is built once and reloaded)."""
    import torch

    from dan.eval.evaluate import plan_batches, run_batch
    from dan.eval.runs import load_policy
    from dan.training.checkpoint import load_checkpoint

    torch.set_num_threads(cfg.threads)
    info = open_run(cfg.run, cfg.task)
    net = load_policy(info)
    results = []
    for p in paths:
        ck = load_checkpoint(p, arch=info.spec.id, model=net, kind="best")
        net.load_state_dict(ck["model"])
        net.eval()
        results.append([r for b in plan_batches(cfg) for r in run_batch(cfg, b, policy=net)[0]])
    return results


def select(run: str | Path, envs: int = 100, episodes_per_env: int = 1, split: str = "val", workers: int = 1,
           threads: int = 1, progress: bool = False) -> dict:
    """Evaluate every snapshot on ``split`` envs 0..envs-1, make the best one ``best.pt``; the selection."""
    run = Path(run)
    if split == "test500":
        raise DanError("select chooses on validation envs: test500 is for the final evaluation alone")
    cfg = EvalConfig(split=split, run=run, envs=envs, episodes_per_env=episodes_per_env, workers=workers,
                     threads=threads).resolved()
    cfg.validate()
    if (run / "eval_test500").exists():
        raise DanError(f"{run}/eval_test500 holds the results of the model best.pt holds now; move it away "
                       f"before select changes best.pt")
    if journal_dir(run / "eval_test500").exists():
        raise DanError(f"{journal_dir(run / 'eval_test500')} holds part of a test500 eval of best.pt; "
                       f"finish it or remove it before select changes best.pt")
    if (run / BEST_LOSS).is_symlink() or (run / BEST).is_symlink():
        raise DanError(f"{run}: {BEST} or {BEST_LOSS} is a link; select writes only regular files in the run")
    cands = candidates(run)
    out = out_dir(run, split)
    if out.exists() and not (out / "selection.json").is_file():
        raise DanError(f"{out} exists and holds no selection; move it away")
    from tqdm import tqdm

    paths = [str(c.path) for c in cands]
    chunks = [paths[i::workers] for i in range(min(workers, len(paths)))]
    bar = tqdm(total=len(paths), unit="model", disable=not progress, desc=f"select {run}")
    try:
        if len(chunks) == 1:
            per_chunk = [[]]
            for p in paths:                       # one at a time, so the bar moves
                per_chunk[0] += _evaluate(cfg, [p])
                bar.update(1)
        else:
            with ProcessPoolExecutor(len(chunks), mp_context=get_context("spawn"), initializer=die_with_parent,
                                     initargs=(os.getpid(),)) as pool:
                per_chunk = [f.result() for f in [pool.submit(_evaluate, cfg, ch) for ch in chunks]]
            bar.update(len(paths))
    finally:
        bar.close()
    episodes = {p: rows for i, ch in enumerate(chunks) for p, rows in zip(ch, per_chunk[i])}
    table = []
    for c in cands:
        rows = episodes[str(c.path)]
        ok = np.array([r["success"] for r in rows], bool)
        steps = np.array([r["steps"] for r in rows])[ok]
        table.append({"checkpoint": f"{SNAPSHOTS}/{c.path.name}", "stage": c.stage, "epoch": c.epoch,
                      "val_loss": c.val_loss, "success_rate": float(ok.mean()),
                      "mean_steps": float(steps.mean()) if len(steps) else None,
                      "collision_rate": float(np.mean([r["collisions"] > 0 for r in rows])),
                      "mean_discounted_return": float(np.mean([r["discounted_return"] for r in rows])),
                      "episodes": len(rows)})
    key = lambda r: (-r["success_rate"], -r["mean_discounted_return"],  # noqa: E731
                     r["val_loss"] if r["val_loss"] is not None else float("inf"), r["epoch"])
    chosen = min(table, key=key)
    by_loss = _loss_choice(cands)
    loss_row = next((r for r in table if by_loss is not None and r["epoch"] == by_loss.epoch), None)
    selection = {"by": "closed-loop success", "split": split, "envs": envs, "episodes_per_env": episodes_per_env,
                 "candidates": len(table), "stage": chosen["stage"], "chosen": chosen,
                 "loss_choice": loss_row, "tie_break": "mean discounted return, then lower val loss, then earlier epoch"}
    _publish(run, out, table, selection, cands[table.index(chosen)])
    return selection


def _publish(run: Path, out: Path, table: list[dict], selection: dict, chosen: Candidate) -> None:
    """candidates.csv and selection.json into ``out`` (temp dir, then renamed); then best.pt."""
    from dan.training.checkpoint import load_checkpoint, save_checkpoint

    with published_dir(out) as tmp:
        with open(tmp / "candidates.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=COLUMNS)
            w.writeheader()
            for r in table:
                w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else ("" if v is None else v)) for k, v in r.items()})
        (tmp / "selection.json").write_text(json.dumps(selection, indent=2) + "\n")
        if not (run / BEST_LOSS).exists():     # the loss's choice, kept before best.pt changes
            shutil.copyfile(run / BEST, tmp / BEST_LOSS)
            os.replace(tmp / BEST_LOSS, run / BEST_LOSS)
    ck = load_checkpoint(chosen.path, kind="best")
    arch = ck["arch"]
    save_checkpoint(run / BEST, {"model": ck["model"], "stage": chosen.stage, "epoch": chosen.epoch}, arch,
                    kind="best")

