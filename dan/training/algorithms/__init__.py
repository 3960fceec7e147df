"""The DAN's algorithms as pure, batched, differentiable torch functions: no ``nn.Module``,
no parameters, no hidden state (the models that produce their tensors live in
``dan.training.models``).

Layouts (n = 19, A = 4 actions 0 forward, 1 left, 2 right, 3 stay; θ 0 E, 1 N, 2 W, 3 S):
beliefs, values and likelihoods (B, 4, n, n) ``[θ, y, x]`` (``.flatten(1)`` is the simulator's
``s = θ·n² + y·n + x``); Q (B, A, 4, n, n); maps (B, n, n) ``[y, x]``. Local transition kernels
end in ``(θ', 3, 3)`` indexed ``[θ', dy+1, dx+1]`` (world frame): homogeneous (A, 4, 4, 3, 3)
``[a, θ, θ', ...]``, heterogeneous (B, A, 4, n, n, 4, 3, 3) ``[b, a, θ, y, x, θ', ...]``; the
kernel of the action taken drops the A axis. Each sums to 1 over its last three axes.
"""

from dan.training.algorithms import choice, timing
from dan.training.algorithms.control import mark_obstacle, obstacle_cell, sm_controller
from dan.training.algorithms.fused import available as fused_available
from dan.training.algorithms.fused import hf_qmdp_trajectories
from dan.training.algorithms.filter import correct, hf_rollout, hf_step, predict, readout_bel, readout_ml
from dan.training.algorithms.planner import (SOFTMAX_TEMPERATURE, backup_values, expected_next, q_at_states, qmdp,
                                             value_iteration)

# The kernels' timing runs the kernels, which ask choice for their path: handed down, not imported.
choice.measure_with(timing.measure)

__all__ = ["mark_obstacle", "obstacle_cell", "sm_controller", "correct", "hf_rollout", "hf_step", "predict",
           "readout_bel", "readout_ml", "fused_available", "hf_qmdp_trajectories", "SOFTMAX_TEMPERATURE", "backup_values", "expected_next", "qmdp",
           "q_at_states", "value_iteration"]
