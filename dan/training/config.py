"""``TrainConfig``: everything that determines a training run, plus where and how fast.

Every field has a default and a one-line doc; ``validate()`` raises a one-line ``DanError``;
the values that depend on the task or the architecture (lr, batch size, BPTT length, the run
directory) come from one function, :func:`derived`.

The epoch (ours, the paper leaves it open): **one epoch is ``epoch_batches`` training batches**
(100 batches = 10,000 trajectories at batch 100, a fifth of the paper's 50k trajectories) drawn
from an endless stream of shuffled passes over the training trajectories, then one validation
pass over the first ``val_envs`` validation environments. The size is the same for every row and
every scale, so the patience rule (15 epochs, then 5) means the same amount of training
everywhere; ``epoch_batches = 0`` makes an epoch one full pass instead.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from dan.errors import DanError
from dan.safeio import read_regular

REGIMES = ("e2e", "independent")
MAX_SEED = 2**32 - 1        # numpy's and the loaders' seeds are 32-bit
MAX_THREADS = 256
MAX_WORKERS = 64            # as eval's --workers
WORKERS_PER_CORE = 4        # as gen's --workers
DEVICES = ("auto", "cpu", "cuda")
UPDATES = ("segment", "trajectory")
IND_ACTIONS = ("all", "taken")

# The e2e defaults, here and nowhere else: the paper's per task (A's BPTT length is ours); the
# unstructured baselines have their own. ``derived`` fills them in.
TASK_LR = {"A": 1e-3, "B": 1e-3, "C": 1e-3, "D": 5e-4}      # RMSProp learning rate
TASK_BPTT = {"A": 4, "B": 4, "C": 4, "D": 8}                # truncated-BPTT segment length
BATCH = 100                                                 # trajectories per batch
LR_UNSTRUCTURED = 5e-4
BATCH_UNSTRUCTURED = 64
BPTT_UNSTRUCTURED = 8


# The fields `danctl train` sets with a flag of the same name (``--max-epochs`` for
# ``max_epochs``; tests/cli/test_train.py holds the command to it); every field, these included,
# can come from ``--config FILE``.
FLAGS = frozenset({
    "arch", "arch_file", "regime", "data", "out", "device", "seed", "envs", "val_envs", "max_epochs", "resume",
    "workers", "threads", "progress", "ddp", "batch_size", "lr", "bptt", "update", "group_envs", "epoch_batches",
    "flush_denormal", "wandb", "reuse", "search_epochs", "search_envs", "search_grid", "snapshots"})
MAX_CONFIG_BYTES = 1 << 20


def setting(name: str) -> str:
    """How a user sets field ``name`` in a message: its flag, or its key in ``--config FILE``."""
    return f"--{name.replace('_', '-')}" if name in FLAGS else f"{name} (--config FILE)"


@dataclass(frozen=True)
class TrainConfig:
    """`danctl train`. Defaults follow the paper; "(ours)" marks choices the paper leaves open."""

    arch: str | None = None                # architecture id of the table (`danctl train --list`)
    arch_file: Path | None = None          # or a JSON/TOML spec file (exactly one of arch, arch_file)
    regime: Literal["e2e", "independent"] = "e2e"  # training regime
    data: Path = Path("data/dan")          # dataset directory (`danctl gen`)
    out: Path | None = None                # run directory; None -> runs/<arch>__<regime>__s<seed>
    device: Literal["auto", "cpu", "cuda"] = "auto"  # auto = cuda when available, else cpu
    seed: int = 0                          # seeds model init, data order and every RNG of the run
    envs: int | None = None                # train on the first N train environments (None: all)
    val_envs: int = 200                    # (ours) validation = the first N val environments (x5 trajectories)
    max_epochs: int | None = None          # cap on epochs of each stage / model (None: until early stop)
    resume: bool = False                   # continue the run in `out` from its last checkpoint
    workers: int = 0                       # DataLoader worker processes (part of the data order: fixed per run)
    threads: int | None = 1                # torch intra-op threads (ours 1: more oversubscribe a shared CPU; None: torch's)
    deterministic: bool = False            # torch deterministic kernels (CPU is deterministic already)
    progress: bool = True                  # tqdm bars per epoch (off in tests and background runs' logs)
    wandb: bool = False                    # also log each epoch to Weights & Biases (offline unless WANDB_MODE is set)
    ddp: bool = False                      # data parallel over torchrun's processes (on by itself when torchrun starts > 1)
    snapshots: bool = False                # (ours) also keep every epoch's model in snapshots/, for `danctl select`
    # --- e2e optimisation -------------------------------------------------------
    batch_size: int | None = None          # trajectories per batch; None: 100 (unstructured 64)
    lr: float | None = None                # RMSProp lr; None: 1e-3, Task D 5e-4 (unstructured 5e-4)
    rmsprop_decay: float = 0.9             # RMSProp decay (torch's alpha)
    rmsprop_eps: float = 1e-8              # RMSProp epsilon (torch's default)
    clip_norm: float = 1.0                 # (ours) global gradient-norm clip of every update
    bptt: int | None = None                # BPTT segment length; None: 4 (A, B, C), 8 (D, unstructured)
    update: Literal["segment", "trajectory"] = "trajectory"  # (ours) one update per batch (won the race) or per segment (paper)
    group_envs: bool = True                # (ours) a batch holds whole environments (5 trajectories each): Q etc. once per map
    unexpected_weight: float = 10.0        # Task D: loss weight of unexpected-obstacle steps
    epoch_batches: int = 100               # (ours) training batches per epoch; 0 = one full pass
    flush_denormal: bool = True            # (ours) denormal floats flushed to zero while training: values below
                                           # 1.2e-38 (soft-max tails, beliefs' far cells) made trained steps ~1.8x slower
    # --- early stopping -------------------------------------------------------
    patience: int = 15                     # epochs without improvement before the first lr decay
    later_patience: int = 5                # patience after the first decay
    decays: int = 5                        # lr decays in all (the first + four more); the next one stops
    decay: float = 0.8                     # lr factor of each decay
    # --- independent regime (ours: the paper leaves these open) ---------------------------
    ind_batch_size: int = 256              # labelled tuples per batch
    ind_lr: float = 1e-3                   # Adam lr of the independently trained models
    ind_actions: Literal["all", "taken"] = "all"  # (ours) T and R tuples: every action at each visited state,
                                           # answered by the world, or only the expert's (it never collides)
    vision_l2: float = 1e-4                # L2 weight on the vision CNN's conv layers
    vision_dir: Path | None = None         # shared vision pre-training; None -> runs/vision__<data>__s<seed>
    # --- reuse of another row's trained part (D7 <- D5's C, D8 <- D6's C*; dan/training/reuse.py) ---
    reuse: tuple[str, ...] = ()            # "ROW=DIR" run directories of reused rows; default: beside --out
    # --- the unstructured baselines' N x L x D search (dan/training/search.py) ----------
    search_epochs: int = 10                # (ours) epoch cap of each search point ("shorter training"); 0: no search
    search_envs: int | None = None         # train environments of each search point (None: as --envs)
    search_grid: str | None = None         # "N:L:D" comma lists, e.g. "3,4:128:512"; None: the spec's (the paper's grid)

    def validate(self) -> None:
        if (self.arch is None) == (self.arch_file is None):
            raise DanError("give exactly one of --arch ID or --arch-file FILE")
        if self.regime not in REGIMES:
            raise DanError(f"unknown regime {self.regime!r}; choose one of {', '.join(REGIMES)}")
        if self.device not in DEVICES:
            raise DanError(f"unknown device {self.device!r}; choose one of {', '.join(DEVICES)}")
        if self.ind_actions not in IND_ACTIONS:
            raise DanError(f"unknown {setting('ind_actions')} {self.ind_actions!r}; choose one of {', '.join(IND_ACTIONS)}")
        if self.update not in UPDATES:
            raise DanError(f"unknown update schedule {self.update!r}; choose one of {', '.join(UPDATES)}")
        _check_int("seed", self.seed, 0, MAX_SEED)
        # each loader worker is a process holding a copy of the dataset's open shards
        _check_int("workers", self.workers, 0, min(MAX_WORKERS, WORKERS_PER_CORE * (os.cpu_count() or 1)),
                   f"{WORKERS_PER_CORE} per core of this machine, at most {MAX_WORKERS}")
        _check_int("val_envs", self.val_envs, 1)
        _check_int("epoch_batches", self.epoch_batches, 0)
        _check_int("ind_batch_size", self.ind_batch_size, 1)
        for name in ("patience", "later_patience"):
            _check_int(name, getattr(self, name), 1)
        _check_int("decays", self.decays, 0)
        for name in ("envs", "max_epochs", "batch_size", "bptt"):
            v = getattr(self, name)
            if v is not None:
                _check_int(name, v, 1)
        if self.threads is not None:
            _check_int("threads", self.threads, 1, MAX_THREADS)
        for name in ("rmsprop_eps", "clip_norm", "ind_lr", "unexpected_weight"):
            if not _positive(getattr(self, name)):
                raise DanError(f"{setting(name)} must be a positive number, got {getattr(self, name)!r}")
        if self.lr is not None and not _positive(self.lr):
            raise DanError(f"{setting('lr')} must be a positive number, got {self.lr!r}")
        for name in ("rmsprop_decay", "decay"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 < v < 1):
                raise DanError(f"{setting(name)} must be in (0, 1), got {v!r}")
        if not (isinstance(self.vision_l2, (int, float)) and self.vision_l2 >= 0):
            raise DanError(f"{setting('vision_l2')} must be >= 0, got {self.vision_l2!r}")
        _check_int("search_epochs", self.search_epochs, 0)
        if self.search_envs is not None:
            _check_int("search_envs", self.search_envs, 1)
        if self.search_grid is not None:
            parse_grid(self.search_grid)
        if not isinstance(self.reuse, (tuple, list)):
            raise DanError(f"--reuse must be a list of ROW=DIR, got {self.reuse!r}")
        for r in self.reuse:
            parse_reuse(r)

    def to_json(self) -> dict[str, Any]:
        """Plain JSON types (paths as strings), for config.json."""
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise DanError(f"unknown train config fields {', '.join(unknown)}")
        kw = dict(d)
        for k in ("arch_file", "data", "out", "vision_dir"):
            if isinstance(kw.get(k), str):
                kw[k] = Path(kw[k])
        if isinstance(kw.get("reuse"), list):
            kw["reuse"] = tuple(kw["reuse"])
        return cls(**kw)


@dataclass(frozen=True)
class Derived:
    """Values that depend on the task / architecture, resolved once (saved in config.json)."""

    lr: float
    batch_size: int
    bptt: int
    out: Path
    run_name: str

    def to_json(self) -> dict[str, Any]:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(self).items()}


def run_name(arch_id: str, regime: str, seed: int) -> str:
    """STYLE.md: runs/<arch>__<regime>__s<seed>."""
    return f"{arch_id}__{regime}__s{seed}"


def derived(cfg: TrainConfig, arch_id: str, task: str, unstructured: bool = False) -> Derived:
    """The one place where per-task defaults are filled in."""
    if task not in TASK_LR:
        raise DanError(f"unknown task {task!r}; choose one of {', '.join(TASK_LR)}")
    lr = cfg.lr if cfg.lr is not None else (LR_UNSTRUCTURED if unstructured else TASK_LR[task])
    bs = cfg.batch_size if cfg.batch_size is not None else (BATCH_UNSTRUCTURED if unstructured else BATCH)
    bptt = cfg.bptt if cfg.bptt is not None else (BPTT_UNSTRUCTURED if unstructured else TASK_BPTT[task])
    name = run_name(arch_id, cfg.regime, cfg.seed)
    out = cfg.out if cfg.out is not None else Path("runs") / name
    return Derived(lr=lr, batch_size=bs, bptt=bptt, out=out, run_name=name)


def resolve_device(name: str):
    """``auto`` -> cuda when available, else cpu; ``cuda`` without a GPU is a one-line error."""
    import torch

    if name not in DEVICES:
        raise DanError(f"unknown device {name!r}; choose one of {', '.join(DEVICES)}")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise DanError("--device cuda: no CUDA device is available (use --device cpu or auto)")
    return torch.device(name)


def config_identity(cfg: TrainConfig) -> dict[str, Any]:
    """The fields that must match for ``--resume`` to continue a run exactly.

    Everything but what only affects speed or the bookkeeping of this invocation.
    """
    d = cfg.to_json()
    # reuse: where a reused run lives is bookkeeping; what it holds enters the identity as its
    # fingerprint. search_*: the unstructured search's scale enters as the identity's "search"
    # (runner.prepare); other rows ignore these fields, and runs started before they existed resume.
    for k in ("resume", "device", "threads", "out", "max_epochs", "progress", "wandb", "reuse", "search_epochs",
              "search_envs", "search_grid", "ddp", "snapshots"):
        d.pop(k, None)
    return json.loads(json.dumps(d))


def parse_reuse(item: str) -> tuple[str, Path]:
    """``--reuse ROW=DIR`` -> (row id, run directory)."""
    if not isinstance(item, str) or item.count("=") != 1 or not all(x.strip() for x in item.split("=")):
        raise DanError(f"--reuse takes ROW=DIR (e.g. D5=runs/D5__independent__s0), got {item!r}")
    row, path = (x.strip() for x in item.split("="))
    return row, Path(path)


def parse_grid(text: str) -> tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]]:
    """``--search-grid "N:L:D"`` (each a comma list of positive integers) -> (N values, L values, D values)."""
    from dan.training.archs import UNSTRUCTURED_MAX

    parts = text.split(":") if isinstance(text, str) and len(text) <= 1000 else []
    try:
        out = tuple(tuple(int(x) for x in p.split(",")) for p in parts)
    except ValueError:
        out = ()
    tops = (UNSTRUCTURED_MAX["n_conv"], UNSTRUCTURED_MAX["lstm"], UNSTRUCTURED_MAX["hidden"])
    if len(out) != 3 or not all(out) or any(not 1 <= v <= top for p, top in zip(out, tops) for v in p):
        raise DanError(f"--search-grid takes N:L:D, each a comma list of integers in 1..{tops[0]}, 1..{tops[1]}, "
                       f"1..{tops[2]} (e.g. 3,4,5:128,256,512:512,1024,2048), got {text!r}")
    dup = [p for p in out if len(set(p)) != len(p)]
    if dup:
        raise DanError(f"--search-grid {text!r} lists a value twice ({','.join(map(str, dup[0]))}); each point "
                       f"would be trained twice")
    return out  # type: ignore[return-value]


def _positive(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0


def _check_int(name: str, v: object, lo: int, hi: int | None = None, why: str = "") -> None:
    if not isinstance(v, int) or isinstance(v, bool) or v < lo or (hi is not None and v > hi):
        span = f">= {lo}" if hi is None else f"in {lo}..{hi}" + (f" ({why})" if why else "")
        raise DanError(f"{setting(name)} must be an integer {span}, got {v!r}")


def read_config_file(path: Path) -> dict[str, Any]:
    """``--config FILE``: a JSON or TOML table of :class:`TrainConfig` fields (as ``config.json``'s
    ``config`` holds them); unknown fields are refused by :meth:`TrainConfig.from_json`."""
    path = Path(path)
    try:
        text = read_regular(path, MAX_CONFIG_BYTES, "train config").decode("utf-8")
    except UnicodeDecodeError:
        raise DanError(f"--config {path} is not UTF-8 text") from None
    suffix = path.suffix.lower()
    if suffix not in (".json", ".toml"):
        raise DanError(f"--config {path}: use a .json or .toml file")
    try:
        data = tomllib.loads(text) if suffix == ".toml" else json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError, RecursionError) as e:
        raise DanError(f"--config {path} is not valid {suffix[1:].upper()}: {str(e).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise DanError(f"--config {path}: expected a table of train config fields at the top level")
    return data


def config_from(fields: dict[str, Any], given: dict[str, Any], file: Path | None = None) -> TrainConfig:
    """The run's configuration: the defaults, then ``fields`` (``--config FILE``'s), then the
    flags ``given`` on the command line (a flag wins over the file)."""
    try:
        return TrainConfig.from_json(fields | given)
    except DanError as e:
        raise DanError(f"--config {file}: {e}" if file is not None else str(e)) from None
