"""``build_scene``: the MuJoCo scene of a ``World``, assembled in code with ``mujoco.MjSpec``.

Everything comes from the world (geometry) and its ``Appearance`` (textures, colours, pictures,
lights), so the same seed gives the same scene and the same pixels. Names are predictable:
``floor``, ``wall_r{y}_c{x}`` (a merged run whose first cell is (x, y)), ``furn{i}_{part}``,
``pic{i}_{part}``, ``sun``.

Speed (measured on Mesa llvmpipe, see docs/render.md): the cost of an image is rasteriser
geometry, so the scene is built lean: straight wall runs merged into single boxes, the floor
plane drawn as one quad (its third size, the grid spacing, is large), low tessellation, no
shadows, reflections, skybox or haze. ``SceneOptions.mujoco_defaults()`` is the same scene as
MuJoCo's defaults would draw it (shadows off), the benchmark's baseline.
"""

from __future__ import annotations

import mujoco
import numpy as np

from dan.errors import DanError
from dan.render.furniture import add_furniture
from dan.render.settings import SceneOptions
from dan.worldgen import HEADING_DXY, Picture, World

_BUILTIN = {"checker": mujoco.mjtBuiltin.mjBUILTIN_CHECKER, "gradient": mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
            "flat": mujoco.mjtBuiltin.mjBUILTIN_FLAT}
_RGB_ROLE = int(mujoco.mjtTextureRole.mjTEXROLE_RGB)


def wall_boxes(walls: np.ndarray, merge: bool = True) -> list[tuple[int, int, int, int]]:
    """Disjoint rectangles (x0, y0, x1, y1), in cells, exactly covering the wall cells.

    Merged: maximal horizontal runs per row, then runs identical in consecutive rows joined
    (a maze's long vertical walls become one box). Unmerged: one box per cell.
    """
    n_y, n_x = walls.shape
    if not merge:
        return [(int(x), int(y), int(x) + 1, int(y) + 1) for y, x in np.argwhere(walls)]
    runs: list[list[int]] = []  # [x0, y0, x1, y1]; y1 grows while the same run repeats
    open_runs: dict[tuple[int, int], list[int]] = {}
    for y in range(n_y):
        row = np.concatenate([[False], walls[y], [False]]).astype(np.int8)
        d = np.diff(row)
        starts, ends = np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]
        now: dict[tuple[int, int], list[int]] = {}
        for x0, x1 in zip(starts.tolist(), ends.tolist()):
            box = open_runs.get((x0, x1))
            if box is not None:
                box[3] = y + 1
            else:
                box = [x0, y, x1, y + 1]
                runs.append(box)
            now[(x0, x1)] = box
        open_runs = now
    return [tuple(b) for b in runs]  # type: ignore[misc]


def _texture(spec: mujoco.MjSpec, name: str, kind: str, rgb1: np.ndarray, rgb2: np.ndarray, size: int) -> None:
    if kind not in _BUILTIN:
        raise DanError(f"unknown texture kind {kind!r}; expected one of {', '.join(_BUILTIN)}")
    spec.add_texture(name=name, type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=_BUILTIN[kind], width=size,
                     height=size, rgb1=[float(v) for v in rgb1], rgb2=[float(v) for v in rgb2])


def _material(spec: mujoco.MjSpec, name: str, texture: str | None, repeat: float, specular: float) -> None:
    mat = spec.add_material(name=name, texrepeat=[repeat, repeat], texuniform=True, specular=specular,
                            shininess=0.2, reflectance=0.0)
    if texture is not None:
        mat.textures[_RGB_ROLE] = texture


def _add_picture(body: mujoco.MjsBody, i: int, pic: Picture, wall_height: float) -> None:
    """A framed picture on a wall face, drawn as a few thin boxes in the picture's pattern."""
    dx, dy = (float(v) for v in HEADING_DXY[pic.side])
    tx, ty = -dy, dx                                   # along the face
    cx, cy = pic.cell[0] + 0.5 + 0.5 * dx, pic.cell[1] + 0.5 + 0.5 * dy
    cx, cy = cx + (pic.offset - 0.5) * tx, cy + (pic.offset - 0.5) * ty
    w, h = pic.size
    z = min(pic.z, wall_height - h / 2 - 0.05)

    def slab(name: str, along: float, up: float, half_w: float, half_h: float, depth: float, rgb) -> None:
        # a box on the face: centre ``along`` the face and ``up`` from z, ``depth`` out from the wall
        px, py = cx + along * tx + depth * dx, cy + along * ty + depth * dy
        half = [half_w * abs(tx) + 0.005 * abs(dx), half_w * abs(ty) + 0.005 * abs(dy), half_h]
        body.add_geom(name=f"pic{i}_{name}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[px, py, z + up], size=half,
                      rgba=[*(float(c) for c in rgb), 1.0], material="matte")

    slab("frame", 0, 0, w / 2 + 0.03, h / 2 + 0.03, 0.005, (0.12, 0.1, 0.08))
    c1, c2 = np.asarray(pic.rgb1, float), np.asarray(pic.rgb2, float)
    if pic.pattern == "flat":
        slab("canvas", 0, 0, w / 2, h / 2, 0.012, c1)
    elif pic.pattern == "checker":  # 3 x 3: a canvas of rgb1 with the four edge-middle tiles in rgb2
        slab("canvas", 0, 0, w / 2, h / 2, 0.012, c1)
        for k, (a, b) in enumerate(((0, 1), (1, 0), (1, 2), (2, 1))):
            slab(f"tile{k}", (a - 1) * w / 3, (b - 1) * h / 3, w / 6, h / 6, 0.019, c2)
    elif pic.pattern == "gradient":  # four horizontal bands from rgb1 (top) to rgb2 (bottom)
        for k in range(4):
            slab(f"band{k}", 0, h / 2 - (k + 0.5) * h / 4, w / 2, h / 8, 0.012, c1 + (c2 - c1) * k / 3)
    else:
        raise DanError(f"unknown picture pattern {pic.pattern!r}")


def build_scene(world: World, options: SceneOptions = SceneOptions()) -> mujoco.MjSpec:
    """The MjSpec of ``world``: floor, merged walls, furniture, pictures and lights."""
    options.validate()
    app = world.appearance
    n_y, n_x = world.walls.shape
    spec = mujoco.MjSpec()
    spec.modelname = f"dan_world_{'_'.join(str(s) for s in world.seed)}"
    q = spec.visual.quality
    q.shadowsize, q.offsamples = 0, options.offsamples
    q.numquads, q.numslices, q.numstacks = options.numquads, options.numslices, options.numstacks
    g = spec.visual.global_
    g.offwidth, g.offheight = options.offwidth, options.offheight
    spec.visual.rgba.haze = [0.0, 0.0, 0.0, 1.0]
    spec.visual.rgba.fog = [0.0, 0.0, 0.0, 1.0]
    spec.visual.headlight.active = 1
    spec.visual.headlight.diffuse = [app.headlight] * 3
    spec.visual.headlight.ambient = [0.0] * 3
    spec.visual.headlight.specular = [0.1 * app.headlight] * 3
    # Fixed clip planes (the defaults scale with the model extent): see CameraSpec.
    spec.stat.extent = 1.0
    spec.stat.center = [n_x / 2, n_y / 2, 0.5]
    spec.visual.map.znear, spec.visual.map.zfar = 0.05, 60.0

    _texture(spec, "floor_tex", app.floor_texture, app.floor_rgb1, app.floor_rgb2, options.texture_size)
    _texture(spec, "wall_tex", app.wall_texture, app.wall_rgb1, app.wall_rgb2, options.texture_size)
    # texuniform: texrepeat is per metre; the builtin checker has 2 x 2 squares per repeat.
    _material(spec, "floor_mat", "floor_tex", app.floor_repeat, 0.1)
    _material(spec, "wall_mat", "wall_tex", 1.0, 0.05)
    _material(spec, "matte", None, 1.0, 0.15)   # furniture and pictures: colour from geom rgba
    # The ceiling faces away from the sun: it glows a little so that it is not a black void.
    spec.add_material(name="ceiling_mat", emission=0.5, specular=0.0, reflectance=0.0)

    wb = spec.worldbody
    wb.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, pos=[n_x / 2, n_y / 2, 0],
                size=[n_x / 2, n_y / 2, options.floor_grid], material="floor_mat")
    hw = app.wall_height
    # (ours) a ceiling on the walls, so views down a corridor end in it rather than in black; it
    # faces down, so from above (the top-down camera) its back face is culled and it is unseen.
    ceiling = 0.55 * np.asarray(app.wall_rgb1, float) + 0.45
    wb.add_geom(name="ceiling", type=mujoco.mjtGeom.mjGEOM_PLANE, pos=[n_x / 2, n_y / 2, hw], quat=[0, 1, 0, 0],
                size=[n_x / 2, n_y / 2, options.floor_grid], rgba=[*ceiling, 1.0], material="ceiling_mat")
    for x0, y0, x1, y1 in wall_boxes(world.walls, options.merge_walls):
        wb.add_geom(name=f"wall_r{y0}_c{x0}", type=mujoco.mjtGeom.mjGEOM_BOX,
                    pos=[(x0 + x1) / 2, (y0 + y1) / 2, hw / 2], size=[(x1 - x0) / 2, (y1 - y0) / 2, hw / 2],
                    material="wall_mat")
    for i, piece in enumerate(world.furniture):
        add_furniture(wb, i, piece)
    for i, pic in enumerate(app.pictures):
        _add_picture(wb, i, pic, hw)
    wb.add_light(name="sun", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, castshadow=False,
                 pos=[n_x / 2, n_y / 2, 10.0], dir=[float(v) for v in app.light_dir],
                 diffuse=[float(v) for v in app.light_diffuse], ambient=[float(v) for v in app.light_ambient],
                 specular=[0.05] * 3)
    return spec
