"""One DAN training batch on CPU: the naive form vs ours, for B4 and A4; vision CNN throughput.

A batch is 100 trajectories (20 real worlds x 5) of 9 segments x 4 steps, forward + backward +
an RMSProp step, with the models of ``dan.training.models`` and the algorithms of
``dan.training.algorithms``:

- B4 = DAN(F+P), task B: homogeneous transition (shared by filter and planner), reward CNN,
  bits observation model, HF + soft-max VI (H = 76) + QMDP read-out, imitation NLL.
- A4 = DAN(P), task A: heterogeneous transition CNN, reward CNN, soft-max VI-short (H = 25),
  the observed state's Q, imitation NLL.

naive: per segment, VI for every trajectory (100 maps, recomputed in each of the 9 segments),
map features per segment, the per-step ``hf_step`` loop, one backward + update per segment.
It uses our ``value_iteration`` (the hand-written backward), so the ratio measures the
structure and the filter, not the VI primitive; the primitive itself is compared on its own
line (``value_iteration_reference``, plain autograd through every sweep, vs ours, 20 maps).
ours: VI once per distinct map (20, not 100 x 9), map features once per map, the fused
``hf_rollout`` per segment, one backward + update per batch (the 9 segments' losses summed;
beliefs carried detached) — that changes when parameters update (per batch instead of per
segment): the training issue has to show it does not hurt validation loss. A middle row
"ours, per-segment update" keeps the naive update schedule (VI per segment, per distinct map).

The share of VI / filter / rest comes from timing each component alone at the same sizes
(forward + backward), interleaved with the totals in the same repetitions; rest = total - VI -
filter (clamped at 0; on a loaded machine the shares are approximate). Trajectories are random
walks on real maps (the compute does not depend on which actions are taken).

    python benchmarks/dan_step.py [--threads 1] [--reps 3] [--out results.json]

``--march native,x86-64-v3,x86-64-v2`` instead compares the builds of the fused C kernels
(``DANCTL_NATIVE_MARCH``, one cached build per target, all loaded in this process) with the
torch path they replace: each kernel forward + backward at training sizes (filter segment
B = 100, L = 4; filter + QMDP trajectories B = 100, T = 36; VI 20 maps, H = 76 homogeneous and
25 heterogeneous) and the whole B4 / A4 step through ``build(row)`` (B4 with the trainer's
``trajectory`` update: one fused call), every build and the torch path interleaved in each
repetition; ratios are torch / build.

    python benchmarks/dan_step.py --march native,x86-64-v3,x86-64-v2 [--reps 3] [--out builds.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time
from contextlib import contextmanager

import numpy as np
import torch
import torch.nn.functional as F

from dan.rng import make_rng
from dan.sim import NavPOMDP, sample_initial_belief
from dan.sim.kernels import terminal_map
from dan.training.algorithms import hf_rollout, hf_step, qmdp, value_iteration
from dan.training.algorithms.planner import value_iteration_reference
from dan.training.models.observation import ObservationModel
from dan.training.models.reward import RewardModel
from dan.training.models.transition import HeterogeneousTransition, HomogeneousTransition
from dan.training.models.vision import VisionCNN
from dan.worldgen import world_for

N_ENVS, PER_ENV, SEGMENTS, SEG_LEN = 20, 5, 9, 4
H_B4, H_A4 = 76, 25


def make_batch(seed: int = 0) -> dict:
    rng = make_rng([seed, 77])
    maps, goals, terms, b0, states, actions, bits, env = [], [], [], [], [], [], [], []
    L = SEGMENTS * SEG_LEN
    for e in range(N_ENVS):
        w = world_for("train", e)
        p = NavPOMDP.from_world(w)
        maps.append(w.occupied.astype(np.float32))
        goals.append(w.goal)
        terms.append(terminal_map(p))
        for _ in range(PER_ENV):
            mask, s = sample_initial_belief(rng, p)
            st, ac = [s], []
            for _ in range(L):
                a = int(rng.choice(4, p=[0.55, 0.2, 0.2, 0.05]))
                ac.append(a)
                st.append(int(p.next_state[s, a]) if not p.is_goal[s] else s)
                s = st[-1]
            b0.append((mask / mask.sum()).reshape(4, 19, 19))
            states.append(st[:L])
            actions.append(ac)
            bits.append(p.bits_all[st[:L]])
            env.append(e)
    t = torch.from_numpy
    actions = t(np.array(actions))
    return {"map": t(np.stack(maps)), "goal": t(np.array(goals)), "term": t(np.stack(terms)),
            "b0": t(np.stack(b0)).float(), "state": t(np.array(states)), "action": actions,
            "prev": torch.cat([torch.full((len(env), 1), -1), actions[:, :-1]], 1),
            "bits": t(np.stack(bits)).float(), "env": t(np.array(env))}


def _seg(x, k):
    return x[:, k * SEG_LEN:(k + 1) * SEG_LEN]


class B4:
    def __init__(self):
        self.T, self.R, self.Z = HomogeneousTransition(init_scale=0.1), RewardModel(), ObservationModel("bits")
        self.params = [*self.T.parameters(), *self.R.parameters(), *self.Z.parameters()]
        self.opt = torch.optim.RMSprop(self.params, lr=1e-3, alpha=0.9)

    def naive(self, d):
        e = d["env"]
        b = d["b0"]
        for k in range(SEGMENTS):
            K = self.T.kernels()
            Q = value_iteration(self.R(d["map"][e], d["goal"][e]), K, d["term"][e], H_B4, backup="softmax")
            M = self.Z.map_features(d["map"][e])
            loss = 0.0
            for t in range(SEG_LEN):
                a_prev = d["prev"][:, k * SEG_LEN + t]
                Z_t = self.Z.likelihood(M, d["bits"][:, k * SEG_LEN + t])
                b = hf_step(b, None if k == t == 0 else K[a_prev], Z_t)
                loss = loss + F.cross_entropy(qmdp(b, Q), d["action"][:, k * SEG_LEN + t])
            self.opt.zero_grad()
            loss.backward()
            self.opt.step()
            b = b.detach()

    def ours(self, d, per_segment: bool = False):
        e = d["env"]
        b = d["b0"]
        total = 0.0
        for k in range(SEGMENTS):
            if k == 0 or per_segment:
                K = self.T.kernels()
                Q = value_iteration(self.R(d["map"], d["goal"]), K, d["term"], H_B4, backup="softmax")[e]
                M = self.Z.map_features(d["map"])[e]
            Z = self.Z.likelihood(M, _seg(d["bits"], k))                       # (B, 4, 4, n, n)
            beliefs = hf_rollout(b, K, Z, _seg(d["prev"], k), first=k == 0)
            loss = F.cross_entropy(qmdp(beliefs, Q).reshape(-1, 4), _seg(d["action"], k).reshape(-1))
            if per_segment:
                self.opt.zero_grad()
                loss.backward()
                self.opt.step()
            else:
                total = total + loss
            b = beliefs[:, -1].detach()
        if not per_segment:
            self.opt.zero_grad()
            total.backward()
            self.opt.step()

    def vi_only(self, d, n_maps: int, reference: bool = False):
        idx = torch.arange(n_maps) % N_ENVS
        f = value_iteration_reference if reference else value_iteration
        Q = f(self.R(d["map"][idx], d["goal"][idx]), self.T.kernels(), d["term"][idx], H_B4, backup="softmax")
        (Q * torch.randn_like(Q)).sum().backward()

    def filter_only(self, d, reference: bool):
        K = self.T.kernels()
        Z = (torch.rand(len(d["env"]), SEGMENTS * SEG_LEN, 4, 19, 19) + 0.01).requires_grad_()
        b = d["b0"]
        out = 0.0
        for k in range(SEGMENTS):
            if reference:
                for t in range(SEG_LEN):
                    b = hf_step(b, None if k == t == 0 else K[d["prev"][:, k * SEG_LEN + t]], Z[:, k * SEG_LEN + t])
                    out = out + (b * b).sum()
                b = b.detach()
            else:
                beliefs = hf_rollout(b, K, _seg(Z, k), _seg(d["prev"], k), first=k == 0)
                out = out + (beliefs * beliefs).sum()
                b = beliefs[:, -1].detach()
        out.backward()


class A4:
    def __init__(self):
        self.T, self.R = HeterogeneousTransition(), RewardModel()
        self.params = [*self.T.parameters(), *self.R.parameters()]
        self.opt = torch.optim.RMSprop(self.params, lr=1e-3, alpha=0.9)

    @staticmethod
    def _q_at(Q, s):
        """Q (B, A, 4, n, n) at flat states s (B, L) -> (B, L, A)."""
        return Q.flatten(2).gather(2, s.unsqueeze(1).expand(-1, Q.shape[1], -1)).transpose(1, 2)

    def naive(self, d):
        e = d["env"]
        for k in range(SEGMENTS):
            Q = value_iteration(self.R(d["map"][e], d["goal"][e]), self.T(d["map"][e]), d["term"][e], H_A4,
                                backup="softmax")
            q = self._q_at(Q, _seg(d["state"], k))
            loss = F.cross_entropy(q.reshape(-1, 4), _seg(d["action"], k).reshape(-1))
            self.opt.zero_grad()
            loss.backward()
            self.opt.step()

    def ours(self, d, per_segment: bool = False):
        e = d["env"]
        total = 0.0
        for k in range(SEGMENTS):
            if k == 0 or per_segment:
                Q = value_iteration(self.R(d["map"], d["goal"]), self.T(d["map"]), d["term"], H_A4, backup="softmax")
            q = self._q_at(Q[e], _seg(d["state"], k))
            loss = F.cross_entropy(q.reshape(-1, 4), _seg(d["action"], k).reshape(-1))
            if per_segment:
                self.opt.zero_grad()
                loss.backward()
                self.opt.step()
            else:
                total = total + loss
        if not per_segment:
            self.opt.zero_grad()
            total.backward()
            self.opt.step()

    def vi_only(self, d, n_maps: int, reference: bool = False):
        idx = torch.arange(n_maps) % N_ENVS
        f = value_iteration_reference if reference else value_iteration
        Q = f(self.R(d["map"][idx], d["goal"][idx]), self.T(d["map"][idx]), d["term"][idx], H_A4, backup="softmax")
        (Q * torch.randn_like(Q)).sum().backward()


class Built:
    """The same batch through ``dan.training.build(row)``: DAN.reset (Q once per distinct map),
    9 x DAN.rollout, one update per batch — the composition training uses."""

    def __init__(self, row: str):
        from dan.training.dan import build
        self.net = build(row, seed=0)
        self.obs = "state" if row.startswith("A") else "bits"
        self.opt = torch.optim.RMSprop([p for p in self.net.parameters() if p.requires_grad], lr=1e-3, alpha=0.9)

    def _reset(self, d):
        from dan.training.policy import EpisodeContext
        ctx = EpisodeContext(map=d["map"][d["env"]].bool(), goal=d["goal"][d["env"]].long(), init_belief=d["b0"],
                             env_ids=d["env"])
        return self.net.reset(ctx)

    def trajectory(self, d):
        """The trainer's ``trajectory`` update: the whole batch in one fused call where the row
        has one (B4), else segment by segment (:meth:`ours`)."""
        obs = d["state"] if self.obs == "state" else d["bits"]
        values = self.net.trajectory_values(self._reset(d), obs, d["prev"], torch.full((len(d["env"]),), obs.shape[1]),
                                            SEG_LEN)
        if values is None:
            return self.ours(d)
        self.opt.zero_grad()
        F.cross_entropy(values.reshape(-1, 4), d["action"].reshape(-1)).backward()
        self.opt.step()

    def ours(self, d):
        state = self._reset(d)
        total = 0.0
        for k in range(SEGMENTS):
            obs = _seg(d["state"], k) if self.obs == "state" else _seg(d["bits"], k)
            values, state = self.net.rollout(state, obs, _seg(d["prev"], k))
            total = total + F.cross_entropy(values.reshape(-1, 4), _seg(d["action"], k).reshape(-1))
            state = state.detach(recurrent_only=True)
        self.opt.zero_grad()
        total.backward()
        self.opt.step()


def run_interleaved(jobs: dict, reps: int) -> dict:
    """Median seconds of each job, the jobs interleaved within every repetition (so a change in
    machine load hits all of them alike). Each job is called once untimed first."""
    for fn in jobs.values():
        fn()
    times = {k: [] for k in jobs}
    for _ in range(reps):
        for k, fn in jobs.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in times.items()}


@contextmanager
def _build(march: str | None):
    """The kernels' path within the block: the torch code (None) or the C build for ``march``."""
    from dan.training.algorithms import choice
    before = os.environ.get("DANCTL_NATIVE_MARCH")
    if march is not None:
        os.environ["DANCTL_NATIVE_MARCH"] = march
    try:
        with choice.forced("torch" if march is None else "c"):
            yield
    finally:
        if before is None:
            os.environ.pop("DANCTL_NATIVE_MARCH", None)
        else:
            os.environ["DANCTL_NATIVE_MARCH"] = before


def kernel_jobs(d: dict) -> dict:
    """Each fused kernel forward + backward at training sizes (the batch's maps and sizes)."""
    from dan.training.algorithms import hf_qmdp_trajectories
    g = torch.Generator().manual_seed(0)
    B, n, T = len(d["env"]), 19, SEGMENTS * SEG_LEN
    K = HomogeneousTransition(init_scale=0.1).kernels().detach().requires_grad_()
    Z = (torch.rand(B, SEG_LEN, 4, n, n, generator=g) + 0.01).requires_grad_()
    P = (torch.rand(8 * N_ENVS, 4, n, n, generator=g) + 0.01).requires_grad_()
    zidx = torch.randint(0, 8 * N_ENVS, (B, T), generator=g)
    R = RewardModel()(d["map"], d["goal"]).detach().requires_grad_()
    Q = torch.randn(N_ENVS, 4, 4, n, n, generator=g).requires_grad_()
    Kh = HeterogeneousTransition()(d["map"]).detach().requires_grad_()
    lengths = torch.full((B,), T)

    def hf():
        hf_rollout(d["b0"], K, Z, _seg(d["prev"], 1)).square().sum().backward()

    def hfq():
        hf_qmdp_trajectories(d["b0"], K, P, zidx, Q, d["env"], d["prev"], lengths, SEG_LEN).square().sum().backward()

    def vi_hom():
        value_iteration(R, K, d["term"], H_B4, backup="softmax").square().sum().backward()

    def vi_het():
        value_iteration(R, Kh, d["term"], H_A4, backup="softmax").square().sum().backward()
    return {"hf": hf, "hfq": hfq, "vi_hom": vi_hom, "vi_het": vi_het}


def compare_builds(args, marches: list[str]) -> None:
    from dan.training.algorithms import native
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    d = make_batch()
    for m in marches:
        with _build(m):
            if native.library() is None:
                raise SystemExit(f"the {m} build does not load: {native.reason()}")
    built = {row: Built(row) for row in ("B4", "A4")}
    work = kernel_jobs(d) | {"B4 step": lambda: built["B4"].trajectory(d), "A4 step": lambda: built["A4"].trajectory(d)}
    paths = [None, *marches]
    load_before = os.getloadavg()[0]

    def run(fn, m):
        def job():
            with _build(m):
                fn()
        return job
    t = run_interleaved({(k, m): run(fn, m) for k, fn in work.items() for m in paths}, args.reps)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    res = {"threads": args.threads, "reps": args.reps, "commit": commit, "load_before": load_before,
           "marches": marches, "ms": {}, "ratio_torch_over_build": {}}
    head = f"{'':10s} {'torch':>9s}" + "".join(f" {m:>20s}" for m in marches)
    print(f"ms per call (forward + backward) and torch / build; threads {args.threads}, median of {args.reps}")
    print(head)
    for k in work:
        res["ms"][k] = {m or "torch": 1e3 * t[(k, m)] for m in paths}
        res["ratio_torch_over_build"][k] = {m: t[(k, None)] / t[(k, m)] for m in marches}
        print(f"{k:10s} {1e3 * t[(k, None)]:9.1f}" + "".join(
            f" {1e3 * t[(k, m)]:11.1f} ({t[(k, None)] / t[(k, m)]:4.1f}x)" for m in marches))
    if "native" in marches:
        res["step_over_native"] = {f"{row} {m}": t[(row, m)] / t[(row, "native")]
                                   for row in ("B4 step", "A4 step") for m in marches if m != "native"}
        print("step time / native build: " + ", ".join(f"{k} {v:.2f}" for k, v in res["step_over_native"].items()))
    res["load_after"] = os.getloadavg()[0]
    print(f"1-min load average {res['load_before']:.1f} before, {res['load_after']:.1f} after")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--reps", type=int, default=3, help="timed repetitions (median)")
    ap.add_argument("--vision-batch", type=int, default=400)
    ap.add_argument("--out", type=str, default=None, help="write the figures as JSON here")
    ap.add_argument("--march", type=str, default=None,
                    help="comma-separated -march targets: compare these builds of the C kernels with torch instead")
    args = ap.parse_args()
    if args.march:
        return compare_builds(args, [m.strip() for m in args.march.split(",") if m.strip()])
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    d = make_batch()
    B = len(d["env"])
    res = {"threads": args.threads, "reps": args.reps, "load_before": os.getloadavg()[0], "batch_trajectories": B,
           "distinct_maps": N_ENVS, "segments": SEGMENTS, "segment_steps": SEG_LEN}

    def report(name, total, vi, filt):
        rest = max(total - vi - filt, 0.0)
        res[name] = {"ms_per_batch": 1e3 * total, "trajectories_per_s": B / total,
                     "share_vi": vi / total, "share_filter": filt / total, "share_rest": rest / total}
        print(f"{name:28s} {1e3 * total:9.0f} ms/batch {B / total:8.1f} traj/s   "
              f"VI {100 * vi / total:5.1f} %  filter {100 * filt / total:5.1f} %  rest {100 * rest / total:5.1f} %")

    b4, a4 = B4(), A4()
    t = run_interleaved({
        "b4_naive": lambda: b4.naive(d), "b4_seg": lambda: b4.ours(d, per_segment=True), "b4": lambda: b4.ours(d),
        "b4_vi100": lambda: b4.vi_only(d, B), "b4_vi20": lambda: b4.vi_only(d, N_ENVS),
        "b4_f_ref": lambda: b4.filter_only(d, True), "b4_f": lambda: b4.filter_only(d, False),
        "a4_naive": lambda: a4.naive(d), "a4_seg": lambda: a4.ours(d, per_segment=True), "a4": lambda: a4.ours(d),
        "a4_vi100": lambda: a4.vi_only(d, B), "a4_vi20": lambda: a4.vi_only(d, N_ENVS),
    }, args.reps)
    report("B4 naive", t["b4_naive"], SEGMENTS * t["b4_vi100"], t["b4_f_ref"])
    report("B4 ours, per-segment update", t["b4_seg"], SEGMENTS * t["b4_vi20"], t["b4_f"])
    report("B4 ours", t["b4"], t["b4_vi20"], t["b4_f"])
    report("A4 naive", t["a4_naive"], SEGMENTS * t["a4_vi100"], 0.0)
    report("A4 ours, per-segment update", t["a4_seg"], SEGMENTS * t["a4_vi20"], 0.0)
    report("A4 ours", t["a4"], t["a4_vi20"], 0.0)
    try:
        built = {row: Built(row) for row in ("B4", "A4")}
    except ImportError as e:                                  # before dan.training had its DAN
        print(f"(no dan.training.build: {e})")
    else:
        tb = run_interleaved({row: (lambda b=b: b.ours(d)) for row, b in built.items()}, args.reps)
        for row, sec in tb.items():
            res[f"{row} via build()"] = {"ms_per_batch": 1e3 * sec, "trajectories_per_s": B / sec}
            res[f"{row}_speedup_via_build"] = res[f"{row} naive"]["ms_per_batch"] / (1e3 * sec)
            print(f"{row + ' via build()':28s} {1e3 * sec:9.0f} ms/batch {B / sec:8.1f} traj/s   "
                  f"({res[f'{row}_speedup_via_build']:.1f}x the naive form)")
    for k in ("B4", "A4"):
        res[f"{k}_speedup"] = res[f"{k} naive"]["ms_per_batch"] / res[f"{k} ours"]["ms_per_batch"]
        res[f"{k}_speedup_per_segment_update"] = (res[f"{k} naive"]["ms_per_batch"]
                                                  / res[f"{k} ours, per-segment update"]["ms_per_batch"])
    # The VI primitive alone, 20 maps, forward + backward: plain autograd vs the hand-written backward.
    p = run_interleaved({"hom_ref": lambda: b4.vi_only(d, N_ENVS, True), "hom": lambda: b4.vi_only(d, N_ENVS),
                         "het_ref": lambda: a4.vi_only(d, N_ENVS, True), "het": lambda: a4.vi_only(d, N_ENVS)}, 1)
    res["vi_primitive_s"] = p
    print(f"VI fwd+bwd, 20 maps: hom H={H_B4} reference {p['hom_ref']:.2f} s, ours {p['hom']:.2f} s "
          f"({p['hom_ref'] / p['hom']:.1f}x); het H={H_A4} reference {p['het_ref']:.2f} s, ours {p['het']:.2f} s "
          f"({p['het_ref'] / p['het']:.1f}x)")

    cnn = VisionCNN(heads=("all",), out=3)
    imgs = torch.randint(0, 256, (args.vision_batch, 40, 80, 3), dtype=torch.uint8)
    target = torch.randint(0, 2, (args.vision_batch, 1, 3)).float()

    def vision():
        cnn.zero_grad()
        F.binary_cross_entropy_with_logits(cnn(imgs), target).backward()
    res["vision_images_per_s"] = args.vision_batch / run_interleaved({"v": vision}, args.reps)["v"]
    res["load_after"] = os.getloadavg()[0]
    print(f"B4: ours {res['B4_speedup']:.1f}x the naive form (per-segment updates: {res['B4_speedup_per_segment_update']:.1f}x); "
          f"A4: {res['A4_speedup']:.1f}x ({res['A4_speedup_per_segment_update']:.1f}x)")
    print(f"vision CNN 80x40 forward+backward: {res['vision_images_per_s']:.0f} images/s (batch {args.vision_batch})")
    print(f"threads {args.threads}; 1-min load average {res['load_before']:.1f} before, {res['load_after']:.1f} after")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
