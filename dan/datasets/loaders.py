"""PyTorch datasets over a danctl dataset.

``TrajectorySegments`` (e2e regime): each item is a batch of whole trajectories of one task,
padded to a multiple of the BPTT segment length; :func:`segments` cuts it into consecutive
segments from each trajectory's first step (only the first carries the initial belief).
One item holds every segment of its batch, so ``DataLoader(num_workers>0)`` can never
interleave segments of different batches.

Step t of a trajectory: the robot is in ``state[t]``, observes ``bits_*[t]`` / ``image[t]``
there, and the expert takes ``action[t]`` (with ``action_values[t]``), reaching
``next_state[t]``; ``unexpected[t]`` marks Task D's x10 loss-weight steps.

``IndependentTuples`` (independent regime): batches of labelled per-step tuples —
``vision`` (image -> bits), ``Z`` (state, bits, map), ``T`` (s, a, s', map), ``R`` (s, a, r, map).

Both read lazily and chunk-aware: shards are split among DataLoader workers, each worker
decodes a few whole shards at a time (its chunk cache) and draws its batches from them, so
every compressed chunk is decoded once per epoch instead of once per sample. Use
``DataLoader(ds, batch_size=None, num_workers=k)``; call ``set_epoch(e)`` before each epoch.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from dan.datasets.reader import DatasetReader
from dan.errors import DanError
from dan.sim.pomdp import step_all_actions
from dan.sim.tasks import task_spec

STEP_KEYS = ("state", "action", "reward", "collided", "next_state", "bits_all", "bits_walls", "action_values",
             "unexpected")


# Decoded shards a stream without images keeps across passes (ours): a B row trains ~100 passes
# over the same ~0.2 GB of decoded trajectories, and decoding them again each pass was ~15 % of
# its training step. Bounded: shards beyond this many bytes are evicted oldest first.
KEEP_DECODED_BYTES = 1 << 30


class _ShardCache:
    """Per-process LRU of decoded shard blocks: (split, shard, kind) -> arrays; at most
    ``capacity`` blocks and (beyond the newest one) ``max_bytes``."""

    def __init__(self, reader: DatasetReader, capacity: int, max_bytes: int | None = None):
        self.reader, self.capacity, self.max_bytes = reader, max(1, capacity), max_bytes
        self._lru: OrderedDict[tuple, dict[str, np.ndarray]] = OrderedDict()
        self._bytes: dict[tuple, int] = {}

    def get(self, split: str, shard: int, kind: str, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
        key = (split, shard, kind, keys)
        if key in self._lru:
            self._lru.move_to_end(key)
            return self._lru[key]
        r = self.reader
        block = {k: r.read(split, shard, f"{kind}/data/{k}") for k in keys}
        block["episode_ends"] = r.read(split, shard, f"{kind}/meta/episode_ends")
        block["episode_env"] = r.read(split, shard, f"{kind}/meta/episode_env")
        block["episode_traj"] = r.read(split, shard, f"{kind}/meta/episode_traj")
        for k in ("occupied", "walls", "goal", "init_belief", "env_index"):
            block[f"env_{k}"] = r.read(split, shard, f"envs/{k}")
        self._lru[key] = block
        self._bytes[key] = sum(v.nbytes for v in block.values())
        while len(self._lru) > self.capacity or (self.max_bytes is not None and len(self._lru) > 1
                                                  and sum(self._bytes.values()) > self.max_bytes):
            old, _ = self._lru.popitem(last=False)
            del self._bytes[old]
        return block


class _ShardStream(IterableDataset):
    """Common machinery: this worker's shards, in an epoch-seeded order, a few at a time."""

    def __init__(self, root: str | Path, split: str, task: str, batch_size: int, shuffle: bool, seed: int,
                 shards_in_memory: int, verify: bool, envs: int | None = None, keep_decoded: bool = False,
                 kind: str | None = None):
        if batch_size < 1:
            raise DanError(f"batch_size must be >= 1, got {batch_size}")
        if envs is not None and envs < 1:
            raise DanError(f"envs must be >= 1, got {envs}")
        self.reader = DatasetReader(root, verify=verify)
        self.rows = self.reader.episode_rows(split, task, kind)  # validates split, task and kind
        self.spec = task_spec(task)
        self.split, self.task, self.kind = split, task, kind or self.spec.traj_kind
        self.batch_size, self.shuffle, self.seed = batch_size, shuffle, seed
        self.shards_in_memory, self.epoch = shards_in_memory, 0
        self.shards = self.reader.shards_of(split)
        if not self.shards:
            raise DanError(f"{self.reader.root}: split {split!r} has no shards")
        # envs: only the first N environments of the split (whole shards, the last one filtered).
        self.envs = envs
        if envs is not None:
            n_env = int(self.reader.info["splits"][split]["n_envs"])
            if envs > n_env:
                raise DanError(f"{self.reader.root}: split {split!r} has {n_env} environments, asked for {envs}")
            starts = {s["shard"]: s["env_start"] for s in self.reader.info["shards"] if s["split"] == split}
            self.shards = [s for s in self.shards if starts[s] < envs]
            self.rows = self.rows[self.reader.episodes["env"][self.rows] < envs]
        # keep_decoded: every shard stays decoded across passes (up to KEEP_DECODED_BYTES); the
        # order of batches is the same either way (it depends on shards_in_memory only).
        self.keep_decoded = keep_decoded
        self._cache: _ShardCache | None = None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _rng(self, worker: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.epoch, worker])

    def _my_shards(self) -> tuple[list[int], int]:
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        order = list(self.shards)
        if self.shuffle:
            order = list(np.random.default_rng([self.seed, self.epoch]).permutation(order))
        return [int(s) for s in order[wid::nw]], wid

    def _cache_get(self, shard: int, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
        if self._cache is None:
            self._cache = (_ShardCache(self.reader, len(self.shards), KEEP_DECODED_BYTES) if self.keep_decoded
                           else _ShardCache(self.reader, self.shards_in_memory))
        return self._cache.get(self.split, shard, self.kind, keys)

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_cache"] = None
        return d


class TrajectorySegments(_ShardStream):
    """Batches of whole trajectories of ``task`` (A, B, C or D) for truncated BPTT.

    ``kind``: read another stored trajectory kind of the same starts through the task's map
    (e.g. "A", the fully observed expert's, for a curriculum stage with a certain initial belief:
    every kind stores both bit variants). ``images``: decode images (default: when the task
    observes them; a stage on ground-truth bits needs none)."""

    def __init__(self, root: str | Path, split: str = "train", task: str = "B", batch_size: int = 100, *,
                 segment_len: int, shuffle: bool = True, seed: int = 0, drop_last: bool = False,
                 shards_in_memory: int = 2, verify: bool = True, bucket: bool = False, envs: int | None = None,
                 group_envs: bool = False, kind: str | None = None, images: bool | None = None):
        spec = task_spec(task)
        with_image = spec.needs_images if images is None else bool(images)
        # Without images a split's decoded trajectories are small: decode each shard once, not once per pass.
        super().__init__(root, split, task, batch_size, shuffle, seed, shards_in_memory, verify, envs,
                         keep_decoded=not with_image, kind=kind)
        if bucket and group_envs:
            raise DanError("bucket and group_envs are exclusive (an environment's trajectories differ in length)")
        self.bucket = bucket  # batch trajectories of similar length (less padding; batch order still shuffled)
        # Keep an environment's trajectories together (shuffled by environment): a batch of 100 then
        # holds 20 maps instead of ~75, and everything that depends only on the map (Q, T kernels,
        # Z's map features) is computed once per map.
        self.group_envs = group_envs
        self.segment_len = segment_len  # the trainer's BPTT length (dan.training.config): batches pad to it
        if not isinstance(segment_len, int) or self.segment_len < 1:
            raise DanError(f"segment_len must be >= 1, got {segment_len}")
        self.drop_last = drop_last
        self.with_image = with_image
        if self.with_image and not self.reader.has_images(self.kind):
            raise DanError(f"{self.reader.root} has no images for its {self.kind} trajectories "
                           f"(generated with --no-images?); task {task} needs them")
        self.keys = STEP_KEYS + (("image",) if self.with_image else ())

    def __len__(self) -> int:
        n = len(self.rows)
        return n // self.batch_size if self.drop_last else -(-n // self.batch_size)

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        shards, wid = self._my_shards()
        rng = self._rng(wid)
        pending: list[dict] = []  # episodes as views into decoded shard blocks
        for i in range(0, len(shards), self.shards_in_memory):
            for s in shards[i:i + self.shards_in_memory]:
                pending += self._episodes(self._cache_get(s, self.keys))
            if self.shuffle:
                pending = [pending[j] for j in rng.permutation(len(pending))]
            if self.group_envs:  # stable: environments in their shuffled order of first appearance
                rank: dict[int, int] = {}
                for ep in pending:
                    rank.setdefault(int(ep["env"]), len(rank))
                pending.sort(key=lambda ep: (rank[int(ep["env"])], int(ep["traj"])))
            B = self.batch_size
            n_full = len(pending) // B
            if self.bucket:  # stable sort after the shuffle: ties stay in random order
                pending.sort(key=lambda ep: len(ep["action"]))
            batches = [pending[j * B:(j + 1) * B] for j in range(n_full)]
            pending = pending[n_full * B:]
            for j in (rng.permutation(n_full) if self.bucket and self.shuffle else range(n_full)):
                yield self._collate(batches[j])
        if pending and not self.drop_last:
            yield self._collate(pending)

    def _episodes(self, b: dict[str, np.ndarray]) -> list[dict]:
        out, a = [], 0
        for e, z in enumerate(b["episode_ends"]):
            j, k = int(b["episode_env"][e]), int(b["episode_traj"][e])
            if self.envs is not None and b["env_env_index"][j] >= self.envs:
                a = int(z)
                continue
            ep = {key: b[key][a:int(z)] for key in self.keys}
            ep.update(init_belief=b["env_init_belief"][j, k], occupied=b["env_occupied"][j], walls=b["env_walls"][j],
                      goal=b["env_goal"][j], env=b["env_env_index"][j], traj=np.int64(k))
            out.append(ep)
            a = int(z)
        return out

    def _collate(self, eps: list[dict]) -> dict[str, torch.Tensor]:
        L = self.segment_len
        lengths = np.array([len(ep["action"]) for ep in eps])
        T = int(-(-lengths.max() // L) * L)  # padded to whole segments
        out: dict[str, torch.Tensor] = {}
        for k in self.keys:
            ref = eps[0][k]
            arr = np.zeros((len(eps), T, *ref.shape[1:]), dtype=ref.dtype)
            for j, ep in enumerate(eps):
                arr[j, :len(ep[k])] = ep[k]
            out[k] = torch.from_numpy(arr.astype(np.int64) if k in ("state", "next_state", "action") else arr)
        out["mask"] = torch.from_numpy(np.arange(T)[None, :] < lengths[:, None])
        out["length"] = torch.from_numpy(lengths)
        for k in ("init_belief", "occupied", "walls", "goal", "env", "traj"):
            out[k] = torch.from_numpy(np.stack([ep[k] for ep in eps]))
        out["map"] = self.spec.robot_map(out["occupied"], out["walls"])  # the map the task gives the robot
        return out


def segments(batch: dict[str, torch.Tensor], segment_len: int) -> Iterator[dict[str, torch.Tensor]]:
    """Consecutive BPTT segments of ``segment_len`` steps (the trainer's BPTT length, the one its
    :class:`TrajectorySegments` pads to) of a batch, from the first step.

    Step tensors become (B, L, ...); ``first`` is True only for segment 0, which alone carries
    ``init_belief``; ``mask`` is False on padding after a trajectory's end. The trainer
    carries (detached) belief and LSTM state from one segment to the next.
    """
    L = int(segment_len)
    if L < 1:
        raise DanError(f"segment_len must be >= 1, got {segment_len}")
    T = batch["mask"].shape[1]
    per_traj = ("occupied", "walls", "map", "goal", "env", "traj", "length")
    step_keys = [k for k in batch if k not in per_traj + ("init_belief",)]
    for i, t0 in enumerate(range(0, T, L)):
        seg = {k: batch[k][:, t0:t0 + L] for k in step_keys}
        seg.update({k: batch[k] for k in per_traj})
        seg["first"] = i == 0
        seg["t0"] = t0
        if i == 0:
            seg["init_belief"] = batch["init_belief"]
        yield seg


class _Lazy:
    """Rows of ``table[index]`` without materialising it: ``_Lazy(t, i)[rows] == t[i[rows]]``."""

    def __init__(self, table: np.ndarray, index: np.ndarray):
        self.table, self.index = table, index

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, rows) -> np.ndarray:
        return self.table[self.index[rows]]


TUPLE_KINDS = {
    "vision": ("image", "bits_all", "bits_walls"),
    "Z": ("state", "bits_all", "bits_walls"),
    "T": ("state", "action", "next_state"),
    "R": ("state", "action", "reward"),
}


class IndependentTuples(_ShardStream):
    """Shuffled batches of per-step labelled tuples for the independent regime.

    ``kind``: "vision" -> image, bits_all, bits_walls; "Z" -> state, bits, maps; "T" -> s, a,
    s', maps; "R" -> s, a, r, maps and goal. Maps are the env's ``occupied`` and ``walls``.
    ``task`` picks which trajectories supply the tuples (default B/C's; vision needs C or D).

    ``all_actions`` (T and R): each tuple also carries the world's answer to every action at
    its state, ``next_state_all`` and ``reward_all`` (B, A), from the env's true map
    (``dan.sim.step_all_actions``). The expert never collides, so its own tuples never show a
    blocked move.
    """

    def __init__(self, root: str | Path, kind: str, split: str = "train", task: str | None = None,
                 batch_size: int = 256, shuffle: bool = True, seed: int = 0, drop_last: bool = False,
                 shards_in_memory: int = 2, verify: bool = True, envs: int | None = None,
                 all_actions: bool = False):
        if kind not in TUPLE_KINDS:
            raise DanError(f"unknown tuple kind {kind!r}; choose one of {', '.join(TUPLE_KINDS)}")
        if all_actions and kind not in ("T", "R"):
            raise DanError(f"all_actions labels T and R tuples, not {kind!r} tuples")
        task = task or ("C" if kind == "vision" else "B")
        super().__init__(root, split, task, batch_size, shuffle, seed, shards_in_memory, verify, envs)
        if kind == "vision" and not self.spec.needs_images:
            raise DanError(f"task {task} stores no images; vision tuples come from task C or D")
        if kind == "vision" and not self.reader.has_images(self.kind):
            raise DanError(f"{self.reader.root} has no images for task {task} (generated with --no-images?)")
        self.tuple_kind, self.drop_last, self.all_actions = kind, drop_last, all_actions
        self.keys = TUPLE_KINDS[kind]

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        shards, wid = self._my_shards()
        rng = self._rng(wid)
        carry: dict[str, np.ndarray] | None = None
        for i in range(0, len(shards), self.shards_in_memory):
            # Parts are views of decoded shard blocks; batches gather rows from them, so the
            # pool is never concatenated (for images that would double the worker's memory).
            parts = [self._part(self._cache_get(s, self.keys)) for s in shards[i:i + self.shards_in_memory]]
            if carry is not None:
                parts.append(carry)
            sizes = np.array([len(p[self.keys[0]]) for p in parts])
            starts = np.concatenate([[0], np.cumsum(sizes)])
            n = int(starts[-1])
            order = rng.permutation(n) if self.shuffle else np.arange(n)
            full = n // self.batch_size * self.batch_size
            for j in range(0, full, self.batch_size):
                yield self._to_torch(self._label(self._gather(parts, starts, order[j:j + self.batch_size])))
            carry = self._gather(parts, starts, order[full:]) if full < n else None
        if carry is not None and not self.drop_last:
            yield self._to_torch(self._label(carry))

    def _label(self, b: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if self.all_actions:
            nxt, _, reward = step_all_actions(b["occupied"], b["goal"], b["state"])
            if self.tuple_kind == "T":
                b["next_state_all"] = nxt
            else:
                b["reward_all"] = reward.astype(b["reward"].dtype)
        return b

    def _part(self, b: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        env_of_step = np.repeat(b["episode_env"], np.diff(np.concatenate([[0], b["episode_ends"]])))
        keep = slice(None)
        if self.envs is not None:  # steps of envs beyond the first N (the last shard only); a copy
            keep = np.flatnonzero(b["env_env_index"][env_of_step] < self.envs)
            env_of_step = env_of_step[keep]
        part = {k: b[k][keep] for k in self.keys}
        if self.tuple_kind != "vision":
            for k in ("occupied", "walls", "goal"):  # per-step maps, gathered lazily per batch
                part[k] = _Lazy(b[f"env_{k}"], env_of_step)
        return part

    @staticmethod
    def _gather(parts: list[dict], starts: np.ndarray, idx: np.ndarray) -> dict[str, np.ndarray]:
        which = np.searchsorted(starts, idx, side="right") - 1
        out = {}
        for k in parts[0]:
            pieces = [parts[p][k][idx[which == p] - starts[p]] for p in range(len(parts))]
            merged = np.concatenate(pieces)
            # Undo the grouping by part so rows follow ``idx`` (the shuffled order).
            pos = np.concatenate([np.flatnonzero(which == p) for p in range(len(parts))])
            res = np.empty_like(merged)
            res[pos] = merged
            out[k] = res
        return out

    @staticmethod
    def _to_torch(d: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        return {k: torch.from_numpy(v.astype(np.int64) if k in ("state", "next_state", "next_state_all", "action") else v)
                for k, v in d.items()}
