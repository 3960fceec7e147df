"""The Cassandra .pomdp reader and writer: round trips, classic files, tolerance, limits
and a property-based fuzz test (a valid model or one DanError line, bounded time/memory)."""

from __future__ import annotations

import dataclasses
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given
from hypothesis import strategies as st

from dan.errors import DanError
from dan.expert import pomdp_io
from dan.expert.pomdp_io import PomdpModel, parse_pomdp, read_pomdp, write_pomdp
from tests.conftest import fuzz_settings


def shared_pomdp() -> Path | None:
    """``shared/pomdp`` beside the repository or any folder above it (the main checkout and the
    worktrees sit at different depths); None on a plain clone without it."""
    for up in Path(__file__).resolve().parents:
        if (up / "shared" / "pomdp" / "Tiger.pomdp").exists():
            return up / "shared" / "pomdp"
    return None


SHARED = shared_pomdp()
CLASSIC = Path(__file__).resolve().parents[1] / "data" / "pomdp"
needs_shared = pytest.mark.skipif(SHARED is None, reason="the classic files (shared/pomdp beside the repo) are absent")

# Tiger, written here from its definition (Kaelbling, Littman & Cassandra 1998) in the format's
# other spellings (indices, rows, matrices), so the reader is tested without the shared files.
TIGER_TEXT = """# tiger: 0 = tiger left, 1 = tiger right; actions listen, open-left, open-right
discount: 0.95
values: reward
states: 2
actions: listen open-left open-right
observations: 2
start: 0.5 0.5
T: listen
1 0
0 1
T: open-left uniform
T: open-right : 0
0.5 0.5
T: open-right : 1 : 0 0.5
T: open-right : 1 : 1 0.5
O: listen : 0
0.85 0.15
O: listen : 1 : 0 0.15
O: listen : 1 : 1 0.85
O: open-left
uniform
O: open-right uniform
R: listen : * : * : * -1
R: open-left : 0 : * : * -100
R: open-left : 1 : * : * 10
R: open-right : 0 : * : * 10
R: open-right : 1 : * : * -100
"""


def tiger() -> PomdpModel:
    T = np.stack([np.eye(2), np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
    Z = np.stack([np.array([[0.85, 0.15], [0.15, 0.85]]), np.full((2, 2), 0.5), np.full((2, 2), 0.5)])
    R = np.array([[-1.0, -100.0, 10.0], [-1.0, 10.0, -100.0]])
    return PomdpModel(T=T, Z=Z, R=R, gamma=0.95, b0=np.array([0.5, 0.5]))


HEAD = "discount: 0.9\nstates: 2\nactions: 1\nobservations: 1\n"
GOOD = HEAD + "T: 0 identity\nO: 0 uniform\nR: 0 : * : * : * 1\n"


def one_line_error(text: str) -> str:
    with pytest.raises(DanError) as e:
        parse_pomdp(text)
    msg = str(e.value)
    assert "\n" not in msg and msg, msg
    return msg


def test_tiger_from_its_definition():
    m = parse_pomdp(TIGER_TEXT)
    ref = tiger()
    for f in ("T", "Z", "R", "b0"):
        np.testing.assert_array_equal(getattr(m, f), getattr(ref, f))
    assert m.actions == ("listen", "open-left", "open-right") and m.gamma == 0.95


def test_write_read_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(1)
    T = rng.dirichlet(np.ones(4), size=(2, 4))
    Z = rng.dirichlet(np.ones(3), size=(2, 4))
    R = rng.normal(size=(4, 2))
    for model in (tiger(), PomdpModel(T=T, Z=Z, R=R, gamma=0.9, b0=np.array([0.1, 0.2, 0.3, 0.4]))):
        path = tmp_path / "x.pomdp"
        write_pomdp(path, model, comment="round trip")
        back = read_pomdp(path)
        for f in ("T", "Z", "R", "b0"):
            np.testing.assert_array_equal(getattr(back, f), getattr(model, f))
        assert back.gamma == model.gamma


def test_a_file_that_declared_counts_writes_counts_back(tmp_path):
    """Read from ``states: 16`` the names are "0".."15": numbers, not identifiers. Writing them as
    names ("states: 0 1 2 ...") gave a file other readers refuse (SARSOP: "Bad number of states"), so
    the writer declares the count; real names are still written as names."""
    m = read_pomdp(CLASSIC / "4x4.95.pomdp")
    write_pomdp(tmp_path / "x.pomdp", m)
    head = (tmp_path / "x.pomdp").read_text().splitlines()
    assert "states: 16" in head and "actions: N0 S0 E0 W0" in head and "observations: nothing goal" in head
    back = read_pomdp(tmp_path / "x.pomdp")
    np.testing.assert_array_equal(back.T, m.T)
    named = dataclasses.replace(tiger(), actions=("listen", "open-left", "open-right"))
    write_pomdp(tmp_path / "t.pomdp", named)
    assert "actions: listen open-left open-right" in (tmp_path / "t.pomdp").read_text().splitlines()


@needs_shared
def test_reads_classic_files():
    m = read_pomdp(SHARED / "Tiger.pomdp")
    ref = tiger()
    for f in ("T", "Z", "R", "b0"):
        np.testing.assert_allclose(getattr(m, f), getattr(ref, f))
    assert m.actions == ("listen", "open-left", "open-right")
    hall = read_pomdp(SHARED / "Hallway.pomdp")
    assert hall.T.shape == (5, 60, 60) and hall.Z.shape == (5, 60, 21) and hall.gamma == 0.95
    np.testing.assert_allclose(hall.T.sum(2), 1, atol=1e-12)


# --- tolerance: renormalise what other tools read, refuse real errors ----------------------------

def test_six_decimal_rows_are_renormalised():
    # 0.166667 x 3 + 0.5 = 1.000001: outside 1e-6, inside the reference parser's 1e-5.
    text = HEAD.replace("states: 2", "states: 4") + (
        "T: 0 : 0\n0.166667 0.166667 0.166667 0.5\nT: 0 : 1 : 1 1\nT: 0 : 2 : 2 1\nT: 0 : 3 : 3 1\n"
        "O: 0 uniform\nstart: 0.333333 0.333333 0.333333 0\nR: 0 : * : * : * 1\n")
    m = parse_pomdp(text)
    np.testing.assert_allclose(m.T.sum(2), 1, atol=1e-15)
    assert m.T[0, 0, 3] == pytest.approx(0.5 / 1.000001, abs=1e-15)
    assert m.b0.sum() == pytest.approx(1, abs=1e-15) and m.b0[3] == 0


@pytest.mark.parametrize("row,needle", [
    ("0.5 0.49", "sums to 0.99, not 1 (tolerance 1e-05)"),
    ("0.5 0.50002", "sums to 1.00002, not 1"),
    ("1.2 -0.2", "T[0, 0, 1] is a negative probability"),
    ("0 0", "sums to 0, not 1"),
])
def test_real_errors_are_refused(row, needle):
    msg = one_line_error(HEAD + f"T: 0 : 0\n{row}\nT: 0 : 1 : 1 1\nO: 0 uniform\n")
    assert needle in msg and "T[0, 0" in msg


def test_sum_message_prints_enough_digits():
    from dan.expert.pomdp_io import validate_model

    m = tiger()
    T = m.T.copy()
    T[0, 0] = [1.000002, 0.0]
    with pytest.raises(DanError, match=r"sums to 1\.000002, not 1"):
        validate_model(T, m.Z, m.R, m.gamma, m.b0)


# --- limits: sizes, digits, b0, encoding ---------------------------------------------------------

@pytest.mark.parametrize("text,needle", [
    ("discount: 0.9\nstates: 1000000000\nactions: 1\nobservations: 1\n", "over the limit of 65536"),
    ("discount: 0.9\nstates: 100000\n", "over the limit"),
    ("discount: 0.9\nstates: 12000\nactions: 1\nobservations: 1\nT: 0 identity\n", "dense entries, over the reader's limit"),
    ("discount: 0.9\nstates: 3000\nactions: 2\nobservations: 2\nstart: uniform\n", "over the reader's limit"),
    ("discount: 0.9\nstates: 0\nactions: 1\nobservations: 1\n", "states: 0; a model needs at least one"),
    ("discount: 0.9\nstates: 2\nactions: 0\nobservations: 1\n", "actions: 0"),
    ("discount: 0.9\nstates: \u00b2\nactions: 1\nobservations: 1\n", "neither a count (ASCII digits) nor a name"),
    ("discount: 0.9\nstates: \u0663\nactions: 1\nobservations: 1\n", "neither a count"),   # Arabic-Indic 3
    (HEAD + "T: 0 : \u00b9 : 0 1\n", "unknown state"),
    (HEAD + "T: 0 identity\nO: 0 uniform\nstart include:\n", "leaves no state"),
    (HEAD + "T: 0 identity\nO: 0 uniform\nstart include: \nR: 0 : * : * : * 1\n", "leaves no state"),
    (HEAD + "T: 0 identity\nO: 0 uniform\nstart exclude: 0 1\n", "leaves no state"),
    (HEAD + "T: 0 identity\nO: 0 uniform\nstart: nan nan\n", "expected a number, got 'nan'"),
    (HEAD + "T: 0 identity\nO: 0 uniform\nstart: 0.5 inf\n", "expected a number, got 'inf'"),
    (HEAD + "T: 0 identity\nO: 0 uniform\nstart: 1e999 0\n", "numbers must be finite"),
    (HEAD + "T: 0 identity\nO: 0 uniform\nstart: 1_0 0\n", "expected a number"),
    (HEAD + "T: 0 identity\nO: 0 uniform\nstart: 0.5\n", "expected 2 numbers"),
    ("discount: 0.9\nstates: a a\nactions: 1\nobservations: 1\n", "declared twice"),
    ("discount: 0.9\nstates: " + "s " * 70000 + "\n", "more than 65536 names"),
    (HEAD.replace("states: 2", "states: 1000") + "T: * : * : * 0.5\n" * 200, "write more than"),
    ("discount: 2\nstates: 1\nactions: 1\nobservations: 1\nT: 0 identity\nO: 0 uniform\n", "discount must be in"),
])
def test_item_11_limits_and_bad_input(text, needle):
    t0 = time.process_time()
    assert needle in one_line_error(text)
    assert time.process_time() - t0 < 2.0


def test_files_over_the_size_limit_and_not_utf8(tmp_path, monkeypatch):
    p = tmp_path / "x.pomdp"
    p.write_bytes(GOOD.encode() + b"# caf\xe9\n")
    with pytest.raises(DanError, match="is not UTF-8 text"):
        read_pomdp(p)
    monkeypatch.setattr(pomdp_io, "MAX_FILE_BYTES", 50)
    p.write_text(GOOD)
    with pytest.raises(DanError, match="over the .pomdp reader's limit of 50"):
        read_pomdp(p)
    with pytest.raises(DanError, match="cannot read"):
        read_pomdp(tmp_path / "missing.pomdp")


def test_a_93_byte_file_with_a_billion_states_is_refused_quickly(tmp_path):
    p = tmp_path / "big.pomdp"
    p.write_text("discount: 0.95\nvalues: reward\nstates: 1000000000\nactions: 2\nobservations: 2\nstart: uniform\n")
    tracemalloc.start()
    t0 = time.process_time()
    with pytest.raises(DanError, match="over the limit"):
        read_pomdp(p)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert time.process_time() - t0 < 1.0 and peak < 5e6


def test_old_malformed_cases_still_refused(tmp_path):
    bad = tmp_path / "bad.pomdp"
    bad.write_text("discount: 0.9\nstates: 2\nactions: 1\nobservations: 1\nT: 0 : 0 : 5 1.0\n")
    with pytest.raises(DanError, match="malformed .pomdp file.*unknown state"):
        read_pomdp(bad)
    bad.write_text("discount: 0.9\nstates: 2\nactions: 1\nobservations: 1\nT: 0\n1 0 0 1\nO: 0\n1 x\n")
    with pytest.raises(DanError, match="expected a number"):
        read_pomdp(bad)


# --- property-based fuzz: a valid model or one DanError line, never anything else --------------

# Peak memory allowed for one parse: the dense tables at the limit, a few temporaries of them,
# and the tokens of the (small) text.
MEMORY_LIMIT = 4 * 8 * pomdp_io.MAX_CELLS
TIME_LIMIT = 5.0

_counts = st.one_of(st.integers(0, 5).map(str), st.sampled_from(
    ["1000000000", "65537", "3000", "\u00b2", "\u0663", "-1", "1e3", "01", "a b c", "x y", "2 2"]))
_numbers = st.one_of(st.sampled_from(["0", "1", "0.5", "0.166667", "1.000001", "-0.5", "nan", "inf", "-inf",
                                      "1e999", "1_0", ".5", "5.", "1e-5", "+1"]),
                     st.floats(allow_nan=True, allow_infinity=True).map(repr))
_index = st.one_of(st.integers(0, 6).map(str), st.just("*"), st.sampled_from(["a", "b", "\u00b9", "99999999999"]))
_token = st.one_of(_numbers, _index, st.sampled_from(
    [":", "T:", "O:", "R:", "start:", "start", "include", "exclude", "include:", "uniform", "identity",
     "discount:", "values:", "cost", "reward", "states:", "actions:", "observations:", "#", "\n"]),
    st.text(max_size=4))


@st.composite
def pomdp_texts(draw) -> str:
    """A file built line by line from the format's pieces, or a valid file (Tiger, a 2-state one);
    then up to three token-level edits (insert, delete or replace a token)."""
    base = draw(st.integers(0, 2))
    if base == 0:
        lines = [f"discount: {draw(_numbers)}" if draw(st.booleans()) else "discount: 0.9"]
        if draw(st.booleans()):
            lines.append(f"values: {draw(st.sampled_from(['reward', 'cost', 'x']))}")
        for key in ("states", "actions", "observations"):
            if draw(st.integers(0, 9)):
                lines.append(f"{key}: {draw(st.one_of(st.integers(1, 3).map(str), _counts))}")
        for _ in range(draw(st.integers(0, 8))):
            kind = draw(st.sampled_from(["T", "O", "R", "start", "start include", "start exclude"]))
            if kind.startswith("start "):
                lines.append(f"{kind}: " + " ".join(draw(st.lists(_index, max_size=4))))
            elif kind == "start":
                tail = draw(st.one_of(st.just("uniform"), st.lists(_numbers, max_size=6).map(" ".join)))
                lines.append(f"start: {tail}")
            else:
                idx = " : ".join(draw(st.lists(_index, min_size=1, max_size=4 if kind == "R" else 3)))
                tail = draw(st.one_of(st.sampled_from(["uniform", "identity"]),
                                      st.lists(_numbers, max_size=8).map(" ".join)))
                lines.append(f"{kind}: {idx} {tail}")
        text = "\n".join(lines) + "\n"
    else:
        text = TIGER_TEXT if base == 1 else GOOD
    tokens = text.replace("\n", " \n ").split(" ")
    for _ in range(draw(st.integers(0, 3))):
        at = draw(st.integers(0, len(tokens)))
        edit = draw(st.sampled_from(["insert", "delete", "replace"]))
        if edit == "insert":
            tokens.insert(at, draw(_token))
        elif at < len(tokens):
            if edit == "delete":
                del tokens[at]
            else:
                tokens[at] = draw(_token)
    return " ".join(tokens)


def _check_one(text: str) -> None:
    tracemalloc.start()
    t0 = time.process_time()
    try:
        m = parse_pomdp(text)
    except DanError as e:
        msg = str(e)
        assert msg and "\n" not in msg, repr(msg)
    else:
        assert isinstance(m, PomdpModel)
        assert np.isfinite(m.b0).all() and abs(m.b0.sum() - 1) < 1e-9
        assert np.allclose(m.T.sum(2), 1) and np.allclose(m.Z.sum(2), 1) and 0 < m.gamma <= 1
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert time.process_time() - t0 < TIME_LIMIT
    assert peak < MEMORY_LIMIT, peak


@fuzz_settings(300, suppress_health_check=[HealthCheck.too_slow])
@given(pomdp_texts())
def test_fuzz_structured_files(text):
    _check_one(text)


@fuzz_settings(150)
@given(st.one_of(st.text(max_size=200), st.lists(_token, max_size=40).map(" ".join)))
def test_fuzz_arbitrary_text(text):
    _check_one(text)


@fuzz_settings(60)
@given(st.binary(max_size=120), st.integers(0, len(GOOD)))
def test_fuzz_bytes_in_a_valid_file(tmp_path_factory, junk, at):
    p = tmp_path_factory.mktemp("fuzz") / "x.pomdp"
    raw = GOOD.encode()
    p.write_bytes(raw[:at] + junk + raw[at:])
    try:
        m = read_pomdp(p)
    except DanError as e:
        assert "\n" not in str(e)
    else:
        assert isinstance(m, PomdpModel)


# --- a classic model at its real size: Tag (Pineau, Gordon & Thrun 2003) ------------------------

def tag_text() -> str:
    """Tag written as the classic file is: 29 cells (a 10 x 2 corridor and a 3 x 3 room above
    columns 5-7), the robot's cell x the opponent's (or "tagged"): 870 states, 5 actions, 30
    observations (the robot's cell, or "seen" when they share it); sparse ``T: a : s : s' p``
    lines, ``O: * : s' : o 1`` lines and wildcard reward lines (``R: a : * : * : * v``)."""
    cells = [(r, c) for r in range(2) for c in range(10)] + [(r, c) for r in range(2, 5) for c in range(5, 8)]
    at = {rc: i for i, rc in enumerate(cells)}
    moves = {"north": (1, 0), "south": (-1, 0), "east": (0, 1), "west": (0, -1)}

    def step(i: int, d: tuple[int, int]) -> int:
        r, c = cells[i]
        return at.get((r + d[0], c + d[1]), i)

    n = len(cells)
    state = {(rb, op): f"s{rb}x{op}" for rb in range(n) for op in range(n + 1)}   # op == n: tagged
    lines = ["# Tag, robot cell x opponent cell (or tagged)", "discount: 0.95", "values: reward",
             "states: " + " ".join(state.values()), "actions: " + " ".join([*moves, "tag"]),
             "observations: " + " ".join([f"o{i}" for i in range(n)] + ["seen"]), "start: uniform"]
    for rb in range(n):
        for op in range(n + 1):
            s = state[rb, op]
            if op == n:                                        # tagged: absorbing
                lines.append(f"T: * : {s} : {s} 1.0")
                continue
            # the opponent moves away from the robot with probability 0.8 (its away moves
            # shared equally), else stays
            away = [step(op, d) for d in moves.values()
                    if abs(cells[step(op, d)][0] - cells[rb][0]) + abs(cells[step(op, d)][1] - cells[rb][1])
                    > abs(cells[op][0] - cells[rb][0]) + abs(cells[op][1] - cells[rb][1])]
            nxt = {op: 0.2 if away else 1.0}
            for o2 in away:
                nxt[o2] = nxt.get(o2, 0.0) + 0.8 / len(away)
            for a, d in [*moves.items(), ("tag", (0, 0))]:
                if a == "tag" and op == rb:
                    lines.append(f"T: tag : {s} : {state[rb, n]} 1.0")
                    continue
                rb2 = step(rb, d) if a != "tag" else rb
                for o2, p in nxt.items():
                    lines.append(f"T: {a} : {s} : {state[rb2, o2]} {p:.6f}")
    for (rb, op), s in state.items():
        lines.append(f"O: * : {s} : {'seen' if op == rb else f'o{rb}'} 1.0")
    lines += ["R: * : * : * : * -1", "R: tag : * : * : * -10"]
    lines += [f"R: tag : {state[i, i]} : * : * 10" for i in range(n)]
    lines += [f"R: * : {state[i, n]} : * : * 0" for i in range(n)]
    return "\n".join(lines) + "\n"


def test_a_classic_file_with_wildcard_rewards_reads_and_solves(tmp_path):
    """Tag at its real size (~0.4 MB; its reward lines would expand to 1.4e8 entries of a dense
    (A, S, S, O) table, but write R(s, a) only) reads in seconds of CPU and solves to valid bounds."""
    p = tmp_path / "tag.pomdp"
    p.write_text(tag_text())
    assert 300_000 < p.stat().st_size < 600_000
    t0 = time.process_time()                       # CPU time: the same on a loaded machine
    m = read_pomdp(p)
    assert time.process_time() - t0 < 5.0
    assert (len(m.b0), m.T.shape[0], m.Z.shape[2]) == (870, 5, 30)
    tag, colocated, tagged = 4, m.states.index("s3x3"), m.states.index("s3x29")
    assert m.R[colocated, tag] == 10 and m.R[m.states.index("s3x4"), tag] == -10
    assert m.R[colocated, 0] == -1 and m.R[tagged, tag] == 0 and m.R[tagged, 0] == 0
    from dan.expert.pointbased import solve_pomdp
    sol = solve_pomdp(m.T, m.Z, m.R, m.gamma, m.b0, time_limit=1.0, clock="cpu")
    # Every step before the tag costs at least 1 and the tag pays 10: V(b0) < 10, and a policy
    # never tags blindly forever: above -1 / (1 - γ) = -20.
    assert -20 < sol.lower_bound <= sol.upper_bound < 10, (sol.lower_bound, sol.upper_bound)


def test_reward_lines_over_s_prime_and_o_are_counted_as_the_dense_table_they_fill():
    """One line that depends on s' makes every reward line write the dense (A, S, S, O) table:
    the limit counts them so there, and refuses before allocating."""
    head = "discount: 0.9\nstates: 100\nactions: 4\nobservations: 40\nT: * identity\nO: * uniform\n"
    cheap = head + "R: * : * : * : * 1\n" * 3000            # 3000 x A*S = 1.2e6 entries: reads
    assert parse_pomdp(cheap).R.shape == (100, 4)
    t0 = time.process_time()
    assert "dense reward table" in one_line_error(cheap + "R: 0 : 0 : 1 : * 2\n")   # 3000 x 1.6e6
    assert time.process_time() - t0 < 2.0
