"""What a trained B row's models have learned, beside the true ones: one line per run.

- T: the probability each action's homogeneous kernel gives the successor the action commands
  (forward one cell, a quarter turn, stay; true model 1, uniform 1/36 = 0.028);
- Z: on test500 worlds, how often the learned observation model's most likely observation at a
  valid state is the state's true one (true model 1.0, chance ~0.125), and its mean P(true o | s);
- planner: how often argmax_a Q(s_t, a), the planner read at the TRUE state, is the fully observed
  expert's action on the first ``--envs`` val environments of ``--data`` (no filter involved).

    python benchmarks/dan_models.py --data data/dan1k RUN [RUN ...]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from dan.datasets.loaders import TrajectorySegments
from dan.eval.runs import load_policy, open_run
from dan.sim import NavPOMDP, episode
from dan.training import algorithms as alg
from dan.training.models.transition import COMMANDED
from dan.training.policy import EpisodeContext


def t_commanded(net) -> list[float]:
    p = net.models["transition"].egocentric().detach().flatten(1)
    return [float(p[a, COMMANDED[a]]) for a in range(p.shape[0])]


def z_quality(net, worlds: int) -> tuple[float, float]:
    hits, probs = [], []
    for i in range(worlds):
        p = NavPOMDP.from_world(episode("test500", i, 0).world)
        with torch.no_grad():
            P = net.models["z"].map_features(torch.as_tensor(p.occ_all)[None])[0].exp().reshape(-1, 8).numpy()
        o, v = p.obs("all"), p.valid
        hits.append(P[v].argmax(1) == o[v])
        probs.append(P[np.arange(len(o)), o][v])
    return float(np.concatenate(hits).mean()), float(np.concatenate(probs).mean())


def planner_at_true_state(net, data: str, envs: int) -> float:
    ok = n = 0
    for batch in TrajectorySegments(data, "val", "B", batch_size=100, shuffle=False, envs=envs, kind="A",
                                    images=False, group_envs=True, segment_len=4):
        with torch.no_grad():
            st = net.reset(EpisodeContext.from_batch(batch, "B"))
            v = alg.q_at_states(st.q, st.q_index, batch["state"].long())
        m = batch["mask"]
        ok += int(((v.argmax(-1) == batch["action"]) & m).sum())
        n += int(m.sum())
    return ok / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--data", required=True, help="the dataset the runs were trained on (its val split)")
    ap.add_argument("--envs", type=int, default=40, help="val environments for the planner's accuracy")
    ap.add_argument("--worlds", type=int, default=3, help="test500 worlds for Z's accuracy")
    a = ap.parse_args()
    torch.set_num_threads(1)
    for run in a.runs:
        net = load_policy(open_run(run))
        t = t_commanded(net)
        z_acc, z_p = z_quality(net, a.worlds)
        pl = planner_at_true_state(net, a.data, a.envs)
        print(f"{run}: T commanded successor (fwd, left, right, stay) {', '.join(f'{x:.3f}' for x in t)}; "
              f"Z argmax = true o {z_acc:.3f}, mean P(true o) {z_p:.3f}; planner at the true state {pl:.3f}")


if __name__ == "__main__":
    main()
