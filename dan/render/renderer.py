"""``CameraRenderer``: the robot camera's 80 x 40 images of many states of one world.

How it is fast (Mesa llvmpipe, measured in docs/render.md): the world's scene is compiled and
its GL resources made once per world (``set_world``); per image, only the geoms the state can
see are put in the scene (``dan.render.visibility``: exact, ~25 of ~130 geoms) and the scene's
GL camera and headlight are moved; then ``mjr_render`` and a read-back of 80 x 40 pixels. The
process's GL context is made with llvmpipe's rasteriser threads off (``LP_NUM_THREADS=0``
unless set; no consistent gain from them at this size); use processes for parallelism.

Use one renderer per process (they share the process's one GL context) and close it, or use it
as a context manager; renderers left open are closed at exit (OSMesa raises otherwise).
"""

from __future__ import annotations

import mujoco
import numpy as np

from dan.errors import DanError
from dan.render.camera import CAMERA, CameraSpec, camera_poses
from dan.render.gl import gl_context, register_user
from dan.render.scene import SceneOptions, build_scene
from dan.render.visibility import geom_cells, in_wedge, visible_cells, wedge_half_angle
from dan.sim import state_xyt
from dan.worldgen import World

_HIDDEN = 5  # the geom group culled geoms are moved to; the scene option leaves it out
_OFF_FLAGS = (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX,
              mujoco.mjtRndFlag.mjRND_HAZE, mujoco.mjtRndFlag.mjRND_FOG)


def as_states(world: World, states) -> np.ndarray:
    """(N, 3) int (x, y, θ) from flat state indices (N,) or an (N, 3) array; DanError if any is bad."""
    n = world.walls.shape[0]
    a = np.asarray(states)
    if a.dtype.kind not in "iu" and not (a.dtype.kind == "f" and np.all(a == np.round(a))):
        raise DanError("states must be integers (flat indices or x, y, theta)")
    a = a.astype(np.int64)
    if a.ndim == 0:
        a = a[None]
    if a.ndim == 1:
        if a.size and (a.min() < 0 or a.max() >= 4 * n * n):
            raise DanError(f"state index out of range 0..{4 * n * n - 1}: {int(a[(a < 0) | (a >= 4 * n * n)][0])}")
        a = np.stack(state_xyt(a, n), axis=1)
    if a.ndim != 2 or a.shape[1] != 3:
        raise DanError(f"states must be flat indices (N,) or (N, 3) rows x, y, theta; got shape {a.shape}")
    x, y, t = a[:, 0], a[:, 1], a[:, 2]
    bad = (x < 0) | (x >= n) | (y < 0) | (y >= n) | (t < 0) | (t > 3)
    if bad.any():
        bx, by, bt = a[np.argmax(bad)]
        raise DanError(f"state ({bx}, {by}, {bt}) is outside the {n} x {n} grid (or theta not in 0..3)")
    blocked = world.occupied[y, x]
    if blocked.any():
        bx, by, bt = a[np.argmax(blocked)]
        what = "a wall" if world.walls[by, bx] else "a cell occupied by furniture"
        raise DanError(f"state ({bx}, {by}, {bt}) is inside {what}; the robot cannot stand there")
    return a


class CameraRenderer:
    """Renders robot-camera images (and top-down views) of one world at a time.

    >>> with CameraRenderer() as r:
    ...     r.set_world(world)
    ...     images = r.render(states)          # uint8 (N, 40, 80, 3)
    """

    def __init__(self, camera: CameraSpec = CAMERA, options: SceneOptions = SceneOptions(), cull: bool = True):
        """``cull``: draw only the geoms each state can see (exact, see dan.render.visibility);
        False draws every geom for every image (same pixels, slower; for tests)."""
        options.validate()
        if camera.width > options.offwidth or camera.image_height > options.offheight:
            raise DanError("the off-screen buffer is smaller than one camera image")
        if options.offsamples:
            raise DanError("CameraRenderer renders with offsamples=0 (multisampling only blurs 80 x 40 images)")
        self.camera, self.options, self.cull = camera, options, cull
        self._wedge = wedge_half_angle(camera)
        self._frustum_top = camera.znear * np.tan(np.deg2rad(camera.fovy_deg) / 2)
        self.backend, self._gl = gl_context()
        self._world: World | None = None
        self._model = self._data = self._con = self._scene = None
        self._closed = False
        register_user(self)

    # ---- lifecycle ----
    def __enter__(self) -> CameraRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Free the GL resources of the current world (the process's context stays, for reuse)."""
        if self._con is not None:
            self._gl.make_current()
            self._con.free()
        self._con = self._scene = self._model = self._data = None
        self._world = None
        self._closed = True

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown: GL may be gone already
            pass

    @property
    def model(self) -> mujoco.MjModel | None:
        return self._model

    # ---- world ----
    def set_world(self, world: World) -> None:
        """Compile ``world``'s scene (once; the same world object again is a no-op)."""
        if self._closed:
            raise DanError("this CameraRenderer is closed")
        if world is self._world:
            return
        self.set_scene(build_scene(world, self.options), world)

    def set_scene(self, spec: mujoco.MjSpec, world: World) -> None:
        """Compile ``spec``, the scene of ``world`` (e.g. ``build_scene(world)`` with extra marker
        geoms, as the camera test uses), and make it current."""
        self._gl.make_current()
        if self._con is not None:
            self._con.free()
            self._con = None
        model = spec.compile()
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, con)
        if con.currentBuffer != mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value:
            raise DanError("the OpenGL context has no off-screen framebuffer")
        scene = mujoco.MjvScene(model, maxgeom=model.ngeom + 16)
        for flag in _OFF_FLAGS:
            scene.flags[flag] = 0
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[_HIDDEN] = 0
        self._vcam = mujoco.MjvCamera()
        mujoco.mjv_defaultFreeCamera(model, self._vcam)
        self._model, self._data, self._con, self._scene, self._world = model, data, con, scene, world
        n_y, n_x = world.walls.shape
        self._geom_cells = geom_cells(model, data, n_y, n_x).astype(np.float32).T  # (cells, ngeom)
        # [cell, cell]: what each cell sees, computed when a state there is first rendered
        # (~0.2 ms a cell, in one vectorised call per batch)
        self._seen_from = np.zeros((n_y * n_x, n_y * n_x), bool)
        self._seen_done = np.zeros(n_y * n_x, bool)
        self._show_geoms(np.ones(model.ngeom, bool))
        self._headlight = [i for i in range(scene.nlight) if scene.lights[i].headlight]

    def _show_geoms(self, visible: np.ndarray) -> None:
        """Rebuild the scene from the model with only the ``visible`` (ngeom,) geoms."""
        self._show_groups(np.where(visible, 0, _HIDDEN).astype(self._model.geom_group.dtype))

    def _show_groups(self, groups: np.ndarray) -> None:
        """Rebuild the scene with these geom groups (0: drawn, _HIDDEN: not)."""
        self._model.geom_group[:] = groups
        mujoco.mjv_updateScene(self._model, self._data, self._opt, None, self._vcam,
                               mujoco.mjtCatBit.mjCAT_ALL.value, self._scene)
        self._all_shown = not groups.any()

    def visible_geoms(self, xyt: np.ndarray) -> np.ndarray:
        """(k, ngeom) bool: the geoms each state (x, y, θ) can see (conservative, exact in pixels)."""
        w = self._world
        n_y, n_x = w.walls.shape
        flat = xyt[:, 1] * n_x + xyt[:, 0]
        new = np.unique(flat[~self._seen_done[flat]])
        if len(new):
            self._seen_from[new] = visible_cells(w.walls, np.stack([new % n_x, new // n_x], axis=1))
            self._seen_done[new] = True
        cells = self._seen_from[flat] & in_wedge(n_y, n_x, xyt, self._wedge)
        return (cells.astype(np.float32) @ self._geom_cells) > 0

    def _need_world(self, world: World | None) -> World:
        """The current world (set first if given), with its context current and its FBO bound:
        renderers share the process's GL context, so another one may have bound its own."""
        if world is not None:
            self.set_world(world)
        if self._world is None:
            raise DanError("this CameraRenderer is closed" if self._closed
                           else "no world set: call set_world(world) first")
        self._gl.make_current()
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._con)
        return self._world

    def _place_camera(self, pos: np.ndarray, fwd: np.ndarray, up: np.ndarray, ortho_half: float | None = None) -> None:
        cam = self.camera
        for gc in (self._scene.camera[0], self._scene.camera[1]):
            gc.pos, gc.forward, gc.up = pos, fwd, up
            gc.frustum_center = 0.0
            if ortho_half is None:
                top = self._frustum_top
                gc.orthographic, gc.frustum_near, gc.frustum_far = 0, cam.znear, cam.zfar
            else:
                top = ortho_half
                gc.orthographic, gc.frustum_near, gc.frustum_far = 1, 0.1, 20.0
            gc.frustum_bottom, gc.frustum_top = -top, top
            gc.frustum_width = 0.0  # nonzero overrides the orthographic width; left/right follow the aspect
        for i in self._headlight:  # the headlight sits at the camera, shining along it
            self._scene.lights[i].pos = pos
            self._scene.lights[i].dir = fwd

    # ---- rendering ----
    def render(self, states, world: World | None = None) -> np.ndarray:
        """uint8 (N, 40, 80, 3) images of ``states``: flat indices (N,) or (N, 3) rows (x, y, θ)."""
        w = self._need_world(world)
        return self._render(as_states(w, states), self.cull)

    def _render(self, xyt: np.ndarray, cull: bool) -> np.ndarray:
        cw, ch = self.camera.width, self.camera.image_height
        out = np.empty((len(xyt), ch, cw, 3), np.uint8)
        rect = mujoco.MjrRect(0, 0, cw, ch)
        if not cull and not self._all_shown:
            self._show_geoms(np.ones(self._model.ngeom, bool))
        groups = None
        if cull:
            groups = np.where(self.visible_geoms(xyt), 0, _HIDDEN).astype(self._model.geom_group.dtype)
        poses = camera_poses(xyt, self.camera)
        for k in range(len(xyt)):
            if groups is not None:
                self._show_groups(groups[k])
            self._place_camera(poses[0][k], poses[1][k], poses[2][k])
            # One image at a time at the buffer's origin, read back at once (a 9.6 kB copy):
            # tiling many viewports into one buffer measured no faster here, and viewports away
            # from the origin round vertex positions differently (an edge pixel moves).
            mujoco.mjr_render(rect, self._scene, self._con)
            mujoco.mjr_readPixels(out[k], None, rect, self._con)
        return out[:, ::-1].copy()  # GL rows run bottom-up

    def segment(self, states, world: World | None = None) -> np.ndarray:
        """int32 (N, 40, 80): the model geom id seen at each pixel (-1: nothing), for tests and
        debugging (which object is where in an image)."""
        seg, idc = mujoco.mjtRndFlag.mjRND_SEGMENT, mujoco.mjtRndFlag.mjRND_IDCOLOR
        w = self._need_world(world)
        xyt = as_states(w, states)
        self._scene.flags[seg] = self._scene.flags[idc] = 1
        try:  # all geoms: segment ids index the full scene
            rgb = self._render(xyt, cull=False).astype(np.int64)
        finally:
            self._scene.flags[seg] = self._scene.flags[idc] = 0
        segid = rgb[..., 0] + (rgb[..., 1] << 8) + (rgb[..., 2] << 16)  # segid + 1; 0 = background
        lut = np.full(self._scene.ngeom + 1, -1, np.int32)
        for i in range(self._scene.ngeom):
            g = self._scene.geoms[i]
            if g.objtype == mujoco.mjtObj.mjOBJ_GEOM and 0 <= g.segid < self._scene.ngeom:
                lut[g.segid + 1] = g.objid
        return lut[np.clip(segid, 0, self._scene.ngeom)]

    def top_down(self, size: int = 380, world: World | None = None) -> np.ndarray:
        """uint8 (size, size, 3) orthographic view from above, north up, the grid filling it."""
        w = self._need_world(world)
        if not 16 <= size <= min(self.options.offwidth, self.options.offheight):
            raise DanError(f"top-down size must be in 16..{min(self.options.offwidth, self.options.offheight)}")
        n_y, n_x = w.walls.shape
        if not self._all_shown:
            self._show_geoms(np.ones(self._model.ngeom, bool))
        self._place_camera(np.array([n_x / 2, n_y / 2, 10.0]), np.array([0.0, 0.0, -1.0]), np.array([0.0, 1.0, 0.0]),
                           ortho_half=max(n_x, n_y) / 2)
        rect = mujoco.MjrRect(0, 0, size, size)
        mujoco.mjr_render(rect, self._scene, self._con)
        img = np.empty((size, size, 3), np.uint8)
        mujoco.mjr_readPixels(img, None, rect, self._con)
        return img[::-1].copy()


def render_views(world: World, states, camera: CameraSpec = CAMERA, options: SceneOptions = SceneOptions()) -> np.ndarray:
    """uint8 (N, H, W, 3), (40, 80) by default: a one-off ``CameraRenderer`` for ``world``."""
    with CameraRenderer(camera, options) as r:
        r.set_world(world)
        return r.render(states)
