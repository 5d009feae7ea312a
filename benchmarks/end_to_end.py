"""End-to-end throughput of the shipped pipeline on a synthetic lab survey.

    PYOPENGL_PLATFORM=egl .venv/bin/python benchmarks/end_to_end.py \
        [--frames 600] [--seed 303] [--size 640x480] [--scheduler processes] [--work DIR]
        [--warmup-frames 16] [--json]

Renders (or reuses, when present in ``--work``) a ``lab`` survey, runs an untimed
cold run of a ``--warmup-frames`` survey of the same scene (numba's on-disk kernel
caches; see main()), then, in one process and one after the other on the same frames:

1. a cold run with 1 worker (fresh cache),
2. a cold run with 2 workers (fresh cache),
3. a warm rerun of (2) (every entry cached: only planning and the hash checks), as the whole
   ``lampflow run`` command a user types, in a fresh interpreter (``warm_over_cold``: interpreter
   start, imports, planning, the report pages; median of ``--warm-runs`` runs), and in this
   process (``warm_in_process_over_cold``: planning and the hash checks only). The cold run of a
   user's command ends by publishing the reports (which memoizes the volatile timing page); the
   timed cold run here does not publish, so the reports are published once, untimed, before the
   warm command is timed.

Printed: frames per second end to end (cold, 2 workers; the ``templates`` stage,
global and computed once per catalogue, is inside that time), the share of the
summed stage time per stage (from the cache's metadata records), the speed-up of 2
workers over 1, and warm/cold. ``--json`` prints the same as one JSON object with
keys ``fps``, ``fps_1_worker``, ``speedup_2_over_1``, ``warm_over_cold`` (the whole command),
``warm_in_process_over_cold``, ``warm_cli_s`` (each warm command's seconds),
``stage_share``, ``stage_ms_per_frame``, ``peak_rss_mb``, the raw seconds and the CPU
seconds of each cold run (``cpu_*``, ``cores_busy_*``: on a shared machine the speed-up is
bounded by the CPU other processes leave, so read it with the load averages printed).
The reports stage is part of the DAG and so of the time.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from lampflow.engine import build_plan, execute, publish  # noqa: E402
from lampflow.cache import Cache  # noqa: E402
from lampflow.pipeline import load_pipeline  # noqa: E402
from lampflow.survey import load_survey  # noqa: E402

PIPELINE = ROOT / "pipeline.yaml"


def ensure_survey(work: Path, frames: int, seed: int, size: tuple[int, int]) -> Path:
    d = work / f"lab_s{seed}_f{frames}_{size[0]}x{size[1]}"
    path = d / "survey.yaml"
    if not (d / "ground_truth" / "visibility.csv").is_file():
        from lampflow.synth.survey import write_survey
        t0 = time.perf_counter()
        path = write_survey("lab", d, seed=seed, frames=frames, width=size[0], height=size[1])
        print(f"rendered {frames} lab frames in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return path


def cold_run(survey_path: Path, cache_dir: Path, scheduler: str, workers: int) -> tuple[float, dict]:
    shutil.rmtree(cache_dir, ignore_errors=True)
    return timed_run(survey_path, cache_dir, scheduler, workers)


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process and of its children that have ended (the
    worker processes of the processes scheduler end with each run)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def timed_run(survey_path: Path, cache_dir: Path, scheduler: str, workers: int) -> tuple[float, dict]:
    survey = load_survey(survey_path, load_pipeline(PIPELINE))
    t0, c0 = time.perf_counter(), _cpu_s()
    plan = build_plan(PIPELINE, survey, cache_dir)
    summary = execute(plan, scheduler=scheduler, workers=workers, progress=False)
    summary["cpu_s"] = _cpu_s() - c0
    return time.perf_counter() - t0, summary


def cli_run(survey_path: Path, cache_dir: Path, reports: Path, scheduler: str, workers: int) -> float:
    """Wall seconds of the ``lampflow run`` command in a fresh interpreter."""
    cmd = [sys.executable, "-m", "lampflow.cli", "run", str(survey_path), "--cache", str(cache_dir),
           "--reports", str(reports), "--scheduler", scheduler, "--workers", str(workers)]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def stage_records(cache_dir: Path) -> dict[str, dict]:
    """Per stage: summed entry seconds and the largest peak RSS, from the metadata records."""
    out: dict[str, dict] = {}
    for stage, _, d in Cache(cache_dir).entries():
        meta = json.loads((d / "meta.json").read_text())
        s = out.setdefault(stage, {"seconds": 0.0, "peak_rss_mb": 0.0})
        s["seconds"] += meta["seconds"]
        s["peak_rss_mb"] = max(s["peak_rss_mb"], meta["peak_rss_bytes"] / 2**20)
    return out


def idle_tail(cache_dir: Path) -> float | None:
    """The tail of the run in which a worker waits for another's batch chain, from the records:
    seconds from the moment the earliest-done worker process finished its last entry (any stage,
    e.g. the global tensor_comparison) before the last per-frame entry ended, to that end."""
    metas = [json.loads((d / "meta.json").read_text()) for _, _, d in Cache(cache_dir).entries()]
    runs = [m["run_id"] for m in metas if m.get("batch") is not None]
    if not runs:
        return None
    run = max(set(runs), key=runs.count)            # the cold run's entries
    metas = [m for m in metas if m["run_id"] == run]
    end = max(m["started"] + m["seconds"] for m in metas if m.get("batch") is not None)
    last: dict[int, float] = {}
    for m in metas:
        e = m["started"] + m["seconds"]
        if e <= end:
            last[m["pid"]] = max(last.get(m["pid"], 0.0), e)
    return round(end - min(last.values()), 2) if len(last) > 1 else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--seed", type=int, default=303)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--scheduler", default="processes")
    ap.add_argument("--work", type=Path, default=Path("/tmp/lampflow_bench_end_to_end"))
    ap.add_argument("--warmup-frames", type=int, default=16,
                    help="frames of an untimed cold run first (0: none)")
    ap.add_argument("--warm-runs", type=int, default=3, help="timed warm `lampflow run` commands (median)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    survey = ensure_survey(args.work, args.frames, args.seed, size)
    # Untimed warm-up on a short survey of the same scene: numba compiles a kernel on its first
    # call after a code change and caches it on disk, so without it the first timed run (1
    # worker) pays every compilation. Measured at 3c9206a, 600 frames, idle machine: 1-worker
    # CPU 1267 ms/frame against 877 for the 2-worker run that followed, a speed-up of 2.42
    # that was the compilations; with warm caches (120 frames) 839 against 781 ms, 1.54.
    tw0 = 0.0
    if args.warmup_frames > 0:
        warm_survey = ensure_survey(args.work, args.warmup_frames, args.seed, size)
        tw0, _ = cold_run(warm_survey, args.work / "cache_warmup", args.scheduler, 1)
    load0 = os.getloadavg()[0]

    t1, s1 = cold_run(survey, args.work / "cache_1", args.scheduler, 1)
    t2, s2 = cold_run(survey, args.work / "cache_2", args.scheduler, 2)
    tw, sw = timed_run(survey, args.work / "cache_2", args.scheduler, 2)
    # what the user's cold command would have ended with (untimed): publishing the reports
    publish(build_plan(PIPELINE, load_survey(survey, load_pipeline(PIPELINE)), args.work / "cache_2"),
            args.work / "reports_warm")
    # the rerun as a user meets it: the whole command (interpreter start, imports, planning, the
    # report pages every run publishes), against the in-process cold run above
    twcs = [cli_run(survey, args.work / "cache_2", args.work / "reports_warm", args.scheduler, 2)
            for _ in range(max(1, args.warm_runs))]
    twc = sorted(twcs)[len(twcs) // 2]
    rec = stage_records(args.work / "cache_2")
    total = sum(r["seconds"] for r in rec.values())
    n = args.frames
    result = {
        "frames": n, "size": list(size), "scheduler": args.scheduler, "load_avg_1min": os.getloadavg()[0],
        "fps": round(n / t2, 3), "fps_1_worker": round(n / t1, 3),
        "speedup_2_over_1": round(t1 / t2, 3), "warm_over_cold": round(twc / t2, 4),
        "warm_in_process_over_cold": round(tw / t2, 5), "warm_cli_s": [round(v, 2) for v in twcs],
        "cold_1_worker_s": round(t1, 2), "cold_2_workers_s": round(t2, 2), "warm_s": round(tw, 3),
        # CPU seconds of the run (all processes and threads) and CPU / wall: the cores a run
        # kept busy. On a shared machine the wall-time speed-up is bounded by the CPU the
        # other processes leave; cpu_per_frame shows whether 2 workers cost more CPU per frame
        "cpu_1_worker_s": round(s1["cpu_s"], 1), "cpu_2_workers_s": round(s2["cpu_s"], 1),
        "cores_busy_1_worker": round(s1["cpu_s"] / t1, 2), "cores_busy_2_workers": round(s2["cpu_s"] / t2, 2),
        "cpu_ms_per_frame_1_worker": round(s1["cpu_s"] / n * 1e3, 1),
        "cpu_ms_per_frame_2_workers": round(s2["cpu_s"] / n * 1e3, 1),
        "load_avg_1min_start": load0, "warmup_s": round(tw0, 2),
        "entries": s2["computed"], "warm_computed": sw["computed"], "idle_tail_2_workers_s": idle_tail(args.work / "cache_2"),
        "stage_share": {k: round(r["seconds"] / total, 4) for k, r in rec.items()},
        "stage_ms_per_frame": {k: round(r["seconds"] / n * 1e3, 2) for k, r in rec.items()},
        "peak_rss_mb": {k: round(r["peak_rss_mb"], 1) for k, r in rec.items()},
    }
    if args.json:
        print(json.dumps(result))
        return
    print(f"end to end: lab scene, {n} frames {size[0]}×{size[1]}, scheduler {args.scheduler} "
          f"(1-min load average at the end {result['load_avg_1min']:.2f})")
    print(f"  cold, 1 worker     {t1:9.1f} s   {n / t1:6.2f} frames/s   CPU {s1['cpu_s']:7.1f} s "
          f"({s1['cpu_s'] / t1:.2f} cores busy)")
    print(f"  cold, 2 workers    {t2:9.1f} s   {n / t2:6.2f} frames/s   CPU {s2['cpu_s']:7.1f} s "
          f"({s2['cpu_s'] / t2:.2f} cores busy)   speed-up {t1 / t2:.2f}×   idle tail "
          f"{result['idle_tail_2_workers_s']} s")
    print(f"  warm `lampflow run`{twc:9.2f} s   warm/cold {twc / t2:.4f}  (the whole command, median of "
          f"{', '.join(f'{v:.2f}' for v in twcs)} s)")
    print(f"  warm, in process   {tw:9.3f} s   warm/cold {tw / t2:.4f}  ({sw['computed']} entries computed)")
    print("  stage           share   ms/frame   peak RSS")
    for k, r in sorted(rec.items(), key=lambda kv: -kv[1]["seconds"]):
        print(f"    {k:12s} {r['seconds'] / total:7.1%} {r['seconds'] / n * 1e3:9.1f} {r['peak_rss_mb']:8.0f} MB")


if __name__ == "__main__":
    main()
