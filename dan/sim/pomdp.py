"""The navigation POMDP of one world, as exact tables.

State index: ``s = θ·n² + y·n + x`` (n = grid size), so a (4, n, n) array read in C order is
indexed by state; 19 x 19 x 4 = 1444 states. Actions: 0 forward, 1 turn left, 2 turn right,
3 stay. Transitions are deterministic: a forward move whose destination cell is occupied
(the robot's 0.8 x 0.8 box would hit a wall or furniture there) is a collision and leaves
the state unchanged; turns and stay never collide. The goal cell is terminal (reached with
any heading): the action that enters it earns +20, afterwards the state is absorbing with
reward 0. States in occupied cells are invalid: self-loops with reward 0 that no belief holds.

Observations are the occupancy bits of the three cells at forward offset 1 and lateral
offsets -1, 0, +1 (front-left, front, front-right), packed as ``o = 4·fl + 2·f + fr``, in two
variants: ``"all"`` (walls and furniture, Task B) and ``"walls"`` (walls only).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import numpy as np

from dan.worldgen import HEADING_DXY, World

FORWARD, LEFT, RIGHT, STAY = 0, 1, 2, 3
N_ACTIONS = 4
N_OBS = 8
ACTION_NAMES = ("forward", "left", "right", "stay")
GAMMA = 0.99
MAX_STEPS = 238
R_GOAL, R_COLLISION, R_STEP = 20.0, -10.0, -0.1

ObsVariant = Literal["all", "walls"]


def state_index(x, y, theta, n: int = 19):
    """Flat state index of (x, y, θ); works on ints and arrays."""
    return (np.asarray(theta) * n + np.asarray(y)) * n + np.asarray(x)


def state_xyt(s, n: int = 19) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, θ) of flat state index(es) ``s``."""
    s = np.asarray(s)
    return s % n, (s // n) % n, s // (n * n)


def front_cells(x, y, theta) -> np.ndarray:
    """(..., 3, 2) cells (x, y) front-left, front, front-right of pose(s) (x, y, θ)."""
    d = HEADING_DXY[np.asarray(theta)]
    left = HEADING_DXY[(np.asarray(theta) + 1) % 4]
    p = np.stack([np.asarray(x), np.asarray(y)], axis=-1) + d
    return np.stack([p + left, p, p - left], axis=-2)


def _bits(grid: np.ndarray, xs: np.ndarray, ys: np.ndarray, ts: np.ndarray) -> np.ndarray:
    n = grid.shape[0]
    cells = front_cells(xs, ys, ts)
    cx, cy = cells[..., 0], cells[..., 1]
    inside = (cx >= 0) & (cx < n) & (cy >= 0) & (cy < n)
    out = np.ones(cx.shape, dtype=np.uint8)  # beyond the grid counts as obstacle
    out[inside] = grid[cy[inside], cx[inside]]
    return out


def pack_bits(bits: np.ndarray) -> np.ndarray:
    """(..., 3) bits (fl, f, fr) -> observation index 4·fl + 2·f + fr."""
    b = np.asarray(bits).astype(np.int64)
    return 4 * b[..., 0] + 2 * b[..., 1] + b[..., 2]


def _dynamics(occupied: np.ndarray, goal: np.ndarray, rows: np.ndarray, states: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every action's (next state, collision, reward) at ``states``, state k in map ``rows[k]`` of
    ``occupied`` (M, n, n) with goal ``goal[rows[k]]`` (x, y): (K, A) each. The one statement of
    the rules, for a world's tables and for tuples drawn from many worlds."""
    n = occupied.shape[-1]
    xs, ys, ts = state_xyt(states, n)
    valid = ~occupied[rows, ys, xs]
    at_goal = (xs == goal[rows, 0]) & (ys == goal[rows, 1])
    is_goal = valid & at_goal
    K = len(states)
    nxt = np.repeat(np.asarray(states, np.int64)[:, None], N_ACTIONS, axis=1)
    nxt[:, LEFT] = state_index(xs, ys, (ts + 1) % 4, n)
    nxt[:, RIGHT] = state_index(xs, ys, (ts + 3) % 4, n)
    fx, fy = xs + HEADING_DXY[ts, 0], ys + HEADING_DXY[ts, 1]
    inside = (fx >= 0) & (fx < n) & (fy >= 0) & (fy < n)
    blocked = np.ones(K, dtype=bool)
    blocked[inside] = occupied[rows[inside], fy[inside], fx[inside]]
    nxt[:, FORWARD] = np.where(blocked, states, state_index(np.clip(fx, 0, n - 1), np.clip(fy, 0, n - 1), ts, n))
    collision = np.zeros((K, N_ACTIONS), dtype=bool)
    collision[:, FORWARD] = blocked
    reward = np.where(collision, R_COLLISION, R_STEP)
    nx, ny, _ = state_xyt(nxt, n)
    enters = ~occupied[rows[:, None], ny, nx] & (nx == goal[rows, 0][:, None]) & (ny == goal[rows, 1][:, None])
    reward[enters & ~is_goal[:, None]] = R_GOAL
    # Terminal and invalid states are absorbing with no reward.
    frozen = is_goal | ~valid
    nxt[frozen] = np.asarray(states, np.int64)[frozen, None]
    collision[frozen] = False
    reward[frozen] = 0.0
    return nxt, collision, reward


def step_all_actions(occupied: np.ndarray, goal: np.ndarray, states: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The world's answer to every action at each of K states, each in its own world: state k
    in ``occupied[k]`` (K, n, n) with goal ``goal[k]`` (x, y). Returns (K, A) next states,
    collisions and rewards, exactly ``NavPOMDP.from_maps(occupied[k], ..., goal[k])``'s rows."""
    occupied, goal = np.asarray(occupied, bool), np.asarray(goal, np.int64)
    states = np.asarray(states, np.int64)
    if occupied.ndim != 3 or goal.shape != (len(occupied), 2) or states.shape != (len(occupied),):
        raise ValueError(f"need (K, n, n) maps, (K, 2) goals and (K,) states; got {occupied.shape}, "
                         f"{goal.shape}, {states.shape}")
    return _dynamics(occupied, goal, np.arange(len(states)), states)


@dataclass(frozen=True, eq=False)
class NavPOMDP:
    """Exact tables of one world's POMDP. Build with :meth:`from_world`."""

    n: int
    occ_all: np.ndarray       # (n, n) bool full map [y, x]
    occ_walls: np.ndarray     # (n, n) bool walls-only map
    goal: tuple[int, int]
    valid: np.ndarray         # (S,) bool: the state's cell is free
    is_goal: np.ndarray       # (S,) bool: terminal states
    next_state: np.ndarray    # (S, A) int64
    collision: np.ndarray     # (S, A) bool
    reward: np.ndarray        # (S, A) float64
    bits_all: np.ndarray      # (S, 3) uint8
    bits_walls: np.ndarray    # (S, 3) uint8

    @classmethod
    def from_world(cls, world: World) -> "NavPOMDP":
        return cls.from_maps(world.occupied, world.walls, world.goal)

    @classmethod
    def from_maps(cls, occupied: np.ndarray, walls: np.ndarray, goal: tuple[int, int]) -> "NavPOMDP":
        """Tables for any occupancy map (the Task D expert replans on partial maps with this)."""
        n = occupied.shape[0]
        S = 4 * n * n
        xs, ys, ts = state_xyt(np.arange(S), n)
        valid = ~occupied[ys, xs]
        is_goal = valid & (xs == goal[0]) & (ys == goal[1])
        nxt, collision, reward = _dynamics(occupied[None], np.asarray(goal)[None], np.zeros(S, np.int64), np.arange(S))
        return cls(n=n, occ_all=occupied.copy(), occ_walls=walls.copy(), goal=tuple(goal), valid=valid,
                   is_goal=is_goal, next_state=nxt, collision=collision, reward=reward,
                   bits_all=_bits(occupied, xs, ys, ts), bits_walls=_bits(walls, xs, ys, ts))

    @property
    def n_states(self) -> int:
        return 4 * self.n * self.n

    def bits(self, variant: ObsVariant = "all") -> np.ndarray:
        if variant not in ("all", "walls"):
            raise ValueError(f"unknown observation variant {variant!r}")
        return self.bits_all if variant == "all" else self.bits_walls

    def obs(self, variant: ObsVariant = "all") -> np.ndarray:
        """(S,) observation index of every state."""
        return pack_bits(self.bits(variant))

    @cached_property
    def start_states(self) -> np.ndarray:
        """(S,) bool: valid, non-goal states (where an episode may start)."""
        return self.valid & ~self.is_goal

    @cached_property
    def goal_distance(self) -> np.ndarray:
        """(S,) int64: the fewest actions from each state to the goal (0 at the goal, -1 where
        it cannot be reached, e.g. invalid states): a breadth-first search backwards from the
        goal over the deterministic transitions, one vectorised frontier per distance."""
        S = self.n_states
        src = np.repeat(np.arange(S), STAY)           # stay never brings the goal closer
        dst = self.next_state[:, :STAY].ravel()
        order = np.argsort(dst, kind="stable")
        preds_of = src[order]                         # predecessors of s: preds_of[first[s]:first[s + 1]]
        first = np.searchsorted(dst[order], np.arange(S + 1))
        dist = np.full(S, -1, np.int64)
        frontier = np.flatnonzero(self.is_goal)
        dist[frontier] = 0
        d = 0
        while frontier.size:
            d += 1
            lo, cnt = first[frontier], first[frontier + 1] - first[frontier]
            idx = np.repeat(lo - np.cumsum(cnt) + cnt, cnt) + np.arange(cnt.sum())
            p = np.unique(preds_of[idx])
            frontier = p[dist[p] < 0]
            dist[frontier] = d
        return dist

    # --- model tensors for solvers and the independent regime --------------------------
    def transition_dense(self, dtype=np.float32) -> np.ndarray:
        """T[a, s, s'] (A, S, S), one-hot rows."""
        S = self.n_states
        T = np.zeros((N_ACTIONS, S, S), dtype=dtype)
        T[np.arange(N_ACTIONS)[:, None], np.arange(S)[None, :], self.next_state.T] = 1
        return T

    def transition_sparse(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """T as COO arrays (a, s, s', p), one entry per (s, a)."""
        S = self.n_states
        a, s = np.meshgrid(np.arange(N_ACTIONS), np.arange(S), indexing="ij")
        return a.ravel(), s.ravel(), self.next_state.T.ravel(), np.ones(S * N_ACTIONS)

    def observation_dense(self, variant: ObsVariant = "all", dtype=np.float32) -> np.ndarray:
        """Z[s', o] (S, 8): probability of observation o in state s' (action-independent)."""
        Z = np.zeros((self.n_states, N_OBS), dtype=dtype)
        Z[np.arange(self.n_states), self.obs(variant)] = 1
        return Z

    def reward_dense(self) -> np.ndarray:
        """R[s, a] (S, A)."""
        return self.reward.copy()
