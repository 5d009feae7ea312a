"""Benchmark: DT3_V / IDT3_V over ROIs vs the whole frame (paper Tables 3 and 4), openfdcm side by side.

Usage::

    python benchmarks/tensors.py [--frames 12] [--scene office] [--json]
                                 [--penalties 0.314,0.5,1.0]

Renders (once, into ``--workdir``) a synthetic survey at 800×600 with
:func:`lampflow.synth.survey.write_survey`, builds the template DB (``--view-step-deg``,
coarse by default to keep the run short: it only bounds the ROIs), runs the
``candidates`` stage, then on every frame with at least one kept candidate and in
the same process, alternating on the same image with the same 60 bins:

* whole frame: :func:`lampflow.chamfer.build_tensors` (Table 3 "Whole" row),
* ROIs: the ``tensors`` stage with ``parallel_rois=1`` (sub-step times summed over
  the frame's ROIs: the "ROIs" row), and the wall clock of the same ROIs' tensors
  in a pool of 2 threads (PAR; the serial wall clock is reported beside it),
* openfdcm 0.10.0 (``pip install openfdcm==0.10.0``, benchmark-only): its
  ``build_cpu_featuremap`` — per-orientation DT, orientation propagation and line
  integrals, i.e. DT3+IDT3 — on the same frame's LSD segments, depth = 60, one
  thread; compared with our DT3+IDT3 from the same segments (windows + Dist + Rec
  + Integ, no LSD and no smoothing, as openfdcm gets the segments as input),
* the ``selection`` stage (ms per candidate blob).

Memory (Table 4): MiB of one float32 tensor (DT3_V), as the paper's 109.86 MB
whole-image figure = 60·800·600·4 B; ROI figure = Σ over the frame's ROIs.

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


def openfdcm_featuremap_ms(segs: np.ndarray, n_bins: int, pool) -> float:
    import openfdcm
    scene = np.ascontiguousarray(segs.T.astype(np.float32))
    params = openfdcm.Dt3CpuParameters(n_bins, 5.0, 1.0, openfdcm.distance.L2)
    t = time.perf_counter()
    openfdcm.build_cpu_featuremap(scene, params, pool)
    return 1e3 * (time.perf_counter() - t)


def dt3_idt3_ms(segs: np.ndarray, shape, p: dict) -> float:
    """Our DT3+IDT3 from given segments (what openfdcm computes), ms."""
    t = time.perf_counter()
    wins = chamfer.edge_windows(segs, shape, p["n_bins"], p["truncate_px"])
    dt = chamfer.windowed_distance_transforms(wins, shape, p["n_bins"], p["truncate_px"], p["dt_mask"])
    dt3 = chamfer.orientation_recursion(dt, p["penalty_px_per_bin"])
    chamfer.integral_images(dt3)
    return 1e3 * (time.perf_counter() - t)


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--scene", default="office")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--view-step-deg", type=float, default=20.0)
    ap.add_argument("--workdir", default=os.path.join(tempfile.gettempdir(), "lampflow_bench_tensors"))
    ap.add_argument("--penalties", default="")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    cv2.setNumThreads(1)  # as the engine's workers (DESIGN §5): single-threaded figures

    workdir = Path(a.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    survey = make_survey(workdir, a.scene, a.frames, a.seed)
    frames = load_frames(survey)
    camera = read_camera_yaml(survey / "camera.yaml")
    catalogue, _ = load_catalogue(ROOT / "catalogue" / "lamps.yaml")
    templates = build_templates(catalogue, {"view_step_deg": a.view_step_deg, "render_size_px": 512})["db"]
    p = dict(DEFAULT_PARAMS)
    try:
        import openfdcm
        pool = openfdcm.ThreadPool(1)
        have_openfdcm = True
    except ImportError:
        have_openfdcm, pool = False, None

    # warm-up (numba kernels load from their cache on first call)
    chamfer.build_tensors(frames[0], (0, 0, 64, 64))

    rec = {"whole": {s: [] for s in STEPS}, "roi": {s: [] for s in STEPS}, "par": [], "ratio": [],
           "ratio_par": [], "roi_mb": [], "n_rois": [], "roi_area_frac": [], "ours": [], "ofdcm": [],
           "sel_ms_per_blob": [], "sel_ms_per_hyp": [], "lsd_ms": [], "serial_wall": []}
    cands = {}
    for fi, img in enumerate(frames):
        cand = detect_candidates(img, camera, catalogue, {})["candidates"]
        rois, _ = plan_rois(camera, cand, templates, p)
        if not rois:
            continue
        cands[fi] = cand
        W = chamfer.build_tensors(img, None, **{k: p[k] for k in ("n_bins", "truncate_px", "penalty_px_per_bin", "dt_mask")})
        for s in STEPS:
            rec["whole"][s].append(W.timings_ms[s])
        whole_mb = W.nbytes["dt3"] / MIB
        t = time.perf_counter()
        segs = chamfer.detect_segments(img)
        rec["lsd_ms"].append(1e3 * (time.perf_counter() - t))
        rec["ours"].append(dt3_idt3_ms(segs, img.shape, p))
        if have_openfdcm:
            rec["ofdcm"].append(openfdcm_featuremap_ms(segs, p["n_bins"], pool))
        del W
        out = compute_tensors(img, camera, cand, templates, {**p, "parallel_rois": 1})
        r = out["rois"]
        for s in STEPS:
            rec["roi"][s].append(float(r[f"{s}_ms"].sum()))
        boxes = [tuple(b) for b in r[["x0", "y0", "x1", "y1"]].itertuples(index=False)]
        t = time.perf_counter()
        build_roi_tensors(img, boxes, p, workers=1)
        rec["serial_wall"].append(1e3 * (time.perf_counter() - t))
        t = time.perf_counter()
        build_roi_tensors(img, boxes, p, workers=2)
        rec["par"].append(1e3 * (time.perf_counter() - t))
        rec["ratio"].append(rec["roi"]["total"][-1] / rec["whole"]["total"][-1])
        rec["ratio_par"].append(rec["par"][-1] / rec["whole"]["total"][-1])
        rec["roi_mb"].append(float(r.bytes_dt3.sum()) / MIB)
        rec["n_rois"].append(len(r))
        rec["roi_area_frac"].append(float(((r.x1 - r.x0) * (r.y1 - r.y0)).sum()) / (img.shape[0] * img.shape[1]))
        t = time.perf_counter()
        sel = select_models(camera, cand, templates, r, out["tensors"], {})["selection"]
        dt = 1e3 * (time.perf_counter() - t)
        nb = max(sel.blob_id.nunique(), 1)
        nh = max(int((cand.kept & (cand.model_id != "")).sum()), 1)
        rec["sel_ms_per_blob"].append(dt / nb)
        rec["sel_ms_per_hyp"].append(dt / nh)

    n = len(rec["ratio"])
    res = {
        "frames": n, "scene": a.scene, "size": "800x600", "n_bins": p["n_bins"],
        "whole_ms_median": med(rec["whole"]["total"]),
        "roi_ms_median": med(rec["roi"]["total"]),
        "roi_parallel_ms_median": med(rec["par"]),
        "roi_serial_wall_ms_median": med(rec["serial_wall"]),
        "roi_over_whole": mean(rec["ratio"]),
        "roi_parallel_over_whole": mean(rec["ratio_par"]),
        "whole_mb": whole_mb if n else float("nan"),
        "roi_mb_median": med(rec["roi_mb"]),
        "rois_per_frame_median": med(rec["n_rois"]),
        "roi_area_fraction_mean": mean(rec["roi_area_frac"]),
        "whole_dt3_idt3_ms_median": med(rec["ours"]),
        "openfdcm_ms_median": med(rec["ofdcm"]) if have_openfdcm else None,
        "ours_over_openfdcm": mean([o / f for o, f in zip(rec["ours"], rec["ofdcm"])]) if have_openfdcm else None,
        "lsd_whole_ms_median": med(rec["lsd_ms"]),
        "selection_ms_per_candidate_median": med(rec["sel_ms_per_blob"]),
        "selection_ms_per_hypothesis_median": med(rec["sel_ms_per_hyp"]),
        "whole_steps_ms_median": {s: med(rec["whole"][s]) for s in STEPS},
        "roi_steps_ms_median": {s: med(rec["roi"][s]) for s in STEPS},
        "openfdcm_note": "openfdcm feature map is square (max image side)² = 800×800 vs our 800×600",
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

    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    print(f"{a.scene}: {n} frames 800×600 with ROIs, N = {p['n_bins']} bins, single thread "
          f"(PAR: 2 threads); medians over frames, ms")
    print(f"{'':8s}" + "".join(f"{h:>9s}" for h in ("Edge", "Dist", "Rec", "Integ", "Smth", "TOTAL", "PAR")))
    w, r = res["whole_steps_ms_median"], res["roi_steps_ms_median"]
    print(f"{'Whole':8s}" + "".join(f"{w[s]:9.1f}" for s in STEPS) + f"{'-':>9s}")
    print(f"{'ROIs':8s}" + "".join(f"{r[s]:9.1f}" for s in STEPS) + f"{res['roi_parallel_ms_median']:9.1f}")
    print(f"ROI/whole mean {res['roi_over_whole']:.3f} (PAR {res['roi_parallel_over_whole']:.3f}; "
          f"serial wall {res['roi_serial_wall_ms_median']:.1f} ms); "
          f"{res['rois_per_frame_median']:.0f} ROIs/frame covering {100 * res['roi_area_fraction_mean']:.1f} % of the frame")
    print(f"Memory (MiB, one float32 tensor): Whole {res['whole_mb']:.2f}  ROIs median {res['roi_mb_median']:.2f}")
    if have_openfdcm:
        print(f"DT3+IDT3 from the same LSD segments: ours {res['whole_dt3_idt3_ms_median']:.1f} ms, "
              f"openfdcm {res['openfdcm_ms_median']:.1f} ms (ratio {res['ours_over_openfdcm']:.3f}; "
              f"openfdcm map 800×800)")
    else:
        print("openfdcm not installed (pip install openfdcm==0.10.0): no side-by-side figure")
    print(f"selection: {res['selection_ms_per_candidate_median']:.1f} ms per candidate blob, "
          f"{res['selection_ms_per_hypothesis_median']:.1f} ms per hypothesis")
    for d, v in res.get("penalty_sweep", {}).items():
        print(f"penalty {d} px/bin: accuracy {v['accuracy']} over {v['blobs']} blobs, "
              f"mean margin {v['margin_mean']:.4f}, median cost ratio runner-up/true "
              f"{v['cost_ratio_median']:.3f} over {v['n_margins']} contested blobs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
