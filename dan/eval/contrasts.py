"""The paper's claims as contrasts: each DAN row against its independently trained twin.

For a pair (DAN, twin), each evaluated seed of a row gives its success in every test
environment (the mean over that environment's episodes); a row's success is the mean over its
seeds and the environments both rows were evaluated in. Its 95 % interval is a percentile
bootstrap of two stages: each draw resamples **whole environments** (every seed's episodes of a
drawn environment go together, so seeds evaluated in the same worlds are not counted as
independent worlds) and then each row's **seeds** (a seed is one training, and one unlucky
training must widen the interval, not vanish into the pooled mean). The environments drawn are
the same for both rows, which pairs their difference; their seeds are drawn apart (seed 0 of
the DAN has nothing to do with seed 0 of its twin). With one seed the interval is the plain
environment bootstrap. A contrast *holds* when the DAN's interval lies wholly above the twin's.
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
from dan.eval.table import arch_text, find_summaries, load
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
    dan_by_seed: tuple[float, ...] = ()     # percent, each seed's success in the common environments
    twin_by_seed: tuple[float, ...] = ()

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
    """(seeds, envs): each seed's success in each environment (the mean over its episodes there)."""
    return np.array([[np.mean(s[e]) for e in envs] for s in seeds], np.float64)


def _draws(per_env: np.ndarray, env_idx: np.ndarray, seed_idx: np.ndarray) -> np.ndarray:
    """(draws,) the row's success in each bootstrap draw: the environments ``env_idx`` (draws, envs)
    of the seeds ``seed_idx`` (draws, seeds), both drawn with replacement."""
    by_seed = per_env[:, env_idx].mean(-1)                         # (seeds, draws)
    return by_seed[seed_idx, np.arange(len(env_idx))[:, None]].mean(-1)


def contrast(dan: str, twin: str, by_row: dict[str, list[dict[int, list[bool]]]],
             resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED) -> Contrast:
    """The contrast of two rows from their seeds' per-environment episodes."""
    envs = sorted(set.intersection(*(set(s) for s in by_row[dan] + by_row[twin])))
    if not envs:
        raise DanError(f"{dan} and {twin} were evaluated in no common test environment")
    a, b = _per_env(by_row[dan], envs), _per_env(by_row[twin], envs)
    # Two streams: the environments' draws do not depend on how many seeds a row has, so a row
    # of three identical seeds gets the same interval as one of them.
    env_rng, seed_rng = make_rng([seed, 0]), make_rng([seed, 1])
    ma, mb = np.empty(resamples), np.empty(resamples)
    for lo in range(0, resamples, 1000):            # chunks keep memory small
        hi = min(resamples, lo + 1000)
        idx = env_rng.integers(len(envs), size=(hi - lo, len(envs)))
        ma[lo:hi] = _draws(a, idx, seed_rng.integers(len(a), size=(hi - lo, len(a))))
        mb[lo:hi] = _draws(b, idx, seed_rng.integers(len(b), size=(hi - lo, len(b))))

    def ci(x: np.ndarray) -> tuple[float, float]:
        q = np.quantile(x, [0.025, 0.975]) * 100.0
        return (float(q[0]), float(q[1]))
    return Contrast(dan, twin, len(a), len(b), len(envs), float(a.mean() * 100), float(b.mean() * 100),
                    ci(ma), ci(mb), ci(ma - mb), tuple(map(float, a.mean(1) * 100)), tuple(map(float, b.mean(1) * 100)))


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
            "per seed (min–max)", "difference [95 % CI]", "holds beyond both intervals")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in items:
        verdict = "yes" if c.holds else "no"
        if not c.enough_seeds:
            verdict += f" (fewer than {MIN_SEEDS} seeds)"
        lines.append(f"| {c.dan} | {c.twin} | {c.dan_seeds} / {c.twin_seeds} | {c.envs} | "
                     f"{_pct(c.dan_success, c.dan_ci)} | {_pct(c.twin_success, c.twin_ci)} | "
                     f"{_range(c.dan_by_seed)} / {_range(c.twin_by_seed)} | "
                     f"{c.dan_success - c.twin_success:+.1f} [{c.diff_ci[0]:+.1f}, {c.diff_ci[1]:+.1f}] | {verdict} |")
    note = ("Success: the mean over each row's seeds. 95 % intervals from a percentile bootstrap "
            f"({BOOTSTRAP_RESAMPLES:,} draws) that resamples whole test environments, the same for both rows (so "
            "the difference is paired), then each row's seeds (so one bad training widens the interval). A "
            f"contrast holds when the DAN's interval lies wholly above its twin's; a claim needs {MIN_SEEDS} seeds "
            "of each row.")
    return "\n".join(lines) + "\n\n" + note + "\n"


def to_pairs(items: list[Contrast], rows: list[dict]) -> str:
    """The headline: each DAN row beside its independent twin, success alone (``danctl table
    --layout pairs``). ``rows`` (``dan.eval.table.results_table`` of the same paths) name the
    architectures."""
    if not items:
        return "No contrast: no DAN row was evaluated beside its independent twin.\n"
    by_id = {r["id"]: r for r in rows if not r.get("reference")}
    head = ("task", "DAN row", "success % [95 % CI]", "independent twin", "success % [95 % CI]", "seeds",
            "DAN above twin beyond both intervals")

    def name(rid: str) -> str:
        r = by_id.get(rid)
        return f"{rid} {arch_text(r)}" if r else rid

    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in items:
        task = (by_id.get(c.dan) or {}).get("task") or c.dan[0]
        verdict = ("yes" if c.holds else "no") + ("" if c.enough_seeds else f" (fewer than {MIN_SEEDS} seeds)")
        lines.append(f"| {task} | {name(c.dan)} | **{_pct(c.dan_success, c.dan_ci)}** | {name(c.twin)} | "
                     f"{_pct(c.twin_success, c.twin_ci)} | {c.dan_seeds} / {c.twin_seeds} | {verdict} |")
    note = ("Success in the test worlds, the mean over each row's seeds; 95 % intervals from a bootstrap that "
            "resamples whole test worlds, then each row's seeds.")
    return "\n".join(lines) + "\n\n" + note + "\n"


def to_csv(items: list[Contrast]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["dan", "twin", "dan_seeds", "twin_seeds", "envs", "dan_success", "dan_ci_lo", "dan_ci_hi",
                "twin_success", "twin_ci_lo", "twin_ci_hi", "diff_ci_lo", "diff_ci_hi", "holds", "enough_seeds",
                "dan_by_seed", "twin_by_seed"])
    for c in items:
        w.writerow([c.dan, c.twin, c.dan_seeds, c.twin_seeds, c.envs, c.dan_success, *c.dan_ci, c.twin_success,
                    *c.twin_ci, *c.diff_ci, int(c.holds), int(c.enough_seeds),
                    " ".join(f"{v:g}" for v in c.dan_by_seed), " ".join(f"{v:g}" for v in c.twin_by_seed)])
    return buf.getvalue()


def _range(v: tuple[float, ...]) -> str:
    return "—" if not v else f"{v[0]:.1f}" if len(v) == 1 else f"{min(v):.1f}–{max(v):.1f}"


def _pct(v: float, ci: tuple[float, float]) -> str:
    return f"{v:.1f} [{ci[0]:.1f}, {ci[1]:.1f}]" if all(map(math.isfinite, ci)) else f"{v:.1f}"


__all__ = ["CONTRASTS", "MIN_SEEDS", "Contrast", "contrast", "contrasts", "to_markdown", "to_pairs", "to_csv"]
