"""danctl table: rows from eval summaries, seeds merged with their spread, CSV = Markdown."""

from __future__ import annotations

import csv
import io
import json
import shutil

import pytest

from dan.errors import DanError
from dan.eval.evaluate import EvalConfig, evaluate
from dan.eval.table import results_table, to_csv, to_markdown


@pytest.fixture(scope="module")
def evals(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    evaluate(EvalConfig(policy="stay", task="B", envs=3, out=root / "ref_stay_B" / "eval_test500"))
    evaluate(EvalConfig(policy="optimal", task="A", envs=3, out=root / "ref_optimal_A" / "eval_test500"))
    for seed in (0, 1, 2):
        evaluate(EvalConfig(policy="random", task="B", envs=3, seed=seed, out=root / f"rand_s{seed}"))
    return root


def test_rows_sorted_by_task_with_seeds_merged(evals):
    rows = results_table(sorted(evals.iterdir()))
    assert [(r["task"], r["id"], r["seeds"]) for r in rows] == [("A", "optimal", 1), ("B", "random", 3), ("B", "stay", 1)]
    seeds = [json.loads((evals / f"rand_s{s}" / "summary.json").read_text()) for s in range(3)]
    rets = [s["mean_discounted_return"]["value"] for s in seeds]
    rnd = rows[1]
    assert rnd["mean_discounted_return"] == pytest.approx(sum(rets) / 3)
    mean = sum(rets) / 3
    assert rnd["mean_discounted_return_sd"] == pytest.approx((sum((x - mean) ** 2 for x in rets) / 2) ** 0.5)
    assert rows[2]["success_rate"] == 0.0 and rows[2]["mean_steps"] is None
    assert rows[0]["success_rate"] == 100.0 and rows[0]["eval_scale"] == "test500 3 envs × 1"


def test_markdown_and_csv_agree(evals):
    rows = results_table([evals / "ref_stay_B", evals / "rand_s0", evals / "rand_s1"])
    md = to_markdown(rows)
    lines = [ln for ln in md.splitlines() if ln.startswith("| B")]
    assert len(lines) == 2 and "± " in lines[0] and "always stay" in lines[1]
    table = list(csv.DictReader(io.StringIO(to_csv(rows))))
    assert [t["id"] for t in table] == ["random", "stay"] and table[0]["seeds"] == "2"
    assert float(table[1]["mean_discounted_return"]) == pytest.approx(rows[1]["mean_discounted_return"])


def test_bad_paths(tmp_path, evals):
    with pytest.raises(DanError, match="does not exist"):
        results_table([tmp_path / "nope"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(DanError, match="no eval results"):
        results_table([tmp_path / "empty"])
    bad = tmp_path / "bad"
    shutil.copytree(evals / "rand_s0", bad)
    (bad / "summary.json").write_text("{}")
    with pytest.raises(DanError, match="not a danctl eval summary"):
        results_table([bad])


def test_seeds_of_a_row_give_mean_sd_and_range(tmp_path):
    from tests.eval.synthetic import pattern, write_eval
    for seed, ones in enumerate((60, 70, 90)):
        write_eval(tmp_path, "A4", seed, pattern(100, ones))
    (row,) = results_table(sorted(tmp_path.iterdir()))
    assert row["seeds"] == 3 and row["success_rate"] == pytest.approx(220 / 3)
    assert row["success_rate_sd"] == pytest.approx(15.275, abs=1e-3) and row["success_rate_range"] == [60.0, 90.0]
    assert "| 73.3 ± 15.3 (60.0–90.0) |" in to_markdown([row])
    assert "| A4 | DAN(P), VI-short | 73.3 ± 15.3 (60.0–90.0) |" in to_markdown([row], "headline")
    (line,) = csv.DictReader(io.StringIO(to_csv([row])))
    assert (float(line["success_rate_min"]), float(line["success_rate_max"])) == (60.0, 90.0)
