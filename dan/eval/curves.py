"""Training curves as a picture: each run's validation loss (thick) and training loss (thin) per
epoch, stages one after another, on a log scale; the best epoch of each stage as a dot and each
learning-rate decay as a tick; where ``danctl select`` has driven the run's snapshots in closed
loop (``select_val/candidates.csv``), each epoch's val success as a small square on a 0-100 %
scale at the right, the chosen one ringed. ``danctl show curves RUN [RUN ...] -o curves.png``.

A run's ``metrics.csv`` is read as untrusted text: the columns are checked, numbers parsed one
by one (a value that is not a finite number leaves a gap), the row count bounded.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dan.errors import DanError
from dan.safeio import read_regular

MAX_ROWS = 100_000                       # far above any run (a stage stops within a few hundred epochs)
MAX_BYTES = 64 << 20
MAX_FIELD_CHARS = 200                    # a stage name, a number, an event: a few characters each
NEEDED = ("stage", "epoch", "train/loss", "val/loss", "event")
COLORS = ((180, 90, 20), (30, 120, 220), (40, 160, 40), (160, 40, 160), (20, 20, 200), (120, 120, 0))  # BGR


@dataclass(frozen=True)
class Curve:
    """One run's rows in order: stage name, epoch within the stage, train and val loss (nan = gap), event."""

    label: str
    stage: tuple[str, ...]
    epoch: tuple[int, ...]
    train: tuple[float, ...]
    val: tuple[float, ...]
    event: tuple[str, ...]
    success: tuple[float, ...] = ()      # per row: closed-loop val success in [0, 1] (nan: not evaluated)
    chosen: int | None = None            # the row `danctl select` chose


def read_curve(run: Path, label: str | None = None) -> Curve:
    """The curve of run directory ``run`` (its ``metrics.csv``); one-line errors for what is not one."""
    path = Path(run) / "metrics.csv"
    if not path.exists() and not path.is_symlink():
        raise DanError(f"{run}: no metrics.csv (not a training run directory)")
    try:
        text = read_regular(path, MAX_BYTES, "metrics file").decode("utf-8")
    except UnicodeDecodeError:
        raise DanError(f"{path} is damaged (not UTF-8 text)") from None
    try:
        reader = csv.DictReader(io.StringIO(text, newline=""))
        missing = [c for c in NEEDED if c not in (reader.fieldnames or ())]
        if missing:
            raise DanError(f"{path}: missing column(s) {', '.join(missing)}")
        rows = []
        for r in reader:
            if len(rows) >= MAX_ROWS:
                raise DanError(f"{path}: more than {MAX_ROWS} rows")
            if any(len(v or "") > MAX_FIELD_CHARS for v in r.values() if isinstance(v, str)):
                raise DanError(f"{path}: row {len(rows) + 1} has a field longer than {MAX_FIELD_CHARS} characters")
            rows.append(r)
    except csv.Error as e:
        raise DanError(f"{path} is damaged ({e})") from None
    if not rows:
        raise DanError(f"{path}: no epochs yet")
    try:
        epoch = tuple(int(r["epoch"]) for r in rows)
    except ValueError as e:
        raise DanError(f"{path}: an epoch is not an integer ({e})") from None
    stage = tuple(r["stage"] for r in rows)
    success, chosen = _selection(Path(run), stage, epoch)
    return Curve(label or Path(run).name, stage, epoch,
                 tuple(_num(r["train/loss"]) for r in rows), tuple(_num(r["val/loss"]) for r in rows),
                 tuple(r["event"] for r in rows), success, chosen)


def _selection(run: Path, stage: tuple[str, ...], epoch: tuple[int, ...]) -> tuple[tuple[float, ...], int | None]:
    """Each row's val success from ``select_val/candidates.csv`` (nan where none) and the row chosen
    (``selection.json``); ((), None) for a run ``danctl select`` has not seen."""
    path = run / "select_val" / "candidates.csv"
    if path.is_symlink() or not path.is_file():
        return (), None
    from dan.eval.runs import selection_of

    try:
        text = read_regular(path, MAX_BYTES, "select candidates").decode("utf-8")
        got = {}
        for n, r in enumerate(csv.DictReader(io.StringIO(text, newline=""))):
            if n >= MAX_ROWS:
                raise DanError(f"{path}: more than {MAX_ROWS} rows")
            v = float(r["success_rate"])
            got[(str(r["stage"]), int(r["epoch"]))] = v if 0 <= v <= 1 else math.nan
    except (UnicodeDecodeError, csv.Error, KeyError, TypeError, ValueError):
        raise DanError(f"{path} is damaged (stage, epoch and success_rate per row expected)") from None
    row = {k: i for i, k in enumerate(zip(stage, epoch))}
    sel = selection_of(run) or {}
    c = sel.get("chosen") if isinstance(sel.get("chosen"), dict) else {}
    chosen = row.get((c.get("stage"), c.get("epoch")))
    return tuple(got.get(k, math.nan) for k in zip(stage, epoch)), chosen


def _num(s: str) -> float:
    try:
        v = float(s)
    except (TypeError, ValueError):
        return math.nan
    return v if math.isfinite(v) and v > 0 else math.nan  # log scale: a loss is positive


def draw_curves(curves: list[Curve], width: int = 960, height: int = 540, title: str | None = None) -> np.ndarray:
    """BGR picture of ``curves`` on one pair of axes (x: epochs of all stages in order)."""
    if not curves:
        raise DanError("no runs to draw")
    L, T, B = 78, 44, 56
    R = 40 + 8 * max(len(c.label) for c in curves)   # right margin: the legend
    img = np.full((height, width, 3), 255, np.uint8)
    values = [v for c in curves for v in c.train + c.val if v == v]
    if not values:
        raise DanError("no finite losses to draw")
    lo, hi = math.log10(min(values)), math.log10(max(values))
    if hi - lo < 1e-6:
        lo, hi = lo - 0.5, hi + 0.5
    pad = 0.04 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    n = max(len(c.val) for c in curves)

    def X(i: float) -> int:  # row index i (0-based) -> pixel
        return int(round(L + (width - L - R) * (i + 0.5) / n))

    def Y(v: float) -> int:
        return int(round(T + (height - T - B) * (hi - math.log10(v)) / (hi - lo)))

    font, grey = cv2.FONT_HERSHEY_SIMPLEX, (150, 150, 150)
    for log_tick, label in _log_ticks(lo, hi):
        y = int(round(T + (height - T - B) * (hi - log_tick) / (hi - lo)))
        cv2.line(img, (L, y), (width - R, y), (232, 232, 232), 1)
        cv2.putText(img, label, (6, y + 4), font, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    for c in curves[:1]:  # stage boundaries of the first run (the runs of one table share their stages)
        start = 0
        for i in range(1, len(c.stage) + 1):
            if i == len(c.stage) or c.stage[i] != c.stage[start]:
                cv2.putText(img, c.stage[start], (X(start) + 3, T - 8), font, 0.45, (90, 90, 90), 1, cv2.LINE_AA)
                if i < len(c.stage):
                    for y in range(T, height - B, 8):
                        cv2.line(img, (X(i - 0.5), y), (X(i - 0.5), y + 4), grey, 1)
                start = i
    step = max(1, _nice(n / 8))
    for e in [1] + list(range(step, n + 1, step)):  # 1-based row numbers: 1, step, 2·step, ...
        cv2.putText(img, str(e), (X(e - 1) - 6, height - B + 16), font, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.rectangle(img, (L, T), (width - R, height - B), (120, 120, 120), 1)
    caption = "epoch (all stages in order); thick: validation, thin: training"
    if any(c.success for c in curves):
        caption += "; squares: closed-loop val success (right scale)"
    cv2.putText(img, caption, (L, height - 14), font, 0.45, (40, 40, 40), 1, cv2.LINE_AA)
    cv2.putText(img, "loss", (6, T - 8), font, 0.45, (40, 40, 40), 1, cv2.LINE_AA)
    if any(c.success for c in curves):
        for frac in (0.0, 0.5, 0.9, 1.0):
            y = int(round(height - B - (height - B - T) * frac))
            cv2.putText(img, f"{100 * frac:.0f}%", (width - R - 34, y + 4), font, 0.35, (110, 110, 110), 1, cv2.LINE_AA)
    for k, c in enumerate(curves):
        color = COLORS[k % len(COLORS)]
        light = tuple(int(255 - (255 - ch) * 0.45) for ch in color)
        _polyline(img, [(X(i), Y(v)) if v == v else None for i, v in enumerate(c.train)], light, 1)
        _polyline(img, [(X(i), Y(v)) if v == v else None for i, v in enumerate(c.val)], color, 2)
        for i, ev in enumerate(c.event):
            if ev == "decay" and c.val[i] == c.val[i]:
                cv2.line(img, (X(i), Y(c.val[i]) - 7), (X(i), Y(c.val[i]) + 7), color, 1)
        for i in _best_per_stage(c):
            cv2.circle(img, (X(i), Y(c.val[i])), 4, color, -1, cv2.LINE_AA)
        for i, s in enumerate(c.success):   # closed-loop val success, 0 % at the bottom, 100 % at the top
            if s == s:
                y = int(round(height - B - (height - B - T) * s))
                cv2.rectangle(img, (X(i) - 1, y - 1), (X(i) + 1, y + 1), color, -1)
                if i == c.chosen:
                    cv2.circle(img, (X(i), y), 6, color, 1, cv2.LINE_AA)
        # the legend sits in the right margin, outside the axes, so it never hides a curve
        y = T + 10 + 18 * k
        cv2.line(img, (width - R + 6, y), (width - R + 26, y), color, 2)
        cv2.putText(img, c.label, (width - R + 30, y + 4), font, 0.42, (30, 30, 30), 1, cv2.LINE_AA)
    if title:
        cv2.putText(img, title, (L, 18), font, 0.5, (20, 20, 20), 1, cv2.LINE_AA)
    return img


def _polyline(img: np.ndarray, pts: list, color, thickness: int) -> None:
    """Consecutive points joined; a None (not a finite loss) breaks the line."""
    run: list = []
    for p in pts + [None]:
        if p is None:
            if len(run) > 1:
                cv2.polylines(img, [np.array(run, np.int32)], False, color, thickness, cv2.LINE_AA)
            elif run:
                cv2.circle(img, run[0], thickness, color, -1)
            run = []
        else:
            run.append(p)


def _best_per_stage(c: Curve) -> list[int]:
    best: dict[str, int] = {}
    for i, (st, v) in enumerate(zip(c.stage, c.val)):
        if v == v and (st not in best or v < c.val[best[st]]):
            best[st] = i
    return list(best.values())


def _log_ticks(lo: float, hi: float) -> list[tuple[float, str]]:
    """(log10 of the tick, its label): 1-2-5 ticks between 10**lo and 10**hi; over more than a dozen
    decades one tick every few decades (losses from 5e-324 to 1e308 span 630), computed in log
    space so that no tick underflows to 0 or overflows to inf."""
    first, last = math.floor(lo), math.ceil(hi)
    every = max(1, math.ceil((last - first) / 12))
    out = []
    for p in range(first, last + 1):
        if p % every:
            continue
        for m in ((1, 2, 5) if every == 1 else (1,)):
            t = p + math.log10(m)
            if lo <= t <= hi:
                out.append((t, f"{m * 10.0 ** p:g}" if -300 < p < 300 else f"{m}e{p}"))
    return out


def _nice(x: float) -> int:
    for m in (1, 2, 5, 10, 20, 25, 50, 100, 200, 250, 500, 1000):
        if m >= x:
            return m
    return int(x)


__all__ = ["Curve", "read_curve", "draw_curves"]
