"""A generic point-based POMDP solver for finite POMDPs with stochastic, sparse T and Z (rows
B1/C1 run it on learned models; ``.pomdp`` files let us compare it with other solvers).

Method (named techniques, in the SARSOP / HSVI2 / PBVI family):
- **Belief tree with merged nodes** (SARSOP): beliefs reached from b0 are nodes, identical
  beliefs (rounded to 1e-10) are one node, so cycles such as Tiger's open -> b0 are closed.
  A node's successors τ(b, a, o) and their probabilities are computed once, sparse.
- **Sampling near the optimally reachable belief space** (HSVI2 trials, as SARSOP samples):
  trials descend from b0 taking the action greedy in the upper bound and the observation with
  the largest weighted excess gap over ε γ^-t, and back both bounds up on the way back. (ours)
  Adaptive precision: each trial's ε is ζ x the current gap at b0, so trials are as deep as
  the gap needs, ζ = max(``zeta`` (0.9), γ^``trial_horizon`` (30)): a node as uncertain as b0
  ends a trial within ~30 steps even at γ ~ 1 (ζ = 0.9 alone means ~105 at γ = 0.999);
  a trial that would re-enter a node on its own path stops there.
- **Lower bound**: α-vectors, started from the blind policies' values (iterated, then shifted to
  their level by MacQueen's bound, up or down), improved by
  point-based backups at the nodes (one α per backup, for the action that the node's cached
  successor values say is best); every few trials a **PBVI-style sweep** backs up every node
  of the tree, deepest first, which carries rewards back over long horizons (γ = 0.99).
- **Upper bound**: the **sawtooth** interpolation over the backed-up nodes, its corners the
  **fast informed bound (FIB)**, never looser than QMDP; evaluated exactly, but each point is
  first screened by its top state (ratio <= b(m)/p(m)) so few pairs are computed in full.
  (ours, LP-free) The rest of a belief, b - r b_j, is bounded by the FIB planes,
  max_a (b - r b_j).Q_a, instead of the corners, (b - r b_j).max_a Q_a: never looser, and
  tighter where a belief mixes states whose best actions differ.
  A node's bound starts at the FIB value of its own belief, max_a b·Q_FIB(·, a), not at the
  corners' interpolation Σ_s b(s) max_a Q_FIB(s, a) (the min of two valid bounds is one; the
  first is tighter wherever b mixes states whose best actions differ). At a one-state b0 the
  FIB is exact for one step, so only this lets backups a few steps deep pull the bound at b0
  below its FIB value.
- **Lazy upper Q** (ours): the successors' cached upper bounds only fall, so a stale Q(b, a) is
  an upper bound of the fresh one; a trial step or backup refreshes (sawtooth) the successors of
  the action of largest Q until the largest is fresh, usually one action of A: the argmax and
  max are exact, the other actions keep valid, looser values.
- **The sawtooth in C** (ours): ``sawtooth.c`` through ctypes (``dan.expert.native``; the numpy
  ``Sawtooth.bound_numpy`` is the fallback and the reference, the same bounds): on small models a
  trial step would otherwise be mostly the overhead of many small numpy calls.
- **Incremental bounds**: α-vectors and sawtooth points are append-only logs; each node
  remembers how much of each log it has seen and folds in only what is new, batched over a
  node's successors with numpy, instead of recomputing each belief's bounds from scratch.
- **Policy-graph evaluation** (the evaluation step of Hansen's policy iteration, used by
  point-based policy iteration, PBPI): α-vectors point to older ones only, so the lower bound is
  a finite plan ending in a blind policy, which costs a lot when γ ~ 1 and the blind policies
  are poor. Each round re-points the root's controller to the α's best now at its beliefs'
  successors (cycles allowed), evaluates it (exactly by a linear solve when small, else by
  MacQueen-certified value iteration), backs up its beliefs and evaluates again; rounds share
  the trials' time and back off while they gain little.
- **α-vector pruning at collected beliefs** (as the solve goes and at the end): only the
  α-vectors that are best at some node of the tree are kept, with every α they continue with
  (so the kept set stays closed and its greedy policy is worth at least its bound).

One module per concern, data flowing one way (driver -> policy graph, trials -> tree ->
sawtooth, initial bounds -> sparse model):

- ``solver``: :func:`solve_pomdp`, :class:`SolverOptions`, :class:`PomdpSolution` (the driver);
- ``graph``: the policy-graph rounds; ``trials``: HSVI2 trials and PBVI sweeps;
- ``tree``: the belief tree, its nodes' bounds and the backups (:class:`PointBasedSolver`);
- ``sawtooth``: the upper bound's points, the numpy reference and the C kernel's call;
- ``bounds``: the initial bounds (blind α-vectors; R_max, MDP, FIB upper bounds);
- ``model``: T∘Z as sparse entries; ``logs``: the append-only arrays.
"""

from dan.expert.pointbased.solver import PomdpSolution, SolverOptions, solve_pomdp
from dan.expert.pointbased.tree import PointBasedSolver

__all__ = ["PomdpSolution", "SolverOptions", "solve_pomdp", "PointBasedSolver"]
