"""The one thin module that composes learned models (``dan.training.models``) with the fixed
algorithms (``dan.training.algorithms``) into a DAN, and :func:`build`, the only reader of an
:class:`~dan.training.archs.ArchSpec`: a DAN for a structured row, an
:class:`~dan.training.baseline.UnstructuredBaseline` for U-A … U-D, both behind one interface
(:class:`~dan.training.network.Network`).

A built DAN is a :class:`~dan.training.policy.Policy`. Per episode batch (:meth:`DAN.reset`):
the map-only tensors — Z's map features, heterogeneous T kernels, R and Q — are computed once
per *distinct* map (rows sharing ``env_ids`` share them: the 5 trajectories of an env) and kept
in the state; nothing is recomputed per segment. Per step (:meth:`DAN.step`): perception
(vision or given bits) -> filter (predict with the kernel of the action taken, correct with Z)
-> read-out (HF-ml one-hot, or the belief) -> planner values (QMDP over the cached Q; Task A
reads Q at the observed state, no filter) -> control (SM, LSTM, or none). :meth:`DAN.rollout`
does the same over a segment with the time axis batched (vision on all images at once, the
filter's fused rollout, one LSTM call) and equals repeated steps (tested). VI-repl and SARSOP
change their planner state as they act, so their rollout steps.

Which modules exist, what they read and what is trained follows from the spec's fields only.
Parts outside ``DAN(...)`` of an e2e row are frozen by :func:`build` (``requires_grad=False``):
the independent regime trains a module by switching it back on for itself.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor, nn

from dan.errors import DanError
from dan.render.settings import CameraSpec
from dan.sim import N_ACTIONS, task_spec
from dan.training import algorithms as alg
from dan.training.archs import ArchSpec, get_arch
from dan.training.baseline import UnstructuredBaseline
from dan.training.models import (HeterogeneousTransition, HomogeneousTransition, LSTMController, ObservationModel,
                                 RewardModel)
from dan.training.models._grid import goal_channel
from dan.training.network import FEATURES, Network, Percept, vision_model
from dan.training.policy import EpisodeContext, Stepwise


@dataclass(frozen=True)
class DANState:
    """Everything a DAN carries between steps (nothing is hidden in the module)."""

    belief: Tensor | None              # (B, 4, n, n); None in Task A
    lstm: tuple[Tensor, Tensor] | None  # (h, c), each (B, hidden)
    q: Tensor | None                   # (U, A, 4, n, n) cached Q, one per distinct map
    q_index: Tensor                    # (B,) long: each row's Q in ``q``
    env_index: Tensor                  # (B,) long: each row's distinct given map (index into ``features``)
    features: dict[str, Tensor]        # map tensors: "z"/"z_f" Z map features, "kernels"/"kernels_f" T, "map_u"
    map: Tensor                        # (B, n, n) the map the robot holds now (VI-repl writes obstacles into it)
    goal: Tensor                       # (B, 2) long
    init_belief: Tensor                # (B, 4, n, n)
    last_action: Tensor                # (B,) long, -1 before the first action
    t: int = 0
    sarsop: tuple | None = None        # B1/C1: one solved policy per row (numpy, not differentiable)

    def detach(self, recurrent_only: bool = False) -> "DANState":
        """Cut the graph. ``recurrent_only``: only what a BPTT segment hands to the next (belief,
        LSTM state), keeping Q and the map features attached for one update per batch; otherwise
        every tensor (then :meth:`DAN.refresh` recomputes the caches after an optimizer step)."""
        det = lambda x: None if x is None else x.detach()  # noqa: E731
        out = replace(self, belief=det(self.belief),
                      lstm=None if self.lstm is None else (self.lstm[0].detach(), self.lstm[1].detach()))
        if recurrent_only:
            return out
        return replace(out, q=det(self.q), features={k: v.detach() for k, v in self.features.items()})

    def head(self, k: int) -> "DANState":
        """The first ``k`` rows (a trainer drops trajectories that have ended, rows sorted by length
        descending). Map tensors stay whole: rows point into them by ``env_index``/``q_index``."""
        if k == len(self.env_index):
            return self
        row = lambda x: None if x is None else x[:k]  # noqa: E731
        return replace(self, belief=row(self.belief), lstm=None if self.lstm is None else (self.lstm[0][:k], self.lstm[1][:k]),
                       q_index=self.q_index[:k], env_index=self.env_index[:k], map=self.map[:k],
                       goal=self.goal[:k], init_belief=self.init_belief[:k], last_action=self.last_action[:k],
                       sarsop=None if self.sarsop is None else self.sarsop[:k])


class DAN(Network):
    """A composed network; build it with :func:`build`."""

    def __init__(self, spec: ArchSpec, models: dict[str, nn.Module], parts: dict[str, frozenset[str]]):
        super().__init__(spec, models, parts)
        self.horizon = None if spec.horizon == "converge" else spec.horizon

    @classmethod
    def from_spec(cls, spec: ArchSpec, camera: CameraSpec | None = None) -> "DAN":
        if spec.unstructured is not None:
            raise DanError(f"{spec.id} is an unstructured baseline, not a DAN")
        models: dict[str, nn.Module] = {}
        parts: dict[str, frozenset[str]] = {}

        def add(name: str, module: nn.Module, part: str) -> None:
            models[name], parts[name] = module, frozenset(part)

        vision = vision_model(spec, camera)
        if vision is not None:
            add("vision", vision, "V")
        _add_structured(spec, add, {st.observation for st in spec.curriculum})
        return cls(spec, models, parts)

    # --- episode start ---------------------------------------------------------------------------
    def reset(self, ctx: EpisodeContext) -> DANState:
        state = self._initial(ctx)
        if self.spec.planner == "sarsop":
            state = replace(state, sarsop=self._solve_sarsop(state))
        return state

    def _initial(self, ctx: EpisodeContext) -> DANState:
        """The episode batch's state before any solve: models read from the maps (:meth:`refresh`)."""
        s, m, dev = self.spec, self.models, self.device
        st = self._start(ctx)
        B, env_index, map_u, goal_u, b0 = ctx.batch, st.env_index, st.map_u, st.goal_u, st.init_belief
        lstm = None
        for k in ("controller", "controller_f"):
            if k in m:
                lstm = m[k].initial_state(B, dev)
        state = DANState(None if task_spec(s.task).observation == "state" else b0, lstm, None, env_index.clone(),
                         env_index, {"map_u": map_u, "goal_u": goal_u}, st.map, st.goal, b0,
                         torch.full((B,), -1, device=dev, dtype=torch.long))
        return self.refresh(state)

    def refresh(self, state: DANState) -> DANState:
        """Recompute everything that depends on the parameters and the given maps only (Z's map
        features, T kernels, Q), keeping the recurrent part (belief,
        LSTM state, t): after an optimizer step between BPTT segments. VI-repl's map edits are
        dropped (it is never trained end to end)."""
        m = self.models
        map_u, goal_u = state.features["map_u"], state.features["goal_u"]
        feats = {"map_u": map_u, "goal_u": goal_u}
        for k in ("z", "z_f"):
            if k in m:
                feats[k] = m[k].map_features(map_u)
                if m[k].obs == "bits":                                    # what hard bits read, once per batch
                    feats[k + "_table"] = m[k].table(feats[k])
        for k, tk in (("kernels", "transition"), ("kernels_f", "transition_f")):
            if tk in m:
                feats[k] = m[tk].kernels() if isinstance(m[tk], HomogeneousTransition) else m[tk](map_u)
        q = None if self.spec.planner == "sarsop" else self._plan(feats["kernels"], map_u, goal_u)
        return replace(state, features=feats, q=q, q_index=state.env_index.clone(), map=map_u[state.env_index])

    def _plan(self, K: Tensor, map_u: Tensor, goal_u: Tensor) -> Tensor:
        R = self.models["reward"](map_u, goal_u)
        terminal = goal_channel(goal_u, map_u.shape[-1]).bool().unsqueeze(1).expand(-1, 4, -1, -1)
        return alg.value_iteration(R, K, terminal, self.horizon, backup=self.spec.backup,
                                   temperature=self.spec.temperature)

    def learned_pomdp(self, ctx: EpisodeContext) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """B1/C1: the learned model its solver is given, per distinct env of ``ctx``: kernels K (U, A,
        4, n, n, 4, 3, 3), Z (U, 8, 4, n, n), R (U, A, 4, n, n) and the goal states' marks (U, 4, n,
        n), which the solver makes terminal. Nothing is solved."""
        if self.spec.planner != "sarsop":
            raise DanError(f"{self.spec.id} plans with {self.spec.planner}, not SARSOP: it has no POMDP to solve")
        return self._sarsop_inputs(self._initial(ctx))

    def _sarsop_inputs(self, state: DANState) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        feats = state.features
        map_u, goal_u = feats["map_u"], feats["goal_u"]
        with torch.no_grad():
            R = self.models["reward"](map_u, goal_u).cpu().numpy()          # (U, A, 4, n, n)
            Z = feats["z"].exp().permute(0, 4, 1, 2, 3).cpu().numpy()      # (U, 8, 4, n, n)
            K = feats["kernels"].cpu().numpy()                             # (U, A, 4, n, n, 4, 3, 3)
            # The goal is terminal, as the domain defines it and as VI treats it (_plan).
            term = goal_channel(goal_u, map_u.shape[-1]).bool().unsqueeze(1).expand(-1, 4, -1, -1).cpu().numpy()
        return K, Z, R, term

    def _solve_sarsop(self, state: DANState) -> tuple:
        """B1/C1: the point-based solver on each row's learned T, Z, R, from its initial belief
        (rows of one env with the same b0 share a solve). Not differentiable."""
        from dan.training.algorithms import sarsop
        K, Z, R, term = self._sarsop_inputs(state)
        solved: dict[tuple, object] = {}
        out = []
        for i in range(state.init_belief.shape[0]):
            u = int(state.env_index[i])
            b = state.init_belief[i].flatten().cpu().numpy().astype(np.float64)
            key = (u, b.tobytes())
            if key not in solved:
                # Observe-first (the robot sees o_0 before acting, as the experts do); the policy's
                # α-vectors are read at this DAN's own belief (step), so it stays a value.
                solved[key], _ = sarsop.solve_kernels_world(K[u], Z[u], R[u], b,
                                                            time_limit=self.spec.sarsop_seconds,
                                                            max_trials=self.spec.sarsop_trials or None,
                                                            sweep_work=sarsop.SWEEP_WORK, terminal=term[u])
            out.append(solved[key])
        return tuple(out)

    # --- one step --------------------------------------------------------------------------------
    def step(self, state: DANState, obs: Tensor, prev_action: Tensor) -> tuple[Tensor, DANState]:
        prev_action = prev_action.to(self.device).long()
        pc = self._perceive(obs, seq=False)
        m = self.models
        belief = state.belief
        if pc.kind == "state":
            values = alg.q_at_states(state.q, state.q_index, pc.state)     # (B, A)
        else:
            zk = "z_f" if pc.kind == "image" and "z_f" in m else "z"
            Z = m[zk].likelihood_rows(state.features[zk], state.env_index, pc.filt,
                                      state.features.get(zk + "_table"))
            first = prev_action < 0
            if bool(first.all()):
                belief = alg.hf_step(belief, None, Z)
            else:
                K_a = self._kernel_of_action(state, prev_action.clamp_min(0))
                if not bool(first.any()):
                    belief = alg.hf_step(belief, K_a, Z)
                else:
                    prior = torch.where(first.view(-1, 1, 1, 1), belief, alg.predict(belief, K_a))
                    belief = alg.correct(prior, Z)
            read = alg.readout_ml(belief) if self.spec.filter == "hf_ml" else alg.readout_bel(belief)
            if self.spec.planner == "vi_repl":
                state = self._replan(state, belief, pc.ctrl)
            if state.sarsop is not None:
                b = read.detach().flatten(1).cpu().numpy().astype(np.float64)
                from dan.training.algorithms.sarsop import action_values
                v = np.stack([action_values(p.solution, _embed(bi, p)) for p, bi in zip(state.sarsop, b)])
                # An action without α-vectors (-inf) gets the row's lowest value minus 1: never argmax, finite.
                low = np.where(np.isfinite(v), v, np.inf).min(1, keepdims=True) - 1.0
                values = torch.tensor(np.where(np.isfinite(v), v, low), dtype=torch.float32, device=self.device)
            else:
                values = alg.qmdp(read, state.q.index_select(0, state.q_index))
        values, lstm = self._control(values, pc, prev_action, state.lstm, seq=False)
        return values, replace(state, belief=belief, lstm=lstm, last_action=prev_action, t=state.t + 1)

    def _kernel_of_action(self, state: DANState, a: Tensor) -> Tensor:
        K = state.features["kernels_f" if "kernels_f" in state.features else "kernels"]
        if K.dim() == 5:                                                   # homogeneous (A, 4, 4, 3, 3)
            return K[a]
        return K[state.env_index, a]                                       # heterogeneous, per distinct map

    def _control(self, values: Tensor, pc: Percept, prev: Tensor, lstm, seq: bool):
        c = self.spec.control
        if c is None:
            return values, lstm
        if c == "sm":
            _, v = alg.sm_controller(values.reshape(-1, N_ACTIONS), (pc.ctrl[..., 1] > 0.5).reshape(-1),
                                     prev.reshape(-1))
            return v.view_as(values), lstm
        key = "controller_f" if pc.kind == "image" and "controller_f" in self.models else "controller"
        ctrl = self.models[key]
        return ctrl.rollout(pc.ctrl, values, prev, lstm) if seq else ctrl(pc.ctrl, values, prev, lstm)

    def _replan(self, state: DANState, belief: Tensor, seen_bits: Tensor) -> DANState:
        """VI-repl: an obstacle the all-obstacles head sees in front of the most likely state that
        the map lacks is written into it, and that row's Q recomputed by the independent
        heterogeneous VI. Not differentiable."""
        with torch.no_grad():
            n = state.map.shape[-1]
            cell = alg.obstacle_cell(belief)
            x, y = cell[:, 0], cell[:, 1]
            inside = (x >= 0) & (x < n) & (y >= 0) & (y < n)
            known = torch.ones_like(inside)
            known[inside] = state.map[inside.nonzero().squeeze(1), y[inside], x[inside]]
            new = (seen_bits[:, 1] > 0.5) & inside & ~known
            if not bool(new.any()):
                return state
            map_ = alg.mark_obstacle(state.map, cell, new)
            rows = new.nonzero().squeeze(1)
            q_new = self._plan(self.models["transition"](map_[rows]), map_[rows], state.goal[rows])
            q_index = state.q_index.clone()
            q_index[rows] = state.q.shape[0] + torch.arange(len(rows), device=rows.device)
            return replace(state, map=map_, q=torch.cat([state.q, q_new]), q_index=q_index)

    # --- a whole segment -------------------------------------------------------------------------
    def rollout(self, state: DANState, obs_seq: Tensor, prev_actions: Tensor) -> tuple[Tensor, DANState]:
        """Action values (B, L, 4) over a segment; equals L calls of :meth:`step`."""
        if self.spec.planner in ("vi_repl", "sarsop"):               # their planner state changes as they act
            return Stepwise.rollout(self, state, obs_seq, prev_actions)
        prev_actions = prev_actions.to(self.device).long()
        if bool((prev_actions[:, 1:] < 0).any()):
            raise DanError("prev_actions may be -1 (no action yet) only at the first step of a segment")
        pc = self._perceive(obs_seq, seq=True)
        m = self.models
        belief = state.belief
        if pc.kind == "state":
            values = alg.q_at_states(state.q, state.q_index, pc.state)     # (B, L, A)
        else:
            zk = "z_f" if pc.kind == "image" and "z_f" in m else "z"
            Z = m[zk].likelihood_rows(state.features[zk], state.env_index, pc.filt,
                                      state.features.get(zk + "_table"))                # (B, L, 4, n, n)
            K = state.features["kernels_f" if "kernels_f" in state.features else "kernels"]
            kernels = K if K.dim() == 5 else (lambda a: K[state.env_index, a])
            beliefs = alg.hf_rollout(belief, kernels, Z, prev_actions, first=prev_actions[:, 0] < 0)
            read = (alg.readout_ml(beliefs.flatten(0, 1)).view_as(beliefs) if self.spec.filter == "hf_ml"
                    else alg.readout_bel(beliefs))
            # index_select, not q[q_index]: its backward adds whole rows (advanced indexing's adds element by element)
            values = alg.qmdp(read, state.q.index_select(0, state.q_index))
            belief = beliefs[:, -1]
        values, lstm = self._control(values, pc, prev_actions, state.lstm, seq=True)
        return values, replace(state, belief=belief, lstm=lstm, last_action=prev_actions[:, -1],
                               t=state.t + prev_actions.shape[1])

    def trajectory_values(self, state: DANState, obs: Tensor, prev_actions: Tensor, lengths: Tensor,
                          cut: int) -> Tensor | None:
        """Action values (B, T, A) of whole trajectories from their reset ``state`` (t = 0), the
        belief's gradient cut every ``cut`` steps: what :meth:`rollout` over consecutive segments
        of ``cut`` steps gives with the belief detached between them (the trainer's
        ``trajectory`` update), in one fused call (:func:`~dan.training.algorithms.fused.hf_qmdp_trajectories`).
        Values at and past a row's ``lengths`` are 0. None where this row or input has no fused
        path — anything but a homogeneous in-DAN filter on hard bits read out by QMDP with no
        control, or no fused kernels here — and the caller rolls out segment by segment."""
        s, m = self.spec, self.models
        if (state.t != 0 or state.belief is None or state.q is None or s.filter in (None, "hf_ml")
                or s.control is not None or s.planner in ("vi_repl", "sarsop")
                or "kernels_f" in state.features or "z_table" not in state.features):
            return None
        K, P, Q = state.features["kernels"], state.features["z_table"], state.q
        if K.dim() != 5 or not alg.fused_available(state.belief, K, P, Q):
            return None
        pc = self._perceive(obs, seq=True)
        idx = m["z"].plane_index(state.env_index, pc.filt) if pc.kind == "bits" else None
        if idx is None:
            return None
        return alg.hf_qmdp_trajectories(state.belief, K, P, idx, Q, state.q_index,
                                        prev_actions.to(self.device).long(), lengths.to(self.device), cut)

def _embed(belief: np.ndarray, policy) -> np.ndarray:
    """A belief over the S real states as one over the solver's observe-first model (its extra
    "pre" states get 0)."""
    out = np.zeros(policy.solution.alphas.shape[1])
    out[policy.real] = belief
    return out


# --- the builder ---------------------------------------------------------------------------------
def build(spec: ArchSpec | str, seed: int | None = None, camera: CameraSpec | None = None) -> Network:
    """The network of ``spec`` (a row id or a spec): a :class:`DAN`, or for an unstructured row an
    :class:`~dan.training.baseline.UnstructuredBaseline`. ``seed`` fixes the initial weights;
    ``camera`` (the dataset's, from its manifest; default the default camera) sizes the vision input."""
    spec = get_arch(spec) if isinstance(spec, str) else spec
    if not isinstance(spec, ArchSpec):
        raise DanError(f"expected an ArchSpec or a row id, got {type(spec).__name__}")
    kind = UnstructuredBaseline if spec.unstructured is not None else DAN
    if seed is None:
        net = kind.from_spec(spec, camera)
    else:
        with torch.random.fork_rng(devices=[]):  # the weights' own stream: the caller's random state is untouched
            torch.manual_seed(seed)
            net = kind.from_spec(spec, camera)
    net.freeze_outside_joint()
    return net


def _add_structured(spec: ArchSpec, add, stage_obs: set[str]) -> None:
    sarsop = spec.planner == "sarsop"
    if spec.filter in ("hf", "hf_bel", "hf_ml") or sarsop or (spec.filter == "f_hf" and "bits" in stage_obs):
        add("z", ObservationModel("bits"), "P" if sarsop else "F")
    if spec.filter == "f_hf":
        add("z_f", ObservationModel("features", FEATURES), "F")
    make_T = ((lambda: HomogeneousTransition(init=spec.transition_init)) if spec.transition == "hom"
              else (lambda: HeterogeneousTransition(init=spec.transition_init)))
    shared = spec.filter is not None and spec.share_transition
    add("transition", make_T(), "FP" if shared else "P")
    if spec.filter is not None and not spec.share_transition:
        add("transition_f", make_T(), "F")
    add("reward", RewardModel(), "P")
    if spec.control == "lstm" or (spec.control == "f_lstm" and "bits" in stage_obs):
        add("controller", LSTMController(3), "C")
    if spec.control == "f_lstm":
        add("controller_f", LSTMController(FEATURES), "C")


__all__ = ["DAN", "DANState", "build", "FEATURES", "Network", "UnstructuredBaseline"]
