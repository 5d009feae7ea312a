"""Benchmark of the ``refinement`` stage (D²CO, paper §3.4) on synthetic surveys with ground truth.

Mode ``oracle`` (the one implemented): for every lamp of every frame that is eligible
(visible fraction ≥ 0.9, distance ≤ 10 m, elevation ≥ 10°), the coarse pose handed to
refinement is the ground-truth ``T_C_O`` perturbed (``--sigma-r`` deg, ``--sigma-t`` m
per axis; default 1.5° / 2 cm, the size of a good FDCM/PnP error — on the demo survey
FDCM's coarse poses are off by a median 5–20 cm, so try ``--sigma-t 0.05``), the same
for *every* catalogue model (so all models are refined and the scores alone identify the
lamp), the ROI tensor is built with lampflow.chamfer over the projected bounding box of
all models with the ``tensors`` stage's parameters; then ``refine_detections`` runs
exactly as in the pipeline (with the ROI's LSD segments, so the sub-pixel polish runs
too; ``--param polish=none`` to compare) and with the survey's frame poses (the sensor
trajectory, so the level-mounting prior ``tilt_sigma_deg`` applies as in the pipeline;
``--no-poses`` to compare). This isolates refinement +
scoring from the candidates/selection stages. Prints identification accuracy, pose
error vs ground truth (emitter symmetry accounted for), ROC AUC of the score
(correct vs wrong identification), ms per refined candidate and per frame, iterations,
and accuracy per distance / elevation bin.

Mode ``pipeline`` (``--reports DIR``): the same figures for what the whole pipeline found.
``DIR`` is a ``lampflow run`` report directory of a survey with ground truth; its
``detections.parquet`` holds every refined detection matched to the ground-truth lamps by the
reports stage (projected emitter IoU ≥ 0.5). Counted: accepted detections on a lamp sighting
that is eligible (the same rule as above, by the ground truth's distance and elevation), the
identified model against the lamp's, the refined pose against the ground-truth ``T_C_O``.
The synth renders each lamp a few mm larger or smaller than the catalogue model on each axis
(``ground_truth/synth.yaml`` ``scale``) while the ground-truth pose is the nominal model's; one
view cannot tell a lamp 1 % narrower from one 1 % farther. So this mode also prints the
position error against the *size-equivalent* pose, the ground-truth translation divided by the
lamp's emitter-plane scale √(sx·sy) (the nominal model there projects like the rendered one,
exactly for a uniform scale): what is left is the method's own error.

Usage::

    python benchmarks/refinement.py --survey DIR/survey.yaml --templates db.pkl [--frames 24]
    python benchmarks/refinement.py --survey DIR/survey.yaml --reports REPORTS_DIR

``--templates`` is a templates-stage ``db.zarr`` directory of a lampflow cache
(``CACHE/objects/templates/<key>/db.zarr``), or a pickle of ``(dict(db), db.attrs)``
(built once with ``build_templates`` if the file does not exist; that takes minutes).
``--csv`` writes one row per detection (with every refined model's φ, coverage and pose).
"""
from __future__ import annotations

import argparse
import json
import os
import pickle
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import yaml
from scipy.spatial.transform import Rotation

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from lampflow import chamfer  # noqa: E402
from lampflow.artifacts import ArrayTree  # noqa: E402
from lampflow.camera import read_camera_yaml  # noqa: E402
from lampflow.catalogue import load_catalogue  # noqa: E402
from lampflow.evaluation import eligible_lamps, orientation_error_deg  # noqa: E402
from lampflow.stages.refinement import refine_detections  # noqa: E402
from lampflow.transforms import invert, pose_from_row, pose_from_tq, pose_to_row  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def stage_params(stage: str = "refinement") -> dict:
    return yaml.safe_load((ROOT / "pipeline.yaml").read_text())["stages"][stage]["params"]


def roc_points(pos: np.ndarray, neg: np.ndarray, thresholds) -> list[tuple[float, float, float]]:
    """(threshold, true-positive rate, false-positive rate) of ``score >= threshold``."""
    return [(float(t), float(np.mean(pos >= t)) if len(pos) else float("nan"),
             float(np.mean(neg >= t)) if len(neg) else float("nan")) for t in thresholds]


def roc_auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """Probability a correct identification scores above a wrong one (Mann–Whitney)."""
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    allv = np.concatenate([pos, neg])
    ranks = pd.Series(allv).rank().to_numpy()
    return float((ranks[:len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def truth_T_C_O(lamp, T_W_C: np.ndarray) -> np.ndarray:
    """Ground-truth pose of a ``lamps.csv`` row in the camera of ``T_W_C``."""
    return invert(T_W_C) @ pose_from_tq([lamp.x, lamp.y, lamp.z, lamp.qx, lamp.qy, lamp.qz, lamp.qw])


def pose_error(T_pred: np.ndarray, T_true: np.ndarray, model) -> tuple[float, float]:
    """(position error m, rotation error deg up to the emitter's symmetry) in the camera frame."""
    return (float(np.linalg.norm(T_pred[:3, 3] - T_true[:3, 3])),
            orientation_error_deg(T_pred[:3, :3], T_true[:3, :3], model))


def range_error(T_pred: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(signed range error as a fraction of the true range, error across the ray m): a
    monocular pose's error is mostly range, set by the lamp's apparent size."""
    t, tp = T_true[:3, 3], T_pred[:3, 3]
    rng_true = float(np.linalg.norm(t))
    along = float(tp @ t) / rng_true
    return (along - rng_true) / rng_true, float(np.linalg.norm(tp - along * t / rng_true))


def print_accuracy(df: pd.DataFrame) -> None:
    """Identification, pose error, ROC AUC of the score and both by distance / elevation, over
    ``df`` (one row per detection: ``true, pred, correct, score, e_t, e_r, distance_m,
    elevation_deg, iterations``)."""
    print(f"identification accuracy: {df.correct.mean():.4f} ({df.correct.sum()}/{len(df)})")
    print("confusion (rows true, cols predicted):")
    print(pd.crosstab(df["true"], df["pred"]))
    near = df[df.distance_m <= 5]
    ok = near[near.correct]
    print(f"pose error, correct ids within 5 m (n={len(ok)}): median {1e2 * ok.e_t.median():.2f} cm, "
          f"{ok.e_r.median():.2f} deg; p90 {1e2 * ok.e_t.quantile(.9):.2f} cm, {ok.e_r.quantile(.9):.2f} deg")
    allok = df[df.correct]
    print(f"pose error, correct ids within 10 m (n={len(allok)}): median {1e2 * allok.e_t.median():.2f} cm, "
          f"{allok.e_r.median():.2f} deg")
    if "e_t_size" in df.columns:
        print(f"position error against the size-equivalent pose, correct ids within 5 m (n={len(ok)}): median "
              f"{1e2 * ok.e_t_size.median():.2f} cm, p90 {1e2 * ok.e_t_size.quantile(.9):.2f} cm; within 10 m: "
              f"median {1e2 * allok.e_t_size.median():.2f} cm")
    if "range_rel" in df.columns and len(ok):
        # per lamp, the median of its sightings' relative range errors: a bias the lamp keeps
        # in every view (its size tolerance, its glare) against the view-to-view spread
        bias = ok.groupby("lamp_id")["range_rel"].transform("median")
        rest = np.abs(ok.range_rel - bias) * ok.distance_m
        print(f"  of which across the ray: median {1e2 * ok.across_m.median():.2f} cm; signed range error: median "
              f"{1e2 * ok.range_rel.median():+.2f} % of the range, |.| median {1e2 * ok.range_rel.abs().median():.2f} %; "
              f"per-lamp median range bias: |.| median {1e2 * bias.abs().median():.2f} % over {ok.lamp_id.nunique()} "
              f"lamps; range error net of the lamp's own bias: median {1e2 * rest.median():.2f} cm")
    if (~df.correct).any():
        print(f"ROC AUC score(correct id) vs score(wrong id): "
              f"{roc_auc(df[df.correct].score.values, df[~df.correct].score.values):.4f}")
    else:
        print("ROC AUC score(correct id) vs score(wrong id): undefined, no wrong identification")
    print(f"iterations of the identified model: median {df.iterations.median():.0f}")
    df = df.assign(dist_bin=pd.cut(df.distance_m, [0, 3, 5, 7.5, 10]),
                   elev_bin=pd.cut(df.elevation_deg, [10, 20, 30, 45, 90]))
    for col in ("dist_bin", "elev_bin"):
        print(df.groupby(col, observed=True).agg(n=("correct", "size"), acc=("correct", "mean"),
                                                 e_t_cm=("e_t", lambda x: 100 * x.median()),
                                                 e_r_deg=("e_r", "median")))


def pipeline_mode(a, survey: dict, sdir: Path) -> None:
    """Accuracy of a ``lampflow run``'s accepted detections (``--reports``), see the module doc."""
    cat, _ = load_catalogue((sdir / survey["catalogue"]).resolve())
    gt = sdir / survey["ground_truth"]
    lamps = pd.read_csv(gt / "lamps.csv").set_index("lamp_id")
    vis = pd.read_csv(gt / "visibility.csv")
    vis = vis[eligible_lamps(vis)].set_index(["frame_id", "lamp_id"])
    cp = np.loadtxt(gt / "camera_poses.tum", ndmin=2)
    info = yaml.safe_load((gt / "synth.yaml").read_text()) if (gt / "synth.yaml").exists() else {}
    plane_scale = {k: float(np.sqrt(v["scale"][0] * v["scale"][1]))
                   for k, v in (info.get("lamps") or {}).items() if "scale" in v}
    det = pd.read_parquet(Path(a.reports) / "detections.parquet")
    det = det[det.accepted & (det.gt_lamp_id != "")]
    recs = []
    for d in det.itertuples(index=False):
        key = (int(d.frame_id), d.gt_lamp_id)
        if key not in vis.index:
            continue
        r, L = vis.loc[key], lamps.loc[d.gt_lamp_id]
        T_pred, T_true = pose_from_row(d._asdict()), truth_T_C_O(L, pose_from_tq(cp[key[0], 1:8]))
        e_t, e_r = pose_error(T_pred, T_true, cat.models[L.model_id])
        size = {"e_t_size": float(np.linalg.norm(T_pred[:3, 3] - T_true[:3, 3] / plane_scale[d.gt_lamp_id]))
                } if d.gt_lamp_id in plane_scale else {}
        range_rel, across_m = range_error(T_pred, T_true)
        recs.append({**size, "range_rel": range_rel, "across_m": across_m, "frame_id": key[0], "lamp_id": d.gt_lamp_id, "true": L.model_id, "pred": d.model_id,
                     "correct": d.model_id == L.model_id, "score": d.score, "iterations": d.iterations,
                     "e_t": e_t, "e_r": e_r, "distance_m": r.distance_m, "elevation_deg": r.elevation_deg})
    df = pd.DataFrame(recs)
    print(f"survey {a.survey}, reports {a.reports}: {det.frame_id.nunique()} frames with accepted detections "
          f"on lamps, {len(df)} of them on eligible sightings; {len(vis)} eligible sightings")
    if len(df):
        print_accuracy(df)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--survey", required=True)
    ap.add_argument("--templates", help="oracle mode: the template DB (see the module doc)")
    ap.add_argument("--reports", help="pipeline mode: a `lampflow run` report directory of --survey")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stride", type=int, default=1, help="use every n-th frame")
    ap.add_argument("--param", action="append", default=[], help="name=value override")
    ap.add_argument("--sigma-t", type=float, default=0.02, help="m per axis, coarse-pose translation noise")
    ap.add_argument("--sigma-r", type=float, default=1.5, help="deg per axis, coarse-pose rotation noise")
    ap.add_argument("--csv", default=None)
    ap.add_argument("--no-poses", action="store_true",
                    help="do not pass the survey's frame poses (no level-mounting prior)")
    a = ap.parse_args()
    sdir = Path(a.survey).parent
    survey = yaml.safe_load(Path(a.survey).read_text())
    if a.reports:
        return pipeline_mode(a, survey, sdir)
    if not a.templates:
        ap.error("--templates (oracle mode) or --reports (pipeline mode) is required")
    cat, _ = load_catalogue((sdir / survey["catalogue"]).resolve())
    if Path(a.templates).is_dir():
        from lampflow.cache import read_zarr
        db = read_zarr(Path(a.templates))
    elif Path(a.templates).exists():
        d, at = pickle.load(open(a.templates, "rb"))
        db = ArrayTree(d, attrs=at)
    else:
        from lampflow.stages.templates import DEFAULT_PARAMS, build_templates
        db = build_templates(cat, params=dict(DEFAULT_PARAMS))["db"]
        pickle.dump((dict(db), db.attrs), open(a.templates, "wb"))
    cam = read_camera_yaml(sdir / survey["camera"]["intrinsics"])
    gt = sdir / survey["ground_truth"]
    lamps = pd.read_csv(gt / "lamps.csv").set_index("lamp_id")
    vis = pd.read_csv(gt / "visibility.csv")
    cp = np.loadtxt(gt / "camera_poses.tum")
    params = stage_params()
    tp = stage_params("tensors")
    frame_poses, T_D_C = {}, None
    if not a.no_poses:
        # the frame poses as the engine hands them to the stage (sensor trajectory
        # interpolated at the frame times, T_W_D) and the extrinsic T_D_C
        from lampflow.frames import open_frame_source
        from lampflow.pipeline import load_pipeline
        from lampflow.poses import interpolate, read_tum
        from lampflow.survey import load_survey
        sv = load_survey(Path(a.survey), load_pipeline(ROOT / "pipeline.yaml"))
        fs = open_frame_source(sv.frames, sv.base, sv.path)
        tq, okp, _ = interpolate(read_tum(sv.poses), fs.times[fs.frame_ids], sv.max_gap_s, sv.on_gap)
        cols = ("tx", "ty", "tz", "qx", "qy", "qz", "qw")
        frame_poses = {int(f): pd.DataFrame([dict(zip(cols, tq[i]))]) for i, f in enumerate(fs.frame_ids) if okp[i]}
        T_D_C = sv.T_D_C
    for kv in a.param:
        k, v = kv.split("=", 1)
        params[k] = type(params[k])(v) if not isinstance(params[k], bool) else v == "true"
    models = list(cat.models)
    rng = np.random.default_rng(a.seed)
    cap = cv2.VideoCapture(str(sdir / survey["frames"]["video"]))
    recs, frame_ms, n_frames = [], [], 0
    fid = -1
    while True:
        ok, img = cap.read()
        fid += 1
        if not ok or (a.frames is not None and fid >= a.frames):
            break
        if fid % max(a.stride, 1):
            continue
        frame = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        v = vis[(vis.frame_id == fid) & eligible_lamps(vis)]   # ≥ 90 % visible, ≤ 10 m, ≥ 10°, lit (gain)
        if not len(v):
            continue
        T_W_C = pose_from_tq(cp[fid, 1:8])
        sel_rows, rois, tensors, truth = [], [], ArrayTree(), {}
        for b, r in enumerate(v.itertuples(index=False)):
            L = lamps.loc[r.lamp_id]
            T = truth_T_C_O(L, T_W_C)
            truth[b] = (r, L.model_id, T)
            Tp = T.copy()
            Tp[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * np.radians(a.sigma_r)).as_matrix() @ T[:3, :3]
            Tp[:3, 3] += rng.normal(size=3) * a.sigma_t
            uv = np.concatenate([cam.project(Tp, np.asarray(db[f"models/{m}/bbox_extent_O"], float))
                                 for m in models])
            box = (int(np.floor(uv[:, 0].min() - 20)), int(np.floor(uv[:, 1].min() - 20)),
                   int(np.ceil(uv[:, 0].max() + 20)), int(np.ceil(uv[:, 1].max() + 20)))
            t0 = time.perf_counter()
            tens = chamfer.build_tensors(frame, box, n_bins=int(tp["n_bins"]), truncate_px=float(tp["truncate_px"]),
                                         penalty_px_per_bin=float(tp["penalty_px_per_bin"]),
                                         dt_mask=tp["dt_mask"], min_segment_px=float(tp["min_segment_px"]))
            tensors[f"roi_{b}/dt3_smooth"] = tens.dt3_smooth
            tensors[f"roi_{b}/segments"] = tens.segments  # the polish's input (stages/refinement.py)
            x0, y0, x1, y1 = tens.box
            rois.append({"roi_id": b, "x0": x0, "y0": y0, "x1": x1, "y1": y1, "blob_ids": json.dumps([b])})
            for k, m in enumerate(models):
                sel_rows.append({"blob_id": b, "model_id": m, "hyp_id": k, "view_id": 0, "cost": 0.1,
                                 "du_px": 0.0, "dv_px": 0.0, **pose_to_row(Tp), "rank": k, "chosen": k == 0})
        t0 = time.perf_counter()
        det = refine_detections(frame, cam, pd.DataFrame(sel_rows), tensors, pd.DataFrame(rois), db, cat,
                                frame_poses=frame_poses.get(fid), extrinsic=T_D_C, params=params)["detections"]
        frame_ms.append(1e3 * (time.perf_counter() - t0))
        n_frames += 1
        for d in det.itertuples(index=False):
            r, m_true, T = truth[d.blob_id]
            e_t, e_r = pose_error(pose_from_row(d._asdict()), T, cat.models[m_true])
            recs.append({"frame_id": fid, "lamp_id": r.lamp_id, "true": m_true, "pred": d.model_id,
                         "score": d.score, "accepted": d.accepted, "iterations": d.iterations,
                         "converged": d.converged, "e_t": e_t, "e_r": e_r,
                         "distance_m": r.distance_m, "elevation_deg": r.elevation_deg,
                         "scores": d.scores, "coverage": d.coverage, "fit": d.fit})
    df = pd.DataFrame(recs)
    if not len(df):
        print("no eligible lamps")
        return
    df["correct"] = df["true"] == df["pred"]
    n_ref = len(df) * len(models)
    print(f"survey {a.survey}: {n_frames} frames with eligible lamps, {len(df)} detections, "
          f"{n_ref} refined (detection × model)")
    print_accuracy(df)
    pos, neg, pos_id, neg_id = [], [], [], []
    for r in df.itertuples(index=False):
        s = json.loads(r.scores)
        fit = json.loads(r.fit)
        pos.append(s[r.true])
        neg.extend(v for m, v in s.items() if m != r.true)
        # a model the stage rejected before scoring ({"rejected": true}) has no "id"
        if "id" in fit.get(r.true, {}):
            pos_id.append(fit[r.true]["id"])
        neg_id.extend(v["id"] for m, v in fit.items() if m != r.true and "id" in v)
    print(f"ROC AUC phi(true model) vs phi(other models) over all refined: {roc_auc(np.array(pos), np.array(neg)):.4f}")
    print(f"ROC AUC id_score(true model) vs id_score(other models): {roc_auc(np.array(pos_id), np.array(neg_id)):.4f}")
    print(f"ROC AUC coverage(correct id) vs coverage(wrong id): "
          f"{roc_auc(df[df.correct].coverage.values, df[~df.correct].coverage.values):.4f}")
    for name, fn in (("phi", lambda v: v["phi"]), ("f", lambda v: v["f"]), ("phi_f", lambda v: v["phi"] * v["f"]),
                     ("phi_r", lambda v: v["phi"] * v["r"])):
        acc = np.mean([max((m for m in f if "id" in f[m]), key=lambda m: fn(f[m])) == t for f, t in
                       zip((json.loads(x) for x in df.fit), df.true)])
        print(f"  identification by {name:6s}: {acc:.4f}")
    thr = params["score_threshold"]
    print(f"accepted at threshold {thr}: {df.accepted.mean():.3f}; accuracy among accepted {df[df.accepted].correct.mean():.4f}")
    for t in (0.5, 0.6, 0.7, 0.8):
        acc = df[df.score >= t]
        print(f"  threshold {t}: keeps {len(acc) / len(df):.3f}, accuracy {acc.correct.mean() if len(acc) else float('nan'):.4f}")
    its = [v["it"] for x in df.fit for v in json.loads(x).values()]
    print(f"iterations per refined model: median {np.median(its):.0f}, identified model converged {df.converged.mean():.3f}")
    print(f"ms per frame (refinement stage only): median {np.median(frame_ms):.1f}; "
          f"ms per refined candidate: {np.sum(frame_ms) / n_ref:.1f}; load {os.getloadavg()[0]:.1f}")
    if a.csv:
        df.to_csv(a.csv, index=False)


if __name__ == "__main__":
    main()
