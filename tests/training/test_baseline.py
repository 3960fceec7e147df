"""The unstructured baseline behind the network interface: built for the U rows only, its state
cut and trimmed as a trainer needs, its map encoding recomputed by ``refresh``."""

from __future__ import annotations

import pytest
import torch

from dan.datasets.loaders import TrajectorySegments, segments
from dan.training.archs import ARCHS
from dan.training.baseline import UnstructuredBaseline
from dan.training.dan import DAN, build
from dan.training.network import Network
from dan.training.policy import EpisodeContext, observations, shift_actions


@pytest.fixture(scope="module")
def batch_b(toy_dataset):
    return next(iter(TrajectorySegments(toy_dataset, "train", "B", batch_size=3, shuffle=False, segment_len=4)))


def test_build_makes_a_baseline_for_the_unstructured_rows_and_a_dan_for_the_others():
    for aid in ("U-A", "U-B", "U-D", "B4", "A1", "D10"):
        net = build(aid, seed=0)
        assert isinstance(net, Network)
        want = UnstructuredBaseline if ARCHS[aid].unstructured is not None else DAN
        assert type(net) is want, (aid, type(net).__name__)
    # The same parameter names as ever (checkpoints of either kind load unchanged).
    assert all(k.startswith(("models.unstructured.", "models.vision.")) for k in build("U-D", seed=0).state_dict())


def test_the_baseline_state_is_cut_trimmed_and_refreshed_as_a_trainer_needs(batch_b):
    net = build("U-B", seed=0)
    ctx = EpisodeContext.from_batch(batch_b, "B")
    state = net.reset(ctx)
    seg = next(segments(batch_b, 4))
    prev = shift_actions(batch_b["action"])[:, :4]
    _, after = net.rollout(state, observations(seg, "B"), prev)
    assert after.encoded.requires_grad and after.lstm[0].requires_grad
    # recurrent_only: the LSTM state is cut, the map encoding keeps its graph (one update per batch).
    cut = after.detach(recurrent_only=True)
    assert not cut.lstm[0].requires_grad and cut.encoded.requires_grad
    assert not after.detach().encoded.requires_grad
    # head(k): every per-row tensor trimmed, so the next segment runs on the first k rows.
    two = after.head(2)
    assert two.encoded.shape[0] == two.lstm[0].shape[0] == two.map.shape[0] == two.last_action.shape[0] == 2
    values, _ = net.rollout(two, observations(seg, "B")[:2], prev[:2])
    assert values.shape == (2, 4, 4)
    # refresh after an optimizer step: the encoding from the new weights, the recurrent state kept.
    with torch.no_grad():
        for p in net.models["unstructured"].map_net.parameters():
            p.add_(0.05)
    fresh = net.refresh(after.detach())
    assert torch.equal(fresh.lstm[0], after.lstm[0]) and torch.equal(fresh.lstm[1], after.lstm[1])
    want = net.models["unstructured"].encode_map(after.map, after.goal, after.init_belief)
    assert torch.equal(fresh.encoded, want) and not torch.equal(fresh.encoded, after.encoded)
    # No fused whole-batch path: the trainer rolls out segment by segment.
    assert net.trajectory_values(state, observations(batch_b, "B"), shift_actions(batch_b["action"]),
                                 batch_b["length"], 4) is None
