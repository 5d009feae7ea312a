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

Usage::

    python benchmarks/refinement.py --survey DIR/survey.yaml --templates db.pkl [--frames 24]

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
from lampflow.evaluation import eligible_lamps  # noqa: E402
from lampflow.stages.refinement import refine_detections  # noqa: E402
from lampflow.transforms import invert, pose_from_row, pose_from_tq, pose_to_row, rotation_angle_deg  # noqa: E402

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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--survey", required=True)
    ap.add_argument("--templates", required=True)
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
            T = invert(T_W_C) @ pose_from_tq([L.x, L.y, L.z, L.qx, L.qy, L.qz, L.qw])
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
            Tr = pose_from_row(d._asdict())
            e_t = float(np.linalg.norm(Tr[:3, 3] - T[:3, 3]))
            e_r = min(rotation_angle_deg(Tr[:3, :3], T[:3, :3] @ S) for S in (np.eye(3), np.diag([-1.0, -1, 1])))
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
    # AUC: the identified model's score, correct vs wrong; and true-model vs wrong-model scores
    print(f"ROC AUC score(correct id) vs score(wrong id): {roc_auc(df[df.correct].score.values, df[~df.correct].score.values):.4f}")
    pos, neg, pos_id, neg_id = [], [], [], []
    for r in df.itertuples(index=False):
        s = json.loads(r.scores)
        fit = json.loads(r.fit)
        pos.append(s[r.true])
        neg.extend(v for m, v in s.items() if m != r.true)
        pos_id.append(fit[r.true]["id"])
        neg_id.extend(v["id"] for m, v in fit.items() if m != r.true)
    print(f"ROC AUC phi(true model) vs phi(other models) over all refined: {roc_auc(np.array(pos), np.array(neg)):.4f}")
    print(f"ROC AUC id_score(true model) vs id_score(other models): {roc_auc(np.array(pos_id), np.array(neg_id)):.4f}")
    print(f"ROC AUC coverage(correct id) vs coverage(wrong id): "
          f"{roc_auc(df[df.correct].coverage.values, df[~df.correct].coverage.values):.4f}")
    for name, fn in (("phi", lambda v: v["phi"]), ("f", lambda v: v["f"]), ("phi_f", lambda v: v["phi"] * v["f"]),
                     ("phi_r", lambda v: v["phi"] * v["r"])):
        acc = np.mean([max(f, key=lambda m: fn(f[m])) == t for f, t in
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
    df["dist_bin"] = pd.cut(df.distance_m, [0, 3, 5, 7.5, 10])
    df["elev_bin"] = pd.cut(df.elevation_deg, [10, 20, 30, 45, 90])
    print(df.groupby("dist_bin", observed=True).agg(n=("correct", "size"), acc=("correct", "mean"),
                                                    e_t_cm=("e_t", lambda x: 100 * x.median()),
                                                    e_r_deg=("e_r", "median")))
    print(df.groupby("elev_bin", observed=True).agg(n=("correct", "size"), acc=("correct", "mean"),
                                                    e_t_cm=("e_t", lambda x: 100 * x.median()),
                                                    e_r_deg=("e_r", "median")))


if __name__ == "__main__":
    main()
