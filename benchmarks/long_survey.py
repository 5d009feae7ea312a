"""Long surveys: memory and cache growth of the shipped pipeline against survey length.

    PYOPENGL_PLATFORM=egl .venv/bin/python benchmarks/long_survey.py \
        [--frames 2000,20000] [--scene demo] [--seed 7] [--work DIR] [--workers 2] [--json]

For each length: renders (or reuses, when present in ``--work``) a synthetic survey,
adds ``drop_after_use: [tensors]`` (the survey option for long surveys: a frame batch's
distance tensors are deleted once selection and refinement have committed their
entries), and runs ``lampflow run`` on it in a subprocess with a fresh cache
(processes scheduler). While it runs, every ``--poll`` seconds it records

* ``lampflow status --json`` (what a user sees: entries done / dropped / expected),
* the RSS of the run's process tree (the CLI and its worker processes): the largest
  single process and the sum,
* the cache size on disk.

Printed per length: wall time, frames per second, the peaks of those three, the cache
size at the end, the largest per-entry peak RSS per stage from the entries' metadata
records, and the status lines seen. Then the ratios long/short of the peaks: memory
independent of survey length means a ratio near 1. ``--json``: one object with a
``runs`` list and ``ratios``.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import psutil  # noqa: E402

from lampflow.cache import Cache  # noqa: E402

LAMPFLOW = [sys.executable, "-m", "lampflow.cli"]


def ensure_survey(work: Path, scene: str, frames: int, seed: int) -> Path:
    d = work / f"{scene}_s{seed}_f{frames}"
    if not (d / "ground_truth" / "visibility.csv").is_file():
        from lampflow.synth.survey import write_survey
        t0 = time.perf_counter()
        write_survey(scene, d, seed=seed, frames=frames)
        print(f"rendered {frames} {scene} frames in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    long = d / "survey_long.yaml"
    text = (d / "survey.yaml").read_text()
    long.write_text(text.rstrip("\n") + "\ndrop_after_use: [tensors]\n")
    return long


def dir_bytes(path: Path) -> int:
    total = 0
    for root, _, files in os.walk(path):
        for f in files:
            try:
                total += os.lstat(os.path.join(root, f)).st_size
            except OSError:
                pass
    return total


def tree_rss(proc: psutil.Process) -> tuple[int, int]:
    """(largest single RSS, sum of RSS) over ``proc`` and its descendants, bytes."""
    try:
        procs = [proc] + proc.children(recursive=True)
    except psutil.NoSuchProcess:
        return 0, 0
    rss = []
    for p in procs:
        try:
            rss.append(p.memory_info().rss)
        except psutil.NoSuchProcess:
            pass
    return (max(rss) if rss else 0), sum(rss)


def status_line(st: dict) -> str:
    parts = []
    for s, v in st["stages"].items():
        if v["expected"]:
            parts.append(f"{s} {v['done']}" + (f"+{v['dropped']}d" if v.get("dropped") else "") + f"/{v['expected']}")
    return ", ".join(parts)


def run_one(survey: Path, work: Path, workers: int, poll_s: float) -> dict:
    cache, reports = work / f"cache_{survey.parent.name}", work / f"reports_{survey.parent.name}"
    for d in (cache, reports):
        shutil.rmtree(d, ignore_errors=True)
    cmd = LAMPFLOW + ["run", str(survey), "--cache", str(cache), "--reports", str(reports),
                      "--scheduler", "processes", "--workers", str(workers)]
    log = open(work / f"run_{survey.parent.name}.log", "w")
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    ps = psutil.Process(proc.pid)
    peak_one = peak_sum = peak_cache = 0
    statuses = []
    next_status = 0.0
    while proc.poll() is None:
        one, tot = tree_rss(ps)
        peak_one, peak_sum = max(peak_one, one), max(peak_sum, tot)
        now = time.perf_counter() - t0
        if now >= next_status:
            peak_cache = max(peak_cache, dir_bytes(cache))
            st = subprocess.run(LAMPFLOW + ["status", str(survey), "--cache", str(cache), "--json"],
                                capture_output=True, text=True, cwd=ROOT)
            if st.returncode == 0:
                statuses.append((round(now, 1), status_line(json.loads(st.stdout))))
            next_status = now + poll_s
        time.sleep(0.5)
    wall = time.perf_counter() - t0
    log.close()
    if proc.returncode != 0:
        raise SystemExit(f"{cmd} exited {proc.returncode}; see {log.name}")
    final_cache = dir_bytes(cache)
    peak_cache = max(peak_cache, final_cache)
    per_stage: dict[str, float] = {}
    n_frames = 0
    for stage, _, d in Cache(cache).entries():
        m = json.loads((d / "meta.json").read_text())
        per_stage[stage] = max(per_stage.get(stage, 0.0), m["peak_rss_bytes"] / 2**20)
        if stage == "frames":
            n_frames += m.get("n_ok", 0)
    return {"survey": str(survey), "frames": n_frames, "wall_s": round(wall, 1),
            "fps": round(n_frames / wall, 3) if wall else None,
            "peak_rss_process_mb": round(peak_one / 2**20, 1), "peak_rss_sum_mb": round(peak_sum / 2**20, 1),
            "peak_cache_mb": round(peak_cache / 2**20, 1), "final_cache_mb": round(final_cache / 2**20, 1),
            "entry_peak_rss_mb": {k: round(v, 1) for k, v in sorted(per_stage.items())},
            "status_samples": statuses[:3] + statuses[-3:] if len(statuses) > 6 else statuses}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", default="2000,20000", help="comma-separated survey lengths")
    ap.add_argument("--scene", default="demo")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--work", default="/tmp/lampflow_bench_long")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--poll", type=float, default=30.0, help="seconds between status/cache samples")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    runs = []
    for n in [int(x) for x in a.frames.split(",")]:
        survey = ensure_survey(work, a.scene, n, a.seed)
        r = run_one(survey, work, a.workers, a.poll)
        runs.append(r)
        if not a.json:
            print(f"{n} frames: {r['wall_s']} s ({r['fps']} frames/s); peak RSS one process {r['peak_rss_process_mb']} MB, "
                  f"all processes {r['peak_rss_sum_mb']} MB; cache peak {r['peak_cache_mb']} MB, "
                  f"end {r['final_cache_mb']} MB")
            print(f"  per-entry peak RSS (MB): {r['entry_peak_rss_mb']}")
            for t, line in r["status_samples"]:
                print(f"  status at {t:7.1f} s: {line}")
    ratios = {}
    if len(runs) >= 2:
        a0, a1 = runs[0], runs[-1]
        for k in ("peak_rss_process_mb", "peak_rss_sum_mb", "peak_cache_mb"):
            ratios[k] = round(a1[k] / a0[k], 3) if a0[k] else None
        ratios["frames"] = round(a1["frames"] / a0["frames"], 3) if a0["frames"] else None
    out = {"load_avg_1min": os.getloadavg()[0], "runs": runs, "ratios": ratios}
    if a.json:
        print(json.dumps(out, indent=1))
    elif ratios:
        print(f"long/short: frames x{ratios['frames']}, peak RSS one process x{ratios['peak_rss_process_mb']}, "
              f"all processes x{ratios['peak_rss_sum_mb']}, cache peak x{ratios['peak_cache_mb']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
