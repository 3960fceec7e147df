"""build_scene: merged walls, furniture recipes inside their footprints, appearance carried over."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from dan.render import SceneOptions, build_scene
from dan.render.scene import wall_boxes
from dan.worldgen import CATALOG, Furniture, world_for
from dan.worldgen.catalog import rotated_rects

from .conftest import empty_world


@pytest.mark.parametrize("index", range(3))
def test_wall_boxes_cover_the_walls_exactly(index):
    walls = world_for("test500", index).walls
    boxes = wall_boxes(walls)
    cover = np.zeros(walls.shape, int)
    for x0, y0, x1, y1 in boxes:
        cover[y0:y1, x0:x1] += 1
    assert np.array_equal(cover, walls.astype(int))  # every wall cell once, nothing else
    assert len(boxes) < walls.sum() / 2.5              # merging pays
    assert len(wall_boxes(walls, merge=False)) == walls.sum()


def _aabb(model, data, g):
    half = model.geom_size[g].copy()
    t = model.geom_type[g]
    if t == mujoco.mjtGeom.mjGEOM_CYLINDER:
        half = np.array([half[0], half[0], half[1]])
    elif t == mujoco.mjtGeom.mjGEOM_SPHERE:
        half = np.full(3, half[0])
    ext = np.abs(data.geom_xmat[g].reshape(3, 3)) @ half
    return data.geom_xpos[g] - ext, data.geom_xpos[g] + ext


@pytest.mark.parametrize("type_id", range(len(CATALOG)))
def test_every_recipe_stays_inside_its_footprint(type_id):
    ftype = CATALOG[type_id]
    base = empty_world(9)
    for rotation in range(4):
        rects = rotated_rects(ftype, rotation) + np.array([2.3, 3.1, 2.3, 3.1])
        piece = Furniture(type=ftype.name, type_id=type_id, rects=rects, height=float(np.mean(ftype.height)),
                          color=np.array([0.6, 0.4, 0.2]), rotation=rotation, cells=np.zeros((0, 2), int))
        model = build_scene(dataclasses.replace(base, furniture=(piece,))).compile()
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        parts = [g for g in range(model.ngeom) if model.geom(g).name.startswith("furn0_")]
        assert len(parts) >= 3, ftype.name  # a composition, not one box
        for g in parts:
            prefix = f"furn0_{ftype.name.replace(' ', '_')}_"            # furn0_<type>_<rect>_<part>
            k = int(model.geom(g).name[len(prefix):].split("_")[0])
            lo, hi = _aabb(model, data, g)
            x0, y0, x1, y1 = rects[k]
            assert lo[0] >= x0 - 1e-6 and hi[0] <= x1 + 1e-6 and lo[1] >= y0 - 1e-6 and hi[1] <= y1 + 1e-6, \
                (ftype.name, rotation, model.geom(g).name, lo, hi, rects[k])
            assert lo[2] >= -1e-9 and hi[2] <= piece.height + 0.6, (ftype.name, model.geom(g).name)


def test_scene_carries_the_appearance():
    w = world_for("test500", 4)
    model = build_scene(w).compile()
    a = w.appearance
    builtin = {"checker": mujoco.mjtBuiltin.mjBUILTIN_CHECKER, "gradient": mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
               "flat": mujoco.mjtBuiltin.mjBUILTIN_FLAT}
    assert model.ntex == 2
    spec = build_scene(w)
    assert spec.texture("floor_tex").builtin == builtin[a.floor_texture]
    assert spec.texture("wall_tex").builtin == builtin[a.wall_texture]
    assert np.allclose(spec.texture("floor_tex").rgb1, a.floor_rgb1)
    sun = model.light("sun")
    assert np.allclose(sun.dir, a.light_dir / np.linalg.norm(a.light_dir), atol=1e-6)
    assert np.allclose(sun.diffuse, a.light_diffuse, atol=1e-6)
    assert np.isclose(model.geom("wall_r0_c0").size[2] * 2, a.wall_height)
    pics = {model.geom(g).name.split("_")[0] for g in range(model.ngeom) if model.geom(g).name.startswith("pic")}
    assert len(pics) == len(a.pictures)
    furn = {model.geom(g).name.split("_")[0] for g in range(model.ngeom) if model.geom(g).name.startswith("furn")}
    assert len(furn) == len(w.furniture)


def test_mujoco_default_options_draw_the_same_content():
    w = world_for("test500", 0)
    tuned, naive = build_scene(w).compile(), build_scene(w, SceneOptions.mujoco_defaults()).compile()
    assert naive.ngeom > tuned.ngeom  # per-cell walls
    assert naive.vis.quality.numslices == 28 and tuned.vis.quality.numslices == 10
    assert tuned.vis.quality.shadowsize == naive.vis.quality.shadowsize == 0
