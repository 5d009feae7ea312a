"""Cost of the zarr codec of the cache on real ``tensors`` outputs: write, read and size per frame.

    .venv/bin/python benchmarks/tensor_codecs.py [--cache /tmp/democache] [--frames 32]
        [--codecs zstd-3,zstd-1,blosc-lz4-5-shuffle,...] [--threads 1] [--rounds 3] [--json]

Reads ``--frames`` frame groups of the committed ``tensors`` entries of a cache (a run of
the demo survey) into memory, then for each codec writes every frame with
:func:`lampflow.cache.write_zarr` (one frame group at a time, as the engine streams a
per-frame stage's output) into a scratch store, reads each frame back with
:func:`lampflow.cache.read_zarr` and measures the store's bytes on disk. Codecs are run
in interleaved rounds (the machine is shared: a load change hits every codec alike);
the figure per codec is the median over rounds, wall and CPU time (all threads). ``--threads``: the codec pool of the
writes and reads (the engine gives each task cores // workers).

``--baseline FILE`` also runs the ``write_zarr`` / ``read_zarr`` of another copy of
``lampflow/cache.py`` (e.g. the one before a change) in the same interleaved rounds, as
variants ``before:<codec>``: before/after figures from one run. ``--count-calls`` adds the
zarr store calls per frame written and read (every ``LocalStore`` method, async or
synchronous, counted in one extra uncounted-time pass).
"""
from __future__ import annotations

import argparse
import collections
import importlib.util
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from lampflow.artifacts import ArrayTree  # noqa: E402
from lampflow.cache import Cache, read_zarr, write_zarr  # noqa: E402
from lampflow.engine import cap_task_threads  # noqa: E402

CODECS = ("none,zstd-1,zstd-3,zstd-5,blosc-lz4-5-shuffle,blosc-lz4-5-bitshuffle,blosc-zstd-1-shuffle,"
          "blosc-zstd-3-bitshuffle,blosc-blosclz-5-shuffle")


def dir_bytes(path: Path) -> int:
    return sum(os.lstat(os.path.join(r, f)).st_size for r, _, fs in os.walk(path) for f in fs)


def load_frames(cache: Path, n: int) -> list[tuple[str, ArrayTree]]:
    out = []
    for _, _, d in Cache(cache).entries("tensors"):
        store = d / "tensors.zarr"
        if not store.is_dir():
            continue
        for g in sorted(p.name for p in store.iterdir() if p.name.startswith("frame_")):
            out.append((g, read_zarr(store, g)))
            if len(out) == n:
                return out
    if not out:
        raise SystemExit(f"no tensors entries with frames in {cache}")
    return out


def load_baseline(path: Path):
    """Another copy of lampflow/cache.py as module ``lampflow._cache_baseline`` (its relative
    imports resolve in the lampflow package)."""
    spec = importlib.util.spec_from_file_location("lampflow._cache_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def variant(name: str, baseline):
    """``codec`` or ``before:codec`` → (codec, write_zarr, read_zarr)."""
    impl, _, codec = name.rpartition(":")
    mod = baseline if impl == "before" else None
    if impl and mod is None:
        raise SystemExit(f"variant {name!r} needs --baseline")
    return codec, (mod.write_zarr if mod else write_zarr), (mod.read_zarr if mod else read_zarr)


class StoreCalls:
    """Counts calls of every zarr ``LocalStore`` method while active (async methods, async
    generators and the synchronous ``*_sync`` ones)."""

    NAMES = ("get", "set", "set_if_not_exists", "exists", "delete", "delete_dir", "list", "list_dir",
             "list_prefix", "get_partial_values", "is_empty", "clear", "get_sync", "set_sync", "delete_sync")

    def __init__(self):
        self.count = collections.Counter()

    def __enter__(self):
        from zarr.storage import LocalStore

        self.saved = {n: LocalStore.__dict__[n] for n in self.NAMES if n in LocalStore.__dict__}
        cnt = self.count
        for n, f in self.saved.items():
            if f.__code__.co_flags & 0x200:          # async generator
                async def w(*a, _f=f, _n=n, **k):
                    cnt[_n] += 1
                    async for x in _f(*a, **k):
                        yield x
            elif f.__code__.co_flags & 0x80:         # coroutine
                async def w(*a, _f=f, _n=n, **k):
                    cnt[_n] += 1
                    return await _f(*a, **k)
            else:
                def w(*a, _f=f, _n=n, **k):
                    cnt[_n] += 1
                    return _f(*a, **k)
            setattr(LocalStore, n, w)
        return self

    def __exit__(self, *exc):
        from zarr.storage import LocalStore

        for n, f in self.saved.items():
            setattr(LocalStore, n, f)


def count_calls(frames, name: str, baseline, scratch: Path) -> dict:
    codec, write, read = variant(name, baseline)
    store = scratch / f"count-{name.replace(':', '_')}.zarr"
    shutil.rmtree(store, ignore_errors=True)
    write(store, ArrayTree(), codec=codec)
    with StoreCalls() as w:
        for g, tree in frames:
            write(store, tree, group=g, codec=codec)
    with StoreCalls() as r:
        for g, _ in frames:
            read(store, g)
    shutil.rmtree(store, ignore_errors=True)
    n = len(frames)
    return {"write_calls": round(sum(w.count.values()) / n, 2), "read_calls": round(sum(r.count.values()) / n, 2),
            "write_by_method": {k: round(v / n, 2) for k, v in sorted(w.count.items())},
            "read_by_method": {k: round(v / n, 2) for k, v in sorted(r.count.items())}}


def one_round(frames, name: str, scratch: Path, baseline=None) -> dict:
    codec, write, read = variant(name, baseline)
    store = scratch / f"{name.replace(':', '_')}.zarr"
    shutil.rmtree(store, ignore_errors=True)
    write(store, ArrayTree(), codec=codec)
    t0, c0 = time.perf_counter(), time.process_time()
    for g, tree in frames:
        write(store, tree, group=g, codec=codec)
    t_write, c_write = time.perf_counter() - t0, time.process_time() - c0
    size = dir_bytes(store)
    t0, c0 = time.perf_counter(), time.process_time()
    for g, _ in frames:
        read(store, g)                 # eager: every array decoded
    t_read, c_read = time.perf_counter() - t0, time.process_time() - c0
    shutil.rmtree(store, ignore_errors=True)
    n = len(frames)
    # CPU time of the process (all its threads): what the codec costs the other tasks of a
    # busy machine, and less disturbed than wall time by other processes' load
    return {"write_ms": t_write / n * 1e3, "read_ms": t_read / n * 1e3,
            "write_cpu_ms": c_write / n * 1e3, "read_cpu_ms": c_read / n * 1e3, "mb": size / n / 1e6}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, default=Path("/tmp/democache"))
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--codecs", default=CODECS)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--scratch", type=Path, default=None, help="scratch directory (default: beside the cache)")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="another lampflow/cache.py: adds variants before:<codec> for each codec")
    ap.add_argument("--count-calls", action="store_true", help="also count zarr store calls per frame")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    cap_task_threads(a.threads)
    baseline = load_baseline(a.baseline) if a.baseline else None
    if baseline is not None:
        baseline.set_io_threads(a.threads)
    frames = load_frames(a.cache, a.frames)
    raw = sum(v.nbytes for _, t in frames for v in t.values()) / len(frames) / 1e6
    arrays = sorted({f"{k.split('/', 1)[-1]}:{t[k].dtype}" for _, t in frames for k in t})
    codecs = a.codecs.split(",")
    if baseline is not None:
        codecs = [v for c in codecs for v in (f"before:{c}", c)]
    scratch = Path(tempfile.mkdtemp(prefix="codecs-", dir=a.scratch or a.cache.parent))
    runs: dict[str, list[dict]] = {c: [] for c in codecs}
    load_start = os.getloadavg()[0]
    calls = {}
    try:
        for _ in range(a.rounds):
            for c in codecs:
                runs[c].append(one_round(frames, c, scratch, baseline))
        if a.count_calls:
            calls = {c: count_calls(frames, c, baseline, scratch) for c in codecs}
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    res = {c: {k: round(statistics.median(r[k] for r in rs), 2) for k in rs[0]} for c, rs in runs.items()}
    for c in res:
        res[c]["write_read_ms"] = round(res[c]["write_ms"] + res[c]["read_ms"], 2)
        res[c]["write_read_cpu_ms"] = round(res[c]["write_cpu_ms"] + res[c]["read_cpu_ms"], 2)
        res[c]["ratio"] = round(raw / res[c]["mb"], 2) if res[c]["mb"] else None
        res[c].update(calls.get(c, {}))
    out = {"frames": len(frames), "raw_mb_per_frame": round(raw, 2), "arrays": arrays, "threads": a.threads,
           "load_avg_1min_start": load_start, "load_avg_1min": os.getloadavg()[0], "codecs": res}
    if a.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{len(frames)} tensors frames from {a.cache}: {raw:.2f} MB/frame in memory ({', '.join(arrays)}); "
          f"{a.threads} codec thread(s), median of {a.rounds} rounds, 1-min load {load_start:.2f} -> "
          f"{out['load_avg_1min']:.2f}")
    print(f"  {'variant':33s} {'write ms':>9s} {'read ms':>8s} {'w CPU ms':>9s} {'r CPU ms':>9s} {'w+r ms':>8s} "
          f"{'w+r CPU ms':>11s} {'MB/frame':>9s} {'ratio':>6s}" + (f" {'calls w':>8s} {'calls r':>8s}" if calls else ""))
    for c, r in sorted(res.items(), key=lambda kv: kv[1]["write_read_cpu_ms"]):
        print(f"  {c:33s} {r['write_ms']:9.1f} {r['read_ms']:8.1f} {r['write_cpu_ms']:9.1f} {r['read_cpu_ms']:9.1f} "
              f"{r['write_read_ms']:8.1f} {r['write_read_cpu_ms']:11.1f} {r['mb']:9.3f} {r['ratio']:6.2f}"
              + (f" {r['write_calls']:8.1f} {r['read_calls']:8.1f}" if calls else ""))
    for c in calls:
        print(f"  store calls per frame, {c}: write {calls[c]['write_by_method']}; read {calls[c]['read_by_method']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
