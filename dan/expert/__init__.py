"""Experts: exact MDP (Task A), QMDP, the clairvoyant set-belief POMDP expert (Tasks B/C), the
replanning Task D expert, and a generic point-based POMDP solver with ``.pomdp`` I/O."""

from dan.expert.mdp import MDPSolution, belief_update, qmdp_action_values, qmdp_policy_action, solve_mdp, value_iteration
from dan.expert.setbelief import SetModel, SetSolve, check_belief, solve_set_belief
from dan.expert.trajectory import EXPERTS, SOLVERS, TASKS, ExpertCache, ExpertTrajectory, SolverConfig, expert_trajectory

__all__ = ["MDPSolution", "belief_update", "qmdp_action_values", "qmdp_policy_action", "solve_mdp",
           "value_iteration", "SetModel", "SetSolve", "check_belief", "solve_set_belief", "EXPERTS", "TASKS",
           "ExpertCache", "ExpertTrajectory", "expert_trajectory", "SOLVERS", "SolverConfig"]
