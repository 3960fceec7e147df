"""Opening a dataset: manifest + version check, parquet index, verified lazy shard access."""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import zarr

from dan.datasets.schema import (CONFIG_PATH, ENVS_INDEX_PATH, EPISODES_INDEX_PATH, INFO_PATH, TASK_TO_KIND,
                                 check_compatible)
from dan.datasets.writer import tree_checksum
from dan.errors import DanError


class DatasetReader:
    """A finished dataset. Shards are checksummed once per process before first use."""

    def __init__(self, root: str | Path, verify: bool = True):
        self.root = Path(root)
        self.verify = verify
        if not self.root.is_dir():
            raise DanError(f"dataset directory {self.root} does not exist")
        info_file = self.root / INFO_PATH
        if not info_file.is_file():
            if (self.root / CONFIG_PATH).is_file():
                raise DanError(f"{self.root} is an unfinished dataset (no {INFO_PATH}); rerun the same "
                               f"`danctl gen` command to finish it")
            raise DanError(f"{self.root} is not a danctl dataset (no {INFO_PATH})")
        try:
            self.info = json.loads(info_file.read_text())
        except (OSError, ValueError):
            raise DanError(f"{self.root}/{INFO_PATH} is damaged (not JSON); run `danctl check {self.root}`") from None
        check_compatible(self.info, str(self.root))
        self._shards = {(s["split"], s["shard"]): s for s in self.info["shards"]}
        self._verified: set[tuple[str, int]] = set()

    # --- index ------------------------------------------------------------------------
    def _table(self, rel: str) -> dict[str, np.ndarray]:
        try:
            t = pq.read_table(self.root / rel)
        except (OSError, ValueError) as e:  # pyarrow raises ArrowInvalid (a ValueError) on damage
            raise DanError(f"{self.root}/{rel} is missing or damaged ({type(e).__name__}); run `danctl check`") from None
        return {c: t.column(c).to_numpy(zero_copy_only=False) for c in t.column_names}

    @cached_property
    def episodes(self) -> dict[str, np.ndarray]:
        """index/episodes.parquet as columns."""
        return self._table(EPISODES_INDEX_PATH)

    @cached_property
    def envs(self) -> dict[str, np.ndarray]:
        return self._table(ENVS_INDEX_PATH)

    def episode_rows(self, split: str, task: str) -> np.ndarray:
        """Row numbers in ``episodes`` of (split, task), in storage order."""
        if split not in self.info["splits"]:
            raise DanError(f"unknown split {split!r}; this dataset has {', '.join(self.info['splits'])}")
        if task not in TASK_TO_KIND:
            raise DanError(f"unknown task {task!r}; choose A, B, C or D")
        ep = self.episodes
        return np.flatnonzero((ep["split"] == split) & (ep["task"] == TASK_TO_KIND[task]))

    def shards_of(self, split: str) -> list[int]:
        return sorted(i for s, i in self._shards if s == split)

    # --- shards -----------------------------------------------------------------------
    def verify_shard(self, split: str, index: int) -> None:
        """Raise DanError unless the shard's bytes match the manifest checksum."""
        entry = self._shards.get((split, index))
        if entry is None:
            raise DanError(f"{self.root}: no shard {split}/{index} in the manifest")
        path = self.root / entry["path"]
        if not path.is_dir():
            raise DanError(f"{self.root}: shard {entry['path']} is missing; run `danctl check {self.root}`")
        digest, _, _ = tree_checksum(path)
        if digest != entry["sha256"]:
            raise DanError(f"{self.root}: shard {entry['path']} is corrupted (checksum mismatch); "
                           f"delete it and its .done.json and rerun `danctl gen` to rebuild it")

    def shard(self, split: str, index: int) -> zarr.Group:
        """The shard's zarr group (read-only), verified on first access in this process."""
        key = (split, index)
        if self.verify and key not in self._verified:
            self.verify_shard(split, index)
            self._verified.add(key)
        try:
            return zarr.open_group(str(self.root / self._shards[key]["path"]), mode="r")
        except Exception as e:  # zarr raises several types on damaged metadata
            raise DanError(f"{self.root}: shard {split}/{index} cannot be opened ({type(e).__name__}); "
                           f"run `danctl check`") from None

    def read(self, split: str, index: int, path: str, sl: slice | None = None) -> np.ndarray:
        """One array (or a row slice of it) of a shard, as numpy."""
        g = self.shard(split, index)
        try:
            arr = g[path]
            return arr[...] if sl is None else arr[sl]
        except KeyError:
            raise DanError(f"{self.root}: shard {split}/{index} has no array {path!r}") from None
        except DanError:
            raise
        except Exception as e:
            raise DanError(f"{self.root}: shard {split}/{index} array {path} is damaged ({type(e).__name__}); "
                           f"run `danctl check`") from None

    def has_images(self, kind: str) -> bool:
        return kind in self.info.get("image_kinds", [])

    def __getstate__(self):  # DataLoader workers re-verify in their own process
        d = dict(self.__dict__)
        d["_verified"] = set()
        return d


def open_dataset(root: str | Path, verify: bool = True) -> DatasetReader:
    return DatasetReader(root, verify=verify)
