"""The plan of `danctl reproduce` (dan/reproduce/plan.py, estimate.py) and the contrasts
(dan/eval/contrasts.py): no training here, so every test takes a second or less."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dan.errors import DanError
from dan.eval.contrasts import CONTRASTS, contrast
from dan.reproduce.estimate import estimate, measured_rates, phases
from dan.reproduce.plan import BLOCKS, INDEPENDENT_CAP, build_plan, parse_rows
from dan.training.train import admitted_regime
from dan.training.archs import ARCHS

ZOO = Path(__file__).resolve().parents[2] / "zoo"


def test_rows_parse_blocks_ids_and_all_in_table_order():
    assert parse_rows("all") == list(ARCHS)
    assert parse_rows("B") == ["B1", "B2", "B3", "B4"]
    assert parse_rows("U") == ["U-A", "U-B", "U-C", "U-D"]
    assert parse_rows("B4,a4,u-b,A") == ["A1", "A2", "A3", "A4", "A5", "A6", "A7", "A8", "B4", "U-B"]
    assert sum(len(v) for v in BLOCKS.values()) == len(ARCHS) == 33
    for bad in ("", "A4,", "E", "A4,B9", "all,,B"):
        with pytest.raises(DanError, match="--rows"):
            parse_rows(bad)


def test_every_reused_run_comes_first_and_each_vision_cnn_is_trained_once_per_seed(tmp_path):
    steps = build_plan(parse_rows("all"), 2, tmp_path, contrast_seeds=3)
    where = {s.out: i for i, s in enumerate(steps)}
    assert len(where) == len(steps)
    assert [s.name for s in steps[:33]] == [f"{r}__{'e2e' if ARCHS[r].joint else 'independent'}__s0" for r in ARCHS]
    for i, s in enumerate(steps):
        assert [row for row, _ in s.reuse] == [row for _, row in s.spec.reused]
        for row, path in s.reuse:
            assert where[path] < i and steps[where[path]].row == row and steps[where[path]].seed == s.seed
    trainers = [(s.vision, s.seed) for s in steps if s.trains_vision]
    assert len(trainers) == len(set(trainers)) == 2 * 3           # C's and D's CNN, seeds 0, 1, 2
    for s in steps:
        if s.vision is not None and not s.trains_vision:
            first = next(t for t in steps if t.trains_vision and t.vision == s.vision)
            assert where[first.out] < where[s.out]
    # seeds 0 and 1 of every row; seed 2 only of the contrasts' rows
    assert {s.row for s in steps if s.seed == 2} == {r for pair in CONTRASTS for r in pair}
    assert sum(s.seed == 1 for s in steps) == 33


def test_a_row_that_reuses_another_brings_it_in_first(tmp_path):
    steps = build_plan(["C1", "D7", "D8"], 1, tmp_path)
    assert [s.row for s in steps] == ["B1", "C1", "D5", "D7", "D6", "D8"]
    assert [s.why for s in steps] == ["needed by C1", "requested", "needed by D7", "requested", "needed by D8",
                                      "requested"]
    assert steps[1].reuse == (("B1", tmp_path / "B1__independent__s0"),)
    assert steps[1].trains_vision and steps[2].trains_vision and not steps[3].trains_vision


def test_a_prerequisite_is_trained_not_evaluated(tmp_path):
    """B1 trained on C1's image dataset serves C1's models; its row belongs to a plan that asks for it."""
    from dan.reproduce.run import status

    b1, c1 = build_plan(["C1"], 1, tmp_path)
    rates = measured_rates([ZOO])
    assert not b1.evaluated_here and estimate(b1, rates, 500).eval_cpu_s == 0
    assert c1.evaluated_here and estimate(c1, rates, 500).eval_cpu_s >= 500 * 60
    for st in (b1, c1):
        st.out.mkdir()
        (st.out / "config.json").write_text("{}")
        (st.out / "best.pt").write_bytes(b"")
        (st.out / "train.log").write_text("... run complete\n")
    assert status(b1, 500) == "done" and status(c1, 500) == "to evaluate"
    requested = build_plan(["B1"], 1, tmp_path)[0]
    assert requested.evaluated_here and status(requested, 500) == "to evaluate"


def test_full_scale_trains_a_and_b_at_the_paper_s_scale_and_caps_image_rows_on_a_cpu(tmp_path):
    cpu = {s.row: s.scale for s in build_plan(parse_rows("all"), 1, tmp_path, "full", "cpu")}
    gpu = {s.row: s.scale for s in build_plan(parse_rows("all"), 1, tmp_path, "full", "cuda")}
    for r in BLOCKS["A"] + BLOCKS["B"]:
        cap = INDEPENDENT_CAP if admitted_regime(ARCHS[r]) == "independent" else None   # their early stop never fires
        assert (cpu[r].envs, cpu[r].max_epochs, cpu[r].epoch_batches) == (None, cap, 100), r
    assert cpu["A3"].max_epochs == 30 and cpu["A4"].max_epochs is None
    for r in BLOCKS["C"] + BLOCKS["D"]:
        cap = INDEPENDENT_CAP if admitted_regime(ARCHS[r]) == "independent" else None
        assert cpu[r].max_epochs is not None and gpu[r].max_epochs == cap
    assert cpu["U-B"].search_grid is not None                      # the search reduced, and recorded
    small = {s.row: s.scale for s in build_plan(["A4"], 1, tmp_path, "reduced", train_envs=300,
                                                 overrides={"max_epochs": 2})}
    assert (small["A4"].envs, small["A4"].max_epochs) == (None, 2)  # no more envs than the dataset holds


def test_phases_are_the_ones_training_runs_for_every_row(tmp_path):
    from dan.training.controllers import controller_phase
    from dan.training.dan import build
    from dan.training.independent import independent_models

    for s in build_plan(parse_rows("all"), 1, tmp_path):
        net = build(s.spec, seed=0)
        want = (["vision-pretraining"] if s.trains_vision else []) + [n for n, _ in independent_models(net)]
        want += [controller_phase(net)] if controller_phase(net) else []
        want += [st.name for st in s.spec.curriculum] if s.spec.joint else []
        assert [p.name for p in phases(s)] == want, s.row


def test_estimates_use_the_throughput_measured_in_run_directories(tmp_path):
    rates = measured_rates([ZOO])
    assert ("B", "e2e-bits", "subsets") in rates and 0 < rates[("B", "e2e-bits", "subsets")] < 10
    steps = {s.row: s for s in build_plan(["A4", "B4"], 1, tmp_path, overrides={"max_epochs": 2})}
    b4, a4 = estimate(steps["B4"], rates, 500), estimate(steps["A4"], rates, 500)
    assert b4.basis == "measured" and a4.basis == "measured"            # zoo/ holds both
    without_a = {k: v for k, v in rates.items() if k[0] != "A"}
    assert estimate(steps["A4"], without_a, 500).basis == "benchmark"  # no A run measured: the benchmark's
    per_epoch = sum(rates[("B", "e2e-bits", st)] for st in ("observed", "certain", "subsets")) * 100
    assert b4.train_cpu_s == pytest.approx(2 * per_epoch)
    assert estimate(build_plan(["B1"], 1, tmp_path)[0], rates, 500).eval_cpu_s >= 500 * 60  # SARSOP's minute a world
    ua = build_plan(["U-A"], 1, tmp_path)[0]        # its stage is named "full" as A4's, at 400x A4's cost a batch
    assert ("A", "e2e-state", "full") in rates and estimate(ua, rates, 500).basis != "measured"
    assert estimate(ua, rates, 500).train_cpu_s > 3600              # A4's rate would make it minutes


def test_u_a_trains_capped_on_a_cpu_as_the_image_rows_and_to_its_early_stop_on_a_gpu(tmp_path):
    cpu = build_plan(["U-A", "U-B"], 1, tmp_path, "full", "cpu")
    gpu = build_plan(["U-A"], 1, tmp_path, "full", "cuda")
    ua, ub = cpu
    assert (ua.scale.max_epochs, ua.scale.epoch_batches, ua.scale.search_epochs) == (10, 20, 1)
    assert ua.scale.search_grid == "3:128,512:512,2048"           # N = 3 only: N = 5 doubles the cost
    assert ub.scale.max_epochs is None and gpu[0].scale.max_epochs is None


def _envs(successes: list[int]) -> dict[int, list[bool]]:
    return {e: [bool(s)] for e, s in enumerate(successes)}


def test_contrast_intervals_resample_environments_not_seeds():
    rng = np.random.default_rng(0)
    dan, twin = _envs(rng.random(200) < 0.8), _envs(rng.random(200) < 0.5)
    one = contrast("B4", "B3", {"B4": [dan], "B3": [twin]}, resamples=2000)
    three = contrast("B4", "B3", {"B4": [dan] * 3, "B3": [twin] * 3}, resamples=2000)
    # three identical seeds in the same 200 worlds hold no more evidence than one
    assert three.dan_ci == pytest.approx(one.dan_ci) and three.twin_ci == pytest.approx(one.twin_ci)
    assert one.holds and one.diff_ci[0] > 0 and not one.enough_seeds and three.enough_seeds
    close = contrast("B4", "B3", {"B4": [_envs([1] * 52 + [0] * 48)], "B3": [_envs([1] * 50 + [0] * 50)]},
                     resamples=2000)
    assert close.dan_success > close.twin_success and not close.holds   # better, but within the intervals
    same = contrast("B4", "B3", {"B4": [dan], "B3": [dan]}, resamples=2000)
    assert not same.holds and same.diff_ci == (0.0, 0.0)
    assert one.envs == 200 and one.dan_success == pytest.approx(100 * np.mean([v[0] for v in dan.values()]))


def test_a_run_directory_with_a_config_resumes_and_an_empty_place_starts_fresh(tmp_path):
    from dan.reproduce.run import ReproduceConfig, train_config

    cfg = ReproduceConfig(rows="B4", data=tmp_path / "data", out=tmp_path)
    step = build_plan(["B4"], 1, tmp_path)[0]
    assert train_config(cfg, step).resume is False
    step.out.mkdir()
    (step.out / "config.json").write_text("{}")
    tc = train_config(cfg, step)
    assert tc.resume is True and tc.out == step.out and tc.seed == 0 and tc.progress is False
