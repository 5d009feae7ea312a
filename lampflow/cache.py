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
        """Write the record last and rename into place. False if another writer committed first."""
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

    def size_bytes(self, stage: str | None = None) -> int:
        total = 0
        for _, _, d in self.entries(stage):
            for p in d.rglob("*"):
                if p.is_file():
                    total += p.stat().st_size
        return total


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
    """Threads of the pool that compresses and writes zarr chunks in :func:`write_zarr`
    (a pool per calling thread; 0: asyncio's default size)."""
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

    Arrays are created concurrently through zarr's async API: per-array metadata
    I/O dominates for the many small arrays of per-frame batches (measured 2×
    faster than sequential creation for 32 small arrays). ``codec``: see :func:`zarr_codec`.
    """
    _run_async(_write_zarr_async(path, tree, group.strip("/"), zarr_codec(codec)))


async def _write_zarr_async(path: Path, tree: ArrayTree, prefix: str = "", compressor=None) -> None:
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
        arr = np.asarray(tree[k])   # not ascontiguousarray: it turns 0-d arrays into 1-d
        arr = arr if arr.flags.c_contiguous else arr.copy()
        if arr.dtype == object:
            raise TypeError(f"array {k!r} has dtype object; store strings in attrs or as fixed-width bytes")
        row_bytes = max(1, arr.nbytes // max(1, arr.shape[0] if arr.ndim else 1))
        chunk0 = max(1, min(arr.shape[0] if arr.ndim else 1, (64 << 20) // row_bytes))
        chunks = ((max(1, chunk0),) + tuple(max(1, d) for d in arr.shape[1:])) if arr.ndim else ()
        a = await za.create_array(store=store, name=at(k), shape=arr.shape, dtype=arr.dtype, chunks=chunks if arr.ndim else "auto",
                                  compressors=compressor, fill_value=0,
                                  # no all-equal-to-fill test of every chunk before writing it
                                  # (measured: a quarter of the write time of a tensors frame)
                                  config={"write_empty_chunks": True})
        if arr.size:
            await a.setitem(Ellipsis, arr)

    await asyncio.gather(*(group(g) for g in sorted(k for k in tree.attrs if k)))
    await asyncio.gather(*(array(k) for k in sorted(tree)))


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
    ``lazy``: a :class:`LazyArrayTree` (arrays decoded when first read)."""
    import zarr
    from zarr.storage import LocalStore

    root = zarr.open_group(store=LocalStore(str(path), read_only=True), mode="r")
    group = group.strip("/")
    if group:
        try:
            root = root[group]
        except KeyError:
            return ArrayTree()
    attrs = {"": dict(root.attrs)}
    arrays = {}
    # an explicit stack, not a recursive closure: that closure would hold the arrays in a
    # reference cycle, freed only by the cyclic GC — measured: a per-frame reader kept
    # every frame's arrays of a batch alive (tests/test_engine.py, streamed zarr)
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
    if lazy:
        return LazyArrayTree(arrays, attrs)
    tree = ArrayTree(attrs=attrs)
    for p, member in arrays.items():
        tree[p] = np.asarray(member[...]).reshape(member.shape)
    return tree


def dataframe_bytes(df: pd.DataFrame) -> bytes:
    buf = io.BytesIO()
    df.to_parquet(buf, index=False, engine="pyarrow")
    return buf.getvalue()
