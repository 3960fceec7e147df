import subprocess
import sys
from collections import Counter

import numpy as np
import pytest

from dan.errors import DanError
from dan.worldgen import (CATALOG, GRID, SPLITS, WorldConfig, cell_to_xy, generate_world, is_connected,
                          split_seed, world_for, xy_to_cell)
from dan.worldgen.catalog import rotated_rects

N_SEEDS = 1000


@pytest.fixture(scope="module")
def many_worlds():
    return [world_for("train", i) for i in range(N_SEEDS)]


def _arrays(w):
    return [w.walls, w.occupied, np.asarray(w.goal)] + [f.rects for f in w.furniture] + \
           [f.color for f in w.furniture] + [w.appearance.wall_rgb1, w.appearance.light_dir]


def test_same_seed_same_world():
    a, b = generate_world(123), generate_world(123)
    assert a.fingerprint() == b.fingerprint()
    for x, y in zip(_arrays(a), _arrays(b), strict=True):
        assert np.array_equal(x, y)
    assert generate_world(124).fingerprint() != a.fingerprint()


def test_same_world_across_processes():
    code = "from dan.worldgen import world_for; w = world_for('val', 11); print(w.fingerprint(), w.appearance.wall_rgb1.tobytes().hex())"
    outs = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
            for _ in range(2)}
    w = world_for("val", 11)
    assert outs == {f"{w.fingerprint()} {w.appearance.wall_rgb1.tobytes().hex()}\n"}


def test_shape_and_ring(many_worlds):
    for w in many_worlds[:50]:
        assert w.walls.shape == (GRID, GRID) and w.occupied.shape == (GRID, GRID)
        assert w.walls[0].all() and w.walls[-1].all() and w.walls[:, 0].all() and w.walls[:, -1].all()
        assert (w.occupied | ~w.walls).all()  # walls are always occupied


def test_free_space_connected_and_goal_free(many_worlds):
    for w in many_worlds:
        assert is_connected(~w.occupied), w.seed
        gx, gy = w.goal
        assert not w.occupied[gy, gx]


def test_furniture_never_on_walls_or_goal(many_worlds):
    for w in many_worlds:
        gx, gy = w.goal
        for f in w.furniture:
            for x0, y0, x1, y1 in f.rects:
                assert x0 < x1 and y0 < y1
                # every cell whose open square meets the rectangle's interior is neither wall nor goal
                for cx in range(int(np.floor(x0)), int(np.ceil(x1))):
                    for cy in range(int(np.floor(y0)), int(np.ceil(y1))):
                        if min(x1, cx + 1) - max(x0, cx) > 1e-9 and min(y1, cy + 1) - max(y0, cy) > 1e-9:
                            assert not w.walls[cy, cx], (w.seed, f.type)
                            assert (cx, cy) != (gx, gy), (w.seed, f.type)
            assert len(f.cells) >= 1 and w.occupied[f.cells[:, 1], f.cells[:, 0]].all()


def test_all_types_and_fractional_footprints(many_worlds):
    types = Counter(f.type for w in many_worlds for f in w.furniture)
    assert set(types) == {t.name for t in CATALOG} and len(types) == 23
    rects = np.concatenate([f.rects for w in many_worlds for f in w.furniture])
    frac = np.abs(rects - np.round(rects)) > 1e-6
    assert frac.mean() > 0.9  # offsets and sizes are continuous, not snapped to cells
    widths = rects[:, 2] - rects[:, 0]
    assert (widths < 0.6).any() and (widths > 1.0).any()  # part of a cell, and spanning cells
    assert any(len(f.rects) > 1 for w in many_worlds for f in w.furniture)  # multi-rectangle footprints


def test_occupancy_matches_robot_box(many_worlds):
    """A cell is occupied exactly when the centred 0.8 x 0.8 box meets a wall or a footprint."""
    for w in many_worlds[:100]:
        rects = np.concatenate([f.rects for f in w.furniture]) if w.furniture else np.zeros((0, 4))
        for y in range(GRID):
            for x in range(GRID):
                bx0, by0, bx1, by1 = x + 0.1, y + 0.1, x + 0.9, y + 0.9
                hit = bool(((rects[:, 0] < bx1) & (rects[:, 2] > bx0) & (rects[:, 1] < by1) & (rects[:, 3] > by0)).any())
                assert w.occupied[y, x] == (w.walls[y, x] or hit)


def test_splits_disjoint():
    seen = {}
    for split in SPLITS:
        for i in range(200):
            fp = world_for(split, i).fingerprint()
            assert fp not in seen, (split, i, seen.get(fp))
            seen[fp] = (split, i)
    assert world_for("test500", 3, root_seed=9).fingerprint() == world_for("test500", 3).fingerprint()
    assert world_for("train", 3, root_seed=9).fingerprint() != world_for("train", 3).fingerprint()


@pytest.mark.parametrize("split,index", [("bogus", 0), ("test500", 500), ("test500", -1), ("train", -3)])
def test_bad_split_or_index(split, index):
    with pytest.raises(DanError):
        split_seed(split, index)


def test_bad_config():
    for cfg in (WorldConfig(size=8), WorldConfig(knockout=1.5), WorldConfig(furniture_min=-1),
                WorldConfig(furniture_min=5, furniture_max=2)):
        with pytest.raises(DanError):
            generate_world(0, cfg)


def test_small_world():
    w = generate_world(5, WorldConfig(size=7, furniture_min=1, furniture_max=2))
    assert w.walls.shape == (7, 7) and is_connected(~w.occupied)


def test_converters_and_rotation():
    assert cell_to_xy(3, 4) == (3.5, 4.5) and xy_to_cell(3.99, 4.01) == (3, 4)
    desk = next(t for t in CATALOG if t.name == "desk")
    base = rotated_rects(desk, 0)
    assert np.allclose(base, np.asarray(desk.rects))
    r1 = rotated_rects(desk, 1)
    area = lambda r: ((r[:, 2] - r[:, 0]) * (r[:, 3] - r[:, 1])).sum()
    assert np.isclose(area(r1), area(base)) and r1[:, :2].min() == 0
    assert np.allclose(rotated_rects(desk, 4), base)
