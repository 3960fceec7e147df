"""The unstructured CNN+LSTM baselines U-A … U-D behind the network interface
(:class:`~dan.training.network.Network`): no filter, planner or controller, one
:class:`~dan.training.models.UnstructuredNet` from the map, goal and initial belief (and, in
Task A, the state at every step) to action logits; C and D read the CNN-f's features.

Per episode batch (:meth:`UnstructuredBaseline.reset`) the map encoding is computed once per
row (it reads the row's initial belief) and kept in the state, except in Task A, whose encoding
takes the observed state as a channel at every step. A rollout is one LSTM call over the
segment and equals repeated steps (tested).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor, nn

from dan.errors import DanError
from dan.render.settings import CameraSpec
from dan.sim import task_spec
from dan.training.archs import ArchSpec
from dan.training.models import UnstructuredNet
from dan.training.network import FEATURES, Network, Percept, vision_model
from dan.training.policy import EpisodeContext, bit_heads


@dataclass(frozen=True)
class BaselineState:
    """Everything a baseline carries between steps, one row each."""

    lstm: tuple[Tensor, Tensor]        # (h, c), each (B, hidden)
    encoded: Tensor | None             # (B, F) the map encoding; None in Task A (encoded per step)
    map: Tensor                        # (B, n, n)
    goal: Tensor                       # (B, 2) long
    init_belief: Tensor                # (B, 4, n, n)
    last_action: Tensor                # (B,) long, -1 before the first action
    t: int = 0

    def detach(self, recurrent_only: bool = False) -> "BaselineState":
        """Cut the graph: the LSTM state (``recurrent_only``, what a BPTT segment hands to the
        next), else the map encoding too (then :meth:`UnstructuredBaseline.refresh` recomputes it)."""
        out = replace(self, lstm=(self.lstm[0].detach(), self.lstm[1].detach()))
        if recurrent_only or self.encoded is None:
            return out
        return replace(out, encoded=self.encoded.detach())

    def head(self, k: int) -> "BaselineState":
        """The first ``k`` rows (a trainer drops trajectories that have ended)."""
        if k == len(self.last_action):
            return self
        return replace(self, lstm=(self.lstm[0][:k], self.lstm[1][:k]),
                       encoded=None if self.encoded is None else self.encoded[:k], map=self.map[:k],
                       goal=self.goal[:k], init_belief=self.init_belief[:k], last_action=self.last_action[:k])


class UnstructuredBaseline(Network):
    """An unstructured row (``spec.unstructured``); build it with ``dan.training.dan.build``."""

    reads_ground_truth_bits = False     # its LSTM learns the features of the task's own input

    @classmethod
    def from_spec(cls, spec: ArchSpec, camera: CameraSpec | None = None) -> "UnstructuredBaseline":
        if spec.unstructured is None:
            raise DanError(f"{spec.id} is no unstructured baseline")
        models: dict[str, nn.Module] = {}
        parts: dict[str, frozenset[str]] = {}
        vision = vision_model(spec, camera)
        if vision is not None:
            models["vision"], parts["vision"] = vision, frozenset("V")
        u = spec.unstructured
        kind = {"state": "state", "bits": "bits", "image": "features"}[task_spec(spec.task).observation]
        models["unstructured"] = UnstructuredNet(kind, 3 if kind == "bits" else FEATURES * len(bit_heads(spec.task)),
                                                 u.n_conv, u.lstm, u.hidden)
        parts["unstructured"] = frozenset("U")
        return cls(spec, models, parts)

    def reset(self, ctx: EpisodeContext) -> BaselineState:
        st, dev = self._start(ctx), self.device
        B = ctx.batch
        state = BaselineState(self.models["unstructured"].initial_state(B, dev), None, st.map, st.goal,
                              st.init_belief, torch.full((B,), -1, device=dev, dtype=torch.long))
        return self.refresh(state)

    def refresh(self, state: BaselineState) -> BaselineState:
        """The map encoding anew from the parameters (none in Task A), the LSTM state kept."""
        if task_spec(self.spec.task).observation == "state":
            return state
        return replace(state, encoded=self.models["unstructured"].encode_map(state.map, state.goal, state.init_belief))

    def step(self, state: BaselineState, obs: Tensor, prev_action: Tensor) -> tuple[Tensor, BaselineState]:
        prev_action = prev_action.to(self.device).long()
        logits, state = self._run(state, self._perceive(obs, seq=False), prev_action.unsqueeze(1), seq=False)
        return logits.squeeze(1), state

    def rollout(self, state: BaselineState, obs_seq: Tensor, prev_actions: Tensor) -> tuple[Tensor, BaselineState]:
        """Action logits (B, L, 4) over a segment; equals L calls of :meth:`step`."""
        prev_actions = prev_actions.to(self.device).long()
        if bool((prev_actions[:, 1:] < 0).any()):
            raise DanError("prev_actions may be -1 (no action yet) only at the first step of a segment")
        return self._run(state, self._perceive(obs_seq, seq=True), prev_actions, seq=True)

    def _run(self, state: BaselineState, pc: Percept, prev: Tensor, seq: bool) -> tuple[Tensor, BaselineState]:
        net = self.models["unstructured"]
        if pc.kind == "state":
            st = pc.state if seq else pc.state.unsqueeze(1)               # (B, L)
            B, L = st.shape
            rep = lambda x: x.unsqueeze(1).expand(B, L, *x.shape[1:]).flatten(0, 1)  # noqa: E731
            feat = net.encode_map(rep(state.map), rep(state.goal), rep(state.init_belief), st.flatten()).view(B, L, -1)
            obs = None
        else:
            L = prev.shape[1]
            feat = state.encoded.unsqueeze(1).expand(-1, L, -1)
            obs = pc.flat if seq else pc.flat.unsqueeze(1)
        logits, lstm = net.rollout(feat, obs, prev, state.lstm)
        return logits, replace(state, lstm=lstm, last_action=prev[:, -1], t=state.t + prev.shape[1])


__all__ = ["UnstructuredBaseline", "BaselineState"]
