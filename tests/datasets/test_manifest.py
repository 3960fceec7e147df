"""Property-based fuzzing of the manifest and index reader: whatever meta/info.json or
index/episodes.parquet hold, opening, summarising and checking the dataset gives a result or one
DanError line, never another exception, within a set time and memory. Uses hypothesis (a test
extra; docs/reliability.md)."""

from __future__ import annotations

import copy
import json
import resource
import shutil
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dan.datasets import DatasetReader, check_dataset, dataset_info
from dan.datasets.manifest import validate_manifest
from dan.datasets.schema import EPISODES_INDEX_PATH, INFO_PATH
from dan.errors import DanError

MAX_SECONDS = 10.0      # per example, with room for a busy 2-core machine (a sound check of the toy dataset: ~1 s)
MAX_RSS_GROWTH_MB = 512

FUZZ = settings(deadline=None, derandomize=True, database=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                          HealthCheck.too_slow])

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=True) | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12)


def _paths(obj, prefix=()):
    """Every (key path) into a JSON tree."""
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, prefix + (i,))


@st.composite
def mutated_manifests(draw, info: dict):
    """A sound manifest with 1-3 of its fields deleted, retyped or replaced by arbitrary JSON."""
    info = copy.deepcopy(info)
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(info) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = info
        for k in path[:-1]:
            parent = parent[k]
        old = parent[path[-1]]
        action = draw(st.sampled_from(["delete", "replace", "nudge"]))
        if action == "delete":
            del parent[path[-1]]
        elif action == "nudge" and type(old) is int:
            parent[path[-1]] = old + draw(st.sampled_from([-10**12, -1, 1, 10**12]))
        else:
            parent[path[-1]] = draw(json_values)
    return info


def _within_limits(fn) -> None:
    """Run ``fn``: it returns, or raises one one-line DanError; bounded time and memory."""
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.process_time()                   # CPU time: a loaded machine does not fail it
    try:
        fn()
    except DanError as e:
        assert "\n" not in str(e) and str(e), repr(e)
    assert time.process_time() - t0 < MAX_SECONDS
    assert (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024 < MAX_RSS_GROWTH_MB


@pytest.fixture
def fuzz_root(sim_dataset):
    return sim_dataset, json.loads((sim_dataset / INFO_PATH).read_text())


def test_sound_manifest_validates(fuzz_root):
    root, info = fuzz_root
    validate_manifest(info, str(root))


def test_fuzz_manifest_in_memory(fuzz_root):
    root, info = fuzz_root

    @settings(FUZZ, max_examples=100)
    @given(mutated_manifests(info))
    def run(m):
        _within_limits(lambda: validate_manifest(m, str(root)))
    run()


def test_fuzz_manifest_on_disk(fuzz_root):
    """The whole read path: open, info, check (check only runs far when the manifest was accepted)."""
    root, info = fuzz_root
    original = (root / INFO_PATH).read_bytes()

    @settings(FUZZ, max_examples=20)
    @given(mutated_manifests(info))
    def run(m):
        (root / INFO_PATH).write_text(json.dumps(m))
        try:
            _within_limits(lambda: (dataset_info(root), check_dataset(root, progress=False)))
        finally:
            (root / INFO_PATH).write_bytes(original)
    run()


def test_fuzz_manifest_bytes(fuzz_root):
    root, _ = fuzz_root
    original = (root / INFO_PATH).read_bytes()

    @settings(FUZZ, max_examples=40)
    @given(st.one_of(st.binary(max_size=200), st.integers(1, 100_000).map(lambda d: b"[" * d + b"]" * d),
                     st.binary(max_size=64).map(lambda b: original[:len(original) // 2] + b)))
    def run(raw):
        (root / INFO_PATH).write_bytes(raw)
        try:
            _within_limits(lambda: DatasetReader(root))
        finally:
            (root / INFO_PATH).write_bytes(original)
    run()


def test_fuzz_episode_index(fuzz_root, tmp_path):
    """Edited index cells (extreme values, nulls, another type): refused or harmless, never a crash."""
    root, _ = fuzz_root
    table = pq.read_table(root / EPISODES_INDEX_PATH)
    shutil.copy(root / EPISODES_INDEX_PATH, tmp_path / "orig.parquet")
    columns = table.column_names

    @settings(FUZZ, max_examples=40)
    @given(st.sampled_from(columns), st.integers(0, table.num_rows - 1),
           st.one_of(st.none(), st.integers(-2**31, 2**31 - 1), st.sampled_from(["train", "val", "BC", "X", ""])),
           st.booleans())
    def run(col, row, value, retype):
        vals = table.column(col).to_pylist()
        typ = table.schema.field(col).type
        if retype or (value is not None and not _fits(value, typ)):
            typ = pa.string() if isinstance(value, str) else pa.int64()
            vals = [None if v is None else (str(v) if typ == pa.string() else _as_int(v)) for v in vals]
        vals[row] = value if value is None or _fits(value, typ) else None
        i = columns.index(col)
        pq.write_table(table.set_column(i, pa.field(col, typ), pa.array(vals, typ)), root / EPISODES_INDEX_PATH)
        try:
            def read_all():
                ds = DatasetReader(root)
                ds.episodes
                for split in ds.info["splits"]:
                    for shard in ds.shards_of(split):
                        for kind in ("A", "BC", "D"):
                            ds.shard_rows(split, shard, kind)
                dataset_info(root)
            _within_limits(read_all)
        finally:
            shutil.copy(tmp_path / "orig.parquet", root / EPISODES_INDEX_PATH)
    run()


def _fits(value, typ: pa.DataType) -> bool:
    if isinstance(value, str):
        return typ == pa.string()
    if pa.types.is_integer(typ):
        return np.iinfo(typ.to_pandas_dtype()).min <= value <= np.iinfo(typ.to_pandas_dtype()).max
    return pa.types.is_floating(typ)


def _as_int(v) -> int:
    try:
        return int(v)
    except (TypeError, ValueError):
        return 0
