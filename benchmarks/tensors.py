"""Benchmark: DT3_V / IDT3_V over ROIs vs the whole frame (paper Tables 3 and 4), openfdcm side by side.

Usage::

    python benchmarks/tensors.py [--frames 12] [--scene office] [--repeat 3] [--roi-margin PX] [--json]
                                 [--out result.json] [--penalties 0.314,0.5,1.0] [--candidates-params JSON]
    python benchmarks/tensors.py --demo-selection /tmp/democache [--backward-weights 0,0.5]

Renders (once, into ``--workdir``) a synthetic survey at 800×600 with
:func:`lampflow.synth.survey.write_survey`, builds the template DB (``--view-step-deg``,
coarse by default to keep the run short: it only bounds the ROIs), runs the
``candidates`` stage, then on every frame with at least one kept candidate and in
the same process, alternating on the same image with the same 60 bins:

* whole frame: :func:`lampflow.chamfer.build_tensors` (Table 3 "Whole" row),
* ROIs: the ``tensors`` stage with ``parallel_rois=1`` (sub-step times summed over
  the frame's ROIs: the "ROIs" row; :func:`lampflow.chamfer.build_tensors` with IDT3 and
  the float32 smoothing, as the paper's table counts them), beside it the CPU of what the
  stage actually computes (``roi_stored_ms_median``: :func:`lampflow.chamfer.stored_tensors`
  in the stage's ``store_dt3`` / ``store_smooth`` form, no IDT3), and the wall clock of the same ROIs' tensors
  in a pool of 2 threads (PAR; the serial wall clock is reported beside it),
* openfdcm 0.10.0 (``pip install openfdcm==0.10.0``, benchmark-only): its
  ``build_cpu_featuremap`` — per-orientation DT, orientation propagation and line
  integrals, i.e. DT3+IDT3 — on the same frame's LSD segments, depth = 60, one
  thread; compared with our DT3+IDT3 from the same segments (windows + Dist + Rec
  + Integ, no LSD and no smoothing, as openfdcm gets the segments as input),
* the ``selection`` stage (ms per candidate blob), with its default two-way cost and
  with ``backward_weight = 0`` (the paper's one-way FDCM).

Times are CPU time of the computing thread (``time.thread_time``; ``process_time``
for the openfdcm comparison, whose work runs in openfdcm's pool thread), which is the
wall time on an idle machine: the development machine is shared (2 cores, load 5–7
during the runs) and wall-clock figures there swing 2–5× between identical runs; wall
figures are reported beside them, and PAR (parallel threads) is wall clock by nature.
Each timing is the minimum over ``--repeat`` back-to-back runs on the same frame (the
repeats of the methods are interleaved so that a load change hits all of them alike).

Memory: glibc maps every whole-frame array (110 MB) afresh and unmaps it when freed,
so each whole-frame run faults its 330 MB in again; on the development VM those
faults cost 0.2–1 s of CPU (Integ and Smth, which allocate, go from ≈60 to ≈400 ms),
the ROIs' few-MB arrays are reused from the heap. To time the algorithms on warm
memory run with ``MALLOC_MMAP_THRESHOLD_=4000000000 MALLOC_TRIM_THRESHOLD_=8000000000``
(glibc then keeps freed memory in the heap); report both.
The printed tables are per frame (the paper's rows A–F) plus the median row;
``--json`` prints the summary object instead, ``--out`` writes it to a file as well.

Memory (Table 4): MiB of one float32 tensor (DT3_V), as the paper's 109.86 MB
whole-image figure = 60·800·600·4 B; ROI figure = Σ over the frame's ROIs.

``--candidates-params``: parameters of the candidates stage for the run (JSON). The ROI
share of the frame, hence ROI/whole, follows how many hypotheses the candidates stage
keeps (≈ 10 % of the office frames with its defaults of 2026-12-15, ≈ 19–21 % with
``{"max_reproj_px": 1e9, "max_reproj_rel": 1e9, "roll_max_deg": 1e9}``, the share of its
earlier versions): a stress run for the ROI path at larger ROIs.

``--penalties``: selection accuracy (chosen model = ground-truth model, over blobs
matched to a ground-truth lamp whose model got a kept hypothesis) for each
orientation penalty d (px per bin) — how ``tensors.penalty_px_per_bin`` was chosen.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lampflow import chamfer  # noqa: E402
from lampflow.camera import read_camera_yaml  # noqa: E402
from lampflow.catalogue import load_catalogue  # noqa: E402
from lampflow.stages.candidates import detect_candidates  # noqa: E402
from lampflow.stages.selection import select_models  # noqa: E402
from lampflow.stages.templates import build_templates  # noqa: E402
from lampflow.stages.tensors import DEFAULT_PARAMS, build_roi_tensors, compute_tensors, plan_rois  # noqa: E402

STEPS = ("edge", "dist", "rec", "integ", "smth", "total")
MIB = 2.0 ** 20


def make_survey(workdir: Path, scene: str, frames: int, seed: int) -> Path:
    from lampflow.synth.survey import write_survey
    out = workdir / f"{scene}_{seed}_{frames}_800x600"
    if not (out / "survey.yaml").exists():
        write_survey(scene, out, seed=seed, frames=frames, images=True, width=800, height=600)
    return out


def load_frames(survey: Path) -> list[np.ndarray]:
    files = sorted((survey / "frames").glob("*.png"))
    return [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]


def openfdcm_featuremap_ms(segs: np.ndarray, n_bins: int, pool) -> dict:
    """openfdcm's DT3 feature map of the segments: {"wall", "cpu"} ms (cpu: the process, its pool thread works)."""
    import openfdcm
    scene = np.ascontiguousarray(segs.T.astype(np.float32))
    params = openfdcm.Dt3CpuParameters(n_bins, 5.0, 1.0, openfdcm.distance.L2)
    t, c = time.perf_counter(), time.process_time()
    openfdcm.build_cpu_featuremap(scene, params, pool)
    return {"wall": 1e3 * (time.perf_counter() - t), "cpu": 1e3 * (time.process_time() - c)}


def dt3_idt3_ms(segs: np.ndarray, shape, p: dict) -> dict:
    """Our DT3+IDT3 from given segments (what openfdcm computes): {"wall", "cpu"} ms (cpu: the process)."""
    t, c = time.perf_counter(), time.process_time()
    wins = chamfer.edge_windows(segs, shape, p["n_bins"], p["truncate_px"])
    dt = chamfer.windowed_distance_transforms(wins, shape, p["n_bins"], p["truncate_px"], p["dt_mask"])
    dt3 = chamfer.orientation_recursion(dt, p["penalty_px_per_bin"], inplace=True)
    chamfer.integral_images(dt3)
    return {"wall": 1e3 * (time.perf_counter() - t), "cpu": 1e3 * (time.process_time() - c)}


def med(xs):
    return float(statistics.median(xs)) if xs else float("nan")


def mean(xs):
    return float(statistics.fmean(xs)) if xs else float("nan")


def gt_models_of_blobs(cand: pd.DataFrame, vis: pd.DataFrame, lamps: pd.DataFrame) -> dict[int, str]:
    """blob_id → ground-truth model of the lamp whose projected emitter centre is in the blob box."""
    out = {}
    model_of = dict(zip(lamps.lamp_id, lamps.model_id))
    blobs = cand.drop_duplicates("blob_id")
    for v in vis.itertuples():
        c = np.mean(json.loads(v.emitter_px), axis=0)
        hit = blobs[(blobs.bbox_x0 <= c[0]) & (c[0] < blobs.bbox_x1) & (blobs.bbox_y0 <= c[1]) & (c[1] < blobs.bbox_y1)]
        if len(hit) == 1:
            out[int(hit.blob_id.iloc[0])] = model_of[v.lamp_id]
    return out


def demo_selection_accuracy(cache: Path, weights: list[float], every: int = 1) -> dict:
    """Selection accuracy on the demo survey from a ``lampflow run`` cache (read only).

    The cached ``candidates`` and ``templates`` entries of ``cache`` (a run of
    examples/demo/survey.yaml) are read; frames are decoded from examples/demo/frames.mp4
    as the engine does; ``tensors`` and ``selection`` are recomputed with the current code
    for each ``backward_weight``. Counted: blobs matched to a true lamp (IoU ≥ 0.5,
    :func:`lampflow.evaluation.match_candidates`) that get a choice; "offered" = the
    true model has a kept hypothesis (else selection cannot be right).
    """
    import glob

    from lampflow.cache import read_zarr
    from lampflow.evaluation import frame_visibility, load_ground_truth, match_candidates
    from lampflow.frames import to_grey

    demo = ROOT / "examples" / "demo"
    cand = pd.concat([pd.read_parquet(f) for f in sorted(glob.glob(str(cache / "objects/candidates/*/candidates.parquet")))],
                     ignore_index=True)
    templates = read_zarr(Path(sorted(glob.glob(str(cache / "objects/templates/*/db.zarr")))[0]))
    camera = read_camera_yaml(demo / "camera.yaml")
    gt, _ = load_ground_truth(demo / "ground_truth")
    model_of = dict(zip(gt.lamps.lamp_id, gt.lamps.model_id))
    truth = {}
    for fid, c in cand.groupby("frame_id"):
        _, blobs = match_candidates(c, frame_visibility(gt, int(fid)))
        truth.update({(int(fid), int(b.blob_id)): model_of[b.lamp_id] for b in blobs.itertuples() if b.lamp_id})
    frame_ids = sorted(int(f) for f in cand.frame_id.unique())[::max(int(every), 1)]
    cap, frames, i = cv2.VideoCapture(str(demo / "frames.mp4")), {}, 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        if i in frame_ids:
            frames[i] = to_grey(img)
        i += 1
    out = {"frames": len(frames), "blobs_on_true_lamps": len(truth)}
    for w in weights:
        ok = tot = offered = ok_offered = twins = twins_ok = 0
        confusion: dict[str, dict[str, int]] = {}
        t_sel, n_blobs = 0.0, 0
        for fid in frame_ids:
            c = cand[cand.frame_id == fid].drop(columns=["frame_id"])
            if not (c.kept & (c.model_id != "")).any():
                continue
            tens = compute_tensors(frames[fid], camera, c, templates, {})
            t = time.perf_counter()
            sel = select_models(camera, c, templates, tens["rois"], tens["tensors"], {"backward_weight": w})["selection"]
            t_sel += time.perf_counter() - t
            n_blobs += sel.blob_id.nunique()
            for blob, g in sel.groupby("blob_id"):
                m = truth.get((fid, int(blob)))
                if m is None or not g.chosen.any():
                    continue
                chosen = g.loc[g.chosen, "model_id"].item()
                tot += 1
                ok += chosen == m
                fin = g[np.isfinite(g.cost)]
                if m in set(fin.model_id):
                    offered += 1
                    ok_offered += chosen == m
                    confusion.setdefault(m, {}).setdefault(chosen, 0)
                    confusion[m][chosen] += 1
                    twin = {"model_1": "model_4", "model_4": "model_1"}.get(m)
                    if twin in set(fin.model_id):
                        twins += 1
                        twins_ok += float(fin[fin.model_id == m].cost.min()) < float(fin[fin.model_id == twin].cost.min())
        out[str(w)] = {"blobs": tot, "accuracy": ok / tot if tot else None, "offered": offered,
                       "accuracy_offered": ok_offered / offered if offered else None,
                       "twin_contests": twins, "twin_correct": int(twins_ok),
                       "confusion_offered": confusion, "selection_ms_per_blob": 1e3 * t_sel / max(n_blobs, 1)}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--scene", default="office")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--view-step-deg", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=3, help="runs per measurement and frame; the minimum is kept")
    ap.add_argument("--roi-margin", type=int, default=None, help="override tensors.roi_margin_px (px)")
    ap.add_argument("--candidates-params", default="", metavar="JSON",
                    help="parameters of the candidates stage (JSON object), e.g. relaxed filters for a "
                         "stress run with larger ROIs: '{\"max_reproj_px\": 1e9, \"max_reproj_rel\": 1e9, "
                         "\"roll_max_deg\": 1e9}' (ROIs ≈ 19 %% of the office frames instead of ≈ 10 %%)")
    ap.add_argument("--workdir", default=os.path.join(tempfile.gettempdir(), "lampflow_bench_tensors"))
    ap.add_argument("--penalties", default="")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--out", default="", help="also write the JSON summary to this file")
    ap.add_argument("--demo-selection", default="", metavar="CACHE",
                    help="only: selection accuracy on the demo survey, candidates/templates read from the "
                         "cache of a demo run (e.g. /tmp/democache), see --backward-weights")
    ap.add_argument("--backward-weights", default="0,0.5")
    ap.add_argument("--every", type=int, default=1, help="--demo-selection: every n-th frame")
    a = ap.parse_args(argv)
    cv2.setNumThreads(1)  # as the engine's workers (DESIGN §5): single-threaded figures
    if a.demo_selection:
        res = demo_selection_accuracy(Path(a.demo_selection), [float(x) for x in a.backward_weights.split(",")],
                                      a.every)
        print(json.dumps(res, indent=1))
        if a.out:
            Path(a.out).write_text(json.dumps(res, indent=1))
        return 0
    R = max(int(a.repeat), 1)

    workdir = Path(a.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    survey = make_survey(workdir, a.scene, a.frames, a.seed)
    frames = load_frames(survey)
    camera = read_camera_yaml(survey / "camera.yaml")
    catalogue, _ = load_catalogue(ROOT / "catalogue" / "lamps.yaml")
    templates = build_templates(catalogue, {"view_step_deg": a.view_step_deg, "render_size_px": 512})["db"]
    p = dict(DEFAULT_PARAMS)
    cand_params = json.loads(a.candidates_params) if a.candidates_params else {}
    if a.roi_margin is not None:
        p["roi_margin_px"] = int(a.roi_margin)
    openfdcm_error = None
    try:
        import openfdcm
        pool = openfdcm.ThreadPool(1)
        openfdcm.Dt3CpuParameters, openfdcm.build_cpu_featuremap  # the API used below
        have_openfdcm = True
    except Exception as e:  # not installed, or no DT3 feature-map API: recorded, no figure
        have_openfdcm, pool, openfdcm_error = False, None, f"{type(e).__name__}: {e}"

    # warm-up (numba kernels load from their cache on first call)
    chamfer.build_tensors(frames[0], (0, 0, 64, 64))
    whole_opts = {k: p[k] for k in ("n_bins", "truncate_px", "penalty_px_per_bin", "dt_mask")}

    rows = []  # one dict per frame with ROIs
    cands = {}
    for fi, img in enumerate(frames):
        cand = detect_candidates(img, camera, catalogue, cand_params)["candidates"]
        t = time.perf_counter()
        rois, _ = plan_rois(camera, cand, templates, p)
        plan_ms = 1e3 * (time.perf_counter() - t)
        if not rois:
            continue
        cands[fi] = cand
        out = compute_tensors(img, camera, cand, templates, {**p, "parallel_rois": 1})
        r = out["rois"]
        boxes = [tuple(b) for b in r[["x0", "y0", "x1", "y1"]].itertuples(index=False)]
        segs = chamfer.detect_segments(img)
        whole, roi, ours, ofdcm, par, stored = [], [], [], [], [], []
        for _ in range(R):  # interleaved repeats
            W = chamfer.build_tensors(img, None, **whole_opts)
            whole.append({"wall": dict(W.timings_ms), "cpu": dict(W.cpu_ms)})
            whole_mb = W.nbytes["dt3"] / MIB
            del W
            ours.append(dt3_idt3_ms(segs, img.shape, p))
            if have_openfdcm:
                ofdcm.append(openfdcm_featuremap_ms(segs, p["n_bins"], pool))
            t = time.perf_counter()
            res_r = build_roi_tensors(img, boxes, p, workers=1)
            serial_wall = 1e3 * (time.perf_counter() - t)
            roi.append({"wall": {s_: sum(x.timings_ms[s_] for x in res_r) for s_ in STEPS},
                        "cpu": {s_: sum(x.cpu_ms[s_] for x in res_r) for s_ in STEPS},
                        "serial_wall": serial_wall})
            del res_r
            # what the stage computes: its stored form (chamfer.stored_tensors: the DT windows,
            # or float16 DT3 + the smoothing form; no IDT3 — the readers rebuild / integrate)
            res_s = build_roi_tensors(img, boxes, p, workers=1, stored=True)
            stored.append(sum(x.cpu_ms["total"] for x in res_s))
            del res_s
            t = time.perf_counter()
            build_roi_tensors(img, boxes, p, workers=2)
            par.append(1e3 * (time.perf_counter() - t))
        t = time.perf_counter()
        sel = select_models(camera, cand, templates, r, out["tensors"], {})["selection"]
        sel_ms = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()  # the paper's one-way FDCM selection (no image → template term)
        select_models(camera, cand, templates, r, out["tensors"], {"backward_weight": 0.0})
        sel_fdcm_ms = 1e3 * (time.perf_counter() - t)
        wc = min(whole, key=lambda x: x["cpu"]["total"])["cpu"]
        rc = min(roi, key=lambda x: x["cpu"]["total"])["cpu"]
        ww = min(whole, key=lambda x: x["wall"]["total"])["wall"]
        rw = min(roi, key=lambda x: x["wall"]["total"])["wall"]
        rows.append({
            "frame": fi, "whole": wc, "roi": rc, "whole_wall": ww, "roi_wall": rw,
            "par": min(par), "serial_wall": min(x["serial_wall"] for x in roi), "roi_stored_cpu": min(stored),
            "ratio": rc["total"] / wc["total"], "ratio_wall": rw["total"] / ww["total"],
            "ratio_par": min(par) / ww["total"],
            "whole_mb": whole_mb, "roi_mb": float(r.bytes_dt3.sum()) / MIB, "n_rois": len(r),
            "roi_area_frac": float(((r.x1 - r.x0) * (r.y1 - r.y0)).sum()) / (img.shape[0] * img.shape[1]),
            "plan_ms": plan_ms, "n_segments": len(segs),
            "ours_cpu": min(o["cpu"] for o in ours), "ours_wall": min(o["wall"] for o in ours),
            "ofdcm_cpu": min(o["cpu"] for o in ofdcm) if ofdcm else float("nan"),
            "ofdcm_wall": min(o["wall"] for o in ofdcm) if ofdcm else float("nan"),
            "sel_ms_per_blob": sel_ms / max(sel.blob_id.nunique(), 1),
            "sel_ms_per_hyp": sel_ms / max(int((cand.kept & (cand.model_id != "")).sum()), 1),
            "sel_fdcm_ms_per_blob": sel_fdcm_ms / max(sel.blob_id.nunique(), 1),
        })

    n = len(rows)
    col = lambda k: [x[k] for x in rows]  # noqa: E731
    multi = [x for x in rows if x["n_rois"] > 1]
    res = {
        "frames": n, "scene": a.scene, "size": "800x600", "n_bins": p["n_bins"], "repeat": R,
        "roi_margin_px": p["roi_margin_px"], "candidates_params": cand_params,
        "load_average_1min_at_end": os.getloadavg()[0],
        "timing_note": ("*_ms figures are CPU time of the computing thread (time.thread_time; "
                        "process_time for openfdcm, whose work runs in its pool thread) = wall time on an "
                        "idle machine; *_wall_* are wall clock, inflated by the other processes of a "
                        "shared machine. PAR is wall clock (parallelism)."),
        "whole_ms_median": med([x["whole"]["total"] for x in rows]),
        "roi_ms_median": med([x["roi"]["total"] for x in rows]),
        "roi_stored_ms_median": med(col("roi_stored_cpu")),  # the stage's stored form (store_smooth)
        "store_smooth": p["store_smooth"],
        "store_dt3": p.get("store_dt3", "float16"),
        "roi_over_whole": mean(col("ratio")),
        "roi_over_whole_median": med(col("ratio")),
        "whole_wall_ms_median": med([x["whole_wall"]["total"] for x in rows]),
        "roi_wall_ms_median": med([x["roi_wall"]["total"] for x in rows]),
        "roi_over_whole_wall": mean(col("ratio_wall")),
        "roi_parallel_ms_median": med(col("par")),
        "roi_serial_wall_ms_median": med(col("serial_wall")),
        "roi_parallel_over_whole_wall": mean(col("ratio_par")),
        "par_over_serial_multi_roi_mean": mean([x["par"] / x["serial_wall"] for x in multi]),
        "frames_multi_roi": len(multi),
        "roi_plan_ms_median": med(col("plan_ms")),
        "whole_mb": rows[0]["whole_mb"] if n else float("nan"),
        "roi_mb_median": med(col("roi_mb")),
        "rois_per_frame_median": med(col("n_rois")),
        "roi_area_fraction_mean": mean(col("roi_area_frac")),
        "whole_dt3_idt3_ms_median": med(col("ours_cpu")),
        "openfdcm_ms_median": med(col("ofdcm_cpu")) if have_openfdcm else None,
        "ours_over_openfdcm": mean([x["ours_cpu"] / x["ofdcm_cpu"] for x in rows]) if have_openfdcm else None,
        "whole_dt3_idt3_wall_ms_median": med(col("ours_wall")),
        "openfdcm_wall_ms_median": med(col("ofdcm_wall")) if have_openfdcm else None,
        "openfdcm_error": openfdcm_error,
        "selection_ms_per_candidate_median": med(col("sel_ms_per_blob")),
        "selection_ms_per_hypothesis_median": med(col("sel_ms_per_hyp")),
        "selection_fdcm_only_ms_per_candidate_median": med(col("sel_fdcm_ms_per_blob")),
        "whole_steps_ms_median": {s_: med([x["whole"][s_] for x in rows]) for s_ in STEPS},
        "roi_steps_ms_median": {s_: med([x["roi"][s_] for x in rows]) for s_ in STEPS},
        "roi_over_whole_steps_mean": {s_: mean([x["roi"][s_] / x["whole"][s_] for x in rows if x["whole"][s_] > 0])
                                      for s_ in STEPS if s_ != "total"},
        "openfdcm_note": ("openfdcm 0.10.0 build_cpu_featuremap(depth=60, dt3Coeff=5, padding=1, L2), "
                          "1 thread; its map is square (max image side + 1)² = 801×801 vs our 800×600"),
        "per_frame": rows,
    }

    if a.penalties:
        from lampflow.evaluation import load_ground_truth
        gt, _ = load_ground_truth(survey / "ground_truth")
        acc = {}
        for d in [float(x) for x in a.penalties.split(",")]:
            ok = tot = 0
            margins, ratios = [], []
            for fi, cand in cands.items():
                truth = gt_models_of_blobs(cand, gt.visibility[gt.visibility.frame_id == fi], gt.lamps)
                out = compute_tensors(frames[fi], camera, cand, templates, {**p, "penalty_px_per_bin": d})
                sel = select_models(camera, cand, templates, out["rois"], out["tensors"], {})["selection"]
                for blob, g in sel.groupby("blob_id"):
                    m = truth.get(int(blob))
                    if m is None or m not in set(g.model_id) or not g.chosen.any():
                        continue
                    tot += 1
                    ok += int(g.loc[g.chosen, "model_id"].item() == m)
                    others = g[g.model_id != m].cost
                    if len(others):
                        true_cost = float(g[g.model_id == m].cost.min())
                        margins.append(float(others.min()) - true_cost)
                        ratios.append(float(others.min()) / max(true_cost, 1e-9))
            acc[str(d)] = {"accuracy": ok / tot if tot else None, "blobs": tot,
                           "margin_mean": mean(margins), "cost_ratio_median": med(ratios),
                           "n_margins": len(margins)}
        res["penalty_sweep"] = acc

    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1))
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    print(f"{a.scene}: {n} frames 800×600 with ROIs, N = {p['n_bins']} bins, single thread "
          f"(PAR: 2 threads, wall); min of {R} runs per frame; load average {res['load_average_1min_at_end']:.2f}")
    print("Table 3 layout: ms of CPU time of the computing thread (= wall on an idle machine); PAR wall ms")
    print(f"{'frame':>6s} {'':6s}" + "".join(f"{h:>9s}" for h in ("Edge", "Dist", "Rec", "Integ", "Smth", "TOTAL", "PAR"))
          + f"{'ROIs':>6s}{'wall':>9s}")
    for x in rows:
        w, r = x["whole"], x["roi"]
        print(f"{x['frame']:6d} {'Whole':6s}" + "".join(f"{w[s_]:9.1f}" for s_ in STEPS) + f"{'-':>9s}"
              + f"{'':6s}{x['whole_wall']['total']:9.1f}")
        par = f"{x['par']:9.1f}" if x["n_rois"] > 1 else f"{'-':>9s}"
        print(f"{'':6s} {'ROIs':6s}" + "".join(f"{r[s_]:9.1f}" for s_ in STEPS) + par + f"{x['n_rois']:6d}"
              + f"{x['roi_wall']['total']:9.1f}")
    w, r = res["whole_steps_ms_median"], res["roi_steps_ms_median"]
    print(f"{'median':>6s} {'Whole':6s}" + "".join(f"{w[s_]:9.1f}" for s_ in STEPS) + f"{'-':>9s}"
          + f"{'':6s}{res['whole_wall_ms_median']:9.1f}")
    print(f"{'':6s} {'ROIs':6s}" + "".join(f"{r[s_]:9.1f}" for s_ in STEPS) + f"{res['roi_parallel_ms_median']:9.1f}"
          + f"{'':6s}{res['roi_wall_ms_median']:9.1f}")
    print(f"ROI/whole mean {res['roi_over_whole']:.3f} (median {res['roi_over_whole_median']:.3f}; wall clock "
          f"{res['roi_over_whole_wall']:.3f}; PAR/whole wall {res['roi_parallel_over_whole_wall']:.3f}; PAR/serial wall "
          f"on the {len(multi)} multi-ROI frames {res['par_over_serial_multi_roi_mean']:.3f}); "
          f"{res['rois_per_frame_median']:.0f} ROIs/frame covering {100 * res['roi_area_fraction_mean']:.1f} % "
          f"of the frame; ROI planning {res['roi_plan_ms_median']:.1f} ms/frame (not in TOTAL)")
    print(f"ROIs as the stage computes them (store_dt3: {res['store_dt3']}, store_smooth: {res['store_smooth']}; "
          f"no IDT3): {res['roi_stored_ms_median']:.1f} ms/frame CPU (median) vs the ROIs row's "
          f"{res['roi_ms_median']:.1f}")
    print("ROI/whole per sub-step (mean over frames): " + ", ".join(
        f"{k} {v:.3f}" for k, v in res["roi_over_whole_steps_mean"].items()))
    print("Table 4 layout (MiB, one float32 tensor DT3_V)")
    print(f"{'Whole':>9s}" + "".join(f"{x['frame']:>8d}" for x in rows))
    print(f"{res['whole_mb']:9.2f}" + "".join(f"{x['roi_mb']:8.2f}" for x in rows))
    if have_openfdcm:
        print(f"DT3+IDT3 from the same LSD segments, CPU ms: ours {res['whole_dt3_idt3_ms_median']:.1f}, "
              f"openfdcm {res['openfdcm_ms_median']:.1f} (mean ratio ours/openfdcm {res['ours_over_openfdcm']:.3f}; "
              f"wall: {res['whole_dt3_idt3_wall_ms_median']:.1f} vs {res['openfdcm_wall_ms_median']:.1f}; "
              f"openfdcm map 801×801)")
    else:
        print(f"openfdcm unusable ({openfdcm_error}): no side-by-side figure")
    print(f"selection (wall): {res['selection_ms_per_candidate_median']:.1f} ms per candidate blob, "
          f"{res['selection_ms_per_hypothesis_median']:.1f} ms per hypothesis (two-way cost; FDCM only: "
          f"{res['selection_fdcm_only_ms_per_candidate_median']:.1f} ms per candidate blob)")
    for d, v in res.get("penalty_sweep", {}).items():
        print(f"penalty {d} px/bin: accuracy {v['accuracy']} over {v['blobs']} blobs, "
              f"mean margin {v['margin_mean']:.4f}, median cost ratio runner-up/true "
              f"{v['cost_ratio_median']:.3f} over {v['n_margins']} contested blobs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
