"""The e2e regime: the loss falls for one row of each task, the curriculum moves through its
stages, both update schedules, Task D's weighting."""

from __future__ import annotations

import pytest
import torch

from dan.errors import DanError
from dan.training.config import TrainConfig
from dan.training.loop import imitation, update_step
from dan.training.rundir import read_metrics
from dan.training.train import denormals_flushed, train


def _cfg(data, out, arch, **kw):
    base = dict(arch=arch, regime="e2e", data=data, out=out, max_epochs=3, epoch_batches=3, batch_size=10,
                progress=False, update="trajectory", ind_batch_size=32)
    base.update(kw)
    return TrainConfig(**base)


def _by_stage(rows):
    out: dict[str, list] = {}
    for r in rows:
        out.setdefault(r["stage"], []).append(r)
    return out


def test_A_and_B_rows_loss_falls_and_B_moves_through_its_curriculum(toy_noimg_dataset, tmp_path):
    for arch, stages in (("A4", ["full"]), ("B4", ["observed", "certain", "subsets"])):
        s = train(_cfg(toy_noimg_dataset, tmp_path / arch, arch, max_epochs=4, lr=3e-3))
        rows = read_metrics(tmp_path / arch)
        assert list(_by_stage(rows)) == stages and [r["stage"] for r in rows] == sorted(
            [r["stage"] for r in rows], key=stages.index), "stages in order, each once"
        for st, rs in _by_stage(rows).items():
            first, last = float(rs[0]["train/loss"]), float(rs[-1]["train/loss"])
            assert last < first, f"{arch} {st}: train loss {first} -> {last}"
        assert s["epochs"] == 4 * len(stages) and s["last_stage"] == stages[-1]


def test_segment_schedule_updates_once_per_segment(toy_noimg_dataset, tmp_path):
    seg = train(_cfg(toy_noimg_dataset, tmp_path / "seg", "B4", max_epochs=1, epoch_batches=1, update="segment"))
    traj = train(_cfg(toy_noimg_dataset, tmp_path / "traj", "B4", max_epochs=1, epoch_batches=1, update="trajectory"))
    assert traj["updates"] == 3  # one per batch, one batch in each of the 3 stages
    assert seg["updates"] > 2 * traj["updates"]  # (the observed stage, no filter to segment, updates once a batch)


@pytest.mark.slow  # minutes on a 2-core CPU (vision on images)
def test_C_and_D_rows_pretrain_vision_once_and_train_all_three_stages(toy_image_dataset, tmp_path):
    vis = tmp_path / "vision"
    for arch in ("C5", "D10"):
        cfg = _cfg(toy_image_dataset, tmp_path / arch, arch, max_epochs=2, epoch_batches=2, batch_size=5,
                   vision_dir=vis / arch[0])
        train(cfg)
        rows = read_metrics(tmp_path / arch)
        assert list(_by_stage(rows)) == (["observed"] if arch == "C5" else []) + ["certain", "subsets", "vision"]
        assert (vis / arch[0] / "best.pt").is_file() and (vis / arch[0] / "complete").is_file()
    mtime = (vis / "D" / "best.pt").stat().st_mtime_ns
    train(_cfg(toy_image_dataset, tmp_path / "D9", "D9", max_epochs=1, epoch_batches=1, batch_size=5,
               vision_dir=vis / "D"))
    assert (vis / "D" / "best.pt").stat().st_mtime_ns == mtime, "the shared CNN is reused, not retrained"
    assert "reusing the pre-trained CNN" in (tmp_path / "D9" / "train.log").read_text()


def test_task_D_weights_unexpected_steps_ten_times():
    values = torch.zeros(1, 3, 4)
    seg = {"mask": torch.tensor([[True, True, False]]), "action": torch.tensor([[0, 1, 2]]),
           "unexpected": torch.tensor([[False, True, True]])}
    plain, n, _ = imitation(values, seg, None)
    weighted, n2, _ = imitation(values, seg, 10.0)
    ln4 = torch.log(torch.tensor(4.0))
    assert n == n2 == 2 and torch.isclose(plain, 2 * ln4) and torch.isclose(weighted, 11 * ln4)


def _full_rows_loss(net, batch, stage, task):
    """The reference: every row through every segment (no reordering, no dropped rows), the
    recurrent state detached between segments, the losses summed: the trajectory schedule's loss."""
    from dan.datasets.loaders import segments
    from dan.training.policy import EpisodeContext, observations, shift_actions
    ctx = EpisodeContext.from_batch(batch, task, certain=stage.belief == "true_state")
    prev = shift_actions(batch["action"])
    state, tot, steps = net.reset(ctx), 0.0, 0
    for seg in segments(batch, 4):
        if not seg["first"]:
            state = state.detach(recurrent_only=True)
        L = seg["mask"].shape[1]
        values, state = net.rollout(state, observations(seg, task, stage.observation), prev[:, seg["t0"]:seg["t0"] + L])
        s, n, _ = imitation(values, seg, None)
        tot, steps = tot + s, steps + int(n)
    return tot, steps


@pytest.mark.parametrize("arch", ["B4", "A4", "U-B"])
def test_dropping_ended_trajectories_changes_neither_loss_nor_gradient(toy_noimg_dataset, arch):
    """train_batch sorts rows longest first and computes only the trajectories still running:
    the same loss and the same gradient as every row through every segment."""
    from dan.datasets.loaders import TrajectorySegments
    from dan.training.dan import build
    from dan.training.e2e import stage_parameters, train_batch
    torch.manual_seed(0)
    net = build(arch, seed=0)
    stage = net.spec.curriculum[-1]
    params = stage_parameters(net, stage)
    ds = TrajectorySegments(toy_noimg_dataset, "train", net.spec.task, batch_size=12, seed=3, segment_len=4)
    batch = next(iter(ds))
    assert len(set(batch["length"].tolist())) > 2, "the test needs trajectories of different lengths"
    ref, n_ref = _full_rows_loss(net, batch, stage, net.spec.task)
    (ref / n_ref).backward()
    g_ref = [p.grad.clone() for p in params]
    opt = torch.optim.SGD(params, lr=0.0)      # lr 0: the step leaves the weights, the gradient is kept
    cfg = TrainConfig(arch=arch, update="trajectory", clip_norm=1e9)
    loss, steps, _, _, _ = train_batch(net, batch, stage, opt, params, cfg, net.spec.task, bptt=4)
    assert steps == n_ref and loss == pytest.approx(float(ref), rel=1e-5)
    for p, g in zip(params, g_ref):
        assert torch.allclose(p.grad, g, rtol=1e-4, atol=1e-6)


def test_validation_with_ended_rows_dropped_equals_whole_rollouts(toy_noimg_dataset):
    from dan.datasets.loaders import TrajectorySegments
    from dan.training.dan import build
    from dan.training.e2e import evaluate
    from dan.training.policy import EpisodeContext, observations, shift_actions
    net = build("B4", seed=0)
    stage = net.spec.curriculum[-1]
    batches = list(TrajectorySegments(toy_noimg_dataset, "val", "B", batch_size=7, shuffle=False, segment_len=4))
    tot = steps = 0
    with torch.no_grad():
        for b in batches:
            v, _ = net.rollout(net.reset(EpisodeContext.from_batch(b, "B")), observations(b, "B"),
                               shift_actions(b["action"]))
            s, n, _ = imitation(v, b, None)
            tot, steps = tot + float(s), steps + int(n)
    got = evaluate(net, batches, stage, TrainConfig(arch="B4"), "B", bptt=4)
    assert got["loss"] == pytest.approx(tot / steps, rel=1e-5)


def test_a_non_finite_gradient_skips_the_update_and_leaves_weights_and_optimizer_alone():
    p = torch.nn.Parameter(torch.ones(3))
    opt = torch.optim.RMSprop([p], lr=0.1, alpha=0.9)
    assert update_step(opt, [p], (p * 2.0).sum(), clip=1.0)       # a finite step is taken
    w, sq = p.detach().clone(), opt.state[p]["square_avg"].clone()
    assert not update_step(opt, [p], (p * float("inf")).sum(), clip=1.0)
    assert torch.equal(p.detach(), w) and torch.equal(opt.state[p]["square_avg"], sq) and p.grad is None
    assert not update_step(opt, [p], (p * float("nan")).sum(), clip=1.0)
    assert torch.equal(p.detach(), w)


def test_a_stage_whose_every_update_is_non_finite_stops_in_one_line(toy_noimg_dataset, tmp_path, monkeypatch):
    """A row whose loss is NaN everywhere (here: the reward model's output) cannot train; the run
    says so instead of burning 40 epochs of patience, and keeps its last checkpoint."""
    from dan.training.models.reward import RewardModel
    fwd = RewardModel.forward
    monkeypatch.setattr(RewardModel, "forward", lambda self, *a, **k: fwd(self, *a, **k) * float("nan"))
    with pytest.raises(DanError, match="every update had a non-finite gradient"):
        train(_cfg(toy_noimg_dataset, tmp_path / "A4", "A4", max_epochs=2, epoch_batches=2))


def test_training_flushes_denormals_and_restores_the_process_default():
    tiny = torch.tensor(1e-39)  # a float32 denormal
    with denormals_flushed(True):
        assert float(tiny * 1.0) == 0.0
    assert float(tiny * 1.0) > 0.0
    with denormals_flushed(False):
        assert float(tiny * 1.0) > 0.0


@pytest.mark.parametrize("arch,kernels", [("B4", "default"), ("B4", "torch"), ("A4", "default"),
                                          ("B4+LSTM", "default")])
def test_fast_filter_and_planner_give_the_reference_loss_and_gradients_in_a_training_batch(toy_noimg_dataset,
                                                                                           arch, kernels, monkeypatch):
    """One training batch (whole envs, several segments, trajectories ending at different steps)
    through the hand-written rollout and VI backward equals the same batch through the plain
    references (the step loop of the filter, autograd through every VI sweep): loss and every
    parameter's gradient. "B4+LSTM" is B4 with the LSTM controller inside DAN(...) (as D9, D10
    have it; Task D's loader needs images, which this dataset lacks). ``kernels``: "default" runs
    the fused C kernels where they load (``native``; B4's whole batch in one fused filter + QMDP
    call), "torch" the torch code they replace.

    Tolerance: the reference is run in float32 and in float64; the fast path, another float32
    computation of the same values in another order (and, with the C kernels, with whatever
    rounding the CPU's vector units give), must be as close to float64 as the float32 reference
    is (x8), plus a few float32 ulps of the largest element: a bound measured on this batch on
    every machine, not a constant fitted on one CPU."""
    from dan.datasets.loaders import TrajectorySegments
    from dan.training import algorithms as alg
    from dan.training.algorithms import native, planner
    from dan.training.archs import ArchSpec
    from dan.training.dan import DAN, build
    from dan.training.e2e import stage_parameters, train_batch

    spec = (ArchSpec(arch, "B", filter="hf", planner="vi", control="lstm", joint=frozenset("FPC"))
            if arch == "B4+LSTM" else arch)

    def run(reference: bool, dtype: torch.dtype = torch.float32):
        torch.manual_seed(0)
        net = build(spec)                          # its weights, then the perturbation, from one stream
        with torch.no_grad():                      # away from the uniform start: distinct actions, peaked kernels
            for p in net.parameters():
                p.add_(0.3 * torch.randn_like(p))
        net = net.to(dtype)
        stage = [st for st in net.spec.curriculum if st.observation != "image"][-1]
        params = stage_parameters(net, stage)
        batch = next(iter(TrajectorySegments(toy_noimg_dataset, "train", net.spec.task, batch_size=15,
                                             segment_len=4, seed=5, group_envs=True)))
        batch = {k: v.to(dtype) if torch.is_tensor(v) and v.is_floating_point() else v for k, v in batch.items()}
        assert len(set(batch["length"].tolist())) > 2 and int(batch["length"].max()) > 3 * 4
        with monkeypatch.context() as m:
            if dtype == torch.float64:             # the tensors the models make on the way (maps, beliefs) too
                torch.set_default_dtype(torch.float64)
                m.setattr(torch.Tensor, "float", lambda t: t.to(torch.float64))
            if kernels == "torch":
                m.setattr(native, "library", lambda: None)
            if reference:
                m.setattr(DAN, "trajectory_values", lambda *a, **k: None)   # segment by segment
                fast_rollout = alg.hf_rollout
                m.setattr(alg, "hf_rollout", lambda b0, K, Z, prev, first=False: fast_rollout(
                    b0, (lambda a: K[a]) if torch.is_tensor(K) and K.dim() == 5 else K, Z, prev, first))
                m.setattr(alg, "value_iteration", planner.value_iteration_reference)
            opt = torch.optim.SGD(params, lr=0.0)
            try:
                loss, steps, *_ = train_batch(net, batch, stage, opt, params, TrainConfig(arch="B4", clip_norm=1e9),
                                              net.spec.task, bptt=4)
            finally:
                if dtype == torch.float64:
                    torch.set_default_dtype(torch.float32)
        return torch.tensor(float(loss), dtype=torch.float64), steps, [p.grad.double() for p in params]

    def assert_within_float32_error(fast, ref32, ref64, what):
        err, own = (fast - ref64).abs().max(), (ref32 - ref64).abs().max()
        # x8: the fast VI backward sums every sweep's contribution to T's gradient in one reduction
        # (H sweeps x maps x cells) where the reference adds them sweep by sweep; on a sharp T (the
        # commanded-motion start) its float32 error there is up to ~5x the reference's.
        bound = 8 * own + 8 * torch.finfo(torch.float32).eps * ref64.abs().max()
        assert err <= bound, f"{what}: the fast path is {err:.3g} off float64, the float32 reference {own:.3g}"

    loss, steps, grads = run(False)
    ref_loss, ref_steps, ref_grads = run(True)
    exact_loss, exact_steps, exact_grads = run(True, torch.float64)
    assert steps == ref_steps == exact_steps
    assert_within_float32_error(loss, ref_loss, exact_loss, "loss")
    assert len(grads) > 2
    for i, (g, r, x) in enumerate(zip(grads, ref_grads, exact_grads)):
        assert_within_float32_error(g, r, x, f"gradient {i} {tuple(g.shape)}")


@pytest.mark.skipif(__import__("platform").libc_ver()[0] != "glibc", reason="glibc's mallopt only")
def test_the_trainer_keeps_freed_memory_with_glibc():
    from dan.training.train import keep_freed_memory
    assert keep_freed_memory() and keep_freed_memory()  # both settings accepted, and again


def test_the_fused_whole_batch_path_gives_the_segment_loop_s_loss_gradients_and_validation(toy_noimg_dataset,
                                                                                           monkeypatch):
    """B4's trajectory update in one fused filter + QMDP call (``DAN.trajectory_values``) equals
    the segment loop it replaces, in both curriculum stages (certain and uniform initial beliefs),
    and so does validation; a row without a fused path (an LSTM controller) says so (None)."""
    from dan.datasets.loaders import TrajectorySegments
    from dan.training.algorithms import native
    from dan.training.archs import ArchSpec
    from dan.training.dan import DAN, build
    from dan.training.e2e import evaluate, stage_parameters, train_batch
    from dan.training.policy import EpisodeContext, observations, shift_actions
    if native.library() is None:
        pytest.skip(f"native kernels unavailable: {native.reason()}")
    batch = next(iter(TrajectorySegments(toy_noimg_dataset, "train", "B", batch_size=15, segment_len=4, seed=5,
                                         group_envs=True)))
    val = list(TrajectorySegments(toy_noimg_dataset, "val", "B", batch_size=7, shuffle=False, segment_len=4))
    calls = []
    real = DAN.trajectory_values
    monkeypatch.setattr(DAN, "trajectory_values", lambda *a, **k: calls.append(1) or real(*a, **k))

    def run(fused: bool, stage_index: int):
        torch.manual_seed(0)
        net = build("B4")                          # its weights, then the perturbation, from one stream
        with torch.no_grad():
            for p in net.parameters():
                p.add_(0.3 * torch.randn_like(p))
        if not fused:
            net.trajectory_values = lambda *a, **k: None
        stage = net.spec.curriculum[stage_index]
        params = stage_parameters(net, stage)
        loss, steps, correct, *_ = train_batch(net, batch, stage, torch.optim.SGD(params, lr=0.0), params,
                                               TrainConfig(arch="B4", clip_norm=1e9), "B", bptt=4)
        return loss, steps, correct, [p.grad.clone() for p in params], evaluate(net, val, stage, TrainConfig(arch="B4"), "B", bptt=4)

    for stage_index in (1, 2):                                   # certain, subsets (stage 0 runs no filter)
        n0 = len(calls)
        loss, steps, correct, grads, v = run(True, stage_index)
        assert len(calls) == n0 + 1 + len(val), "the fused path ran for the batch and each validation batch"
        ref_loss, ref_steps, ref_correct, ref_grads, ref_v = run(False, stage_index)
        assert (steps, correct) == (ref_steps, ref_correct) and loss == pytest.approx(ref_loss, rel=1e-5)
        assert v["acc"] == ref_v["acc"] and v["loss"] == pytest.approx(ref_v["loss"], rel=1e-5)
        for g, r in zip(grads, ref_grads, strict=True):
            torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-5 * float(r.abs().max()))
    lstm = build(ArchSpec("B4+LSTM", "B", filter="hf", planner="vi", control="lstm", joint=frozenset("FPC")), seed=0)
    state = lstm.reset(EpisodeContext.from_batch(batch, "B"))
    assert lstm.trajectory_values(state, observations(batch, "B"), shift_actions(batch["action"]), batch["length"],
                                  4) is None


@pytest.mark.parametrize("arch", ["B4", "C5"])
def test_stage_certain_imitates_the_fully_observed_expert_from_the_same_starts(toy_noimg_dataset, arch):
    """Stage 1 (certain initial belief) reads the Task A expert's trajectories, with their bits,
    through the task's map; stage 2 reads the task's own (uncertain) expert. Both start every
    (env, trajectory) at the same state, and the two experts' actions differ somewhere."""
    import numpy as np

    from dan.datasets.loaders import TrajectorySegments
    from dan.training.archs import get_arch
    from dan.training.config import derived
    from dan.training.e2e import stage_data

    spec = get_arch(arch)
    certain, subsets = (next(st for st in spec.curriculum if st.name == n) for n in ("certain", "subsets"))
    assert certain.belief == "true_state" and certain.demos == "fully_observed" and subsets.demos == "task"
    cfg = _cfg(toy_noimg_dataset, None, arch, group_envs=False)
    d = derived(cfg, arch, spec.task)

    def by_key(ds):
        out = {}
        for b in ds:
            for j in range(len(b["length"])):
                L = int(b["length"][j])
                out[(int(b["env"][j]), int(b["traj"][j]))] = (b["state"][j, :L].numpy(), b["action"][j, :L].numpy(),
                                                              b["bits_all"][j, :L].numpy(), b["map"][j].numpy())
        return out

    stage1 = by_key(stage_data(cfg, d, spec.task, certain, "train"))
    stage2 = by_key(stage_data(cfg, d, spec.task, subsets, "train"))
    fully = by_key(TrajectorySegments(toy_noimg_dataset, "train", "A", batch_size=10, shuffle=False, segment_len=4))
    assert stage1.keys() == stage2.keys() == fully.keys() and len(stage1) >= 10
    differ = 0
    for key, (s, a, bits, map_) in stage1.items():
        fs, fa, fbits, _ = fully[key]
        np.testing.assert_array_equal(a, fa)
        np.testing.assert_array_equal(s, fs)
        np.testing.assert_array_equal(bits, fbits)
        assert s[0] == stage2[key][0][0], "same start"
        np.testing.assert_array_equal(map_, stage2[key][3])           # the task's map (B, C: the full map)
        differ += not np.array_equal(a, stage2[key][1])
    assert differ > 0, "the fully observed and the uncertain expert act differently on some start"


def test_a_stage_with_the_state_observed_trains_the_planner_alone_on_q_at_the_true_states(toy_noimg_dataset):
    """Stage belief "observed": the loss is the imitation NLL of the planner's Q read at each step's
    true state (no filter), and only the planner's models (T, R) get a gradient, not Z."""
    from dan.datasets.loaders import TrajectorySegments
    from dan.training import algorithms as alg
    from dan.training.archs import Stage, get_arch, spec_from_dict
    from dan.training.dan import build
    from dan.training.e2e import stage_parameters, train_batch
    from dan.training.policy import EpisodeContext

    spec = spec_from_dict({**get_arch("B4").to_dict(), "id": "B4o", "curriculum": [
        {"name": "observed", "belief": "observed", "observation": "bits", "demos": "fully_observed"},
        {"name": "subsets", "belief": "given", "observation": "bits"}]})
    stage = spec.curriculum[0]
    assert stage == Stage("observed", "observed", "bits", demos="fully_observed")
    batch = next(iter(TrajectorySegments(toy_noimg_dataset, "train", "B", batch_size=10, segment_len=4, kind="A",
                                         group_envs=True)))
    net = build(spec, seed=0)
    params = stage_parameters(net, stage)
    assert {id(p) for p in params} == {id(p) for k in ("transition", "reward") for p in net.models[k].parameters()}
    loss, steps, correct, updates, skipped = train_batch(net, batch, stage, torch.optim.SGD(params, lr=0.0), params,
                                                         TrainConfig(arch="B4", clip_norm=1e9), "B", bptt=4)
    with torch.no_grad():
        st = net.reset(EpisodeContext.from_batch(batch, "B"))
        v = alg.q_at_states(st.q, st.q_index, batch["state"])
        m = batch["mask"]
        want = torch.nn.functional.cross_entropy(v[m], batch["action"][m], reduction="sum")
    assert steps == int(m.sum()) and loss == pytest.approx(float(want), rel=1e-5)
    assert correct == int((v.argmax(-1)[m] == batch["action"][m]).sum()) and (updates, skipped) == (1, 0)
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in params)
    assert all(p.grad is None for p in net.models["z"].parameters())
