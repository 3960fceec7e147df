"""Frames/s of the robot camera: a naive ``mujoco.Renderer`` loop vs ``dan.render.CameraRenderer``.

    python benchmarks/render.py [--worlds 4] [--states 400] [--out bench_render.json]

Claim (issue 3): on the same worlds and states, ``CameraRenderer`` renders >= 5x the frames/s
of a naive ``mujoco.Renderer`` loop on the scene as MuJoCo's defaults would draw it (shadows
off). Also measured: the tuned scene drawn by the same naive loop (what scene tuning alone
gives), ours on one core (llvmpipe with one thread, pinned), ours with 2 processes (one per
core), and how time per image grows with the number of furniture pieces.

Rows (all on the same worlds and states, timed in this one run):
  naive      mujoco.Renderer(40, 80), update_scene + render per image, a camera on a mocap
             body; SceneOptions.mujoco_defaults(): per-cell walls, 0.1 m floor grid, default
             tessellation and 4x multisampling; shadows off.
  naive+tuned  the same loop on our tuned scene (SceneOptions()).
  ours       CameraRenderer.render(states) per world (set_world excluded; reported apart).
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


def _ours(worlds, states) -> tuple[float, float]:
    """(frames/s of render, seconds per set_world)."""
    t_render = t_set = 0.0
    n = 0
    with CameraRenderer() as r:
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


def _worker(args) -> None:
    """--worker: ours on this process's worlds (pinned to one core), prints JSON."""
    os.sched_setaffinity(0, {args.core})
    worlds = [world_for("test500", i) for i in range(args.worlds)]
    states = [_states(w, args.states, i) for i, w in enumerate(worlds)]
    t0 = time.perf_counter()
    fps, _ = _ours(worlds, states)
    print(json.dumps({"fps": fps, "images": args.worlds * args.states, "start": t0, "end": time.perf_counter()}))


def _spawn(core: int, worlds: int, states: int) -> subprocess.Popen:
    env = dict(os.environ, LP_NUM_THREADS="1")
    return subprocess.Popen([sys.executable, __file__, "--worker", "--core", str(core), "--worlds", str(worlds),
                             "--states", str(states)], env=env, stdout=subprocess.PIPE, text=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=4)
    ap.add_argument("--states", type=int, default=400, help="states per world")
    ap.add_argument("--out", default="")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--core", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        return _worker(args)

    worlds = [world_for("test500", i) for i in range(args.worlds)]
    states = [_states(w, args.states, i) for i, w in enumerate(worlds)]
    cores = sorted(os.sched_getaffinity(0))
    res: dict = {"worlds": args.worlds, "states_per_world": args.states, "cores": len(cores),
                 "lp_num_threads": os.environ.get("LP_NUM_THREADS", "default"), "mujoco": mujoco.__version__}

    res["naive_fps"] = _naive_fps(worlds, states, SceneOptions.mujoco_defaults())
    res["naive_tuned_scene_fps"] = _naive_fps(worlds, states, SceneOptions())
    res["ours_fps"], res["ours_set_world_s"] = _ours(worlds, states)
    res["ratio_ours_vs_naive"] = res["ours_fps"] / res["naive_fps"]
    res["ratio_ours_vs_naive_tuned_scene"] = res["ours_fps"] / res["naive_tuned_scene_fps"]

    one = json.loads(_spawn(cores[0], args.worlds, args.states).communicate()[0])
    res["ours_fps_one_core"] = one["fps"]
    if len(cores) >= 2:
        procs = [_spawn(c, args.worlds, args.states) for c in cores[:2]]
        outs = [json.loads(p.communicate()[0]) for p in procs]
        # aggregate: all images over the span from the first start to the last end
        span = max(o["end"] for o in outs) - min(o["start"] for o in outs)
        res["ours_fps_two_processes"] = sum(o["images"] for o in outs) / span
        res["ours_fps_two_processes_render_only"] = sum(o["fps"] for o in outs)

    scaling = []
    for k in (0, 5, 10, 20):
        cfg = WorldConfig(furniture_min=k, furniture_max=k)
        ws = [world_for("test500", i, config=cfg) for i in range(args.worlds)]
        st = [_states(w, args.states, i) for i, w in enumerate(ws)]
        fps, _ = _ours(ws, st)
        geoms = float(np.mean([build_scene(w).compile().ngeom for w in ws]))
        pieces = float(np.mean([len(w.furniture) for w in ws]))
        scaling.append({"furniture_requested": k, "furniture_placed": pieces, "geoms": geoms, "fps": fps,
                        "us_per_image": 1e6 / fps})
    res["furniture_scaling"] = scaling

    print(f"naive mujoco.Renderer (MuJoCo defaults, shadows off): {res['naive_fps']:8.0f} frames/s")
    print(f"naive mujoco.Renderer on our tuned scene:              {res['naive_tuned_scene_fps']:8.0f} frames/s")
    print(f"ours (CameraRenderer, llvmpipe threads: {res['lp_num_threads']}):          {res['ours_fps']:8.0f} frames/s"
          f"  = {res['ratio_ours_vs_naive']:.1f}x naive, {res['ratio_ours_vs_naive_tuned_scene']:.1f}x naive+tuned")
    print(f"ours, one core (LP_NUM_THREADS=1, pinned):              {res['ours_fps_one_core']:8.0f} frames/s")
    if "ours_fps_two_processes" in res:
        print(f"ours, 2 processes (one per core):                       {res['ours_fps_two_processes']:8.0f} frames/s")
    print(f"set_world (build + compile + GL upload):                {res['ours_set_world_s'] * 1e3:8.1f} ms/world")
    for row in scaling:
        print(f"  furniture {row['furniture_placed']:4.1f} pieces, {row['geoms']:5.0f} geoms: {row['fps']:6.0f} frames/s "
              f"({row['us_per_image']:.0f} us/image)")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
