"""Closed-loop eval: the expert reproduces the dataset, stay and scripted policies are counted
exactly, results do not depend on workers or batching, bad input writes nothing."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from dan.datasets.reader import open_dataset
from dan.eval.evaluate import EvalConfig, evaluate, run_batch
from dan.eval.env import MazeVectorEnv
from dan.sim import GAMMA, MAX_STEPS, episode
from tests.eval.conftest import N_TEST, N_TRAJ


def _stored(root, task):
    """{(env, traj): index row} of the dataset's test500 episodes of ``task``."""
    r = open_dataset(root)
    ep = r.episodes
    rows = r.episode_rows("test500", task)
    return {(int(ep["env"][i]), int(ep["traj"][i])): {k: ep[k][i] for k in ep} for i in rows}


@pytest.mark.parametrize("task", ["A", "B", "D"])
def test_expert_reproduces_the_stored_episodes(gen_dataset, tmp_path, task):
    res = evaluate(EvalConfig(policy="expert", task=task, envs=N_TEST, episodes_per_env=N_TRAJ,
                              out=tmp_path / "ev", batch=3))
    stored = _stored(gen_dataset, task)
    assert len(res.rows) == len(stored) == N_TEST * N_TRAJ
    for row in res.rows:
        st = stored[(row["env"], row["episode"])]
        assert row["success"] and st["success"]
        assert row["steps"] == st["length"]
        assert row["collisions"] == st["n_collisions"] == 0
        assert row["discounted_return"] == pytest.approx(st["discounted_return"], abs=1e-9)
        assert row["unexpected_steps"] >= st["n_unexpected"]
    assert res.summary["success_rate"]["value"] == 1.0


def test_episode_source_reproduces_the_datasets_beliefs_and_starts(gen_dataset):
    r = open_dataset(gen_dataset)
    shard = r.shards_of("test500")[0]
    beliefs = r.read("test500", shard, "envs/init_belief")
    starts = r.read("test500", shard, "envs/start")
    env_index = r.read("test500", shard, "envs/env_index")
    vec = MazeVectorEnv(len(env_index) * N_TRAJ, split="test500", task="B")
    vec.reset(options={"index": np.repeat(env_index, N_TRAJ), "episode": np.tile(np.arange(N_TRAJ), len(env_index))})
    for row, ep in enumerate(vec.episodes):
        local, k = divmod(row, N_TRAJ)
        assert np.array_equal(ep.belief, beliefs[local, k]) and ep.start == starts[local, k]
    vec.close()


def test_stay_never_succeeds_and_earns_exactly_the_step_penalty(tmp_path):
    res = evaluate(EvalConfig(policy="stay", task="B", envs=6, episodes_per_env=2, out=tmp_path / "ev"))
    expected = -0.1 * sum(GAMMA ** t for t in range(MAX_STEPS))
    assert res.summary["success_rate"]["value"] == 0.0 and res.summary["mean_steps"]["value"] is None
    assert res.summary["collision_rate"]["value"] == 0.0
    for row in res.rows:
        assert (row["success"], row["steps"], row["collisions"]) == (False, MAX_STEPS, 0)
        assert row["discounted_return"] == pytest.approx(expected, abs=1e-9)
    with open(tmp_path / "ev" / "episodes.csv") as f:
        assert len(list(csv.DictReader(f))) == 12


class Scripted:
    """Cycles through a fixed action sequence (forward-heavy, so it collides)."""

    CYCLE = (0, 0, 0, 1, 0, 0, 2, 0, 3)

    def reset(self, ctx):
        return torch.zeros(len(ctx.env_ids), dtype=torch.long)

    def step(self, t, obs, prev_action):
        a = torch.tensor([self.CYCLE[int(i) % len(self.CYCLE)] for i in t])
        return torch.nn.functional.one_hot(a, 4).float(), t + 1


def test_scripted_policy_collisions_are_counted(tmp_path):
    cfg = EvalConfig(policy="stay", task="B", envs=5)
    pairs = [(i, k) for i in range(5) for k in range(2)]
    rows, _ = run_batch(cfg, pairs, policy=Scripted())
    for row in rows:
        ep = episode("test500", row["env"], row["episode"])
        p, s, coll, ret = ep.pomdp, ep.start, 0, 0.0
        for t in range(MAX_STEPS):               # the same script straight on the tables
            a = Scripted.CYCLE[t % len(Scripted.CYCLE)]
            coll += p.collision[s, a]
            ret += GAMMA ** t * p.reward[s, a]
            s = int(p.next_state[s, a])
            if p.is_goal[s]:
                break
        assert (row["collisions"], row["steps"]) == (coll, t + 1)
        assert row["discounted_return"] == pytest.approx(ret, abs=1e-9)
    assert sum(r["collisions"] for r in rows) > 0


def _csv(path):
    return (path / "episodes.csv").read_bytes()


def test_deterministic_and_independent_of_workers_and_batch(tmp_path):
    base = dict(policy="random", task="C", envs=4, episodes_per_env=2, seed=3)
    evaluate(EvalConfig(**base, out=tmp_path / "a", workers=1, batch=50))
    evaluate(EvalConfig(**base, out=tmp_path / "b", workers=1, batch=50))
    evaluate(EvalConfig(**base, out=tmp_path / "c", workers=2, batch=1))
    assert _csv(tmp_path / "a") == _csv(tmp_path / "b") == _csv(tmp_path / "c")
    evaluate(EvalConfig(**{**base, "seed": 4}, out=tmp_path / "d"))
    assert _csv(tmp_path / "d") != _csv(tmp_path / "a")


def test_video_is_written(tmp_path):
    """A VP9 WebM (what browsers, GitHub and notebooks play), one frame per state."""
    import cv2

    from dan.eval.video import video_codec
    evaluate(EvalConfig(policy="optimal", task="D", envs=2, video=1, out=tmp_path / "ev"))
    path = tmp_path / "ev" / "videos" / "env000_ep0.webm"
    assert video_codec(path) == "V_VP9"
    v = cv2.VideoCapture(str(path))
    ok, frame = v.read()
    rows = list(csv.DictReader(open(tmp_path / "ev" / "episodes.csv")))
    assert ok and frame.shape[1] > frame.shape[0] > 300
    assert int(v.get(cv2.CAP_PROP_FRAME_COUNT)) == int(rows[0]["steps"]) + 1
    assert sorted(p.name for p in (tmp_path / "ev" / "videos").iterdir()) == ["env000_ep0.png", "env000_ep0.webm"]


def test_a_failure_midway_leaves_no_output_only_the_finished_batches_to_resume(tmp_path, monkeypatch):
    import dan.eval.evaluate as ev

    real = ev.run_batch
    calls = []

    def failing(*a, **k):                      # the second batch fails (fault injection)
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("disk on fire")
        return real(*a, **k)

    monkeypatch.setattr(ev, "run_batch", failing)
    with pytest.raises(RuntimeError, match="disk on fire"):
        evaluate(EvalConfig(policy="stay", task="B", envs=4, batch=2, out=tmp_path / "a" / "b" / "ev"))
    assert [p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_dir()] == \
        ["a", "a/b", "a/b/.ev.partial"]                      # no output; the journal (test_journal.py)


def test_exact_belief_is_the_experts_belief_at_every_step_of_the_stored_test500_episodes(gen_dataset):
    """The videos' and `show run`'s "exact (true model)" belief, played along each stored Task B
    expert episode, is at every step the set the expert held when it acted: its search tree's
    node while the tree lasts, then its own set update (what `_task_bc_search` follows)."""
    from dan.eval.evaluate import ExactBelief
    from dan.expert import ExpertCache
    from dan.expert.trajectory import solve_search

    r = open_dataset(gen_dataset)
    ep_table = r.episodes
    tree_steps = steps = 0
    for shard in r.shards_of("test500"):
        env_index = r.read("test500", shard, "envs/env_index")
        states = r.read("test500", shard, "BC/data/state").astype(np.int64)
        actions = r.read("test500", shard, "BC/data/action").astype(np.int64)
        caches = {}
        for row in r.shard_rows("test500", shard, "BC"):
            i, k = int(env_index[ep_table["local"][row]]), int(ep_table["traj"][row])
            off, L = int(ep_table["offset"][row]), int(ep_table["length"][row])
            s, a = states[off:off + L], actions[off:off + L]
            ep = episode("test500", i, k)
            cache = caches.setdefault(i, ExpertCache(ep.world))
            m, p = cache.model, cache.pomdp
            tree = solve_search(cache, np.flatnonzero(ep.belief))[0].tree
            node = tree.root(int(s[0]))
            held = tree.members[node]
            exact = ExactBelief(p, ep.belief, ep.start)
            for t in range(L):
                want = np.bincount(held, minlength=p.n_states) / len(held)
                np.testing.assert_array_equal(exact.belief(), want, err_msg=f"env {i} episode {k} step {t}")
                steps += 1
                nxt = int(p.next_state[s[t], a[t]])
                if p.is_goal[nxt]:
                    break
                exact.step(int(a[t]), nxt)
                if node is not None and tree.action(node) == a[t]:
                    node = tree.child(node, int(a[t]), int(m.obs[nxt]))
                    held = tree.members[node]
                    tree_steps += 1
                else:
                    node, held = None, m.update(held, int(a[t]), int(m.obs[nxt]))
    assert steps > 100 and tree_steps > 8


def test_qmdp_reference_is_qmdp_on_the_exact_belief_and_the_true_model(tmp_path):
    """`eval --policy qmdp` equals QMDP written out here from its definition: the exact belief
    (the true model's set filter on the true bits) and the true MDP's Q, argmax of sum_s b(s) Q(s, a)
    at every step, run in the simulator's own tables; success, steps and return per episode."""
    from dan.eval.evaluate import ExactBelief
    from dan.expert.mdp import qmdp_policy_action, solve_mdp
    from dan.sim import NavPOMDP

    envs, per_env = 4, 3
    res = evaluate(EvalConfig(policy="qmdp", task="B", envs=envs, episodes_per_env=per_env, out=tmp_path / "ev"))
    got = {(r["env"], r["episode"]): r for r in res.rows}
    assert len(got) == envs * per_env
    for i in range(envs):
        for k in range(per_env):
            ep = episode("test500", i, k)
            p = NavPOMDP.from_world(ep.world)
            Q = solve_mdp(p).Q
            s, ret, exact = int(ep.start), 0.0, ExactBelief(p, ep.belief, ep.start)
            steps, success = 0, False
            while steps < MAX_STEPS:
                a = qmdp_policy_action(Q, exact.belief())
                ret += GAMMA ** steps * float(p.reward[s, a])
                s, steps = int(p.next_state[s, a]), steps + 1
                if p.is_goal[s]:
                    success = True
                    break
                exact.step(a, s)
            row = got[(i, k)]
            assert bool(row["success"]) == success, (i, k)
            assert row["steps"] == steps and row["discounted_return"] == pytest.approx(ret, abs=1e-9), (i, k)
    # Not vacuous: QMDP fails some of these episodes (it stays where only information would help).
    assert 0 < res.summary["success_rate"]["value"] < 1
