"""Cassandra ``.pomdp`` files: read any (wildcards, names, identity/uniform, rows and matrices)
and write ours, so that our bounds can be checked against other solvers (SARSOP, pomdp-solve).

Conventions of the format: ``T: a : s : s' p`` is P(s' | s, a); ``O: a : s' : o p`` is
P(o | s', a) (the observation follows the action); ``R: a : s : s' : o v``. We reduce rewards to
the expected R(s, a) = sum_{s', o} T O R, which is all a solver needs. Later lines override
earlier ones, as in the reference parser.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dan.errors import DanError

PROB_TOL = 1e-6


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
    for name, arr, axis in (("T", T, 2), ("Z", Z, 2)):
        if (arr < -PROB_TOL).any():
            raise DanError(f"{name} has negative probabilities")
        sums = arr.sum(axis)
        bad = np.argwhere(np.abs(sums - 1) > PROB_TOL)
        if len(bad):
            a, s = bad[0]
            raise DanError(f"{name}[action {a}, state {s}] sums to {sums[a, s]:.6g}, not 1")
    if (b0 < -PROB_TOL).any() or abs(b0.sum() - 1) > PROB_TOL:
        raise DanError(f"initial belief sums to {b0.sum():.6g}, not 1")
    if not (np.isfinite(T).all() and np.isfinite(Z).all() and np.isfinite(R).all()):
        raise DanError("T, Z and R must be finite")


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
        out = []
        for _ in range(n):
            t = self.next()
            try:
                out.append(float(t))
            except ValueError:
                raise self.err(f"expected a number, got {t!r}") from None
        return np.array(out)


def _names(tk: _Tokens) -> tuple[int, tuple[str, ...]]:
    first = tk.next()
    if first.isdigit() and tk.at_key():
        n = int(first)
        return n, tuple(str(i) for i in range(n))
    names = [first]
    while not tk.at_key():
        names.append(tk.next())
    return len(names), tuple(names)


def read_pomdp(path: str | Path) -> PomdpModel:
    """Parse a Cassandra ``.pomdp`` file; DanError naming the problem if it is malformed."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise DanError(f"cannot read {path}: {e.strerror}") from None
    tk = _Tokens(text, str(path))
    gamma, values = None, "reward"
    S = A = O = None
    snames = anames = onames = ()
    T = Z = None
    b0 = None
    rspecs = []

    def index(tok: str, names: tuple[str, ...], what: str) -> slice | int:
        if tok == "*":
            return slice(None)
        if tok in names:
            return names.index(tok)
        if tok.isdigit() and int(tok) < len(names):
            return int(tok)
        raise tk.err(f"unknown {what} {tok!r}")

    while tk.peek() is not None:
        key = tk.next()
        if key == "start" and tk.peek() in ("include", "exclude"):
            mode = tk.next()
            tk.colon()
            if S is None:
                raise tk.err("start before states")
            chosen = []
            while not tk.at_key():
                chosen.append(index(tk.next(), snames, "state"))
            mask = np.zeros(S, bool)
            mask[chosen] = True
            mask = mask if mode == "include" else ~mask
            b0 = mask / mask.sum()
            continue
        if key not in _KEYS:
            raise tk.err(f"unknown keyword {key!r}")
        tk.colon()
        if key == "discount":
            gamma = float(tk.numbers(1)[0])
        elif key == "values":
            values = tk.next()
            if values not in ("reward", "cost"):
                raise tk.err(f"values must be reward or cost, got {values!r}")
        elif key in ("states", "actions", "observations"):
            n, names = _names(tk)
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
                        arr[a, s, s2] = tk.numbers(1)[0]
                    else:
                        t = tk.peek()
                        if t == "uniform":
                            tk.next()
                            arr[a, s, :] = 1.0 / n_last
                        else:
                            arr[a, s, :] = tk.numbers(n_last)
                else:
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
                        rspecs.append((a, s, s2, o, tk.numbers(1)[0]))
                    else:
                        rspecs.append((a, s, s2, slice(None), tk.numbers(O)))
                else:
                    rspecs.append((a, s, slice(None), slice(None), tk.numbers(S * O).reshape(S, O)))
    if gamma is None or S is None or A is None or O is None:
        raise tk.err("missing discount, states, actions or observations")
    if T is None:
        raise tk.err("no transition or observation probabilities")
    if b0 is None:
        b0 = np.full(S, 1.0 / S)
    R = _expected_reward(rspecs, T, Z, tk)
    if values == "cost":
        R = -R
    return PomdpModel(T=T, Z=Z, R=R, gamma=gamma, b0=np.asarray(b0, float), states=snames, actions=anames,
                      observations=onames)


def _expected_reward(specs, T, Z, tk) -> np.ndarray:
    A, S, _ = T.shape
    O = Z.shape[2]
    full = slice(None)
    if all(s2 == full and o == full and np.ndim(v) == 0 for _, _, s2, o, v in specs):
        R = np.zeros((A, S))
        for a, s, _, _, v in specs:
            R[a, s] = v
        return R.T.copy()
    if A * S * S * O > 5e7:
        raise tk.err("rewards that depend on s' or o are only supported for small models")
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
        return " ".join(names) if len(names) == n else str(n)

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
