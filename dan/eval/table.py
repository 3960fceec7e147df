"""``danctl table``: the results table in the paper's layout from eval summaries.

Each ``summary.json`` that ``danctl eval`` writes carries its table row (``summary["row"]``:
task, map, observation, architecture, V, F, P, C, regime, seed, training scale) and its
evaluation scale, so the table needs nothing but the summaries. Rows that differ only in their
training seed are one table row: the mean over seeds and, with two or more seeds, the spread
(sample standard deviation) and the seed count. A single-seed row shows the 95 % CI of its
metrics instead (Wilson for rates, bootstrap for means: see ``dan.eval.metrics``).
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from pathlib import Path

import numpy as np

from dan.errors import DanError

METRICS = (("success_rate", "success %", 100.0), ("mean_steps", "steps", 1.0),
           ("collision_rate", "collision %", 100.0), ("mean_discounted_return", "reward", 1.0))
ROW_KEYS = ("task", "map", "observation", "id", "architecture", "V", "F", "P", "C")


def find_summaries(paths: list[Path]) -> list[Path]:
    """summary.json files in each path: the path itself, ``DIR/summary.json`` or ``DIR/eval_*/summary.json``."""
    found = []
    for p in map(Path, paths):
        if p.is_file() and p.name == "summary.json":
            found.append(p)
        elif (p / "summary.json").is_file():
            found.append(p / "summary.json")
        elif p.is_dir():
            found.extend(sorted(p.glob("eval_*/summary.json")))
        elif not p.exists():
            raise DanError(f"{p} does not exist")
    if not found:
        raise DanError("no eval results (summary.json) in " + ", ".join(map(str, paths)) + "; run `danctl eval` first")
    return found


def load(path: Path) -> dict:
    try:
        s = json.loads(path.read_text())
        s["row"], s["scale"]                                        # noqa: B018 - required keys
    except (OSError, ValueError, KeyError, TypeError):
        raise DanError(f"{path} is not a danctl eval summary (damaged or from an older danctl); rerun danctl eval") from None
    return s


def _natural(text: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", text)]


def _scale_label(s: dict) -> tuple[str, str]:
    row, sc = s["row"], s["scale"]
    train = row.get("train_scale") or "—"
    ev = f"{s['split']} {sc['eval_envs']} envs × {sc['episodes_per_env']}"
    return train, ev


def aggregate(summaries: list[dict]) -> list[dict]:
    """One dict per table row (seeds merged), sorted by task then row id (reference rows last)."""
    groups: dict[tuple, list[dict]] = {}
    for s in summaries:
        r = s["row"]
        key = (tuple(r.get(k) for k in ROW_KEYS), r.get("regime"), *_scale_label(s))
        groups.setdefault(key, []).append(s)
    out = []
    for (vals, regime, train, ev), ss in groups.items():
        row = dict(zip(ROW_KEYS, vals))
        seeds = sorted({s["row"].get("seed") for s in ss}, key=lambda x: (x is None, x))
        row.update(regime=regime or "", train_scale=train, eval_scale=ev, seeds=len(ss),
                   reference=bool(ss[0]["row"].get("reference")), seed_list=seeds)
        for key, _, mult in METRICS:
            v = [s[key]["value"] for s in ss]
            v = [x * mult for x in v if x is not None]
            row[key] = float(np.mean(v)) if v else None
            row[key + "_sd"] = float(np.std(v, ddof=1)) if len(v) > 1 else None
            ci = ss[0][key]["ci95"] if len(ss) == 1 else None
            row[key + "_ci"] = [c * mult if c is not None else None for c in ci] if ci else None
        out.append(row)
    out.sort(key=lambda r: (r["task"] or "", r["reference"], _natural(r["id"] or ""), r["train_scale"], r["eval_scale"]))
    return out


def _fmt(row: dict, key: str, digits: int) -> str:
    v = row[key]
    if v is None:
        return "—"
    text = f"{v:.{digits}f}"
    if row[key + "_sd"] is not None:
        return f"{text} ± {row[key + '_sd']:.{digits}f}"
    ci = row[key + "_ci"]
    if ci and None not in ci and not math.isclose(ci[0], ci[1]):
        return f"{text} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"
    return text


HEADER = ("task", "map", "obs.", "id", "architecture", "V", "F", "P", "C", "success %", "steps", "collision %",
          "reward", "training", "evaluation", "seeds")


def _cells(r: dict) -> list[str]:
    return [r["task"] or "", r["map"] or "", r["observation"] or "", r["id"] or "", r["architecture"] or "",
            r["V"] or "", r["F"] or "", r["P"] or "", r["C"] or "", _fmt(r, "success_rate", 1), _fmt(r, "mean_steps", 1),
            _fmt(r, "collision_rate", 1), _fmt(r, "mean_discounted_return", 2),
            f"{r['regime']} {r['train_scale']}".strip(), r["eval_scale"], str(r["seeds"])]


def to_markdown(rows: list[dict]) -> str:
    lines = ["| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    lines += ["| " + " | ".join(_cells(r)) + " |" for r in rows]
    note = ("Single-seed rows: value [95 % CI] (Wilson for rates, bootstrap for means); several seeds: "
            "mean ± sd over seeds. Steps: successful episodes only. Collision: % of episodes with ≥ 1 collision.")
    return "\n".join(lines) + "\n\n" + note + "\n"


def to_csv(rows: list[dict]) -> str:
    cols = list(ROW_KEYS) + ["regime", "train_scale", "eval_scale", "seeds"]
    for key, _, _ in METRICS:
        cols += [key, key + "_sd", key + "_ci_lo", key + "_ci_hi"]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(cols)
    for r in rows:
        vals = [r[k] for k in cols[:len(ROW_KEYS) + 4]]
        for key, _, _ in METRICS:
            ci = r[key + "_ci"] or [None, None]
            vals += [r[key], r[key + "_sd"], ci[0], ci[1]]
        w.writerow(["" if v is None else v for v in vals])
    return buf.getvalue()


def results_table(paths: list[Path]) -> list[dict]:
    return aggregate([load(p) for p in find_summaries(paths)])
