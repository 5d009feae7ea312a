"""Engine overhead with trivial stages, and a fully cached rerun as a fraction of the first run.

    python benchmarks/engine.py [--frames 600] [--batch-size 32] [--scheduler sync] [--json]

Uses the test-only toy pipeline (tests/engine_fixture): a per-frame parquet stage, a
per-frame zarr stage and a global stage that do almost nothing, so the time is the
engine's: planning (hashing inputs, code and keys), decoding frames, reading and
writing entries, scheduling. Figures are measured side by side in one process.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from conftest import TOY_PIPELINE, make_tiny_survey  # noqa: E402
from lampflow.cache import Cache  # noqa: E402
from lampflow.engine import build_plan, execute  # noqa: E402
from lampflow.pipeline import load_pipeline  # noqa: E402
from lampflow.survey import load_survey  # noqa: E402


def timed_run(survey_path: Path, scheduler: str, workers: int, batch: int):
    pipe = load_pipeline(TOY_PIPELINE)
    survey = load_survey(survey_path, pipe)
    t0 = time.perf_counter()
    plan = build_plan(TOY_PIPELINE, survey, survey_path.parent / "cache", batch_size=batch)
    t_plan = time.perf_counter() - t0
    summary = execute(plan, scheduler=scheduler, workers=workers, progress=False)
    return time.perf_counter() - t0, t_plan, summary, plan


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--scheduler", default="sync")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        timed_run(make_tiny_survey(tmp / "warmup", n_frames=16), args.scheduler, args.workers, args.batch_size)
        survey = make_tiny_survey(tmp / "bench", n_frames=args.frames, batch_size=args.batch_size)
        cold, cold_plan, s1, plan = timed_run(survey, args.scheduler, args.workers, args.batch_size)
        warm, warm_plan, s2, _ = timed_run(survey, args.scheduler, args.workers, args.batch_size)
        cache = Cache(survey.parent / "cache")
        stage_seconds = {}
        fn_seconds = 0.0
        for stage, _, d in cache.entries():
            meta = json.loads((d / "meta.json").read_text())
            stage_seconds[stage] = stage_seconds.get(stage, 0.0) + meta["seconds"]
            fn_seconds += sum((meta.get("frame_seconds") or {}).values())
        per_frame_stages = [s for s, st in load_pipeline(TOY_PIPELINE).stages.items() if st.per_frame]
        n = args.frames
        overhead_ms = (cold - fn_seconds) / (n * (len(per_frame_stages) + 1)) * 1e3   # +1: the frame check
        result = {
            "frames": n, "batch_size": args.batch_size, "scheduler": args.scheduler,
            "entries": s1["computed"], "cold_s": round(cold, 3), "cold_plan_s": round(cold_plan, 3),
            "warm_s": round(warm, 3), "warm_plan_s": round(warm_plan, 3),
            "warm_over_cold": round(warm / cold, 4),
            "stage_function_s": round(fn_seconds, 3),
            "overhead_ms_per_frame_per_stage": round(overhead_ms, 3),
            "stage_seconds": {k: round(v, 3) for k, v in stage_seconds.items()},
            "warm_computed": s2["computed"],
        }
    if args.json:
        print(json.dumps(result))
        return
    print(f"engine benchmark: {n} frames (64×48 MP4), batches of {args.batch_size}, scheduler {args.scheduler}")
    print(f"  cold run            {cold:8.3f} s  ({s1['computed']} entries; planning {cold_plan:.3f} s)")
    print(f"  warm rerun          {warm:8.3f} s  ({s2['computed']} entries computed; planning {warm_plan:.3f} s)")
    print(f"  warm / cold         {warm / cold:8.4f}")
    print(f"  stage functions     {fn_seconds:8.3f} s in all")
    print(f"  engine overhead     {overhead_ms:8.3f} ms per frame per stage")
    for k, v in stage_seconds.items():
        print(f"    {k:12s} {v:8.3f} s in entries")


if __name__ == "__main__":
    main()
