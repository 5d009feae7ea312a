"""The whole `lampflow run` command on a warm cache (issue 10): what a rerun that computes nothing
imports and reads (the engine's memo), and the batches' layout and run order (the 2-worker tail)."""
from __future__ import annotations

import json
import subprocess

import pytest

from conftest import TOY_PIPELINE, make_tiny_survey
from lampflow.cache import Cache
from test_engine import PY, entries, lampflow, run_ids


WARM_PIPELINE = TOY_PIPELINE.with_name("pipeline_warm.yaml")
WARM_PROBE = ("toy_warm", "scipy.spatial", "matplotlib", "trimesh")


def _run_in_fresh_interpreter(args, pipeline=WARM_PIPELINE) -> dict:
    """`lampflow run …` in a new interpreter; which of WARM_PROBE it imported."""
    code = ("import json, sys\nfrom lampflow.cli import main\n"
            f"rc = main(['--pipeline', {str(pipeline)!r}] + {[str(a) for a in args]!r})\n"
            f"print(json.dumps({{'rc': rc, 'mods': [m for m in {WARM_PROBE!r} if m in sys.modules]}}))\n")
    res = subprocess.run([PY, "-c", code], capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_warm_rerun_runs_no_loader_and_no_volatile_page(tmp_path):
    """A rerun that computes nothing takes the source's digest and the volatile page from the
    cache's memo: neither module is imported (nor scipy.spatial for the frame poses), and it
    publishes the same page. A changed source file is loaded again and the page re-rendered."""
    s = make_tiny_survey(tmp_path / "w", n_frames=16)
    reports = s.parent / "reports"
    cold = _run_in_fresh_interpreter(["run", s, "--scheduler", "sync", "--quiet"])
    assert cold["rc"] == 0 and "toy_warm" in cold["mods"] and "scipy.spatial" in cold["mods"]
    page = (reports / "timing" / "records.json").read_bytes()
    first = run_ids(s.parent / "cache")
    warm = _run_in_fresh_interpreter(["run", s, "--scheduler", "sync", "--quiet"])
    assert warm == {"rc": 0, "mods": []}
    assert run_ids(s.parent / "cache") == first
    assert (reports / "timing" / "records.json").read_bytes() == page
    assert json.loads((reports / "summary.json").read_text())["note"] == "hello"
    (s.parent / "note.txt").write_text("changed\n")            # the source's bytes changed
    again = _run_in_fresh_interpreter(["run", s, "--scheduler", "sync", "--quiet"])
    assert again["rc"] == 0 and "toy_warm" in again["mods"]   # loaded again, page re-rendered
    assert json.loads((reports / "summary.json").read_text())["note"] == "changed"
    assert (reports / "timing" / "records.json").read_bytes() != page


def test_warm_plan_of_the_shipped_pipeline_loads_no_meshes(tmp_path):
    """Planning the demo survey a second time (memo written by the first plan's run) gives the same
    keys without loading the catalogue (trimesh) or interpolating the poses (scipy.spatial)."""
    code = ("import json, sys\nfrom pathlib import Path\n"
            "from lampflow.cli import default_survey\nfrom lampflow.engine import build_plan, _write_memo_records\n"
            "from lampflow.pipeline import default_pipeline_path, load_pipeline\nfrom lampflow.survey import load_survey\n"
            "p = default_pipeline_path()\nplan = build_plan(p, load_survey(default_survey(), load_pipeline(p)), "
            f"Path({str(tmp_path / 'cache')!r}))\n"
            "_write_memo_records(plan.ctx.cache_root, plan.memo_records)\n"
            "print(json.dumps({'keys': {t.id: t.key for t in plan.tasks.values()}, "
            f"'mods': [m for m in {WARM_PROBE!r} if m in sys.modules]}}))\n")
    runs = []
    for _ in range(2):
        res = subprocess.run([PY, "-c", code], capture_output=True, text=True, timeout=240)
        assert res.returncode == 0, res.stderr
        runs.append(json.loads(res.stdout.strip().splitlines()[-1]))
    assert "trimesh" in runs[0]["mods"] and "scipy.spatial" in runs[0]["mods"]
    assert runs[1]["mods"] == [] and runs[1]["keys"] == runs[0]["keys"]


def test_batches_cover_every_frame_once_and_are_deterministic(tmp_path):
    from lampflow.engine import build_plan, plan_batches
    from lampflow.pipeline import load_pipeline
    from lampflow.survey import load_survey

    for n, b in [(600, 32), (150, 32), (64, 8), (65, 8), (40, 8), (7, 8), (0, 32), (200, 3)]:
        ids = list(range(5, 5 + n))
        batches = plan_batches(ids, b)
        assert [f for bt in batches for f in bt] == ids and all(batches) and plan_batches(ids, b) == batches
        assert max(map(len, batches), default=0) <= b
    assert [len(x) for x in plan_batches(list(range(600)), 32)] == [32] * 17 + [24, 16, 8, 8]
    assert [len(x) for x in plan_batches(list(range(150)), 32)] == [32] * 4 + [22]    # < 8 batches: whole
    s = make_tiny_survey(tmp_path / "b", n_frames=72)
    plans = [build_plan(TOY_PIPELINE, load_survey(s, load_pipeline(TOY_PIPELINE)), tmp_path / "c") for _ in range(2)]
    assert plans[0].ctx.batches == plans[1].ctx.batches and [len(x) for x in plans[0].ctx.batches] == [8] * 8 + [4, 2, 2]
    assert {t: v.key for t, v in plans[0].tasks.items()} == {t: v.key for t, v in plans[1].tasks.items()}


@pytest.mark.parametrize("scheduler", ["sync", "threads"])
def test_batches_run_in_order_short_ones_last(tmp_path, scheduler):
    """dask's own order ran the toy survey's batches last one first; the engine starts them in
    batch order, so the short batches at the survey's end are the last chains."""
    s = make_tiny_survey(tmp_path / "o", n_frames=72)
    lampflow("run", s, "--scheduler", scheduler, "--workers", "2")
    recs = sorted((m["started"], m["batch"]) for (st, _), m in entries(s.parent / "cache").items() if st == "brightness")
    order = [b for _, b in recs]
    assert len(order) == 11 and set(order[-3:]) == {8, 9, 10}
    assert all(abs(b - i) <= 1 for i, b in enumerate(order))     # batch order (2 workers: neighbours may swap)


def test_cache_dir_bytes_is_the_walk_without_the_memo(tiny_survey):
    from lampflow.cache import dir_bytes
    from lampflow.engine import MEMO_DIR, cache_dir_bytes

    lampflow("run", tiny_survey, "--scheduler", "sync")
    root = tiny_survey.parent / "cache"
    assert (root / MEMO_DIR).is_dir()
    assert cache_dir_bytes(Cache(root)) == dir_bytes(root) - dir_bytes(root / MEMO_DIR) > 0


def test_source_memo_is_not_used_once_its_files_or_their_folders_change(tmp_path):
    from lampflow.engine import _dir_stamps, _known_source_digest, _write_memo_records, file_digest

    d = tmp_path / "src"
    (d / "sub").mkdir(parents=True)
    listing, mesh = d / "list.yaml", d / "sub" / "m.obj"
    listing.write_text("mesh: sub/m.obj\n")
    mesh.write_text("v 0 0 0\n")
    files = [str(listing), str(mesh)]
    rec = {"files": files, "digest": file_digest(files), "dirs": _dir_stamps(str(listing), files)}
    cache = tmp_path / "cache"
    _write_memo_records(cache, {"source-x.json": rec})
    assert _known_source_digest(cache, "source-x.json") == rec["digest"]
    (d / "notes.txt").write_text("beside the source file (a survey folder): not watched\n")
    assert _known_source_digest(cache, "source-x.json") == rec["digest"]
    (d / "sub" / "m2.obj").write_text("v 1 0 0\n")       # beside a file the loader read: load again
    assert _known_source_digest(cache, "source-x.json") is None
    rec["dirs"] = _dir_stamps(str(listing), files)
    _write_memo_records(cache, {"source-x.json": rec})
    assert _known_source_digest(cache, "source-x.json") == rec["digest"]
    mesh.write_text("v 2 0 0\n")                          # a file's bytes
    assert _known_source_digest(cache, "source-x.json") is None
