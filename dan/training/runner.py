"""One run, prepared then executed: the orchestration above the training phases.

:func:`prepare` validates the architecture, the dataset and the runs a row reuses parts from
(every refusal happens here, before anything is written), seeds, and builds the network;
:func:`execute` opens the run directory, loads the shared vision CNN where the row needs it,
and runs the phases in order, each with the run's :class:`~dan.training.context.RunContext`:
the independent models (:mod:`dan.training.independent`), the C / C* controller
(:mod:`dan.training.controllers`) and the e2e curriculum (:mod:`dan.training.e2e`). The phases
share one loop (:mod:`dan.training.loop`) and import nothing from here.
"""

from __future__ import annotations

import platform
import time
from dataclasses import dataclass
from typing import Any

import torch

from dan.datasets import DatasetReader
from dan.datasets.schema import render_settings
from dan.errors import DanError
from dan.rng import seed_everything
from dan.sim import task_spec
from dan.training import reuse
from dan.training.algorithms import choice
from dan.training.archs import ArchSpec, get_arch, load_arch_file
from dan.training.config import Derived, TrainConfig, config_identity, derived, resolve_device
from dan.training.context import RunContext
from dan.training.controllers import controller_phase, train_controller
from dan.training.dan import build
from dan.training.distributed import LOCAL, Dist
from dan.training.e2e import train_e2e
from dan.training.harness import Run
from dan.training.independent import independent_models, pretrained_vision, train_independent
from dan.training.rundir import FINGERPRINT_OF, LAST, RunDir, dataset_fingerprint, legacy_fingerprint, package_version


def load_spec(cfg: TrainConfig) -> ArchSpec:
    """The row ``cfg`` names: a table id (``--arch``) or an architecture file (``--arch-file``)."""
    return get_arch(cfg.arch) if cfg.arch is not None else load_arch_file(cfg.arch_file)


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


@dataclass
class Prepared:
    """A run validated and built, nothing written yet (:func:`prepare`); :func:`execute` runs it."""

    cfg: TrainConfig
    spec: ArchSpec
    d: Derived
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
    fingerprint, legacy = dataset_fingerprint(cfg.data), legacy_fingerprint(cfg.data)
    reused = reuse.resolve(cfg, spec, net, d.out, (fingerprint, legacy))  # refuses a missing or foreign reused run
    reuse.apply(net, reused)
    identity = {"spec": spec.to_dict(), "config": config_identity(cfg), "derived": d.to_json() | {"out": None},
                "data_fingerprint": fingerprint}
    if reused:
        identity["reused"] = {r.part: r.fingerprint for r in reused}
    if search is not None:
        identity["search"] = search
    phases = ([name for name, _ in alone] + ([ctrl_phase] if ctrl_phase else [])
              + ([st.name for st in spec.curriculum] if spec.joint else []))
    # refuses a foreign --out before anything is written; a run with no checkpoint yet (C1 has no
    # phase: it checkpoints only when complete) starts again under --resume
    rd = RunDir(d.out, identity, resume=cfg.resume, data_aliases=(legacy,))
    dist.barrier()  # every rank has checked --out before rank 0 writes into it

    splits = reader.info["splits"]
    record = {
        "spec": spec.to_dict(), "config": cfg.to_json(), "derived": d.to_json(),
        "data": {"path": str(cfg.data.resolve()), "fingerprint": fingerprint,
                 "info_sha256_of": FINGERPRINT_OF},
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
    cfg, spec, net, rd, device, d, dist = p.cfg, p.spec, p.net, p.rd, p.device, p.d, p.dist
    if not started and dist.main:  # rank 0 alone writes the run directory (the others keep the same state)
        rd.start(p.record, wandb=cfg.wandb)
    dist.barrier()
    rd.info(f"{'resume' if cfg.resume else 'start'} {spec.id} --regime {cfg.regime} on {cfg.data} ({device}"
            f"{f', {dist.world} DDP processes' if dist.world > 1 else ''})")
    rd.info(f"kernels: {choice.summary(p.record['kernels'])}")
    run = Run(rd, spec.id, net, cfg.max_epochs, writer=dist.main, snapshots=cfg.snapshots)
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
        ctx = RunContext(cfg, spec, net, run, device, d, dist)
        nxt = train_independent(ctx)
        nxt = train_controller(ctx, first_phase=nxt)
        if spec.joint:
            train_e2e(ctx, first_phase=nxt)
        run.complete()
        dist.barrier()  # rank 0's best.pt and last.pt are on disk before any rank returns
        return _summary(run, d) | ranks
    finally:
        rd.close()


def _summary(run: Run, d: Derived, already: bool = False) -> dict[str, Any]:
    rows = run.rows
    last_stage = rows[-1]["stage"] if rows else None
    best = min((r["val/loss"] for r in rows if r["stage"] == last_stage), default=float("nan"))
    return {"out": str(d.out), "epochs": len(rows), "updates": run.steps, "wall_s": run.wall_s(),
            "best_val_loss": best, "last_stage": last_stage, "already_complete": already}




__all__ = ["Prepared", "prepare", "execute", "load_spec"]
