"""``evaluate(cfg)``: closed-loop evaluation of a policy in test500.

Each env's fixed episodes come from ``dan.sim.episodes`` (no dataset on disk is read); episodes
run in lockstep batches of ``batch`` envs on ``MazeVectorEnv`` (images rendered online), in
``workers`` spawned processes. Every episode is a pure function of (policy, env, episode), so the
results are identical for any ``workers`` and ``batch`` (tested). Output, published atomically
into ``out`` (a temp dir renamed at the end; nothing is left on failure):

    episodes.csv    env, episode, success, steps, collisions, discounted_return, unexpected_steps
    summary.json    success rate, mean steps (successful only), collision rate (% episodes with
                    >= 1 collision), mean discounted return, each with its 95 % CI (dan.eval.metrics)
    config.json     the resolved EvalConfig
    videos/         --video K: the first K episodes as VP9 WebM (+ one PNG frame each)

``unexpected_steps``: steps whose observation showed an obstacle cell missing from the robot's
map for the first time (only Task D's walls-only map has any). The dataset's ``n_unexpected``
counts the subset of those where the expert changed its action, so for the expert
``unexpected_steps >= n_unexpected``.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import torch

import dan
from dan.errors import DanError
from dan.procs import die_with_parent
from dan.safeio import published_dir
from dan.eval import journal
from dan.eval.config import EvalConfig
from dan.eval.reference import reference_policy
from dan.eval.env import MazeVectorEnv
from dan.eval.metrics import summarize
from dan.sim import GAMMA, NavPOMDP, SetFilter, task_spec
from dan.worldgen import GRID

CSV_COLUMNS = ("env", "episode", "success", "steps", "collisions", "discounted_return", "unexpected_steps")


@dataclass
class EvalResult:
    out: Path
    rows: list[dict]
    summary: dict


def _build_policy(cfg: EvalConfig):
    if cfg.policy is not None:
        return reference_policy(cfg.policy, cfg.task, cfg.seed)
    from dan.eval.runs import load_policy, open_run
    return load_policy(open_run(cfg.run, cfg.task))


class ExactBelief:
    """The belief the clairvoyant expert holds in one episode (true model, all-obstacle bits: its
    ``dan.sim.SetFilter``), shown in videos and ``show run`` for policies that hold none."""

    def __init__(self, pomdp: NavPOMDP, init_belief: np.ndarray, start: int):
        """``init_belief``: the episode's (S,) bool initial set; ``start``: the true start."""
        self.filter = SetFilter.of(pomdp, "all")
        self.members = self.filter.observe_first(np.flatnonzero(init_belief), int(self.filter.obs[start]))

    def step(self, action: int, state: int) -> None:
        """After ``action`` brought the robot to ``state`` (and it observed there)."""
        self.members = self.filter.update(self.members, action, int(self.filter.obs[state]))

    def belief(self) -> np.ndarray:
        """(S,) float64, sums to 1 while the episode runs."""
        return self.filter.distribution(self.members)


def obs_tensor(kind: str, x: np.ndarray) -> torch.Tensor:
    if kind == "state":
        return torch.as_tensor(x, dtype=torch.long)
    if kind == "bits":
        return torch.as_tensor(x, dtype=torch.float32)
    return torch.as_tensor(x)                    # image: uint8 (B, 40, 80, 3)


def run_batch(cfg: EvalConfig, pairs: list[tuple[int, int]], video_dir: str | None = None,
              video_pairs: frozenset = frozenset(), policy=None) -> tuple[list[dict], int]:
    """Evaluate episodes ``pairs`` [(env, episode), ...] in lockstep; (rows, frames rendered).
    ``policy``: any object with the Policy protocol (default: the one ``cfg`` names)."""
    torch.set_num_threads(cfg.threads)
    policy = _build_policy(cfg) if policy is None else policy
    spec = task_spec(cfg.task)
    env = MazeVectorEnv(len(pairs), cfg.task, cfg.split, max_steps=cfg.max_steps, camera=cfg.camera, scene=cfg.scene)
    try:
        idx = np.array([p[0] for p in pairs], np.int64)
        eps = np.array([p[1] for p in pairs], np.int64)
        obs, info = env.reset(options={"index": idx, "episode": eps})
        from dan.training.policy import EpisodeContext
        ctx = EpisodeContext(map=torch.as_tensor(obs["map"]).bool(), goal=torch.as_tensor(obs["goal"]),
                             init_belief=torch.as_tensor(obs["belief"]), env_ids=torch.as_tensor(idx),
                             episode_ids=torch.as_tensor(eps), task=cfg.task, episodes=tuple(env.episodes))
        eng = env.engine
        recording = [r for r, p in enumerate(pairs) if p in video_pairs]
        frames = {r: [] for r in recording}
        exact = {r: ExactBelief(eng.batch.pomdps[r], env.episodes[r].belief, int(eng.state[r])) for r in recording}
        prev = torch.full((len(pairs),), -1, dtype=torch.long)
        with torch.no_grad():   # reset too: a trained row's VI would otherwise keep every sweep for backward
            state = policy.reset(ctx)
            while not info["done"].all():
                values, state = policy.step(state, obs_tensor(spec.observation, obs[spec.observation]), prev)
                actions = values.argmax(1).cpu().numpy()
                if recording:
                    _record(frames, exact, recording, eng, state, actions)
                obs, _, _, _, info = env.step(actions)
                prev = torch.as_tensor(actions, dtype=torch.long)
        if recording:
            _record(frames, exact, recording, eng, state, None)
            _write_videos(video_dir, pairs, frames)
        rows = [{"env": int(i), "episode": int(k), "success": bool(eng.terminated[r]), "steps": int(eng.t[r]),
                 "collisions": int(eng.collisions[r]), "discounted_return": float(eng.ret[r]),
                 "unexpected_steps": int(eng.unexpected[r])} for r, (i, k) in enumerate(pairs)]
        frames_rendered = eng.images.frames_rendered if eng.images is not None else 0
    finally:
        env.close()
    return rows, frames_rendered


def _record(frames, exact, recording, eng, state, actions) -> None:
    """Append a frame for each recorded row still running (``actions`` None: the final frame)."""
    from dan.eval.video import frame
    held = getattr(state, "belief", None)
    for r in recording:
        if actions is not None and eng.done[r]:
            continue
        if held is not None:
            belief, whose = held[r].detach().cpu().numpy(), "policy's"
        else:
            belief, whose = exact[r].belief(), "exact (true model)"
        a = None if actions is None else int(actions[r])
        image = eng.image[r] if eng.images is not None else None
        text = (f"env {int(eng.index[r])} episode {int(eng.episode[r])}\nbelief: {whose}\n"
                f"return {eng.ret[r]:.2f}  collisions {int(eng.collisions[r])}")
        frames[r].append(frame(eng.worlds[r], int(eng.state[r]), image, belief.reshape(4, GRID, GRID), a, int(eng.t[r]),
                               text))
        if a is not None and held is None:
            exact[r].step(a, int(eng.batch.next_state[r, eng.state[r], a]))


def _write_videos(video_dir, pairs, frames) -> None:
    import cv2
    from dan.eval.video import VIDEO_SUFFIX, write_video
    for r, fr in frames.items():
        i, k = pairs[r]
        name = Path(video_dir) / f"env{i:03d}_ep{k}"
        write_video(name.with_suffix(VIDEO_SUFFIX), fr)
        cv2.imwrite(str(name.with_suffix(".png")), fr[len(fr) // 2][..., ::-1])


def plan_batches(cfg: EvalConfig) -> list[list[tuple[int, int]]]:
    """(env, episode) pairs in order, cut into batches of ``cfg.batch`` whole envs."""
    envs = list(range(cfg.envs))
    return [[(i, k) for i in envs[a:a + cfg.batch] for k in range(cfg.episodes_per_env)]
            for a in range(0, len(envs), cfg.batch)]


def _prepare_out(out: Path) -> tuple[Path, list[Path]]:
    """A temp dir beside ``out`` (validated before any work) and the parent dirs it created."""
    parent = out.parent if str(out.parent) else Path(".")
    if out.exists() and not out.is_dir():
        raise DanError(f"output path {out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not (out / "summary.json").is_file():
        raise DanError(f"{out} is not empty and holds no eval results; choose another --out")
    anc = parent
    while not anc.exists():
        anc = anc.parent
    if not os.access(anc, os.W_OK):
        raise DanError(f"output directory {parent} is not writable")
    made = []
    d = parent
    while not d.exists():
        made.append(d)
        d = d.parent
    parent.mkdir(parents=True, exist_ok=True)
    return parent, made


def evaluate(cfg: EvalConfig, progress: bool = False, restart: bool = False) -> EvalResult:
    """Run the evaluation and publish its files into ``cfg.out_dir()``. A killed eval's finished
    episodes are kept (``dan.eval.journal``) and a rerun with the same settings evaluates only the
    rest; ``restart`` discards them."""
    cfg.validate()
    cfg = cfg.resolved()                          # a bad run dir fails before anything is written
    if cfg.run is not None:
        _build_policy(cfg)                        # and so do weights that do not fit the row
    out = cfg.out_dir()
    order = [p for b in plan_batches(cfg) for p in b]
    video_pairs = frozenset(order[:cfg.video])
    parent, made = _prepare_out(out)
    try:
        with _journal(cfg, out, set(order), restart) as jr:
            todo = [p for p in order if jr is None or p not in jr.done]
            batches = _rebatch(todo, cfg.batch)
            # claimed (flock) while we run: a later eval removes what a killed one left beside --out;
            # an earlier eval's results in --out (checked above) are replaced at the end
            with published_dir(out, parent) as tmp:
                vdir = tmp / "videos"
                if cfg.video:
                    vdir.mkdir()
                t0 = time.perf_counter()
                results = _run_all(cfg, batches, str(vdir), video_pairs, progress,
                                   resumed=len(order) - len(todo), keep=jr.add if jr is not None else None)
                wall = time.perf_counter() - t0
                got = {(r["env"], r["episode"]): r for rs, _ in results for r in rs}
                if jr is not None:
                    got.update(jr.done)
                rows = [got[p] for p in order]
                frames = sum(f for _, f in results) + (jr.frames if jr is not None else 0)
                summary = _summary(cfg, rows, wall, frames)
                summary["resumed_episodes"] = len(order) - len(todo)
                with open(tmp / "episodes.csv", "w", newline="") as f:
                    w = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
                    w.writeheader()
                    for r in rows:
                        w.writerow({**r, "success": int(r["success"]),
                                    "discounted_return": f"{r['discounted_return']:.6f}"})
                (tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
                (tmp / "config.json").write_text(json.dumps(cfg.to_json(), indent=2) + "\n")
            if jr is not None:
                journal.discard(out)
    except BaseException:
        for d in made:                            # parents this run created, innermost first
            try:
                d.rmdir()
            except OSError:
                break
        raise
    return EvalResult(out, rows, summary)


def _journal(cfg: EvalConfig, out: Path, wanted: set, restart: bool):
    """The eval's journal (``dan.eval.journal``); none with videos (they would not be resumed)."""
    if cfg.video:
        return contextlib.nullcontext(None)
    files, spec = {}, None
    if cfg.run is not None:
        from dan.eval.runs import open_run
        files = {"best.pt": Path(cfg.run) / "best.pt", "config.json": Path(cfg.run) / "config.json"}
        spec = open_run(cfg.run).spec.to_dict()   # as resolved now: defaults it takes from the code (sarsop_trials)
    ident = journal.identity(cfg.to_json(), files, getattr(dan, "__version__", None), spec)
    return journal.open_journal(out, ident, wanted, restart)


def _rebatch(pairs: list[tuple[int, int]], batch: int) -> list[list[tuple[int, int]]]:
    """``pairs`` (in order) cut into batches of at most ``batch`` whole envs."""
    out, envs = [], []
    for p in pairs:
        if not envs or (p[0] != envs[-1] and len(envs) == batch):
            out.append([])
            envs = []
        if not envs or envs[-1] != p[0]:
            envs.append(p[0])
        out[-1].append(p)
    return out


def _run_all(cfg, batches, vdir, video_pairs, progress, resumed=0, keep=None):
    """Each batch's (rows, frames), in order; ``keep(rows, frames)`` is called as each finishes."""
    from tqdm import tqdm
    n = sum(len(b) for b in batches)
    bar = tqdm(total=n + resumed, initial=resumed, unit="ep", disable=not progress,
               desc=f"eval {cfg.policy or cfg.run} task {cfg.task}")
    keep = keep or (lambda rows, frames: None)
    try:
        if cfg.workers == 1 or len(batches) <= 1:
            out = []
            for b in batches:
                out.append(run_batch(cfg, b, vdir, video_pairs))
                keep(*out[-1])
                bar.update(len(b))
            return out
        pool = ProcessPoolExecutor(min(cfg.workers, len(batches)), mp_context=get_context("spawn"),
                                   initializer=die_with_parent,   # a killed parent takes its workers along
                                   initargs=(os.getpid(),))
        try:
            futs = [pool.submit(run_batch, cfg, b, vdir, video_pairs) for b in batches]
            for f in as_completed(futs):          # kept as they finish; returned in order
                keep(*f.result())
                bar.update(len(f.result()[0]))
            out = [f.result() for f in futs]
        except BaseException:                     # an error, Ctrl-C or SIGTERM: stop the workers now
            for proc in list((getattr(pool, "_processes", None) or {}).values()):
                proc.terminate()
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown()
        return out
    finally:
        bar.close()


REFERENCE_ROWS = {"expert": "expert (clairvoyant, the dataset's)", "optimal": "optimal (fully observed MDP)",
                  "qmdp": "QMDP (exact belief, true model)", "stay": "always stay", "random": "uniform random"}


def table_row(cfg: EvalConfig) -> dict:
    """The row this eval fills in ``danctl table`` (dan.eval.table)."""
    spec = task_spec(cfg.task)
    if cfg.policy is not None:
        return {"task": cfg.task, "map": spec.map, "observation": spec.observation, "id": cfg.policy,
                "architecture": REFERENCE_ROWS[cfg.policy], "V": "", "F": "", "P": "", "C": "", "regime": "",
                "seed": cfg.seed if cfg.policy == "random" else None, "train_scale": None, "reference": True}
    from dan.eval.runs import open_run, table_row as run_row
    return run_row(open_run(cfg.run))


def _summary(cfg: EvalConfig, rows: list[dict], wall: float, frames: int) -> dict:
    col = {k: np.array([r[k] for r in rows]) for k in CSV_COLUMNS}
    s = {"row": table_row(cfg), "danctl_version": dan.__version__ if hasattr(dan, "__version__") else None,
         "split": cfg.split, "task": cfg.task, "policy": cfg.policy, "run": str(cfg.run) if cfg.run else None,
         "scale": {"eval_envs": cfg.envs, "episodes_per_env": cfg.episodes_per_env, "episodes": len(rows)},
         "gamma": GAMMA, "max_steps": cfg.max_steps}
    s.update(summarize(col["success"], col["steps"], col["collisions"], col["discounted_return"]))
    s["unexpected_steps_per_episode"] = float(col["unexpected_steps"].mean())
    s["wall_s"] = wall
    s["frames_rendered"] = frames
    return s
