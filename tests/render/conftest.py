"""Fixtures for the render tests: one CameraRenderer per test module (one GL context)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dan.render import CameraRenderer
from dan.worldgen import World, world_for


@pytest.fixture(scope="module")
def renderer():
    with CameraRenderer() as r:
        yield r


@pytest.fixture(scope="session")
def world() -> World:
    return world_for("test500", 0)


def empty_world(n: int = 9) -> World:
    """A real world's appearance on an n x n room: outer walls only, no furniture, no pictures."""
    base = world_for("test500", 1)
    ring = np.ones((n, n), bool)
    ring[1:-1, 1:-1] = False
    return dataclasses.replace(base, walls=ring, occupied=ring.copy(), furniture=(), goal=(1, 1),
                               appearance=dataclasses.replace(base.appearance, pictures=()))


def free_states(world: World, k: int, seed: int = 0) -> np.ndarray:
    """(k, 3) random states (x, y, θ) in free cells."""
    rng = np.random.default_rng(seed)
    free = np.argwhere(world.free)
    i = rng.integers(len(free), size=k)
    return np.stack([free[i, 1], free[i, 0], rng.integers(4, size=k)], axis=1)
