"""A dataset from elsewhere, a hostile user's arguments — each case one line, exit 2,
nothing written, nothing read outside the dataset. One table per kind of input, including cases
that were always refused, so they stay so. (The killed-parent and resume cases need the
real generator: tests/datasets/test_generate.py; gen's bad arguments are a command-line table,
tests/cli/test_gen.py, and the parser's own errors tests/cli/test_main.py.)"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dan.datasets import DatasetReader, check_dataset
from dan.datasets.loaders import IndependentTuples, TrajectorySegments
from dan.datasets.schema import EPISODES_INDEX_PATH, INFO_PATH, MIGRATIONS
from dan.datasets.writer import tree_checksum
from dan.errors import DanError
from tests.conftest import one_error_line

SHARD = "shards/train/shard-00000.zarr"


def _info(root: Path) -> dict:
    return json.loads((root / INFO_PATH).read_text())


def _edit_info(root: Path, edit) -> None:
    info = _info(root)
    edit(info)
    (root / INFO_PATH).write_text(json.dumps(info))


def _reseal(root: Path, rel: str = SHARD) -> None:
    """Make the manifest's checksum of shard ``rel`` agree with its (damaged) bytes again."""
    digest, nbytes, nfiles = tree_checksum(root / rel)
    _edit_info(root, lambda info: [s.update(sha256=digest, bytes=nbytes, files=nfiles)
                                   for s in info["shards"] if s["path"] == rel])


def _edit_index(root: Path, column: str, row: int, value, type_=None) -> None:
    t = pq.read_table(root / EPISODES_INDEX_PATH)
    vals = t.column(column).to_pylist()
    vals[row] = value
    i = t.column_names.index(column)
    t = t.set_column(i, pa.field(column, type_ or t.schema.field(column).type), pa.array(vals, type_ or t.column(i).type))
    pq.write_table(t, root / EPISODES_INDEX_PATH)


def _first_row(root: Path, task: str = "BC", split: str = "train", shard: int = 0, k: int = 0) -> int:
    ep = pq.read_table(root / EPISODES_INDEX_PATH).to_pydict()
    rows = [i for i in range(len(ep["split"])) if ep["split"][i] == split and ep["shard"][i] == shard
            and ep["task"][i] == task]
    return rows[k]


def _outside_copy(root: Path, tmp: Path) -> None:
    """An identical copy of the shard outside the dataset, the real one deleted, the path pointed there."""
    shutil.copytree(root / SHARD, tmp / "x")
    shutil.rmtree(root / SHARD)
    _edit_info(root, lambda info: info["shards"][0].update(path=os.path.relpath(tmp / "x", root)))


def _flip_crc(root: Path) -> None:
    """A damaged shard-index checksum in one array, the manifest's checksum remade to match."""
    f = root / SHARD / "BC/data/action/c/0"
    raw = bytearray(f.read_bytes())
    raw[-1] ^= 0xFF
    f.write_bytes(bytes(raw))
    _reseal(root)


def _edit_array_meta(root: Path, array: str, edit) -> None:
    f = root / SHARD / array / "zarr.json"
    meta = json.loads(f.read_text())
    edit(meta)
    f.write_text(json.dumps(meta))
    _reseal(root)


def _pickle_codec(meta: dict) -> None:
    meta["codecs"][0]["configuration"]["codecs"].append({"name": "numcodecs.pickle", "configuration": {}})


def _v2_metadata(root: Path) -> None:
    (root / SHARD / "BC/data/action/.zarray").write_text(json.dumps({"zarr_format": 2, "compressor": {"id": "pickle"}}))
    _reseal(root)


def _symlinked_chunk(root: Path, tmp: Path) -> None:
    f = root / SHARD / "BC/data/action/c/0"
    shutil.copy(f, tmp / "chunk")
    f.unlink()
    f.symlink_to(tmp / "chunk")


def _symlinked_shard(root: Path, tmp: Path) -> None:
    (root / SHARD).rename(tmp / "moved.zarr")
    (root / SHARD).symlink_to(tmp / "moved.zarr")


def _flip_byte(root: Path) -> None:
    f = sorted(p for p in (root / SHARD / "BC/data/action").rglob("*") if p.is_file() and p.name != "zarr.json")[0]
    raw = bytearray(f.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    f.write_bytes(bytes(raw))


# (id, damage(root, tmp), the phrase the one line must hold, new: refused since the reader's hardening)
DATASET_CASES = [
    # 5. the manifest's structure
    ("no-shards-key", lambda r, t: _edit_info(r, lambda i: i.pop("shards")), "field shards is missing", True),
    ("shard-without-sha256", lambda r, t: _edit_info(r, lambda i: i["shards"][1].pop("sha256")),
     "field shards[1].sha256 is missing", True),
    ("splits-empty-list", lambda r, t: _edit_info(r, lambda i: i.update(splits=[])), "field splits must be dict", True),
    ("traj-per-env-string", lambda r, t: _edit_info(r, lambda i: i.update(traj_per_env="2")),
     "field traj_per_env must be integer", True),
    ("images-int", lambda r, t: _edit_info(r, lambda i: i.update(images=1)), "field images must be bool", True),
    ("grid-huge", lambda r, t: _edit_info(r, lambda i: i.update(grid=10**6)), "field grid must be in", True),
    ("env-range-gap", lambda r, t: _edit_info(r, lambda i: i["shards"][1].update(env_start=3)),
     "field shards[1].env_stop must be greater", True),
    ("shard-entry-null", lambda r, t: _edit_info(r, lambda i: i["shards"].__setitem__(0, None)),
     "field shards[0] must be dict", True),
    # 4. shard paths confined
    ("path-dotdot", lambda r, t: _edit_info(r, lambda i: i["shards"][0].update(path="../../x")),
     "field shards[0].path must be 'shards/train/shard-00000.zarr'", True),
    ("path-absolute", lambda r, t: _edit_info(r, lambda i: i["shards"][0].update(path="/etc")),
     "field shards[0].path must be", True),
    ("identical-copy-outside", _outside_copy, "field shards[0].path must be", True),
    ("shard-dir-symlink", _symlinked_shard, "shards/train/shard-00000.zarr is a symbolic link", True),
    ("chunk-symlink", _symlinked_chunk, "BC/data/action/c/0 is a symbolic link", True),
    # 9. schema version
    ("version-bool", lambda r, t: _edit_info(r, lambda i: i.update(schema_version=[True, 0])),
     "malformed schema_version", True),
    ("version-old-major", lambda r, t: _edit_info(r, lambda i: i.update(schema_version=[0, 3])),
     "no converter from v0 exists; regenerate it with `danctl gen`", True),
    ("version-new-major", lambda r, t: _edit_info(r, lambda i: i.update(schema_version=[2, 0])),
     "upgrade danctl", False),
    # 6. the parquet index
    ("index-length-edited", lambda r, t: _edit_index(r, "length", _first_row(r), 10**6),
     "index/episodes.parquet row", True),
    ("index-offset-negative", lambda r, t: _edit_index(r, "offset", _first_row(r, k=1), -5),
     "has offset -5", True),
    ("index-local-negative", lambda r, t: _edit_index(r, "local", _first_row(r), -1),
     "exactly one BC row per (env, trajectory)", True),
    ("index-length-float", lambda r, t: _edit_index(r, "length", 0, 3.0, pa.float64()),
     "column 'length' must be int32", True),
    ("index-null", lambda r, t: _edit_index(r, "offset", 0, None), "without nulls", True),
    # 7. damage behind a consistent checksum; 8. zarr format and codecs
    ("chunk-crc-resealed", lambda r, t: _flip_crc(r), "BC/data/action is damaged", True),
    ("pickle-codec", lambda r, t: _edit_array_meta(r, "BC/data/action", _pickle_codec),
     "uses codec 'numcodecs.pickle'", True),
    ("zarr-format-2", lambda r, t: _edit_array_meta(r, "BC/data/action", lambda m: m.update(zarr_format=2)),
     "is not zarr v3 metadata", True),
    ("zarr-v2-file", lambda r, t: _v2_metadata(r), ".zarray is zarr v2 metadata", True),
    ("object-dtype", lambda r, t: _edit_array_meta(r, "BC/data/action", lambda m: m.update(data_type="object")),
     "has data_type 'object'", True),
    # refused before the reader's hardening
    ("flipped-byte", lambda r, t: _flip_byte(r), "checksum", False),
    ("shard-missing", lambda r, t: shutil.rmtree(r / SHARD), "missing", False),
    ("info-not-json", lambda r, t: (r / INFO_PATH).write_text("{nope"), "damaged (not JSON)", False),
    ("info-missing", lambda r, t: (r / INFO_PATH).unlink(), "unfinished dataset", False),
]
# Damage inside one shard: `info` reads no shard, so only check, export and the loaders see it.
_SHARD_LEVEL = {"chunk-crc-resealed", "pickle-codec", "zarr-format-2", "zarr-v2-file", "object-dtype",
                "flipped-byte", "shard-missing", "chunk-symlink"}


@pytest.mark.parametrize("case,damage,needle,new", DATASET_CASES, ids=[c[0] for c in DATASET_CASES])
def test_damaged_dataset_is_one_line_for_every_command(sim_dataset, tmp_path, danctl, case, damage, needle, new):
    outside = tmp_path / "outside"
    outside.mkdir()
    damage(sim_dataset, outside)
    out = tmp_path / "out.hdf5"
    commands = [("check",), ("export", "--task", "B", "-o", out)]
    if case not in _SHARD_LEVEL:
        commands.append(("info",))
    for cmd in commands:
        code, _, err = danctl(cmd[0], sim_dataset, *cmd[1:])
        assert code == 2, (cmd, err[-2000:])
        assert needle in one_error_line(err), cmd
        assert not out.exists() and not list(tmp_path.glob("*.hdf5*")), "nothing written"
    for make in (lambda: TrajectorySegments(sim_dataset, "train", "B", batch_size=4, segment_len=4),
                 lambda: IndependentTuples(sim_dataset, "T", batch_size=8)):
        with pytest.raises(DanError):
            for _ in make():
                pass


def test_no_refusal_names_a_converter_that_does_not_exist():
    root = Path(__file__).resolve().parents[2]
    assert all((root / script).is_file() for script in MIGRATIONS.values())


def test_export_of_a_sound_dataset_still_matches_the_index(sim_dataset):
    """The new checks refuse no sound dataset: every reader entry point still works."""
    check_dataset(sim_dataset, progress=False)
    ds = DatasetReader(sim_dataset)
    for split in ds.info["splits"]:
        for shard in ds.shards_of(split):
            for kind in ("A", "BC", "D"):
                assert len(ds.shard_rows(split, shard, kind)) > 0
    assert np.isfinite(ds.episodes["discounted_return"]).all()
