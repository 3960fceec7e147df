"""Frames/s of the robot camera: a naive ``mujoco.Renderer`` loop vs ``dan.render.CameraRenderer``.

    python benchmarks/render.py [--worlds 4] [--states 400] [--repeat 3] [--out bench_render.json]

Claim: on the same worlds and states, ``CameraRenderer`` renders >= 5x the frames/s
of a naive ``mujoco.Renderer`` loop on the scene as MuJoCo's defaults would draw it (shadows
off). Also measured: the tuned scene drawn by the same naive loop (what scene tuning alone
gives), ours on one core (llvmpipe with one thread, pinned), ours with 2 processes (one per
core), and how time per image grows with the number of furniture pieces.

Rows (all on the same worlds and states, timed in this one run):
  naive      mujoco.Renderer(40, 80), update_scene + render per image, a camera on a mocap
             body; SceneOptions.mujoco_defaults(): per-cell walls, 0.1 m floor grid, default
             tessellation and 4x multisampling; shadows off.
  naive+tuned  the same loop on our tuned scene (SceneOptions()).
  ours       CameraRenderer.render(states) per world (set_world excluded; reported apart);
             also without culling, on one pinned core (LP_NUM_THREADS=0 and 1: llvmpipe's
             rasteriser threads) and as 2 processes, one per core.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

import dan.render  # noqa: F401  - first: sets MUJOCO_GL=egl before mujoco is imported
from dan.render import CameraRenderer, SceneOptions, build_scene, camera_pose
from dan.render.camera import CAMERA
from dan.worldgen import WorldConfig, world_for

import mujoco  # noqa: E402  (after dan.render, see above)


def _states(world, k: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    free = np.argwhere(world.free)
    i = rng.integers(len(free), size=k)
    return np.stack([free[i, 1], free[i, 0], rng.integers(4, size=k)], axis=1)


def _naive_fps(worlds, states, options: SceneOptions) -> float:
    """A mujoco.Renderer per world; the robot camera on a mocap body moved per image."""
    total, n = 0.0, 0
    for w, st in zip(worlds, states):
        spec = build_scene(w, options)
        body = spec.worldbody.add_body(name="robot", mocap=True)
        body.add_camera(name="eye", fovy=CAMERA.fovy_deg)
        model = spec.compile()
        data = mujoco.MjData(model)
        with mujoco.Renderer(model, CAMERA.image_height, CAMERA.width) as ren:
            def frame(x, y, t):
                pos, fwd, up = camera_pose(x, y, t)
                mat = np.stack([np.cross(fwd, up), up, -fwd], axis=1)  # camera looks along -z
                quat = np.zeros(4)
                mujoco.mju_mat2Quat(quat, mat.ravel())
                data.mocap_pos[0], data.mocap_quat[0] = pos, quat
                mujoco.mj_kinematics(model, data)
                ren.update_scene(data, camera="eye")
                ren.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
                return ren.render()
            for s in st[:10]:
                frame(*s)  # warm up
            t0 = time.perf_counter()
            for s in st:
                frame(*s)
            total += time.perf_counter() - t0
            n += len(st)
    return n / total


def _ours(worlds, states, cull: bool = True) -> tuple[float, float]:
    """(frames/s of render, seconds per set_world)."""
    t_render = t_set = 0.0
    n = 0
    with CameraRenderer(cull=cull) as r:
        r.set_world(worlds[0])
        r.render(states[0][:10])  # warm up
        for w, st in zip(worlds, states):
            t0 = time.perf_counter()
            r.set_world(w)
            t1 = time.perf_counter()
            r.render(st)
            t_render += time.perf_counter() - t1
            t_set += t1 - t0
            n += len(st)
    return n / t_render, t_set / len(worlds)


def _compare(args) -> dict:
    """All rows on the same worlds and states in this process, interleaved ``repeat`` times."""
    worlds = [world_for("test500", i) for i in range(args.worlds)]
    states = [_states(w, args.states, i) for i, w in enumerate(worlds)]
    runs: dict[str, list[float]] = {"naive": [], "naive_tuned_scene": [], "ours": [], "ours_no_culling": []}
    set_world = []
    for _ in range(args.repeat):
        runs["naive"].append(_naive_fps(worlds, states, SceneOptions.mujoco_defaults()))
        runs["naive_tuned_scene"].append(_naive_fps(worlds, states, SceneOptions()))
        fps, t_set = _ours(worlds, states)
        runs["ours"].append(fps)
        set_world.append(t_set)
        runs["ours_no_culling"].append(_ours(worlds, states, cull=False)[0])
    out = {f"{k}_fps": float(np.median(v)) for k, v in runs.items()}
    out.update({f"{k}_fps_runs": v for k, v in runs.items()})
    out["ours_set_world_s"] = float(np.median(set_world))
    per_world = args.states / out["ours_fps"] + out["ours_set_world_s"]
    out["ours_fps_incl_set_world"] = args.states / per_world
    out["ratio_ours_vs_naive"] = out["ours_fps"] / out["naive_fps"]
    out["ratio_ours_vs_naive_tuned_scene"] = out["ours_fps"] / out["naive_tuned_scene_fps"]
    out["ratio_per_run"] = [o / n for o, n in zip(runs["ours"], runs["naive"])]
    return out


def _ours_only(args) -> dict:
    worlds = [world_for("test500", i) for i in range(args.worlds)]
    states = [_states(w, args.states, i) for i, w in enumerate(worlds)]
    t0 = time.perf_counter()
    fps, _ = _ours(worlds, states)
    return {"fps": fps, "images": args.worlds * args.states, "start": t0, "end": time.perf_counter()}


def _child(mode: str, args, lp_threads: str | None, core: int | None = None) -> subprocess.Popen:
    """This script in a fresh process: llvmpipe reads LP_NUM_THREADS once, at its first context."""
    env = {k: v for k, v in os.environ.items() if k != "LP_NUM_THREADS"}
    if lp_threads is not None:
        env["LP_NUM_THREADS"] = lp_threads
    cmd = [sys.executable, __file__, "--child", mode, "--worlds", str(args.worlds), "--states", str(args.states),
           "--repeat", str(args.repeat)]
    if core is not None:
        cmd += ["--core", str(core)]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True)


def _result(p: subprocess.Popen) -> dict:
    out, _ = p.communicate()
    if p.returncode:
        raise SystemExit(f"benchmark child failed with exit code {p.returncode}")
    return json.loads(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=4)
    ap.add_argument("--states", type=int, default=400, help="states per world")
    ap.add_argument("--repeat", type=int, default=3, help="interleaved repeats (medians reported)")
    ap.add_argument("--out", default="")
    ap.add_argument("--child", default="", help=argparse.SUPPRESS)
    ap.add_argument("--core", type=int, default=-1, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        if args.core >= 0:
            os.sched_setaffinity(0, {args.core})
        print(json.dumps(_compare(args) if args.child == "compare" else _ours_only(args)))
        return

    cores = sorted(os.sched_getaffinity(0))
    res: dict = {"worlds": args.worlds, "states_per_world": args.states, "cores": len(cores), "repeat": args.repeat,
                 "mujoco": mujoco.__version__, "loadavg_start": os.getloadavg()}
    # The comparison twice: llvmpipe's default thread pool (what a MuJoCo user gets) and
    # LP_NUM_THREADS=0 (dan.render's default); each row of one comparison shares that setting.
    res["llvmpipe_default_threads"] = _result(_child("compare", args, None))
    res["llvmpipe_lp0"] = _result(_child("compare", args, "0"))
    for lp in ("0", "1"):
        one = [_result(_child("ours", args, lp, cores[0]))["fps"] for _ in range(args.repeat)]
        res[f"ours_fps_one_core_lp{lp}"] = float(np.median(one))
    if len(cores) >= 2:
        two, two_sum = [], []
        for _ in range(args.repeat):
            outs = [_result(p) for p in [_child("ours", args, "0", c) for c in cores[:2]]]
            span = max(o["end"] for o in outs) - min(o["start"] for o in outs)  # incl. set_world
            two.append(sum(o["images"] for o in outs) / span)
            two_sum.append(sum(o["fps"] for o in outs))
        res["ours_fps_two_processes_lp0_wall"] = float(np.median(two))
        res["ours_fps_two_processes_lp0_render"] = float(np.median(two_sum))

    scaling = []
    with CameraRenderer() as r:
        for k in (0, 5, 10, 20):
            cfg = WorldConfig(furniture_min=k, furniture_max=k)
            ws = [world_for("test500", i, config=cfg) for i in range(args.worlds)]
            st = [_states(w, args.states, i) for i, w in enumerate(ws)]
            fps_cull, fps_full = [], []
            for _ in range(args.repeat):
                fps_cull.append(_ours(ws, st)[0])
                fps_full.append(_ours(ws, st, cull=False)[0])
            geoms = float(np.mean([build_scene(w).compile().ngeom for w in ws]))
            seen = []
            for w, s_ in zip(ws, st):
                r.set_world(w)
                seen.append(r.visible_geoms(s_).sum(1).mean())
            placed = float(np.mean([len(w.furniture) for w in ws]))
            scaling.append({"furniture_requested": k, "furniture_placed": placed,
                            "geoms": geoms, "geoms_drawn_per_image": float(np.mean(seen)),
                            "fps": float(np.median(fps_cull)), "us_per_image": 1e6 / float(np.median(fps_cull)),
                            "fps_no_culling": float(np.median(fps_full))})
    res["furniture_scaling"] = scaling
    res["loadavg_end"] = os.getloadavg()

    print(f"load average {res['loadavg_start']} -> {res['loadavg_end']} (shared machine; medians of {args.repeat})")
    for key, label in (("llvmpipe_default_threads", "llvmpipe default threads"), ("llvmpipe_lp0", "LP_NUM_THREADS=0")):
        c = res[key]
        print(f"[{label}]")
        print(f"  naive mujoco.Renderer (MuJoCo defaults, shadows off): {c['naive_fps']:7.0f} frames/s")
        print(f"  naive mujoco.Renderer on our tuned scene:             {c['naive_tuned_scene_fps']:7.0f} frames/s")
        print(f"  ours without culling:                                 {c['ours_no_culling_fps']:7.0f} frames/s")
        print(f"  ours (CameraRenderer):                                {c['ours_fps']:7.0f} frames/s"
              f"  = {c['ratio_ours_vs_naive']:.1f}x naive, "
              f"{c['ratio_ours_vs_naive_tuned_scene']:.1f}x naive+tuned scene")
        print(f"  set_world (build, compile, GL upload):                {c['ours_set_world_s'] * 1e3:7.1f} ms/world"
              f" -> {c['ours_fps_incl_set_world']:.0f} frames/s with it, at {args.states} states/world")
    print(f"ours, one core (pinned, LP_NUM_THREADS=0):              {res['ours_fps_one_core_lp0']:7.0f} frames/s")
    print(f"ours, one core (pinned, LP_NUM_THREADS=1):              {res['ours_fps_one_core_lp1']:7.0f} frames/s")
    if "ours_fps_two_processes_lp0_wall" in res:
        print(f"ours, 2 processes (one per core, LP_NUM_THREADS=0):     {res['ours_fps_two_processes_lp0_wall']:7.0f} "
              f"frames/s wall incl. set_world ({res['ours_fps_two_processes_lp0_render']:.0f} render only)")
    for row in scaling:
        print(f"  furniture {row['furniture_placed']:4.1f} pieces, {row['geoms']:5.0f} geoms "
              f"({row['geoms_drawn_per_image']:4.1f} drawn/image): {row['fps']:6.0f} frames/s "
              f"({row['us_per_image']:.0f} us/image; {row['fps_no_culling']:.0f} without culling)")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
