"""Every one of the 33 specs builds and runs on real dataset tensors (batched segment == repeated
steps, state carried to the next segment) and one closed-loop step in the simulator; gradients
reach every trainable model of every e2e spec and none a frozen one; an arch file builds the same
network as the row it copies; Q is computed once per distinct map."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dan.datasets.loaders import TrajectorySegments, segments
from dan.errors import DanError
from dan.rng import make_rng
from dan.sim import NavBatch, NavPOMDP, sample_initial_belief, task_spec
from dan.training.archs import ARCHS, load_arch_file
from dan.training.dan import DAN, build
from dan.training.policy import EpisodeContext, normalise_belief, observations, shift_actions
from dan.worldgen import world_for

# B1/C1 otherwise solve for ~a minute per env; every other field is the row's. Under a trial budget
# the time bound is checked between trials (a trial runs whole: the plan stays the budget's).
TEST_SARSOP_SECONDS, TEST_SARSOP_TRIALS = 1.0, 1


def rows(*slow: str) -> list:
    """All 33 ids; ``slow`` ones marked slow. (The SARSOP rows run with TEST_SARSOP_SECONDS and
    TEST_SARSOP_TRIALS: the time bound cuts the solver's setup, so they are fast too.)"""
    return [pytest.param(a, marks=pytest.mark.slow) if a in slow else a for a in ARCHS]


def _id(a) -> str:
    return a if isinstance(a, str) else a.values[0]


def spec_of(aid: str):
    s = ARCHS[aid]
    return dataclasses.replace(s, sarsop_seconds=TEST_SARSOP_SECONDS, sarsop_trials=TEST_SARSOP_TRIALS) \
        if s.planner == "sarsop" else s


L = 4   # the BPTT segment length of these tests' batches


def _batches(root, size):
    out = {}
    for task in "ABCD":
        b = next(iter(TrajectorySegments(root, "train", task, batch_size=size, shuffle=False, segment_len=L)))
        out[task] = (b, list(segments(b, L)))
    return out


@pytest.fixture(scope="module")
def batches(toy_dataset):
    """task -> (first batch of 4 trajectories of 2 envs, its segments), read once."""
    return _batches(toy_dataset, 4)


@pytest.fixture(scope="module")
def small(toy_dataset):
    """task -> (the 2 trajectories of env 0: one distinct map, so one VI per reset)."""
    out = _batches(toy_dataset, 2)
    assert all(len(set(b["env"].tolist())) == 1 for b, _ in out.values())
    return out


def _two_segments(dan: DAN, batch, segs, kind=None, st=None):
    task = dan.spec.task
    ctx = EpisodeContext.from_batch(batch, task)
    prev = shift_actions(batch["action"])
    st = dan.reset(ctx) if st is None else st
    outs = []
    for i, seg in enumerate(segs[:2]):
        v, st = dan.rollout(st, observations(seg, task, kind), prev[:, i * L:(i + 1) * L])
        outs.append(v)
    return ctx, prev, outs, st


@pytest.mark.parametrize("aid", rows())
def test_every_spec_runs_a_batch_and_its_segments_equal_steps(aid, small):
    dan = build(spec_of(aid), seed=0)
    batch, segs = small[dan.spec.task]
    B = batch["action"].shape[0]
    with torch.no_grad():
        s0 = dan.reset(EpisodeContext.from_batch(batch, dan.spec.task))   # states are values: reused below
        ctx, prev, outs, st = _two_segments(dan, batch, segs, st=s0)
        assert all(v.shape == (B, L, 4) and torch.isfinite(v).all() for v in outs)
        # The same two segments, one step at a time.
        s = s0
        obs = torch.cat([observations(seg, dan.spec.task) for seg in segs[:2]], 1)
        steps = []
        for t in range(2 * L):
            v, s = dan.step(s, obs[:, t], prev[:, t])
            steps.append(v)
        assert torch.allclose(torch.stack(steps, 1), torch.cat(outs, 1), atol=1e-4, rtol=1e-4)
        assert s.t == st.t == 2 * L
        if getattr(st, "belief", None) is not None:   # the baselines carry no belief
            assert torch.allclose(s.belief, st.belief, atol=1e-5)
            assert torch.allclose(st.belief.flatten(1).sum(1), torch.ones(B), atol=1e-4)
        if st.lstm is not None:
            assert torch.allclose(s.lstm[0], st.lstm[0], atol=1e-5)


@pytest.mark.parametrize("aid", [a for a in rows() if "bits" in {st.observation for st in ARCHS[_id(a)].curriculum}
                                 and task_spec(ARCHS[_id(a)].task).observation == "image"])
def test_image_rows_also_run_their_ground_truth_bits_stages(aid, small):
    dan = build(spec_of(_id(aid)), seed=0)
    batch, segs = small[dan.spec.task]
    with torch.no_grad():
        _, _, outs, _ = _two_segments(dan, batch, segs, "bits")
    assert outs[0].shape == (2, L, 4) and torch.isfinite(outs[0]).all()


@pytest.fixture(scope="module")
def renderer():
    from dan.render import CameraRenderer
    with CameraRenderer() as r:
        yield r


def _observe(task: str, pomdp: NavPOMDP, s: int, renderer, world) -> torch.Tensor:
    kind = task_spec(task).observation
    if kind == "state":
        return torch.tensor([s])
    if kind == "bits":
        return torch.from_numpy(pomdp.bits_all[[s]].astype(np.float32))
    renderer.set_world(world)
    return torch.from_numpy(renderer.render(np.array([s])))


@pytest.mark.parametrize("aid", rows())
def test_every_spec_takes_closed_loop_steps_in_the_simulator(aid, renderer):
    dan = build(spec_of(aid), seed=0)
    task = dan.spec.task
    world = world_for("test500", 3)
    pomdp = NavPOMDP.from_world(world)
    mask, s = sample_initial_belief(make_rng([0, 3]), pomdp, kind="subset")
    map_ = world.walls if task_spec(task).map == "walls" else world.occupied
    ctx = EpisodeContext(map=torch.from_numpy(map_)[None], goal=torch.tensor([world.goal]),
                         init_belief=normalise_belief(torch.from_numpy(mask).view(1, 4, 19, 19)), task=task)
    sim = NavBatch([pomdp])
    with torch.no_grad():
        st = dan.reset(ctx)
        prev, taken = torch.tensor([-1]), []
        for _ in range(2):
            v, st = dan.step(st, _observe(task, pomdp, s, renderer, world), prev)
            assert v.shape == (1, 4) and torch.isfinite(v).all()
            a = int(v.argmax(1))
            s = int(sim.step(np.array([s]), np.array([a])).state[0])
            prev = torch.tensor([a])
            taken.append(a)
    assert st.t == 2 and int(st.last_action[0]) == taken[0]
    if dan.spec.planner == "sarsop":          # the row's limit bounds its whole solve (CPU s), setup included
        stats = st.sarsop[0].stats
        assert stats["time_limit"] == TEST_SARSOP_SECONDS and stats["max_trials"] == TEST_SARSOP_TRIALS, stats
        assert stats["trials"] <= TEST_SARSOP_TRIALS and stats["used_s"] <= TEST_SARSOP_SECONDS + 2.0, stats


E2E = [a for a, s in ARCHS.items() if s.e2e]


@pytest.mark.parametrize("aid", E2E)
def test_gradients_reach_every_trainable_model_and_no_frozen_one(aid, small):
    spec = ARCHS[aid]
    batch, segs = small[spec.task]
    for kind in sorted({st.observation for st in spec.curriculum}):
        dan = build(spec, seed=0)
        ctx = EpisodeContext.from_batch(batch, spec.task)
        seg = segs[0]
        v, _ = dan.rollout(dan.reset(ctx), observations(seg, spec.task, kind), shift_actions(seg["action"]))
        loss = F.cross_entropy(v.flatten(0, 1), seg["action"].flatten(), reduction="none")
        (loss * seg["mask"].flatten()).sum().backward()
        trainable = dan.trainable_modules(kind)
        assert trainable, f"{aid} trains nothing on {kind}"
        for name, mod in dan.models.items():
            grads = [p.grad for p in mod.parameters()]
            if name in trainable:
                assert all(g is not None for g in grads), f"{aid}/{kind}: a parameter of {name} got no gradient"
                assert sum(float(g.abs().sum()) for g in grads) > 0, f"{aid}/{kind}: {name}'s gradient is zero"
            else:
                assert all(g is None for g in grads), f"{aid}/{kind}: {name} is not trained here but got a gradient"
        for name in dan.frozen_modules():
            assert not any(p.requires_grad for p in dan.models[name].parameters())
        expected_frozen = {k for k in dan.models if dan.parts_of[k] <= spec.frozen}
        assert set(dan.frozen_modules()) == expected_frozen


def test_frozen_parts_follow_the_spec():
    assert set(build("D7").frozen_modules()) == {"vision", "controller"}
    assert set(build("C4").frozen_modules()) == {"vision"}
    assert build("C5").frozen_modules() == {} and build("B3").frozen_modules() == {}
    d11 = build("D11")
    assert set(d11.models) == {"vision", "z", "z_f", "transition", "reward", "controller", "controller_f"}
    assert set(d11.used_modules("image")) == {"vision", "z_f", "transition", "reward", "controller_f"}
    assert set(build("B1").models) == {"z", "transition", "reward"} and build("B1").parts_of["z"] == {"P"}
    assert build("A4").parts_of["transition"] == {"P"} and build("B4").parts_of["transition"] == {"F", "P"}


@pytest.mark.parametrize("aid", ["A4", "B4", "C6", "D10", "D3", "U-B"])
def test_an_arch_file_builds_the_same_network_as_its_row(aid, tmp_path, small):
    d = ARCHS[aid].to_dict()
    d["id"] = f"my-{aid}"
    p = tmp_path / "mine.json"
    p.write_text(json.dumps(d))
    mine, row = build(load_arch_file(p), seed=7), build(aid, seed=7)
    a, b = mine.state_dict(), row.state_dict()
    assert {k: v.shape for k, v in a.items()} == {k: v.shape for k, v in b.items()}
    assert all(torch.equal(a[k], b[k]) for k in a)
    batch, segs = small[row.spec.task]
    with torch.no_grad():
        va = _two_segments(mine, batch, segs)[2]
        vb = _two_segments(row, batch, segs)[2]
    assert all(torch.equal(x, y) for x, y in zip(va, vb))


def test_q_is_computed_once_per_distinct_map_and_equals_per_row(batches):
    dan = build("B4", seed=0)
    batch, _ = batches["B"]
    ctx = EpisodeContext.from_batch(batch, "B")
    assert len(set(ctx.env_ids.tolist())) < ctx.batch       # the toy batch has 2 trajectories per env
    with torch.no_grad():
        st = dan.reset(ctx)
        alone = dan.reset(dataclasses.replace(ctx, env_ids=None))
    assert st.q.shape[0] == len(set(ctx.env_ids.tolist())) and alone.q.shape[0] == ctx.batch
    assert torch.allclose(st.q[st.q_index], alone.q[alone.q_index], atol=1e-5)
    bad = dataclasses.replace(ctx, env_ids=torch.zeros(ctx.batch, dtype=torch.long))
    with pytest.raises(DanError, match="same env id"):
        dan.reset(bad)


def test_task_a_has_no_recurrent_filter_and_reads_q_at_the_state(batches):
    dan = build("A4", seed=0)
    batch, segs = batches["A"]
    with torch.no_grad():
        st = dan.reset(EpisodeContext.from_batch(batch, "A"))
        v, st2 = dan.step(st, segs[0]["state"][:, 0], torch.full((4,), -1))
    assert st.belief is None and st2.belief is None and st.lstm is None
    s0 = segs[0]["state"][:, 0]
    assert torch.allclose(v, st.q[st.q_index].flatten(2)[torch.arange(4), :, s0])


def test_refresh_recomputes_caches_and_keeps_the_recurrent_state(batches):
    dan = build("B4", seed=0)
    batch, segs = batches["B"]
    ctx = EpisodeContext.from_batch(batch, "B")
    with torch.no_grad():
        st = dan.reset(ctx)
        _, st = dan.rollout(st, observations(segs[0], "B"), shift_actions(segs[0]["action"]))
        dan.models["reward"].net[2].bias.add_(1.0)
        new = dan.refresh(st.detach())
    assert not torch.allclose(new.q, st.q) and torch.equal(new.belief, st.belief) and new.t == st.t
    assert torch.allclose(new.q, dan.reset(ctx).q)


def test_vi_repl_writes_the_seen_obstacle_and_replans(batches):
    dan = build("D1", seed=0)
    batch, _ = batches["D"]
    ctx = EpisodeContext.from_batch(batch, "D", certain=True)
    with torch.no_grad():
        st = dan.reset(ctx)
        bits = torch.zeros(4, 2, 3)
        bits[:, 1, 1] = 1.0                          # the all-obstacles head sees its front cell blocked
        v, st2 = dan.step(st, bits, torch.full((4,), -1))
    from dan.training.algorithms import obstacle_cell
    cell = obstacle_cell(st2.belief)
    for b in range(4):
        x, y = int(cell[b, 0]), int(cell[b, 1])
        if 0 <= x < 19 and 0 <= y < 19 and not st.map[b, y, x]:
            assert st2.map[b, y, x] and int(st2.q_index[b]) >= st.q.shape[0]
            assert not torch.allclose(st2.q[st2.q_index[b]], st.q[st.q_index[b]])
    assert st2.q.shape[0] > st.q.shape[0]


def test_sm_control_acts_through_one_hot_values(batches):
    dan = build("D3", seed=0)
    batch, segs = batches["D"]
    with torch.no_grad():
        v, _ = dan.rollout(dan.reset(EpisodeContext.from_batch(batch, "D")), observations(segs[0], "D", "bits"),
                           shift_actions(segs[0]["action"]))
    assert torch.equal(v.sum(-1), torch.ones(v.shape[:2])) and set(v.unique().tolist()) <= {0.0, 1.0}


def test_wrong_observations_are_refused_in_one_line(batches):
    dan = build("B4", seed=0)
    batch, _ = batches["B"]
    st = dan.reset(EpisodeContext.from_batch(batch, "B"))
    with pytest.raises(DanError, match="observes bits"):
        dan.step(st, torch.zeros(4, 40, 80, 3, dtype=torch.uint8), torch.full((4,), -1))
    with pytest.raises(DanError, match="is for task B"):
        dan.reset(EpisodeContext.from_batch(batch, "C"))
    d = build("D10", seed=0)
    st = d.reset(EpisodeContext.from_batch(batches["D"][0], "D"))
    with pytest.raises(DanError, match=r"\(\.\.\., 2, 3\)"):
        d.step(st, torch.zeros(4, 3), torch.full((4,), -1))


def test_pretrained_vision_loads_whole_or_trunk_only():
    from dan.training.models import VisionCNN
    torch.manual_seed(0)
    cnn = VisionCNN(("walls", "all"))
    d10, d11 = build("D10", seed=1), build("D11", seed=1)
    d10.load_pretrained_vision(cnn)
    assert all(torch.equal(a, b) for a, b in zip(d10.models["vision"].parameters(), cnn.parameters()))
    fc_before = d11.models["vision"].fc["all"].weight.clone()
    d11.load_pretrained_vision(cnn)
    assert all(torch.equal(a, b) for a, b in zip(d11.models["vision"].conv.parameters(), cnn.conv.parameters()))
    assert torch.equal(d11.models["vision"].fc["all"].weight, fc_before)
    with pytest.raises(DanError, match="heads"):
        build("C5").load_pretrained_vision(cnn)


def test_build_seeds_its_own_weights_and_leaves_the_callers_random_state():
    """``build(spec, seed)`` draws the initial weights from its own stream: the same weights for
    the same seed, and the global torch random state as the caller left it."""
    torch.manual_seed(123)
    before = torch.get_rng_state()
    a = build("B4", seed=5)
    assert torch.equal(torch.get_rng_state(), before)
    b = build("B4", seed=5)
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
