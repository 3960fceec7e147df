"""Named environments: ``world_for(split, index)``.

Each split is its own seed stream: the world ``index`` of split ``s`` is generated from the
SeedSequence entropy ``(root_seed, SPLITS[s], index)``. Streams with different split codes
never coincide, so train, val and test500 are disjoint by construction (and tested).
``test500`` is exactly the 500 worlds with index 0..499 of root seed 0.
"""

from __future__ import annotations

from dan.errors import DanError
from dan.worldgen.generate import WorldConfig, generate_world
from dan.worldgen.world import World

SPLITS: dict[str, int] = {"train": 0, "val": 1, "test500": 2}
SPLIT_SIZES: dict[str, int | None] = {"train": None, "val": None, "test500": 500}
TEST_ROOT_SEED = 0  # test500 is fixed: its worlds never depend on a user's --seed


def split_seed(split: str, index: int, root_seed: int = 0) -> tuple[int, int, int]:
    """The seed entropy of world ``index`` of ``split``; raises DanError on bad input."""
    if split not in SPLITS:
        raise DanError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    limit = SPLIT_SIZES[split]
    if index < 0 or (limit is not None and index >= limit):
        bound = f"0..{limit - 1}" if limit is not None else ">= 0"
        raise DanError(f"index {index} out of range for split {split!r} (valid: {bound})")
    if root_seed < 0:
        raise DanError(f"seed must be non-negative, got {root_seed}")
    root = TEST_ROOT_SEED if split == "test500" else root_seed
    return (root, SPLITS[split], index)


def world_for(split: str, index: int, root_seed: int = 0, config: WorldConfig = WorldConfig()) -> World:
    """World ``index`` of ``split`` (``root_seed`` is ignored for test500, which is fixed)."""
    return generate_world(split_seed(split, index, root_seed), config)
