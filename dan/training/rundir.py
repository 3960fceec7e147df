"""The run directory ``runs/<arch>__<regime>__s<seed>/`` (STYLE.md) and its files.

    config.json   the architecture spec, the full TrainConfig, the derived values, the dataset
                  path and fingerprint (sha256 of its meta/info.json less the stats), the scale, the device
                  and the package version; written first, atomically
    metrics.csv   one row per epoch and stage/model (losses, action accuracy, lr, wall time);
                  rewritten whole from the checkpoint's rows, so it never runs ahead of it
    best.pt       the best-validation model of the current stage (and of each finished one)
    last.pt       the last complete checkpoint (everything needed to resume exactly)
    train.log     a human-readable log, appended
    tb/           TensorBoard events, whenever ``tensorboard`` is importable (the tensorboard extra)
    .lock         held (``flock``) while a trainer runs in the directory; the kernel releases it
                  when the process ends, however it ends

An ``--out`` that already holds something else (another run, a run of a different config,
or files that are not a run) is refused with one line before anything is written; so is a
directory another trainer is running in. Files are read as a run directory from elsewhere may
hold them: regular files only, no link followed (:mod:`dan.safeio`). ``--resume`` of a run that
was stopped before its first checkpoint starts it again from the beginning.
"""

from __future__ import annotations

import csv
import fcntl
import hashlib
import importlib.metadata
import importlib.util
import io
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

from dan.errors import DanError
from dan.safeio import read_json, read_regular
from dan.training.checkpoint import write_atomic

CONFIG = "config.json"
METRICS = "metrics.csv"
BEST = "best.pt"
LAST = "last.pt"
SNAPSHOTS = "snapshots"  # <phase>-<epoch>.pt: the whole model after each epoch (--snapshots)
LOG = "train.log"
TB = "tb"
LOCK = ".lock"
MAX_METRICS_BYTES = 256 << 20     # ~100 bytes a row: millions of epochs
RUN_FORMAT = "danctl-run"

# metrics.csv columns; losses of models that a row does not train are left empty. train/skipped:
# e2e updates skipped in the epoch for a non-finite gradient (dan.training.loop.update_step).
METRIC_COLUMNS = ("stage", "epoch", "step", "train/loss", "val/loss", "train/acc", "val/acc", "lr", "event",
                  "epoch_s", "wall_s", "cpu_s", "train/skipped")


FINGERPRINT_OF = "meta/info.json less its stats"


def _manifest(data: str | Path) -> bytes:
    p = Path(data) / "meta" / "info.json"
    try:
        return p.read_bytes()
    except OSError:
        raise DanError(f"{data} is not a finished danctl dataset (cannot read meta/info.json)") from None


def dataset_fingerprint(data: str | Path) -> str:
    """sha256 of the dataset's manifest (its config and every shard's checksum) less its ``stats``:
    those are the last gen run's timings and memory, which a rerun that keeps every shard rewrites,
    so the same data generated again, or checked again, keeps its fingerprint."""
    raw = _manifest(data)
    try:
        info = json.loads(raw)
    except ValueError:
        raise DanError(f"{data}: meta/info.json is damaged (not JSON)") from None
    if not isinstance(info, dict):
        raise DanError(f"{data}: meta/info.json is damaged (not an object)")
    info.pop("stats", None)
    return hashlib.sha256(json.dumps(info, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def legacy_fingerprint(data: str | Path) -> str:
    """sha256 of the manifest's bytes, the fingerprint runs recorded before :func:`dataset_fingerprint`
    left out the stats; a run that recorded it still resumes, and is still reused, on that dataset."""
    return hashlib.sha256(_manifest(data)).hexdigest()


def package_version() -> str:
    try:
        return importlib.metadata.version("danctl")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def write_text_atomic(path: Path, text: str) -> None:
    write_atomic(path, lambda f: f.write(text.encode("utf-8")))


class RunDir:
    """Open (``resume``) or create a run directory; refuses one that holds anything else.

    ``identity``: the JSON-able dict that must match for a resume (spec + config identity +
    dataset fingerprint); ``record``: what config.json holds besides it (device, scale, ...).
    Nothing is written until :meth:`start`.
    """

    def __init__(self, path: str | Path, identity: dict[str, Any], resume: bool, data_aliases: tuple[str, ...] = ()):
        self.path = Path(path)
        self.identity = json.loads(json.dumps(identity))
        self.resume = resume
        cfg_file = self.path / CONFIG
        if self.path.exists() and not self.path.is_dir():
            raise DanError(f"--out {self.path} is a file, not a run directory")
        # a lock file alone is what a trainer stopped before config.json leaves: no run yet
        existing = [p.name for p in self.path.iterdir() if p.name != LOCK] if self.path.is_dir() else []
        self._lock_fd: int | None = None
        if resume:
            if not cfg_file.is_file():
                raise DanError(f"--resume: {self.path} holds no run (no {CONFIG}); start it without --resume")
            saved = self._read_config(cfg_file)
            if not same_run(saved.get("identity"), self.identity, data_aliases):
                raise DanError(f"--resume: {self.path} holds a run of another configuration "
                               f"({_first_difference(saved.get('identity'), self.identity)}); "
                               f"resume with the same arguments or choose another --out")
            # No checkpoint (stopped in set-up or in its first epoch): nothing trained is kept, so
            # the run starts again from the beginning in the same directory (the trainer sees no
            # last.pt); the unstructured search resumes from its points' own checkpoints.
        elif existing:
            if cfg_file.is_file():
                saved = self._read_config(cfg_file)
                if same_run(saved.get("identity"), self.identity, data_aliases):
                    raise DanError(f"--out {self.path} already holds this run; pass --resume to continue it "
                                   f"or choose another --out")
                raise DanError(f"--out {self.path} holds another run ({_first_difference(saved.get('identity'), self.identity)}); "
                               f"choose another --out")
            raise DanError(f"--out {self.path} is not empty and holds no run; choose another --out")
        self.log: logging.Logger | None = None
        self.tb = None
        self.wb = None
        self.echo = True     # print each epoch's line on stderr (epoch_line)

    @staticmethod
    def _read_config(p: Path) -> dict:
        try:
            d = read_json(p, "run config")
        except DanError as e:
            raise DanError(f"{e}; choose another --out") from None
        if not isinstance(d, dict) or d.get("format") != RUN_FORMAT:
            raise DanError(f"{p} is not a danctl run config; choose another --out")
        return d

    def start(self, record: dict[str, Any], tensorboard: bool = True, purge_step: int | None = None,
              wandb: bool = False) -> None:
        """Create the directory and config.json (fresh run) and open the log (and TensorBoard, and
        with ``wandb`` a Weights & Biases run: offline, under the run directory, unless WANDB_MODE
        says otherwise, so it never waits on a network)."""
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock()
        if not self.resume:
            if (self.path / CONFIG).exists():  # another trainer started a run here after our checks
                self.close()
                raise DanError(f"--out {self.path} now holds a run started meanwhile; choose another --out")
            doc = {"format": RUN_FORMAT, "identity": self.identity, **record}
            write_text_atomic(self.path / CONFIG, json.dumps(doc, indent=2, sort_keys=True) + "\n")
        else:
            self._record_cap(record)
        self.log = logging.getLogger(f"danctl.train.{id(self)}")
        self.log.propagate = False
        self.log.setLevel(logging.INFO)
        h = logging.FileHandler(self.path / LOG)
        h.setFormatter(logging.Formatter("%(asctime)s %(message)s", "%Y-%m-%d %H:%M:%S"))
        self.log.addHandler(h)
        if tensorboard and importlib.util.find_spec("tensorboard") is not None:
            from torch.utils.tensorboard import SummaryWriter
            self.tb = SummaryWriter(str(self.path / TB), purge_step=purge_step)
        if wandb:
            try:
                import wandb as wb
            except ImportError:
                self.close()
                raise DanError("--wandb needs the wandb package: pip install 'danctl[wandb]'") from None
            self.wb = wb.init(project=os.environ.get("WANDB_PROJECT", "danctl"), name=self.path.name,
                              dir=str(self.path), mode=os.environ.get("WANDB_MODE", "offline"),
                              config=json.loads(json.dumps(record, default=str)))

    def _record_cap(self, record: dict[str, Any]) -> None:
        """A resume under another epoch cap (``--max-epochs`` may change between sittings) records
        the cap in force, so config.json says how the run's stages were bounded."""
        cap = (record.get("config") or {}).get("max_epochs", None)
        doc = self._read_config(self.path / CONFIG)
        saved = doc.get("config")
        if isinstance(saved, dict) and "max_epochs" in (record.get("config") or {}) and saved.get("max_epochs") != cap:
            saved["max_epochs"] = cap
            write_text_atomic(self.path / CONFIG, json.dumps(doc, indent=2, sort_keys=True) + "\n")

    def _lock(self) -> None:
        """Hold ``.lock`` (an exclusive flock) until :meth:`close` or the process's end: a second
        trainer in the same directory is refused instead of interleaving checkpoints and logs."""
        if self._lock_fd is not None:
            return
        try:
            fd = os.open(self.path / LOCK, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | os.O_CLOEXEC, 0o644)
        except OSError as e:
            raise DanError(f"cannot lock {self.path / LOCK}: {e.strerror or e}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise DanError(f"another danctl train is running in {self.path} (it holds {LOCK}); wait for it "
                           f"to end or choose another --out") from None
        self._lock_fd = fd

    def update_record(self, fields: dict[str, Any]) -> None:
        """Replace fields of config.json's record, atomically (the identity stays): the unstructured
        search writes the point it chose, which is known only after the run directory started."""
        doc = self._read_config(self.path / CONFIG)
        doc.update(json.loads(json.dumps(fields)))
        doc["identity"] = self.identity
        write_text_atomic(self.path / CONFIG, json.dumps(doc, indent=2, sort_keys=True) + "\n")

    def info(self, msg: str) -> None:
        if self.log is not None:
            self.log.info(msg)

    def write_metrics(self, rows: list[dict[str, Any]]) -> None:
        """Rewrite metrics.csv whole from ``rows`` (the checkpoint's copy)."""
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=METRIC_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k)) for k in METRIC_COLUMNS})
        write_text_atomic(self.path / METRICS, buf.getvalue())

    def epoch_line(self, row: dict[str, Any]) -> str:
        """The one line an epoch prints: stage, epoch, train/val loss and accuracy, lr, seconds."""
        def f(k: str, fmt: str = ".4f") -> str:
            v = row.get(k)
            return "-" if not isinstance(v, (int, float)) or v != v else format(v, fmt)
        line = (f"{row.get('stage', '')} epoch {row.get('epoch')}: train loss {f('train/loss')} acc {f('train/acc', '.3f')}"
                f" | val loss {f('val/loss')} acc {f('val/acc', '.3f')} | lr {f('lr', '.3g')} | {f('epoch_s', '.1f')} s"
                + (f" ({row['event']})" if row.get("event") not in (None, "", "none") else ""))
        if self.echo:
            print(line, file=sys.stderr, flush=True)
        return line

    def scalars(self, row: dict[str, Any], step: int) -> None:
        if self.wb is not None:
            self.wb.log({f"{row.get('stage', '')}/{k}": v for k, v in row.items()
                         if ("/" in k or k == "lr") and isinstance(v, (int, float)) and v == v}, step=step)
        if self.tb is None:
            return
        for k, v in row.items():
            if "/" in k and isinstance(v, (int, float)) and v == v:
                self.tb.add_scalar(f"{row.get('stage', '')}/{k}", v, step)
        self.tb.add_scalar(f"{row.get('stage', '')}/lr", row.get("lr", 0.0), step)
        self.tb.flush()

    def close(self) -> None:
        if self.log is not None:
            for h in list(self.log.handlers):
                h.close()
                self.log.removeHandler(h)
        if self.tb is not None:
            self.tb.close()
            self.tb = None
        if self.wb is not None:
            self.wb.finish()
            self.wb = None
        if self._lock_fd is not None:
            os.close(self._lock_fd)     # releases the flock
            self._lock_fd = None


def read_metrics(path: str | Path) -> list[dict[str, str]]:
    data = read_regular(Path(path) / METRICS, MAX_METRICS_BYTES, "metrics file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise DanError(f"{Path(path) / METRICS} is damaged (not UTF-8 text)") from None
    return list(csv.DictReader(io.StringIO(text, newline="")))


def same_run(saved: Any, identity: dict[str, Any], data_aliases: tuple[str, ...] = ()) -> bool:
    """Whether a saved identity is this run's. The dataset enters as its fingerprint (the sha256 of
    a manifest that holds every shard's checksum), so the path it was given by (``d6``, its absolute
    path, a path through another mount) does not matter; ``data_aliases``: other fingerprints of
    the same dataset (:func:`legacy_fingerprint`)."""
    if not isinstance(saved, dict):
        return False
    if data_aliases and saved.get("data_fingerprint") in data_aliases:
        saved = {**saved, "data_fingerprint": identity.get("data_fingerprint")}

    def without_path(ident: dict) -> dict:
        if not ident.get("data_fingerprint") or not isinstance(ident.get("config"), dict):
            return ident
        return {**ident, "config": {k: v for k, v in ident["config"].items() if k != "data"}}
    return without_path(saved) == without_path(identity)


def _fmt(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}" if v == v else "nan"
    return v


def _first_difference(a: Any, b: Any, prefix: str = "") -> str:
    """A short description of where two identity dicts differ (for the refusal line)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if a.get(k) != b.get(k):
                return _first_difference(a.get(k), b.get(k), f"{prefix}{k}.")
        return "identical"
    return f"{prefix.rstrip('.')}: {a!r} there, {b!r} now"
