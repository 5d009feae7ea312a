"""The content-addressed stage cache (DESIGN §5).

Layout under the cache directory::

    objects/<stage>/<key>/        a committed entry: one file/dir per output + meta.json
    tmp/<stage>-<key>-<host>-<pid>-<rand>/   an entry being written (holds .lock, flock'ed by its writer)
    locks/<key>.lock              per-entry compute lock (flock)

Commit protocol: outputs are written into a fresh tmp dir, the metadata record
(meta.json) is written last, then the tmp dir is renamed into ``objects/`` with
one atomic ``os.replace``. An entry therefore exists exactly when its directory
with its record exists; a crash at any instant leaves at most a tmp dir, which the
next run removes (only when no live writer holds its lock).

Concurrency (two ``lampflow run`` on one cache): safe by construction *and* locked.
Safe, because entries are immutable and their content is a function of the key
(whichever writer's rename wins, the entry is complete and correct; the loser
discards its copy). Locked, because a writer holds ``locks/<key>.lock``
(``fcntl.flock``) while computing, so a second run waits for the entry instead of
computing it twice. flock works between processes of one host and over NFS
(emulated by fcntl byte-range locks on Linux).
"""
from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import io
import json
import os
import secrets
import shutil
import socket
import threading
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pandas as pd

from .artifacts import ArrayTree, to_jsonable

META = "meta.json"
DROPPED = "dropped.json"   # outputs of an entry deleted after use (drop_after_use)


def canonical_json(obj: Any) -> str:
    return json.dumps(to_jsonable(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def digest_json(obj: Any) -> str:
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def dir_bytes(root: str | Path) -> int:
    """Bytes of the regular files under ``root`` (0 if it does not exist). os.scandir, not
    Path.rglob: a 600-frame lab cache holds 42k files, whose rglob walk was 4.8 s of a 9.8 s
    warm rerun (the timing report walks it on every run)."""
    total, stack = 0, [os.fspath(root)]
    while stack:
        try:
            it = os.scandir(stack.pop())
        except (FileNotFoundError, NotADirectoryError):
            continue
        with it:
            for e in it:
                if e.is_dir(follow_symlinks=False):
                    stack.append(e.path)
                elif e.is_file(follow_symlinks=False):
                    total += e.stat(follow_symlinks=False).st_size
    return total


class Cache:
    """A stage cache rooted at ``root`` (created on first write)."""

    def __init__(self, root: str | Path):
        self.root = Path(root).resolve()

    # --- paths -------------------------------------------------------------------------
    def entry_dir(self, stage: str, key: str) -> Path:
        return self.root / "objects" / stage / key

    def committed(self, stage: str, key: str) -> bool:
        """The entry was computed and committed (some outputs may since have been dropped)."""
        return (self.entry_dir(stage, key) / META).is_file()

    def has(self, stage: str, key: str) -> bool:
        """The entry is committed with every output (none dropped after use)."""
        return self.committed(stage, key) and not (self.entry_dir(stage, key) / DROPPED).exists()

    def dropped_outputs(self, stage: str, key: str) -> set[str]:
        p = self.entry_dir(stage, key) / DROPPED
        return set(json.loads(p.read_text())) if p.exists() else set()

    def drop_output(self, stage: str, key: str, name: str, fmt: str, n_outputs: int) -> None:
        """Delete one output of a committed entry (``drop_after_use``) and record it in the
        entry's ``dropped.json``; the whole entry goes once all ``n_outputs`` are dropped. An
        entry with a dropped output no longer counts as :meth:`has` (a reader that needs it
        again recomputes the entry)."""
        d = self.entry_dir(stage, key)
        dropped = self.dropped_outputs(stage, key) | {name}
        if len(dropped) >= n_outputs:
            self.remove(stage, key)
            return
        rec = d / DROPPED
        tmp = rec.with_suffix(".tmp")
        tmp.write_text(json.dumps(sorted(dropped)))
        os.replace(tmp, rec)                       # recorded before the data goes
        target = output_path(d, name, fmt)
        if target.exists():
            trash = self.root / "tmp" / f"trash-{key[:16]}-{name}-{secrets.token_hex(4)}"
            trash.parent.mkdir(parents=True, exist_ok=True)
            os.replace(target, trash)
            shutil.rmtree(trash, ignore_errors=True) if trash.is_dir() else trash.unlink(missing_ok=True)

    def meta(self, stage: str, key: str) -> dict:
        return json.loads((self.entry_dir(stage, key) / META).read_text())

    def entries(self, stage: str | None = None) -> Iterator[tuple[str, str, Path]]:
        """Committed entries ``(stage, key, dir)``."""
        base = self.root / "objects"
        if not base.is_dir():
            return
        for sdir in sorted(base.iterdir()):
            if stage is not None and sdir.name != stage:
                continue
            for e in sorted(sdir.iterdir()):
                if (e / META).is_file():
                    yield sdir.name, e.name, e

    # --- locking and cleaning ----------------------------------------------------------
    @contextlib.contextmanager
    def compute_lock(self, key: str):
        """Exclusive per-entry lock held while an entry is computed and committed."""
        d = self.root / "locks"
        d.mkdir(parents=True, exist_ok=True)
        with open(d / f"{key}.lock", "a+") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def clean_leftovers(self) -> int:
        """Remove tmp dirs of crashed writers (those whose lock nobody holds). Returns how many."""
        tmp = self.root / "tmp"
        if not tmp.is_dir():
            return 0
        removed = 0
        for d in tmp.iterdir():
            lock = d / ".lock"
            try:
                fh = open(lock, "a+")
            except OSError:
                shutil.rmtree(d, ignore_errors=True)
                removed += 1
                continue
            with fh:
                try:
                    fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    continue  # a live writer
                shutil.rmtree(d, ignore_errors=True)
                removed += 1
        # entry dirs without a record cannot arise from the rename protocol, but an
        # older or hand-edited cache may hold them: they do not exist, so drop them
        for sdir in (self.root / "objects").glob("*") if (self.root / "objects").is_dir() else []:
            for e in sdir.iterdir():
                if not (e / META).is_file():
                    shutil.rmtree(e, ignore_errors=True)
                    removed += 1
        return removed

    # --- writing -----------------------------------------------------------------------
    @contextlib.contextmanager
    def writer(self, stage: str, key: str):
        """Yield a tmp dir to write outputs into; :meth:`commit` it, or it is removed."""
        tmp_root = self.root / "tmp"
        tmp_root.mkdir(parents=True, exist_ok=True)
        d = tmp_root / f"{stage}-{key[:16]}-{socket.gethostname()}-{os.getpid()}-{secrets.token_hex(4)}"
        d.mkdir()
        lock = open(d / ".lock", "a+")
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield d
        finally:
            lock.close()
            if d.exists():
                shutil.rmtree(d, ignore_errors=True)

    def commit(self, tmpdir: Path, stage: str, key: str, meta: dict) -> bool:
        """Write the record last and rename into place. False if another writer committed first.
        The record gets ``bytes``, the size of the entry's outputs (reports read it rather than
        walking every entry's files on each run)."""
        meta = {**meta, "bytes": dir_bytes(tmpdir)}
        rec = tmpdir / META
        rec.write_text(json.dumps(to_jsonable(meta), indent=1, sort_keys=True))
        final = self.entry_dir(stage, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.replace(tmpdir, final)
        except OSError:
            if self.has(stage, key):
                return False
            raise
        (final / ".lock").unlink(missing_ok=True)  # kept until the rename so cleaners never take a live dir
        _fsync_dir(final.parent)
        return True

    def remove(self, stage: str, key: str) -> None:
        d = self.entry_dir(stage, key)
        if d.exists():
            trash = self.root / "tmp" / f"trash-{key[:16]}-{secrets.token_hex(4)}"
            trash.parent.mkdir(parents=True, exist_ok=True)
            os.replace(d, trash)   # atomic disappearance, then delete at leisure
            shutil.rmtree(trash, ignore_errors=True)

    def entry_bytes(self, stage: str, key: str) -> int:
        """Size of a committed entry's outputs: the record's ``bytes`` (written at commit) unless
        outputs were dropped since or the record predates it; else a walk of its files."""
        m = self.meta(stage, key)
        if "bytes" in m and not self.dropped_outputs(stage, key):
            return int(m["bytes"])
        return dir_bytes(self.entry_dir(stage, key))

    def size_bytes(self, stage: str | None = None) -> int:
        return sum(dir_bytes(d) for _, _, d in self.entries(stage))


# --- formats ---------------------------------------------------------------------------

def write_output(d: Path, name: str, fmt: str, value: Any) -> None:
    """Write one output value in its declared format into entry dir ``d``."""
    if fmt == "parquet":
        if not isinstance(value, pd.DataFrame):
            raise TypeError(f"output '{name}' must be a pandas DataFrame, got {type(value).__name__}")
        value.to_parquet(d / f"{name}.parquet", index=False, engine="pyarrow", compression="zstd")
    elif fmt == "zarr":
        if not isinstance(value, ArrayTree):
            raise TypeError(f"output '{name}' must be an ArrayTree, got {type(value).__name__}")
        write_zarr(d / f"{name}.zarr", value)
    elif fmt == "xml":
        if not isinstance(value, (bytes, bytearray)):
            raise TypeError(f"output '{name}' must be bytes, got {type(value).__name__}")
        (d / f"{name}.xml").write_bytes(bytes(value))
    elif fmt == "json":
        (d / f"{name}.json").write_text(json.dumps(to_jsonable(value), indent=1, sort_keys=True))
    elif fmt == "files":
        if not isinstance(value, dict):
            raise TypeError(f"output '{name}' must be a dict of relative path -> bytes")
        root = (d / name).resolve()
        root.mkdir()
        for rel, content in sorted(value.items()):
            p = (root / rel).resolve()
            if not p.is_relative_to(root):
                raise ValueError(f"output '{name}': file path {rel!r} escapes the output directory")
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(content if isinstance(content, (bytes, bytearray)) else str(content).encode())
    else:  # pragma: no cover - pipeline validation rejects unknown formats
        raise ValueError(fmt)


def read_output(d: Path, name: str, fmt: str) -> Any:
    if fmt == "parquet":
        return pd.read_parquet(d / f"{name}.parquet", engine="pyarrow")
    if fmt == "zarr":
        return read_zarr(d / f"{name}.zarr")
    if fmt == "xml":
        return (d / f"{name}.xml").read_bytes()
    if fmt == "json":
        return json.loads((d / f"{name}.json").read_text())
    if fmt == "files":
        root = d / name
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
    raise ValueError(fmt)


def output_path(d: Path, name: str, fmt: str) -> Path:
    return d / (name if fmt == "files" else f"{name}.{fmt}")


# --- zarr: codec and the writes' thread pool ---------------------------------------------

#: the codec of every zarr array the cache writes. Measured on 16 frames of the demo's
#: tensors (21.7 MB/frame in memory: dt3 float16, dt3_smooth float32), write + read, one
#: codec thread, CPU ms / MB per frame (benchmarks/tensor_codecs.py --cache <demo cache>
#: --frames 16 --rounds 5, median, load ~4.4): none 66 / 21.7, zstd-1 93 / 3.37, zstd--1
#: 88 / 4.00, zstd-2 105 / 3.07, zstd-3 115 / 2.84, blosc-lz4-5-shuffle 103 / 6.94. zstd-1:
#: 19 % less CPU than zstd-3 (wall 132 vs 172 ms) for 19 % more bytes; "none" saves 27 ms
#: more but writes 6.4x the bytes (13 GB for 600 frames without drop_after_use).
#: Since the synchronous write/read path (same command plus --codecs none,zstd-1
#: --baseline <old cache.py>, one run, load 4.7-5.0): zstd-1 64 (was 96 in that run), none
#: 17 (was 61); zstd-1's compression is now most of its write.
ZARR_CODEC = "zstd-1"
_IO_THREADS = [0]          # 0: asyncio's default pool size
_LOOPS = threading.local()


def zarr_codec(spec: str = ""):
    """A zarr v3 bytes-to-bytes codec from ``spec``: ``none``, ``zstd-L``, ``blosc-CNAME-L-SHUFFLE``
    (CNAME lz4 | zstd | blosclz, SHUFFLE shuffle | bitshuffle | noshuffle). Default
    $LAMPFLOW_ZARR_CODEC, else :data:`ZARR_CODEC`. The codec is recorded in each array's
    metadata: entries written with any codec read back alike (it is not part of the keys)."""
    from zarr.codecs import BloscCodec, ZstdCodec

    spec = spec or os.environ.get("LAMPFLOW_ZARR_CODEC") or ZARR_CODEC
    name, _, rest = spec.partition("-")
    parts = rest.split("-")
    if spec == "none":
        return None
    if name == "zstd" and rest.lstrip("-").isdigit():       # zstd--1: zstd's fast level -1
        return ZstdCodec(level=int(rest))
    if name == "blosc" and len(parts) == 3:
        return BloscCodec(cname=parts[0], clevel=int(parts[1]), shuffle=parts[2])
    raise ValueError(f"zarr codec {spec!r}: expected none | zstd-LEVEL | blosc-CNAME-LEVEL-SHUFFLE")


def set_io_threads(n: int) -> None:
    """Threads that compress and write the arrays of one :func:`write_zarr` call (one pool
    per process; 0: min(4, cores)); the generic async path uses a pool of this size per
    calling thread (0: asyncio's default size)."""
    _IO_THREADS[0] = max(0, int(n))


def _run_async(coro):
    """Run ``coro`` on this thread's own event loop, kept between calls: ``asyncio.run`` made a
    loop and a fresh pool of codec threads per call, i.e. per frame group of a batch."""
    import asyncio
    from concurrent.futures import ThreadPoolExecutor

    loop = getattr(_LOOPS, "loop", None)
    if loop is None or loop.is_closed() or _LOOPS.size != _IO_THREADS[0]:
        if loop is not None:
            loop.close()
        loop = asyncio.new_event_loop()
        loop.set_default_executor(ThreadPoolExecutor(max_workers=_IO_THREADS[0] or None,
                                                     thread_name_prefix="lampflow-zarr"))
        _LOOPS.loop, _LOOPS.size = loop, _IO_THREADS[0]
    return loop.run_until_complete(coro)


def write_zarr(path: Path, tree: ArrayTree, group: str = "", codec: str = "") -> None:
    """ArrayTree → zarr v3 group (:data:`ZARR_CODEC`-compressed; one chunk per array up to 64 MiB).

    With ``group`` the tree is written under that path of an existing zarr group at
    ``path`` (created by an earlier call) — per-frame stages append one frame's group at a
    time, so a batch's arrays never need to be in memory together.

    The store is written through zarr's synchronous store and codec calls
    (:func:`_write_zarr_sync`): one ``zarr.json`` per group and array and one file per
    chunk, exactly the files zarr's own async API writes, without its existence checks,
    implicit-parent writes and event-loop round trips (16 demo tensors frames, about 7 arrays
    in 3-4 groups each: 89 → 18 store calls per frame; benchmarks/tensor_codecs.py). A tree
    that path does not cover (a codec without a synchronous implementation, an attrs key
    that is also an array) goes through zarr's async API as before. ``codec``: see
    :func:`zarr_codec`.
    """
    spec = codec or os.environ.get("LAMPFLOW_ZARR_CODEC") or ZARR_CODEC
    compressor = zarr_codec(spec)                     # validates the spec either way
    prefix = group.strip("/")
    try:
        plan = _plan_write(tree, spec)
    except _Generic:
        _run_async(_write_zarr_async(path, tree, prefix, compressor))
        return
    _write_zarr_sync(Path(path), prefix, plan)


async def _write_zarr_async(path: Path, tree: ArrayTree, prefix: str = "", compressor=None) -> None:
    """The generic writer: zarr's async API, arrays created concurrently."""
    import asyncio

    import zarr.api.asynchronous as za
    from zarr.storage import LocalStore

    store = LocalStore(str(path))
    at = (lambda k: f"{prefix}/{k}" if k else prefix) if prefix else (lambda k: k)
    if prefix:
        root = await za.open_group(store=store, path=prefix, mode="w", zarr_format=3)
    else:
        root = await za.open_group(store=store, mode="w", zarr_format=3)
    if tree.attrs.get(""):
        await root.update_attributes(to_jsonable(tree.attrs[""]))

    async def group(gpath):
        g = await za.open_group(store=store, path=at(gpath), mode="a", zarr_format=3)
        if tree.attrs.get(gpath):
            await g.update_attributes(to_jsonable(tree.attrs[gpath]))

    async def array(k):
        arr = _array_value(tree, k)
        a = await za.create_array(store=store, name=at(k), shape=arr.shape, dtype=arr.dtype,
                                  chunks=_chunk_shape(arr) if arr.ndim else "auto",
                                  compressors=compressor, fill_value=0,
                                  # no all-equal-to-fill test of every chunk before writing it
                                  # (measured: a quarter of the write time of a tensors frame)
                                  config={"write_empty_chunks": True})
        if arr.size:
            await a.setitem(Ellipsis, arr)

    await asyncio.gather(*(group(g) for g in sorted(k for k in tree.attrs if k)))
    await asyncio.gather(*(array(k) for k in sorted(tree)))


#: the largest chunk of a cache array: arrays are chunked along axis 0 only above this
CHUNK_BYTES = 64 << 20


class _Generic(Exception):
    """The synchronous zarr path does not cover this tree or store: use zarr's own API."""


def _array_value(tree: ArrayTree, k: str) -> np.ndarray:
    arr = np.asarray(tree[k])
    arr = arr if arr.flags.c_contiguous else arr.copy()   # not ascontiguousarray: it turns 0-d arrays into 1-d
    if arr.dtype == object:
        raise TypeError(f"array {k!r} has dtype object; store strings in attrs or as fixed-width bytes")
    return arr


def _chunk_shape(arr: np.ndarray) -> tuple[int, ...]:
    """One chunk per array, split along axis 0 only past :data:`CHUNK_BYTES`."""
    if not arr.ndim:
        return ()
    row_bytes = max(1, arr.nbytes // max(1, arr.shape[0]))
    chunk0 = max(1, min(arr.shape[0], CHUNK_BYTES // row_bytes))
    return (chunk0,) + tuple(max(1, d) for d in arr.shape[1:])


@functools.lru_cache(maxsize=128)
def _array_template(dtype: np.dtype, ndim: int, spec: str):
    """zarr's own array metadata for this dtype, rank and codec, built once by zarr's public
    ``create_array`` (on a memory store, so with every default it applies); the writes then
    only put in each array's shape and chunk shape. The metadata and its encoding stay
    zarr's; tests/test_engine.py checks the files are byte-identical to zarr's own writes."""
    import zarr
    from zarr.abc.codec import SupportsSyncCodec
    from zarr.storage import MemoryStore

    a = zarr.create_array(store=MemoryStore(), shape=(1,) * ndim, dtype=dtype,
                          chunks=(1,) * ndim if ndim else "auto", compressors=zarr_codec(spec),
                          fill_value=0, config={"write_empty_chunks": True})
    meta = a.metadata
    if not all(isinstance(c, SupportsSyncCodec) for c in meta.codecs):
        raise _Generic(spec)
    return meta


def _array_meta(arr: np.ndarray, spec: str):
    import dataclasses

    from zarr.core.chunk_grids import RegularChunkGrid

    try:
        t = _array_template(arr.dtype, arr.ndim, spec)
    except _Generic:
        raise
    except (TypeError, ValueError) as exc:   # a dtype zarr's create_array rejects: let it say so
        raise _Generic(str(exc)) from exc
    return dataclasses.replace(t, shape=arr.shape, chunk_grid=RegularChunkGrid(chunk_shape=_chunk_shape(arr)))


def _chunk_spec(meta):
    from zarr.core.array_spec import ArrayConfig
    from zarr.core.buffer import default_buffer_prototype

    return meta.get_chunk_spec((0,) * len(meta.shape), ArrayConfig.from_dict({"write_empty_chunks": True}),
                               default_buffer_prototype())


def _chunk_grid(meta) -> Iterator[tuple[tuple[int, ...], tuple[slice, ...]]]:
    """Every chunk of a regular grid: its coordinates and the region of the array it holds."""
    shape, chunk = meta.shape, meta.chunk_grid.chunk_shape
    for coords in np.ndindex(*(-(-s // c) for s, c in zip(shape, chunk))):
        yield coords, tuple(slice(i * c, min((i + 1) * c, s)) for i, c, s in zip(coords, chunk, shape))


def _encode_chunks(meta, arr: np.ndarray) -> list[tuple[str, Any]]:
    """The chunk files of ``arr``: zarr's codecs applied in order through their synchronous
    ``_encode_sync`` (the ``SupportsSyncCodec`` protocol), as zarr's codec pipeline does
    (an edge chunk is padded to the chunk shape with the fill value)."""
    from zarr.core.buffer import default_buffer_prototype

    proto = default_buffer_prototype()
    spec0 = _chunk_spec(meta)
    chunk = meta.chunk_grid.chunk_shape
    out = []
    for coords, region in _chunk_grid(meta):
        block = arr[region] if arr.ndim else arr
        if block.shape != chunk:
            full = np.full(chunk, meta.fill_value, dtype=arr.dtype)
            full[tuple(slice(0, n) for n in block.shape)] = block
            block = full
        x, spec = proto.nd_buffer.from_ndarray_like(block), spec0
        for c in meta.codecs:
            x = c._encode_sync(x, spec)
            spec = c.resolve_metadata(spec)
        if x is None:       # a codec that drops the chunk: only zarr's pipeline knows what to store
            raise _Generic("codec returned no chunk")
        out.append((meta.encode_chunk_key(coords), x))
    return out


def _plan_write(tree: ArrayTree, spec: str) -> tuple[dict, list]:
    """What :func:`_write_zarr_sync` writes: ``{group path: attrs}`` (every group of the tree
    and every parent of an array, as zarr creates implicit parents) and ``[(array path,
    array, metadata)]``. Raises :class:`_Generic` before anything is written."""
    arrays = [(k, _array_value(tree, k)) for k in sorted(tree)]
    groups = {"": tree.attrs.get("") or {}}
    for g in tree.attrs:
        if g:
            groups[g] = tree.attrs[g] or {}
    for k in [k for k, _ in arrays] + [g for g in tree.attrs if g]:
        parts = k.split("/")
        for i in range(1, len(parts)):
            groups.setdefault("/".join(parts[:i]), {})
    if any(k in groups for k, _ in arrays):
        raise _Generic("a path is both a group and an array")
    return groups, [(k, arr, _own_write(arr, spec) or _array_meta(arr, spec)) for k, arr in arrays]


class _OwnWrite(tuple):
    """An array written in the cache's own layout (:func:`_own_write`): ``(document bytes,
    chunk key, numcodecs compressor or None)``."""


@functools.lru_cache(maxsize=128)
def _own_template(dtype: np.dtype, ndim: int, spec: str):
    """``(document dict, numcodecs compressor or None)`` of :func:`_array_template`'s arrays when
    they are the cache's own layout (:func:`_own_layout`), else None: the document zarr's
    ``to_dict`` gives (shape and chunk shape put in per array) and the codec object zarr's own
    ``_encode_sync`` calls."""
    try:
        t = _array_template(dtype, ndim, spec)
    except (_Generic, TypeError, ValueError):
        return None
    doc = t.to_dict()
    one = [1] * ndim
    probe = json.loads(json.dumps(dict(doc, shape=one, chunk_grid={"name": "regular",
                                                                   "configuration": {"chunk_shape": one}}),
                                  allow_nan=True))
    own = _own_layout(probe)
    if own is None:
        return None
    num = None if own[2] is None else (t.codecs[1]._zstd_codec if own[2] == "zstd" else t.codecs[1]._blosc_codec)
    return doc, num


def _own_write(arr: np.ndarray, spec: str) -> _OwnWrite | None:
    """The files of ``arr`` in the cache's own layout (one chunk, the array's native bytes, then
    zstd / blosc / nothing), built without zarr's metadata class and codec pipeline — the same
    bytes, which ``tests/test_engine.py`` compares with zarr's own writes; None when ``arr``
    is not written in that layout (several chunks, no elements, another byte order or dtype).
    Why: the metadata object, its JSON and the codec pipeline cost ~150 us per array, most
    of a small array's write (lab tensors frames hold up to ~20; /tmp/s8c/h/io.py)."""
    if (arr.dtype.kind not in "biuf" or not arr.dtype.isnative or arr.size == 0
            or _chunk_shape(arr) != arr.shape):   # (zarr stores a big-endian array's bytes little-endian)
        return None
    t = _own_template(arr.dtype, arr.ndim, spec)
    if t is None:
        return None
    from zarr.core.config import config

    doc, num = t
    d = dict(doc, shape=arr.shape, chunk_grid={"name": "regular", "configuration": {"chunk_shape": arr.shape}})
    body = json.dumps(d, allow_nan=True, indent=config.get("json_indent")).encode()
    return _OwnWrite((body, "/".join(["c"] + ["0"] * arr.ndim), num))


_ENCODE_POOL: dict[str, Any] = {}
_ENCODE_POOL_LOCK = threading.Lock()


def _encode_pool():
    """The process's pool for encoding the arrays of one write concurrently (zstd and blosc
    release the GIL): :func:`set_io_threads` threads, None for one."""
    n = _IO_THREADS[0] or min(4, os.cpu_count() or 1)
    if n <= 1:
        return None
    with _ENCODE_POOL_LOCK:
        # (a pool inherited through fork has no threads: a forked child makes its own)
        if _ENCODE_POOL.get("n") != n or _ENCODE_POOL.get("pid") != os.getpid():
            from concurrent.futures import ThreadPoolExecutor

            old = _ENCODE_POOL.get("pool")
            if old is not None and _ENCODE_POOL.get("pid") == os.getpid():
                old.shutdown(wait=False)
            _ENCODE_POOL.update(n=n, pid=os.getpid(),
                                pool=ThreadPoolExecutor(max_workers=n, thread_name_prefix="lampflow-zarr"))
        return _ENCODE_POOL["pool"]


def _write_zarr_sync(path: Path, prefix: str, plan: tuple[dict, list]) -> None:
    """Write a planned tree with zarr's synchronous store calls (``LocalStore.set_sync``: an
    atomic write per file), replacing what was at ``prefix`` (zarr's ``mode="w"``)."""
    from zarr.core.buffer import default_buffer_prototype
    from zarr.core.group import GroupMetadata
    from zarr.storage import LocalStore

    groups, arrays = plan
    proto = default_buffer_prototype()
    node = path / prefix if prefix else path
    if node.is_dir():
        shutil.rmtree(node)
    store = LocalStore(str(path))
    at = (lambda k: f"{prefix}/{k}" if k else prefix) if prefix else (lambda k: k)
    key = lambda k, name: f"{at(k)}/{name}" if at(k) else name   # noqa: E731
    if prefix:          # the parents of the prefix, as zarr's open_group(mode="w") makes them
        parts = prefix.split("/")
        for i in range(len(parts)):
            p = "/".join(parts[:i])
            if not (path / p / "zarr.json").is_file():
                store.set_sync(f"{p}/zarr.json" if p else "zarr.json",
                               GroupMetadata(zarr_format=3).to_buffer_dict(proto)["zarr.json"])
    for g in sorted(groups):
        doc = GroupMetadata(attributes=to_jsonable(groups[g]), zarr_format=3).to_buffer_dict(proto)
        store.set_sync(key(g, "zarr.json"), doc["zarr.json"])

    def one(item):
        k, arr, meta = item
        if isinstance(meta, _OwnWrite):      # the cache's own layout: the same files, built directly
            body, ckey, num = meta
            store.set_sync(key(k, "zarr.json"), proto.buffer.from_bytes(body))
            raw = arr.reshape(-1).view(np.uint8)
            store.set_sync(key(k, ckey), proto.buffer.from_bytes(raw.tobytes() if num is None else num.encode(raw)))
            return
        store.set_sync(key(k, "zarr.json"), meta.to_buffer_dict(proto)["zarr.json"])
        if arr.size:
            for ck, buf in _encode_chunks(meta, arr):
                store.set_sync(key(k, ck), buf)

    pool = _encode_pool() if sum(a.nbytes > (1 << 20) for _, a, _ in arrays) > 1 else None
    if pool is None:
        for item in arrays:
            one(item)
    else:
        list(pool.map(one, arrays))


#: zarr v3 ``data_type`` names of the numpy dtypes the cache's own layout is read for directly
_PLAIN_DTYPES = {n: np.dtype(n) for n in ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16",
                                          "uint32", "uint64", "float16", "float32", "float64")}
_ARRAY_KEYS = {"shape", "data_type", "chunk_grid", "chunk_key_encoding", "fill_value", "codecs", "attributes",
               "zarr_format", "node_type", "storage_transformers"}
_FLOAT_FILLS = {"NaN": float("nan"), "Infinity": float("inf"), "-Infinity": float("-inf")}


def _own_layout(doc: dict) -> tuple | None:
    """``(shape, dtype, compressor, fill_value)`` of an array document in the layout the cache
    writes (:func:`_array_template`: one chunk, default chunk keys, a plain numeric dtype, the
    bytes codec in this machine's order, then zstd, blosc or nothing), None for any other
    document (then zarr's metadata class reads it). Why: ``ArrayV3Metadata.from_dict`` and its
    codec checks cost ~85 us per array, about half of a small array's read, and a lab frame's
    tensors hold up to ~20 small arrays read by two stages (/tmp/s8c/h/io.py)."""
    import sys

    if not _ARRAY_KEYS.issuperset(doc) or doc.get("storage_transformers", []) != [] \
            or doc.get("attributes", {}) not in ({}, None):
        return None
    dtype = _PLAIN_DTYPES.get(doc.get("data_type")) if isinstance(doc.get("data_type"), str) else None
    shape = doc.get("shape")
    if dtype is None or not isinstance(shape, list) or not all(type(s) is int and s >= 0 for s in shape):
        return None
    if doc.get("chunk_grid") != {"name": "regular", "configuration": {"chunk_shape": shape}} \
            or doc.get("chunk_key_encoding") != {"name": "default", "configuration": {"separator": "/"}}:
        return None
    codecs = doc.get("codecs")
    if not isinstance(codecs, list) or not 1 <= len(codecs) <= 2 or not isinstance(codecs[0], dict) \
            or codecs[0].get("name") != "bytes":
        return None
    endian = (codecs[0].get("configuration") or {}).get("endian")
    if set(codecs[0]) - {"name", "configuration"} or (dtype.itemsize > 1 and endian != sys.byteorder) \
            or (dtype.itemsize == 1 and endian not in (None, "little", "big")):
        return None
    comp = None
    if len(codecs) == 2:
        c = codecs[1]
        if not isinstance(c, dict) or set(c) - {"name", "configuration"} or c.get("name") not in ("zstd", "blosc"):
            return None
        comp = c["name"]
    fill = doc.get("fill_value")
    if isinstance(fill, str) and dtype.kind == "f":
        fill = _FLOAT_FILLS.get(fill)
    if type(fill) not in (int, float, bool) or (dtype.kind in "biu" and type(fill) is float):
        return None
    return tuple(shape), dtype, comp, fill


class _StoredArray:
    """One array of a zarr v3 store, read through zarr's metadata class, its synchronous
    store read and its codecs' ``_decode_sync``; ``a[...]`` decodes it. An array in the
    cache's own layout (:func:`_own_layout`) is read without zarr's metadata class."""

    __slots__ = ("store", "key", "meta", "own")

    def __init__(self, store, key: str, doc: dict):
        from zarr.abc.codec import SupportsSyncCodec
        from zarr.core.chunk_grids import RegularChunkGrid
        from zarr.core.metadata.v3 import ArrayV3Metadata

        self.own = _own_layout(doc)
        if self.own is not None:
            self.store, self.key, self.meta = store, key, None
            return
        try:
            meta = ArrayV3Metadata.from_dict(doc)
        except (TypeError, ValueError, KeyError) as exc:   # zarr's own reader reports it
            raise _Generic(key) from exc
        if (not isinstance(meta.chunk_grid, RegularChunkGrid) or meta.storage_transformers
                or not all(isinstance(c, SupportsSyncCodec) for c in meta.codecs)):
            raise _Generic(key)
        self.store, self.key, self.meta = store, key, meta

    @property
    def shape(self) -> tuple[int, ...]:
        return self.own[0] if self.own is not None else tuple(self.meta.shape)

    def __getitem__(self, sel) -> np.ndarray:
        if sel is not Ellipsis:
            raise IndexError("a stored array is read whole: a[...]")
        if self.own is not None:
            shape, dtype, comp, fill = self.own
            ckey = "/".join(["c"] + ["0"] * len(shape))
            return self._decode_chunk(f"{self.key}/{ckey}" if self.key else ckey, shape, dtype, comp, fill)
        meta = self.meta
        dtype = meta.dtype.to_native_dtype()
        out = self._decode_into_fresh(dtype)
        if out is not None:
            return out
        spec0 = _chunk_spec(meta)
        specs = []
        for c in meta.codecs:
            specs.append(spec0)
            spec0 = c.resolve_metadata(spec0)
        out = None
        for coords, region in _chunk_grid(meta):
            buf = self.store.get_sync(f"{self.key}/{meta.encode_chunk_key(coords)}" if self.key
                                      else meta.encode_chunk_key(coords))
            if buf is None:
                continue                             # a chunk never written: fill value
            for c, spec in zip(reversed(meta.codecs), reversed(specs)):
                buf = c._decode_sync(buf, spec)
            block = buf.as_numpy_array()
            if out is None and block.shape == meta.shape:   # the one chunk is the array
                # a fresh writable array, as zarr gives (a decoded chunk can be a read-only
                # view of the bytes read)
                out = block if block.dtype == dtype and block.flags.writeable else np.array(block, dtype=dtype)
                continue
            if out is None:
                out = np.full(meta.shape, meta.fill_value, dtype=dtype)
            out[region] = block[tuple(slice(0, r.stop - r.start) for r in region)] if region else block
        if out is None:
            out = np.full(meta.shape, meta.fill_value, dtype=dtype)
        return out


    def _decode_into_fresh(self, dtype: np.dtype) -> np.ndarray | None:
        """The cache's own layout (one chunk; bytes codec in native order, then zstd, blosc or
        nothing) decoded straight into the array returned, or None for any other layout.
        Hand-written around zarr's codecs for one reason: their ``_decode_sync`` returns a
        read-only view of new bytes, which must then be copied into a writable array as
        zarr's pipeline does — measured, that copy doubled the decode time (13 → 26 ms per
        demo frame, zstd-1). The decoders are numcodecs', as zarr's codecs use."""
        import sys

        from zarr.codecs import BloscCodec, BytesCodec, ZstdCodec

        meta = self.meta
        codecs = meta.codecs
        if (tuple(meta.chunk_grid.chunk_shape) != tuple(meta.shape) or not codecs
                or not isinstance(codecs[0], BytesCodec) or len(codecs) > 2
                or (codecs[0].endian is not None and codecs[0].endian.value != sys.byteorder)
                or (len(codecs) == 2 and not isinstance(codecs[1], (ZstdCodec, BloscCodec)))
                or not dtype.isnative):
            return None
        ckey = meta.encode_chunk_key((0,) * len(meta.shape))
        ckey = f"{self.key}/{ckey}" if self.key else ckey
        comp = None if len(codecs) == 1 else "zstd" if isinstance(codecs[1], ZstdCodec) else "blosc"
        return self._decode_chunk(ckey, tuple(meta.shape), dtype, comp, meta.fill_value)

    def _decode_chunk(self, ckey: str, shape: tuple, dtype: np.dtype, comp: str | None, fill) -> np.ndarray:
        """The one chunk ``ckey`` (bytes codec in native order, then ``comp``: zstd, blosc or None)
        decoded into a fresh array; a chunk never written gives the fill value."""
        out = np.empty(shape, dtype=dtype)
        dest = out.reshape(-1).view(np.uint8)
        if comp is None:            # uncompressed: the file read straight into the array
            try:
                with open(Path(self.store.root) / ckey, "rb") as fh:
                    n = fh.readinto(dest)
                    if n != dest.nbytes or fh.read(1):
                        raise ValueError(f"{ckey}: {os.fstat(fh.fileno()).st_size} bytes, expected {dest.nbytes}")
            except FileNotFoundError:
                return np.full(shape, fill, dtype=dtype)   # never written: the fill value
            return out
        raw = self.store.get_sync(ckey)
        if raw is None:
            return np.full(shape, fill, dtype=dtype)
        if comp == "zstd":
            from numcodecs.zstd import decompress
        else:
            from numcodecs.blosc import decompress
        decompress(raw.as_numpy_array(), dest)
        return out


class LazyArrayTree(ArrayTree):
    """An ArrayTree read from zarr whose arrays are decoded on first access: a stage that
    reads one of a frame's tensors (selection: DT3; refinement: the smoothed DT3) does not
    pay for decoding the others."""

    _UNREAD = object()

    def __init__(self, arrays: dict, attrs: dict):
        super().__init__(attrs=attrs)
        self._arrays = arrays
        for k in arrays:
            dict.__setitem__(self, k, self._UNREAD)

    def __getitem__(self, key):
        v = dict.__getitem__(self, key)
        if v is self._UNREAD:
            member = self._arrays.pop(key)
            v = np.asarray(member[...]).reshape(member.shape)
            dict.__setitem__(self, key, v)
        return v

    def get(self, key, default=None):
        return self[key] if key in self else default

    def items(self):
        return [(k, self[k]) for k in self]

    def values(self):
        return [self[k] for k in self]


def read_zarr(path: Path, group: str = "", lazy: bool = False) -> ArrayTree:
    """zarr v3 group → ArrayTree; with ``group`` only that sub-group, its paths made relative
    (an absent sub-group reads as an empty tree, as :meth:`ArrayTree.subtree` gives);
    ``lazy``: a :class:`LazyArrayTree` (arrays decoded when first read).

    Read through zarr's synchronous store and codec calls (:func:`_read_zarr_sync`); a
    store that path does not cover (no root document, consolidated metadata, sharding, a
    codec without a synchronous implementation) is read by zarr's own API."""
    group = group.strip("/")
    try:
        found = _read_zarr_sync(Path(path), group)
    except _Generic:
        found = _read_zarr_generic(Path(path), group)
    if found is None:
        return ArrayTree()
    arrays, attrs = found
    if lazy:
        return LazyArrayTree(arrays, attrs)
    tree = ArrayTree(attrs=attrs)
    for p, member in arrays.items():
        tree[p] = np.asarray(member[...]).reshape(member.shape)
    return tree


def _node_doc(store, key: str) -> dict | None:
    buf = store.get_sync(f"{key}/zarr.json" if key else "zarr.json")
    if buf is None:
        return None
    doc = json.loads(buf.to_bytes())
    if not isinstance(doc, dict) or doc.get("zarr_format") != 3 or doc.get("node_type") not in ("group", "array"):
        raise _Generic(key)
    if doc["node_type"] == "group" and doc.get("consolidated_metadata"):
        raise _Generic(key)     # zarr lists such a group's members from that document
    return doc


def _read_zarr_sync(path: Path, group: str) -> tuple[dict, dict] | None:
    """``(arrays, attrs)`` of the group at ``group`` (None: absent), walked depth first by
    name as zarr's ``members()`` lists a group's children (those with a ``zarr.json``)."""
    from zarr.storage import LocalStore

    store = LocalStore(str(path), read_only=True)
    if not (path / "zarr.json").is_file():
        raise _Generic("no root group")       # zarr raises its own error for that
    doc = _node_doc(store, group)
    if doc is None:
        return None
    if doc["node_type"] != "group":
        raise _Generic(group)
    attrs = {"": dict(doc.get("attributes") or {})}
    arrays = {}
    # an explicit stack, not a recursive closure: that closure would hold the arrays in a
    # reference cycle, freed only by the cyclic GC — measured: a per-frame reader kept
    # every frame's arrays of a batch alive (tests/test_engine.py, streamed zarr)
    stack = [("", iter(sorted(os.listdir(path / group if group else path))))]
    while stack:
        prefix, names = stack[-1]
        name = next(names, None)
        if name is None:
            stack.pop()
            continue
        p = f"{prefix}{name}"
        key = f"{group}/{p}" if group else p
        if name == "zarr.json" or not (path / key).is_dir():
            continue
        child = _node_doc(store, key)
        if child is None:
            continue        # not a node (zarr skips it with a warning)
        if child["node_type"] == "group":
            if child.get("attributes"):
                attrs[p] = dict(child["attributes"])
            stack.append((p + "/", iter(sorted(os.listdir(path / key)))))
        else:
            arrays[p] = _StoredArray(store, key, child)
    return arrays, attrs


def _read_zarr_generic(path: Path, group: str) -> tuple[dict, dict] | None:
    """The same walk through zarr's own synchronous API."""
    import zarr
    from zarr.storage import LocalStore

    root = zarr.open_group(store=LocalStore(str(path), read_only=True), mode="r")
    if group:
        try:
            root = root[group]
        except KeyError:
            return None
    attrs = {"": dict(root.attrs)}
    arrays = {}
    stack = [("", iter(sorted(root.members(), key=lambda kv: kv[0])))]   # depth first, by name
    while stack:
        prefix, members = stack[-1]
        item = next(members, None)
        if item is None:
            stack.pop()
            continue
        name, member = item
        p = f"{prefix}{name}"
        if isinstance(member, zarr.Group):
            if member.attrs:
                attrs[p] = dict(member.attrs)
            stack.append((p + "/", iter(sorted(member.members(), key=lambda kv: kv[0]))))
        else:
            arrays[p] = member
    return arrays, attrs


def dataframe_bytes(df: pd.DataFrame) -> bytes:
    buf = io.BytesIO()
    df.to_parquet(buf, index=False, engine="pyarrow")
    return buf.getvalue()
