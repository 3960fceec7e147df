"""CameraRenderer: shape, determinism (also across processes), batching, content, bad input."""

from __future__ import annotations

import dataclasses
import hashlib
import multiprocessing as mp
import os

import mujoco
import numpy as np
import pytest

from dan.errors import DanError
from dan.render import CameraRenderer, render_views
from dan.sim import front_cells, state_index
from dan.worldgen import HEADING_DXY, world_for

from .conftest import free_states


def _render_digest(split_index_states):
    split, index, states = split_index_states
    return hashlib.sha256(render_views(world_for(split, index), states).tobytes()).hexdigest()


def test_shape_dtype_and_index_forms(renderer, world):
    xyt = free_states(world, 7)
    img = renderer.render(xyt, world)
    assert img.shape == (7, 40, 80, 3) and img.dtype == np.uint8
    assert img.std() > 5  # not a blank image
    flat = state_index(xyt[:, 0], xyt[:, 1], xyt[:, 2])
    assert np.array_equal(renderer.render(flat, world), img)


def test_deterministic_in_process_and_across_processes(renderer, world):
    xyt = free_states(world, 20, seed=3)
    a = renderer.render(xyt, world)
    with CameraRenderer() as other:
        other.set_world(world_for("test500", 0))  # a freshly generated copy of the same world
        assert np.array_equal(other.render(xyt), a)
    # a spawned process, with llvmpipe's rasteriser threads on (this process has them off)
    saved = os.environ.get("LP_NUM_THREADS")
    os.environ["LP_NUM_THREADS"] = "3"
    try:
        with mp.get_context("spawn").Pool(1) as pool:
            digest = pool.map(_render_digest, [("test500", 0, xyt)])[0]
    finally:
        if saved is None:
            os.environ.pop("LP_NUM_THREADS")
        else:
            os.environ["LP_NUM_THREADS"] = saved
    assert digest == hashlib.sha256(a.tobytes()).hexdigest()


def test_batched_equals_single(renderer, world):
    """Bit-identical at any batch size: one batch of 100, batches of 7, and one at a time."""
    xyt = free_states(world, 100, seed=1)
    batch = renderer.render(xyt, world)
    for size in (1, 7):
        parts = np.concatenate([renderer.render(xyt[i:i + size], world) for i in range(0, len(xyt), size)])
        assert np.array_equal(parts, batch), size


def test_switching_worlds_equals_a_fresh_renderer(renderer):
    w1, w2 = world_for("test500", 1), world_for("test500", 2)
    s2 = free_states(w2, 10, seed=2)
    renderer.render(free_states(w1, 5), w1)
    switched = renderer.render(s2, w2)
    assert np.array_equal(switched, render_views(w2, s2))


def _names(model, ids):
    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(i)) or "" for i in ids]


def test_facing_a_wall_one_cell_away_is_mostly_wall(renderer, world):
    pics = {(p.cell, p.side) for p in world.appearance.pictures}
    checked = 0
    for y, x in np.argwhere(world.free):
        for t in range(4):
            fx, fy = x + HEADING_DXY[t][0], y + HEADING_DXY[t][1]
            if world.walls[fy, fx] and ((int(fx), int(fy)), (t + 2) % 4) not in pics:
                seg = renderer.segment(np.array([[x, y, t]]), world)[0]
                names = np.array(_names(renderer.model, range(renderer.model.ngeom)) + [""])[seg]
                frac = np.char.startswith(names, "wall_").mean()
                assert frac > 0.8, (x, y, t, frac)
                checked += 1
        if checked >= 6:
            break
    assert checked >= 6


def test_furniture_in_the_front_cell_is_visible(renderer):
    seen = 0
    for index in range(3):
        w = world_for("test500", index)
        for i, f in enumerate(w.furniture):
            for cx, cy in f.cells:
                for t in range(4):
                    x, y = cx - HEADING_DXY[t][0], cy - HEADING_DXY[t][1]
                    if not (0 <= x < w.free.shape[1] and 0 <= y < w.free.shape[0]) or not w.free[y, x]:
                        continue
                    assert tuple(front_cells(x, y, t)[1]) == (cx, cy)
                    seg = renderer.segment(np.array([[x, y, t]]), w)[0]
                    names = np.array(_names(renderer.model, range(renderer.model.ngeom)) + [""])[seg]
                    pixels = np.char.startswith(names, f"furn{i}_").sum()
                    assert pixels >= 20, (index, f.type, (x, y, t), pixels)  # a stool 1 m ahead: ~40
                    seen += 1
                    break
                else:
                    continue
                break
    assert seen >= 10


def test_different_seeds_look_different(renderer):
    a, b = world_for("test500", 0), world_for("test500", 1)
    # the same geometry under another seed's appearance (textures, colours, light, pictures)
    b_look = dataclasses.replace(a, appearance=dataclasses.replace(b.appearance, pictures=()))
    a_look = dataclasses.replace(a, appearance=dataclasses.replace(a.appearance, pictures=()))
    xyt = free_states(a, 40, seed=4)
    ia, ib = renderer.render(xyt, a_look).astype(float), renderer.render(xyt, b_look).astype(float)
    assert np.abs(ia - ib).mean() > 20
    assert not np.array_equal(renderer.render(xyt, a), renderer.render(xyt, a_look))  # pictures show


def test_top_down(renderer, world):
    img = renderer.top_down(190, world)
    assert img.shape == (190, 190, 3) and img.dtype == np.uint8
    # walls and floor differ, so the maze shows: the left column (outer wall) differs from a free cell
    y, x = np.argwhere(world.free)[0]
    wall_px, free_px = img[95, 2].astype(int), img[190 - int((y + 0.5) * 10), int((x + 0.5) * 10)].astype(int)
    assert np.abs(wall_px - free_px).max() > 10


@pytest.mark.parametrize("states,needle", [
    (np.array([[0, 0, 0]]), "inside a wall"),
    (np.array([[-1, 3, 0]]), "outside"),
    (np.array([[3, 3, 4]]), "theta"),
    (np.array([5000]), "out of range"),
    (np.array([[1, 2]]), "shape"),
    (np.array([[1.5, 1, 0]]), "integers"),
])
def test_bad_states(renderer, world, states, needle):
    with pytest.raises(DanError, match=needle):
        renderer.render(states, world)


def test_state_in_a_furniture_cell_is_rejected(renderer, world):
    y, x = np.argwhere(world.occupied & ~world.walls)[0]
    with pytest.raises(DanError, match="furniture"):
        renderer.render(np.array([[x, y, 0]]), world)


def test_closed_and_worldless_renderers_fail_cleanly():
    r = CameraRenderer()
    with pytest.raises(DanError, match="no world"):
        r.render(np.array([[1, 1, 0]]))
    r.close()
    with pytest.raises(DanError, match="closed"):
        r.set_world(world_for("test500", 0))
