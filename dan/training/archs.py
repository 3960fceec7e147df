"""Every architecture of the results table as data: one frozen :class:`ArchSpec` per
row, all 33 in :data:`ARCHS` (one table, below), and :func:`load_arch_file` for a user's own
(JSON or TOML, the same fields). ``dan.training.dan.build`` is the only reader of a spec.

Parts: V vision, F filter, P planner, C control, U the unstructured CNN+LSTM. ``joint`` are the
letters inside ``DAN(...)`` (trained together end to end on the imitation loss, through whatever
is composed around them); ``pretrained`` are trained alone first (the independent regime's NLL;
vision on ground-truth bits; the controller C / C* of D5/D6 by imitation); ``frozen`` parts are
not updated by the e2e regime (default: every learned part outside ``DAN(...)`` of a row that
has one); ``reused`` names parts copied from another row's trained run.

Derived fields (filled in when a field is left out, so a row and a file that copies it compare
equal): the planner's transition kind and horizon (the paper's planner table), the backup
(soft-max inside ``DAN(...)``, max outside), the soft-max temperature, the curriculum of the task.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from dan.errors import DanError
from dan.safeio import read_regular
from dan.sim import TASK_SPECS, task_spec

Task = Literal["A", "B", "C", "D"]
Vision = Literal["cnn", "cnn_f"]
Filter = Literal["hf_bel", "hf_ml", "hf", "f_hf"]
Planner = Literal["vi", "vi_star", "vi_short", "vi_hom", "vi_short_hom", "vi_repl", "sarsop"]
Control = Literal["sm", "lstm", "f_lstm"]
Transition = Literal["hom", "het"]
TransitionInit = Literal["uniform", "motion"]
Backup = Literal["max", "softmax"]
ControlTraining = Literal["fully_observed", "behind_fixed"]
PARTS = "VFPCU"

# The paper's planner variants: (transition kind, horizon); "converge" = to convergence.
# "vi" depends on the regime: inside DAN(...) homogeneous with H = 76, outside heterogeneous to
# convergence. VI-repl recomputes with the independent heterogeneous VI; SARSOP runs on the
# independently learned (heterogeneous) T.
PLANNERS: dict[str, tuple[str, int | str] | None] = {
    "vi": None, "vi_star": ("het", 200), "vi_short": ("het", 25), "vi_hom": ("hom", 200),
    "vi_short_hom": ("hom", 25), "vi_repl": ("het", "converge"), "sarsop": ("het", None),
}
VI_IN_DAN, VI_INDEPENDENT = ("hom", 76), ("het", "converge")
DEFAULT_TEMPERATURE = 0.1     # (ours) = dan.training.algorithms.SOFTMAX_TEMPERATURE (checked by a test)
# (ours) B1/C1's solver budget per environment, in trials: the plan, and so every episode, is a
# pure function of the weights on any machine. Its bounds at b0 are those a 60-s time limit
# reached (docs/architectures.md); the time limit is only a bound (its hit is recorded in the stats).
DEFAULT_SARSOP_TRIALS = 1000
DEFAULT_SARSOP_SECONDS = 600.0  # (ours) the CPU bound on one solve (a budget alone where sarsop_trials = 0)
C1_THRESHOLD = 0.5            # (ours) C1 binarises the CNN's bits at 0.5

NAMES = {  # how the paper writes each variant (the --list table)
    "cnn": "CNN", "cnn_f": "CNN-f", "hf_bel": "HF-bel", "hf_ml": "HF-ml", "hf": "HF", "f_hf": "f-HF",
    "vi": "VI", "vi_star": "VI*", "vi_short": "VI-short", "vi_hom": "VI-hom", "vi_short_hom": "VI-short-hom",
    "vi_repl": "VI-repl", "sarsop": "SARSOP", "sm": "SM", "lstm": "LSTM", "f_lstm": "f-LSTM",
}


@dataclass(frozen=True)
class Stage:
    """One curriculum stage, trained to its own early stop."""

    name: str
    # the belief: the true state at every step (the state observed: the planner alone), certain at the
    # true start, or the episode's initial belief
    belief: Literal["observed", "true_state", "given"]
    observation: Literal["state", "bits", "image"]  # what the robot observes (ground-truth bits before vision joins)
    # whose actions the stage imitates: the task's own expert, or the fully observed (Task A) expert's
    # trajectories from the same starts, seen through the task's map and bits
    demos: Literal["task", "fully_observed"] = "task"
    # which parts inside DAN(...) the stage trains, as part letters ("F": the filter's models only);
    # None: all of them
    trains: str | None = None

    def validate(self, task: str) -> None:
        if self.belief not in BELIEFS:
            raise DanError(f"stage {self.name!r}: belief must be {', '.join(BELIEFS)}, got {self.belief!r}")
        allowed = {"state": ("state",), "bits": ("bits",), "image": ("bits", "image")}[task_spec(task).observation]
        if self.observation not in allowed:
            raise DanError(f"stage {self.name!r}: task {task} cannot observe {self.observation!r} "
                           f"(choose {' or '.join(allowed)})")
        if self.trains is not None and not (isinstance(self.trains, str) and self.trains and set(self.trains) <= set("VFPC")):
            raise DanError(f"stage {self.name!r}: trains is a string of part letters (V, F, P, C), got {self.trains!r}")
        if self.demos not in DEMOS:
            raise DanError(f"stage {self.name!r}: demos must be {' or '.join(DEMOS)}, got {self.demos!r}")
        if self.demos == "fully_observed" and (self.belief == "given" or self.observation == "image"):
            # The fully observed expert acts on the true state: its actions fit only a known start,
            # and its trajectories store no images.
            raise DanError(f"stage {self.name!r}: fully observed demonstrations need belief observed or "
                           f"true_state and bits, got {self.belief} and {self.observation}")

    @property
    def traj_kind(self) -> str | None:
        """The stored trajectory kind it reads (None: the task's own)."""
        return "A" if self.demos == "fully_observed" else None


DEMOS = ("task", "fully_observed")
BELIEFS = ("observed", "true_state", "given")
# Stage 1 of B and C imitates the fully observed expert from the same start: with a
# certain initial belief the uncertain expert's information-gathering moves (6 % of its actions)
# are not optimal for the known state. (ours) D's stage 1 imitates the Task D expert: the dataset
# holds no expert that knows its start but only the walls-only map, and the fully observed one
# steers around furniture it could not know of.
#
# (ours) B and C open with a stage of their own: the state observed, the planner alone imitating
# the fully observed expert. Without it, or without T started at the commanded motion
# (ArchSpec.transition_init), the filter's Z and the planner's R co-adapt from the start into a
# reactive policy: Z stops being an observation model (its most likely observation is the true one
# at 9-26 % of the states), the planner read at the true state is right 37-46 % of the time, and B4
# acts no better than QMDP (21-25 % success on test500 at 1,000 training envs). With both, 99.0 %
# (docs/results.md, "What held B4 at the QMDP ceiling").
_OBSERVED = Stage("observed", "observed", "bits", demos="fully_observed")
_CERTAIN = Stage("certain", "true_state", "bits", demos="fully_observed")
_SUBSETS = Stage("subsets", "given", "bits")
_VISION = Stage("vision", "given", "image")
# By what the task observes and the map it gives (dan.sim.tasks): the fully observed task (A) has
# one stage (ours); B's stages; C adds vision; D, on its walls-only map, keeps the paper's two
# stages before vision.
CURRICULA: dict[tuple[str, str], tuple[Stage, ...]] = {
    ("state", "full"): (Stage("full", "given", "state"),),
    ("bits", "full"): (_OBSERVED, _CERTAIN, _SUBSETS),
    ("image", "full"): (_OBSERVED, _CERTAIN, _SUBSETS, _VISION),
    ("image", "walls"): (Stage("certain", "true_state", "bits"), _SUBSETS, _VISION),
}


def task_curriculum(task: str) -> tuple[Stage, ...]:
    """The default curriculum of a structured row of ``task``."""
    ts = task_spec(task)
    return CURRICULA[(ts.observation, ts.map)]


def unstructured_curriculum(observation: str) -> tuple[Stage, ...]:
    """(ours) the baselines train on the full task: one stage."""
    return (Stage("full", "given", observation),)


# Bounds on the sizes a spec may ask for, checked before anything is built: far above the
# paper's (N <= 5 conv layers, L <= 512, D <= 2048, H <= 200 sweeps), far below what would
# exhaust memory (an LSTM of 1e10 units, or one VI sweep kept for the backward per step of a
# million-step horizon, would ask for terabytes).
UNSTRUCTURED_MAX = {"n_conv": 32, "lstm": 8192, "hidden": 16384}
MAX_HORIZON = 10_000
MAX_SARSOP_SECONDS = 3600.0
MAX_SARSOP_TRIALS = 100_000
# An id names the run directory (runs/<id>__<regime>__s<seed>): one path component, no "..".
ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}")


LEGACY_UNSTRUCTURED = ("lr", "batch", "bptt")  # once Unstructured's; read from old runs and ignored


@dataclass(frozen=True)
class Unstructured:
    """U-A … U-D: the chosen point of the N x L x D search and the grid. (ours) the point defaults
    to the grid's first values until the search picks. How they are trained (their lr, batch and
    BPTT length) is training's configuration (``dan.training.config``)."""

    n_conv: int = 3
    lstm: int = 128
    hidden: int = 512
    search_n_conv: tuple[int, ...] = (3, 4, 5)
    search_lstm: tuple[int, ...] = (128, 256, 512)
    search_hidden: tuple[int, ...] = (512, 1024, 2048)

    def validate(self) -> None:
        for k in ("n_conv", "lstm", "hidden"):
            v = getattr(self, k)
            if not _is_int(v) or not 1 <= v <= UNSTRUCTURED_MAX[k]:
                raise DanError(f"unstructured.{k} must be an integer in 1..{UNSTRUCTURED_MAX[k]}, got {v!r}")
        for k in ("search_n_conv", "search_lstm", "search_hidden"):
            v, top = getattr(self, k), UNSTRUCTURED_MAX[k.removeprefix("search_")]
            if not isinstance(v, tuple) or not v or not all(_is_int(x) and 1 <= x <= top for x in v) \
                    or len(set(v)) != len(v):
                raise DanError(f"unstructured.{k} must be a non-empty list of distinct integers in 1..{top}, "
                               f"got {v!r}")


@dataclass(frozen=True)
class ArchSpec:
    """One architecture. Fields left as None are derived (module docstring)."""

    id: str
    task: Task
    vision: Vision | None = None
    filter: Filter | None = None
    planner: Planner | None = None
    control: Control | None = None
    joint: frozenset[str] = frozenset()           # inside DAN(...)
    pretrained: frozenset[str] = frozenset()      # trained alone first
    frozen: frozenset[str] | None = None          # not updated by e2e; None -> learned parts outside DAN(...)
    reused: tuple[tuple[str, str], ...] = ()      # (part, row id): weights copied from that row's run
    control_training: ControlTraining | None = None  # D5-D8: C (fully observed) or C* (behind fixed HF, VI)
    transition: Transition | None = None          # planner (and filter) T: homogeneous or heterogeneous
    horizon: int | Literal["converge"] | None = None  # VI steps; "converge" = to convergence
    backup: Backup | None = None                  # None -> softmax inside DAN(...), max outside
    temperature: float | None = None              # soft-max backup temperature
    share_transition: bool = True                 # (ours, as QMDP-net) filter and planner share T's parameters
    # a homogeneous T's initial kernels: (ours) "motion", the commanded egocentric motion (forward
    # one cell, turns rotate, stay stays) at probability 0.9, or "uniform" over the 36 successors
    # (QMDP-net's). From uniform, B4's T stayed within 0.04 of uniform through 6,000 updates.
    transition_init: TransitionInit = "motion"
    sarsop_seconds: float | None = None           # B1/C1: per-environment solver CPU bound (s)
    sarsop_trials: int | None = None              # B1/C1: per-environment solver budget (0: time alone)
    binarize: float | None = None                 # C1: threshold the CNN's bits before SARSOP's filter
    curriculum: tuple[Stage, ...] | None = None   # None -> the task's
    unstructured: Unstructured | None = None      # U rows only
    architecture: str = ""                        # the paper's column, e.g. "V+DAN(F+P)+C*" (derived)

    def __post_init__(self) -> None:
        _validate_and_resolve(self)

    # --- views of a spec (no logic elsewhere depends on a row's id) -----------------------------
    @property
    def parts(self) -> frozenset[str]:
        """The parts present."""
        if self.unstructured is not None:
            return frozenset("U") | (frozenset("V") if self.vision else frozenset())
        p = {k for k, v in (("V", self.vision), ("F", self.filter), ("P", self.planner), ("C", self.control)) if v}
        return frozenset(p)

    @property
    def learned(self) -> frozenset[str]:
        """The parts with parameters (SM is hand-coded)."""
        return self.parts - ({"C"} if self.control == "sm" else set())

    @property
    def e2e(self) -> bool:
        return bool(self.joint)

    def columns(self) -> tuple[str, str, str, str, str, str, str]:
        """(id, task, architecture, V, F, P, C) as the paper's table writes them."""
        c = NAMES.get(self.control or "", "")
        if self.control_training == "fully_observed":
            c += " (C: trained alone, fully observed)" if "C" in self.pretrained else ""
        elif self.control_training == "behind_fixed":
            c += " (C*: trained alone behind fixed HF, VI)" if "C" in self.pretrained else ""
        if self.unstructured is not None:
            return (self.id, self.task, self.architecture, "", "", "", "")
        return (self.id, self.task, self.architecture, NAMES.get(self.vision or "", ""),
                NAMES.get(self.filter or "", ""), NAMES.get(self.planner or "", ""), c)

    def to_dict(self) -> dict:
        """Plain JSON-able fields (what an arch file holds; sets as sorted strings)."""
        d = dataclasses.asdict(self)
        for k in ("joint", "pretrained", "frozen"):
            d[k] = "".join(sorted(d[k], key=PARTS.index))
        d["reused"] = [list(r) for r in self.reused]
        d["curriculum"] = [dataclasses.asdict(s) for s in self.curriculum]
        if self.unstructured is not None:
            d["unstructured"] = {k: list(v) if isinstance(v, tuple) else v for k, v in d["unstructured"].items()}
        return d


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _choice(spec: ArchSpec, name: str, lit) -> None:
    v = getattr(spec, name)
    allowed = typing.get_args(lit)
    if v is not None and v not in allowed:
        raise DanError(f"arch {spec.id}: {name} must be one of {', '.join(allowed)}, got {v!r}")


def _letters(spec: ArchSpec, name: str) -> frozenset[str]:
    v = getattr(spec, name)
    if v is None:
        return v
    if isinstance(v, str):
        v = frozenset(v.replace("+", "").replace(",", "").replace(" ", ""))
    if not isinstance(v, (set, frozenset, list, tuple)) or not all(isinstance(x, str) and x in PARTS for x in v):
        raise DanError(f"arch {spec.id}: {name} must be letters of {PARTS}, got {getattr(spec, name)!r}")
    return frozenset(v)


def _set(spec: ArchSpec, **kw) -> None:
    for k, v in kw.items():
        object.__setattr__(spec, k, v)


def _validate_and_resolve(s: ArchSpec) -> None:  # noqa: C901 - one linear list of rules
    if not isinstance(s.id, str) or not ID_PATTERN.fullmatch(s.id):
        raise DanError(f"arch id must be 1-64 letters, digits and _ . + - (starting with a letter or digit; it "
                       f"names the run directory), got {s.id!r}")
    if s.task not in TASK_SPECS:
        raise DanError(f"arch {s.id}: unknown task {s.task!r}; choose one of {', '.join(TASK_SPECS)}")
    for name, lit in (("vision", Vision), ("filter", Filter), ("planner", Planner), ("control", Control),
                      ("control_training", ControlTraining), ("transition", Transition), ("backup", Backup)):
        _choice(s, name, lit)
    _set(s, joint=_letters(s, "joint"), pretrained=_letters(s, "pretrained"), frozen=_letters(s, "frozen"))
    ts = task_spec(s.task)
    image = ts.observation == "image"
    if not isinstance(s.share_transition, bool):
        raise DanError(f"arch {s.id}: share_transition must be true or false")
    if s.transition_init not in typing.get_args(TransitionInit):
        raise DanError(f"arch {s.id}: transition_init must be {' or '.join(typing.get_args(TransitionInit))}, "
                       f"got {s.transition_init!r}")

    if s.unstructured is not None:
        if not isinstance(s.unstructured, Unstructured):
            raise DanError(f"arch {s.id}: unstructured must be a table of its fields")
        s.unstructured.validate()
        if s.filter or s.planner or s.control:
            raise DanError(f"arch {s.id}: an unstructured baseline has no filter, planner or control")
        if image and s.vision != "cnn_f":
            raise DanError(f"arch {s.id}: the task {s.task} baseline reads images through vision cnn_f")
    else:
        if s.planner is None:
            raise DanError(f"arch {s.id}: a planner is required (or an unstructured baseline)")
        if "U" in (s.joint | s.pretrained | (s.frozen or frozenset())):
            raise DanError(f"arch {s.id}: part U exists only in unstructured baselines")
    if image != (s.vision is not None):
        raise DanError(f"arch {s.id}: task {s.task} observes {ts.observation}: vision is "
                       f"{'required' if image else 'not allowed'}")
    if s.unstructured is None:
        sarsop = s.planner == "sarsop"
        if ts.observation == "state" and (s.filter or s.control):
            raise DanError(f"arch {s.id}: task {s.task} observes the state: no filter or control")
        if ts.observation != "state" and not sarsop and s.filter is None:
            raise DanError(f"arch {s.id}: task {s.task} needs a filter (SARSOP alone filters internally)")
        if sarsop and s.filter is not None:
            raise DanError(f"arch {s.id}: SARSOP filters internally; leave filter out")
        if (s.filter == "f_hf") != (s.vision == "cnn_f"):
            raise DanError(f"arch {s.id}: f-HF and CNN-f go together (the filter reads CNN-f's features)")
        if s.control == "f_lstm" and s.vision != "cnn_f":
            raise DanError(f"arch {s.id}: f-LSTM reads CNN-f features: vision must be cnn_f")
        if s.control == "lstm" and s.vision == "cnn_f":
            raise DanError(f"arch {s.id}: with CNN-f the controller is f_lstm")

    parts = s.parts
    for name in ("joint", "pretrained", "frozen"):
        extra = (getattr(s, name) or frozenset()) - parts
        if extra:
            raise DanError(f"arch {s.id}: {name} names parts it does not have: {''.join(sorted(extra))}")
    if s.planner in ("sarsop", "vi_repl") and "P" in s.joint:
        raise DanError(f"arch {s.id}: {NAMES[s.planner]} is not differentiable: P cannot be inside DAN(...)")
    if s.control == "sm" and "C" in s.joint | s.pretrained:
        raise DanError(f"arch {s.id}: SM is hand-coded: nothing to train")
    if s.filter in ("hf_bel", "hf_ml") and "F" in s.joint:
        raise DanError(f"arch {s.id}: inside DAN(...) the filter is hf (or f_hf), not {s.filter}")
    if s.filter in ("hf", "f_hf") and "F" not in s.joint:
        raise DanError(f"arch {s.id}: {s.filter} is the in-DAN filter: put F inside DAN(...) or use hf_bel/hf_ml")
    frozen = s.frozen if s.frozen is not None else ((s.learned - s.joint) if s.joint else frozenset())
    if frozen & s.joint:
        raise DanError(f"arch {s.id}: a part cannot be both frozen and inside DAN(...)")
    if not isinstance(s.reused, (tuple, list)) or not all(
            isinstance(r, (tuple, list)) and len(r) == 2 and r[0] in parts and isinstance(r[1], str) and r[1]
            for r in s.reused):
        raise DanError(f"arch {s.id}: reused must be [part, row id] pairs of parts it has, got {s.reused!r}")
    reused = tuple(tuple(r) for r in s.reused)
    if s.control_training is not None and (s.control not in ("lstm", "f_lstm") or "C" in s.joint):
        raise DanError(f"arch {s.id}: control_training is for an LSTM controller outside DAN(...)")
    if s.control in ("lstm", "f_lstm") and "C" not in s.joint and s.control_training is None:
        raise DanError(f"arch {s.id}: an LSTM outside DAN(...) must say how it was trained (control_training)")

    # Derived planner fields.
    transition, horizon = s.transition, s.horizon
    if s.planner is not None:
        default = PLANNERS[s.planner] or (VI_IN_DAN if "P" in s.joint else VI_INDEPENDENT)
        if s.planner != "vi" and transition is not None and transition != default[0]:
            raise DanError(f"arch {s.id}: {NAMES[s.planner]} uses {default[0]} transitions, not {transition}")
        transition = transition or default[0]
        horizon = default[1] if horizon is None else horizon
        if s.planner == "sarsop":
            if s.horizon is not None:
                raise DanError(f"arch {s.id}: SARSOP has no horizon")
        elif not (horizon == "converge" or (_is_int(horizon) and 1 <= horizon <= MAX_HORIZON)):
            raise DanError(f"arch {s.id}: horizon must be an integer in 1..{MAX_HORIZON} or 'converge', "
                           f"got {horizon!r}")
    elif transition is not None or horizon is not None:
        raise DanError(f"arch {s.id}: transition and horizon belong to a planner")
    if "P" in s.joint and horizon == "converge":
        raise DanError(f"arch {s.id}: inside DAN(...) VI needs a fixed horizon")
    backup = s.backup or ("softmax" if "P" in s.joint else "max")
    temperature = DEFAULT_TEMPERATURE if s.temperature is None else s.temperature
    if not (isinstance(temperature, (int, float)) and not isinstance(temperature, bool) and temperature > 0
            and math.isfinite(temperature)):
        raise DanError(f"arch {s.id}: temperature must be positive, got {s.temperature!r}")
    seconds = s.sarsop_seconds
    if s.planner == "sarsop":
        seconds = DEFAULT_SARSOP_SECONDS if seconds is None else seconds
        if not (isinstance(seconds, (int, float)) and not isinstance(seconds, bool)
                and 0 < seconds <= MAX_SARSOP_SECONDS):
            raise DanError(f"arch {s.id}: sarsop_seconds must be in (0, {MAX_SARSOP_SECONDS:g}], got {seconds!r}")
    elif seconds is not None:
        raise DanError(f"arch {s.id}: sarsop_seconds is for the SARSOP planner")
    trials = s.sarsop_trials
    if s.planner == "sarsop":
        trials = DEFAULT_SARSOP_TRIALS if trials is None else trials
        if not (_is_int(trials) and 0 <= trials <= MAX_SARSOP_TRIALS):
            raise DanError(f"arch {s.id}: sarsop_trials must be an integer in 0..{MAX_SARSOP_TRIALS}, got {trials!r}")
    elif trials is not None:
        raise DanError(f"arch {s.id}: sarsop_trials is for the SARSOP planner")
    if s.binarize is not None and (s.vision != "cnn" or not (isinstance(s.binarize, (int, float)) and 0 < s.binarize < 1)):
        raise DanError(f"arch {s.id}: binarize is a threshold in (0, 1) on the CNN's bits")

    curriculum = s.curriculum
    if curriculum is None:
        curriculum = (unstructured_curriculum(ts.observation) if s.unstructured is not None
                      else task_curriculum(s.task))
    if not isinstance(curriculum, tuple) or not curriculum or not all(isinstance(x, Stage) for x in curriculum):
        raise DanError(f"arch {s.id}: curriculum must be a non-empty list of stages")
    for st in curriculum:
        st.validate(s.task)
    if curriculum[-1].observation != ts.observation or curriculum[-1].belief != "given":
        raise DanError(f"arch {s.id}: the last curriculum stage must be the full task "
                       f"(observation {ts.observation}, belief given)")
    if s.unstructured is not None and any(st.observation != ts.observation for st in curriculum):
        raise DanError(f"arch {s.id}: an unstructured baseline observes only {ts.observation}")
    _set(s, frozen=frozen, reused=reused, transition=transition, horizon=horizon, backup=backup,
         temperature=float(temperature), sarsop_seconds=None if seconds is None else float(seconds),
         sarsop_trials=None if trials is None else int(trials),
         curriculum=curriculum, architecture=_architecture(s))


def _architecture(s: ArchSpec) -> str:
    """The paper's architecture column from the parts: "V+DAN(F+P)+C*"."""
    if s.unstructured is not None:
        return "unstructured CNN+LSTM"
    out: list[str] = []
    for p in "VFPC":
        if p not in s.parts:
            continue
        if p in s.joint:
            if not any(x.startswith("DAN(") for x in out):
                out.append("DAN(" + "+".join(q for q in "VFPC" if q in s.joint) + ")")
            continue
        out.append("C*" if p == "C" and s.control_training == "behind_fixed" else p)
    return "+".join(out)


# --- the table ---------------------------------------------------------------------------
def _row(id, task, v=None, f=None, p=None, c=None, joint="", pre="", **kw) -> ArchSpec:
    return ArchSpec(id, task, v, f, p, c, frozenset(joint), frozenset(pre), **kw)


_FO, _BF = "fully_observed", "behind_fixed"
_U = Unstructured()
_ROWS = (
    #    id     task vision   filter    planner         control  DAN(...)  trained alone first
    _row("A1",  "A", p="vi_star",                                 pre="P"),
    _row("A2",  "A", p="vi_star",                       joint="P"),
    _row("A3",  "A", p="vi_short",                                pre="P"),
    _row("A4",  "A", p="vi_short",                      joint="P"),
    _row("A5",  "A", p="vi_hom",                                  pre="P"),
    _row("A6",  "A", p="vi_hom",                        joint="P"),
    _row("A7",  "A", p="vi_short_hom",                            pre="P"),
    _row("A8",  "A", p="vi_short_hom",                  joint="P"),
    _row("B1",  "B", p="sarsop",                                  pre="P"),
    _row("B2",  "B", f="hf_ml",  p="vi",                          pre="FP"),
    _row("B3",  "B", f="hf_bel", p="vi",                          pre="FP"),
    _row("B4",  "B", f="hf",     p="vi",                joint="FP"),
    _row("C1",  "C", "cnn",      p="sarsop",                      pre="V", reused=(("P", "B1"),), binarize=C1_THRESHOLD),
    _row("C2",  "C", "cnn",   "hf_ml",  "vi",                     pre="VFP"),
    _row("C3",  "C", "cnn",   "hf_bel", "vi",                     pre="VFP"),
    _row("C4",  "C", "cnn",   "hf",     "vi",           joint="FP",   pre="V"),
    _row("C5",  "C", "cnn",   "hf",     "vi",           joint="VFP",  pre="V"),
    _row("C6",  "C", "cnn_f", "f_hf",   "vi",           joint="VFP",  pre="V"),
    _row("D1",  "D", "cnn",   "hf_ml",  "vi_repl",                pre="VFP"),
    _row("D2",  "D", "cnn",   "hf_bel", "vi_repl",                pre="VFP"),
    _row("D3",  "D", "cnn",   "hf_ml",  "vi",   "sm",             pre="VFP"),
    _row("D4",  "D", "cnn",   "hf_bel", "vi",   "sm",             pre="VFP"),
    _row("D5",  "D", "cnn",   "hf_bel", "vi",   "lstm",           pre="VFPC", control_training=_FO),
    _row("D6",  "D", "cnn",   "hf_bel", "vi",   "lstm",           pre="VFPC", control_training=_BF),
    _row("D7",  "D", "cnn",   "hf",     "vi",   "lstm", joint="FP",   pre="V", reused=(("C", "D5"),),
         control_training=_FO),
    _row("D8",  "D", "cnn",   "hf",     "vi",   "lstm", joint="FP",   pre="V", reused=(("C", "D6"),),
         control_training=_BF),
    _row("D9",  "D", "cnn",   "hf",     "vi",   "lstm", joint="FPC",  pre="V"),
    _row("D10", "D", "cnn",   "hf",     "vi",   "lstm", joint="VFPC", pre="V"),
    _row("D11", "D", "cnn_f", "f_hf",   "vi",   "f_lstm", joint="VFPC", pre="V"),
    _row("U-A", "A",                                    joint="U",    unstructured=_U),
    _row("U-B", "B",                                    joint="U",    unstructured=_U),
    _row("U-C", "C", "cnn_f",                           joint="VU",   pre="V", unstructured=_U),
    _row("U-D", "D", "cnn_f",                           joint="VU",   pre="V", unstructured=_U),
)
ARCHS: dict[str, ArchSpec] = {s.id: s for s in _ROWS}


def get_arch(arch_id: str) -> ArchSpec:
    try:
        return ARCHS[arch_id]
    except (KeyError, TypeError):
        raise DanError(f"unknown architecture {arch_id!r}; `danctl train --list` shows the {len(ARCHS)} rows") from None


def admitted_regime(spec: ArchSpec) -> str:
    """A row with DAN(...) trains e2e (its other parts alone first); one without, independently."""
    return "e2e" if spec.joint else "independent"


def format_table(specs=None) -> str:
    """The rows in the paper's layout (id, task, architecture, V, F, P, C) as aligned text."""
    specs = list(ARCHS.values()) if specs is None else list(specs)
    rows = [("id", "task", "architecture", "V", "F", "P", "C")] + [s.columns() for s in specs]
    widths = [max(len(r[i]) for r in rows) for i in range(6)]
    return "".join(("  ".join(c.ljust(w) for c, w in zip(r[:6], widths)) + "  " + r[6]).rstrip() + "\n" for r in rows)


# --- arch files ------------------------------------------------------------------------------------
_FIELDS = {f.name: f for f in dataclasses.fields(ArchSpec)}
DERIVED = ("frozen", "transition", "horizon", "backup", "temperature", "sarsop_seconds", "sarsop_trials", "curriculum",
           "architecture")


def load_arch_file(path: str | Path) -> ArchSpec:
    """A user's architecture from a JSON or TOML file of :class:`ArchSpec`'s fields (sets of
    parts as strings like ``"FP"``, ``reused`` as ``[["C", "D5"]]``, ``curriculum`` as a list of
    {name, belief, observation}, ``unstructured`` as a table). ``"base": "D10"`` starts from a
    table row and overrides the fields given. Unknown or invalid fields: one-line DanError."""
    path = Path(path)
    try:
        text = read_regular(path, 1 << 20, "arch file").decode("utf-8")
    except DanError as e:
        raise DanError(f"cannot read arch file: {e}") from None
    except UnicodeDecodeError:
        raise DanError(f"arch file {path} is not UTF-8 text") from None
    try:
        if path.suffix.lower() == ".toml":
            data = tomllib.loads(text)
        elif path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            raise DanError(f"arch file {path}: use a .json or .toml file")
    except (json.JSONDecodeError, tomllib.TOMLDecodeError, RecursionError) as e:
        raise DanError(f"arch file {path} is not valid {path.suffix[1:].upper()}: {str(e).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise DanError(f"arch file {path}: expected a table of fields at the top level")
    try:
        return spec_from_dict(data)
    except DanError as e:
        raise DanError(f"arch file {path}: {e}") from None


def spec_from_dict(data: dict) -> ArchSpec:
    """An :class:`ArchSpec` from plain fields (the inverse of :meth:`ArchSpec.to_dict`)."""
    data = dict(data)
    base = data.pop("base", None)
    unknown = sorted(set(data) - set(_FIELDS) - {"architecture"})
    if unknown:
        raise DanError(f"unknown field{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}; "
                       f"fields are {', '.join(k for k in _FIELDS if k != 'architecture')}")
    data.pop("architecture", None)  # derived; a copied to_dict() may carry it
    kw: dict = {}
    if base is not None:
        b = get_arch(base)
        if "id" not in data:
            raise DanError(f"a file based on {base} must give its own id")
        # The base row's own fields; its derived ones are derived again (the file may change what they follow).
        kw = {f: getattr(b, f) for f in _FIELDS if f not in DERIVED}
    for k, v in data.items():
        kw[k] = _coerce(k, v)
    if "id" not in kw or "task" not in kw:
        raise DanError("an architecture needs at least id and task (or base)")
    try:
        return ArchSpec(**kw)
    except TypeError as e:
        raise DanError(f"bad fields: {e}") from None


def _coerce(name: str, v):
    """JSON/TOML values -> the field's Python type (lists -> tuples, tables -> dataclasses)."""
    if v is None:
        return "" if name in ("joint", "pretrained") else (() if name == "reused" else None)
    if name in ("joint", "pretrained", "frozen"):
        if isinstance(v, list):
            v = "".join(str(x) for x in v)
        if not isinstance(v, str):
            raise DanError(f"{name} must be a string of part letters like \"FP\", got {v!r}")
        return v
    if name == "reused":
        if not isinstance(v, list):
            raise DanError(f"reused must be a list of [part, row id] pairs, got {v!r}")
        return tuple(tuple(x) if isinstance(x, list) else x for x in v)
    if name == "curriculum":
        if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
            raise DanError("curriculum must be a list of {name, belief, observation[, demos]} tables")
        out = []
        for x in v:
            if not {"name", "belief", "observation"} <= set(x) <= {"name", "belief", "observation", "demos", "trains"}:
                raise DanError(f"a curriculum stage has name, belief, observation and optionally demos and trains, "
                               f"got {sorted(x)}")
            out.append(Stage(**x))
        return tuple(out)
    if name == "unstructured":
        if not isinstance(v, dict):
            raise DanError("unstructured must be a table of its fields")
        names = {f.name for f in dataclasses.fields(Unstructured)}
        # Runs recorded before training's settings left the spec carry them: training's now.
        v = {k: x for k, x in v.items() if k not in LEGACY_UNSTRUCTURED}
        extra = sorted(set(v) - names)
        if extra:
            raise DanError(f"unknown unstructured field(s) {', '.join(map(repr, extra))}")
        return Unstructured(**{k: tuple(x) if isinstance(x, list) else x for k, x in v.items()})
    if name in ("id", "task", "vision", "filter", "planner", "control", "control_training", "transition", "backup"):
        if v is not None and not isinstance(v, str):
            raise DanError(f"{name} must be a string, got {v!r}")
    return v


__all__ = ["ArchSpec", "Stage", "Unstructured", "ARCHS", "CURRICULA", "PLANNERS", "get_arch", "admitted_regime", "format_table",
           "load_arch_file", "spec_from_dict", "NAMES"]
