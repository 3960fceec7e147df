"""Where a SARSOP row's (B1's) learned model promises more than the world gives.

    python scripts/learned_loops.py runs/B1__independent__s0 --worlds 0,3

For each test500 world (its subset belief, as the table's episodes start): the value of b0's
states under the learned MDP (the row's T and R, the goal terminal, as its solver sees them) and
under the true one; the learned rewards above 5 that do not enter the goal, and from each of them
the learned MDP's greedy path until it closes a loop. The solver plans on that model, so a loop
that collects a reward the world does not pay is what its robot drives.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

import dan.training.algorithms.sarsop as sarsop
from dan.eval.runs import load_policy, open_run
from dan.sim import GAMMA, NavPOMDP, probe_episode
from dan.training.policy import EpisodeContext, normalise_belief


def values(T: np.ndarray, R: np.ndarray, term: np.ndarray, tol: float = 1e-4,
           iters: int = 10_000) -> tuple[np.ndarray, np.ndarray]:
    """V (S,), Q (S, A) of the MDP (T, R), ``term`` absorbing with value 0 (value iteration to a
    change below ``tol``)."""
    A, S, _ = T.shape
    flat = T.reshape(A * S, S)
    V = np.zeros(S)
    for _ in range(iters):
        Q = R + GAMMA * (flat @ V).reshape(A, S).T
        new = Q.max(1)
        new[term] = 0.0
        done = np.abs(new - V).max() < tol
        V = new
        if done:
            break
    return V, Q


def learned_model(net, world, mask) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The dense T, R the row's solver is given for this world, and its goal states' marks (the
    solver makes them absorbing: :func:`sarsop.absorbing`)."""
    ctx = EpisodeContext(map=torch.from_numpy(world.occupied)[None], goal=torch.tensor([world.goal]),
                         init_belief=normalise_belief(torch.from_numpy(mask).view(1, 4, *world.occupied.shape)),
                         task="B")
    K, _, R, term = net.learned_pomdp(ctx)
    return sarsop.kernels_to_dense(K[0]), sarsop.reward_to_dense(R[0]), term[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a trained SARSOP row (B1)")
    ap.add_argument("--worlds", default="0", help="test500 worlds, comma-separated")
    a = ap.parse_args()
    info = open_run(a.run, "B")
    if info.spec.planner != "sarsop":
        raise SystemExit(f"learned_loops: error: {a.run} is a run of {info.spec.id}, not a SARSOP row")
    net = load_policy(info)
    for i in (int(w) for w in a.worlds.split(",")):
        ep = probe_episode("test500", i, "subset")
        world, mask = ep.world, ep.belief
        T, R, goal = learned_model(net, world, mask)
        p = NavPOMDP.from_world(world)
        Tt, Rt = p.transition_dense().astype(np.float64), p.reward_dense().copy()
        term = sarsop.absorbing(T, R, goal)
        sarsop.absorbing(Tt, Rt, goal)
        Vl, Ql = values(T, R, term)
        Vt, _ = values(Tt, Rt, term)
        starts = np.flatnonzero(mask.ravel())
        shape = (4, *world.occupied.shape)
        print(f"test500/{i} (goal {world.goal}): b0's {len(starts)} states worth {Vl[starts].mean():.1f} "
              f"in the learned model, {Vt[starts].mean():.1f} in the world")
        for s0, a0 in np.argwhere((R > 5) & (T[:, :, term].sum(-1).T < 0.5)):
            s, path, seen = int(s0), [], set()
            while s not in seen and len(path) < 30:
                seen.add(s)
                act = int(np.argmax(Ql[s]))
                th, y, x = np.unravel_index(s, shape)
                path.append(f"({th},{y},{x}) a{act} {R[s, act]:+.1f}")
                s = int(np.argmax(T[act, s]))
            end = "and round again" if s in seen else "..."
            th, y, x = np.unravel_index(int(s0), shape)
            print(f"  state (theta,y,x)=({th},{y},{x}), action {a0}: learned reward {R[s0, a0]:+.1f}, the world's "
                  f"{Rt[s0, a0]:+.1f}; learned value there {Vl[s0]:.1f}, the world's {Vt[s0]:.1f}; greedy: "
                  + " -> ".join(path) + f" {end}")


if __name__ == "__main__":
    main()
