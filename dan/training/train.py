"""``train(cfg)``: the one entry of `danctl train` (both regimes, fresh or resumed).

Order (:func:`prepare`): validate the config, the architecture, the regime, the dataset and the
runs a row reuses parts from — every refusal happens here, before anything is written — then
seed and build; (:func:`execute`) open the run directory, load the shared vision CNN where the
row needs it, train the independent models, the C / C* controller, the e2e curriculum, and mark
the run complete. The unstructured baselines first search N x L x D (:mod:`dan.training.search`).
"""

from __future__ import annotations

import ctypes
import platform
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import torch

from dan.datasets import DatasetReader
from dan.datasets.schema import render_settings
from dan.errors import DanError
from dan.rng import seed_everything
from dan.sim import task_spec
from dan.training.config import TrainConfig, config_identity, derived, resolve_device
from dan.training.distributed import LOCAL, Dist
from dan.training.harness import Run
from dan.training.rundir import LAST, RunDir, dataset_fingerprint, package_version


def load_spec(cfg: TrainConfig):
    from dan.training.archs import get_arch, load_arch_file
    return get_arch(cfg.arch) if cfg.arch is not None else load_arch_file(cfg.arch_file)


def admitted_regime(spec) -> str:
    """A row with DAN(...) trains e2e (its other parts alone first); one without, independently."""
    return "e2e" if spec.joint else "independent"


def _check_dataset(reader: DatasetReader, cfg: TrainConfig, spec, needs_vision_training: bool) -> DatasetReader:
    ts = task_spec(spec.task)
    images_needed = any(st.observation == "image" for st in spec.curriculum) if cfg.regime == "e2e" else False
    if images_needed or needs_vision_training:
        if not reader.has_images(ts.traj_kind):
            raise DanError(f"{cfg.data} has no images (generated with --no-images); {spec.id} (task {spec.task}) "
                           f"needs them")
    for split, want in (("train", cfg.envs), ("val", 1)):
        if split not in reader.info["splits"]:
            raise DanError(f"{cfg.data} has no {split} split")
        n = int(reader.info["splits"][split]["n_envs"])
        if want is not None and want > n:
            raise DanError(f"--envs {want}: {cfg.data} has only {n} {split} environments")
    return reader


@contextmanager
def denormals_flushed(on: bool) -> Iterator[None]:
    """Run the block with denormal floats flushed to zero (``TrainConfig.flush_denormal``), then
    restore the process default (off): numpy and the simulators use the same CPU flags, and the
    datasets' bytes are defined without flushing. The flag is per thread; torch's intra-op
    threads inherit it when they are created (at the run's first parallel op)."""
    torch.set_flush_denormal(on)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


def keep_freed_memory() -> bool:
    """Ask the C library's allocator (glibc malloc) to keep freed memory for reuse: no trimming
    of the heap back to the OS, and blocks up to 32 MiB (glibc's largest threshold) from the heap
    instead of fresh mmaps. A training step allocates and frees about the same memory every batch;
    handing it back and page-faulting it in again cost ~10 % of a trained B4 step (measured,
    benchmarks/train.py --baseline-rev). Results are unchanged; the process keeps its peak
    memory. Returns False where the allocator is not glibc's (nothing is changed there)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3            # glibc's malloc.h
    return bool(mallopt(M_TRIM_THRESHOLD, 1 << 30)) and bool(mallopt(M_MMAP_THRESHOLD, 32 << 20))


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Train (or resume) one run; returns a summary (run directory, epochs, best validation loss)."""
    cfg.validate()
    keep_freed_memory()
    with denormals_flushed(cfg.flush_denormal):
        return _train(cfg)


def _train(cfg: TrainConfig) -> dict[str, Any]:
    spec = load_spec(cfg)
    if spec.unstructured is None and (cfg.search_grid is not None or cfg.search_envs is not None):
        raise DanError(f"--search-grid / --search-envs are for the unstructured rows (U-A ... U-D); {spec.id} has "
                       f"no N x L x D search")
    want = admitted_regime(spec)
    if cfg.regime != want:
        raise DanError(f"architecture {spec.id} ({spec.architecture}) trains with --regime {want}, not {cfg.regime}")
    from dan.training import distributed
    ddp = cfg.ddp or distributed.torchrun_env()
    if ddp and cfg.regime != "e2e":
        raise DanError("data-parallel training (torchrun, --ddp) is for --regime e2e; the independent regime's "
                       "models are small: train them in one process")
    if spec.unstructured is not None and cfg.search_epochs > 0:
        if ddp:
            raise DanError(f"{spec.id}: the unstructured search runs in one process; run it without torchrun/--ddp")
        from dan.training.search import train_with_search
        return train_with_search(cfg, spec)
    dist = distributed.setup(cfg.ddp, resolve_device(cfg.device))  # one process unless torchrun started several
    try:
        return execute(prepare(cfg, spec, dist=dist))
    finally:
        distributed.teardown(dist)


@dataclass
class Prepared:
    """A run validated and built, nothing written yet (:func:`prepare`); :func:`execute` runs it."""

    cfg: TrainConfig
    spec: Any
    d: Any
    device: torch.device
    net: torch.nn.Module
    alone: list
    needs_vision: bool
    fingerprint: str
    record: dict[str, Any]
    rd: RunDir
    dist: Dist = LOCAL          # this process's place in a torchrun job (one process by default)


def prepare(cfg: TrainConfig, spec, search: dict[str, Any] | None = None, dist: Dist = LOCAL) -> Prepared:
    """Every refusal of a run (architecture, dataset, reused runs, --out) and its network; writes nothing.
    ``search``: the unstructured search's identity (its run directory starts before any checkpoint)."""
    d = derived(cfg, spec.id, spec.task, unstructured=spec.unstructured is not None)
    device = dist.device if dist.world > 1 else resolve_device(cfg.device)

    from dan.training import reuse
    from dan.training.algorithms import choice
    from dan.training.controllers import controller_phase
    from dan.training.dan import build
    from dan.training.independent import independent_models
    seed_everything(cfg.seed, cfg.deterministic)
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    reader = DatasetReader(cfg.data, verify=False)  # shards are verified by the loaders on first read
    render = render_settings(reader.info)           # the dataset's camera sizes the vision input
    render.camera.validate()                        # bounded before the network is built
    net = build(spec, seed=cfg.seed, camera=render.camera).to(device)
    alone = independent_models(net)  # refuses rows whose parts we cannot train alone yet
    ctrl_phase = controller_phase(net)
    needs_vision = "vision" in net.models and "V" in spec.pretrained
    _check_dataset(reader, cfg, spec, needs_vision)
    fingerprint = dataset_fingerprint(cfg.data)
    reused = reuse.resolve(cfg, spec, net, d.out, fingerprint)  # refuses a missing or foreign reused run
    reuse.apply(net, reused)
    identity = {"spec": spec.to_dict(), "config": config_identity(cfg), "derived": d.to_json() | {"out": None},
                "data_fingerprint": fingerprint}
    if reused:
        identity["reused"] = {r.part: r.fingerprint for r in reused}
    if search is not None:
        identity["search"] = search
    phases = ([name for name, _ in alone] + ([ctrl_phase] if ctrl_phase else [])
              + ([st.name for st in spec.curriculum] if spec.joint else []))
    # refuses a foreign --out before anything is written; a run with no phase (C1) checkpoints only
    # when complete, so its --resume needs none
    rd = RunDir(d.out, identity, resume=cfg.resume, checkpoint_required=search is None and bool(phases))
    dist.barrier()  # every rank has checked --out before rank 0 writes into it

    splits = reader.info["splits"]
    record = {
        "spec": spec.to_dict(), "config": cfg.to_json(), "derived": d.to_json(),
        "data": {"path": str(cfg.data.resolve()), "fingerprint": fingerprint,
                 "info_sha256_of": "meta/info.json"},
        # what eval renders with (dan.eval.runs): the camera and scene of the dataset's images
        "camera": render.camera.as_dict(), "scene": render.scene.as_dict(),
        "scale": {"train_envs": cfg.envs or int(splits["train"]["n_envs"]),
                  "train_envs_available": int(splits["train"]["n_envs"]),
                  "val_envs": min(cfg.val_envs, int(splits["val"]["n_envs"])),
                  "traj_per_env": int(reader.info.get("traj_per_env", 5)),
                  "epoch_batches": cfg.epoch_batches, "batch_size": d.batch_size},
        "device": str(device), "torch": torch.__version__, "package_version": package_version(),
        "host": platform.node(), "threads": torch.get_num_threads(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "world_size": dist.world,
        "phases": phases,
        "kernels": choice.decisions(device),  # C or torch per fused kernel, and why (measured once per machine)
    }
    if reused:
        record["reused"] = [r.record() for r in reused]
    return Prepared(cfg, spec, d, device, net, alone, needs_vision, fingerprint, record, rd, dist)


def execute(p: Prepared, started: bool = False) -> dict[str, Any]:
    """Run a prepared run: open its directory (unless ``started``), train every phase, mark it complete."""
    from dan.training.algorithms import choice
    from dan.training.controllers import train_controller
    from dan.training.independent import pretrained_vision, train_independent

    cfg, spec, net, rd, device, d, dist = p.cfg, p.spec, p.net, p.rd, p.device, p.d, p.dist
    if not started and dist.main:  # rank 0 alone writes the run directory (the others keep the same state)
        rd.start(p.record, wandb=cfg.wandb)
    dist.barrier()
    rd.info(f"{'resume' if cfg.resume else 'start'} {spec.id} --regime {cfg.regime} on {cfg.data} ({device}"
            f"{f', {dist.world} DDP processes' if dist.world > 1 else ''})")
    rd.info(f"kernels: {choice.summary(p.record['kernels'])}")
    run = Run(rd, spec.id, net, cfg.max_epochs, writer=dist.main)
    ranks = {"rank": dist.rank, "world_size": dist.world}
    try:
        if cfg.resume and (rd.path / LAST).is_file():
            run.load()
            if run.was_complete:
                rd.info("nothing to do: the run is complete")
                return _summary(run, d, already=True) | ranks
        if p.needs_vision:  # under DDP rank 0 trains the shared CNN (if not done) while the others wait, then load it
            if not dist.main:
                dist.barrier()
            cnn = pretrained_vision(cfg, net, device, p.fingerprint, log=rd.info)
            if dist.main:
                dist.barrier()
            net.load_pretrained_vision(cnn)
        nxt = train_independent(cfg, spec, net, run, device)
        nxt = train_controller(cfg, spec, net, run, device, d, first_phase=nxt, dist=dist)
        if spec.joint:
            from dan.training.e2e import train_e2e
            train_e2e(cfg, spec, net, run, device, d, first_phase=nxt, dist=dist)
        run.complete()
        dist.barrier()  # rank 0's best.pt and last.pt are on disk before any rank returns
        return _summary(run, d) | ranks
    finally:
        rd.close()


def _summary(run: Run, d, already: bool = False) -> dict[str, Any]:
    rows = run.rows
    last_stage = rows[-1]["stage"] if rows else None
    best = min((r["val/loss"] for r in rows if r["stage"] == last_stage), default=float("nan"))
    return {"out": str(d.out), "epochs": len(rows), "updates": run.steps, "wall_s": run.wall_s(),
            "best_val_loss": best, "last_stage": last_stage, "already_complete": already}


__all__ = ["train", "prepare", "execute", "Prepared", "load_spec", "admitted_regime", "denormals_flushed"]
