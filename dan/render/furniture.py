"""Furniture as small compositions of primitives, one recipe per catalogue type.

Each recipe works in the piece's catalogue frame: ``u`` along the catalogue x axis, ``v`` along
its y axis, both in metres from the footprint rectangle's corner, so one recipe serves all four
quarter-turn rotations. (ours) In the catalogue frame the "back" of a piece (a chair's or sofa's
backrest, a bed's headboard, a bookshelf's back panel) is at v = 0 and its front at v = depth.
Every recipe respects the footprint (``Furniture.rects``) and the piece's height, and colours
come from ``Furniture.color`` (secondary parts are fixed shades of it).
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from dan.worldgen import Furniture

_BOX, _CYL, _SPHERE, _ELL = (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER,
                             mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_ELLIPSOID)


def _shade(rgb: np.ndarray, k: float) -> np.ndarray:
    return np.clip(np.asarray(rgb, float) * k, 0.0, 1.0)


def _mix(a, b, t: float) -> np.ndarray:
    return np.asarray(a, float) * (1 - t) + np.asarray(b, float) * t


class _Part:
    """Adds primitives to the world body in one footprint rectangle's catalogue frame."""

    def __init__(self, body: mujoco.MjsBody, prefix: str, rect: np.ndarray, rotation: int):
        self.body, self.prefix, self.count = body, prefix, 0
        # Catalogue axes after ``rotation`` quarter turns (x, y) -> (-y, x).
        eu, ev = np.array([1.0, 0.0]), np.array([0.0, 1.0])
        for _ in range(rotation % 4):
            eu, ev = np.array([-eu[1], eu[0]]), np.array([-ev[1], ev[0]])
        self.eu, self.ev = eu, ev
        x0, y0, x1, y1 = (float(v) for v in rect)
        # The world corner that is the local origin: the min side along +axis, the max side along -axis.
        self.origin = np.array([x0 if eu[0] + ev[0] > 0 else x1, y0 if eu[1] + ev[1] > 0 else y1])
        self.W = abs(eu[0]) * (x1 - x0) + abs(eu[1]) * (y1 - y0)  # extent along u
        self.D = abs(ev[0]) * (x1 - x0) + abs(ev[1]) * (y1 - y0)  # extent along v

    def _xy(self, u: float, v: float) -> np.ndarray:
        return self.origin + u * self.eu + v * self.ev

    def _add(self, name: str, **kw) -> None:
        self.count += 1
        self.body.add_geom(name=f"{self.prefix}_{name}", material="matte", **kw)

    def box(self, name: str, u0: float, u1: float, v0: float, v1: float, z0: float, z1: float, rgb) -> None:
        a, b = self._xy(u0, v0), self._xy(u1, v1)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        self._add(name, type=_BOX, pos=[*(lo + hi) / 2, (z0 + z1) / 2],
                  size=[*np.maximum((hi - lo) / 2, 1e-3), max((z1 - z0) / 2, 1e-3)], rgba=[*rgb, 1.0])

    def cyl(self, name: str, u: float, v: float, r: float, z0: float, z1: float, rgb) -> None:
        self._add(name, type=_CYL, pos=[*self._xy(u, v), (z0 + z1) / 2], size=[r, (z1 - z0) / 2, 0],
                  rgba=[*rgb, 1.0])

    def hcyl(self, name: str, u: float, v0: float, v1: float, z: float, r: float, rgb) -> None:
        """A cylinder lying along v (e.g. a washing machine's door seen from the front)."""
        a, b = self._xy(u, v0), self._xy(u, v1)
        self._add(name, type=_CYL, fromto=[a[0], a[1], z, b[0], b[1], z], size=[r, 0, 0], rgba=[*rgb, 1.0])

    def ell(self, name: str, u: float, v: float, z: float, ru: float, rv: float, rz: float, rgb) -> None:
        s = np.abs(ru * self.eu) + np.abs(rv * self.ev)
        self._add(name, type=_ELL, pos=[*self._xy(u, v), z], size=[s[0], s[1], rz], rgba=[*rgb, 1.0])

    def legs(self, name: str, z1: float, t: float, rgb, inset: float = 0.0, u0: float = 0.0,
             u1: float | None = None, v0: float = 0.0, v1: float | None = None) -> None:
        """Four square legs of side ``t`` at the corners of [u0, u1] x [v0, v1], from 0 to z1."""
        u1 = self.W if u1 is None else u1
        v1 = self.D if v1 is None else v1
        for k, (uu, vv) in enumerate(((u0 + inset, v0 + inset), (u1 - inset - t, v0 + inset),
                                      (u0 + inset, v1 - inset - t), (u1 - inset - t, v1 - inset - t))):
            self.box(f"{name}{k}", uu, uu + t, vv, vv + t, 0.0, z1, rgb)


# ---- recipes: (parts, height, colour) -> None; parts[k] is the k-th catalogue rectangle ----

def _chair(p: _Part, h: float, c: np.ndarray, back_at_v0: bool = True) -> None:
    seat, t, dark = 0.48 * h, 0.045, _shade(c, 0.6)
    p.legs("leg", seat - 0.05, t, dark, inset=0.02)
    p.box("seat", 0, p.W, 0, p.D, seat - 0.05, seat, c)
    v0, v1 = (0.0, 0.06) if back_at_v0 else (p.D - 0.06, p.D)
    p.box("back", 0, p.W, v0, v1, seat, h, _shade(c, 0.85))


def _side_chair(p: _Part, h: float, c: np.ndarray, back_at_u0: bool) -> None:
    """A dining chair whose backrest is along one u side (the side away from the table)."""
    seat, dark = 0.48 * h, _shade(c, 0.6)
    p.box("seat", 0, p.W, 0, p.D, seat - 0.05, seat, c)
    p.box("legs_a", 0.02, p.W - 0.02, 0.02, 0.06, 0, seat - 0.05, dark)
    p.box("legs_b", 0.02, p.W - 0.02, p.D - 0.06, p.D - 0.02, 0, seat - 0.05, dark)
    u0, u1 = (0.0, 0.05) if back_at_u0 else (p.W - 0.05, p.W)
    p.box("back", u0, u1, 0, p.D, seat, h + 0.15, _shade(c, 0.85))


def _table(p: _Part, h: float, c: np.ndarray) -> None:
    p.box("top", 0, p.W, 0, p.D, h - 0.05, h, c)
    p.legs("leg", h - 0.05, 0.06, _shade(c, 0.65), inset=0.04)


def _bed(p, h, c):
    (q,) = p
    frame = _shade((0.55, 0.38, 0.22), 1.0)
    q.box("frame", 0, q.W, 0, q.D, 0.08, 0.3 * h / 0.6, frame)
    q.legs("leg", 0.08, 0.06, _shade(frame, 0.7))
    top = 0.3 * h / 0.6
    q.box("mattress", 0.02, q.W - 0.02, 0.05, q.D - 0.02, top, top + 0.15, (0.93, 0.93, 0.9))
    q.box("blanket", 0.0, q.W, 0.6, q.D, top + 0.05, top + 0.17, c)
    q.ell("pillow", q.W / 2, 0.28, top + 0.19, 0.3, 0.14, 0.06, (0.97, 0.97, 0.97))
    q.box("headboard", 0, q.W, 0, 0.06, 0.0, h + 0.35, _shade(frame, 0.8))


def _sofa(p, h, c):
    (q,) = p
    seat = 0.45 * h
    q.box("base", 0, q.W, 0, q.D, 0.06, seat, c)
    q.box("back", 0, q.W, 0, 0.2, seat, h, _shade(c, 0.85))
    q.box("arm_l", 0, 0.15, 0.2, q.D, seat, 0.68 * h, _shade(c, 0.9))
    q.box("arm_r", q.W - 0.15, q.W, 0.2, q.D, seat, 0.68 * h, _shade(c, 0.9))
    q.box("cushion", 0.16, q.W - 0.16, 0.21, q.D - 0.02, seat, seat + 0.08, _shade(c, 1.12))
    q.legs("foot", 0.06, 0.05, (0.15, 0.1, 0.05), inset=0.03)


def _desk(p, h, c):
    main, ret = p
    dark = _shade(c, 0.6)
    main.box("top", 0, main.W, 0, main.D, h - 0.04, h, c)
    main.box("pedestal", main.W - 0.42, main.W - 0.02, 0.02, main.D - 0.02, 0, h - 0.04, _shade(c, 0.8))
    main.box("drawer", main.W - 0.4, main.W - 0.04, main.D - 0.03, main.D - 0.01, h - 0.3, h - 0.1, _shade(c, 1.15))
    main.legs("leg", h - 0.04, 0.05, dark, inset=0.02, u1=main.W - 0.42)
    ret.box("top", 0, ret.W, 0, ret.D, h - 0.04, h, c)
    ret.box("leg0", 0.02, 0.07, ret.D - 0.07, ret.D - 0.02, 0, h - 0.04, dark)
    ret.box("leg1", ret.W - 0.07, ret.W - 0.02, ret.D - 0.07, ret.D - 0.02, 0, h - 0.04, dark)


def _bookshelf(p, h, c):
    (q,) = p
    t, dark = 0.03, _shade(c, 0.7)
    q.box("back", 0, q.W, 0, 0.02, 0, h, dark)
    q.box("side_l", 0, t, 0, q.D, 0, h, c)
    q.box("side_r", q.W - t, q.W, 0, q.D, 0, h, c)
    q.box("top", 0, q.W, 0, q.D, h - t, h, c)
    levels = [0.05 + k * (h - 0.08) / 4 for k in range(4)]
    book = ((0.7, 0.15, 0.12), (0.15, 0.3, 0.6), (0.85, 0.7, 0.2), (0.2, 0.5, 0.25))
    for k, z in enumerate(levels):
        q.box(f"shelf{k}", t, q.W - t, 0.02, q.D, z - t, z, c)
        step = (h - 0.08) / 4
        q.box(f"books{k}a", t + 0.02, q.W * 0.48, 0.03, q.D - 0.04, z, z + 0.7 * step, book[k % 4])
        q.box(f"books{k}b", q.W * 0.52, q.W - t - 0.05, 0.03, q.D - 0.05, z, z + 0.55 * step, book[(k + 2) % 4])


def _wardrobe(p, h, c):
    (q,) = p
    q.box("body", 0, q.W, 0, q.D - 0.04, 0.05, h, c)
    q.box("plinth", 0.02, q.W - 0.02, 0.02, q.D - 0.04, 0, 0.05, _shade(c, 0.5))
    q.box("door_l", 0.02, q.W / 2 - 0.01, q.D - 0.04, q.D - 0.02, 0.08, h - 0.04, _shade(c, 1.1))
    q.box("door_r", q.W / 2 + 0.01, q.W - 0.02, q.D - 0.04, q.D - 0.02, 0.08, h - 0.04, _shade(c, 1.1))
    q.box("handles", q.W / 2 - 0.06, q.W / 2 + 0.06, q.D - 0.02, q.D, h * 0.5, h * 0.5 + 0.2, (0.8, 0.8, 0.75))


def _armchair(p, h, c):
    (q,) = p
    seat = 0.45 * h
    q.box("base", 0.04, q.W - 0.04, 0.04, q.D - 0.02, 0.08, seat, c)
    q.box("back", 0, q.W, 0, 0.18, 0.08, h, _shade(c, 0.85))
    q.box("arm_l", 0, 0.14, 0.18, q.D, 0.08, 0.7 * h, _shade(c, 0.9))
    q.box("arm_r", q.W - 0.14, q.W, 0.18, q.D, 0.08, 0.7 * h, _shade(c, 0.9))
    q.legs("foot", 0.08, 0.05, (0.2, 0.12, 0.06), inset=0.05)


def _stool(p, h, c):
    (q,) = p
    r = min(q.W, q.D) / 2
    q.cyl("seat", q.W / 2, q.D / 2, r, h - 0.06, h, c)
    q.legs("leg", h - 0.06, 0.045, _shade(c, 0.6), inset=0.04)


def _bench(p, h, c):
    (q,) = p
    q.box("top", 0, q.W, 0, q.D, h - 0.06, h, c)
    q.box("end_l", 0.06, 0.12, 0.02, q.D - 0.02, 0, h - 0.06, _shade(c, 0.65))
    q.box("end_r", q.W - 0.12, q.W - 0.06, 0.02, q.D - 0.02, 0, h - 0.06, _shade(c, 0.65))


def _cabinet(p, h, c):
    (q,) = p
    q.box("body", 0, q.W, 0, q.D - 0.02, 0, h, c)
    q.box("door_l", 0.02, q.W / 2 - 0.01, q.D - 0.02, q.D, 0.04, h - 0.04, _shade(c, 1.15))
    q.box("door_r", q.W / 2 + 0.01, q.W - 0.02, q.D - 0.02, q.D, 0.04, h - 0.04, _shade(c, 1.15))


def _dresser(p, h, c):
    (q,) = p
    q.box("body", 0, q.W, 0, q.D - 0.04, 0.06, h, c)
    q.legs("foot", 0.06, 0.05, _shade(c, 0.6), inset=0.02)
    dh = (h - 0.1) / 3
    for k in range(3):
        z0 = 0.08 + k * dh
        q.box(f"drawer{k}", 0.03, q.W - 0.03, q.D - 0.04, q.D - 0.02, z0 + 0.015, z0 + dh - 0.015, _shade(c, 1.15))
        q.box(f"knob{k}", q.W / 2 - 0.08, q.W / 2 + 0.08, q.D - 0.02, q.D, z0 + dh / 2 - 0.015,
              z0 + dh / 2 + 0.015, (0.85, 0.8, 0.6))


def _nightstand(p, h, c):
    (q,) = p
    q.box("body", 0, q.W, 0, q.D - 0.04, 0.08, h, c)
    q.legs("leg", 0.08, 0.04, _shade(c, 0.6))
    q.box("drawer", 0.03, q.W - 0.03, q.D - 0.04, q.D - 0.02, h - 0.17, h - 0.03, _shade(c, 1.15))
    q.box("knob", q.W / 2 - 0.03, q.W / 2 + 0.03, q.D - 0.02, q.D, h - 0.115, h - 0.085, (0.85, 0.8, 0.6))


def _tv_stand(p, h, c):
    (q,) = p
    q.box("body", 0, q.W, 0, q.D, 0.05, h, c)
    q.legs("foot", 0.05, 0.05, _shade(c, 0.6))
    tw = 0.85 * q.W
    u0 = (q.W - tw) / 2
    q.box("tv_foot", q.W / 2 - 0.12, q.W / 2 + 0.12, 0.08, 0.22, h, h + 0.03, (0.05, 0.05, 0.05))
    q.box("tv", u0, u0 + tw, 0.12, 0.17, h + 0.05, h + 0.05 + 0.56 * tw, (0.03, 0.03, 0.03))
    q.box("screen", u0 + 0.03, u0 + tw - 0.03, 0.17, 0.18, h + 0.08, h + 0.02 + 0.56 * tw, (0.1, 0.16, 0.28))


def _plant(p, h, c):
    (q,) = p
    r = min(q.W, q.D) / 2
    pot = 0.3 * h
    q.cyl("pot", q.W / 2, q.D / 2, 0.8 * r, 0, pot, (0.62, 0.3, 0.17))
    q.cyl("stem", q.W / 2, q.D / 2, 0.03, pot, 0.7 * h, (0.3, 0.22, 0.1))
    q.ell("leaves_lo", q.W / 2, q.D / 2, pot + 0.3 * (h - pot), r, r, 0.3 * (h - pot), c)
    q.ell("leaves_hi", q.W / 2, q.D / 2, pot + 0.72 * (h - pot), 0.75 * r, 0.75 * r, 0.28 * (h - pot),
          _shade(c, 1.25))


def _lamp(p, h, c):
    (q,) = p
    r = min(q.W, q.D) / 2
    metal = (0.25, 0.25, 0.25)
    q.cyl("base", q.W / 2, q.D / 2, 0.75 * r, 0, 0.04, metal)
    q.cyl("pole", q.W / 2, q.D / 2, 0.018, 0.04, h - 0.2, metal)
    q.cyl("shade", q.W / 2, q.D / 2, r, h - 0.32, h, _mix(c, (1.0, 0.95, 0.75), 0.4))


def _piano(p, h, c):
    body, bench = p
    q = body
    q.box("case", 0, q.W, 0, 0.36, 0, h, c)
    q.box("keybed", 0.04, q.W - 0.04, 0.36, 0.58, 0.66, 0.74, c)
    q.box("keys", 0.08, q.W - 0.08, 0.37, 0.55, 0.74, 0.76, (0.95, 0.95, 0.92))
    q.box("black_keys", 0.1, q.W - 0.1, 0.37, 0.45, 0.76, 0.775, (0.02, 0.02, 0.02))
    q.box("leg_l", 0.04, 0.1, 0.5, 0.58, 0, 0.66, c)
    q.box("leg_r", q.W - 0.1, q.W - 0.04, 0.5, 0.58, 0, 0.66, c)
    bench.box("bench_top", 0, bench.W, 0.02, bench.D, 0.44, 0.5, c)
    bench.legs("bench_leg", 0.44, 0.04, _shade(c, 0.8), v0=0.02)


def _fridge(p, h, c):
    (q,) = p
    q.box("body", 0, q.W, 0, q.D - 0.05, 0, h, c)
    split = 0.68 * h
    q.box("door_lo", 0.01, q.W - 0.01, q.D - 0.05, q.D - 0.03, 0.02, split - 0.01, _shade(c, 0.97))
    q.box("door_hi", 0.01, q.W - 0.01, q.D - 0.05, q.D - 0.03, split + 0.01, h - 0.02, _shade(c, 0.97))
    q.box("handle_lo", q.W - 0.1, q.W - 0.07, q.D - 0.03, q.D, split - 0.45, split - 0.1, (0.45, 0.45, 0.45))
    q.box("handle_hi", q.W - 0.1, q.W - 0.07, q.D - 0.03, q.D, split + 0.08, split + 0.3, (0.45, 0.45, 0.45))


def _washing_machine(p, h, c):
    (q,) = p
    q.box("body", 0, q.W, 0, q.D - 0.03, 0, h, c)
    q.box("panel", 0.02, q.W - 0.02, q.D - 0.03, q.D - 0.02, h - 0.12, h - 0.02, _shade(c, 0.85))
    q.hcyl("door_ring", q.W / 2, q.D - 0.04, q.D - 0.01, 0.45 * h, 0.2, (0.7, 0.72, 0.75))
    q.hcyl("door_glass", q.W / 2, q.D - 0.03, q.D, 0.45 * h, 0.15, (0.15, 0.2, 0.3))


def _bathtub(p, h, c):
    (q,) = p
    t, inner = 0.07, (0.55, 0.72, 0.85)
    q.box("floor", 0, q.W, 0, q.D, 0, 0.12, c)
    q.box("water", t, q.W - t, t, q.D - t, 0.12, h - 0.12, inner)
    q.box("rim_a", 0, q.W, 0, t, 0.12, h, c)
    q.box("rim_b", 0, q.W, q.D - t, q.D, 0.12, h, c)
    q.box("rim_l", 0, t, t, q.D - t, 0.12, h, c)
    q.box("rim_r", q.W - t, q.W, t, q.D - t, 0.12, h, c)
    q.cyl("tap", 0.1, q.D / 2, 0.025, h, h + 0.15, (0.6, 0.6, 0.62))


def _toilet(p, h, c):
    tank, bowl = p
    tank.box("tank", 0, tank.W, 0, tank.D, 0.45 * h, h, c)
    bowl.box("base", 0.05, bowl.W - 0.05, 0.0, bowl.D - 0.12, 0, 0.3, _shade(c, 0.95))
    bowl.ell("bowl", bowl.W / 2, bowl.D / 2, 0.34, bowl.W / 2, bowl.D / 2, 0.08, c)
    bowl.ell("seat", bowl.W / 2, bowl.D / 2, 0.42, bowl.W / 2, bowl.D / 2, 0.025, _shade(c, 0.9))


def _coffee_table(p, h, c):
    (q,) = p
    q.box("top", 0, q.W, 0, q.D, h - 0.04, h, c)
    q.box("shelf", 0.06, q.W - 0.06, 0.06, q.D - 0.06, 0.1, 0.13, _shade(c, 0.8))
    q.legs("leg", h - 0.04, 0.05, _shade(c, 0.6), inset=0.03)


def _dining_table(p, h, c):
    top, chair_a, chair_b = p
    _table(top, h, c)
    chair_c = _shade(c, 0.85)
    _side_chair(chair_a, 0.9 * h + 0.15, chair_c, back_at_u0=True)
    _side_chair(chair_b, 0.9 * h + 0.15, chair_c, back_at_u0=False)


def _one(f: Callable[[_Part, float, np.ndarray], None]) -> Callable[[list[_Part], float, np.ndarray], None]:
    return lambda parts, h, c: f(parts[0], h, c)


RECIPES: dict[str, Callable[[list[_Part], float, np.ndarray], None]] = {
    "chair": _one(_chair), "table": _one(_table), "bed": _bed, "sofa": _sofa, "desk": _desk,
    "bookshelf": _bookshelf, "wardrobe": _wardrobe, "armchair": _armchair, "stool": _stool, "bench": _bench,
    "cabinet": _cabinet, "dresser": _dresser, "nightstand": _nightstand, "tv stand": _tv_stand,
    "plant": _plant, "lamp": _lamp, "piano": _piano, "fridge": _fridge, "washing machine": _washing_machine,
    "bathtub": _bathtub, "toilet": _toilet, "coffee table": _coffee_table, "dining table": _dining_table,
}


def add_furniture(body: mujoco.MjsBody, i: int, piece: Furniture) -> int:
    """Add piece ``i``'s primitives to ``body``; returns how many geoms it took."""
    recipe = RECIPES.get(piece.type)
    if recipe is None:
        from dan.errors import DanError
        raise DanError(f"no render recipe for furniture type {piece.type!r}")
    slug = piece.type.replace(" ", "_")
    parts = [_Part(body, f"furn{i}_{slug}_{k}", r, piece.rotation) for k, r in enumerate(piece.rects)]
    recipe(parts, float(piece.height), np.asarray(piece.color, float))
    return sum(p.count for p in parts)
