"""The navigation POMDP: exact tables of one world, batched stepping, initial beliefs."""

from dan.sim.batch import NavBatch, StepResult
from dan.sim.belief import BeliefConfig, sample_initial_belief
from dan.sim.pomdp import (ACTION_NAMES, FORWARD, GAMMA, LEFT, MAX_STEPS, N_ACTIONS, N_OBS, R_COLLISION,
                           R_GOAL, R_STEP, RIGHT, STAY, NavPOMDP, ObsVariant, front_cells, pack_bits,
                           state_index, state_xyt)

__all__ = ["NavBatch", "StepResult", "BeliefConfig", "sample_initial_belief", "ACTION_NAMES", "FORWARD",
           "GAMMA", "LEFT", "MAX_STEPS", "N_ACTIONS", "N_OBS", "R_COLLISION", "R_GOAL", "R_STEP", "RIGHT",
           "STAY", "NavPOMDP", "ObsVariant", "front_cells", "pack_bits", "state_index", "state_xyt"]
