"""The engine: plan a survey's DAG of cached stage entries and run it on dask.

Knows nothing about lamps. It reads pipeline.yaml and survey.yaml, opens frames
and poses, loads the declared sources, computes every entry's cache key up front
(keys depend on lineage: stage, code digest, parameters, the keys of its inputs),
schedules the entries that are not committed yet — per-frame stages as one dask
task per stage per batch of consecutive frames, global stages after all batches —
and publishes declared outputs into the survey's reports directory.

Tasks return only cache keys; every task reads its inputs from and writes its
outputs to the cache, so sync, threads, processes, a ``LocalCluster`` and a remote
cluster all produce the same entries (the cache must be on storage every worker
sees).
"""
from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import importlib.util
import json
import os
import pickle
import platform
import shutil
import socket
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

from . import __version__
from .artifacts import ArrayTree
from .cache import (Cache, canonical_json, dataframe_bytes, dir_bytes, digest_json, output_path, read_output,
                    read_zarr, write_output, write_zarr)
from .camera import Camera, read_camera_yaml
from .errors import InputError, PipelineError
from .frames import FrameSource, open_frame_source
from .pipeline import Pipeline, StageSpec, import_object, load_pipeline
from .poses import interpolate, read_tum
from .survey import Survey, load_survey

#: bump when the engine changes how entries are computed or stored
ENGINE_FORMAT = 1
FRAMES = "frames"              # the engine's own per-batch frame-check entries
FRAME_SAMPLES_COUNT = 6
POSE_COLUMNS = ["frame_id", "t", "tx", "ty", "tz", "qx", "qy", "qz", "qw"]   # source frame_poses


def project_root() -> Path:
    return Path(__file__).resolve().parent.parent


# ------------------------------------------------------------------------------------
# per-process memo of expensive, immutable things (pipelines, sources, global entries)

def _pipeline(path: str) -> Pipeline:
    try:
        st = os.stat(path)
        stamp = (st.st_mtime_ns, st.st_size)
    except OSError:
        stamp = None            # load_pipeline names the unreadable file
    return _pipeline_at(path, stamp)


@functools.lru_cache(maxsize=8)
def _pipeline_at(path: str, stamp) -> Pipeline:
    """Memo per file version: an edited pipeline.yaml is loaded (and checked) again."""
    return load_pipeline(path)


def cached_pipeline(path: str | Path) -> Pipeline:
    """The pipeline at ``path``, loaded and checked once per process (build_plan's own)."""
    return _pipeline(str(Path(path).resolve()))


_VALUES: dict[str, Any] = {}
_VALUES_LOCK = threading.Lock()


def _memo(key: str, make: Callable[[], Any]) -> Any:
    with _VALUES_LOCK:
        if key in _VALUES:
            return _VALUES[key]
    value = make()
    with _VALUES_LOCK:
        if len(_VALUES) > 64:
            _VALUES.clear()
        _VALUES.setdefault(key, value)
        return _VALUES[key]


def file_digest(paths) -> str:
    h = hashlib.sha256()
    for p in sorted(Path(p) for p in paths):
        h.update(p.name.encode())
        with open(p, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


# ------------------------------------------------------------------------------------
# the plan

@dataclass
class Task:
    id: str                       # dask key: "stage:batch" or "stage"
    stage: str
    key: str
    batch: int | None
    frame_ids: list[int] | None   # frames of the batch (per-frame stages and frame checks)
    inputs: dict[str, str]        # input name -> upstream entry key / source digest
    deps: list[str]               # task ids read


@dataclass
class Context:
    """Everything a task needs, picklable (sent to worker processes)."""

    pipeline_path: str
    cache_root: str
    run_id: str
    survey_path: str | None
    source_paths: dict[str, str | None]
    source_digests: dict[str, str]
    params: dict[str, dict[str, Any]]
    frames_source: FrameSource | None
    frame_table: pd.DataFrame | None     # frame_id, t, pose_ok, pose_reason, tx..qw
    camera: Camera | None
    T_D_C: np.ndarray | None
    batches: list[list[int]] = field(default_factory=list)          # frame ids of each batch
    batch_keys: dict[str, list[str]] = field(default_factory=dict)  # per-frame stage (and "frames") -> key per batch
    drop_after_use: set[str] = field(default_factory=set)           # stages whose entries go once all readers commit
    dependants: dict[str, list[str]] = field(default_factory=dict)  # task id -> ids of the tasks that read it


@dataclass
class Plan:
    ctx: Context
    tasks: dict[str, Task]
    stages: list[str]             # stages (and "frames") in run order
    n_frames_total: int
    n_frames_posed: int
    memo_records: dict[str, dict] = field(default_factory=dict)   # planning memo to write (execute)

    def stage_tasks(self, stage: str) -> list[Task]:
        return [t for t in self.tasks.values() if t.stage == stage]


def stage_params(pipeline: Pipeline, overrides: dict, stage: str) -> dict:
    p = dict(pipeline.stages[stage].params)
    p.update(overrides.get(stage, {}))
    return p


def build_plan(pipeline_path: Path, survey: Survey | None, cache_root: Path, *,
               source_paths: dict[str, Path | None] | None = None, batch_size: int | None = None,
               until: str | None = None) -> Plan:
    """Validate every input and compute every entry's key. Raises InputError on bad input."""
    pipeline = _pipeline(str(Path(pipeline_path).resolve()))
    run_id = uuid.uuid4().hex
    digests: dict[str, str] = {}
    memo_records: dict[str, Any] = {}
    frames_source = frame_table = camera = T_D_C = None
    if survey is not None:
        frames_source = open_frame_source(survey.frames, survey.base, survey.path)
        camera = read_camera_yaml(survey.intrinsics)
        ids = frames_source.frame_ids
        times = frames_source.times[ids]
        T_D_C = _memo_extrinsic(cache_root, survey, memo_records)
        tq, ok, reason = _memo_frame_poses(cache_root, survey, times, memo_records)
        frame_table = pd.DataFrame({"frame_id": ids.astype(np.int64), "t": times, "pose_ok": ok,
                                    "pose_reason": reason})
        for i, c in enumerate(("tx", "ty", "tz", "qx", "qy", "qz", "qw")):
            frame_table[c] = tq[:, i]
        digests["frame"] = frames_source.digest()
        digests["camera"] = file_digest([survey.intrinsics])
        digests["extrinsic"] = hashlib.sha256(np.round(T_D_C, 12).tobytes()).hexdigest()
        digests["frame_poses"] = hashlib.sha256(dataframe_bytes(frame_table)).hexdigest()
        source_paths = dict(survey.sources)
        overrides = survey.params
        batch_size = batch_size or survey.batch_size
    else:
        overrides = {}
        batch_size = batch_size or 32
    source_paths = {k: (str(v) if v is not None else None) for k, v in (source_paths or {}).items()}
    for name, spec in pipeline.sources.items():
        path = source_paths.get(name)
        if path is None:
            if spec.required:
                raise InputError(survey.path if survey else None, spec.field, "required source is missing")
            digests[name] = "absent"
            continue
        memo_name = _source_memo_name(pipeline, name, path)
        known = _known_source_digest(cache_root, memo_name)
        if known is not None:    # these bytes were loaded and accepted before: the value is loaded when a stage reads it
            digests[name] = known
            continue
        value, files = _load_source(pipeline, name, path)
        digests[name] = file_digest(files)
        _VALUES[f"source:{name}:{digests[name]}"] = value
        memo_records[memo_name] = {"files": [str(f) for f in files], "digest": digests[name],   # as hashed
                                   "dirs": _dir_stamps(path, [str(f) for f in files])}

    wanted = set(pipeline.stages)
    if until is not None:
        if until not in pipeline.stages:
            raise InputError(None, "--until", f"unknown stage '{until}'; stages: {', '.join(pipeline.stages)}")
        wanted = pipeline.ancestors(until) | {until}
    needs_frames = any(pipeline.stages[s].per_frame or any(r.kind == "source" and r.name.startswith("frame")
                                                           for r in pipeline.stages[s].inputs.values())
                       for s in wanted)
    if needs_frames and survey is None:
        raise InputError(None, None, "these stages need a survey (frames and poses)")

    tasks: dict[str, Task] = {}
    batches: list[list[int]] = []
    if survey is not None:
        posed = frame_table.loc[frame_table.pose_ok, "frame_id"].to_list()
        batches = plan_batches(posed, batch_size)
        for b, fids in enumerate(batches):
            key = digest_json({"engine": ENGINE_FORMAT, "stage": FRAMES, "frames": digests["frame"],
                               "ids": fids})
            tasks[f"{FRAMES}:{b}"] = Task(f"{FRAMES}:{b}", FRAMES, key, b, fids, {"frame": digests["frame"]}, [])
    frames_keys = [tasks[f"{FRAMES}:{b}"].key for b in range(len(batches))]
    if survey is not None:
        digests["frame_index"] = digest_json([digests["frame_poses"], frames_keys])
        digests["frame_samples"] = digest_json([digests["frame_index"], digests["frame"], FRAME_SAMPLES_COUNT])

    for sname in pipeline.stages:
        if sname not in wanted or pipeline.stages[sname].volatile:
            continue
        st = pipeline.stages[sname]
        code = pipeline.code_digest(sname)
        params = stage_params(pipeline, overrides, sname)
        per_batch = range(len(batches)) if st.per_frame else [None]
        for b in per_batch:
            inputs, deps = {}, []
            if b is not None:
                deps.append(f"{FRAMES}:{b}")
            for iname, ref in st.inputs.items():
                if ref.kind == "source":
                    inputs[iname] = digests[ref.name]
                    if ref.name == "frame_poses" and b is not None:   # a batch reads its frames' poses only
                        rows = frame_table.loc[frame_table.frame_id.isin(batches[b]), POSE_COLUMNS]
                        inputs[iname] = digest_json(rows.to_numpy().tolist())
                    if ref.name in ("frame_index", "frame_samples"):
                        deps.extend(f"{FRAMES}:{i}" for i in range(len(batches)))
                    continue
                up = pipeline.stages[ref.name]
                if up.per_frame and b is None:
                    ids = [f"{ref.name}:{i}" for i in range(len(batches))]
                    inputs[iname] = digest_json([tasks[i].key for i in ids])
                    deps.extend(ids)
                else:
                    tid = f"{ref.name}:{b}" if up.per_frame else ref.name
                    inputs[iname] = tasks[tid].key
                    deps.append(tid)
            key_doc = {"engine": ENGINE_FORMAT, "stage": sname, "code": code, "params": params,
                       "inputs": inputs, "outputs": st.outputs}
            if b is not None:
                key_doc["frames"] = tasks[f"{FRAMES}:{b}"].key
            key = digest_json(key_doc)
            tid = f"{sname}:{b}" if b is not None else sname
            tasks[tid] = Task(tid, sname, key, b, batches[b] if b is not None else None, inputs,
                              sorted(set(deps)))

    ctx = Context(pipeline_path=str(pipeline.path), cache_root=str(Path(cache_root).resolve()), run_id=run_id,
                  survey_path=str(survey.path) if survey else None, source_paths=source_paths,
                  source_digests=digests, params=overrides, frames_source=frames_source,
                  frame_table=frame_table, camera=camera, T_D_C=T_D_C, batches=batches,
                  batch_keys={s: [tasks[f"{s}:{b}"].key for b in range(len(batches))]
                              for s in [FRAMES] + [s for s in wanted if pipeline.stages[s].per_frame]})
    ctx.drop_after_use = set(survey.drop_after_use) if survey is not None else set()
    for t in tasks.values():
        for d in t.deps:
            ctx.dependants.setdefault(d, []).append(t.id)
    order = ([FRAMES] if batches else []) + [s for s in pipeline.stages if s in wanted]
    n_total = 0 if frame_table is None else len(frame_table)
    n_posed = 0 if frame_table is None else int(frame_table.pose_ok.sum())
    return Plan(ctx, tasks, order, n_total, n_posed, memo_records)


TAIL_SPLIT_MIN_BATCHES = 8


def plan_batches(frame_ids: list[int], batch_size: int) -> list[list[int]]:
    """The per-frame batches: consecutive frames, ``batch_size`` per batch; on surveys of at least
    :data:`TAIL_SPLIT_MIN_BATCHES` batches the last ``batch_size`` frames go in batches of a half, a
    quarter and a quarter of it (shorter surveys keep whole batches, and their caches' keys).

    A function of the frame ids and the batch size only (cache keys depend on a batch's frames:
    resume needs the same batches from the same survey and parameters). The short batches at the
    end, run last (:func:`task_rank`), bound the tail of a run: the last chains candidates →
    refinement are short, so a worker does not wait for another's heavy 32-frame chain. From the
    entry records of a 600-frame lab run (2 workers, 19 batches; /tmp/s7c/sim.py, dask.local's
    LIFO schedule simulated over every placement of the heavy frames): makespan mean / max
    141.7 / 151.5 s in dask's own order, 139.7 / 144.8 s in batch order, 139.9 / 141.6 s with
    this split (the lower bound, work / 2, is 138.7 s). Batch order alone is worse when the survey
    ends heavy, as that lab survey does at the code of its second record set (a loaded run,
    /tmp/s7c/e2e/cache_2): 708.1 s against 697.1 mean / 761.0 max in dask's order, 691.9 s with
    the split, which that run reached (691.7 s; bound 680.2 s).
    """
    ids = list(frame_ids)
    n, b = len(ids), int(batch_size)
    if n < TAIL_SPLIT_MIN_BATCHES * b or b < 4:
        return [ids[i:i + b] for i in range(0, n, b)]
    head, tail = ids[:n - b], ids[n - b:]
    out = [head[i:i + b] for i in range(0, len(head), b)]
    i = 0
    for size in (b // 2, b // 4, b - b // 2 - b // 4):
        out.append(tail[i:i + size])
        i += size
    return out


def task_rank(task_id: str) -> int:
    """Run order of a task: global tasks first (the templates every batch needs), then the batches
    by index, so the short batches at the survey's end run last (:func:`plan_batches`)."""
    stage, _, batch = task_id.partition(":")
    return int(batch) if batch.isdigit() else -1


def _load_source(pipeline: Pipeline, name: str, path: str):
    loader = import_object(pipeline.sources[name].loader, f"source '{name}': loader")
    value, files = loader(Path(path))
    return value, [Path(f) for f in files]


# ------------------------------------------------------------------------------------
# the memo: what a rerun need not redo
#
# ``<cache>/memo/`` holds small records that spare a warm run work whose result is known
# (issue 10): the files a source loader read, with their digest, once the loader accepted
# them (planning then hashes those files instead of loading the catalogue's meshes: trimesh
# alone was 0.5 s of a 2.4 s warm demo rerun), and the outputs of volatile stages per digest
# of their inputs. A record is never needed for correctness: a missing, unreadable or
# outdated one means the work is done again. Planning records are written by execute()
# (a survey that fails validation writes nothing into the cache).

MEMO_DIR = "memo"
MEMO_KEEP = 8                    # volatile outputs kept per stage (the latest ones)


def _source_memo_name(pipeline: Pipeline, name: str, path: str) -> str:
    spec = pipeline.sources[name]
    mod = spec.loader.split(":", 1)[0]
    try:                          # the loader's code: changed validation must see the files again
        found = importlib.util.find_spec(mod)
        code = file_digest([found.origin]) if found is not None and found.has_location else "?"
    except (ImportError, ValueError, OSError):
        code = "?"
    return "source-" + digest_json({"engine": ENGINE_FORMAT, "lampflow": __version__, "source": name,
                                    "path": str(Path(path).resolve()), "loader": spec.loader, "code": code}) + ".json"


def _dir_stamps(source: str, files: list[str]) -> dict[str, int]:
    """mtime_ns of the directories a loader read files from (a file added or removed there, one an
    L3D import may pick instead of the one it read, changes them) and of a directory source itself;
    not of the directory that holds a file source (the survey's folder, where runs may write the
    reports)."""
    src = Path(source)
    dirs = {Path(f).parent for f in files} | ({src} if src.is_dir() else set())
    if not src.is_dir():
        dirs.discard(src.parent)
    return {str(d): os.stat(d).st_mtime_ns for d in sorted(dirs) if d.is_dir()}


def _known_source_digest(cache_root: Path, memo_name: str) -> str | None:
    """The digest of a source's files when the memo lists them, their bytes are unchanged and no
    file was added or removed in their directories since."""
    try:
        rec = json.loads((Path(cache_root) / MEMO_DIR / memo_name).read_text())
        if {d: os.stat(d).st_mtime_ns for d in rec["dirs"]} != rec["dirs"]:
            return None
        return rec["digest"] if file_digest(rec["files"]) == rec["digest"] else None
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _write_memo_records(cache_root: str, records: dict[str, Any]) -> None:
    d = Path(cache_root) / MEMO_DIR
    d.mkdir(parents=True, exist_ok=True)
    for name, rec in records.items():
        tmp = d / f".{name}.{os.getpid()}.tmp"
        tmp.write_bytes(rec if isinstance(rec, bytes) else json.dumps(rec).encode())
        os.replace(tmp, d / name)


def _code_digest(module_file: str) -> str:
    return file_digest([Path(__file__).with_name(module_file)])


def _memo_extrinsic(cache_root: Path, survey: Survey, records: dict) -> np.ndarray:
    """The survey's T_D_C: from the memo when this extrinsic was converted before (the conversion
    imports scipy.spatial, ~0.45 s), else converted and queued for the memo. Exact: JSON keeps a
    float64 bit for bit."""
    name = "extrinsic-" + digest_json({"tq": [float(v) for v in survey.extrinsic_tq],
                                       "code": _code_digest("transforms.py")}) + ".json"
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        T = np.asarray(json.loads((Path(cache_root) / MEMO_DIR / name).read_text())["T"], np.float64).reshape(4, 4)
        return T
    T = np.asarray(survey.T_D_C, np.float64)
    records[name] = {"T": T.ravel().tolist()}
    return T


def _memo_frame_poses(cache_root: Path, survey: Survey, times: np.ndarray, records: dict):
    """:func:`lampflow.poses.interpolate` of the survey's pose file at the frame times, from the memo
    when the same pose file bytes, times and gap settings were interpolated before (SLERP needs
    scipy.spatial); a file that fails validation is never memoized, so its error is raised again."""
    name = None
    with contextlib.suppress(OSError, ValueError, KeyError):   # an unreadable pose file: read_tum says why
        key = digest_json({"poses": file_digest([survey.poses]), "times": hashlib.sha256(
            np.ascontiguousarray(times, np.float64).tobytes()).hexdigest(), "max_gap_s": float(survey.max_gap_s),
            "on_gap": survey.on_gap, "code": _code_digest("poses.py")})
        name = f"frame_poses-{key}.npz"
        with np.load(Path(cache_root) / MEMO_DIR / name, allow_pickle=False) as z:
            tq, ok, reason = z["tq"], z["ok"], z["reason"].tolist()
        if tq.shape == (len(times), 7):
            return tq, ok, reason
    tq, ok, reason = interpolate(read_tum(survey.poses), times, survey.max_gap_s, survey.on_gap)
    if name is None:
        return tq, ok, reason
    import io
    buf = io.BytesIO()
    np.savez(buf, tq=np.asarray(tq, np.float64), ok=np.asarray(ok, bool), reason=np.asarray(reason, dtype=str))
    records[name] = buf.getvalue()
    return tq, ok, reason


# ------------------------------------------------------------------------------------
# intra-task threads: a run's threads = the machine's cores

#: environment read by the libraries at import (a spawned worker imports them after it starts)
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
              "NUMEXPR_NUM_THREADS", "NUMBA_NUM_THREADS")
TASK_THREADS_ENV = "LAMPFLOW_TASK_THREADS"
_THREAD_CAP: list[int | None] = [None]


def machine_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):   # not Linux
        return os.cpu_count() or 1


def task_threads(workers: int) -> int:
    """Threads one task may use when ``workers`` tasks run at once: cores // workers (>= 1)."""
    return max(1, machine_cores() // max(1, int(workers)))


def worker_environ(threads: int) -> dict[str, str]:
    """Environment of a worker process whose tasks may use ``threads`` threads: the BLAS /
    OpenMP / numba pools are sized from it when those libraries are first imported (and
    glibc's mmap threshold, see :func:`tune_malloc`)."""
    env = {k: str(threads) for k in THREAD_ENV}
    env[TASK_THREADS_ENV] = str(threads)
    if mmap_threshold():
        env["MALLOC_MMAP_THRESHOLD_"] = str(mmap_threshold())   # tune_malloc from the process's start
    return env


@contextlib.contextmanager
def _environ(values: dict[str, str]):
    """Set ``values`` in os.environ (inherited by processes started inside), then restore."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run_task_threads(workers: int) -> int:
    """Threads per task of a run with ``workers`` concurrent tasks: $LAMPFLOW_TASK_THREADS when
    the user set it (0: no cap, the libraries' own defaults), else cores // workers."""
    env = os.environ.get(TASK_THREADS_ENV)
    return max(0, int(env)) if env not in (None, "") else task_threads(workers)


def cap_task_threads(threads: int | None = None) -> int:
    """Cap the threads this process's tasks use (OpenCV, zarr's codec pool, blosc; BLAS and
    numba through :func:`worker_environ` at process start). ``threads``: default
    $LAMPFLOW_TASK_THREADS (0: leave the libraries' defaults), else cores // the dask
    worker's threads, else all cores. Measured: one worker used > 1 core (zarr codec threads,
    ROI threads), so 2 workers on 2 cores were only 1.33x one (benchmarks/end_to_end.py)."""
    if threads is None:
        env = os.environ.get(TASK_THREADS_ENV)
        threads = int(env) if env not in (None, "") else (_dask_worker_threads() or machine_cores())
    threads = max(0, int(threads))
    if threads == 0 or _THREAD_CAP[0] == threads:
        return threads
    _THREAD_CAP[0] = threads
    with contextlib.suppress(ImportError):
        import cv2
        cv2.setNumThreads(threads)
    with contextlib.suppress(ImportError):
        import zarr
        zarr.config.set({"threading.max_workers": threads})   # the pool of zarr's synchronous API (reads)
    with contextlib.suppress(ImportError):
        import numcodecs.blosc
        numcodecs.blosc.set_nthreads(threads)
    from . import cache as _cache
    _cache.set_io_threads(threads)                          # the pool of our zarr writes
    return threads


def _dask_worker_threads() -> int | None:
    """In a worker of a dask cluster started by others: cores // the threads of all the worker
    processes on this host (`dask worker --nworkers 2 --nthreads 1` is 2 threads, not 1), as the
    scheduler lists them when this process's first task runs; the worker's own --nthreads when
    the scheduler cannot be asked."""
    if "distributed" not in sys.modules:
        return None
    try:
        from distributed import get_worker
        worker = get_worker()
    except (ValueError, AttributeError):   # not in a worker
        return None
    threads = worker.state.nthreads
    try:
        from distributed import get_client
        from distributed.comm import get_address_host
        host = get_address_host(worker.address)
        workers = get_client().scheduler_info(n_workers=-1)["workers"].values()
        threads = max(threads, sum(w["nthreads"] for w in workers if w.get("host") == host))
    except Exception:   # noqa: BLE001 - an old or unreachable scheduler: this worker's own threads
        pass
    return task_threads(threads)


def _init_worker(threads: int) -> None:
    """ProcessPoolExecutor initializer: the caps before the worker's first task."""
    if threads:
        os.environ.update(worker_environ(threads))
    cap_task_threads(threads)
    tune_malloc()


# ------------------------------------------------------------------------------------
# running one task

class _PeakRSS:
    """Samples this process's RSS every 10 ms while a task runs (psutil)."""

    def __init__(self):
        import psutil
        self._proc = psutil.Process()
        self.start = self.peak = self._proc.memory_info().rss   # start: what the process held before
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.wait(0.01):
            self.peak = max(self.peak, self._proc.memory_info().rss)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak_now()

    def peak_now(self) -> int:
        """The peak so far, including the RSS at this moment."""
        self.peak = max(self.peak, self._proc.memory_info().rss)
        return self.peak


def _versions() -> dict[str, str]:
    out = {"lampflow": __version__, "python": platform.python_version()}
    for mod in ("numpy", "scipy", "cv2", "pandas", "pyarrow", "zarr", "dask"):
        m = sys.modules.get(mod)
        if m is not None:
            out[mod] = getattr(m, "__version__", "?")
    return out


def _source_value(ctx: Context, pipeline: Pipeline, name: str):
    digest = ctx.source_digests.get(name, "")
    if name == "camera":
        return ctx.camera
    if name == "extrinsic":
        return ctx.T_D_C.copy()
    if name == "frame_poses":
        ft = ctx.frame_table
        return ft.loc[ft.pose_ok, POSE_COLUMNS].reset_index(drop=True)
    if name == "frame_index":
        return _memo(f"frame_index:{digest}", lambda: frame_index(ctx))
    if name == "frame_samples":
        return _memo(f"frame_samples:{digest}", lambda: _frame_samples(ctx))
    if name == "run_records":
        return _RECORDS.pop(ctx.run_id, None) or run_records(ctx)
    if digest == "absent":
        return None
    return _memo(f"source:{name}:{digest}", lambda: _load_source(pipeline, name, ctx.source_paths[name])[0])


def frame_index(ctx: Context) -> pd.DataFrame:
    """Every frame of the source: ``frame_id, t, status (ok|skipped), reason``."""
    ft = ctx.frame_table
    cache = Cache(ctx.cache_root)
    decode = {}
    for key in ctx.batch_keys.get(FRAMES, []):
        if cache.committed(FRAMES, key):
            d = read_output(cache.entry_dir(FRAMES, key), "frames", "parquet")
            decode.update(zip(d.frame_id.to_list(), d.reason.to_list()))
    reason = [r if r else decode.get(fid, "") for fid, r in zip(ft.frame_id, ft.pose_reason)]
    return pd.DataFrame({"frame_id": ft.frame_id.to_numpy(), "t": ft.t.to_numpy(),
                         "status": ["ok" if not r else "skipped" for r in reason], "reason": reason})


def _frame_samples(ctx: Context) -> dict[int, np.ndarray]:
    idx = frame_index(ctx)
    ok = idx.loc[idx.status == "ok", "frame_id"].to_numpy()
    if not len(ok):
        return {}
    pick = np.unique(ok[np.linspace(0, len(ok) - 1, min(FRAME_SAMPLES_COUNT, len(ok))).round().astype(int)])
    return {fid: img for fid, img, _ in ctx.frames_source.read(pick) if img is not None}


_LAST_DECODED: dict[str, Any] = {}


def _decode_batch(ctx: Context, fids: list[int]) -> dict[int, np.ndarray]:
    """Decode a batch's frames; the last batch decoded is kept per process (stages of one batch reuse it)."""
    k = f"{ctx.source_digests['frame']}:{fids[0]}:{fids[-1]}:{len(fids)}" if fids else ""
    if _LAST_DECODED.get("key") == k:
        return _LAST_DECODED["frames"]
    frames = {fid: img for fid, img, _ in ctx.frames_source.read(fids) if img is not None}
    _LAST_DECODED.clear()
    _LAST_DECODED.update(key=k, frames=frames)
    return frames


def _load_entry_output(cache: Cache, stage: StageSpec, key: str, output: str):
    return read_output(cache.entry_dir(stage.name, key), output, stage.outputs[output])


def save_plan(plan: Plan) -> Path:
    """Write the plan once where every worker can read it (tasks then carry only ids)."""
    d = Path(plan.ctx.cache_root) / "plans"
    d.mkdir(parents=True, exist_ok=True)
    now = time.time()
    for old in d.glob("*.pickle"):   # plans of runs long finished or crashed
        with contextlib.suppress(OSError):
            if now - old.stat().st_mtime > 7 * 86400:
                old.unlink()
    path = d / f"{plan.ctx.run_id}.pickle"
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as fh:
        pickle.dump(plan, fh, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, path)
    return path


@functools.lru_cache(maxsize=4)
def _saved_plan(cache_root: str, run_id: str) -> Plan:
    with open(Path(cache_root) / "plans" / f"{run_id}.pickle", "rb") as fh:
        return pickle.load(fh)


@dataclass(frozen=True)
class TaskRef:
    """What a dask task carries: where the saved plan is and which task to run.

    An object, not a string: dask would read a string equal to a graph key as a dependency.
    """

    cache_root: str
    run_id: str
    task_id: str


def run_saved_task(ref: TaskRef, *deps) -> str:
    """The dask task: look the task up in the saved plan and run it."""
    plan = _saved_plan(ref.cache_root, ref.run_id)
    return run_task(plan.ctx, plan.tasks[ref.task_id])


def run_task(ctx: Context, task: Task) -> str:
    """Compute and commit one entry unless it is already committed. Returns its key."""
    cache = Cache(ctx.cache_root)
    if cache.has(task.stage, task.key):
        return task.key
    cap_task_threads()          # once per process; $LAMPFLOW_TASK_THREADS, set by execute / the worker set-up
    tune_malloc()
    with cache.compute_lock(task.key):
        if cache.has(task.stage, task.key):
            return task.key
        if cache.committed(task.stage, task.key):   # some outputs were dropped after use: redo it whole
            cache.remove(task.stage, task.key)
        t0 = time.perf_counter()
        started = time.time()
        with cache.writer(task.stage, task.key) as d, _PeakRSS() as rss:
            if task.stage == FRAMES:
                outputs, formats, extra = _compute_frames(ctx, task)
            else:
                outputs, formats, extra = _compute_stage(ctx, task, d)
            for name, value in outputs.items():
                write_output(d, name, formats[name], value)
            seconds = time.perf_counter() - t0   # computing and writing the outputs
            meta = {"key": task.key, "stage": task.stage, "batch": task.batch,
                    "frames": [task.frame_ids[0], task.frame_ids[-1], len(task.frame_ids)] if task.frame_ids else None,
                    "inputs": task.inputs, "params": stage_params(_pipeline(ctx.pipeline_path), ctx.params, task.stage)
                    if task.stage != FRAMES else {},
                    "run_id": ctx.run_id, "started": started, "seconds": seconds, "peak_rss_bytes": rss.peak_now(),
                    # the machine's 1-minute load when the entry was done (timing page: how contended the run was)
                    "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
                    "rss_start_bytes": rss.start, "host": socket.gethostname(), "pid": os.getpid(),
                    "versions": _versions(), **extra}
            cache.commit(d, task.stage, task.key, meta)
    _drop_used_inputs(ctx, task, cache)
    release_memory()
    return task.key


# --- glibc malloc: a worker's memory bounded over a long survey ---------------------
#
# Measured (demo survey 2,000 frames, its first 12 batches of 32 frames run task by task
# in one process, RSS / glibc mallinfo2 after each batch, /tmp/s4d/probe.py): the bytes
# malloc had in use stayed at 179 MB from the first batch on, but the free bytes kept in
# glibc's arenas grew 191 -> 577 MB and the RSS 789 -> 1200 MB. glibc's mmap threshold is
# dynamic: once a large block (a frame's tensors, MBs) is freed, blocks up to that size
# (<= 32 MiB) come from the arenas, whose freed space fragments and stays resident;
# malloc_trim alone gave it back only in part (RSS 913 MB after 8 batches). A fixed
# threshold (blocks above it mmapped, unmapped when freed) plus malloc_trim between tasks:
#   1 MiB: RSS 672 -> 714 MB over the 12 batches; 8 MiB: 640 -> 670 MB, flat from the 5th.
# The price is page faults of the mmapped blocks: CPU of 4 batches (4 probes at once)
# glibc's default 46.2 s (RSS 960 MB), 1 MiB 51.9 s, 4 MiB 50.4 s, 8 MiB 48.9 s (RSS 668 MB);
# of 12 batches (2 probes at once) default 123.8 s (RSS 687 -> 929 MB), 8 MiB 135.8 s
# (+10 %; RSS 660 -> 694 MB). Either way the RSS reaches a plateau; the fixed threshold
# makes it ~235 MB lower per worker and flat from the first batches, for 6-10 % CPU.
# $LAMPFLOW_MMAP_THRESHOLD sets it (bytes; 0 keeps glibc's dynamic threshold).
MMAP_THRESHOLD_BYTES = 8 << 20
_M_MMAP_THRESHOLD = -3          # glibc malloc.h
_MALLOC_TUNED = [False]


@functools.lru_cache(maxsize=1)
def _libc():
    import ctypes
    import ctypes.util
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.malloc_trim, libc.mallopt      # glibc only (not musl, macOS)
        return libc
    except (OSError, AttributeError):
        return None


def mmap_threshold() -> int:
    """Bytes: $LAMPFLOW_MMAP_THRESHOLD, else :data:`MMAP_THRESHOLD_BYTES`; 0: glibc's dynamic default."""
    env = os.environ.get("LAMPFLOW_MMAP_THRESHOLD")
    return max(0, int(env)) if env not in (None, "") else MMAP_THRESHOLD_BYTES


def tune_malloc() -> bool:
    """Fix glibc's mmap threshold at :func:`mmap_threshold` (once per process). False where
    malloc is not glibc's or the threshold is 0."""
    libc = _libc()
    if libc is None or not mmap_threshold():
        return False
    if not _MALLOC_TUNED[0]:
        _MALLOC_TUNED[0] = bool(libc.mallopt(_M_MMAP_THRESHOLD, mmap_threshold()))
    return _MALLOC_TUNED[0]


def release_memory() -> None:
    """Give the free pages of glibc's arenas back to the OS (``malloc_trim``), between tasks,
    when nothing of the finished task is alive any more."""
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)


def _drop_used_inputs(ctx: Context, task: Task, cache: Cache) -> None:
    """Delete the outputs of ``drop_after_use`` entries that every reader of that output has
    now committed (an output a volatile stage reads is kept: it reads at every publish)."""
    if not ctx.drop_after_use:
        return
    plan = _saved_plan(ctx.cache_root, ctx.run_id) if (Path(ctx.cache_root) / "plans" /
                                                       f"{ctx.run_id}.pickle").exists() else None
    if plan is None:
        return
    pipeline = _pipeline(ctx.pipeline_path)
    for dep in task.deps:
        up = plan.tasks.get(dep)
        if up is None or up.stage not in ctx.drop_after_use or not cache.committed(up.stage, up.key):
            continue
        outputs = pipeline.stages[up.stage].outputs
        for out in outputs:
            if any(r.kind == "stage" and r.name == up.stage and r.output == out
                   for st in pipeline.stages.values() if st.volatile for r in st.inputs.values()):
                continue
            readers = [r for r in ctx.dependants.get(dep, [])
                       if any(ref.kind == "stage" and ref.name == up.stage and ref.output == out
                              for ref in pipeline.stages[plan.tasks[r].stage].inputs.values())]
            if all(cache.committed(plan.tasks[r].stage, plan.tasks[r].key) for r in readers):
                with cache.compute_lock(up.key):
                    if cache.committed(up.stage, up.key) and out not in cache.dropped_outputs(up.stage, up.key):
                        cache.drop_output(up.stage, up.key, out, outputs[out], len(outputs))


def _compute_frames(ctx: Context, task: Task):
    rows = [(fid, "" if img is not None else reason) for fid, img, reason in ctx.frames_source.read(task.frame_ids)]
    df = pd.DataFrame(rows, columns=["frame_id", "reason"]).astype({"frame_id": "int64", "reason": "str"})
    return {"frames": df}, {"frames": "parquet"}, {"n_ok": int((df.reason == "").sum()),
                                                   "n_skipped": int((df.reason != "").sum())}


def _check_outputs(stage: StageSpec, result) -> dict:
    if not isinstance(result, dict) or set(result) != set(stage.outputs):
        got = sorted(result) if isinstance(result, dict) else type(result).__name__
        raise PipelineError(f"stage '{stage.name}' returned {got}; pipeline.yaml declares outputs "
                            f"{sorted(stage.outputs)}")
    return result


class _FrameGroups:
    """A per-frame stage's zarr output read one frame group at a time, each array when the
    stage first reads it: a batch's tensors are then never all in memory (measured: the
    whole-batch read held 4–6 GB per worker on lab frames)."""

    def __init__(self, path: Path):
        self.path = path

    def frame(self, fid: int) -> ArrayTree:
        return read_zarr(self.path, f"frame_{fid}", lazy=True)


def _rows_per_frame(v: pd.DataFrame) -> dict:
    """``{frame_id: its rows without frame_id, index reset}``: what
    ``{fid: g.drop(columns="frame_id").reset_index(drop=True) for fid, g in v.groupby("frame_id")}``
    gives (same keys, order, rows, dtypes), from one drop and a slice per frame when the rows are
    in frame order, as the engine writes them (a drop per group cost ~0.5 ms per frame and input;
    measured 15 ms per 32-frame batch and input, /tmp/s8c/h/grouping.py); otherwise by groupby."""
    fid = v["frame_id"].to_numpy()
    if len(fid) == 0 or not (fid[1:] >= fid[:-1]).all() or pd.isna(fid).any():
        return {k: g.drop(columns="frame_id").reset_index(drop=True) for k, g in v.groupby("frame_id")}
    body = v.drop(columns="frame_id")
    starts = np.flatnonzero(np.r_[True, fid[1:] != fid[:-1]])
    ends = np.r_[starts[1:], len(fid)]
    return {k: body.iloc[a:b].reset_index(drop=True)
            for k, a, b in zip(fid[starts].tolist(), starts.tolist(), ends.tolist())}


def _compute_stage(ctx: Context, task: Task, out_dir: Path | None = None):
    """Run a stage on its inputs. Per-frame stages write each frame's zarr outputs into
    ``out_dir`` as soon as the frame is done; the other outputs are returned to be written."""
    pipeline = _pipeline(ctx.pipeline_path)
    stage = pipeline.stages[task.stage]
    fn = stage.load_function()
    params = stage_params(pipeline, ctx.params, stage.name)
    cache = Cache(ctx.cache_root)

    def upstream_value(ref, key):
        up = pipeline.stages[ref.name]
        if up.per_frame and not stage.per_frame:
            parts = [_load_entry_output(cache, up, k, ref.output) for k in ctx.batch_keys[ref.name]]
            return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame({"frame_id": []})
        if up.per_frame:
            if stage.per_frame and up.outputs[ref.output] == "zarr":
                return _FrameGroups(output_path(cache.entry_dir(up.name, key), ref.output, "zarr"))
            return _load_entry_output(cache, up, key, ref.output)
        return _memo(f"entry:{ref.name}:{key}:{ref.output}", lambda: _load_entry_output(cache, up, key, ref.output))

    whole = {}
    for iname, ref in stage.inputs.items():
        if ref.kind == "source":
            if ref.name == "frame_poses" and stage.per_frame:
                # this batch's rows only: grouping the whole survey's pose table per task cost
                # ~17 s of a batch's 18 s on a 20,000-frame survey (O(survey) per task)
                poses = _source_value(ctx, pipeline, ref.name)
                whole[iname] = poses.loc[poses.frame_id.isin(task.frame_ids)].reset_index(drop=True)
            elif ref.name != "frame":
                whole[iname] = _source_value(ctx, pipeline, ref.name)
        else:
            whole[iname] = upstream_value(ref, task.inputs[iname])

    if not stage.per_frame:
        result = _check_outputs(stage, fn(**whole, params=params))
        return result, stage.outputs, {}

    checks = read_output(cache.entry_dir(FRAMES, ctx.batch_keys[FRAMES][task.batch]), "frames", "parquet")
    ok = checks.loc[checks.reason == "", "frame_id"].to_list()
    images = _decode_batch(ctx, task.frame_ids) if any(r.kind == "source" and r.name == "frame"
                                                        for r in stage.inputs.values()) else {}
    # per-frame stage outputs, and the frame_poses source: each frame gets its own rows
    per_frame_inputs = {n for n, r in stage.inputs.items()
                        if (r.kind == "stage" and pipeline.stages[r.name].per_frame)
                        or (r.kind == "source" and r.name == "frame_poses")}
    grouped, empty = {}, {}
    for n in per_frame_inputs:
        v = whole[n]
        grouped[n] = _rows_per_frame(v) if isinstance(v, pd.DataFrame) else v
    streamed = {o: output_path(out_dir, o, fmt) for o, fmt in stage.outputs.items() if fmt == "zarr"}
    for path in streamed.values():
        write_zarr(path, ArrayTree())        # the group exists even when no frame gives arrays
    collected: dict[str, list] = {o: [] for o in stage.outputs if o not in streamed}
    frame_seconds = {}
    for fid in ok:
        kwargs = {}
        for iname, ref in stage.inputs.items():
            if ref.kind == "source" and ref.name == "frame":
                if fid not in images:
                    break
                kwargs[iname] = images[fid]
            elif iname in per_frame_inputs:
                v = grouped[iname]
                if isinstance(v, _FrameGroups):
                    kwargs[iname] = v.frame(fid)
                elif isinstance(v, ArrayTree):      # (an ArrayTree is a dict too: test it first)
                    kwargs[iname] = v.subtree(f"frame_{fid}")
                elif fid in v:
                    kwargs[iname] = v[fid]
                else:       # a frame without rows: the table's columns, no rows (a new object per frame)
                    if iname not in empty:
                        empty[iname] = whole[iname].drop(columns="frame_id").iloc[0:0]
                    kwargs[iname] = empty[iname].iloc[0:0]
            else:
                kwargs[iname] = whole[iname]
        else:
            t0 = time.perf_counter()
            result = _check_outputs(stage, fn(**kwargs, params=params))
            frame_seconds[int(fid)] = time.perf_counter() - t0
            for o, v in result.items():
                if o in streamed:
                    if not isinstance(v, ArrayTree):
                        raise PipelineError(f"stage '{stage.name}': output '{o}' must be an ArrayTree")
                    write_zarr(streamed[o], v, group=f"frame_{fid}")
                else:
                    collected[o].append((fid, v))
    outputs = {}
    for o in collected:      # parquet (pipeline.py allows only parquet and zarr per frame)
        parts = []
        for fid, df in collected[o]:
            if not isinstance(df, pd.DataFrame):
                raise PipelineError(f"stage '{stage.name}': output '{o}' must be a DataFrame")
            df = df.copy()
            df.insert(0, "frame_id", np.int64(fid))
            parts.append(df)
        outputs[o] = (pd.concat(parts, ignore_index=True) if parts
                      else pd.DataFrame({"frame_id": np.array([], np.int64)}))
    return outputs, stage.outputs, {"frame_seconds": frame_seconds, "n_frames": len(frame_seconds)}


# ------------------------------------------------------------------------------------
# scheduling

def pending_tasks(plan: Plan, force: set[str] = frozenset()) -> dict[str, Task]:
    """Tasks to run: not committed (``force``d stages count as not committed) and needed.

    A missing entry is needed when nothing reads it (a result of the run) or when a
    needed task reads it. So an entry dropped after use (``drop_after_use``) whose
    readers are all committed is not recomputed by a rerun.
    """
    cache = Cache(plan.ctx.cache_root)
    pipeline = _pipeline(plan.ctx.pipeline_path)
    missing = {tid for tid, t in plan.tasks.items() if t.stage in force or not cache.has(t.stage, t.key)}
    needed: set[str] = set()
    for tid in reversed(list(plan.tasks)):      # tasks are in dependency order; walk readers first
        if tid not in missing:
            continue
        t = plan.tasks[tid]
        readers = [r for r in plan.ctx.dependants.get(tid, []) if r in needed]
        dropped = cache.dropped_outputs(t.stage, t.key) if cache.committed(t.stage, t.key) else None
        if dropped is not None and t.stage not in force:
            # outputs dropped after use: needed only by a reader of a dropped output
            readers = [r for r in readers if any(ref.kind == "stage" and ref.name == t.stage and ref.output in dropped
                                                 for ref in pipeline.stages[plan.tasks[r].stage].inputs.values())]
            if readers:
                needed.add(tid)
            continue
        if t.stage in force or not plan.ctx.dependants.get(tid) or readers:
            needed.add(tid)
    return {tid: plan.tasks[tid] for tid in plan.tasks if tid in needed}


def dask_graph(plan: Plan, todo: dict[str, Task]) -> dict:
    """One dask task per pending entry; committed inputs enter as literal keys."""
    graph = {}
    for tid, t in todo.items():
        args = [d if d in todo else plan.tasks[d].key for d in t.deps]
        graph[tid] = (run_saved_task, TaskRef(plan.ctx.cache_root, plan.ctx.run_id, tid), *args)
    return graph


class Progress:
    """A progress bar per stage on a terminal (rich), plain log lines otherwise."""

    def __init__(self, plan: Plan, todo: dict[str, Task], enabled: bool = True, stream=None):
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.totals = {s: len(plan.stage_tasks(s)) for s in plan.stages}
        self.done = {s: self.totals[s] - sum(1 for t in todo.values() if t.stage == s) for s in plan.stages}
        self._lock = threading.Lock()
        self._rich = None
        self._last_log = 0.0
        if enabled and getattr(self.stream, "isatty", lambda: False)():
            from rich.progress import BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn, \
                TimeElapsedColumn
            self._rich = RichProgress(TextColumn("{task.description:>12}"), BarColumn(), MofNCompleteColumn(),
                                      TimeElapsedColumn(), transient=False)
            self._ids = {s: self._rich.add_task(s, total=self.totals[s], completed=self.done[s])
                         for s in plan.stages}

    def __enter__(self):
        if self._rich:
            self._rich.start()
        return self

    def __exit__(self, *exc):
        if self._rich:
            self._rich.stop()
        elif self.enabled:
            self._log(force=True)

    def task_done(self, task_id: str) -> None:
        stage = task_id.split(":", 1)[0]
        with self._lock:
            self.done[stage] = self.done.get(stage, 0) + 1
            if self._rich:
                self._rich.update(self._ids[stage], completed=self.done[stage])
            elif self.enabled:
                self._log(force=self.done[stage] == self.totals.get(stage))

    def _log(self, force=False):
        now = time.monotonic()
        if not force and now - self._last_log < 2.0:
            return
        self._last_log = now
        parts = [f"{s} {self.done[s]}/{self.totals[s]}" for s in self.totals]
        print("lampflow: " + ", ".join(parts), file=self.stream, flush=True)


def execute(plan: Plan, *, scheduler: str = "sync", workers: int = 1, force: set[str] = frozenset(),
            progress: bool = True) -> dict:
    """Run every pending entry of the plan; return a summary."""
    cache = Cache(plan.ctx.cache_root)
    cache.root.mkdir(parents=True, exist_ok=True)
    if plan.memo_records:
        _write_memo_records(plan.ctx.cache_root, plan.memo_records)
        plan.memo_records = {}     # written (and not sent to the workers with the plan)
    cleaned = cache.clean_leftovers()
    for t in plan.tasks.values():
        if t.stage in force:
            cache.remove(t.stage, t.key)
    todo = pending_tasks(plan, force)
    graph = dask_graph(plan, todo)
    t0 = time.perf_counter()
    plan_file = save_plan(plan) if graph else None
    try:
        with Progress(plan, todo, enabled=progress) as bar:
            if graph:
                _run_graph(graph, scheduler, workers, bar, plan, plan_file)
    finally:
        if plan_file is not None:
            plan_file.unlink(missing_ok=True)
    return {"computed": len(todo), "cached": len(plan.tasks) - len(todo), "seconds": time.perf_counter() - t0,
            "cleaned_leftovers": cleaned}


def _unreadable(paths: list[str]) -> list[str]:
    """Those of ``paths`` this process cannot read (run on every worker of a cluster)."""
    return [p for p in paths if not os.access(p, os.R_OK)]


def _check_workers_see(client, plan: Plan, plan_file: Path | None) -> None:
    """Fail before any task runs when a worker cannot read the cache or the survey's inputs.

    Workers of an existing cluster read the saved plan and the inputs, and write entries,
    at the client's paths: without this check a wrongly mounted cache surfaces as a
    FileNotFoundError deep inside a task.
    """
    paths = [str(p) for p in (plan_file, plan.ctx.survey_path) if p]
    paths += [str(p) for p in plan.ctx.source_paths.values() if p]
    for worker, missing in client.run(_unreadable, paths).items():
        if missing:
            where = "cache" if plan_file is not None and str(plan_file) in missing else "survey inputs"
            raise InputError(plan.ctx.survey_path or plan.ctx.cache_root, "cache" if where == "cache" else "frames",
                             f"dask worker {worker} cannot read {missing[0]}: the cache and the survey files must be "
                             "on storage every worker sees at the same path (README: Running on a cluster)")


def _run_graph(graph: dict, scheduler: str, workers: int, bar: Progress, plan: Plan | None = None,
               plan_file: Path | None = None) -> None:
    keys = list(graph)
    # total threads of the run = cores: each of the `workers` concurrent tasks gets cores // workers
    threads = run_task_threads(1 if scheduler == "sync" else workers)
    if scheduler in ("sync", "threads", "processes"):
        import dask
        from dask.callbacks import Callback

        class _Cb(Callback):
            def _start_state(self, dsk, state):
                # dask.local pops the next task from the end of its ready list (newly ready
                # dependents are pushed on it: a batch's chain runs depth first); the roots start
                # in dask.order's order, whose ties between the identical batch chains follow set
                # iteration (PYTHONHASHSEED): put them in batch order, short tail batches last
                state["ready"].sort(key=task_rank, reverse=True)

            def _posttask(self, key, result, dsk, state, worker_id):
                bar.task_done(key)

        get = {"sync": dask.get, "threads": dask.threaded.get, "processes": dask.multiprocessing.get}[scheduler]
        kwargs = {} if scheduler == "sync" else {"num_workers": workers}
        if scheduler == "processes":
            import multiprocessing
            kwargs["pool"] = None
            with _Cb(), dask.config.set({"multiprocessing.context": "spawn"}), _environ(worker_environ(threads) if threads else {}):
                import concurrent.futures
                # spawned workers inherit the environment (BLAS/numba pools sized at import),
                # the initializer caps the rest before their first task
                with concurrent.futures.ProcessPoolExecutor(
                        max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                        initializer=_init_worker, initargs=(threads,)) as pool:
                    kwargs["pool"] = pool
                    # chunksize 1: dask's default (6) hands up to 6 ready tasks to one process as
                    # one chunk, so a graph of few, long batch tasks ran on one worker (measured:
                    # benchmarks/end_to_end.py, 2 workers 0.86x one before this)
                    get(graph, keys, chunksize=1, **kwargs)
            return
        with _Cb(), _environ({TASK_THREADS_ENV: str(threads)}):
            cap_task_threads(threads)
            get(graph, keys, **kwargs)
        return
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler == "local":
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                               env=worker_environ(threads) if threads else {})
        client = Client(cluster)
    else:
        client = Client(scheduler, timeout="30s")
    try:
        if plan is not None and cluster is None:
            _check_workers_see(client, plan, plan_file)
        # the same order on a cluster: a priority per task (higher first); a dict's bound method
        # pickles without lampflow, which the scheduler process may not have
        top = max((task_rank(k) for k in keys), default=0) + 1
        futures = client.get(graph, keys, sync=False, priority={k: top - task_rank(k) for k in keys}.get)
        by_future = dict(zip(futures, keys))
        for fut in as_completed(futures):
            fut.result()
            bar.task_done(by_future[fut])
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# ------------------------------------------------------------------------------------
# publishing and status

def publish(plan: Plan, reports_dir: Path) -> list[Path]:
    """Copy the declared ``publish`` outputs of committed global entries into ``reports_dir``.

    Written into a fresh sibling directory and swapped in, so the reports directory is
    never half-written.
    """
    pipeline = _pipeline(plan.ctx.pipeline_path)
    cache = Cache(plan.ctx.cache_root)
    items = []
    for sname in plan.stages:
        st = pipeline.stages.get(sname)
        if st is None or not st.publish or st.per_frame or sname not in plan.tasks:
            continue
        t = plan.tasks[sname]
        if not cache.committed(sname, t.key):
            continue
        for o in st.publish:
            items.append((output_path(cache.entry_dir(sname, t.key), o, st.outputs[o]), st.outputs[o]))
    volatile = {}
    for sname, st in pipeline.stages.items():
        if st.volatile and st.publish and (set(pipeline.ancestors(sname)) <= set(plan.stages)):
            if all(cache.committed(t.stage, t.key) for u in pipeline.ancestors(sname) for t in plan.stage_tasks(u)):
                volatile[sname] = _volatile_outputs(plan, st)
    if not items and not volatile:
        return []
    reports_dir = Path(reports_dir).resolve()
    reports_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = reports_dir.with_name(f".{reports_dir.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    for src, fmt in items:
        if fmt == "files":
            shutil.copytree(src, tmp, dirs_exist_ok=True)
        elif src.is_dir():
            shutil.copytree(src, tmp / src.name)
        else:
            shutil.copy2(src, tmp / src.name)
    for sname, d in volatile.items():
        st = pipeline.stages[sname]
        for o in st.publish:
            src = output_path(d, o, st.outputs[o])
            if st.outputs[o] == "files":
                shutil.copytree(src, tmp, dirs_exist_ok=True)
            else:
                shutil.copy2(src, tmp / src.name)
    while _UNMEMOIZED:
        shutil.rmtree(_UNMEMOIZED.pop(), ignore_errors=True)
    old = reports_dir.with_name(f".{reports_dir.name}.old-{os.getpid()}")
    # two runs publishing into one directory swap it one after the other (without the lock
    # one could move away the directory the other had just found)
    with open(reports_dir.with_name(f".{reports_dir.name}.lock"), "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if reports_dir.exists():
            os.replace(reports_dir, old)
        os.replace(tmp, reports_dir)
    shutil.rmtree(old, ignore_errors=True)
    return sorted(p for p in reports_dir.rglob("*") if p.is_file())


def status(plan: Plan) -> dict:
    """Per stage: entries done / expected and their size on disk; frames and why some are skipped."""
    cache = Cache(plan.ctx.cache_root)
    out = {"cache": str(cache.root), "stages": {}, "frames": {}}
    for s in plan.stages:
        ts = plan.stage_tasks(s)
        done = [t for t in ts if cache.has(s, t.key)]
        size = sum(cache.entry_bytes(s, t.key) for t in ts if cache.committed(s, t.key))
        # entries of drop_after_use stages whose outputs were (partly) deleted once their
        # readers committed: used, not pending
        dropped = [t for t in ts if s in plan.ctx.drop_after_use and not cache.has(s, t.key)
                   and (cache.dropped_outputs(s, t.key) or (
                       plan.ctx.dependants.get(t.id)
                       and all(cache.committed(plan.tasks[r].stage, plan.tasks[r].key) for r in plan.ctx.dependants[t.id])))]
        out["stages"][s] = {"done": len(done), "dropped": len(dropped), "expected": len(ts), "bytes": size}
    if plan.ctx.frame_table is not None:
        idx = frame_index(plan.ctx)
        checked = set()
        for k in plan.ctx.batch_keys.get(FRAMES, []):
            if cache.committed(FRAMES, k):
                checked.update(read_output(cache.entry_dir(FRAMES, k), "frames", "parquet").frame_id.to_list())
        skipped = idx[idx.status == "skipped"]
        out["frames"] = {"total": len(idx), "posed": plan.n_frames_posed,
                         "checked": len(checked) + int((idx.reason.isin(["before_poses", "after_poses",
                                                                         "pose_gap"])).sum()),
                         "skipped": int(len(skipped)),
                         "skipped_by_reason": {str(k): int(v) for k, v in skipped.reason.value_counts().items()}}
    return out


def run_records(ctx: Context) -> dict[str, Any]:
    """The cache's metadata records of this plan's entries, for timing and memory reports.

    ``entries``: one row per committed entry (stage, batch, seconds, peak_rss_bytes, rss_growth_bytes,
    n_frames, bytes, run_id, host); ``frames``: per-frame stage time (stage, frame_id,
    seconds); ``cache_bytes``: size of the whole cache directory.
    """
    plan = _current_plan.get(ctx.run_id)
    cache = Cache(ctx.cache_root)
    rows, frames = [], []
    for t in (plan.tasks.values() if plan else []):
        if not cache.committed(t.stage, t.key):
            continue
        m = cache.meta(t.stage, t.key)
        size = cache.entry_bytes(t.stage, t.key)
        rows.append({"stage": t.stage, "batch": -1 if t.batch is None else t.batch, "key": t.key,
                     "seconds": m["seconds"], "peak_rss_bytes": m["peak_rss_bytes"],
                     # the entry's own growth: peak minus the RSS its process held at its start
                     "rss_growth_bytes": m["peak_rss_bytes"] - m.get("rss_start_bytes", m["peak_rss_bytes"]),
                     "n_frames": int(m.get("n_frames") or 0), "bytes": size, "run_id": m["run_id"],
                     "host": m["host"], "started": m["started"], "load_avg_1min": m.get("load_avg_1min")})
        for fid, sec in (m.get("frame_seconds") or {}).items():
            frames.append({"stage": t.stage, "frame_id": int(fid), "seconds": float(sec)})
    total = cache_dir_bytes(cache)
    return {"entries": pd.DataFrame(rows, columns=["stage", "batch", "key", "seconds", "peak_rss_bytes", "rss_growth_bytes", "n_frames",
                                                   "bytes", "run_id", "host", "started", "load_avg_1min"]),
            "frames": pd.DataFrame(frames, columns=["stage", "frame_id", "seconds"]), "cache_bytes": total}


def cache_dir_bytes(cache: Cache) -> int:
    """Bytes of the files under the cache directory, the memo excluded (it grows as volatile
    pages are memoized: counted, the records of a rerun would never equal the last run's).

    A committed entry without dropped outputs counts its record's ``bytes`` (its outputs, written
    at commit) plus the record file instead of a walk of its files: on the 600-frame lab cache
    (57k files) the walk was ~1 s of every warm rerun. Equal to :func:`dir_bytes` of the
    directory minus the memo (tests/test_engine.py).
    """
    root = Path(cache.root)
    try:
        top = list(os.scandir(root))
    except (FileNotFoundError, NotADirectoryError):
        return 0
    total = 0
    for e in top:
        if e.name == MEMO_DIR:
            continue
        if e.name == "objects" and e.is_dir(follow_symlinks=False):
            for sdir in os.scandir(e.path):
                if not sdir.is_dir(follow_symlinks=False):
                    total += sdir.stat(follow_symlinks=False).st_size if sdir.is_file(follow_symlinks=False) else 0
                    continue
                for ent in os.scandir(sdir.path):
                    total += _entry_dir_bytes(Path(ent.path)) if ent.is_dir(follow_symlinks=False) else \
                        (ent.stat(follow_symlinks=False).st_size if ent.is_file(follow_symlinks=False) else 0)
        elif e.is_dir(follow_symlinks=False):
            total += dir_bytes(e.path)
        elif e.is_file(follow_symlinks=False):
            total += e.stat(follow_symlinks=False).st_size
    return total


def _entry_dir_bytes(d: Path) -> int:
    from .cache import DROPPED, META
    try:
        if not (d / DROPPED).exists():
            rec = d / META
            m = json.loads(rec.read_text())
            if "bytes" in m:
                return int(m["bytes"]) + rec.stat().st_size
    except (OSError, ValueError):
        pass
    return dir_bytes(d)


_current_plan: dict[str, Plan] = {}
_RECORDS: dict[str, dict] = {}      # run_records computed for a volatile stage's memo key, handed to the stage


def _records_digest(records: dict) -> str:
    h = hashlib.sha256()
    for k in ("entries", "frames"):
        h.update(dataframe_bytes(records[k]))
    h.update(str(int(records["cache_bytes"])).encode())
    return h.hexdigest()


def _volatile_outputs(plan: Plan, stage: StageSpec) -> Path:
    """A directory holding a volatile stage's outputs, run in this process from cached inputs.

    The outputs are memoized (``<cache>/memo/<stage>-<digest>``) per digest of the stage's code,
    parameters, input entries and sources, and of the run records' content: a rerun that
    computed nothing finds the page it would render and does not import the stage's module
    (the timing page's matplotlib figure and imports were ~1.2 s of a 2.4 s warm demo rerun,
    issue 10). The stage must therefore be a function of its inputs (the timing page reads the
    load average from the entries' records, not from the machine at publish time).
    """
    ctx = plan.ctx
    _current_plan[ctx.run_id] = plan
    pipeline = _pipeline(ctx.pipeline_path)
    task = Task(stage.name, stage.name, "volatile", None, None, {}, [])
    key_doc: dict[str, Any] = {"engine": ENGINE_FORMAT, "stage": stage.name, "code": pipeline.code_digest(stage.name),
                               "params": stage_params(pipeline, ctx.params, stage.name), "outputs": stage.outputs,
                               "cpus": os.cpu_count(), "inputs": {}}
    records = None
    for iname, ref in stage.inputs.items():
        if ref.kind == "stage":
            up = pipeline.stages[ref.name]
            task.inputs[iname] = (plan.tasks[ref.name].key if not up.per_frame else "")
            key_doc["inputs"][iname] = task.inputs[iname] or digest_json(ctx.batch_keys.get(ref.name, []))
        elif ref.name == "run_records":
            records = run_records(ctx)
            key_doc["inputs"][iname] = _records_digest(records)
        else:
            key_doc["inputs"][iname] = ctx.source_digests.get(ref.name, ref.name)
    memo = Path(ctx.cache_root) / MEMO_DIR
    d = memo / f"{stage.name}-{digest_json(key_doc)}"
    if d.is_dir():
        with contextlib.suppress(OSError):
            os.utime(d)             # recently used: kept by the pruning below
        return d
    if records is not None:
        _RECORDS[ctx.run_id] = records
    try:
        outputs, _, _ = _compute_stage(ctx, task)
    finally:
        _RECORDS.pop(ctx.run_id, None)
    try:
        memo.mkdir(parents=True, exist_ok=True)
        tmp = memo / f".tmp-{stage.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
    except OSError:                # a cache this process cannot write (lampflow report): not memoized
        import tempfile
        tmp = Path(tempfile.mkdtemp(prefix=f"lampflow-{stage.name}-"))
        for o, fmt in stage.outputs.items():
            write_output(tmp, o, fmt, outputs[o])
        _UNMEMOIZED.append(tmp)
        return tmp
    try:
        for o, fmt in stage.outputs.items():
            write_output(tmp, o, fmt, outputs[o])
        try:
            os.replace(tmp, d)
        except OSError:            # another run memoized the same outputs first
            if not d.is_dir():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    _prune_memo(memo, stage.name, keep=d)
    return d


_UNMEMOIZED: list[Path] = []       # volatile outputs written outside the cache: removed once published


def _prune_memo(memo: Path, stage: str, keep: Path) -> None:
    """Keep the :data:`MEMO_KEEP` most recently used outputs of ``stage``; drop leftovers of crashed writers."""
    now = time.time()
    mine = []
    for e in os.scandir(memo):
        with contextlib.suppress(OSError):
            if e.name.startswith(".tmp-") and now - e.stat().st_mtime > 3600:
                shutil.rmtree(e.path, ignore_errors=True)
            elif e.name.startswith(f"{stage}-") and e.is_dir():
                mine.append((e.stat().st_mtime, e.path))
    for _, path in sorted(mine, reverse=True)[MEMO_KEEP:]:
        if Path(path) != keep:
            shutil.rmtree(path, ignore_errors=True)
