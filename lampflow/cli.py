"""Command line: ``lampflow run | status | clean | report | synth | templates``.

Exit status: 0 success; 2 bad input (the message names file, field and what was
expected; nothing is written to the cache); 130 interrupted (run again to resume).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

from .errors import InputError, PipelineError

SCHEDULERS = "sync | threads | processes | local | tcp://HOST:PORT"


def _project_root() -> Path:
    return Path(__file__).resolve().parent.parent


def default_survey() -> Path:
    """The embedded demo survey that ships with the project."""
    return _project_root() / "examples" / "demo" / "survey.yaml"


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="lampflow", description="Lighting inventory of a building from a recorded survey.")
    ap.add_argument("--pipeline", type=Path, default=None, help="pipeline file (default: the shipped pipeline.yaml)")
    sub = ap.add_subparsers(dest="command", required=True)

    def survey_arg(p, optional=False):
        if optional:
            p.add_argument("survey", type=Path, nargs="?", default=None,
                           help="survey.yaml (default: the embedded demo survey)")
        else:
            p.add_argument("survey", type=Path, help="survey.yaml (or its directory)")
        p.add_argument("--cache", type=Path, default=None, help="stage cache directory")

    r = sub.add_parser("run", help="run the whole pipeline on a survey (resumes; recomputes nothing finished)")
    survey_arg(r, optional=True)
    r.add_argument("--reports", type=Path, default=None, help="where the reports are written")
    r.add_argument("--until", default=None, metavar="STAGE", help="stop after STAGE (and what it needs)")
    r.add_argument("--force", action="append", default=[], metavar="STAGE", help="recompute STAGE's entries")
    r.add_argument("--scheduler", default=None, help=SCHEDULERS)
    r.add_argument("--workers", type=int, default=None, help="worker processes/threads")
    r.add_argument("--batch-size", type=int, default=None, help="frames per per-frame task")
    r.add_argument("--quiet", action="store_true", help="no progress output")

    s = sub.add_parser("status", help="what is done, per stage")
    survey_arg(s, optional=True)
    s.add_argument("--json", action="store_true")

    c = sub.add_parser("clean", help="delete a survey's cache entries")
    survey_arg(c, optional=True)
    c.add_argument("--stage", default=None, help="only this stage's entries")

    rp = sub.add_parser("report", help="re-render the reports from the cache without recomputing any stage")
    survey_arg(rp, optional=True)
    rp.add_argument("--reports", type=Path, default=None)

    sy = sub.add_parser("synth", help="render a synthetic survey with ground truth")
    sy.add_argument("scene")
    sy.add_argument("--out", type=Path, required=True)
    sy.add_argument("--seed", type=int, default=0)
    sy.add_argument("--frames", type=int, default=None)
    sy.add_argument("--images", action="store_true", help="PNG frames instead of an MP4 video")

    t = sub.add_parser("templates", help="build the template database of a catalogue outside a survey")
    t.add_argument("catalogue", type=Path)
    t.add_argument("--cache", type=Path, default=None)
    t.add_argument("--out", type=Path, default=None, help="also copy the zarr DB here")
    return ap


def _resolve_survey(p: Path | None) -> Path:
    p = p or default_survey()
    return p / "survey.yaml" if p.is_dir() else p


def _setup(args):
    from .engine import build_plan, cached_pipeline
    from .pipeline import default_pipeline_path
    from .survey import load_survey

    pipeline_path = (args.pipeline or default_pipeline_path()).resolve()
    pipeline = cached_pipeline(pipeline_path)     # the one build_plan uses (loaded and checked once)
    survey = load_survey(_resolve_survey(args.survey), pipeline)
    cache = (args.cache or survey.cache or _project_root() / "cache").resolve()
    reports = (getattr(args, "reports", None) or survey.reports or _project_root() / "reports" / survey.name).resolve()
    plan = build_plan(pipeline_path, survey, cache, batch_size=getattr(args, "batch_size", None),
                      until=getattr(args, "until", None))
    return pipeline, survey, plan, reports


def _scheduler(args, survey) -> tuple[str, int]:
    sched = args.scheduler
    conf = survey.scheduler or {}
    if sched is None:
        sched = conf.get("address") or conf.get("kind") or "processes"
    workers = args.workers or conf.get("workers") or min(2, os.cpu_count() or 1)
    if sched not in ("sync", "threads", "processes", "local") and not sched.startswith(("tcp://", "tls://", "inproc://")):
        raise InputError(None, "--scheduler", f"expected {SCHEDULERS}, got {sched!r}")
    return sched, int(workers)


def cmd_run(args) -> int:
    from .engine import execute, publish

    pipeline, survey, plan, reports = _setup(args)
    for f in args.force:
        if f not in pipeline.stages:
            raise InputError(None, "--force", f"unknown stage '{f}'; stages: {', '.join(pipeline.stages)}")
    sched, workers = _scheduler(args, survey)
    summary = execute(plan, scheduler=sched, workers=workers, force=set(args.force), progress=not args.quiet)
    files = publish(plan, reports)
    skipped = plan.n_frames_total - plan.n_frames_posed
    print(f"lampflow: {survey.name}: {summary['computed']} entries computed, {summary['cached']} cached, "
          f"{summary['seconds']:.1f} s ({sched}, {workers} workers); frames: {plan.n_frames_total} "
          f"({skipped} outside pose coverage)")
    from .engine import frame_index
    idx = frame_index(plan.ctx) if plan.ctx.frame_table is not None else None
    if idx is not None and (idx.status == "skipped").any():
        counts = idx[idx.status == "skipped"].reason.value_counts().to_dict()
        print("lampflow: skipped frames: " + ", ".join(f"{v} {k}" for k, v in counts.items()))
    if files:
        index = reports / "index.html"
        print(f"lampflow: report: {index if index.exists() else reports}")
    return 0


def cmd_status(args) -> int:
    from .engine import status

    _, survey, plan, _ = _setup(args)
    st = status(plan)
    if args.json:
        print(json.dumps(st, indent=1))
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{survey.name} — cache {st['cache']}")
    for col in ("stage", "done", "expected", "size"):
        table.add_column(col, justify="right" if col != "stage" else "left")
    for s, v in st["stages"].items():
        done = f"{v['done']}" + (f" (+{v['dropped']} used, dropped)" if v.get("dropped") else "")
        table.add_row(s, done, str(v["expected"]), f"{v['bytes'] / 1e6:.2f} MB")
    con = Console()
    con.print(table)
    fr = st.get("frames") or {}
    if fr:
        why = ", ".join(f"{n} {k}" for k, n in fr["skipped_by_reason"].items()) or "none"
        con.print(f"frames: {fr['total']} in source, {fr['posed']} posed, {fr['checked']} checked, "
                  f"{fr['skipped']} skipped ({why})")
    return 0


def cmd_clean(args) -> int:
    from .cache import Cache

    pipeline, _, plan, _ = _setup(args)
    if args.stage is not None and args.stage not in pipeline.stages and args.stage != "frames":
        raise InputError(None, "--stage", f"unknown stage '{args.stage}'; stages: {', '.join(pipeline.stages)}")
    cache = Cache(plan.ctx.cache_root)
    n = 0
    for t in plan.tasks.values():
        if (args.stage is None or t.stage == args.stage) and cache.committed(t.stage, t.key):
            cache.remove(t.stage, t.key)
            n += 1
    print(f"lampflow: removed {n} cache entries")
    return 0


def cmd_report(args) -> int:
    from .engine import execute, pending_tasks, publish

    pipeline, survey, plan, reports = _setup(args)
    publishing = {s for s, st in pipeline.stages.items() if st.publish}
    todo = pending_tasks(plan)
    missing = sorted({t.stage for t in todo.values() if t.stage not in publishing})
    if missing:
        print(f"lampflow: the cache lacks entries of {', '.join(missing)}: run `lampflow run {survey.path}` first",
              file=sys.stderr)
        return 1
    if todo:   # only a reports entry (e.g. removed by clean): render it from cached inputs
        execute(plan, scheduler="sync", workers=1, progress=False)
    files = publish(plan, reports)
    print(f"lampflow: {len(files)} report files in {reports}")
    return 0


def cmd_synth(args) -> int:
    from .synth import write_survey

    path = write_survey(args.scene, args.out, seed=args.seed, frames=args.frames, images=args.images)
    print(f"lampflow: wrote {path}")
    return 0


def cmd_templates(args) -> int:
    from .cache import Cache
    from .engine import build_plan, execute
    from .pipeline import default_pipeline_path

    pipeline_path = (args.pipeline or default_pipeline_path()).resolve()
    cache_root = (args.cache or _project_root() / "cache").resolve()
    plan = build_plan(pipeline_path, None, cache_root, source_paths={"catalogue": args.catalogue.resolve()},
                      until="templates")
    summary = execute(plan, scheduler="sync", progress=False)
    t = plan.tasks["templates"]
    entry = Cache(cache_root).entry_dir("templates", t.key)
    print(f"lampflow: templates {'built' if summary['computed'] else 'cached'}: {entry / 'db.zarr'}")
    if args.out:
        if args.out.exists():
            shutil.rmtree(args.out)
        shutil.copytree(entry / "db.zarr", args.out)
        print(f"lampflow: copied to {args.out}")
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    handler = {"run": cmd_run, "status": cmd_status, "clean": cmd_clean, "report": cmd_report,
               "synth": cmd_synth, "templates": cmd_templates}[args.command]
    try:
        return handler(args)
    except InputError as exc:
        print(f"lampflow: error: {exc}", file=sys.stderr)
        return 2
    except PipelineError as exc:
        print(f"lampflow: pipeline error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("lampflow: interrupted; run the same command again to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
