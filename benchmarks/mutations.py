"""Mutation check: every deliberate break of a README claim must make at least one test fail.

Each entry below is one small edit (file, exact old text, new text) that breaks one claim, and
the tests that should notice. Every edit is applied, one at a time, to a temporary copy of the
repository (dan/, tests/, docs/, ...; the real tree is never touched); only its own tests run.
A test counts as catching a break only if it also passes on the unmodified copy (checked in one
run at the end). An old text that is not found exactly once is a "stale mutation": the code
moved, and the entry must be rewritten.

    python benchmarks/mutations.py                 # all; exit 1 if a break survives or is stale
    python benchmarks/mutations.py --only sim-collision-flag,writer-no-readback
    python benchmarks/mutations.py --area datasets --all-failures --list

To extend: append ``Mutation(...)`` entries under the heading of the area whose claim they break,
each with the narrowest test selection that should catch it (node ids or files).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
COPIED = ("dan", "tests", "docs", "benchmarks", "scripts", "zoo", "pyproject.toml", "README.md")


@dataclass(frozen=True)
class Mutation:
    area: str                   # the part of the project whose claim it breaks
    name: str                   # short id, for --only
    file: str                   # path relative to the repository root
    old: str                    # exact text, found exactly once in ``file``
    new: str
    claim: str                  # what breaks, in the README's words
    tests: tuple[str, ...]      # pytest selection that should catch it
    marks: str = "not gpu"      # pytest -m (slow tests selected by id run too)


@dataclass
class Outcome:
    mutation: Mutation
    status: str                 # caught | NOT CAUGHT | STALE (found k times) | TIMEOUT | ERROR ...
    failed: list[str] = field(default_factory=list)
    seconds: float = 0.0


M = Mutation
MUTATIONS: list[Mutation] = [
    # --- worlds: worlds and the POMDP (dan.worldgen, dan.sim) -----------------------------------
    M("worlds", "sim-collision-flag", "dan/sim/pomdp.py", "collision[:, FORWARD] = blocked",
      "collision[:, FORWARD] = False",
      "a forward move into an occupied cell is no longer a collision",
      ("tests/sim/test_collision_geometry.py",)),
    M("worlds", "sim-furniture-passable", "dan/sim/pomdp.py", "nxt, collision, reward = _dynamics(occupied[None],",
      "nxt, collision, reward = _dynamics(walls[None],",
      "forward moves collide with walls only (furniture passable)",
      ("tests/sim/test_collision_geometry.py",)),
    M("worlds", "sim-collision-reward", "dan/sim/pomdp.py", "R_GOAL, R_COLLISION, R_STEP = 20.0, -10.0, -0.1",
      "R_GOAL, R_COLLISION, R_STEP = 20.0, -1.0, -0.1",
      "rewards: -10 on a collision",
      ("tests/sim/test_collision_geometry.py",)),
    M("worlds", "sim-goal-not-terminal", "dan/sim/pomdp.py", "frozen = is_goal | ~valid", "frozen = ~valid",
      "+20 on entering the goal (terminal)",
      ("tests/sim/test_pomdp.py::test_reward_table",)),
    M("worlds", "sim-bits-left-right", "dan/sim/pomdp.py", "return np.stack([p + left, p, p - left], axis=-2)",
      "return np.stack([p - left, p, p + left], axis=-2)",
      "observation bits are front-left, front, front-right",
      ("tests/sim/test_pomdp.py::test_bits_equal_geometric_check",)),
    M("worlds", "worldgen-robot-box", "dan/worldgen/generate.py", "_MARGIN = (1.0 - ROBOT_BOX) / 2",
      "_MARGIN = (1.0 - 0.7) / 2",
      "a cell is occupied exactly when its centred 0.8 x 0.8 box overlaps a wall or a footprint",
      ("tests/worldgen/test_generate.py::test_occupancy_matches_robot_box",)),
    M("worlds", "worldgen-test500-follows-seed", "dan/worldgen/splits.py",
      'root = TEST_ROOT_SEED if split == "test500" else root_seed', "root = root_seed",
      "test500 is exactly indices 0-499 of root seed 0 whatever --seed says",
      ("tests/worldgen/test_generate.py::test_splits_disjoint",)),
    M("worlds", "belief-p-all", "dan/sim/belief.py", "p_all: float = 0.5 ", "p_all: float = 0.8 ",
      "initial belief: all valid non-goal states with probability p_all = 0.5",
      ("tests/sim/test_belief_claims.py",)),
    M("worlds", "belief-subset-size", "dan/sim/belief.py", "subset_max_frac: float = 0.25", "subset_max_frac: float = 0.5",
      "otherwise a subset of size uniform in [2, 25 % of the candidates]",
      ("tests/sim/test_belief_claims.py",)),
    M("worlds", "set-filter-ignores-observation", "dan/sim/belief.py", "return b[~self.is_goal[b] & (self.obs[b] == o)]",
      "return b[~self.is_goal[b]]",
      "the set-belief update (one definition, dan.sim.SetFilter) is the exact Bayes filter",
      ("tests/sim/test_belief.py::test_set_filter_is_the_exact_bayes_filter_until_the_goal",
       "tests/eval/test_evaluate.py::test_exact_belief_is_the_experts_belief_at_every_step_of_the_stored_test500_episodes")),

    # --- render: the robot's camera (dan.render) ------------------------------------------------
    M("render", "render-cull-drops-a-geom", "dan/render/renderer.py",
      "        return (cells.astype(np.float32) @ self._geom_cells) > 0",
      "        v = (cells.astype(np.float32) @ self._geom_cells) > 0\n"
      "        v[np.arange(len(v)), v.shape[1] - 1 - v[:, ::-1].argmax(1)] = False  # the last visible one\n"
      "        return v",
      "culling: drawing only the visible geoms gives bit-identical pixels (one more geom dropped)",
      ("tests/render/test_visibility.py::test_culled_images_equal_unculled",)),
    # (a wedge 35 degrees narrower changed no pixel of every state of the test's 3 worlds: the
    # cell-square overlap and merged walls leave it slack; a wedge turned the wrong way does not)
    M("render", "render-cull-wedge-heading", "dan/render/visibility.py", "return table[xyt[:, 2:3], oy, ox]",
      "return table[(xyt[:, 2:3] + 1) % 4, oy, ox]",
      "culling: bit-identical pixels (the view wedge of the heading to the left)",
      ("tests/render/test_visibility.py::test_culled_images_equal_unculled",)),
    M("render", "render-cull-small-bbox", "dan/render/visibility.py",
      "ext = np.abs(data.geom_xmat[g].reshape(3, 3)) @ half", "ext = 0.5 * (np.abs(data.geom_xmat[g].reshape(3, 3)) @ half)",
      "culling: bit-identical pixels (geoms assigned to too few cells)",
      ("tests/render/test_visibility.py::test_culled_images_equal_unculled",)),
    M("render", "render-tiled-viewports", "dan/render/renderer.py",
      "            mujoco.mjr_render(rect, self._scene, self._con)\n"
      "            mujoco.mjr_readPixels(out[k], None, rect, self._con)",
      "            rect = mujoco.MjrRect(cw * (k % 5), 0, cw, ch)\n"
      "            mujoco.mjr_render(rect, self._scene, self._con)\n"
      "            mujoco.mjr_readPixels(out[k], None, rect, self._con)",
      "pixels are bit-identical at any batch size (images tiled by their place in the batch)",
      ("tests/render/test_renderer.py::test_batched_equals_single",)),
    M("render", "render-no-osmesa-fallback", "dan/render/gl.py", 'return ("egl", "osmesa")', 'return ("egl",)',
      "GL backend: egl, then osmesa",
      ("tests/render/test_gl.py::test_broken_egl_falls_back_to_osmesa_or_names_packages",)),
    M("render", "render-camera-pitch", "dan/render/settings.py", "pitch_deg: float = 10.0", "pitch_deg: float = 16.0",
      "the camera is pitched down 10 degrees",
      ("tests/render/test_camera.py", "tests/render/test_camera_claims.py")),
    M("render", "render-camera-height", "dan/render/settings.py", "height: float = 0.5 ", "height: float = 0.6 ",
      "the camera is 0.5 m up",
      ("tests/render/test_camera.py", "tests/render/test_camera_claims.py")),

    # --- expert: the expert (dan.expert, danctl expert) -----------------------------------------
    M("expert", "learned-loops-action-axis", "scripts/learned_loops.py",
      "Q = R + GAMMA * (flat @ V).reshape(A, S).T", "Q = R + GAMMA * (flat @ V).reshape(S, A)",
      "the learned and true MDP values that explain a SARSOP row's failure are each action's own",
      ("tests/test_learned_loops.py::test_values_are_the_mdp_values_a_reward_loop_included",)),
    M("expert", "sweeps-uncapped-under-budget", "dan/expert/pointbased/solver.py",
      "max_backups=max(1, sv.backups - mark)", "max_backups=None",
      "under a trial budget, B1/C1's sweeps back up at most the trials' work since the last sweep",
      ("tests/expert/test_pointbased.py::test_trial_capped_sweeps_do_less_work_deterministically_and_keep_valid_bounds",)),
    M("expert", "expert-cli-gap-1pct", "dan/cli/expert.py", "_D = SolverConfig()", "_D = SolverConfig(epsilon=1e-2)",
      "danctl expert's default stopping gap 0.1 % -> 1 %",
      ("tests/cli/test_expert_claims.py",)),
    M("expert", "expert-search-10x-gap", "dan/expert/search.py", "if hi - lo <= epsilon * abs(lo) or out_of_time",
      "if hi - lo <= 10 * epsilon * abs(lo) or out_of_time",
      "the search stops at (U - L) <= eps abs(L) (here at 10x its gap)",
      ("tests/expert/test_search_gap.py",)),
    M("expert", "export-observes-walls", "dan/expert/solve.py", 'Z[:, np.arange(nv), pomdp.obs("all")[valid]] = 1.0',
      'Z[:, np.arange(nv), pomdp.obs("walls")[valid]] = 1.0',
      "export-pomdp writes the same POMDP that solve uses",
      ("tests/cli/test_expert.py::test_export_pomdp_is_the_solved_model", "tests/expert/test_export_claims.py")),

    # --- datasets: datasets (danctl gen, check, info, export) -------------------------------------
    M("datasets", "writer-no-readback", "dan/datasets/writer.py",
      '        check = zarr.open_group(str(tmp), mode="r")\n        for path in sorted(arrays):',
      '        check = zarr.open_group(str(tmp), mode="r")\n        for path in []:',
      "the writer reads every shard back and compares it before publishing",
      ("tests/datasets/test_claims_writer.py::test_a_shard_that_does_not_read_back_equal_is_not_published",)),
    M("datasets", "writer-no-stream-readback", "dan/datasets/writer.py",
      "if hashlib.sha256(check[path][a:b].tobytes()).hexdigest() != digest:", "if False:",
      "the writer compares streamed arrays (images) slab by slab before publishing",
      ("tests/datasets/test_claims_writer.py::test_a_shard_that_does_not_read_back_equal_is_not_published",)),
    M("datasets", "writer-temp-left-on-failure", "dan/datasets/writer.py",
      "        _settle_zarr_io()\n        shutil.rmtree(tmp, ignore_errors=True)\n", "        _settle_zarr_io()\n",
      "nothing half-written on disk after a failed shard (disk full)",
      ("tests/datasets/test_claims_writer.py::test_a_shard_that_does_not_read_back_equal_is_not_published",
       "tests/datasets/test_generate.py::test_disk_full_is_one_line_and_leaves_nothing_half_written")),
    M("datasets", "checksum-ignores-content", "dan/datasets/writer.py", "        h.update(data)\n", "        h.update(data[:1])\n",
      "check: per-shard checksums name any corrupted shard",
      ("tests/datasets/test_storage.py::test_check_passes_then_names_a_flipped_byte",)),
    M("datasets", "gen-lock-shared", "dan/datasets/generator.py", "fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)",
      "fcntl.flock(lock, fcntl.LOCK_SH | fcntl.LOCK_NB)",
      "a lock refuses a second gen on the same directory",
      ("tests/datasets/test_claims_writer.py::test_a_second_gen_on_the_same_directory_is_refused",)),
    M("datasets", "gen-gap-10pct", "dan/datasets/config.py", "SolverConfig(epsilon=1e-2)", "SolverConfig(epsilon=1e-1)",
      "gen's B/C search stops at a 1 % bound gap",
      ("tests/datasets/test_generate.py::test_expert_reaches_the_goal_in_every_stored_episode",)),
    M("datasets", "gen-expert-truncated", "dan/datasets/shards.py", "max_steps=cfg.max_steps,", "max_steps=15,",
      "the expert reaches the goal 100 % in the dataset",
      ("tests/datasets/test_generate.py::test_expert_reaches_the_goal_in_every_stored_episode",)),
    M("datasets", "gen-image-of-next-state", "dan/datasets/shards.py",
      "views[np.searchsorted(seen, np.asarray(t.states[:-1]))]",
      "views[np.searchsorted(seen, np.asarray(t.states[1:]))]",
      "images: the camera at s_t",
      ("tests/datasets/test_generate.py::test_stored_images_are_renders_of_the_stored_states",)),
    M("datasets", "records-bits-of-next-state", "dan/datasets/records.py", 'cols["bits_all"].append(pomdp.bits_all[s])',
      'cols["bits_all"].append(pomdp.bits_all[pomdp.next_state[s, 0]])',
      "stored bits_all are (fl, f, fr) at s_t",
      ("tests/datasets/test_storage.py::test_resimulating_stored_actions_reproduces_next_states_bits_rewards",)),

    # --- algorithms: the DAN's algorithms (dan.training.algorithms) --------------------------------
    M("algorithms", "hf-no-normalise", "dan/training/algorithms/filter.py",
      "    return torch.where(total >= tiny, post / total.clamp_min(tiny), torch.zeros_like(post))\n",
      "    return torch.where(total >= tiny, post, torch.zeros_like(post))\n",
      "the histogram filter normalises its belief (correct, hf_step, the generic rollout)",
      ("tests/training/algorithms/test_filter.py",)),
    M("algorithms", "hf-fast-rollout-no-normalise", "dan/training/algorithms/filter.py",
      "            torch.div(u, dens[t], out=bel[t + 1])", "            bel[t + 1].copy_(u)",
      "the fast homogeneous rollout normalises too (it equals the loop of hf_step)",
      ("tests/training/algorithms/test_filter.py",)),
    M("algorithms", "vi-drops-gamma", "dan/training/algorithms/planner.py",
      "        glive = gamma * live.unsqueeze(1)\n        keep", "        glive = live.unsqueeze(1)\n        keep",
      "VI discounts by gamma = 0.99 (max VI equals the exact MDP solution)",
      ("tests/training/algorithms/test_planner.py",)),
    M("algorithms", "vi-softmax-logsumexp", "dan/training/algorithms/planner.py",
      "    V = torch.sum(torch.mul(p, Q, out=x), 1, out=V_out) if V_out is not None else (p * Q).sum(1)\n",
      "    V = temperature * torch.logsumexp(Q / temperature, 1)\n    V = V_out.copy_(V) if V_out is not None else V\n",
      "the soft-max backup is the Boltzmann average sum softmax(Q/tau) Q, never above the max (not tau logsumexp)",
      ("tests/training/algorithms/test_planner.py",)),
    M("algorithms", "vi-softmax-mean", "dan/training/algorithms/planner.py",
      "        return (torch.softmax(Q / temperature, 1) * Q).sum(1)\n", "        return Q.mean(1)\n",
      "the soft-max backup (its plain reference form) is the Boltzmann average, not a mean over actions",
      ("tests/training/algorithms/test_planner.py",)),
    M("algorithms", "qmdp-wrong-axis", "dan/training/algorithms/planner.py",
      'return torch.einsum("bs,bas->ba", belief.flatten(1), Qf)',
      'return torch.einsum("bs,bas->ba", belief.transpose(-1, -2).flatten(1), Qf)',
      "QMDP: sum_s b(s) Q(s, a) over the belief's own states (here x and y swapped)",
      ("tests/training/algorithms/test_planner.py",)),

    # --- training: training (danctl train) ---------------------------------------------------------
    M("training", "resume-skips-optimizer", "dan/training/harness.py",
      '            phase.optimizer.load_state_dict(ck["optimizer"])\n', "",
      "exact resume: last.pt restores the optimizer state (RMSProp's averages)",
      ("tests/training/test_harness.py::test_interrupted_and_resumed_equals_uninterrupted",)),
    M("training", "resume-keeps-the-old-cap-on-record", "dan/training/rundir.py",
      "        else:\n            self._record_cap(record)\n", "",
      "a resume under another --max-epochs records the cap in force in config.json",
      ("tests/training/test_rundir.py::test_a_resume_under_another_epoch_cap_records_the_cap_in_force",)),
    M("training", "early-stop-patience-off-by-one", "dan/training/schedule.py",
      "        if self.bad < self.current_patience:", "        if self.bad <= self.current_patience:",
      "early stopping: lr x0.8 after 15 epochs without a better validation loss, then a patience of 5",
      ("tests/training/test_schedule.py",)),
    # (Dropping the keyword is no break: torch >= 2.6 defaults to weights_only=True.)
    M("training", "checkpoint-unpickles-code", "dan/training/checkpoint.py",
      'torch.load(f, map_location="cpu", weights_only=True)', 'torch.load(f, map_location="cpu", weights_only=False)',
      "checkpoints load with torch.load(weights_only=True): a pickle that would run code is refused",
      ("tests/training/test_checkpoint.py::test_a_checkpoint_crafted_to_run_code_does_not_run_it",)),
    M("training", "independent-T-ignores-action", "dan/training/independent.py",
      'target = successor_index(s, batch["next_state_all"], m.shape[-1])',
      'target = successor_index(s, batch["next_state_all"][:, :1].expand_as(s), m.shape[-1])',
      "independent T: the NLL of the successor given (s, a, map) (here every tuple's action read as forward)",
      ("tests/training/test_independent.py",)),
    M("training", "update-applies-non-finite-step", "dan/training/loop.py", "    if not bool(torch.isfinite(norm)):",
      "    if False:",
      "a non-finite gradient skips the update (weights and optimizer state unchanged), as AMP's GradScaler does",
      ("tests/training/test_e2e.py::test_a_non_finite_gradient_skips_the_update_and_leaves_weights_and_optimizer_alone",)),
    M("training", "filter-vanished-belief-gradient", "dan/training/algorithms/filter.py",
      "            gu = torch.sub(gb, (gb * bel[t + 1]).sum((1, 2, 3), keepdim=True)).div_(dens[t])",
      "            gu = torch.sub(gb, (gb * bel[t + 1]).sum((1, 2, 3), keepdim=True)).div_(dens[t].nan_to_num(posinf=1e-30))",
      "a belief that vanished (impossible observation) is zero and passes no gradient (no inf/NaN)",
      ("tests/training/algorithms/test_filter.py",)),
    M("training", "hf-kernel-grad-pairs-misaligned", "dan/training/algorithms/filter.py",
      "            acts = a_seq.T.reshape(L * B)", "            acts = a_seq.reshape(L * B)",
      "the fast filter's kernel gradient pairs each (step, row) with the action it took (B4's training gradient "
      "equals the reference path's)",
      ("tests/training/test_e2e.py::test_fast_filter_and_planner_give_the_reference_loss_and_gradients_in_a_training_batch",)),
    M("training", "vi-chunks-misaligned", "dan/training/algorithms/planner.py",
      "                for Vc, gEc in zip(Vs.filled(), gEs.filled()):",
      "                for Vc, gEc in zip(Vs.filled(), list(gEs.filled())[::-1]):",
      "the fast VI's chunked sweep buffers give the reference kernel gradient",
      ("tests/training/algorithms/test_planner.py",)),
    M("training", "z-no-likelihood-floor", "dan/training/models/observation.py",
      'Z = torch.einsum("bthwo,blo->blthw", M.exp(), q) + LIKELIHOOD_FLOOR', 'Z = torch.einsum("bthwo,blo->blthw", M.exp(), q)',
      "a learned Z gives every state at least 1e-6, so a surprised filter's backward stays finite in float32",
      ("tests/training/test_models.py::test_the_likelihood_floor_keeps_a_surprised_filter_finite_in_float32",)),
    M("training", "denormals-stay-flushed", "dan/training/train.py", "    finally:\n        torch.set_flush_denormal(False)",
      "    finally:\n        pass",
      "training flushes denormals and restores the process default afterwards (numpy/simulators unaffected)",
      ("tests/training/test_e2e.py::test_training_flushes_denormals_and_restores_the_process_default",)),
    M("training", "phase-less-run-never-checkpointed", "dan/training/harness.py",
      "        if (self.rd.path / LAST).is_file():\n            ck = load_checkpoint", "        if True:\n            ck = load_checkpoint",
      "C1 (B1's models behind the shared CNN, nothing of its own to train) is still a whole run: last.pt, best.pt, metrics.csv",
      ("tests/training/test_reuse.py::test_c1_is_b1s_models_behind_the_shared_cnn_and_a_whole_resumable_run",)),
    M("training", "build-reseeds-the-global-rng", "dan/training/dan.py",
      "    with torch.random.fork_rng(devices=[]):  # the weights' own stream", "    if True:  # the weights' own stream",
      "building a network seeds its own weights and leaves the caller's random state as it was",
      ("tests/training/test_dan.py::test_build_seeds_its_own_weights_and_leaves_the_callers_random_state",)),
    M("training", "build-one-kind-for-every-row", "dan/training/dan.py",
      "kind = UnstructuredBaseline if spec.unstructured is not None else DAN", "kind = DAN",
      "build makes an UnstructuredBaseline for the U rows and a DAN for the others, behind one interface",
      ("tests/training/test_baseline.py::test_build_makes_a_baseline_for_the_unstructured_rows_and_a_dan_for_the_others",)),
    M("training", "baseline-head-keeps-every-row-encoded", "dan/training/baseline.py",
      "encoded=None if self.encoded is None else self.encoded[:k], map=self.map[:k]", "encoded=self.encoded, map=self.map[:k]",
      "the baseline's state drops ended trajectories from every per-row tensor (its map encoding too)",
      ("tests/training/test_baseline.py::test_the_baseline_state_is_cut_trimmed_and_refreshed_as_a_trainer_needs",)),
    M("training", "baseline-refresh-keeps-a-stale-encoding", "dan/training/baseline.py",
      "        return replace(state, encoded=self.models[\"unstructured\"].encode_map(", "        return state or replace(state, encoded=self.models[\"unstructured\"].encode_map(",
      "after an optimizer step the baseline's map encoding is recomputed from the new weights",
      ("tests/training/test_baseline.py::test_the_baseline_state_is_cut_trimmed_and_refreshed_as_a_trainer_needs",)),
    M("training", "baseline-segment-cut-drops-the-encoding-graph", "dan/training/baseline.py",
      "        if recurrent_only or self.encoded is None:", "        if self.encoded is None:",
      "between BPTT segments of one update only the LSTM state is cut; the map encoding keeps its gradient",
      ("tests/training/test_baseline.py::test_the_baseline_state_is_cut_trimmed_and_refreshed_as_a_trainer_needs",)),
    M("training", "batch-carries-the-bptt-length", "dan/datasets/loaders.py",
      "        out[\"map\"] = self.spec.robot_map(out[\"occupied\"], out[\"walls\"])  # the map the task gives the robot\n",
      "        out[\"map\"] = self.spec.robot_map(out[\"occupied\"], out[\"walls\"])  # the map the task gives the robot\n"
      "        out[\"segment_len\"] = torch.tensor(L)\n",
      "the BPTT length is the trainer's own setting: a batch does not carry it back",
      ("tests/datasets/test_loaders.py::test_segments_shapes_order_masks",)),
    M("training", "reuse-p-any-planner", "dan/training/reuse.py", '"P": ("planner", ("planner", "transition"))',
      '"P": ("planner", ())',
      "C1 reuses only a B1 run whose planner is C1's (the SARSOP solver on heterogeneous kernels)",
      ("tests/training/test_reuse.py::test_bad_b1_runs_are_refused_for_c1_in_one_line",)),
    M("training", "native-hf-kernel-grad-misaligned", "dan/training/algorithms/native.c",
      "weight_grad(g, padb + g->W + 1, g->PS, 4, padg, 4, off_shift, gKa);",
      "weight_grad(g, padb + g->W + 2, g->PS, 4, padg, 4, off_shift, gKa);",
      "the fused C filter gives the torch path's kernel gradient (B4's training gradient equals the reference path's)",
      ("tests/training/algorithms/test_native.py::test_native_filter_rollout_equals_the_torch_path",
       "tests/training/test_e2e.py::test_fast_filter_and_planner_give_the_reference_loss_and_gradients_in_a_training_batch")),
    M("training", "native-vi-goal-not-terminal", "dan/training/algorithms/native.c",
      "const v16 v = backup16(q, itau, D) * l;", "const v16 v = backup16(q, itau, D);",
      "the fused C VI gives the torch path's Q and gradients (the goal is terminal: V = 0 there)",
      ("tests/training/algorithms/test_native.py::test_native_vi_equals_the_torch_path",)),
    M("training", "native-vi-het-fold-unflipped", "dan/training/algorithms/native.c",
      "acc += ld(Mp + (size_t)(t2 * 9 + k) * g.PS + q0 + off_flip[k]);",
      "acc += ld(Mp + (size_t)(t2 * 9 + k) * g.PS + q0 + off_shift[k]);",
      "the fused C VI with per-cell kernels (A4's) gives the torch path's gradients",
      ("tests/training/algorithms/test_native.py::test_native_vi_equals_the_torch_path",)),
    M("training", "native-takes-float64", "dan/training/algorithms/native.py",
      'return all(t.dtype == torch.float32 and t.device.type == "cpu" for t in tensors)',
      'return all(t.dtype in (torch.float32, torch.float64) and t.device.type == "cpu" for t in tensors)',
      "the fused C kernels take float32 CPU tensors only; anything else (float64 gradcheck) takes the torch path",
      ("tests/training/algorithms/test_native.py::test_with_a_compiler_the_kernels_build_and_take_only_float32_cpu_tensors",
       "tests/training/algorithms/test_filter.py::test_gradcheck_fast_rollout")),

    M("training", "native-hfq-no-bptt-cut", "dan/training/algorithms/native.c", "cut_here = t % cut == 0;",
      "cut_here = 0;",
      "B4's whole-batch fused filter + QMDP call is truncated BPTT: no gradient into the belief at a segment start",
      ("tests/training/algorithms/test_fused.py",
       "tests/training/test_e2e.py::test_the_fused_whole_batch_path_gives_the_segment_loop_s_loss_gradients_and_validation")),
    M("training", "native-hfq-q-grad-dropped", "dan/training/algorithms/native.c",
      "for (int i = 0; i < S; i++) ga[i] += w * nxt[i];", "for (int i = 0; i < S; i++) ga[i] += w * nxt[i] * 0.5f;",
      "the fused filter + QMDP call gives the segment loop's gradients (Q's included)",
      ("tests/training/algorithms/test_fused.py::test_fused_trajectories_equal_the_segment_by_segment_reference",)),
    M("training", "ddp-shares-not-balanced", "dan/training/distributed.py",
      "r = min((r for r in range(world) if cnt[r] < cap), key=lambda r: (tot[r], r))",
      "r = min((r for r in range(world) if cnt[r] < cap), key=lambda r: (cnt[r], r))",
      "DDP ranks get whole environments balanced by their real steps",
      ("tests/training/test_distributed.py::test_shard_deals_whole_environments_balanced_by_length_and_masks_an_empty_one",)),
    M("training", "loader-redecodes-each-pass", "dan/datasets/loaders.py", "keep_decoded=not with_image, kind=kind)",
      "keep_decoded=False, kind=kind)",
      "without images each shard is decoded once, not once per pass",
      ("tests/datasets/test_loaders.py::test_without_images_each_shard_is_decoded_once_and_the_order_is_unchanged",)),
    M("training", "train-message-names-a-missing-flag", "dan/training/config.py",
      ' if name in FLAGS else f"{name} (--config FILE)"', "",
      "`danctl train`'s messages name only flags that exist (the other fields are set in --config FILE)",
      ("tests/cli/test_train.py::test_config_messages_name_only_flags_that_exist",)),
    M("training", "train-config-file-wins-over-flag", "dan/training/config.py", "TrainConfig.from_json(fields | given)",
      "TrainConfig.from_json(given | fields)", "a flag given on the command line wins over --config FILE",
      ("tests/cli/test_train.py::test_a_config_file_sets_the_fields_without_a_flag_and_a_flag_wins",)),
    M("training", "task-d-bptt-of-the-others", "dan/training/config.py", '"C": 4, "D": 8}', '"C": 4, "D": 4}',
      "Task D trains with BPTT segments of 8 steps (the paper's), the others 4",
      ("tests/training/test_config.py",)),

    # --- eval: closed-loop evaluation (danctl eval) ---------------------------------------------
    M("eval", "curves-success-upside-down", "dan/eval/curves.py", "y = int(round(height - B - (height - B - T) * s))",
      "y = int(round(T + (height - B - T) * s))", "show curves puts 100 % val success at the top of its scale",
      ("tests/eval/test_curves.py::test_select_s_closed_loop_success_is_drawn_on_its_own_scale",)),
    M("eval", "select-by-validation-loss", "dan/eval/select.py",
      'key = lambda r: (-r["success_rate"], -r["mean_discounted_return"],',
      'key = lambda r: (0, 0,', "select chooses the snapshot that succeeds most in closed loop, not the lowest loss",
      ("tests/eval/test_select.py::test_the_most_successful_snapshot_becomes_best_pt_and_the_loss_s_choice_is_kept",)),
    M("eval", "select-loses-the-loss-choice", "dan/eval/select.py", "if not (run / BEST_LOSS).exists():",
      "if False:", "select keeps the validation loss's choice in best_loss.pt",
      ("tests/eval/test_select.py::test_the_most_successful_snapshot_becomes_best_pt_and_the_loss_s_choice_is_kept",)),
    M("eval", "select-follows-links", "dan/eval/select.py", "if m and entry.is_file(follow_symlinks=False):",
      "if m and entry.is_file():", "a snapshot linked from outside the run is not loaded",
      ("tests/eval/test_select.py::test_refusals_write_nothing",)),
    M("training", "snapshots-not-kept", "dan/training/harness.py", "if self.snapshots and self.writer:",
      "if False:", "train --snapshots keeps every epoch's model",
      ("tests/eval/test_select.py::test_snapshots_are_every_epoch_s_model_and_change_no_weight",)),
    M("eval", "eval-timeout-is-success", "dan/eval/evaluate.py", '"success": bool(eng.terminated[r])',
      '"success": bool(eng.done[r])',
      "success = reached the goal; an episode that runs out of its 238 steps is a failure",
      ("tests/eval/test_evaluate.py::test_stay_never_succeeds_and_earns_exactly_the_step_penalty",)),
    M("eval", "eval-collision-rate-counts-collisions", "dan/eval/metrics.py", "collided = np.asarray(collisions) > 0",
      "collided = np.asarray(collisions)",
      "collision rate = % of episodes with >= 1 collision (not collisions per episode)",
      ("tests/eval/test_metrics.py",)),
    M("eval", "eval-video-belief-walls-bits", "dan/eval/evaluate.py", 'self.filter = SetFilter.of(pomdp, "all")',
      'self.filter = SetFilter.of(pomdp, "walls")',
      "the videos' exact Bayes belief is the expert's set-belief (all-obstacle bits)",
      ("tests/eval/test_evaluate.py::test_exact_belief_is_the_experts_belief_at_every_step_of_the_stored_test500_episodes",)),

    # --- solver: the generic point-based solver (dan/expert/pointbased/) ------------------------
    M("solver", "pointbased-blind-shift-down-only", "dan/expert/pointbased/bounds.py",
      "    return v + float(d.min()) / (1 - g)\n",
      "    return v + min(float(d.min()), 0.0) / (1 - g)\n",
      "the blind α-vectors are shifted by MacQueen's bound up as well as down (aloha.10 starts at 518.4)",
      ("tests/expert/test_pointbased.py::test_blind_alpha_vectors_are_the_blind_policies_values",)),
    M("solver", "pointbased-graph-no-exact-evaluation", "dan/expert/pointbased/graph.py",
      "max_iter: int = 100_000, exact_size: int = 800) -> bool:",
      "max_iter: int = 100_000, exact_size: int = 0) -> bool:",
      "small controllers are evaluated exactly (a linear solve), which closes cycles at γ ~ 1",
      ("tests/expert/test_pointbased.py::test_policy_graph_evaluation_lifts_a_long_horizon_bound_and_keeps_it_achievable",)),
    M("solver", "pointbased-trials-deep-at-gamma-near-one", "dan/expert/pointbased/solver.py",
      "zeta = max(zeta, gamma ** trial_horizon)", "zeta = zeta",
      "trials end within ~30 steps at γ ~ 1 (precision target max(0.9, γ^30) x the gap at b0)",
      ("tests/expert/test_pointbased.py::test_trials_stay_short_at_a_discount_near_one",)),
    M("solver", "pointbased-trials-uncapped", "dan/expert/pointbased/solver.py",
      "    max_depth: int = 40                          # (ours) cap on a trial's depth",
      "    max_depth: int = 200                         # (ours) cap on a trial's depth",
      "trials are capped at 40 steps by default",
      ("tests/expert/test_pointbased.py::test_trials_are_capped_at_max_depth",)),
    M("solver", "pointbased-upper-start-corners-at-b0", "dan/expert/pointbased/tree.py",
      "self.nU.add(min(float(p @ self.corner[idx]), float((p @ self.Qup[idx]).max())))",
      "self.nU.add(float(p @ self.corner[idx]))",
      "a node's upper bound starts at the FIB value of its belief (Hallway2's b0: 0.982, not 1.033)",
      ("tests/expert/test_pointbased.py::test_the_upper_bound_starts_at_the_fib_value_of_the_belief",)),
    M("solver", "pointbased-upper-start-corners-successors", "dan/expert/pointbased/tree.py",
      "start = np.minimum(base, (CB @ self.Qup[Uc]).max(1))", "start = base",
      "successors' upper bounds start at their FIB value, not the corners' interpolation",
      ("tests/expert/test_pointbased.py::test_new_successors_upper_bounds_start_at_their_fib_value",)),
    M("solver", "pointbased-upper-q-stale", "dan/expert/pointbased/tree.py",
      "            if fresh[a]:\n                return qu\n", "            return qu\n",
      "the lazy upper Q refreshes the successors of the best action until it is fresh (exact at the argmax)",
      ("tests/expert/test_pointbased.py::test_the_upper_bound_leaves_the_fib_value_at_a_corner_b0",)),
    M("solver", "pointbased-sawtooth-corners", "dan/expert/pointbased/sawtooth.py",
      "        BQ = B @ self.Qup[Uc]                                            # (n, A): b . Q_a\n"
      "        fib = BQ.max(1)\n        pq, pv = self.pq.a[pid], self.pval.a[pid]\n",
      "        BQ = np.repeat((B @ self.Qup.max(1)[Uc])[:, None], self.A, 1)\n"
      "        fib = np.minimum(BQ.max(1), (B @ self.Qup[Uc]).max(1))\n"
      "        pq, pv = np.repeat(self.pbase.a[pid][:, None], self.A, 1), self.pval.a[pid]\n",
      "the sawtooth bounds the rest of a belief by the FIB planes, not the corners (Hallway2 after 40 trials 0.8877, not 0.8982)",
      ("tests/expert/test_pointbased.py::test_the_sawtooth_over_fib_planes_tightens_hallway2",)),
    M("solver", "pointbased-sawtooth-fib-planes-min", "dan/expert/pointbased/sawtooth.py",
      "                return r * pv[cols] + (BQ[rows] - r[:, None] * pq[cols]).max(-1)\n",
      "                return r * pv[cols] + (BQ[rows] - r[:, None] * pq[cols]).min(-1)\n",
      "the sawtooth over the FIB planes stays an upper bound (Tiger's exact value in the bracket from every belief)",
      ("tests/expert/test_pointbased.py::test_the_sawtooth_over_fib_planes_stays_an_upper_bound",)),
    M("solver", "pointbased-no-deep-trials", "dan/expert/pointbased/solver.py",
      "        z = deep_zeta if deep_every and trials % deep_every == deep_every - 1 else zeta\n",
      "        z = zeta\n",
      "deep_every=32: every 32nd trial aims deeper (ζ = 0.5), Tiger-Grid's upper bound leaves its stall",
      ("tests/expert/test_pointbased.py::test_every_32nd_trial_aims_deeper",)),
    M("solver", "pointbased-sweeps-never-back-off", "dan/expert/pointbased/solver.py",
      "                    sweep_backoff.record(low - pass_low >= 1e-4 * (sv.nU.a[root] - low))\n",
      "                    sweep_backoff.record(True)\n",
      "sweeps back off while the lower bound at b0 stalls (network: 11 sweeps in 400 trials, not 16)",
      ("tests/expert/test_pointbased.py::test_sweeps_back_off_while_the_lower_bound_stalls",)),
    M("solver", "pointbased-native-support-unchecked", "dan/expert/sawtooth.c",
      "        if (cnt != pnsup[j]) continue;\n", "        (void)cnt;\n",
      "the C sawtooth kernel gives the numpy bound (a point whose support leaves the belief's states is skipped)",
      ("tests/expert/test_pointbased.py::test_the_native_sawtooth_is_the_numpy_sawtooth",)),
    M("solver", "solver-options-ignore-named-fields", "dan/expert/pointbased/solver.py",
      "o = dataclasses.replace(options or SolverOptions(), **fields)",
      "o = options if options is not None else SolverOptions(**fields)",
      "a solver setting given by name wins over the SolverOptions given whole",
      ("tests/expert/test_pointbased.py::test_solver_options_given_whole_or_by_name_are_the_same_solve",)),

    # --- scaling: scaling out (danctl gen --executor ray, torchrun train) ---------------------------
    M("scaling", "ray-no-retry", "dan/datasets/ray_exec.py", "MAX_RETRIES = 3 ", "MAX_RETRIES = 0 ",
      "a Ray worker killed mid-shard is retried and the result is still identical",
      ("tests/datasets/test_ray_exec.py::test_a_ray_worker_killed_mid_shard_is_retried_and_the_result_is_identical",)),
    M("scaling", "ray-dead-attempt-temp-left", "dan/datasets/ray_exec.py", "        remove_temps(root, cfg.split_sizes())\n",
      "", "the dead attempt's temp shard is removed when the run ends",
      ("tests/datasets/test_ray_exec.py::test_a_ray_worker_killed_mid_shard_is_retried_and_the_result_is_identical",)),
    M("scaling", "ray-failed-start-daemons-left", "dan/datasets/ray_exec.py",
      "            _stop(child_pids() - before)  # a failed start leaves its daemons running\n", "",
      "a local Ray cluster that does not start in time is one line and leaves no daemons behind",
      ("tests/datasets/test_ray_exec.py::test_a_local_cluster_that_does_not_start_in_time_is_one_line_and_leaves_nothing",)),
    M("scaling", "ray-cluster-after-the-directory", "dan/datasets/generator.py",
      "        with cluster(cfg) as where:\n", "        prepare_dir(cfg)\n        with cluster(cfg) as where:\n",
      "a Ray cluster that cannot be reached writes nothing",
      ("tests/datasets/test_ray_exec.py::test_an_unreachable_address_is_one_line_and_writes_nothing",)),
    M("scaling", "ray-retries-exhausted-traceback", "dan/datasets/ray_exec.py",
      "except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError,",
      "except (ray.exceptions.NodeDiedError,",
      "a shard whose Ray worker dies on every attempt stops the gen with one line (exit 2)",
      ("tests/datasets/test_ray_exec.py::test_a_shard_whose_workers_keep_dying_is_one_line_and_nothing_half_written_is_published",)),
    M("scaling", "ddp-controller-val-not-summed", "dan/training/controllers.py",
      "    tot, steps, correct = dist.sum([tot, steps, correct])\n    return {",
      "    return {",
      "DDP: the C / C* phase's validation is summed over the ranks (metrics equal one process's)",
      ("tests/training/test_distributed.py::test_controller_phase_under_two_process_torchrun_equals_one_process",)),
    M("scaling", "ddp-loss-over-own-steps", "dan/training/loop.py", "call(whole) * world / max(n_real, 1)",
      "call(whole) * world / max(sum(p.steps for p in pieces), 1)",
      "DDP: the loss is divided by the real steps of all ranks (weights equal one process's)",
      ("tests/training/test_distributed.py::test_two_process_torchrun_equals_one_process",)),
    M("scaling", "ddp-no-gradient-sync", "dan/training/distributed.py", "        return lambda fn: ddp(fn)\n",
      "        return lambda fn: fn(net)\n", "DDP: gradients are averaged over the ranks",
      ("tests/training/test_distributed.py::test_two_process_torchrun_equals_one_process",)),

    # --- fidelity: DANs that act like the paper's ---------------------------------------------------
    M("fidelity", "stage-certain-reads-uncertain-expert", "dan/training/archs.py",
      '        return "A" if self.demos == "fully_observed" else None', "        return None",
      "stage 1 (certain initial belief) imitates the fully observed expert from the same starts",
      ("tests/training/test_e2e.py::test_stage_certain_imitates_the_fully_observed_expert_from_the_same_starts",)),
    M("fidelity", "qmdp-reference-is-the-expert", "dan/eval/reference.py", 'return ExpertPolicy(task, expert="qmdp")',
      "return ExpertPolicy(task)", "eval --policy qmdp is QMDP on the exact belief with the true model",
      ("tests/eval/test_evaluate.py::test_qmdp_reference_is_qmdp_on_the_exact_belief_and_the_true_model",)),
    M("fidelity", "het-T-motion-in-the-robot-frame", "dan/training/models/transition.py",
      "bias[a, t, commanded_world()] += MOTION_LOGIT", "bias[a, t, COMMANDED[a][:, None]] += MOTION_LOGIT",
      "the heterogeneous T's motion start is the commanded move in the world frame of each heading",
      ("tests/training/test_models.py::test_the_motion_start_of_a_heterogeneous_T_is_the_free_space_motion_in_every_cell",)),
    M("fidelity", "independent-T-sees-only-the-expert-s-moves", "dan/training/config.py",
      'ind_actions: Literal["all", "taken"] = "all"', 'ind_actions: Literal["all", "taken"] = "taken"',
      "the independent T and R learn every action at the visited states, blocked moves included",
      ("tests/training/test_independent.py::test_independent_T_and_R_recover_the_true_tables",)),
    M("fidelity", "all-action-labels-from-the-task-map", "dan/datasets/loaders.py",
      'step_all_actions(b["occupied"], b["goal"], b["state"])', 'step_all_actions(b["walls"], b["goal"], b["state"])',
      "the all-action labels are the world's answers (its true map), whatever map the task gives",
      ("tests/datasets/test_loaders.py::test_all_action_labels_are_the_world_s_answers_and_hold_the_expert_s",)),
    M("fidelity", "dan-reads-out-the-most-likely-state", "dan/training/dan.py",
      'read = alg.readout_ml(belief) if self.spec.filter == "hf_ml" else alg.readout_bel(belief)',
      "read = alg.readout_ml(belief)", "a B row given the true T, Z and R is QMDP on the exact belief",
      ("tests/training/test_true_models.py",)),
    # --- untrusted: the learning half against run directories, arch files and summaries from elsewhere ---
    M("untrusted", "published-dir-leaves-its-temp", "dan/safeio.py",
      "        shutil.rmtree(tmp, ignore_errors=True)\n        raise\n", "        raise\n",
      "an eval or select that fails midway leaves nothing beside its output",
      ("tests/eval/test_evaluate.py::test_a_failure_midway_leaves_no_output_only_the_finished_batches_to_resume",)),
    M("untrusted", "journal-any-identity", "dan/eval/journal.py",
      "            if read_json(ident_path, \"partial eval's identity\") != ident:\n",
      "            if False:\n", "a killed eval's episodes are resumed only by an eval of the same policy and settings",
      ("tests/eval/test_journal.py::test_another_setting_refuses_the_journal_and_restart_discards_it",)),
    M("training", "fingerprint-holds-stats", "dan/training/rundir.py", '    info.pop("stats", None)\n', "",
      "a dataset checked or generated again keeps its fingerprint, so its runs still resume",
      ("tests/training/test_rundir.py::test_dataset_fingerprint",
       "tests/training/test_train.py::test_a_regenerated_or_rechecked_dataset_keeps_its_runs")),
    M("training", "legacy-fingerprint-refused", "dan/training/runner.py",
      "data_aliases=(legacy,)", "data_aliases=()",
      "a run that recorded the manifest's raw sha256 still resumes on its dataset",
      ("tests/training/test_train.py::test_a_regenerated_or_rechecked_dataset_keeps_its_runs",)),
    M("eval", "journal-not-resumed", "dan/eval/evaluate.py",
      "todo = [p for p in order if jr is None or p not in jr.done]", "todo = list(order)",
      "a killed eval's finished episodes are not evaluated again",
      ("tests/eval/test_journal.py::test_a_killed_eval_resumes_where_it_stopped_and_publishes_the_uninterrupted_result",)),
    M("eval", "journal-kept-after-publishing", "dan/eval/evaluate.py",
      "            if jr is not None:\n                journal.discard(out)\n", "",
      "a finished eval removes its journal",
      ("tests/eval/test_journal.py::test_a_killed_eval_resumes_where_it_stopped_and_publishes_the_uninterrupted_result",)),
    M("untrusted", "safeio-follows-links", "dan/safeio.py", 'flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) |',
      "flags = os.O_RDONLY |", "a link inside a run directory is refused, not followed",
      ("tests/eval/test_untrusted_inputs.py::test_a_linked_run_file_is_refused_not_followed",)),
    M("untrusted", "arch-id-any-path", "dan/training/archs.py", "not ID_PATTERN.fullmatch(s.id)", "not s.id.strip()",
      "an arch file's id cannot put the run directory outside runs/",
      ("tests/training/test_untrusted_inputs.py::test_an_arch_id_that_leaves_the_runs_directory_is_refused",)),
    M("untrusted", "table-counts-twice", "dan/eval/table.py", "        if key not in seen:\n", "        if True:\n",
      "one summary reached by two paths is one seed in the table",
      ("tests/eval/test_untrusted_inputs.py::test_one_summary_given_twice_counts_once",)),
    M("untrusted", "run-dir-unlocked", "dan/training/rundir.py", "            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)\n",
      "            pass\n", "two trainers cannot run in one run directory",
      ("tests/training/test_untrusted_inputs.py::test_a_second_trainer_in_the_same_directory_is_refused",)),
    M("untrusted", "best-pt-unpacked-size-unchecked", "dan/training/checkpoint.py", "    if total > limit:\n",
      "    if False:\n", "a small deflated best.pt that unpacks to far more than the model is refused",
      ("tests/eval/test_untrusted_inputs.py::test_a_deflated_best_pt_that_unpacks_to_far_more_than_the_model_is_refused",)),
    # --- reproduce: the results table as one resumable command (danctl reproduce) --------------------
    M("reproduce", "full-independent-uncapped", "dan/reproduce/plan.py",
      "        s = dataclasses.replace(s, max_epochs=INDEPENDENT_CAP)\n", "        pass\n",
      "the full profile caps the independently trained models (their early stop never fires)",
      ("tests/reproduce/test_plan.py::test_full_scale_trains_a_and_b_at_the_paper_s_scale_and_caps_image_rows_on_a_cpu",)),
    M("reproduce", "plan-reused-row-left-out", "dan/reproduce/plan.py",
      "for _, dep in spec.reused)", "for _, dep in ())",
      "a row that reuses another's run brings that run in, placed before it (B1 before C1, D5 before D7, D6 before D8)",
      ("tests/reproduce/test_plan.py::test_a_row_that_reuses_another_brings_it_in_first",
       "tests/reproduce/test_plan.py::test_every_reused_run_comes_first_and_each_vision_cnn_is_trained_once_per_seed")),
    M("reproduce", "plan-vision-trained-by-every-row", "dan/reproduce/plan.py",
      "first = vdir is not None and vdir not in vision_owner", "first = vdir is not None",
      "the shared vision CNN is trained once per task and seed, by the first run that needs it",
      ("tests/reproduce/test_plan.py::test_every_reused_run_comes_first_and_each_vision_cnn_is_trained_once_per_seed",)),
    M("reproduce", "finished-row-trained-again", "dan/reproduce/run.py",
      "        if st.evaluated_here and evaluated(st, cfg.eval_envs):\n            log(", "        if False:\n            log(",
      "a row trained and evaluated in an earlier sitting is skipped",
      ("tests/cli/test_reproduce.py::test_a_plan_finished_over_two_sittings_skips_what_is_done",)),
    M("reproduce", "half-trained-row-not-resumed", "dan/reproduce/run.py",
      'resume=(step.out / "config.json").is_file(),', "resume=False,",
      "after a kill mid-plan the row that was training resumes from its run directory",
      ("tests/reproduce/test_plan.py::test_a_run_directory_with_a_config_resumes_and_an_empty_place_starts_fresh",)),
    M("reproduce", "estimate-ignores-measurements", "dan/reproduce/estimate.py",
      "rate = rates.get((spec.task, ph.kind, ph.name))", "rate = None",
      "the dry run's estimates come from the throughput measured in run directories",
      ("tests/reproduce/test_plan.py::test_estimates_use_the_throughput_measured_in_run_directories",)),
    M("reproduce", "estimate-rates-keyed-by-stage-name", "dan/reproduce/estimate.py",
      "rate = rates.get((spec.task, ph.kind, ph.name))",
      "rate = next((v for (tk, _, n), v in rates.items() if (tk, n) == (spec.task, ph.name)), None)",
      "a measured rate is a phase kind's: U-A's stage is not timed by A4's of the same name",
      ("tests/reproduce/test_plan.py::test_estimates_use_the_throughput_measured_in_run_directories",)),
    M("reproduce", "u-a-uncapped-on-a-cpu", "dan/reproduce/plan.py",
      "    if encodes_map_per_step(spec) and device != \"cuda\":\n", "    if False:\n",
      "U-A, whose CNN encodes the map every step, trains capped on a CPU",
      ("tests/reproduce/test_plan.py::test_u_a_trains_capped_on_a_cpu_as_the_image_rows_and_to_its_early_stop_on_a_gpu",)),
    M("reproduce", "contrast-holds-on-the-means", "dan/eval/contrasts.py",
      "return self.dan_ci[0] > self.twin_ci[1]", "return self.dan_success > self.twin_success",
      "a contrast holds only beyond both 95 % intervals",
      ("tests/reproduce/test_plan.py::test_contrast_intervals_resample_environments_not_seeds",)),
    M("reproduce", "contrast-seeds-not-resampled", "dan/eval/contrasts.py",
      "    return by_seed[seed_idx, np.arange(len(env_idx))[:, None]].mean(-1)", "    return by_seed.mean(0)",
      "the contrasts' intervals resample each row's seeds, so one bad training widens them",
      ("tests/eval/test_contrasts.py::test_one_bad_training_widens_the_interval_instead_of_vanishing_into_the_pooled_mean",)),
    M("reproduce", "contrast-unpaired", "dan/eval/contrasts.py",
      "        mb[lo:hi] = _draws(b, idx, ", "        mb[lo:hi] = _draws(b, env_rng.integers(len(envs), size=idx.shape), ",
      "the contrasts' difference is paired: both rows get the same drawn worlds",
      ("tests/eval/test_contrasts.py::test_the_difference_is_paired_over_environments",)),
    M("reproduce", "contrast-seeds-as-more-worlds", "dan/eval/contrasts.py",
      "idx = env_rng.integers(len(envs), size=(hi - lo, len(envs)))",
      "idx = env_rng.integers(len(envs), size=(hi - lo, len(envs) * len(a)))",
      "the contrasts' intervals resample whole environments (seeds in the same worlds are not more evidence)",
      ("tests/eval/test_contrasts.py::test_three_identical_seeds_are_no_more_evidence_than_one",)),
    M("reproduce", "table-range-of-one-end", "dan/eval/table.py",
      'row[key + "_range"] = [float(min(v)), float(max(v))]', 'row[key + "_range"] = [float(min(v)), float(min(v))]',
      "a row of several seeds gives its range over seeds",
      ("tests/eval/test_table.py::test_seeds_of_a_row_give_mean_sd_and_range",)),
    M("reproduce", "block-stale-unseen", "dan/reproduce/blocks.py",
      "        if have != _strip_blank(want):", "        if False:",
      "danctl table --check finds a block that no longer says what its runs say",
      ("tests/reproduce/test_blocks.py",)),
    M("reproduce", "block-metadata-compared", "dan/reproduce/blocks.py",
      "        if body and _is_metadata(body[0]):", "        if False:",
      "the same runs on another day, commit or machine are not a stale block",
      ("tests/reproduce/test_blocks.py::test_a_block_is_written_between_its_markers_and_found_stale_when_its_runs_change",)),
    M("reproduce", "block-eats-the-page", "dan/reproduce/blocks.py",
      "(lines[j + 1:] if j is not None else lines[i + 1:])", "[]",
      "writing a block leaves the rest of the page alone",
      ("tests/reproduce/test_blocks.py::test_a_block_is_written_between_its_markers_and_found_stale_when_its_runs_change",)),
    M("reproduce", "reproduce-device-unchecked", "dan/reproduce/run.py",
      "        if self.device not in get_args(Device):", "        if False:",
      "reproduce's --device is one of auto, cpu, cuda",
      ("tests/cli/test_reproduce.py::test_the_flag_defaults_and_choices_are_the_config_s",)),
    M("reproduce", "table-without-device", "dan/eval/runs.py",
      '"reference": False, "device": device,', '"reference": False, "device": None,',
      "each row of the table says the device it trained on",
      ("tests/cli/test_reproduce.py::test_a_plan_finished_over_two_sittings_skips_what_is_done",)),
    # --- ecosystem: the env, exports, logs and videos as the field's tools use them ----------------
    M("ecosystem", "env-info-claims-episode", "dan/eval/env.py", '"episode_index": self.episode.copy()',
      '"episode": self.episode.copy()', "the env runs under Gymnasium's RecordEpisodeStatistics",
      ("tests/eval/test_gym_wrappers.py::test_record_episode_statistics_counts_each_episode",)),
    M("ecosystem", "env-no-max-episode-steps", "dan/eval/env.py", "max_episode_steps=MAX_STEPS,", "",
      "the registration has max_episode_steps=238",
      ("tests/eval/test_gym_wrappers.py::test_registration_follows_gymnasiums_conventions",)),
    M("ecosystem", "env-success-on-truncation", "dan/eval/env.py", '"is_success": self.terminated.copy()',
      '"is_success": self.done.copy()', "info['is_success'] is whether the goal was reached",
      ("tests/eval/test_gym_wrappers.py",)),
    M("ecosystem", "video-mpeg4-part2", "dan/eval/video.py", 'FOURCC = "vp09"', 'FOURCC = "mp4v"',
      "evaluation videos are VP9 WebM", ("tests/eval/test_evaluate.py::test_video_is_written",)),
    M("ecosystem", "export-goal-swapped", "dan/datasets/export.py", '"goal": np.asarray(goal, np.int64),',
      '"goal": np.asarray(goal, np.int64)[::-1],', "the export's obs are what the env observes",
      ("tests/eval/test_export_rollouts.py::test_export_replays_in_the_env_its_env_args_build",)),
    M("ecosystem", "export-no-valid-mask", "dan/datasets/export.py", 'MASK_NAMES = {"val": ("valid", "val")}',
      'MASK_NAMES = {"val": ("val",)}', "the validation mask is robomimic's valid",
      ("tests/datasets/test_export.py::test_hdf5_export_robomimic_layout",)),
    M("ecosystem", "lerobot-index-per-episode", "dan/datasets/lerobot.py", '"index": np.arange(index, index + T)',
      '"index": np.arange(T)', "LeRobot's index is the global frame row",
      ("tests/datasets/test_lerobot_export.py::test_lerobot_export_is_a_v3_dataset_of_the_same_frames",)),
    M("ecosystem", "train-no-epoch-line", "dan/training/harness.py", "            self.rd.epoch_line(row)\n",
      "            pass\n", "train prints one line per epoch",
      ("tests/training/test_logging.py::test_one_line_per_epoch_and_tensorboard_events",)),
    M("ecosystem", "train-no-tensorboard", "dan/training/rundir.py",
      '        if tensorboard and importlib.util.find_spec("tensorboard") is not None:',
      '        if False:', "train writes TensorBoard events whenever tensorboard is installed",
      ("tests/training/test_logging.py::test_one_line_per_epoch_and_tensorboard_events",)),
    M("ecosystem", "typer-hook-ungated", "dan/cli/common.py", "TYPER_TESTED = ((0, 12), (0, 30))",
      "TYPER_TESTED = ((0, 0), (99, 0))", "typer's help hook is patched on tested versions only",
      ("tests/test_private_apis.py::test_typer_help_hook_applies_on_the_tested_versions_only",)),
    M("ecosystem", "zarr-loop-wrong", "dan/datasets/writer.py", "    return _zarr_sync(_running_loop())\n",
      "    return asyncio.new_event_loop()\n", "zarr's loop is found through its public sync",
      ("tests/test_private_apis.py::test_zarr_loop_is_the_loop_zarr_runs_on",)),
    M("untrusted", "pool-worker-outlives-an-early-kill", "dan/procs.py", "        os._exit(1)\n", "        pass\n",
      "killing eval's parent, even while its workers start, leaves no worker or resource tracker",
      ("tests/test_procs.py::test_killing_only_eval_s_parent_takes_its_workers_and_tracker_along_and_the_next_eval_cleans_up",)),
    M("untrusted", "loader-workers-outlive-train", "dan/training/harness.py",
      "num_workers=self.workers, worker_init_fn=init)", "num_workers=self.workers)",
      "train's loader workers die with it, by SIGKILL too",
      ("tests/test_procs.py::test_train_s_loader_workers_die_with_it_by_sigkill",)),
    M("untrusted", "pomdp-wildcard-rewards-expanded", "dan/expert/pomdp_io.py",
      "c = size((a, A), (s, S)) if isinstance(s2, slice) and isinstance(o, slice) else n", "c = n",
      "a classic file with wildcard reward lines (Tag, 870 states) reads and solves",
      ("tests/expert/test_pomdp_io.py::test_a_classic_file_with_wildcard_rewards_reads_and_solves",)),
    M("untrusted", "pomdp-dense-reward-table-uncounted", "dan/expert/pomdp_io.py", "    if expanded > work_left:\n",
      "    if False:\n", "reward lines that fill the dense (A, S, S, O) table are bounded before allocation",
      ("tests/expert/test_pomdp_io.py::test_reward_lines_over_s_prime_and_o_are_counted_as_the_dense_table_they_fill",)),

    # --- layout: the imports of dan go one way, in no circle (tests/test_layering.py) ---------------
    M("layout", "loop-imports-a-phase", "dan/training/loop.py", "from dan.training.schedule import EarlyStopping\n",
      "from dan.training.schedule import EarlyStopping\nfrom dan.training import e2e  # noqa: F401\n",
      "the shared training loop imports no phase (no circle in dan/)",
      ("tests/test_layering.py::test_the_modules_of_dan_import_each_other_in_no_circle",
       "tests/test_layering.py::test_the_never_rules_hold")),
    M("layout", "eval-reads-the-dataset", "dan/eval/runs.py", "from dan.sim import task_spec\n",
      "from dan.sim import task_spec\nfrom dan.datasets.schema import render_settings  # noqa: F401\n",
      "eval needs no dataset: a run's config.json holds what eval reads",
      ("tests/test_layering.py::test_the_never_rules_hold",)),
    M("layout", "private-name-across-modules", "dan/training/e2e.py",
      "from dan.training.policy import EpisodeContext, observations, shift_actions",
      "from dan.training.policy import EpisodeContext, _lift, observations, shift_actions",
      "no module takes another's private name",
      ("tests/test_layering.py::test_no_private_name_is_imported_from_another_module",)),
]
AREAS = tuple(dict.fromkeys(m.area for m in MUTATIONS))


# --- running -------------------------------------------------------------------------------------

def _copy_repo(dst: Path) -> None:
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".pytest_cache")
    for name in COPIED:
        src = REPO / name
        if src.is_dir():
            shutil.copytree(src, dst / name, ignore=ignore)
        elif src.exists():
            shutil.copy2(src, dst / name)


def stale(m: Mutation, root: Path = REPO) -> str | None:
    """None if ``m.old`` occurs exactly once in its file and every selected test exists, else why
    the entry is stale (the code or the tests moved)."""
    p = root / m.file
    if not p.is_file():
        return f"STALE ({m.file} missing)"
    k = p.read_text().count(m.old)
    if k != 1:
        return f"STALE (old text found {k} times)"
    for t in m.tests:
        path, _, name = t.partition("::")
        if not (root / path).exists():
            return f"STALE (test {path} missing)"
        if name and not re.search(rf"^\s*def {re.escape(name.split('[')[0])}\(", (root / path).read_text(), re.M):
            return f"STALE (test {t} missing)"
    return None


def _pytest(copy: Path, tests: list[str], marks: str, first_only: bool, timeout: float,
            xml: Path) -> tuple[int | None, list[str]]:
    """(pytest's exit code or None on timeout, failing test ids)."""
    env = {**os.environ, "PYTHONPATH": str(copy), "PYTHONDONTWRITEBYTECODE": "1"}
    env.setdefault("MUJOCO_GL", "egl")
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", marks, f"--junit-xml={xml}",
           *(["-x"] if first_only else []), *tests]
    try:
        rc = subprocess.run(cmd, cwd=copy, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            timeout=timeout).returncode
    except subprocess.TimeoutExpired:
        return None, []
    failed = []
    if xml.exists():
        for case in ET.parse(xml).iter("testcase"):
            if case.find("failure") is not None or case.find("error") is not None:
                cls = case.get("classname", "")
                path = cls.replace(".", "/") + ".py" if cls else ""
                failed.append(f"{path}::{case.get('name')}" if path else case.get("name", "?"))
        xml.unlink()
    return rc, failed


def run(mutations: list[Mutation], first_only: bool, timeout: float, verbose: bool = True) -> list[Outcome]:
    outcomes = []
    with tempfile.TemporaryDirectory(prefix="dan-mutations-") as tmp:
        copy = Path(tmp) / "repo"
        _copy_repo(copy)
        xml = Path(tmp) / "junit.xml"
        for m in mutations:
            why = stale(m, copy)
            if why:
                outcomes.append(Outcome(m, why))
                continue
            path = copy / m.file
            original = path.read_text()
            path.write_text(original.replace(m.old, m.new))
            t0 = time.perf_counter()
            try:
                rc, failed = _pytest(copy, list(m.tests), m.marks, first_only, timeout, xml)
            finally:
                path.write_text(original)
            o = Outcome(m, "", failed, time.perf_counter() - t0)
            if rc is None:
                o.status = f"TIMEOUT ({timeout:.0f} s)"
            elif rc == 1 and failed:
                o.status = "caught"
            elif rc == 0:
                o.status = "NOT CAUGHT"
            else:
                o.status = f"ERROR (pytest exit {rc})"
            outcomes.append(o)
            if verbose:
                print(f"  {m.name}: {o.status} in {o.seconds:.0f} s", file=sys.stderr, flush=True)
        # A test only catches a break if it passes without it.
        catchers = sorted({t for o in outcomes if o.status == "caught" for t in o.failed})
        if catchers:
            rc, failing_clean = _pytest(copy, catchers, "", False, timeout * 2, xml)
            for o in outcomes:
                bad = [t for t in o.failed if t in failing_clean]
                if o.status == "caught" and (rc is None or bad):
                    o.status = "FAILS UNMUTATED: " + ", ".join(bad or ["(timeout)"])
    return outcomes


def table(outcomes: list[Outcome]) -> str:
    rows = ["| area | deliberate break | claim | caught by |", "|---|---|---|---|"]
    for o in outcomes:
        m = o.mutation
        caught = ", ".join(f"`{t.removeprefix('tests/')}`" for t in o.failed) if o.status == "caught" else f"**{o.status}**"
        rows.append(f"| {m.area} | `{m.name}` ({m.file}) | {m.claim} | {caught} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", help="comma-separated mutation names")
    ap.add_argument("--area", action="append", help="only this area's mutations (repeatable): " + ", ".join(AREAS))
    ap.add_argument("--all-failures", action="store_true", help="run each selection to the end (default: stop at "
                                                                 "the first failing test)")
    ap.add_argument("--timeout", type=float, default=600, help="seconds per mutation")
    ap.add_argument("--list", action="store_true", help="print the mutations and whether each is stale; run nothing")
    a = ap.parse_args(argv)
    sel = MUTATIONS
    if a.only:
        names = a.only.split(",")
        unknown = sorted(set(names) - {m.name for m in MUTATIONS})
        if unknown:
            ap.error(f"unknown mutation(s): {', '.join(unknown)}")
        sel = [m for m in sel if m.name in names]
    if a.area:
        sel = [m for m in sel if m.area in a.area]
    assert len({m.name for m in MUTATIONS}) == len(MUTATIONS), "mutation names must be unique"
    if a.list:
        for m in sel:
            print(f"{m.area:<10} {m.name:<32} {stale(m) or 'ok':<28} {m.claim}")
        return 1 if any(stale(m) for m in sel) else 0
    t0 = time.perf_counter()
    outcomes = run(sel, first_only=not a.all_failures, timeout=a.timeout)
    print(table(outcomes))
    bad = [o for o in outcomes if o.status != "caught"]
    print(f"\n{len(outcomes) - len(bad)} of {len(outcomes)} breaks caught in {time.perf_counter() - t0:.0f} s"
          + (f"; NOT OK: {', '.join(o.mutation.name for o in bad)}" if bad else ""))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
