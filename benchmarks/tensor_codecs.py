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
"""
from __future__ import annotations

import argparse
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


def one_round(frames, codec: str, scratch: Path) -> dict:
    store = scratch / f"{codec}.zarr"
    shutil.rmtree(store, ignore_errors=True)
    write_zarr(store, ArrayTree(), codec=codec)
    t0, c0 = time.perf_counter(), time.process_time()
    for g, tree in frames:
        write_zarr(store, tree, group=g, codec=codec)
    t_write, c_write = time.perf_counter() - t0, time.process_time() - c0
    size = dir_bytes(store)
    t0, c0 = time.perf_counter(), time.process_time()
    for g, _ in frames:
        read_zarr(store, g)            # eager: every array decoded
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
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    cap_task_threads(a.threads)
    frames = load_frames(a.cache, a.frames)
    raw = sum(v.nbytes for _, t in frames for v in t.values()) / len(frames) / 1e6
    arrays = sorted({f"{k.split('/', 1)[-1]}:{t[k].dtype}" for _, t in frames for k in t})
    codecs = a.codecs.split(",")
    scratch = Path(tempfile.mkdtemp(prefix="codecs-", dir=a.scratch or a.cache.parent))
    runs: dict[str, list[dict]] = {c: [] for c in codecs}
    try:
        for _ in range(a.rounds):
            for c in codecs:
                runs[c].append(one_round(frames, c, scratch))
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    res = {c: {k: round(statistics.median(r[k] for r in rs), 2) for k in rs[0]} for c, rs in runs.items()}
    for c in res:
        res[c]["write_read_ms"] = round(res[c]["write_ms"] + res[c]["read_ms"], 2)
        res[c]["write_read_cpu_ms"] = round(res[c]["write_cpu_ms"] + res[c]["read_cpu_ms"], 2)
        res[c]["ratio"] = round(raw / res[c]["mb"], 2) if res[c]["mb"] else None
    out = {"frames": len(frames), "raw_mb_per_frame": round(raw, 2), "arrays": arrays, "threads": a.threads,
           "load_avg_1min": os.getloadavg()[0], "codecs": res}
    if a.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{len(frames)} tensors frames from {a.cache}: {raw:.2f} MB/frame in memory ({', '.join(arrays)}); "
          f"{a.threads} codec thread(s), median of {a.rounds} rounds, 1-min load {out['load_avg_1min']:.2f}")
    print(f"  {'codec':26s} {'write ms':>9s} {'read ms':>8s} {'w+r ms':>8s} {'w+r CPU ms':>11s} {'MB/frame':>9s} "
          f"{'ratio':>6s}")
    for c, r in sorted(res.items(), key=lambda kv: kv[1]["write_read_cpu_ms"]):
        print(f"  {c:26s} {r['write_ms']:9.1f} {r['read_ms']:8.1f} {r['write_read_ms']:8.1f} "
              f"{r['write_read_cpu_ms']:11.1f} {r['mb']:9.3f} {r['ratio']:6.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
