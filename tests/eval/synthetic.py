"""Synthetic eval outputs: the summary.json and episodes.csv that `danctl eval` writes, with
successes chosen by the test, so that tables and contrasts have known answers."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

_ROWS = {   # id -> (task, architecture, V, F, P, C, regime)
    "A3": ("A", "P", "", "", "VI-short", "", "independent"),
    "A4": ("A", "DAN(P)", "", "", "VI-short", "", "e2e"),
    "B3": ("B", "F+P", "", "HF-bel", "VI", "", "independent"),
    "B4": ("B", "DAN(F+P)", "", "HF", "VI", "", "e2e"),
}


def write_eval(root: Path, row: str, seed: int, successes, train_scale: str = "toy") -> Path:
    """``root/<row>__<regime>__s<seed>/eval_test500/`` with one episode per environment, the
    environment's success as given (a sequence of 0/1, env i at index i). Returns the run dir."""
    task, arch, v, f, p, c, regime = _ROWS[row]
    run = Path(root) / f"{row}__{regime}__s{seed}"
    out = run / "eval_test500"
    out.mkdir(parents=True, exist_ok=True)
    s = np.asarray(successes, dtype=int)
    with open(out / "episodes.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["env", "episode", "success", "steps", "collisions", "discounted_return", "unexpected_steps"])
        for e, ok in enumerate(s):
            w.writerow([e, 0, int(ok), 30 if ok else 238, 0, 10.0 if ok else -5.0, 0])
    rate = float(s.mean())
    summary = {
        "row": {"task": task, "map": "full", "observation": "state" if task == "A" else "bits", "id": row,
                "architecture": arch, "V": v, "F": f, "P": p, "C": c, "regime": regime, "seed": seed,
                "train_scale": train_scale, "reference": False, "device": "cpu", "train_wall_s": 60.0},
        "split": "test500", "task": task, "policy": None, "run": str(run),
        "scale": {"eval_envs": len(s), "episodes_per_env": 1, "episodes": len(s)},
        "success_rate": {"value": rate, "ci95": [max(0.0, rate - 0.05), min(1.0, rate + 0.05)]},
        "collision_rate": {"value": 0.0, "ci95": [0.0, 0.0]},
        "mean_steps": {"value": 30.0 if rate > 0 else None, "ci95": None},
        "mean_discounted_return": {"value": 10.0 * rate - 5.0 * (1 - rate), "ci95": None},
    }
    (out / "summary.json").write_text(json.dumps(summary))
    return run


def pattern(envs: int, ones: int) -> np.ndarray:
    """0/1 over ``envs`` environments with ``ones`` successes spread evenly (no randomness)."""
    return (np.floor(np.arange(1, envs + 1) * ones / envs) - np.floor(np.arange(envs) * ones / envs)).astype(int)
