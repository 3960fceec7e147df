"""The contrasts (dan/eval/contrasts.py) on synthetic eval outputs with known answers: the
interval resamples whole environments, paired between the two rows, then each row's seeds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dan.eval.contrasts import contrasts
from tests.eval.synthetic import pattern, write_eval

R = 4000   # bootstrap draws: enough for the tolerances below, fast


def _normal_ci(p: float, n: int) -> tuple[float, float]:
    half = 1.96 * math.sqrt(p * (1 - p) / n) * 100
    return (100 * p - half, 100 * p + half)


def test_one_seed_s_interval_is_the_environment_bootstrap(tmp_path):
    write_eval(tmp_path, "B4", 0, pattern(400, 320))      # 80 % of 400 worlds
    write_eval(tmp_path, "B3", 0, pattern(400, 120))      # 30 %
    (c,) = contrasts(sorted(tmp_path.iterdir()))
    assert (c.dan, c.twin, c.envs, c.dan_seeds) == ("B4", "B3", 400, 1)
    assert c.dan_success == pytest.approx(80.0) and c.twin_success == pytest.approx(30.0)
    # the bootstrap of a mean of 0/1 over n worlds: p ± 1.96 sqrt(p(1-p)/n)
    assert c.dan_ci == pytest.approx(_normal_ci(0.8, 400), abs=0.6)
    assert c.twin_ci == pytest.approx(_normal_ci(0.3, 400), abs=0.6)
    assert c.holds and not c.enough_seeds and c.dan_by_seed == pytest.approx((80.0,))


def test_one_bad_training_widens_the_interval_instead_of_vanishing_into_the_pooled_mean(tmp_path):
    for seed, ones in enumerate((50, 50, 0)):           # two seeds solve every world, one none
        write_eval(tmp_path, "A4", seed, pattern(50, ones))
    for seed in range(3):
        write_eval(tmp_path, "A3", seed, pattern(50, 25))
    (c,) = contrasts(sorted(tmp_path.iterdir()), )
    assert c.dan_seeds == c.twin_seeds == 3 and c.enough_seeds
    assert c.dan_success == pytest.approx(200 / 3) and c.twin_success == pytest.approx(50.0)
    assert sorted(c.dan_by_seed) == [0.0, 100.0, 100.0]
    # Each world's pooled success is 2/3 exactly, so resampling worlds alone gives [66.7, 66.7]
    # and a contrast that "holds". Resampling seeds too: all three draws the bad seed with
    # probability 1/27 > 2.5 %, all three a good one with 8/27, so the interval is [0, 100].
    assert c.dan_ci == pytest.approx((0.0, 100.0))
    assert not c.holds


def test_the_difference_is_paired_over_environments(tmp_path):
    base = pattern(400, 200)                            # the twin: 50 %
    better = base.copy()
    better[np.flatnonzero(base == 0)[::10]] = 1         # the DAN: the same worlds and 20 more
    write_eval(tmp_path, "B4", 0, better)
    write_eval(tmp_path, "B3", 0, base)
    (c,) = contrasts(sorted(tmp_path.iterdir()))
    assert c.dan_success - c.twin_success == pytest.approx(5.0)
    # paired: the per-world difference is 0 or 1 with mean 0.05, so ±1.96 sqrt(.05 .95 / 400)
    assert c.diff_ci == pytest.approx(_normal_ci(0.05, 400), abs=0.6)
    # the two marginal intervals (each about ±4.9) overlap: better, but not beyond both intervals
    assert not c.holds and c.diff_ci[0] > 0


def test_three_identical_seeds_are_no_more_evidence_than_one(tmp_path):
    one, three = tmp_path / "one", tmp_path / "three"
    for root, seeds in ((one, 1), (three, 3)):
        for s in range(seeds):
            write_eval(root, "B4", s, pattern(100, 60))
            write_eval(root, "B3", s, pattern(100, 40))
    (a,), (b,) = contrasts(sorted(one.iterdir())), contrasts(sorted(three.iterdir()))
    assert a.dan_ci == pytest.approx(b.dan_ci) and a.twin_ci == pytest.approx(b.twin_ci)
    assert a.diff_ci == pytest.approx(b.diff_ci) and b.dan_seeds == 3


def test_table_contrasts_on_the_command_line(tmp_path, danctl):
    for s in range(3):
        write_eval(tmp_path, "B4", s, pattern(200, 190 - s))
        write_eval(tmp_path, "B3", s, pattern(200, 60 + 5 * s))
    code, out, err = danctl("table", *sorted(tmp_path.iterdir()), "--contrasts")
    assert code == 0, err
    line = next(ln for ln in out.splitlines() if ln.startswith("| B4 | B3 |"))
    assert "| 3 / 3 | 200 |" in line and "| 94.0–95.0 / 30.0–35.0 |" in line and line.endswith("| yes |")
    b4 = next(ln for ln in out.splitlines() if ln.startswith("| B | full | bits | B4 |"))
    assert "| 94.5 ± 0.5 (94.0–95.0) |" in b4        # mean ± sd over seeds (range) in the table


def test_the_pairs_layout_puts_each_dan_beside_its_twin_with_the_contrast_s_intervals(tmp_path):
    from dan.eval.contrasts import to_pairs
    from dan.eval.table import results_table
    for seed in range(3):
        write_eval(tmp_path, "A4", seed, pattern(200, 190 - 10 * seed))   # 95, 90, 85 %
        write_eval(tmp_path, "A3", seed, pattern(200, 60))                # 30 %
    write_eval(tmp_path, "B4", 0, pattern(200, 100))                      # B3 never evaluated: no pair
    paths = sorted(tmp_path.iterdir())
    items = contrasts(paths)
    text = to_pairs(items, results_table(paths))
    (line,) = [ln for ln in text.splitlines() if ln.startswith("| A |")]
    (c,) = items
    assert line == (f"| A | A4 DAN(P), VI-short | **90.0 [{c.dan_ci[0]:.1f}, {c.dan_ci[1]:.1f}]** | A3 P, VI-short | "
                    f"30.0 [{c.twin_ci[0]:.1f}, {c.twin_ci[1]:.1f}] | 3 / 3 | yes |")
    assert "| B |" not in text
    assert "No contrast" in to_pairs([], results_table(paths))
