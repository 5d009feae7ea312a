"""Engine: caching, invalidation, resume after SIGKILL, schedulers, concurrency, bad input."""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from conftest import TOY_PIPELINE, make_tiny_survey
from lampflow.cache import Cache

PY = sys.executable


def lampflow(*args, pipeline=TOY_PIPELINE, env=None, check=True, timeout=300):
    cmd = [PY, "-m", "lampflow.cli", "--pipeline", str(pipeline), *map(str, args)]
    res = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **(env or {})}, timeout=timeout)
    if check and res.returncode != 0:
        raise AssertionError(f"{cmd} -> {res.returncode}\n{res.stdout}\n{res.stderr}")
    return res


def entries(cache_dir: Path) -> dict[tuple[str, str], dict]:
    """Committed entries -> their metadata records."""
    return {(s, k): json.loads((d / "meta.json").read_text()) for s, k, d in Cache(cache_dir).entries()}


def artifact_bytes(cache_dir: Path, reports: Path) -> dict[str, bytes]:
    """Every output file of every entry (not the metadata records) plus the published reports."""
    out = {}
    for s, k, d in Cache(cache_dir).entries():
        for p in sorted(d.rglob("*")):
            if p.is_file() and p.name != "meta.json":
                out[f"{s}/{k}/{p.relative_to(d)}"] = p.read_bytes()
    for p in sorted(reports.rglob("*")):
        if p.is_file() and "timing" not in p.parts:   # the volatile timing page differs by design
            out[f"reports/{p.relative_to(reports)}"] = p.read_bytes()
    return out


def run_ids(cache_dir: Path) -> dict[tuple[str, str], str]:
    return {k: m["run_id"] for k, m in entries(cache_dir).items()}


def set_params(survey: Path, params: str) -> None:
    text = survey.read_text().split("params:")[0]
    survey.write_text(text + params)


def test_rerun_and_parameter_invalidation(tiny_survey):
    cache = tiny_survey.parent / "cache"
    lampflow("run", tiny_survey, "--scheduler", "sync")
    first = run_ids(cache)
    assert {s for s, _ in first} == {"frames", "brightness", "histogram", "summary"}
    assert len([1 for s, _ in first if s == "brightness"]) == 5      # 40 frames / batches of 8

    lampflow("run", tiny_survey, "--scheduler", "sync")           # nothing changed: nothing recomputed
    assert run_ids(cache) == first

    set_params(tiny_survey, "params: {histogram: {bins: 8}}\n")   # only histogram declares bins
    lampflow("run", tiny_survey, "--scheduler", "sync")
    second = run_ids(cache)
    new = {k for k in second if k not in first}
    assert {s for s, _ in new} == {"histogram"} and len(new) == 5

    set_params(tiny_survey, "params: {histogram: {bins: 8}, brightness: {gain: 2.0}}\n")
    lampflow("run", tiny_survey, "--scheduler", "sync")
    third = run_ids(cache)
    new = {k for k in third if k not in second}
    # brightness declares gain; histogram and summary read brightness; frames does not
    assert {s for s, _ in new} == {"brightness", "histogram", "summary"}
    summary = json.loads((tiny_survey.parent / "reports" / "summary.json").read_text())
    assert summary["rows"] == 40


def test_code_change_invalidates_that_stage(tmp_path):
    fixture = tmp_path / "fixture"
    shutil.copytree(TOY_PIPELINE.parent, fixture, ignore=shutil.ignore_patterns("__pycache__"))
    survey = make_tiny_survey(tmp_path / "s")
    pipe = fixture / "pipeline.yaml"
    lampflow("run", survey, "--scheduler", "sync", pipeline=pipe)
    before = run_ids(survey.parent / "cache")
    with open(fixture / "toy_hist.py", "a") as fh:
        fh.write("\n# an edit that changes the file's bytes\n")
    lampflow("run", survey, "--scheduler", "sync", pipeline=pipe)
    after = run_ids(survey.parent / "cache")
    new = {k for k in after if k not in before}
    assert {s for s, _ in new} == {"histogram"}


def test_status_json_and_clean(tiny_survey):
    lampflow("run", tiny_survey, "--scheduler", "sync", "--until", "brightness")
    st = json.loads(lampflow("status", tiny_survey, "--json").stdout)
    assert st["stages"]["brightness"] == {**st["stages"]["brightness"], "done": 5, "expected": 5}
    assert st["stages"]["summary"]["done"] == 0 and st["stages"]["summary"]["expected"] == 1
    assert st["frames"]["total"] == 40 and st["frames"]["skipped"] == 0
    lampflow("clean", tiny_survey, "--stage", "brightness")
    st = json.loads(lampflow("status", tiny_survey, "--json").stdout)
    assert st["stages"]["brightness"]["done"] == 0 and st["stages"]["frames"]["done"] == 5


def test_report_recomputes_nothing(tiny_survey):
    cache = tiny_survey.parent / "cache"
    lampflow("run", tiny_survey, "--scheduler", "sync")
    before = run_ids(cache)
    shutil.rmtree(tiny_survey.parent / "reports")
    lampflow("report", tiny_survey)
    assert run_ids(cache) == before
    assert (tiny_survey.parent / "reports" / "summary.json").is_file()
    timing = json.loads((tiny_survey.parent / "reports" / "timing" / "records.json").read_text())
    # the volatile page is rendered from the metadata records of every entry
    assert timing["entries"] == len(before) and timing["frames_timed"] == 40 * 2
    assert timing["stages"] == ["brightness", "frames", "histogram", "summary"]


@pytest.mark.parametrize("delays", [(0.8, 2.0, 3.5)])
def test_sigkill_resume_is_byte_identical(tmp_path, delays):
    """Kill a run with SIGKILL at several moments; each resume ends identical to a clean run."""
    ref = make_tiny_survey(tmp_path / "ref", extra="params: {brightness: {sleep_s: 0.04}, summary: {sleep_s: 0.3}}\n")
    lampflow("run", ref, "--scheduler", "sync")
    reference = artifact_bytes(ref.parent / "cache", ref.parent / "reports")
    for i, delay in enumerate(delays):
        s = make_tiny_survey(tmp_path / f"k{i}", extra="params: {brightness: {sleep_s: 0.04}, summary: {sleep_s: 0.3}}\n")
        cache = s.parent / "cache"
        proc = subprocess.Popen([PY, "-m", "lampflow.cli", "--pipeline", str(TOY_PIPELINE), "run", str(s),
                                 "--scheduler", "sync", "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        killed = entries(cache) if cache.exists() else {}
        killed_meta = {k: (cache / "objects" / k[0] / k[1] / "meta.json").read_bytes() for k in killed}
        lampflow("run", s, "--scheduler", "sync")
        final = entries(cache)
        assert not (cache / "tmp").exists() or not any((cache / "tmp").iterdir())
        # what was committed before the kill is untouched; only the rest was computed by the resume
        for k, raw in killed_meta.items():
            assert (cache / "objects" / k[0] / k[1] / "meta.json").read_bytes() == raw
        resumed = {m["run_id"] for k, m in final.items() if k not in killed}
        assert len(resumed) <= 1
        assert len(final) == len(entries(ref.parent / "cache"))
        assert artifact_bytes(cache, s.parent / "reports") == reference
    # the delays must have hit different moments (else the test proves little)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_schedulers_give_identical_artifacts(tmp_path):
    results = {}
    port = _free_port()
    bindir = Path(PY).parent
    sched = subprocess.Popen([str(bindir / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                              "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = subprocess.Popen([str(bindir / "dask"), "worker", f"tcp://127.0.0.1:{port}", "--nworkers", "2",
                               "--nthreads", "1", "--no-dashboard"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        for name, args in [("sync", ["--scheduler", "sync"]),
                           ("processes", ["--scheduler", "processes", "--workers", "2"]),
                           ("local", ["--scheduler", "local", "--workers", "2"]),
                           ("address", ["--scheduler", f"tcp://127.0.0.1:{port}"])]:
            s = make_tiny_survey(tmp_path / name)
            lampflow("run", s, *args, timeout=240)
            results[name] = artifact_bytes(s.parent / "cache", s.parent / "reports")
            if name == "address":   # the work really ran on the external workers
                pids = {m["pid"] for m in entries(s.parent / "cache").values()}
                assert pids and os.getpid() not in pids
        # a cache the workers do not see (not on shared storage) is an input error before any task runs
        from distributed import Client
        from lampflow.engine import _check_workers_see, build_plan
        from lampflow.errors import InputError
        from lampflow.pipeline import load_pipeline
        from lampflow.survey import load_survey
        s = make_tiny_survey(tmp_path / "unshared")
        plan = build_plan(TOY_PIPELINE, load_survey(s, load_pipeline(TOY_PIPELINE)), s.parent / "cache")
        with Client(f"tcp://127.0.0.1:{port}", timeout="30s") as client:
            _check_workers_see(client, plan, None)                      # everything readable: no error
            # the 2 worker processes of one `dask worker --nworkers 2` share the host's cores
            from lampflow.engine import _dask_worker_threads, task_threads
            assert client.submit(_dask_worker_threads, pure=False).result() == task_threads(2)
            with pytest.raises(InputError, match="cannot read .*not-mounted.*every worker sees"):
                _check_workers_see(client, plan, tmp_path / "not-mounted" / "plan.pickle")
    finally:
        worker.terminate()
        sched.terminate()
        worker.wait(30)
        sched.wait(30)
    ref = results["sync"]
    assert len(ref) > 10
    for name, got in results.items():
        assert got == ref, name


def test_processes_scheduler_runs_batches_on_every_worker(tmp_path):
    # 5 batches of 8 frames, 0.04 s per frame: with 2 worker processes both must take batches
    # (dask's default chunksize once handed every ready batch to one process)
    s = make_tiny_survey(tmp_path / "p", extra="params: {brightness: {sleep_s: 0.04}}\n")
    lampflow("run", s, "--scheduler", "processes", "--workers", "2", timeout=240)
    meta = entries(s.parent / "cache")
    starts = sorted((m["started"], m["started"] + m["seconds"], m["pid"])
                    for (stage, _), m in meta.items() if stage == "brightness")
    assert len(starts) == 5 and len({pid for *_, pid in starts}) == 2
    assert any(a[1] > b[0] for a, b in zip(starts, starts[1:]))     # two batches overlapped in time


def test_two_concurrent_runs_share_one_cache(tmp_path):
    s = make_tiny_survey(tmp_path / "c", extra="params: {brightness: {sleep_s: 0.03}}\n")
    log = tmp_path / "computed.log"
    env = {"LAMPFLOW_TOY_LOG": str(log)}
    cmd = [PY, "-m", "lampflow.cli", "--pipeline", str(TOY_PIPELINE), "run", str(s), "--scheduler", "threads",
           "--workers", "2", "--quiet"]
    procs = [subprocess.Popen(cmd, env={**os.environ, **env}, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for _ in range(2)]
    for p in procs:
        out, err = p.communicate(timeout=240)
        assert p.returncode == 0, err
    lines = log.read_text().split()
    assert len(lines) == 40        # every frame's brightness computed exactly once across both runs
    cache = s.parent / "cache"
    ref = make_tiny_survey(tmp_path / "r", extra="params: {brightness: {sleep_s: 0.03}}\n")
    lampflow("run", ref, "--scheduler", "sync")
    assert artifact_bytes(cache, s.parent / "reports") == artifact_bytes(ref.parent / "cache", ref.parent / "reports")


def test_drop_after_use_removes_entries_and_rerun_computes_nothing(tmp_path):
    s = make_tiny_survey(tmp_path / "d", extra="drop_after_use: [brightness]\n")
    cache = s.parent / "cache"
    lampflow("run", s, "--scheduler", "sync")
    first = run_ids(cache)
    assert not any(st == "brightness" for st, _ in first)       # dropped once histogram and summary committed
    assert sum(1 for st, _ in first if st == "histogram") == 5
    st = json.loads(lampflow("status", s, "--json").stdout)["stages"]
    assert st["brightness"]["done"] == 0 and st["brightness"]["dropped"] == st["brightness"]["expected"] == 5
    assert st["histogram"]["done"] == 5 and st["histogram"]["dropped"] == 0
    lampflow("run", s, "--scheduler", "sync")
    assert run_ids(cache) == first                              # not recomputed: nothing missing needs it
    lampflow("run", s, "--scheduler", "sync", "--force", "histogram")
    forced = run_ids(cache)
    new = {k for k in forced if k not in first or forced[k] != first[k]}
    # recomputing histogram needs brightness again (then dropped again)
    assert {st for st, _ in new} == {"histogram"} and not any(st == "brightness" for st, _ in forced)


def test_per_frame_zarr_is_streamed_one_frame_at_a_time(tmp_path):
    """A batch's zarr arrays are written and read one frame at a time: a task's memory
    grows by about one frame's arrays, not the batch's (8 frames × 48 MiB here)."""
    from lampflow.cache import read_output

    mb, batch = 48, 8
    s = make_tiny_survey(tmp_path / "m", n_frames=16, batch_size=batch, extra=f"params: {{ballast: {{mb: {mb}}}}}\n")
    pipeline = TOY_PIPELINE.with_name("pipeline_memory.yaml")
    lampflow("run", s, "--scheduler", "sync", pipeline=pipeline)
    recs = entries(s.parent / "cache")
    for stage in ("ballast", "reader"):
        growth = [m["peak_rss_bytes"] - m["rss_start_bytes"] for (st, _), m in recs.items() if st == stage]
        assert len(growth) == 2
        # the whole batch would be 8 × 48 MiB = 384 MiB
        assert max(growth) < 3 * mb * (1 << 20), (stage, [g / (1 << 20) for g in growth])
    sums = [read_output(d, "sums", "parquet") for st, _, d in Cache(s.parent / "cache").entries("reader")]
    for df in sums:
        assert len(df) == batch
        assert (df.level == df.stored_level).all() and (df.first == df.level).all()
        assert (df.n == mb * (1 << 20) // 8).all()


def test_per_frame_stage_gets_its_frame_pose_and_only_its_batch_poses_key_it(tmp_path):
    """A per-frame stage reading frame_poses gets its frame's row; editing the poses of one
    batch's frames re-runs that batch only."""
    import numpy as np
    import pandas as pd

    from lampflow.cache import read_output

    s = make_tiny_survey(tmp_path / "p", n_frames=24, batch_size=8)
    pipeline = TOY_PIPELINE.with_name("pipeline_poses.yaml")
    lampflow("run", s, "--scheduler", "sync", pipeline=pipeline)
    cache = s.parent / "cache"
    rows = pd.concat([read_output(d, "pose", "parquet") for _, _, d in Cache(cache).entries("posed")])
    assert len(rows) == 24 and (rows.n_rows == 1).all() and not rows.has_frame_id.any()
    # the tiny survey walks x = 0.5 m/s from t0 = 0 at 30 fps: the row is the frame's own
    assert np.allclose(rows.tx, 0.5 * rows.frame_id / 30.0, atol=1e-9)
    first = run_ids(cache)
    # move the 2 Hz trajectory from t = 1 s on: only frames after t = 0.5 s (frame 15)
    # interpolate a moved pose, i.e. the third batch (frames 16-23)
    poses = s.parent / "poses.tum"
    out = []
    for ln in poses.read_text().splitlines():
        f = ln.split()
        if f and not f[0].startswith("#") and float(f[0]) >= 1.0:
            f[2] = "0.25"                                  # ty
        out.append(" ".join(f))
    poses.write_text("\n".join(out) + "\n")
    lampflow("run", s, "--scheduler", "sync", pipeline=pipeline)
    again = entries(cache)
    redone = sorted(m["batch"] for k, m in again.items() if k[0] == "posed" and k not in first)
    assert redone == [2]


def test_drop_after_use_drops_each_output_once_its_readers_committed(tmp_path):
    """drop_after_use deletes an entry's output once every reader of *that output* has
    committed: the big arrays go after the per-frame reader, the table a volatile stage
    reads stays. A rerun computes nothing; a reader forced to rerun gets the entry back."""
    s = make_tiny_survey(tmp_path / "o", n_frames=16, batch_size=8,
                         extra="drop_after_use: [ballast]\nparams: {ballast: {mb: 1.0}}\n")
    pipeline = TOY_PIPELINE.with_name("pipeline_memory.yaml")
    cache = Cache(s.parent / "cache")
    lampflow("run", s, "--scheduler", "sync", pipeline=pipeline)
    ents = list(cache.entries("ballast"))
    assert len(ents) == 2
    for _, key, d in ents:
        assert cache.dropped_outputs("ballast", key) == {"arrays"} and not cache.has("ballast", key)
        assert not (d / "arrays.zarr").exists() and (d / "info.parquet").exists()
    assert (s.parent / "reports" / "show.txt").read_text() == "16 frames, 16 sums\n"   # published from the kept table
    st = json.loads(lampflow("status", s, "--json", pipeline=pipeline).stdout)["stages"]["ballast"]
    assert st["done"] == 0 and st["dropped"] == st["expected"] == 2
    # sizes: the record's `bytes` (the outputs at commit) while nothing is dropped, else the files left
    from lampflow.cache import dir_bytes
    for stage, key, d in cache.entries():
        on_disk = dir_bytes(d) - (d / "meta.json").stat().st_size
        if stage == "ballast":
            assert cache.meta(stage, key)["bytes"] > on_disk > 0      # the arrays went
            assert cache.entry_bytes(stage, key) == dir_bytes(d)
        else:
            assert cache.entry_bytes(stage, key) == cache.meta(stage, key)["bytes"] == on_disk
    assert st["bytes"] == sum(dir_bytes(d) for _, _, d in ents)
    first = run_ids(s.parent / "cache")
    lampflow("run", s, "--scheduler", "sync", pipeline=pipeline)
    assert run_ids(s.parent / "cache") == first                     # nothing recomputed
    lampflow("run", s, "--scheduler", "sync", "--force", "reader", pipeline=pipeline)
    again = run_ids(s.parent / "cache")
    assert {st for st, _ in again if again[(st, _)] != first.get((st, _))} == {"ballast", "reader"}
    assert all(cache.dropped_outputs("ballast", k) == {"arrays"} for _, k, _ in cache.entries("ballast"))


def test_worker_threads_are_capped_to_cores_over_workers(tmp_path):
    """A run's threads = the machine's cores: each worker process's tasks get cores // workers
    (OpenCV, zarr's codec pools; BLAS / numba through the environment the worker starts with)."""
    from lampflow.cache import read_output
    from lampflow.engine import machine_cores

    pipeline = TOY_PIPELINE.with_name("pipeline_threads.yaml")
    cores = machine_cores()
    for workers in (1, 2):
        s = make_tiny_survey(tmp_path / f"w{workers}", n_frames=16, extra="params: {threads: {sleep_s: 0.05}}\n")
        lampflow("run", s, "--scheduler", "processes", "--workers", str(workers), pipeline=pipeline, timeout=240)
        seen = pd.concat([read_output(d, "threads", "parquet") for _, _, d in Cache(s.parent / "cache").entries("threads")])
        want = max(1, cores // workers)
        assert len(seen) == 16
        for col in ("cv2", "zarr", "io", "numba", "openblas_env"):
            assert set(seen[col]) == {want}, (workers, col, seen[col].tolist())


def test_tuned_malloc_returns_freed_frame_arrays_to_the_os(tmp_path):
    """Frame-sized arrays allocated and freed by worker threads, a few results kept: with the
    engine's malloc tuning the RSS goes back to where it was; with glibc's dynamic mmap
    threshold it kept ~40-70 MB even after malloc_trim (measured on this machine)."""
    from lampflow.engine import _libc

    if _libc() is None:
        pytest.skip("malloc is not glibc's")
    script = tmp_path / "frag.py"
    script.write_text(
        "import sys, numpy as np, psutil\n"
        "from concurrent.futures import ThreadPoolExecutor\n"
        "from lampflow.engine import tune_malloc, release_memory\n"
        "assert tune_malloc()\n"
        "pr = psutil.Process()\n"
        "big = np.ones(32 << 17); del big   # a freed 32 MiB block: glibc's dynamic threshold would rise\n"
        "base = pr.memory_info().rss\n"
        "def roi(i):\n"
        "    r = np.random.default_rng(i)\n"
        "    tmp = [np.ones(int(r.integers(1 << 17, 12 << 17))) for _ in range(3)]   # 1-12 MiB temporaries\n"
        "    return np.ones(int(r.integers(1000, 50000)))                          # a result kept\n"
        "keep = []\n"
        "for i in range(30):\n"
        "    with ThreadPoolExecutor(2) as pool:\n"
        "        keep.append(list(pool.map(roi, range(4 * i, 4 * i + 4))))\n"
        "    keep = keep[-3:]\n"
        "release_memory()\n"
        "print((pr.memory_info().rss - base) / 2**20)\n")
    res = subprocess.run([PY, str(script)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert float(res.stdout) < 20.0, res.stdout


def test_zarr_writes_reuse_one_codec_pool_and_round_trip_every_codec(tmp_path, monkeypatch):
    """write_zarr keeps its threads between calls (asyncio.run made a loop and a new thread
    pool per frame group) and every codec spec round-trips."""
    import threading

    import numpy as np

    from lampflow.artifacts import ArrayTree
    from lampflow.cache import ZARR_CODEC, read_zarr, write_zarr, zarr_codec

    rng = np.random.default_rng(1)
    tree = ArrayTree({"roi_0/dt3": rng.random((6, 20, 30)).astype(np.float16),
                      "roi_0/dt3_smooth": rng.random((6, 20, 30)).astype(np.float32),
                      "roi_0/segments": np.zeros((0, 4), np.float32)}, attrs={"roi_0": {"box": [1, 2, 3, 4]}})
    for codec in ("none", "zstd-1", "zstd--1", "blosc-lz4-5-shuffle", ZARR_CODEC):
        store = tmp_path / f"{codec}.zarr"
        write_zarr(store, ArrayTree(), codec=codec)
        started = []
        start = threading.Thread.start
        monkeypatch.setattr(threading.Thread, "start", lambda self: (started.append(self), start(self))[1])
        for f in range(12):
            write_zarr(store, tree, group=f"frame_{f}", codec=codec)
        monkeypatch.setattr(threading.Thread, "start", start)
        assert len(started) < 12, (codec, len(started))          # not a new pool per call
        for f in (0, 11):
            back = read_zarr(store, f"frame_{f}")
            assert back.attrs["roi_0"] == {"box": [1, 2, 3, 4]}
            for k in tree:
                assert back[k].dtype == tree[k].dtype and np.array_equal(back[k], tree[k]), (codec, k)
    with pytest.raises(ValueError):
        zarr_codec("gzip-9")


def _zarr_files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def _odd_tree():
    """Every dtype kind and shape the cache may meet: 0-d, empty, 1-byte, non-native byte
    order, bool, complex, fixed-width bytes, datetime, nested and attribute-only groups."""
    import numpy as np

    from lampflow.artifacts import ArrayTree

    rng = np.random.default_rng(7)
    return ArrayTree({
        "roi_0/dt3": (rng.random((6, 20, 30)) * 30).astype(np.float16),
        "roi_0/dt3_smooth": rng.random((6, 20, 30)).astype(np.float32),
        "roi_0/segments": np.zeros((0, 4), np.float32),
        "roi_1/dt3": np.full((60, 3, 2), np.float16(30.0)),
        "a/b/c/i8": rng.integers(-128, 127, (13, 4)).astype(np.int8),
        "u16": np.arange(7, dtype=np.uint16), "be_f8": np.arange(5, dtype=">f8") / 3,
        "scalar": np.float64(3.5), "flags": np.array([True, False, True]),
        "names": np.array([b"ab", b"c"]), "cplx": (rng.random(3) + 1j).astype(np.complex64),
        "i64": np.arange(130, dtype=np.int64).reshape(13, 10),
        "specials": np.array([np.nan, np.inf, -np.inf, -0.0]),
        "when": np.array(["2020-01-01T00:00:01"], "datetime64[s]")},
        attrs={"": {"n_bins": 60, "orientation": "theta in [0, pi)", "dropped": {}},
               "roi_0": {"box": [135, 0, 372, 207], "origin": [135, 0]}, "empty_group": {},
               "g2/sub": {"k": [1.5, None]}})


@pytest.mark.parametrize("chunk_bytes", [64 << 20, 64])
def test_zarr_fast_path_writes_zarrs_own_files_and_reads_every_dtype_back_exactly(tmp_path, monkeypatch, chunk_bytes):
    """write_zarr's synchronous path writes byte for byte the files zarr's own API writes
    (so entries already on disk and new ones are one format, under the same keys), for
    every codec, at the root and under a frame group, one chunk or (tiny CHUNK_BYTES) many
    chunks per array; read_zarr gives back every array exactly (values, shape, native
    dtype, writable) and every group's attrs, as zarr's own reader does."""
    import warnings

    import numpy as np

    from lampflow import cache
    from lampflow.artifacts import ArrayTree

    warnings.simplefilter("ignore")           # zarr: fixed-width bytes have no v3 spec yet
    monkeypatch.setattr(cache, "CHUNK_BYTES", chunk_bytes)
    tree = _odd_tree()
    for codec in ("none", "zstd-1", "blosc-lz4-5-shuffle"):
        for group in ("", "frame_3", "a/frame_4"):
            zarr_own, ours = tmp_path / f"{codec}-{chunk_bytes}-{group.replace('/', '_')}-zarr", tmp_path / "ours"
            shutil.rmtree(ours, ignore_errors=True)
            if group:                        # as the engine does: an empty root first
                cache._run_async(cache._write_zarr_async(zarr_own, ArrayTree(), "", cache.zarr_codec(codec)))
                cache.write_zarr(ours, ArrayTree(), codec=codec)
            cache._run_async(cache._write_zarr_async(zarr_own, tree, group, cache.zarr_codec(codec)))
            cache.write_zarr(ours, tree, group=group, codec=codec)
            want, got = _zarr_files(zarr_own), _zarr_files(ours)
            assert sorted(got) == sorted(want), (codec, group, sorted(set(got) ^ set(want)))
            assert [k for k in want if got[k] != want[k]] == [], (codec, group)
            if chunk_bytes == 64:
                assert (ours / group / "i64" / "c" / "12" / "0").is_file()    # 13 one-row chunks

            for store in (zarr_own, ours):
                back = cache.read_zarr(store, group)
                arrays, attrs = cache._read_zarr_generic(store, group)      # zarr's own reader
                assert list(back) == list(arrays) == sorted(tree)
                assert back.attrs == {k: v for k, v in tree.attrs.items() if v or k == ""} == attrs
                for k, v in tree.items():
                    b = back[k]
                    assert b.dtype == v.dtype.newbyteorder("=") and b.shape == v.shape, (codec, k, b.dtype, b.shape)
                    assert np.array_equal(b, v, equal_nan=v.dtype.kind in "fc"), (codec, k)
                    assert np.array_equal(b, np.asarray(arrays[k][...]), equal_nan=v.dtype.kind in "fc"), (codec, k)
                    assert b.flags.writeable and (b.ndim == 0 or b.flags.c_contiguous), (codec, k)
    # rewriting a group replaces it (zarr's mode "w"), leaving its siblings alone
    cache.write_zarr(ours, tree, group="a/frame_5")
    cache.write_zarr(ours, ArrayTree({"x": np.ones(3)}), group="a/frame_4")
    assert sorted(cache.read_zarr(ours, "a/frame_4")) == ["x"]
    assert sorted(cache.read_zarr(ours, "a")) == ["frame_4/x"] + [f"frame_5/{k}" for k in sorted(tree)]
    assert cache.read_zarr(ours, "no_such_frame") == {}


def test_zarr_fast_path_makes_few_store_calls_and_lazy_reads_decode_on_access(tmp_path, monkeypatch):
    """A frame of 6 arrays in 3 groups: zarr's async API made 76 store calls to write it
    (33 reads among them) and 22 to read it; the synchronous path writes each of its 9
    documents and 6 chunks once and reads nothing while writing. A lazy read opens only
    the documents: an array's chunk is read and decoded when the array is first read,
    once."""
    import numcodecs.zstd
    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    from tensor_codecs import StoreCalls

    from lampflow.artifacts import ArrayTree
    from lampflow.cache import LazyArrayTree, read_zarr, write_zarr

    rng = np.random.default_rng(3)
    tree = ArrayTree(attrs={"": {"n_bins": 60}})
    for r in range(2):
        tree[f"roi_{r}/dt3"] = (rng.random((60, 40, 50)) * 30).astype(np.float16)
        tree[f"roi_{r}/dt3_smooth"] = rng.random((60, 40, 50)).astype(np.float32)
        tree[f"roi_{r}/segments"] = rng.random((5, 4)).astype(np.float32)
        tree.group_attrs(f"roi_{r}")["box"] = [r, 0, 50, 40]
    store = tmp_path / "t.zarr"
    write_zarr(store, ArrayTree(), codec="zstd-1")
    with StoreCalls() as calls:
        write_zarr(store, tree, group="frame_0", codec="zstd-1")
    assert dict(calls.count) == {"set_sync": 9 + 6}, dict(calls.count)

    decoded = []
    real = numcodecs.zstd.decompress
    monkeypatch.setattr(numcodecs.zstd, "decompress", lambda *a, **k: (decoded.append(1), real(*a, **k))[1])
    with StoreCalls() as calls:
        lazy = read_zarr(store, "frame_0", lazy=True)
    assert isinstance(lazy, LazyArrayTree) and sorted(lazy) == sorted(tree) and decoded == []
    assert dict(calls.count) == {"get_sync": 1 + 2 + 6}, dict(calls.count)       # documents only
    assert lazy.attrs["roi_1"] == {"box": [1, 0, 50, 40]}
    # a chunk spoilt after the lazy read: only reading that array notices
    (store / "frame_0" / "roi_0" / "dt3_smooth" / "c" / "0" / "0" / "0").write_bytes(b"not zstd")
    with StoreCalls() as calls:
        a = lazy["roi_1/dt3"]
    assert dict(calls.count) == {"get_sync": 1}                                    # its one chunk
    assert len(decoded) == 1 and np.array_equal(a, tree["roi_1/dt3"])
    assert lazy["roi_1/dt3"] is a and len(decoded) == 1                          # decoded once
    with pytest.raises(RuntimeError):
        lazy["roi_0/dt3_smooth"]
    assert np.array_equal(lazy["roi_0/segments"], tree["roi_0/segments"])


def test_zarr_reader_falls_back_to_zarr_for_layouts_it_does_not_cover(tmp_path):
    """Stores the cache does not write itself — a sharded array, a group with consolidated
    metadata — are read by zarr's own API, with the same values."""
    import numpy as np
    import zarr

    from lampflow.cache import read_zarr

    data = np.arange(64 * 10, dtype=np.float32).reshape(64, 10)
    root = zarr.open_group(tmp_path / "s.zarr", mode="w", zarr_format=3)
    root.attrs["k"] = 1
    a = root.create_array("g/sharded", shape=data.shape, dtype=data.dtype, chunks=(8, 10), shards=(32, 10))
    a[...] = data
    back = read_zarr(tmp_path / "s.zarr")
    assert np.array_equal(back["g/sharded"], data) and back.attrs[""] == {"k": 1}
    zarr.consolidate_metadata(tmp_path / "s.zarr")
    assert np.array_equal(read_zarr(tmp_path / "s.zarr", lazy=True)["g/sharded"], data)


def test_rows_per_frame_is_the_groupby_split(tmp_path):
    """A per-frame stage's input table split per frame by slices (rows in frame order) or by
    groupby (any other order): the same keys, order, rows and dtypes as groupby + drop."""
    import numpy as np

    from lampflow.engine import _rows_per_frame

    df = pd.DataFrame({"frame_id": np.array([2, 2, 5, 7, 7, 7], np.int64), "x": np.arange(6.0),
                       "s": pd.Series(list("abcdef"), dtype="str"), "k": [True, False] * 3})
    for v in (df, df.iloc[::-1], df.iloc[[2, 0, 1, 5, 3, 4]], df.iloc[0:0], df.iloc[2:3]):
        got = _rows_per_frame(v)
        ref = {k: g.drop(columns="frame_id").reset_index(drop=True) for k, g in v.groupby("frame_id")}
        assert list(got) == list(ref) and [type(k) for k in got] == [type(k) for k in ref]
        for k in ref:
            pd.testing.assert_frame_equal(got[k], ref[k], check_exact=True)
    got = _rows_per_frame(df)
    got[7].loc[0, "x"] = -1.0                       # a stage changing its frame's rows: not the others'
    assert df.x.tolist() == list(np.arange(6.0)) and _rows_per_frame(df)[7].x.tolist() == [3.0, 4.0, 5.0]
