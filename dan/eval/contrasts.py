"""The paper's claims as contrasts: each DAN row against its independently trained twin.

For a pair (DAN, twin) the evaluated seeds of each row are pooled by test environment: a row's
success is the mean, over its seeds and an environment's episodes, of success; its 95 % interval
is the percentile bootstrap that resamples **whole environments** (every seed's episodes of a
drawn environment go together, so seeds evaluated in the same worlds are not counted as
independent). Both rows are resampled with the same draws, which also gives the interval of
their difference. A contrast *holds* when the DAN's interval lies wholly above the twin's.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dan.errors import DanError
from dan.eval.metrics import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED
from dan.eval.table import find_summaries, load
from dan.rng import make_rng
from dan.safeio import read_regular

# (DAN, its independent twin): the pairs behind the paper's claim that a DAN beats its independently trained twin.
CONTRASTS = (("A4", "A3"), ("A6", "A5"), ("A8", "A7"), ("B4", "B3"), ("C5", "C3"), ("D10", "D4"))
MIN_SEEDS = 3                   # seeds per row a claim needs
MAX_EPISODES_BYTES = 64 << 20


@dataclass(frozen=True)
class Contrast:
    dan: str
    twin: str
    dan_seeds: int
    twin_seeds: int
    envs: int                               # test environments both rows were evaluated in
    dan_success: float                      # percent
    twin_success: float
    dan_ci: tuple[float, float]
    twin_ci: tuple[float, float]
    diff_ci: tuple[float, float]            # DAN minus twin, paired over environments

    @property
    def holds(self) -> bool:
        """The DAN's interval lies wholly above its twin's."""
        return self.dan_ci[0] > self.twin_ci[1]

    @property
    def enough_seeds(self) -> bool:
        return min(self.dan_seeds, self.twin_seeds) >= MIN_SEEDS


def _episodes(summary_path: Path) -> dict[int, list[bool]]:
    """env -> successes of its episodes, from the episodes.csv beside a summary.json."""
    path = summary_path.parent / "episodes.csv"
    try:
        text = read_regular(path, MAX_EPISODES_BYTES, "episodes file").decode("utf-8")
        out: dict[int, list[bool]] = {}
        for r in csv.DictReader(io.StringIO(text, newline="")):
            out.setdefault(int(r["env"]), []).append(r["success"] in ("1", "True", "true"))
    except (UnicodeDecodeError, KeyError, ValueError, TypeError, csv.Error):
        raise DanError(f"{path} is damaged (not the episodes.csv danctl eval writes); rerun danctl eval") from None
    if not out:
        raise DanError(f"{path} holds no episodes; rerun danctl eval")
    return out


def _per_env(seeds: list[dict[int, list[bool]]], envs: list[int]) -> np.ndarray:
    """(envs,) mean success over seeds and episodes of each environment."""
    return np.array([np.mean([x for s in seeds for x in s[e]]) for e in envs], np.float64)


def contrast(dan: str, twin: str, by_row: dict[str, list[dict[int, list[bool]]]],
             resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED) -> Contrast:
    """The contrast of two rows from their seeds' per-environment episodes."""
    envs = sorted(set.intersection(*(set(s) for s in by_row[dan] + by_row[twin])))
    if not envs:
        raise DanError(f"{dan} and {twin} were evaluated in no common test environment")
    a, b = _per_env(by_row[dan], envs), _per_env(by_row[twin], envs)
    rng = make_rng(seed)
    ma, mb = np.empty(resamples), np.empty(resamples)
    for lo in range(0, resamples, 1000):            # chunks keep memory small
        hi = min(resamples, lo + 1000)
        idx = rng.integers(len(a), size=(hi - lo, len(a)))
        ma[lo:hi], mb[lo:hi] = a[idx].mean(1), b[idx].mean(1)

    def ci(x: np.ndarray) -> tuple[float, float]:
        q = np.quantile(x, [0.025, 0.975]) * 100.0
        return (float(q[0]), float(q[1]))
    return Contrast(dan, twin, len(by_row[dan]), len(by_row[twin]), len(envs), float(a.mean() * 100),
                    float(b.mean() * 100), ci(ma), ci(mb), ci(ma - mb))


def contrasts(paths: list[Path], split: str = "test500") -> list[Contrast]:
    """Every contrast of :data:`CONTRASTS` whose two rows have eval results in ``paths``
    (run directories, eval directories or summary.json files, as ``danctl table`` takes)."""
    wanted = {r for pair in CONTRASTS for r in pair}
    by_row: dict[str, list[dict[int, list[bool]]]] = {}
    seen: dict[tuple[str, object], Path] = {}
    scales: dict[str, str] = {}
    for p in find_summaries(paths):
        s = load(p)
        row = s["row"]
        rid = row.get("id") or ""
        if row.get("reference") or s["split"] != split or rid not in wanted:
            continue
        key = (rid, row.get("seed"))
        if key in seen:   # one evaluation per seed: two would count one seed twice
            raise DanError(f"{rid} seed {row.get('seed')} has two evaluations on {split} ({seen[key]} and {p}); "
                           f"give one")
        seen[key] = p
        train = row.get("train_scale") or ""
        if scales.setdefault(rid, train) != train:
            raise DanError(f"{rid} was evaluated at two training scales ({scales[rid]!r} and {train!r}); "
                           f"give the runs of one")
        by_row.setdefault(rid, []).append(_episodes(p))
    return [contrast(d, t, by_row) for d, t in CONTRASTS if d in by_row and t in by_row]


def to_markdown(items: list[Contrast]) -> str:
    """The contrasts as a Markdown table and a note on how to read it."""
    if not items:
        return "No contrast: no DAN row was evaluated beside its independent twin.\n"
    head = ("DAN", "twin", "seeds", "envs", "DAN success % [95 % CI]", "twin success % [95 % CI]",
            "difference [95 % CI]", "holds beyond both intervals")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in items:
        verdict = "yes" if c.holds else "no"
        if not c.enough_seeds:
            verdict += f" (fewer than {MIN_SEEDS} seeds)"
        lines.append(f"| {c.dan} | {c.twin} | {c.dan_seeds} / {c.twin_seeds} | {c.envs} | "
                     f"{_pct(c.dan_success, c.dan_ci)} | {_pct(c.twin_success, c.twin_ci)} | "
                     f"{c.dan_success - c.twin_success:+.1f} [{c.diff_ci[0]:+.1f}, {c.diff_ci[1]:+.1f}] | {verdict} |")
    note = ("Success pooled over each row's seeds; 95 % intervals from a percentile bootstrap that resamples "
            f"whole test environments ({BOOTSTRAP_RESAMPLES:,} draws, shared by both rows, so the difference is "
            f"paired). A contrast holds when the DAN's interval lies wholly above its twin's; a claim needs "
            f"{MIN_SEEDS} seeds of each row.")
    return "\n".join(lines) + "\n\n" + note + "\n"


def to_csv(items: list[Contrast]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["dan", "twin", "dan_seeds", "twin_seeds", "envs", "dan_success", "dan_ci_lo", "dan_ci_hi",
                "twin_success", "twin_ci_lo", "twin_ci_hi", "diff_ci_lo", "diff_ci_hi", "holds", "enough_seeds"])
    for c in items:
        w.writerow([c.dan, c.twin, c.dan_seeds, c.twin_seeds, c.envs, c.dan_success, *c.dan_ci, c.twin_success,
                    *c.twin_ci, *c.diff_ci, int(c.holds), int(c.enough_seeds)])
    return buf.getvalue()


def _pct(v: float, ci: tuple[float, float]) -> str:
    return f"{v:.1f} [{ci[0]:.1f}, {ci[1]:.1f}]" if all(map(math.isfinite, ci)) else f"{v:.1f}"


__all__ = ["CONTRASTS", "MIN_SEEDS", "Contrast", "contrast", "contrasts", "to_markdown", "to_csv"]
