"""C and C* (rows D5, D6): what the controller reads while trained alone, and that D5-D8 train."""

from __future__ import annotations

import pytest
import torch

from dan.datasets.loaders import TrajectorySegments, segments
from dan.training.checkpoint import load_checkpoint
from dan.training.config import TrainConfig
from dan.training.controllers import controller_phase, controller_values
from dan.training.dan import build
from dan.training.policy import EpisodeContext, observations, shift_actions
from dan.training.rundir import read_metrics
from dan.training.train import train


def _batch(data):
    return next(iter(TrajectorySegments(data, "train", "D", batch_size=6, segment_len=8, shuffle=False)))


def test_C_reads_the_planner_at_the_true_state_and_C_star_the_fixed_filter(toy_image_dataset):
    batch = _batch(toy_image_dataset)
    seg = next(segments(batch, 8))
    prev = shift_actions(batch["action"])[:, :seg["mask"].shape[1]]
    for arch, fully in (("D5", True), ("D6", False)):
        net = build(arch, seed=0)
        assert controller_phase(net) == ("C" if fully else "C*")
        with torch.no_grad():
            state = net.reset(EpisodeContext.from_batch(batch, "D"))
            values, _ = controller_values(net, state, seg, prev, fully)
            q = state.q[state.q_index].flatten(2)                           # (B, A, S) the row's own VI
            # The controller's output layer starts at zero: its values are its planner input.
            if fully:
                s = seg["state"]
                want = torch.stack([torch.stack([q[b, :, s[b, t]] for t in range(s.shape[1])]) for b in range(len(s))])
            else:
                want, _ = net.rollout(state, observations(seg, "D", "bits"), prev)  # the composed D6 (HF-bel, QMDP)
                assert not torch.allclose(want, torch.stack([q[b, :, seg["state"][b]].T for b in range(len(q))]))
            assert torch.allclose(values, want)
            net.models["controller"].out.bias.fill_(1.0)                        # now the LSTM adds its output
            shifted, _ = controller_values(net, state, seg, prev, fully)
            assert torch.allclose(shifted, want + 1.0)
    for arch in ("D7", "D8", "D9", "D10", "D4", "B4"):
        assert controller_phase(build(arch)) is None  # reused, inside DAN(...), SM, or none


def _cfg(data, out, arch, regime, vis, **kw):
    base = dict(arch=arch, regime=regime, data=data, out=out, max_epochs=3, epoch_batches=3, batch_size=5,
                ind_batch_size=32, progress=False, update="trajectory", vision_dir=vis, lr=3e-3)
    base.update(kw)
    return TrainConfig(**base)


def test_D5_D6_train_C_and_C_star_alone_and_D7_D8_reuse_them_frozen(toy_image_dataset, tmp_path):
    vis = tmp_path / "vision"
    for arch, phase in (("D5", "C"), ("D6", "C*")):
        train(_cfg(toy_image_dataset, tmp_path / f"{arch}__independent__s0", arch, "independent", vis))
        rows = read_metrics(tmp_path / f"{arch}__independent__s0")
        assert [r["stage"] for r in rows] == ["T"] * 3 + ["R"] * 3 + ["Z"] * 3 + [phase] * 3
        c = [float(r["train/loss"]) for r in rows if r["stage"] == phase]
        assert c[-1] < c[0], f"{arch} {phase}: imitation loss {c}"
    ck = {a: load_checkpoint(tmp_path / f"{a}__independent__s0" / "best.pt", arch=a)["model"] for a in ("D5", "D6")}
    ctrl = [k for k in ck["D5"] if k.startswith("models.controller.")]
    assert any(ck["D5"][k].abs().sum() > 0 for k in ctrl if k.endswith("out.weight")), "C was trained"
    assert not all(torch.equal(ck["D5"][k], ck["D6"][k]) for k in ctrl), "C and C* differ"
    for arch, src in (("D7", "D5"), ("D8", "D6")):
        out = tmp_path / f"{arch}__e2e__s0"          # D5's run is found beside it by default
        train(_cfg(toy_image_dataset, out, arch, "e2e", vis, max_epochs=1, epoch_batches=1))
        mine = load_checkpoint(out / "best.pt", arch=arch)["model"]
        assert all(torch.equal(mine[k], ck[src][k]) for k in ctrl), f"{arch} holds {src}'s controller, unchanged"
        import hashlib
        import json
        rec = json.loads((out / "config.json").read_text())
        src_dir = tmp_path / f"{src}__independent__s0"
        assert rec["reused"] == [{"part": "C", "row": src, "path": str(src_dir.resolve()),
                                  "best_sha256": hashlib.sha256((src_dir / "best.pt").read_bytes()).hexdigest()}]
        from dan.eval.runs import load_policy, open_run
        net = load_policy(open_run(out, task="D"))
        assert torch.equal(net.models["controller"].out.weight, ck[src]["models.controller.out.weight"])


def test_C_star_phase_interrupted_and_resumed_equals_uninterrupted(toy_image_dataset, tmp_path, monkeypatch):
    from dan.training.harness import Run
    vis = tmp_path / "vision"
    kw = dict(max_epochs=2, epoch_batches=1)
    train(_cfg(toy_image_dataset, tmp_path / "ref", "D6", "independent", vis, **kw))
    end_epoch, calls = Run.end_epoch, []

    def crash_after(self, *a, **k):  # T, R, Z two epochs each, then C*'s first: the checkpoint, then "dies"
        event = end_epoch(self, *a, **k)
        calls.append(1)
        if len(calls) == 7:
            raise KeyboardInterrupt
        return event

    monkeypatch.setattr(Run, "end_epoch", crash_after)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(toy_image_dataset, tmp_path / "cut", "D6", "independent", vis, **kw))
    monkeypatch.setattr(Run, "end_epoch", end_epoch)
    train(_cfg(toy_image_dataset, tmp_path / "cut", "D6", "independent", vis, resume=True, **kw))
    rows = [[{k: v for k, v in r.items() if k not in ("wall_s", "epoch_s", "cpu_s")} for r in read_metrics(tmp_path / d)]
            for d in ("ref", "cut")]
    assert rows[0] == rows[1] and [r["stage"] for r in rows[0]][-2:] == ["C*", "C*"]
    a, b = (load_checkpoint(tmp_path / d / "best.pt", arch="D6")["model"] for d in ("ref", "cut"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_rows_with_controllers_need_images(toy_noimg_dataset, tmp_path):
    from dan.errors import DanError
    for arch, regime in (("D5", "independent"), ("D6", "independent"), ("U-D", "e2e"), ("U-C", "e2e")):
        out = tmp_path / arch
        with pytest.raises(DanError, match=f"has no images .*{arch} .*needs them"):
            train(_cfg(toy_noimg_dataset, out, arch, regime, tmp_path / "vision"))
        assert not out.exists() and not (tmp_path / "vision").exists()
