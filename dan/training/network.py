"""The one interface of every network :func:`dan.training.dan.build` makes — a DAN
(:mod:`dan.training.dan`) or an unstructured baseline (:mod:`dan.training.baseline`) — so that
training and evaluation drive either without asking which it is.

A network is a :class:`~dan.training.policy.Policy` (``reset`` from an episode context, ``step``
on one observation, ``rollout`` over a segment: action values (B, [L,] 4)) that also says what
training needs: ``refresh`` (the parameter-dependent caches anew after an optimizer step, the
recurrent state kept), ``trajectory_values`` (a fused whole-batch path, or None), and which of
its models a step uses, trains or keeps frozen. Its state (:class:`NetState`) carries
everything between steps and cuts its graph or drops ended rows itself. What is shared —
the models as named parts, perception of states, bits and images — lives here once.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor, nn

from dan.errors import DanError
from dan.render.settings import CAMERA, CameraSpec
from dan.sim import task_spec
from dan.training.archs import ArchSpec
from dan.training.models import VisionCNN
from dan.training.policy import EpisodeContext, Stepwise, bit_heads

FEATURES = 16   # CNN-f / f-HF / f-LSTM feature size


class NetState(Protocol):
    """What a network's state offers its trainer (the fields are the network's own)."""

    def detach(self, recurrent_only: bool = False) -> "NetState": ...

    def head(self, k: int) -> "NetState": ...


@dataclass(frozen=True)
class Percept:
    kind: str                    # "state" | "bits" | "image"
    state: Tensor | None = None  # Task A
    filt: Tensor | None = None   # what Z reads: bit probabilities (.., 3) or CNN-f features (.., 16)
    ctrl: Tensor | None = None   # what control reads: all-obstacle bits (.., 3) or the "all" head's features
    flat: Tensor | None = None   # the unstructured baseline's observation input


@dataclass(frozen=True)
class Start:
    """A batch's episode start on the network's device: rows, and each distinct given map."""

    map: Tensor                  # (B, n, n) bool
    goal: Tensor                 # (B, 2) long
    init_belief: Tensor          # (B, 4, n, n)
    env_index: Tensor            # (B,) long: each row's distinct map
    map_u: Tensor                # (U, n, n)
    goal_u: Tensor               # (U, 2)


class Network(Stepwise, nn.Module, ABC):
    """A built network: named models (``models``; ``parts_of`` their spec letters) behind the
    policy interface. Subclasses say how a step runs; build one with ``dan.training.dan.build``."""

    # Whether an image row also runs on ground-truth bits (its curriculum's bits stages).
    reads_ground_truth_bits = True

    def __init__(self, spec: ArchSpec, models: dict[str, nn.Module], parts: dict[str, frozenset[str]]):
        nn.Module.__init__(self)
        self.spec = spec
        self.models = nn.ModuleDict(models)
        self.parts_of = dict(parts)
        self.heads = bit_heads(spec.task)
        self.filter_head = 0                                  # the task's filter variant comes first (bit_heads)
        self.ctrl_head = self.heads.index("all")

    @classmethod
    @abstractmethod
    def from_spec(cls, spec: ArchSpec, camera: CameraSpec | None = None) -> "Network":
        """The network of ``spec``, its models initialised from the current torch random state."""

    # --- the policy interface --------------------------------------------------------------------
    @abstractmethod
    def reset(self, ctx: EpisodeContext) -> NetState: ...

    @abstractmethod
    def refresh(self, state: NetState) -> NetState:
        """Recompute what depends on the parameters and the given maps only, keeping the
        recurrent part: after an optimizer step between BPTT segments."""

    @abstractmethod
    def step(self, state: NetState, obs: Tensor, prev_action: Tensor) -> tuple[Tensor, NetState]: ...

    def trajectory_values(self, state: NetState, obs: Tensor, prev_actions: Tensor, lengths: Tensor,
                          cut: int) -> Tensor | None:
        """Action values (B, T, A) of whole trajectories in one fused call, or None where this
        network has no such path (the caller rolls out segment by segment)."""
        return None

    def forward(self, state: NetState, obs_seq: Tensor, prev_actions: Tensor) -> tuple[Tensor, NetState]:
        return self.rollout(state, obs_seq, prev_actions)

    # --- what is trained ------------------------------------------------------------------------
    def used_modules(self, observation: str) -> tuple[str, ...]:
        """Names of the models a step on ``observation`` ("state", "bits", "image") runs."""
        m, out = self.models, []
        for name in m:
            if name == "vision":
                use = observation == "image"
            elif name == "z":
                use = observation == "bits" or (observation == "image" and "z_f" not in m)
            elif name == "z_f":
                use = observation == "image"
            elif name == "controller":
                use = observation == "bits" or "controller_f" not in m
            elif name == "controller_f":
                use = observation == "image"
            else:
                use = True
            if use:
                out.append(name)
        return tuple(out)

    def trainable_modules(self, observation: str) -> dict[str, nn.Module]:
        """The models inside ``DAN(...)`` that a step on ``observation`` trains."""
        return {k: self.models[k] for k in self.used_modules(observation) if self.parts_of[k] & self.spec.joint}

    def frozen_modules(self) -> dict[str, nn.Module]:
        return {k: m for k, m in self.models.items() if self.parts_of[k] & self.spec.frozen
                and not self.parts_of[k] & self.spec.joint}

    def models_of(self, part: str) -> list[str]:
        """Names of the models that belong to ``part`` (e.g. "C" -> controller, controller_f)."""
        return [name for name in self.models if part in self.parts_of[name]]

    def reused_models(self) -> set[str]:
        """The models that the spec copies from another row's run (never trained by this run)."""
        return {name for part, _ in self.spec.reused for name in self.models_of(part)}

    def load_pretrained_vision(self, cnn: VisionCNN) -> None:
        """Copy an independently trained CNN into this network: all of it for a CNN row;
        the conv layers only for CNN-f (its last FC layers stay randomly initialised)."""
        mine = self.models["vision"]
        if cnn.heads != mine.heads:
            raise DanError(f"pretrained vision has heads {cnn.heads}, {self.spec.id} needs {mine.heads}")
        if mine.out == cnn.out:
            mine.load_state_dict(cnn.state_dict())
        else:
            mine.conv.load_state_dict(cnn.conv.state_dict())

    def freeze_outside_joint(self) -> None:
        """Parts outside ``DAN(...)`` of an e2e row are frozen (``requires_grad=False``): the
        independent regime trains a module by switching it back on for itself."""
        if self.spec.joint:
            for name, mod in self.models.items():
                if not self.parts_of[name] & self.spec.joint:
                    mod.requires_grad_(False)

    @property
    def device(self) -> torch.device:
        p = next(self.parameters(), None)
        return p.device if p is not None else torch.device("cpu")

    # --- shared steps ----------------------------------------------------------------------------
    def _start(self, ctx: EpisodeContext) -> Start:
        """The context on this network's device, rows grouped by distinct map (their env id)."""
        s, dev = self.spec, self.device
        if ctx.task is not None and ctx.task != s.task:
            raise DanError(f"architecture {s.id} is for task {s.task}, not {ctx.task}")
        B, n = ctx.batch, ctx.map.shape[-1]
        map_, goal = ctx.map.to(dev).bool(), ctx.goal.to(dev).long()
        b0 = ctx.init_belief.to(dev).float().reshape(B, 4, n, n)
        ids = ctx.env_ids.to(dev).long() if ctx.env_ids is not None else torch.arange(B, device=dev)
        _, env_index = torch.unique(ids, return_inverse=True)
        U = int(env_index.max()) + 1
        first = torch.full((U,), B, device=dev, dtype=torch.long).scatter_reduce(
            0, env_index, torch.arange(B, device=dev), "amin")
        map_u, goal_u = map_[first], goal[first]
        if not (torch.equal(map_u[env_index], map_) and torch.equal(goal_u[env_index], goal)):
            raise DanError("rows with the same env id have different maps or goals")
        return Start(map_, goal, b0, env_index, map_u, goal_u)

    def _perceive(self, obs: Tensor, seq: bool) -> Percept:
        s, m, lead = self.spec, self.models, 2 if seq else 1
        if obs.dtype == torch.uint8 and obs.dim() == lead + 3:
            kind = "image"
        elif obs.dtype in (torch.int64, torch.int32, torch.int16) and obs.dim() == lead:
            kind = "state"
        else:
            kind = "bits"
        want = task_spec(s.task).observation
        if kind != want and not (kind == "bits" and want == "image" and self.reads_ground_truth_bits):
            raise DanError(f"architecture {s.id} (task {s.task}) observes {want}"
                           f"{' or ground-truth bits' if want == 'image' else ''}, got {kind} of shape {tuple(obs.shape)}")
        obs = obs.to(self.device)
        if kind == "state":
            return Percept(kind, state=obs.long())
        H = len(self.heads)
        if kind == "image":
            out = m["vision"](obs)                                         # (..., H, out)
            if s.vision == "cnn":
                out = out.sigmoid()
                if s.binarize is not None:
                    out = (out > s.binarize).to(out.dtype)
        else:
            out = obs.float()
            if out.dim() == lead + 1:
                out = out.unsqueeze(-2)
            if out.shape[-2:] != (H, 3):
                raise DanError(f"task {s.task} bits are (..., {H}, 3) {'[' + ', '.join(self.heads) + ']'}, "
                               f"got {tuple(obs.shape)}")
        flat = out[..., self.ctrl_head, :] if kind == "bits" else out.flatten(-2)
        return Percept(kind, filt=out[..., self.filter_head, :], ctrl=out[..., self.ctrl_head, :], flat=flat)


def vision_model(spec: ArchSpec, camera: CameraSpec | None) -> VisionCNN | None:
    """The row's vision module (first of its models, so its weights draw first), or None."""
    if spec.vision is None:
        return None
    heads = bit_heads(spec.task)
    return VisionCNN(heads, out=3 if spec.vision == "cnn" else FEATURES, image_shape=(camera or CAMERA).image_shape)


__all__ = ["Network", "NetState", "Percept", "Start", "FEATURES", "vision_model"]
