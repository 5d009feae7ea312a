"""Candidates stage on synthetic surveys: recall, distractor rejection, corner error, speed.

Usage::

    PYOPENGL_PLATFORM=egl .venv/bin/python benchmarks/candidates.py \
        [--scenes lab,office] [--seeds 101] [--frames 40] [--sizes 640x480,800x600] \
        [--work /tmp/lampflow_bench_candidates] [--param name=value ...]

Renders (or reuses, when present in ``--work``) one survey per scene × seed × size
with :func:`lampflow.synth.survey.write_survey`, decodes its ``frames.mp4`` as the
engine does, runs :func:`lampflow.stages.candidates.detect_candidates` per frame and
matches blobs to the ground-truth emitter polygons (:mod:`lampflow.evaluation`).

Figures (issue 5 acceptance):

* recall: lamps with emitter ≥ 90 % visible, ≤ 10 m, ≥ 10° elevation whose blob
  has a kept hypothesis (``recall_any``) / a kept hypothesis of the lamp's own
  model (``recall_model``);
* distractor rejection: blobs (windows, sun patches, monitors, floor reflections)
  of which less than 10 % is covered by ground-truth emitters of the frame
  (partially visible lamps included) that have no kept hypothesis;
* corner error: median over unoccluded (visible_fraction ≥ 0.99) matched lamps of
  the mean corner distance (px) of the fitted polygon to the true emitter, for all
  of them (``corner_err_med_px``) and for those the stage must find (≤ 10 m, ≥ 10°:
  ``corner_err_med_elig_px``). The ground truth is the *nominal* emitter; the synth
  renders every lamp with its dimensions off by ~1 % (synth.yaml ``scale``);
* ms per frame (stage only, decoding excluded) and kept hypotheses per frame —
  what reaches the tensor stage.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from shapely.geometry import Polygon  # noqa: E402
from shapely.ops import unary_union  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lampflow.camera import read_camera_yaml  # noqa: E402
from lampflow.catalogue import load_catalogue  # noqa: E402
from lampflow.evaluation import eligible_lamps, load_ground_truth, match_candidates, polygon_iou, emitter_polygon  # noqa: E402
from lampflow.stages.candidates import DEFAULT_PARAMS, detect_candidates  # noqa: E402


def survey_dir(work: Path, scene: str, seed: int, frames: int, size: tuple[int, int]) -> Path:
    d = work / f"{scene}_s{seed}_f{frames}_{size[0]}x{size[1]}"
    if not (d / "ground_truth" / "visibility.csv").is_file():
        from lampflow.synth.survey import write_survey
        write_survey(scene, d, seed=seed, frames=frames, width=size[0], height=size[1])
    return d


def read_frames(path: Path):
    cap = cv2.VideoCapture(str(path))
    while True:
        ok, f = cap.read()
        if not ok:
            break
        yield cv2.cvtColor(f, cv2.COLOR_BGR2GRAY)
    cap.release()


def _covered(poly: np.ndarray, lamp_area) -> float:
    """Fraction of a blob polygon's area covered by ground-truth emitters."""
    P = Polygon(poly).buffer(0)
    return float(P.intersection(lamp_area).area / P.area) if P.area > 0 else 1.0


def evaluate_survey(d: Path, catalogue, params: dict) -> dict:
    camera = read_camera_yaml(d / "camera.yaml")
    gt, _ = load_ground_truth(d / "ground_truth")
    model_of = dict(zip(gt.lamps["lamp_id"], gt.lamps["model_id"]))
    lamp_rows, blob_rows, times, kept_counts = [], [], [], []
    for fid, frame in enumerate(read_frames(d / "frames.mp4")):
        t0 = time.perf_counter()
        cands = detect_candidates(frame, camera, catalogue, params)["candidates"]
        times.append(time.perf_counter() - t0)
        kept_counts.append(int(cands["kept"].sum()))
        vis = gt.visibility[gt.visibility["frame_id"] == fid].reset_index(drop=True)
        lamps, blobs = match_candidates(cands, vis, min_iou=0.3)
        kept_models = cands[cands["kept"]].groupby("blob_id")["model_id"].apply(set).to_dict()
        lamps["model_ok"] = [model_of.get(l) in kept_models.get(b, set())
                             for l, b in zip(lamps["lamp_id"], lamps["blob_id"])]
        lamps["frame_id"] = fid
        why = []
        for l, b in zip(lamps["lamp_id"], lamps["blob_id"]):
            h = cands[(cands["blob_id"] == b) & (cands["model_id"] == model_of.get(l))]
            if len(h):
                best = h.loc[h["reproj_px"].idxmin()]
                why.append(f"{best['reason']} tilt={best['tilt_deg']:.1f} roll={best['roll_deg']:.1f} "
                           f"rp={best['reproj_px']:.2f} d={best['distance_m']:.1f}")
            else:
                why.append("")
        lamps["why"] = why
        gt_polys = [emitter_polygon(s) for s in vis["emitter_px"]]
        polys = {b: emitter_polygon(g["corners_px"].iloc[0]) for b, g in cands.groupby("blob_id")}
        lamp_area = unary_union([Polygon(g).buffer(0) for g in gt_polys]) if gt_polys else Polygon()
        blobs["any_overlap"] = [_covered(polys[b], lamp_area) >= 0.1 for b in blobs["blob_id"]]
        blobs["frame_id"] = fid
        lamp_rows.append(lamps)
        blob_rows.append(blobs)
    lamps = pd.concat(lamp_rows, ignore_index=True)
    blobs = pd.concat(blob_rows, ignore_index=True)
    elig = lamps[eligible_lamps(lamps)]
    distractors = blobs[~blobs["any_overlap"].astype(bool)]
    unocc = lamps[(lamps["visible_fraction"] >= 0.99) & (lamps["blob_id"] >= 0)]
    unocc_elig = unocc[eligible_lamps(unocc)]
    return {
        "survey": d.name, "frames": len(times),
        "eligible": len(elig), "recall_any": float(elig["kept"].mean()) if len(elig) else float("nan"),
        "recall_model": float(elig["model_ok"].mean()) if len(elig) else float("nan"),
        "distractors": len(distractors),
        "distractor_rejected": float((~distractors["kept"].astype(bool)).mean()) if len(distractors) else float("nan"),
        "corner_err_med_px": float(unocc["corner_error_px"].median()) if len(unocc) else float("nan"),
        "n_unoccluded": len(unocc),
        "corner_err_med_elig_px": float(unocc_elig["corner_error_px"].median()) if len(unocc_elig) else float("nan"),
        "n_unocc_elig": len(unocc_elig),
        "ms_per_frame": 1000 * float(np.mean(times)), "ms_p95": 1000 * float(np.percentile(times, 95)),
        "kept_per_frame": float(np.mean(kept_counts)), "kept_max": int(np.max(kept_counts)),
        "_missed": elig[~elig["kept"]][["frame_id", "lamp_id", "distance_m", "elevation_deg",
                                         "visible_fraction", "blob_id", "iou", "why"]],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="lab,office")
    ap.add_argument("--seeds", default="101")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--sizes", default="640x480,800x600")
    ap.add_argument("--work", type=Path, default=Path("/tmp/lampflow_bench_candidates"))
    ap.add_argument("--param", action="append", default=[], help="override a stage parameter: name=value")
    ap.add_argument("--show-missed", action="store_true")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    params = dict(DEFAULT_PARAMS)
    for kv in args.param:
        k, v = kv.split("=", 1)
        params[k] = type(DEFAULT_PARAMS[k])(float(v)) if k in DEFAULT_PARAMS else float(v)
    catalogue, _ = load_catalogue(ROOT / "catalogue" / "lamps.yaml")
    rows = []
    for size in [tuple(int(x) for x in s.split("x")) for s in args.sizes.split(",")]:
        for scene in args.scenes.split(","):
            for seed in [int(s) for s in args.seeds.split(",")]:
                d = survey_dir(args.work, scene, seed, args.frames, size)
                r = evaluate_survey(d, catalogue, params)
                missed = r.pop("_missed")
                if args.show_missed and len(missed):
                    print(f"missed in {d.name}:\n{missed.to_string(index=False)}")
                rows.append(r)
    df = pd.DataFrame(rows)
    with pd.option_context("display.width", 220, "display.max_columns", 30):
        print("params:", json.dumps({k: params[k] for k in sorted(params)}))
        print(df.round(3).to_string(index=False))
        tot_e = df["eligible"].sum()
        print(f"overall: recall_any {np.nansum(df.recall_any * df.eligible) / tot_e:.3f} "
              f"recall_model {np.nansum(df.recall_model * df.eligible) / tot_e:.3f} over {tot_e} lamp-frames; "
              f"distractors rejected {np.nansum(df.distractor_rejected * df.distractors) / max(df.distractors.sum(), 1):.3f} "
              f"of {df.distractors.sum()}; corner error median (per survey) all unoccluded "
              f"{df.corner_err_med_px.median():.2f} px, eligible unoccluded {df.corner_err_med_elig_px.median():.2f} px; "
              f"ms/frame {df.ms_per_frame.mean():.1f}; kept hypotheses/frame {df.kept_per_frame.mean():.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
