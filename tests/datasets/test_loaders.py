"""Torch datasets: segment shapes, order and masks; independent tuples; workers; refusal of damage."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from dan.datasets import DatasetReader
from dan.datasets.loaders import IndependentTuples, TrajectorySegments, segments
from dan.errors import DanError
from dan.sim import FORWARD, N_ACTIONS, NavPOMDP


def _episode_lookup(root, split, task):
    """(env, traj) -> stored action sequence, read independently of the loaders."""
    ds = DatasetReader(root)
    ep = ds.episodes
    kind = {"A": "A", "B": "BC", "C": "BC", "D": "D"}[task]
    out = {}
    for r in np.flatnonzero((ep["split"] == split) & (ep["task"] == kind)):
        a = ds.read(split, int(ep["shard"][r]), f"{kind}/data/action")
        out[(int(ep["env"][r]), int(ep["traj"][r]))] = a[ep["offset"][r]:ep["offset"][r] + ep["length"][r]]
    return out


@pytest.mark.parametrize("task,L", [("B", 4), ("A", 3), ("D", 8)])
def test_segments_shapes_order_masks(sim_dataset, task, L):
    if task == "D":
        with pytest.raises(DanError, match="no images"):
            TrajectorySegments(sim_dataset, "train", task, segment_len=4)
        return
    ds = TrajectorySegments(sim_dataset, "train", task, batch_size=4, segment_len=L, seed=1)
    truth = _episode_lookup(sim_dataset, "train", task)
    seen = []
    for batch in ds:
        B, T = batch["mask"].shape
        assert T % L == 0 and T >= batch["length"].max() > T - L
        assert batch["init_belief"].shape == (B, 1444) and batch["map"].shape == (B, 19, 19)
        assert "segment_len" not in batch        # the BPTT length is the trainer's own setting, not data
        segs = list(segments(batch, L))
        assert len(segs) == T // L
        got = torch.cat([s["action"] for s in segs], 1)  # consecutive segments rebuild the trajectory
        for j in range(B):
            n = int(batch["length"][j])
            key = (int(batch["env"][j]), int(batch["traj"][j]))
            assert np.array_equal(got[j, :n].numpy(), truth[key])
            assert batch["mask"][j, :n].all() and not batch["mask"][j, n:].any()
            assert (got[j, n:] == 0).all()
            s0 = int(batch["state"][j, 0])
            assert batch["init_belief"][j, s0], "the initial belief contains the true start"
            seen.append(key)
        assert segs[0]["first"] and "init_belief" in segs[0]
        assert all(not s["first"] and "init_belief" not in s for s in segs[1:])
        assert all(s["action"].shape == (B, L) and s["mask"].shape == (B, L) for s in segs)
    assert sorted(seen) == sorted(truth), "every trajectory exactly once per epoch"


def test_segments_with_dataloader_workers(sim_dataset):
    ds = TrajectorySegments(sim_dataset, "train", "B", batch_size=2, segment_len=4)
    keys = []
    for batch in DataLoader(ds, batch_size=None, num_workers=2):
        keys += list(zip(batch["env"].tolist(), batch["traj"].tolist()))
    assert sorted(keys) == sorted(_episode_lookup(sim_dataset, "train", "B"))


def test_epochs_reshuffle(sim_dataset):
    ds = TrajectorySegments(sim_dataset, "train", "B", batch_size=6, seed=0, segment_len=4)
    order = lambda: [tuple(b["env"].tolist()) + tuple(b["traj"].tolist()) for b in ds]  # noqa: E731
    first = order()
    assert first == order()
    ds.set_epoch(1)
    assert order() != first


@pytest.mark.parametrize("kind", ["Z", "T", "R"])
def test_independent_tuples_are_consistent_with_the_model(sim_dataset, kind):
    ds = IndependentTuples(sim_dataset, kind, "train", batch_size=16)
    n = 0
    for b in ds:
        for j in range(len(b["state"])):
            p = NavPOMDP.from_maps(b["occupied"][j].numpy(), b["walls"][j].numpy(), tuple(b["goal"][j].tolist()))
            s = int(b["state"][j])
            if kind == "Z":
                assert np.array_equal(p.bits_all[s], b["bits_all"][j].numpy())
                assert np.array_equal(p.bits_walls[s], b["bits_walls"][j].numpy())
            elif kind == "T":
                assert p.next_state[s, int(b["action"][j])] == int(b["next_state"][j])
            else:
                assert np.isclose(p.reward[s, int(b["action"][j])], float(b["reward"][j]))
        n += len(b["state"])
    ep = DatasetReader(sim_dataset).episodes
    assert n == ep["length"][(ep["split"] == "train") & (ep["task"] == "BC")].sum()


@pytest.mark.parametrize("kind", ["T", "R"])
def test_all_action_labels_are_the_world_s_answers_and_hold_the_expert_s(sim_dataset, kind):
    key = "next_state_all" if kind == "T" else "reward_all"
    blocked = 0
    for b in IndependentTuples(sim_dataset, kind, "train", batch_size=64, all_actions=True):
        assert b[key].shape == (len(b["state"]), N_ACTIONS)
        for j in range(len(b["state"])):
            p = NavPOMDP.from_maps(b["occupied"][j].numpy(), b["walls"][j].numpy(), tuple(b["goal"][j].tolist()))
            s, a = int(b["state"][j]), int(b["action"][j])
            table = p.next_state if kind == "T" else p.reward
            assert np.allclose(b[key][j].numpy(), table[s])
            blocked += bool(p.collision[s, FORWARD])
        taken = b[key][torch.arange(len(b["state"])), b["action"]]
        assert torch.equal(taken, b["next_state"]) if kind == "T" else torch.allclose(taken, b["reward"])
    assert blocked > 0  # the expert does face walls: its forward there is never taken
    with pytest.raises(DanError, match="all_actions"):
        IndependentTuples(sim_dataset, "Z", all_actions=True)


def test_loaders_refuse_bad_input_and_damage(sim_dataset):
    with pytest.raises(DanError, match="unknown task"):
        TrajectorySegments(sim_dataset, "train", "E", segment_len=4)
    with pytest.raises(DanError, match="unknown split"):
        TrajectorySegments(sim_dataset, "nope", "B", segment_len=4)
    with pytest.raises(DanError, match="unknown tuple kind"):
        IndependentTuples(sim_dataset, "Q")
    with pytest.raises(DanError, match="no images"):
        IndependentTuples(sim_dataset, "vision")
    victim = [p for p in (sim_dataset / "shards/train/shard-00001.zarr/BC/data/state").rglob("*")
              if p.is_file() and p.name != "zarr.json"][0]
    raw = bytearray(victim.read_bytes())
    raw[-5] ^= 0x40
    victim.write_bytes(bytes(raw))
    with pytest.raises(DanError, match="corrupted"):
        list(TrajectorySegments(sim_dataset, "train", "B", batch_size=2, segment_len=4))


def test_independent_tuples_cover_every_step_once(sim_dataset):
    got = []
    for b in IndependentTuples(sim_dataset, "T", "train", batch_size=7, shards_in_memory=1):
        got += list(zip(b["state"].tolist(), b["action"].tolist(), b["next_state"].tolist()))
    ds = DatasetReader(sim_dataset)
    want = []
    for shard in ds.shards_of("train"):
        g = ds.shard("train", shard)
        want += list(zip(*(g[f"BC/data/{k}"][...].astype(int).tolist() for k in ("state", "action", "next_state"))))
    assert sorted(got) == sorted(want)


def test_length_bucketing_pads_less_and_keeps_every_trajectory(sim_dataset):
    def run(bucket):
        keys, padded = [], 0
        for b in TrajectorySegments(sim_dataset, "train", "B", batch_size=3, segment_len=1, bucket=bucket):
            keys += list(zip(b["env"].tolist(), b["traj"].tolist()))
            padded += int((~b["mask"]).sum())
        return sorted(keys), padded
    (k0, p0), (k1, p1) = run(False), run(True)
    assert k0 == k1 == sorted(_episode_lookup(sim_dataset, "train", "B"))
    assert p1 <= p0


def test_envs_limits_both_loaders_to_the_first_environments(sim_dataset):
    # sim_dataset: 3 train envs in shards of 2, so envs=1 drops a shard and envs=3 keeps all.
    for n in (1, 2, 3):
        ds = TrajectorySegments(sim_dataset, "train", "B", batch_size=3, envs=n, segment_len=4)
        keys = [k for b in ds for k in zip(b["env"].tolist(), b["traj"].tolist())]
        assert sorted(keys) == sorted(k for k in _episode_lookup(sim_dataset, "train", "B") if k[0] < n)
        assert len(ds.rows) == len(keys)
    reader = DatasetReader(sim_dataset)
    ep = reader.episodes
    rows = (ep["split"] == "train") & (ep["task"] == "BC")
    for n in (1, 2):
        got = sum(len(b["state"]) for b in IndependentTuples(sim_dataset, "T", "train", batch_size=5, envs=n))
        assert got == ep["length"][rows & (ep["env"] < n)].sum()
    with pytest.raises(DanError, match="has 3 environments, asked for 4"):
        TrajectorySegments(sim_dataset, "train", "B", envs=4, segment_len=4)


def test_group_envs_batches_hold_whole_environments(sim_dataset):
    """group_envs: every trajectory once per pass, each environment's trajectories in one batch,
    environments in a seeded shuffled order (another epoch, another order)."""
    def passes(epoch):
        ds = TrajectorySegments(sim_dataset, "train", "B", batch_size=2, seed=4, group_envs=True, segment_len=4)
        ds.set_epoch(epoch)
        return list(ds)
    batches = passes(0)
    seen = [(int(e), int(t)) for b in batches for e, t in zip(b["env"], b["traj"])]
    plain = [(int(e), int(t)) for b in TrajectorySegments(sim_dataset, "train", "B", batch_size=2, seed=4, segment_len=4)
             for e, t in zip(b["env"], b["traj"])]
    assert sorted(seen) == sorted(plain) and len(set(seen)) == len(seen)
    per_env = {e: sum(1 for x, _ in seen if x == e) for e, _ in seen}
    k = max(per_env.values())
    assert k > 1
    for b in batches[:-1]:                        # full batches: whole environments only
        envs = b["env"].tolist()
        assert all(envs.count(e) == per_env[e] for e in set(envs))
    order = lambda bs: [int(e) for b in bs for e in b["env"]]  # noqa: E731
    assert order(passes(0)) == order(batches) and order(passes(1)) != order(batches)
    with pytest.raises(DanError, match="exclusive"):
        TrajectorySegments(sim_dataset, "train", "B", bucket=True, group_envs=True, segment_len=4)


def test_without_images_each_shard_is_decoded_once_and_the_order_is_unchanged(sim_dataset, monkeypatch):
    """A stream without images (Task B) keeps its decoded shards across passes: the second pass
    reads nothing, and every pass yields exactly what the shards_in_memory-sized cache yields."""
    from dan.datasets import loaders
    reads = []
    real = DatasetReader.read
    monkeypatch.setattr(DatasetReader, "read", lambda self, *a, **k: reads.append(a) or real(self, *a, **k))

    def passes(keep: bool):
        ds = TrajectorySegments(sim_dataset, "train", "B", batch_size=3, seed=2, group_envs=True,
                                shards_in_memory=1, segment_len=4)
        ds.keep_decoded = keep
        out, counts = [], []
        for epoch in range(3):
            ds.set_epoch(epoch)
            n0 = len(reads)
            out.append([(b["env"].tolist(), b["traj"].tolist(), b["action"].tolist()) for b in ds])
            counts.append(len(reads) - n0)
        return out, counts

    kept, kept_reads = passes(True)
    plain, plain_reads = passes(False)
    assert kept == plain
    assert len(TrajectorySegments(sim_dataset, "train", "B", segment_len=4).shards) > 1, "the test needs several shards"
    assert kept_reads[0] > 0 and kept_reads[1:] == [0, 0]
    assert plain_reads[1] == plain_reads[0] > 0                   # one shard in memory: decoded each pass
    assert TrajectorySegments(sim_dataset, "train", "B", segment_len=4).keep_decoded
    # Bounded: beyond KEEP_DECODED_BYTES the oldest shards are evicted (the newest always stays).
    monkeypatch.setattr(loaders, "KEEP_DECODED_BYTES", 1)
    _, small_reads = passes(True)
    assert small_reads[1] == small_reads[0]
