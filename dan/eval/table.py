"""``danctl table``: the results table in the paper's layout from eval summaries.

Each ``summary.json`` that ``danctl eval`` writes carries its table row (``summary["row"]``:
task, map, observation, architecture, V, F, P, C, regime, seed, training scale) and its
evaluation scale, so the table needs nothing but the summaries. Rows that differ only in their
training seed are one table row: the mean over seeds and, with two or more seeds, the spread
over seeds (the sample standard deviation, n - 1, and the range, lowest to highest seed) and the
seed count. A single-seed row shows the 95 % CI of its metrics instead (Wilson for rates,
bootstrap for means: see ``dan.eval.metrics``). Whether a DAN row beats its twin beyond the
intervals is :mod:`dan.eval.contrasts`'.
"""

from __future__ import annotations

import csv
import io
import math
import re
from pathlib import Path

import numpy as np

from dan.errors import DanError
from dan.safeio import read_json

METRICS = (("success_rate", "success %", 100.0), ("mean_steps", "steps", 1.0),
           ("collision_rate", "collision %", 100.0), ("mean_discounted_return", "reward", 1.0))
ROW_KEYS = ("task", "map", "observation", "id", "architecture", "V", "F", "P", "C")


def find_summaries(paths: list[Path]) -> list[Path]:
    """summary.json files in each path: the path itself, ``DIR/summary.json`` or ``DIR/eval_*/summary.json``.
    A file reached twice (``RUN`` and ``RUN/eval_test500/summary.json``, or two spellings of one
    path) counts once: it is one evaluation of one seed."""
    found, seen = [], set()

    def add(p: Path) -> None:
        try:
            key = p.resolve()
        except OSError:
            key = p.absolute()
        if key not in seen:
            seen.add(key)
            found.append(p)
    for p in map(Path, paths):
        if p.name == "summary.json" and (p.is_file() or p.is_symlink()):
            add(p)
        elif (p / "summary.json").is_file() or (p / "summary.json").is_symlink():
            add(p / "summary.json")
        elif p.is_dir():
            for q in sorted(p.glob("eval_*/summary.json")):
                add(q)
        elif not p.exists():
            raise DanError(f"{p} does not exist")
    if not found:
        raise DanError("no eval results (summary.json) in " + ", ".join(map(str, paths)) + "; run `danctl eval` first")
    return found


def load(path: Path) -> dict:
    """A summary.json, checked field by field (it may come from anywhere): one-line DanError
    for anything ``danctl eval`` would not have written."""
    s = read_json(path, "eval summary", max_bytes=MAX_SUMMARY_BYTES)
    why = _malformed(s)
    if why:
        raise DanError(f"{path} is not a danctl eval summary ({why}); rerun danctl eval")
    return s


MAX_SUMMARY_BYTES = 1 << 20
MAX_FIELD_CHARS = 200


def _number(v) -> bool:
    return type(v) in (int, float) and math.isfinite(v)


def _malformed(s) -> str | None:
    """Why ``s`` is not a summary this table can use, or None."""
    if not isinstance(s, dict):
        return "not a table of fields"
    row, sc = s.get("row"), s.get("scale")
    if not isinstance(row, dict):
        return "no row"
    if not isinstance(sc, dict):
        return "no scale"
    for k in (*ROW_KEYS, "regime", "train_scale"):
        v = row.get(k)
        if v is not None and (not isinstance(v, str) or len(v) > MAX_FIELD_CHARS):
            return f"row.{k} is not a short string"
    if row.get("device") is not None and (not isinstance(row["device"], str) or len(row["device"]) > MAX_FIELD_CHARS):
        return "row.device is not a short string"
    if row.get("train_wall_s") is not None and not (_number(row["train_wall_s"]) and row["train_wall_s"] >= 0):
        return "row.train_wall_s is not a duration"
    seed = row.get("seed")
    if seed is not None and (type(seed) is not int or abs(seed) > 2**63):
        return "row.seed is not an integer"
    if not isinstance(row.get("reference", False), bool):
        return "row.reference is not true or false"
    if not isinstance(s.get("split"), str) or len(s["split"]) > MAX_FIELD_CHARS:
        return "no split"
    for k in ("eval_envs", "episodes_per_env"):
        if type(sc.get(k)) is not int or sc[k] < 0:
            return f"scale.{k} is not a count"
    for key, _, _ in METRICS:
        m = s.get(key)
        if not isinstance(m, dict) or "value" not in m:
            return f"no {key}"
        if m["value"] is not None and not _number(m["value"]):
            return f"{key}.value is not a finite number"
        ci = m.get("ci95")
        if ci is not None and not (isinstance(ci, list) and len(ci) == 2
                                   and all(c is None or _number(c) for c in ci)):
            return f"{key}.ci95 is not a pair of numbers"
    return None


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
        seeds = sorted({s["row"].get("seed") for s in ss}, key=lambda x: (x is None, x or 0))
        row.update(regime=regime or "", train_scale=train, eval_scale=ev, seeds=len(ss),
                   reference=bool(ss[0]["row"].get("reference")), seed_list=seeds,
                   device=", ".join(sorted({s["row"]["device"] for s in ss if s["row"].get("device")})),
                   train_wall_s=_mean([s["row"].get("train_wall_s") for s in ss]))
        for key, _, mult in METRICS:
            v = [s[key]["value"] for s in ss]
            v = [x * mult for x in v if x is not None]
            row[key] = float(np.mean(v)) if v else None
            row[key + "_sd"] = float(np.std(v, ddof=1)) if len(v) > 1 else None
            row[key + "_range"] = [float(min(v)), float(max(v))] if len(v) > 1 else None
            ci = ss[0][key].get("ci95") if len(ss) == 1 else None
            row[key + "_ci"] = [c * mult if c is not None else None for c in ci] if ci else None
        out.append(row)
    out.sort(key=lambda r: (r["task"] or "", r["reference"], _natural(r["id"] or ""), r["train_scale"], r["eval_scale"]))
    return out


def _mean(v: list) -> float | None:
    v = [x for x in v if x is not None]
    return float(np.mean(v)) if v else None


def _training(r: dict) -> str:
    """The training cell: regime and scale, then (where recorded) device and wall time (mean over seeds)."""
    text = f"{r['regime']} {r['train_scale']}".strip()
    extra = [x for x in (r.get("device"), None if r.get("train_wall_s") is None
                         else f"{r['train_wall_s'] / 60:.1f} min") if x]
    return text + (f", {', '.join(extra)}" if extra else "")


def _fmt(row: dict, key: str, digits: int, with_range: bool = False) -> str:
    v = row[key]
    if v is None:
        return "—"
    text = f"{v:.{digits}f}"
    if row[key + "_sd"] is not None:
        lo, hi = row[key + "_range"]
        span = f" ({lo:.{digits}f}–{hi:.{digits}f})" if with_range else ""
        return f"{text} ± {row[key + '_sd']:.{digits}f}{span}"
    ci = row[key + "_ci"]
    if ci and None not in ci and not math.isclose(ci[0], ci[1]):
        return f"{text} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"
    return text


HEADER = ("task", "map", "obs.", "id", "architecture", "V", "F", "P", "C", "success %", "steps", "collision %",
          "reward", "training", "evaluation", "seeds")


def _cells(r: dict) -> list[str]:
    return [r["task"] or "", r["map"] or "", r["observation"] or "", r["id"] or "", r["architecture"] or "",
            r["V"] or "", r["F"] or "", r["P"] or "", r["C"] or "", _fmt(r, "success_rate", 1, True), _fmt(r, "mean_steps", 1),
            _fmt(r, "collision_rate", 1), _fmt(r, "mean_discounted_return", 2),
            _training(r), r["eval_scale"], str(r["seeds"])]


def _cell(text: str) -> str:
    """A Markdown table cell: a pipe escaped, line breaks as spaces (a field from a summary must
    not end its row or add a column)."""
    return " ".join(str(text).split()).replace("\\", "\\\\").replace("|", "\\|")


HEADLINE = ("task", "id", "architecture", "success %", "training", "seeds")


def arch_text(r: dict) -> str:
    """A row's architecture with its parts, compact ("DAN(F+P), HF + VI")."""
    parts = " + ".join(r[k] for k in ("V", "F", "P", "C") if r[k])
    return ", ".join(x for x in (r["architecture"], parts) if x)


def _headline_cells(r: dict) -> list[str]:
    """The README's compact row."""
    return [r["task"] or "", r["id"] or "", arch_text(r), _fmt(r, "success_rate", 1, True), _training(r),
            str(r["seeds"])]


def to_markdown(rows: list[dict], layout: str = "full") -> str:
    """The table as Markdown: ``full``, the paper's layout with every metric, or ``headline``,
    success alone (the README's)."""
    if layout not in ("full", "headline"):
        raise ValueError(f"layout {layout!r}")
    head, cells = (HEADER, _cells) if layout == "full" else (HEADLINE, _headline_cells)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(_cell(c) for c in cells(r)) + " |" for r in rows]
    note = ("Single-seed rows: value [95 % CI] (Wilson for rates, bootstrap for means); several seeds: "
            "mean ± sd over seeds (sample sd), success also with its range over seeds (lowest–highest). Steps: "
            "successful episodes only. Collision: % of episodes with ≥ 1 collision.")
    if layout == "headline":
        note = ("Success in the test worlds; one seed: [95 % CI] (Wilson); several seeds: mean ± sd over seeds "
                "(lowest–highest seed).")
    return "\n".join(lines) + "\n\n" + note + "\n"


def to_csv(rows: list[dict]) -> str:
    cols = list(ROW_KEYS) + ["regime", "train_scale", "eval_scale", "seeds", "device", "train_wall_s"]
    for key, _, _ in METRICS:
        cols += [key, key + "_sd", key + "_ci_lo", key + "_ci_hi", key + "_min", key + "_max"]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(cols)
    for r in rows:
        vals = [r[k] for k in cols[:len(ROW_KEYS) + 6]]
        for key, _, _ in METRICS:
            ci, span = r[key + "_ci"] or [None, None], r[key + "_range"] or [None, None]
            vals += [r[key], r[key + "_sd"], ci[0], ci[1], span[0], span[1]]
        w.writerow(["" if v is None else v for v in vals])
    return buf.getvalue()


def results_table(paths: list[Path]) -> list[dict]:
    return aggregate([load(p) for p in find_summaries(paths)])
