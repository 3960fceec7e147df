"""Cassandra ``.pomdp`` files: read any (wildcards, names, identity/uniform, rows and matrices)
and write ours, so that our bounds can be checked against other solvers (SARSOP, pomdp-solve).

Conventions of the format: ``T: a : s : s' p`` is P(s' | s, a); ``O: a : s' : o p`` is
P(o | s', a) (the observation follows the action); ``R: a : s : s' : o v``. We reduce rewards to
the expected R(s, a) = sum_{s', o} T O R, which is all a solver needs. Later lines override
earlier ones, as in the reference parser.

A file is untrusted input: the reader refuses, in one ``DanError`` line and before allocating
anything large, a file over ``MAX_FILE_BYTES``, a count over ``MAX_COUNT``, a model whose dense
tables (T and Z) would exceed ``MAX_CELLS`` entries, and lines that together write more than
``MAX_WORK`` table entries. What a line writes is counted as the reader really stores it: a
reward line whose s' and o are both wildcards, with one value (``R: a : * : * : * v``, the common
form), writes R(s, a) only, so it counts its (a, s) entries, not the A*S*S*O it would expand to;
only where some reward depends on s' or o are all reward lines expanded, and counted so, over
the dense (A, S, S, O) table. Counts and indices are ASCII digits only, numbers are finite decimal
literals, names follow Cassandra's lexer (an ASCII letter, then letters, digits, ``_`` or ``-``).

Tolerance (common practice): a probability row (of T, O or the start belief) whose sum is within
``READ_TOL`` = 1e-5 of 1 -- the tolerance of Cassandra's reference parser (``EPSILON`` in
pomdp-solve's ``parser.y``), so files written with 6 decimals such as 0.166667 x 3 + 0.5 read --
is renormalised to sum to 1; a row further off, or with a negative entry, is refused.
"""

from __future__ import annotations

import gzip
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dan.errors import DanError

PROB_TOL = 1e-6      # what solvers accept from code (learned models: float32 rows sum to 1 +- 1e-7)
READ_TOL = 1e-5      # what the reader renormalises (Cassandra's parser.y EPSILON)
MAX_FILE_BYTES = 16 * 2**20   # 16 MiB: a 1,400-state navigation export is ~0.5 MiB
MAX_COUNT = 2**16             # states, actions or observations
MAX_CELLS = 2**24             # A*S*S + A*S*O dense entries (128 MiB of float64)
MAX_WORK = 2**27              # entries written by all lines together (a few seconds of numpy)

_INT = re.compile(r"[0-9]+")
_NUM = re.compile(r"[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?")
_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_\-]*")


@dataclass(frozen=True, eq=False)
class PomdpModel:
    """A finite POMDP: T[a, s, s'], Z[a, s', o], R[s, a], discount, initial belief."""

    T: np.ndarray
    Z: np.ndarray
    R: np.ndarray
    gamma: float
    b0: np.ndarray
    states: tuple[str, ...] = field(default=())
    actions: tuple[str, ...] = field(default=())
    observations: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        validate_model(self.T, self.Z, self.R, self.gamma, self.b0)


def validate_model(T: np.ndarray, Z: np.ndarray, R: np.ndarray, gamma: float, b0: np.ndarray) -> None:
    """DanError (one line) on mismatched shapes or probabilities that do not sum to one."""
    if T.ndim != 3 or T.shape[1] != T.shape[2]:
        raise DanError(f"T must be (A, S, S), got {T.shape}")
    A, S, _ = T.shape
    if Z.ndim != 3 or Z.shape[:2] != (A, S):
        raise DanError(f"Z must be (A={A}, S={S}, O), got {Z.shape}")
    if R.shape != (S, A):
        raise DanError(f"R must be (S={S}, A={A}), got {R.shape}")
    if b0.shape != (S,):
        raise DanError(f"initial belief must have {S} entries, got {b0.shape}")
    if not 0.0 < gamma <= 1.0:
        raise DanError(f"discount must be in (0, 1], got {gamma}")
    if S == 0 or A == 0 or Z.shape[2] == 0:
        raise DanError(f"a model needs at least one state, action and observation, got {(S, A, Z.shape[2])}")
    if not (np.isfinite(T).all() and np.isfinite(Z).all()):
        raise DanError("T and Z must be finite")
    for name, arr, axis in (("T", T, 2), ("Z", Z, 2)):
        if (arr < -PROB_TOL).any():
            raise DanError(f"{name} has negative probabilities")
        sums = arr.sum(axis)
        bad = np.argwhere(np.abs(sums - 1) > PROB_TOL)
        if len(bad):
            a, s = bad[0]
            raise DanError(f"{name}[action {a}, state {s}] sums to {sums[a, s]:.12g}, not 1 "
                           f"(tolerance {PROB_TOL:g})")
    if not (np.isfinite(T).all() and np.isfinite(Z).all() and np.isfinite(R).all()):
        raise DanError("T, Z and R must be finite")
    if not np.isfinite(b0).all():
        raise DanError("initial belief must be finite")
    if (b0 < -PROB_TOL).any() or abs(b0.sum() - 1) > PROB_TOL:
        raise DanError(f"initial belief sums to {b0.sum():.12g}, not 1 (tolerance {PROB_TOL:g})")


_KEYS = ("discount", "values", "states", "actions", "observations", "start", "T", "O", "R")


class _Tokens:
    def __init__(self, text: str, path: str):
        text = re.sub(r"#[^\n]*", "", text)
        text = text.replace(":", " : ")
        self.tok = text.split()
        self.i = 0
        self.path = path

    def err(self, msg: str) -> DanError:
        return DanError(f"malformed .pomdp file {self.path}: {msg} (near token {self.i})")

    def bad(self, msg: str) -> DanError:
        """An error found after parsing (no token to point at)."""
        return DanError(f"malformed .pomdp file {self.path}: {msg}")

    def peek(self) -> str | None:
        return self.tok[self.i] if self.i < len(self.tok) else None

    def next(self) -> str:
        if self.i >= len(self.tok):
            raise self.err("unexpected end of file")
        self.i += 1
        return self.tok[self.i - 1]

    def colon(self) -> None:
        if self.next() != ":":
            raise self.err("expected ':'")

    def at_key(self) -> bool:
        t = self.peek()
        return t is None or (t in _KEYS and self.i + 1 < len(self.tok) and self.tok[self.i + 1] == ":") or \
            (t == "start" and self.i + 1 < len(self.tok) and self.tok[self.i + 1] in ("include", "exclude"))

    def numbers(self, n: int) -> np.ndarray:
        if n > len(self.tok) - self.i:
            raise self.err(f"expected {n} numbers, the file has only {len(self.tok) - self.i} tokens left")
        out = self.tok[self.i:self.i + n]
        for t in out:
            if not _NUM.fullmatch(t):
                raise self.err(f"expected a number, got {t[:40]!r}")
        self.i += n
        arr = np.array(out, dtype=float)
        if not np.isfinite(arr).all():          # e.g. 1e999
            raise self.err("numbers must be finite")
        return arr


def _names(tk: _Tokens, key: str) -> tuple[int, tuple[str, ...]]:
    first = tk.next()
    if _INT.fullmatch(first) and tk.at_key():
        if len(first) > 6 or int(first) > MAX_COUNT:
            raise tk.err(f"{key}: {first[:12]} is over the limit of {MAX_COUNT}")
        n = int(first)
        if n == 0:
            raise tk.err(f"{key}: 0; a model needs at least one")
        return n, tuple(str(i) for i in range(n))
    tk.i -= 1
    names: list[str] = []
    while not tk.at_key():
        t = tk.next()
        if not _NAME.fullmatch(t):
            raise tk.err(f"{key}: {t[:40]!r} is neither a count (ASCII digits) nor a name "
                         "(an ASCII letter, then letters, digits, _ or -)")
        names.append(t)
        if len(names) > MAX_COUNT:
            raise tk.err(f"{key}: more than {MAX_COUNT} names")
    if not names:
        raise tk.err(f"{key}: no count or names")
    if len(set(names)) != len(names):
        raise tk.err(f"{key}: a name is declared twice")
    return len(names), tuple(names)


def _renormalise(arr: np.ndarray, what: str, tk: _Tokens) -> np.ndarray:
    """Rows within READ_TOL of summing to 1 are divided by their sum, in place; others are
    refused. Rows already within 1e-9 stay bit-exact (so write -> read round-trips exactly)."""
    neg = np.argwhere(np.atleast_1d(arr < 0))
    if len(neg):
        raise tk.bad(f"{what}[{', '.join(map(str, neg[0]))}] is a negative probability")
    sums = arr.sum(-1)
    off = np.abs(sums - 1)
    bad = np.argwhere(np.atleast_1d(off > READ_TOL))
    if len(bad):
        row = tuple(bad[0]) if arr.ndim > 1 else ()
        where = "[" + ", ".join(map(str, row)) + "]" if row else ""
        raise tk.bad(f"{what}{where} sums to {float(sums[row]):.12g}, not 1 (tolerance {READ_TOL:g})")
    fix = off > 1e-9
    if arr.ndim == 1:
        return arr / sums if fix else arr
    arr[fix] /= sums[fix][:, None]
    return arr


def read_pomdp(path: str | Path) -> PomdpModel:
    """Parse a Cassandra ``.pomdp`` file, or a gzip-compressed one (name ending ``.gz``, as the
    classic problem sets are distributed); DanError naming the problem if it is malformed, too
    large (see the module's limits) or not UTF-8 text."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise DanError(f"{path} is {size} bytes, over the .pomdp reader's limit of {MAX_FILE_BYTES}")
        if path.suffix == ".gz":
            with gzip.open(path, "rb") as f:
                data = f.read(MAX_FILE_BYTES + 1)      # never more than the limit, whatever it inflates to
        else:
            data = path.read_bytes()
    except OSError as e:
        raise DanError(f"cannot read {path}: {e.strerror or e}") from None
    except EOFError:
        raise DanError(f"cannot read {path}: truncated gzip data") from None
    if len(data) > MAX_FILE_BYTES:            # it grew since stat
        raise DanError(f"{path} is over the .pomdp reader's limit of {MAX_FILE_BYTES} bytes")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise DanError(f"{path} is not UTF-8 text (byte {e.start})") from None
    return parse_pomdp(text, str(path))


def parse_pomdp(text: str, path: str = "<string>") -> PomdpModel:
    """Parse the text of a ``.pomdp`` file (``path`` only names it in errors)."""
    if len(text) > MAX_FILE_BYTES:
        raise DanError(f"{path} is over the .pomdp reader's limit of {MAX_FILE_BYTES} bytes")
    tk = _Tokens(text, path)
    gamma, values = None, "reward"
    S = A = O = None
    snames = anames = onames = ()
    T = Z = None
    b0 = None
    rspecs = []
    work = [0]
    r_work = [0, 0]       # what the reward lines were charged, and would write over a dense (A, S, S, O) table

    def charge(n: int) -> None:
        work[0] += n
        if work[0] > MAX_WORK:
            raise tk.err(f"its lines write more than {MAX_WORK} table entries in all (the reader's limit)")

    def index(tok: str, names: tuple[str, ...], what: str) -> slice | int:
        if tok == "*":
            return slice(None)
        if tok in names:
            return names.index(tok)
        if _INT.fullmatch(tok) and len(tok) <= 6 and int(tok) < len(names):
            return int(tok)
        raise tk.err(f"unknown {what} {tok[:40]!r}")

    def size(*idx) -> int:
        n = 1
        for i, full in idx:
            n *= full if isinstance(i, slice) else 1
        return n

    while tk.peek() is not None:
        key = tk.next()
        if key == "start" and tk.peek() in ("include", "exclude"):
            mode = tk.next()
            tk.colon()
            if S is None:
                raise tk.err("start before states")
            mask = np.zeros(S, bool)
            while not tk.at_key():
                i = index(tk.next(), snames, "state")
                charge(size((i, S)))
                mask[i] = True
            mask = mask if mode == "include" else ~mask
            if not mask.any():
                raise tk.err(f"start {mode}: leaves no state in the initial belief")
            b0 = mask / mask.sum()
            continue
        if key not in _KEYS:
            raise tk.err(f"unknown keyword {key[:40]!r}")
        tk.colon()
        if key == "discount":
            gamma = float(tk.numbers(1)[0])
        elif key == "values":
            values = tk.next()
            if values not in ("reward", "cost"):
                raise tk.err(f"values must be reward or cost, got {values[:40]!r}")
        elif key in ("states", "actions", "observations"):
            if T is not None:
                raise tk.err(f"{key} declared again after the tables began")
            n, names = _names(tk, key)
            if key == "states":
                S, snames = n, names
            elif key == "actions":
                A, anames = n, names
            else:
                O, onames = n, names
        else:
            if S is None or A is None or O is None:
                raise tk.err(f"{key} before states, actions and observations are declared")
            if T is None:
                cells = A * S * (S + O)
                if cells > MAX_CELLS:
                    raise tk.err(f"{S} states, {A} actions and {O} observations need {cells} dense entries, "
                                 f"over the reader's limit of {MAX_CELLS}")
                T, Z = np.zeros((A, S, S)), np.zeros((A, S, O))
            if key == "start":
                t = tk.next()
                if t == "uniform":
                    b0 = np.full(S, 1.0 / S)
                elif t in snames and tk.at_key():
                    b0 = np.zeros(S)
                    b0[snames.index(t)] = 1.0
                else:
                    tk.i -= 1
                    b0 = tk.numbers(S)
            elif key in ("T", "O"):
                arr, n_last, last_names = (T, S, snames) if key == "T" else (Z, O, onames)
                a = index(tk.next(), anames, "action")
                if tk.peek() == ":":
                    tk.colon()
                    s = index(tk.next(), snames, "state")
                    if tk.peek() == ":":
                        tk.colon()
                        s2 = index(tk.next(), last_names, "observation" if key == "O" else "state")
                        charge(size((a, A), (s, S), (s2, n_last)))
                        arr[a, s, s2] = tk.numbers(1)[0]
                    else:
                        charge(size((a, A), (s, S)) * n_last)
                        if tk.peek() == "uniform":
                            tk.next()
                            arr[a, s, :] = 1.0 / n_last
                        else:
                            arr[a, s, :] = tk.numbers(n_last)
                else:
                    charge(size((a, A)) * S * n_last)
                    t = tk.peek()
                    if t == "identity":
                        tk.next()
                        if n_last != S:
                            raise tk.err("identity needs as many observations as states")
                        arr[a] = np.eye(S)
                    elif t == "uniform":
                        tk.next()
                        arr[a] = 1.0 / n_last
                    else:
                        arr[a] = tk.numbers(S * n_last).reshape(S, n_last)
            else:  # R: a : s : s' : o v, or a row over o, or a matrix over (s', o)
                a = index(tk.next(), anames, "action")
                tk.colon()
                s = index(tk.next(), snames, "state")
                if tk.peek() == ":":
                    tk.colon()
                    s2 = index(tk.next(), snames, "state")
                    if tk.peek() == ":":
                        tk.colon()
                        o = index(tk.next(), onames, "observation")
                        n = size((a, A), (s, S), (s2, S), (o, O))
                        # R(s, a) alone when s' and o are wildcards: its (a, s) entries
                        c = size((a, A), (s, S)) if isinstance(s2, slice) and isinstance(o, slice) else n
                        rspecs.append((a, s, s2, o, tk.numbers(1)[0]))
                    else:
                        c = n = size((a, A), (s, S), (s2, S)) * O
                        rspecs.append((a, s, s2, slice(None), tk.numbers(O)))
                else:
                    c = n = size((a, A), (s, S)) * S * O
                    rspecs.append((a, s, slice(None), slice(None), tk.numbers(S * O).reshape(S, O)))
                charge(c)
                r_work[0] += c
                r_work[1] += n
    if gamma is None or S is None or A is None or O is None:
        raise tk.err("missing discount, states, actions or observations")
    if T is None:
        raise tk.err("no transition or observation probabilities")
    T = _renormalise(T, "T", tk)
    Z = _renormalise(Z, "O", tk)
    b0 = np.full(S, 1.0 / S) if b0 is None else _renormalise(np.asarray(b0, float), "start", tk)
    R = _expected_reward(rspecs, T, Z, tk, MAX_WORK - work[0] + r_work[0], r_work[1])
    if values == "cost":
        R = -R
    return PomdpModel(T=T, Z=Z, R=R, gamma=gamma, b0=b0, states=snames, actions=anames, observations=onames)


def _expected_reward(specs, T, Z, tk, work_left: int, expanded: int) -> np.ndarray:
    """R(s, a) from the reward lines in file order. The parse charged a line ``R: a : s : * : * v``
    its (a, s) entries; if some line needs the dense (A, S, S, O) table, every line writes there:
    ``expanded`` (what they all write there) must fit ``work_left`` (the reader's limit less the
    other lines' work), checked before the table is allocated."""
    A, S, _ = T.shape
    O = Z.shape[2]
    full = slice(None)
    if all(s2 == full and o == full and np.ndim(v) == 0 for _, _, s2, o, v in specs):
        R = np.zeros((A, S))
        for a, s, _, _, v in specs:
            R[a, s] = v
        return R.T.copy()
    if A * S * S * O > MAX_CELLS:
        raise tk.err(f"rewards that depend on s' or o need A*S*S*O <= {MAX_CELLS} dense entries")
    if expanded > work_left:
        raise tk.bad(f"its reward lines, some of which depend on s' or o, write {expanded} entries of the "
                     f"dense reward table, more than the reader's limit of {MAX_WORK} table entries in all allows")
    R4 = np.zeros((A, S, S, O))
    for a, s, s2, o, v in specs:
        R4[a, s, s2, o] = v
    # E[R | s, a] = sum_{s', o} T(s' | s, a) Z(o | s', a) R(a, s, s', o)
    return np.einsum("asp,apo,aspo->sa", T, Z, R4)


def write_pomdp(path: str | Path, model: PomdpModel, comment: str = "") -> None:
    """Write ``model`` as a ``.pomdp`` file (sparse entries, exact float repr: reads back exactly)."""
    A, S, _ = model.T.shape
    O = model.Z.shape[2]
    lines = [f"# {c}" for c in comment.splitlines()] if comment else []
    def decl(names: tuple[str, ...], n: int) -> str:
        # A file that declared a count reads back with names "0", "1", ...: those are numbers, not
        # Cassandra identifiers (other readers, e.g. SARSOP's, refuse "states: 0 1 2"), so write the count.
        return " ".join(names) if len(names) == n and all(_NAME.fullmatch(x) for x in names) else str(n)

    lines += [f"discount: {model.gamma!r}", "values: reward", f"states: {decl(model.states, S)}",
              f"actions: {decl(model.actions, A)}", f"observations: {decl(model.observations, O)}",
              "start: " + " ".join(repr(float(x)) for x in model.b0)]
    for a, s, s2 in np.argwhere(model.T > 0):
        lines.append(f"T: {a} : {s} : {s2} {float(model.T[a, s, s2])!r}")
    for a, s2, o in np.argwhere(model.Z > 0):
        lines.append(f"O: {a} : {s2} : {o} {float(model.Z[a, s2, o])!r}")
    for s, a in np.argwhere(model.R != 0):
        lines.append(f"R: {a} : {s} : * : * {float(model.R[s, a])!r}")
    Path(path).write_text("\n".join(lines) + "\n")
