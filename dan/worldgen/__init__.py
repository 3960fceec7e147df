"""Worlds: maze, furniture, goal and appearance as plain numpy, a pure function of a seed."""

from dan.worldgen.catalog import CATALOG, TYPE_NAMES, FurnitureType
from dan.worldgen.generate import WorldConfig, generate_world, is_connected, occupied_cells
from dan.worldgen.splits import SPLIT_SIZES, SPLITS, split_seed, world_for
from dan.worldgen.world import (CELL_SIZE, GRID, HEADING_DXY, HEADINGS, ROBOT_BOX, Appearance,
                                Furniture, Picture, World, cell_to_xy, xy_to_cell)

__all__ = ["CATALOG", "TYPE_NAMES", "FurnitureType", "WorldConfig", "generate_world", "is_connected",
           "occupied_cells", "SPLIT_SIZES", "SPLITS", "split_seed", "world_for", "CELL_SIZE", "GRID",
           "HEADING_DXY", "HEADINGS", "ROBOT_BOX", "Appearance", "Furniture", "Picture", "World",
           "cell_to_xy", "xy_to_cell"]
