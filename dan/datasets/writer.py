"""Writing and publishing whole shards: temp dir -> write -> verify -> checksum -> rename -> marker.

Only one process ever writes a given shard, and only into its own temp directory, so no two
writers touch one zarr shard file. A shard counts as finished exactly when its done marker
exists; the marker is written (atomically) after the verified directory has been renamed into
place, so a kill at any moment leaves at worst an unmarked directory, which resume redoes.
"""

from __future__ import annotations

import asyncio
import errno
import hashlib
import json
import os
import shutil
import socket
import time
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec
from zarr.core.sync import sync as _zarr_sync

from dan.datasets.schema import (EPISODE_META, IMAGE_FEATURE, SCHEMA_VERSION, TMP_PREFIX, Feature, chunk_rows,
                                 done_path, env_features, shard_path, step_features)
from dan.errors import DanError


async def _await_others() -> None:
    me = asyncio.current_task()
    while others := [t for t in asyncio.all_tasks() if t is not me]:
        await asyncio.gather(*others, return_exceptions=True)  # also marks their exceptions seen


def _quiet_unretrieved_oserrors(loop: asyncio.AbstractEventLoop, context: dict) -> None:
    # A sibling of an already-raised store failure; the caller got the first one, and every shard is
    # read back before publishing, so nothing is lost by not logging the rest at garbage collection.
    if isinstance(context.get("exception"), OSError) and "never retrieved" in context.get("message", ""):
        return
    loop.default_exception_handler(context)


async def _running_loop() -> asyncio.AbstractEventLoop:
    return asyncio.get_running_loop()


def zarr_loop() -> asyncio.AbstractEventLoop:
    """zarr's event loop (the one its store calls run on), found by running a coroutine there
    through ``zarr.core.sync.sync`` rather than through a private function."""
    return _zarr_sync(_running_loop())


def _settle_zarr_io() -> None:
    """Wait until zarr's event-loop thread has no task left.

    zarr runs one store call as many tasks; when one fails (disk full), the call raises at once while
    its siblings keep writing, so removing the temp dir under them would let them re-create it.
    """
    _zarr_sync(_await_others())


def feature_for(path: str, n: int) -> Feature:
    """The schema entry of an array path inside a shard group."""
    name = path.rsplit("/", 1)[-1]
    if path.startswith("envs/"):
        return env_features(n, 1, 1, 1)[name]  # only dtype and codec are read from it
    if name == "image":
        return IMAGE_FEATURE
    if "/meta/" in path:
        return EPISODE_META[name]
    return step_features(n)[name]


def _create(group: zarr.Group, path: str, n_rows: int, item_shape: tuple[int, ...], dtype: np.dtype,
            feature: Feature) -> zarr.Array:
    rows = chunk_rows(Feature(str(np.dtype(dtype)), item_shape, ""), max(1, n_rows))
    shard_rows = -(-max(1, n_rows) // rows) * rows  # one shard file holds the whole array
    return group.create_array(path, shape=(n_rows, *item_shape), dtype=dtype, chunks=(rows, *item_shape),
                              shards=(shard_rows, *item_shape),
                              compressors=BloscCodec(cname="zstd", clevel=feature.clevel, shuffle=feature.shuffle),
                              fill_value=0)


def _write_array(group: zarr.Group, path: str, data: np.ndarray, feature: Feature) -> None:
    arr = _create(group, path, data.shape[0] if data.ndim else 0, data.shape[1:], data.dtype, feature)
    arr[...] = data


SLAB_CHUNKS = 8  # chunks per streamed write (~8 MB of images)


def _write_pieces(group: zarr.Group, path: str, pieces: list[np.ndarray], feature: Feature) -> list[tuple]:
    """Stream a list of row blocks into one array, releasing each block once written.

    Writes go in chunk-aligned slabs, so memory stays at one slab plus the compressed shard,
    never the whole uncompressed array. Returns (start, stop, sha256) per slab for verification.
    """
    n = sum(len(p) for p in pieces)
    arr = _create(group, path, n, pieces[0].shape[1:], pieces[0].dtype, feature)
    slab_rows = arr.chunks[0] * SLAB_CHUNKS
    buf = np.empty((slab_rows, *pieces[0].shape[1:]), pieces[0].dtype)
    digests, start, fill = [], 0, 0
    pieces.reverse()  # pop from the end: O(1)
    while pieces:
        piece = pieces.pop()
        while len(piece):
            take = min(len(piece), slab_rows - fill)
            buf[fill:fill + take] = piece[:take]
            piece, fill = piece[take:], fill + take
            if fill == slab_rows or (not pieces and not len(piece)):
                arr[start:start + fill] = buf[:fill]
                digests.append((start, start + fill, hashlib.sha256(buf[:fill].tobytes()).hexdigest()))
                start, fill = start + fill, 0
    assert start == n
    return digests


def _verify_array(arr: zarr.Array, want: np.ndarray, what: str) -> None:
    """Fresh read equals what we meant to write; chunk-sized blocks keep memory low."""
    if arr.dtype != want.dtype or tuple(arr.shape) != want.shape:
        raise RuntimeError(f"{what} has {arr.dtype} {arr.shape}, expected {want.dtype} {want.shape}")
    step = max(1, arr.chunks[0]) if want.ndim else 1
    for i in range(0, max(1, want.shape[0]) if want.ndim else 1, step):
        got, exp = (arr[i:i + step], want[i:i + step]) if want.ndim else (arr[...], want)
        if not np.array_equal(got, exp, equal_nan=want.dtype.kind == "f"):
            raise RuntimeError(f"{what} did not read back equal (rows {i}..{i + step})")


def tree_checksum(root: Path) -> tuple[str, int, int]:
    """(sha256 hex, total bytes, file count) over every file under ``root``, in sorted order."""
    h = hashlib.sha256()
    total = count = 0
    entries = list(Path(root).rglob("*"))
    for p in entries:  # a link could make the checksum (and later reads) cover files outside the shard
        if p.is_symlink():
            raise DanError(f"{root}: {p.relative_to(root).as_posix()} is a symbolic link; a shard holds only "
                           f"its own files")
    files = sorted(p for p in entries if p.is_file())
    for p in files:
        rel = p.relative_to(root).as_posix().encode()
        data = p.read_bytes()
        h.update(len(rel).to_bytes(8, "little") + rel + len(data).to_bytes(8, "little"))
        h.update(data)
        total += len(data)
        count += 1
    return h.hexdigest(), total, count


def write_json_atomic(path: Path, obj: dict) -> None:
    """Temp file + fsync + rename: readers see the old file or the whole new one."""
    path = Path(path)
    tmp = path.with_name(f"{TMP_PREFIX}{path.name}.{os.getpid()}")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _fsync_tree(root: Path) -> None:
    for p in sorted(Path(root).rglob("*")):
        if p.is_file():
            fd = os.open(p, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


def publish_shard(root: Path, split: str, index: int, arrays: dict[str, np.ndarray | list[np.ndarray]],
                  attrs: dict, marker: dict) -> dict:
    """Write one shard whole, verify it reads back equal, then publish it. Returns the marker.

    An array given as a list of row blocks is streamed (and the list emptied as it is written).
    """
    root = Path(root)
    final = root / shard_path(split, index)
    # Host and pid: on a cluster (Ray) two attempts at one shard may run on two nodes at once.
    tmp = final.with_name(f"{TMP_PREFIX}{final.stem}-{socket.gethostname()}-{os.getpid()}.zarr")
    n = int(attrs["grid"])
    loop = zarr_loop()
    if loop.get_exception_handler() is None:
        loop.set_exception_handler(_quiet_unretrieved_oserrors)
    try:
        shutil.rmtree(tmp, ignore_errors=True)
        group = zarr.open_group(str(tmp), mode="w", zarr_format=3, attributes=attrs)
        streamed = {}
        for path in sorted(arrays):
            if isinstance(arrays[path], list):
                streamed[path] = _write_pieces(group, path, arrays[path], feature_for(path, n))
            else:
                _write_array(group, path, arrays[path], feature_for(path, n))
        # Verify before publishing: a fresh read of every array equals what we meant to write.
        check = zarr.open_group(str(tmp), mode="r")
        for path in sorted(arrays):
            what = f"shard {split}/{index}: array {path}"
            if path in streamed:
                for a, b, digest in streamed[path]:
                    if hashlib.sha256(check[path][a:b].tobytes()).hexdigest() != digest:
                        raise RuntimeError(f"{what} did not read back equal (rows {a}..{b})")
            else:
                _verify_array(check[path], arrays[path], what)
        digest, nbytes, nfiles = tree_checksum(tmp)
        _fsync_tree(tmp)
        if final.exists():  # an unmarked leftover of a killed run
            shutil.rmtree(final)
        os.rename(tmp, final)
        marker = {**marker, "schema_version": list(SCHEMA_VERSION), "split": split, "shard": index,
                  "path": final.relative_to(root).as_posix(), "sha256": digest, "bytes": nbytes, "files": nfiles}
        write_json_atomic(root / done_path(split, index), marker)
        return marker
    except BaseException as e:
        _settle_zarr_io()
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(e, OSError) and (e.errno in (errno.ENOSPC, errno.EDQUOT) or "No space left" in str(e)):
            raise DanError(f"disk full while writing shard {split}/{index} under {root}; free space and rerun "
                           f"the same command to resume") from None
        raise
def remove_stale(root: Path, p: Path) -> None:
    """Remove a stale temp or unfinished shard; one line if something keeps writing into it."""
    for attempt in range(5):
        try:
            if p.is_symlink() or not p.is_dir():
                p.unlink(missing_ok=True)  # a link is removed, never followed
            else:
                shutil.rmtree(p)
            return
        except FileNotFoundError:
            return
        except OSError:  # ENOTEMPTY: a dying writer's last files arrived while we removed it
            time.sleep(0.2 * (attempt + 1))
    raise DanError(f"cannot remove {p.relative_to(root).as_posix()} under {root}: another process keeps "
                   f"writing into it; stop it and rerun the same command")


