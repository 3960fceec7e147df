"""``danctl reproduce``: the results table as one resumable command (plan, train, evaluate, tabulate)."""

from dan.reproduce.plan import BLOCKS, PROFILES, RowScale, Step, build_plan, parse_rows
from dan.reproduce.run import ReproduceConfig, describe, make_plan, reproduce

__all__ = ["BLOCKS", "PROFILES", "RowScale", "Step", "build_plan", "parse_rows", "ReproduceConfig", "describe",
           "make_plan", "reproduce"]
