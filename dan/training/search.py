"""The unstructured baselines' search: N conv layers x LSTM size L x FC size D.

Each point of the grid (the paper's: N ∈ {3,4,5}, L ∈ {128,256,512}, D ∈ {512,1024,2048}: 27 points,
``--search-grid`` overrides) is trained with **shorter training** — (ours) the row's e2e schedule
capped at ``search_epochs`` epochs (default 10; the stopping rule still applies) on
``search_envs`` train environments (default: as ``--envs``) — and the point with the lowest
best validation loss (ties: the first in grid order) is then retrained from scratch with the
DAN schedule and stopping rule (capped only by ``--max-epochs``).

Layout, all inside the row's run directory ``--out``:

    config.json           the run's record; its ``spec`` is the chosen point once the search is
                          done (``danctl eval`` builds that), ``search`` the scale and results
    search.json           the search's scale (grid, epochs, envs, epoch size), every point's
                          best validation loss and epochs, and the chosen point
    search/N3-L128-D512/  one ordinary run directory per point (resumable like any run)
    best.pt, last.pt, metrics.csv, ...   the retrained chosen point

The run directory is opened (config.json written) before the first point, so every refusal
happens before anything is written and ``--resume`` after a kill continues the point that was
running (a point killed before its first checkpoint starts again) and skips finished ones.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import shutil
from pathlib import Path
from typing import Any

from dan.datasets import DatasetReader
from dan.errors import DanError
from dan.rng import seed_everything
from dan.safeio import read_json
from dan.training.config import TrainConfig, parse_grid
from dan.training.dan import build
from dan.training.rundir import CONFIG, LAST, write_text_atomic
from dan.training.runner import execute, prepare

SEARCH_DIR = "search"
SEARCH_JSON = "search.json"


def grid(cfg: TrainConfig, spec) -> tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]]:
    """(N values, L values, D values): ``--search-grid`` or the spec's (the paper's grid by default)."""
    if cfg.search_grid is not None:
        return parse_grid(cfg.search_grid)
    u = spec.unstructured
    return tuple(u.search_n_conv), tuple(u.search_lstm), tuple(u.search_hidden)


def point_spec(spec, n_conv: int, lstm: int, hidden: int):
    """``spec`` with the unstructured network at one point of the grid."""
    return dataclasses.replace(spec, unstructured=dataclasses.replace(spec.unstructured, n_conv=n_conv, lstm=lstm,
                                                                      hidden=hidden))


def point_name(n_conv: int, lstm: int, hidden: int) -> str:
    return f"N{n_conv}-L{lstm}-D{hidden}"


def scale(cfg: TrainConfig, spec, train_envs: int, val_envs: int) -> dict[str, Any]:
    """What the search trained on (recorded in config.json and search.json; part of the run's identity)."""
    ns, ls, hs = grid(cfg, spec)
    return {"grid": {"n_conv": list(ns), "lstm": list(ls), "hidden": list(hs)}, "points": len(ns) * len(ls) * len(hs),
            "epochs": cfg.search_epochs, "envs": cfg.search_envs or cfg.envs or train_envs,
            "epoch_batches": cfg.epoch_batches, "val_envs": min(cfg.val_envs, val_envs),
            "selection": "lowest best validation loss (ties: first in grid order)"}


def _point_cfg(cfg: TrainConfig, out: Path) -> TrainConfig:
    cap = cfg.search_epochs if cfg.max_epochs is None else min(cfg.search_epochs, cfg.max_epochs)
    resume = (out / LAST).is_file()
    return dataclasses.replace(cfg, out=out, envs=cfg.search_envs or cfg.envs, max_epochs=cap, search_epochs=0,
                               search_envs=None, search_grid=None, resume=resume)


def train_with_search(cfg: TrainConfig, spec) -> dict[str, Any]:
    """Search the grid, then retrain the best point in ``--out`` (module docstring)."""
    splits = DatasetReader(cfg.data, verify=False).info.get("splits", {})
    available, val = (int(splits.get(k, {}).get("n_envs", 0)) for k in ("train", "val"))
    if cfg.search_envs is not None and cfg.search_envs > available:
        raise DanError(f"--search-envs {cfg.search_envs}: {cfg.data} has only {available} train environments")
    sc = scale(cfg, spec, available, val)
    main = prepare(cfg, spec, search=sc)  # every refusal of the run itself, before anything is written
    main.rd.start(main.record | {"search": sc | {"status": "running"}})
    out = main.d.out
    try:
        results = []
        ns, ls, hs = grid(cfg, spec)
        for n, l, h in itertools.product(ns, ls, hs):
            name = point_name(n, l, h)
            sub = out / SEARCH_DIR / name
            if sub.exists() and not (sub / LAST).is_file():
                shutil.rmtree(sub)  # ours, killed before its first checkpoint: start that point again
            s = execute(prepare(_point_cfg(cfg, sub), point_spec(spec, n, l, h)))
            results.append({"n_conv": n, "lstm": l, "hidden": h, "best_val_loss": s["best_val_loss"],
                            "epochs": s["epochs"], "wall_s": s["wall_s"], "dir": f"{SEARCH_DIR}/{name}"})
            main.rd.info(f"search {name}: best val loss {s['best_val_loss']:.6g} after {s['epochs']} epochs")
        best = min(range(len(results)), key=lambda i: (_key(results[i]["best_val_loss"]), i))
        b = results[best]
        chosen = point_spec(spec, b["n_conv"], b["lstm"], b["hidden"])
        doc = sc | {"status": "done", "results": results,
                    "chosen": {k: b[k] for k in ("n_conv", "lstm", "hidden", "best_val_loss")}}
        write_text_atomic(out / SEARCH_JSON, json.dumps(doc, indent=2) + "\n")
        main.rd.update_record({"spec": chosen.to_dict(), "search": doc})
        main.rd.info(f"search chose {point_name(b['n_conv'], b['lstm'], b['hidden'])}; retraining it")
    except BaseException:
        main.rd.close()
        raise
    # The chosen point from scratch, with the DAN schedule and stopping rule.
    seed_everything(cfg.seed, cfg.deterministic)
    net = build(chosen, seed=cfg.seed).to(main.device)
    record = read_json(out / CONFIG, "run config")
    final = dataclasses.replace(main, spec=chosen, net=net, record=record)
    summary = execute(final, started=True)
    return summary | {"search": doc["chosen"]}


def _key(v: float) -> float:
    return math.inf if v is None or (isinstance(v, float) and math.isnan(v)) else v


def read_search(out: str | Path) -> dict[str, Any]:
    """The search record of a finished unstructured run (``search.json``)."""
    p = Path(out) / SEARCH_JSON
    try:
        doc = read_json(p, "search record")
    except DanError:
        raise DanError(f"{p}: no finished search there") from None
    if not isinstance(doc, dict):
        raise DanError(f"{p}: no finished search there")
    return doc


__all__ = ["train_with_search", "grid", "point_spec", "point_name", "scale", "read_search", "SEARCH_JSON",
           "SEARCH_DIR"]
