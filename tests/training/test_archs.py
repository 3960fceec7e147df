"""The 33 rows as data: the paper's table, derived fields, arch files (JSON, TOML) and their errors
(``danctl train --list``: tests/cli/test_train.py)."""

from __future__ import annotations

import json

import pytest

from dan.errors import DanError
from dan.training import algorithms as alg
from dan.training.archs import (ARCHS, DEFAULT_SARSOP_TRIALS, DEFAULT_TEMPERATURE, ArchSpec, Stage, get_arch, load_arch_file,
                                spec_from_dict)

# The paper's table, cell for cell (id, task, architecture, V, F, P, C).
PAPER = """
A1|A|P|||VI*|
A2|A|DAN(P)|||VI*|
A3|A|P|||VI-short|
A4|A|DAN(P)|||VI-short|
A5|A|P|||VI-hom|
A6|A|DAN(P)|||VI-hom|
A7|A|P|||VI-short-hom|
A8|A|DAN(P)|||VI-short-hom|
B1|B|P|||SARSOP|
B2|B|F+P||HF-ml|VI|
B3|B|F+P||HF-bel|VI|
B4|B|DAN(F+P)||HF|VI|
C1|C|V+P|CNN||SARSOP|
C2|C|V+F+P|CNN|HF-ml|VI|
C3|C|V+F+P|CNN|HF-bel|VI|
C4|C|V+DAN(F+P)|CNN|HF|VI|
C5|C|DAN(V+F+P)|CNN|HF|VI|
C6|C|DAN(V+F+P)|CNN-f|f-HF|VI|
D1|D|V+F+P|CNN|HF-ml|VI-repl|
D2|D|V+F+P|CNN|HF-bel|VI-repl|
D3|D|V+F+P+C|CNN|HF-ml|VI|SM
D4|D|V+F+P+C|CNN|HF-bel|VI|SM
D5|D|V+F+P+C|CNN|HF-bel|VI|LSTM (C: trained alone, fully observed)
D6|D|V+F+P+C*|CNN|HF-bel|VI|LSTM (C*: trained alone behind fixed HF, VI)
D7|D|V+DAN(F+P)+C|CNN|HF|VI|LSTM
D8|D|V+DAN(F+P)+C*|CNN|HF|VI|LSTM
D9|D|V+DAN(F+P+C)|CNN|HF|VI|LSTM
D10|D|DAN(V+F+P+C)|CNN|HF|VI|LSTM
D11|D|DAN(V+F+P+C)|CNN-f|f-HF|VI|f-LSTM
U-A|A|unstructured CNN+LSTM||||
U-B|B|unstructured CNN+LSTM||||
U-C|C|unstructured CNN+LSTM||||
U-D|D|unstructured CNN+LSTM||||
"""


def test_the_table_is_the_papers():
    expected = [tuple(line.split("|")) for line in PAPER.strip().splitlines()]
    assert [s.columns() for s in ARCHS.values()] == expected
    assert len(ARCHS) == 33


@pytest.mark.parametrize("aid,transition,horizon,backup", [
    ("A1", "het", 200, "max"), ("A2", "het", 200, "softmax"), ("A3", "het", 25, "max"), ("A6", "hom", 200, "softmax"),
    ("A8", "hom", 25, "softmax"), ("B2", "het", "converge", "max"), ("B4", "hom", 76, "softmax"),
    ("D1", "het", "converge", "max"), ("D10", "hom", 76, "softmax"), ("B1", "het", None, "max"),
])
def test_planner_fields_follow_the_spec_planner_table(aid, transition, horizon, backup):
    s = ARCHS[aid]
    assert (s.transition, s.horizon, s.backup) == (transition, horizon, backup)


def test_training_structure_of_the_rows():
    assert ARCHS["C4"].frozen == frozenset("V") and ARCHS["C5"].frozen == frozenset()
    assert ARCHS["D7"].frozen == frozenset("VC") and ARCHS["D7"].reused == (("C", "D5"),)
    assert ARCHS["D8"].reused == (("C", "D6"),) and ARCHS["D8"].control_training == "behind_fixed"
    assert ARCHS["C1"].reused == (("P", "B1"),) and ARCHS["C1"].binarize == 0.5
    assert ARCHS["D9"].frozen == frozenset("V") and ARCHS["D3"].learned == frozenset("VFP")
    assert ARCHS["B3"].frozen == frozenset() and not ARCHS["B3"].e2e
    assert [st.name for st in ARCHS["D10"].curriculum] == ["certain", "subsets", "vision"]
    assert ARCHS["D10"].curriculum[0] == Stage("certain", "true_state", "bits")
    assert [st.observation for st in ARCHS["U-C"].curriculum] == ["image"]
    assert DEFAULT_TEMPERATURE == alg.SOFTMAX_TEMPERATURE
    assert ARCHS["B1"].sarsop_seconds > 0 and ARCHS["B4"].sarsop_seconds is None
    assert ARCHS["C1"].sarsop_trials == ARCHS["B1"].sarsop_trials == DEFAULT_SARSOP_TRIALS and ARCHS["B4"].sarsop_trials is None


@pytest.mark.parametrize("aid", list(ARCHS))
def test_every_row_round_trips_through_a_json_file(tmp_path, aid):
    p = tmp_path / f"{aid}.json"
    p.write_text(json.dumps(ARCHS[aid].to_dict()))
    assert load_arch_file(p) == ARCHS[aid]


def test_a_toml_file_of_the_same_fields(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text('id = "D10"\ntask = "D"\nvision = "cnn"\nfilter = "hf"\nplanner = "vi"\ncontrol = "lstm"\n'
                 'joint = "VFPC"\npretrained = "V"\n')
    assert load_arch_file(p) == ARCHS["D10"]
    p.write_text('base = "B4"\nid = "B4-short"\nhorizon = 25\ntemperature = 0.5\n')
    s = load_arch_file(p)
    assert (s.id, s.horizon, s.temperature, s.transition, s.joint) == ("B4-short", 25, 0.5, "hom", frozenset("FP"))
    p.write_text('base = "B3"\nid = "B3-dan"\nfilter = "hf"\njoint = "FP"\npretrained = ""\n')
    s = load_arch_file(p)   # derived fields follow the new regime
    assert (s.transition, s.horizon, s.backup, s.architecture) == ("hom", 76, "softmax", "DAN(F+P)")
    p.write_text('id = "U-X"\ntask = "B"\njoint = "U"\n[unstructured]\nn_conv = 4\nlstm = 256\n')
    s = load_arch_file(p)
    assert s.unstructured.n_conv == 4 and s.architecture == "unstructured CNN+LSTM"


@pytest.mark.parametrize("text,needle", [
    ('{"id": "X", "task": "B", "planner": "vi", "filter": "hf_bel", "colour": 1}', "unknown field 'colour'"),
    ('{"id": "X", "task": "E", "planner": "vi"}', "unknown task"),
    ('{"id": "X", "task": "B", "planner": "vi9", "filter": "hf"}', "planner must be one of"),
    ('{"id": "X", "task": "B", "planner": "sarsop", "joint": "P"}', "not differentiable"),
    ('{"id": "X", "task": "B", "planner": "vi", "filter": "hf_bel", "joint": "FP"}', "inside DAN(...) the filter is hf"),
    ('{"id": "X", "task": "B", "planner": "vi", "filter": "hf"}', "in-DAN filter"),
    ('{"id": "X", "task": "C", "planner": "vi", "filter": "hf_bel"}', "vision is required"),
    ('{"id": "X", "task": "A", "planner": "vi_star", "vision": "cnn"}', "vision is not allowed"),
    ('{"id": "X", "task": "D", "vision": "cnn", "filter": "hf_bel", "planner": "vi", "control": "lstm"}',
     "control_training"),
    ('{"id": "X", "task": "B", "planner": "vi", "filter": "hf", "joint": "FPQ"}', "letters of"),
    ('{"id": "X", "task": "B", "planner": "vi", "filter": "hf", "joint": "FP", "horizon": 0}', "horizon"),
    ('{"id": "X", "task": "B", "planner": "vi", "filter": "hf", "joint": "FP", "horizon": "converge"}', "fixed horizon"),
    ('{"id": "X", "task": "B", "planner": "vi_hom", "filter": "hf_bel", "transition": "het"}', "uses hom"),
    ('{"id": "X", "task": "B", "planner": "vi", "filter": "hf", "joint": "FP", "curriculum": '
     '[{"name": "s", "belief": "given", "observation": "image"}]}', "cannot observe"),
    ('{"id": "X", "task": "B", "planner": "vi", "filter": "hf", "joint": "FP", "curriculum": '
     '[{"name": "s", "belief": "true_state", "observation": "bits"}]}', "last curriculum stage"),
    ('{"base": "B1", "id": "X", "sarsop_trials": -1}', "sarsop_trials must be an integer"),
    ('{"base": "B1", "id": "X", "sarsop_trials": 2.5}', "sarsop_trials must be an integer"),
    ('{"base": "B4", "id": "X", "sarsop_trials": 10}', "sarsop_trials is for the SARSOP planner"),
    ('{"base": "Z9", "id": "X"}', "unknown architecture"),
    ('{"base": "B4"}', "its own id"),
    ('{"task": "B"}', "at least id and task"),
    ('{"id": "X", "task": "B", "joint": "U", "unstructured": {"n_conv": 0}}', "must be an integer in 1..32"),
    ('{"id": "X", "task": "B", "joint": "U", "unstructured": {"depth": 3}}', "unknown unstructured"),
    ('{"id": "X", "task": "B", "planner": "vi", "filter": "hf_bel", "reused": [["C", "D5"]]}', "reused"),
    ('[1, 2]', "top level"),
    ('{"id": "X", "task": ', "not valid JSON"),
])
def test_bad_arch_files_give_one_line(tmp_path, text, needle):
    p = tmp_path / "bad.json"
    p.write_text(text)
    with pytest.raises(DanError) as e:
        load_arch_file(p)
    msg = str(e.value)
    assert needle in msg and "\n" not in msg and msg.startswith(f"arch file {p}")


def test_bad_arch_file_paths(tmp_path):
    with pytest.raises(DanError, match="cannot read"):
        load_arch_file(tmp_path / "missing.json")
    (tmp_path / "a.yaml").write_text("id: X")
    with pytest.raises(DanError, match=r"\.json or \.toml"):
        load_arch_file(tmp_path / "a.yaml")
    (tmp_path / "b.toml").write_text("id = ")
    with pytest.raises(DanError, match="not valid TOML"):
        load_arch_file(tmp_path / "b.toml")


def test_specs_are_frozen_and_lookup_fails_in_one_line():
    with pytest.raises(Exception):
        ARCHS["B4"].task = "C"  # type: ignore[misc]
    with pytest.raises(DanError, match="unknown architecture 'Q1'"):
        get_arch("Q1")
    assert isinstance(spec_from_dict({"id": "x", "task": "A", "planner": "vi_short", "joint": "P"}), ArchSpec)
