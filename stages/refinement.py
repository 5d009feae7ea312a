"""Stage ``refinement`` (per frame): D²CO pose refinement, scoring and lamp identification (paper §3.4).

For every blob of the frame's ``selection`` table, the FDCM-chosen model (rank 0) — and
every runner-up model whose FDCM cost is within ``runner_up_margin`` of the chosen one's,
where FDCM's choice is not clear-cut — is refined from its coarse pose by D²CO on the
blob's ROI tensor (``lampflow.d2co.refine_pose``), then scored (``lampflow.d2co.score_pose``)
with the points of the template view nearest the refined pose. The blob's lamp model is
the refined model with the highest score; the detection is accepted when that score is at
least ``score_threshold``.

Output ``detections`` (parquet), one row per blob that had at least one selected model
(docs/CONTRACTS.md §4):

==================  ==========================================================================
``det_id``          0-based index of the detection in the frame
``blob_id``         the candidate blob
``model_id``        identified model (highest score)
``tx..qw``          refined ``T_C_O`` (camera ← lamp), m and scalar-last quaternion
``score``           D²CO score φ ∈ [0, 1] of that model's refined pose
``iterations``      optimizer iterations spent on that model
``converged``       the optimizer stopped on a tolerance with a stable template view
``accepted``        ``score >= score_threshold``
``reason``          "" when accepted, else ``score_below_threshold`` / ``no_tensor``
``scores``          JSON ``{model_id: score}`` of every model refined for the blob
``distance_m``      ‖t‖ of the refined pose, m
``elevation_deg``   angle between the line of sight (lamp → camera) and the lamp's emitter
                    plane (O's xy plane), degrees; 90 = seen straight from below
``fdcm_model_id``   (extra) the model FDCM chose (rank 0), to show what refinement changed
==================  ==========================================================================

Score rules (gradient threshold, off-image points): see ``lampflow.d2co``.
"""
from __future__ import annotations

import json

import numpy as np
import pandas as pd

from lampflow.artifacts import ArrayTree
from lampflow.camera import Camera
from lampflow.d2co import DistanceTensor, ImageGradient, refine_pose, score_pose
from lampflow.templatedb import nearest_views, view_slice
from lampflow.transforms import POSE_COLUMNS, pose_from_row, pose_to_row

DETECTION_COLUMNS = (["det_id", "blob_id", "model_id", *POSE_COLUMNS, "score", "iterations",
                      "converged", "accepted", "reason", "scores", "distance_m",
                      "elevation_deg", "fdcm_model_id"])


def empty_detections() -> pd.DataFrame:
    """A detections table with no rows and the contract's column types."""
    df = pd.DataFrame({c: pd.Series(dtype="float64") for c in DETECTION_COLUMNS})
    for c in ("det_id", "blob_id", "iterations"):
        df[c] = df[c].astype("int64")
    for c in ("converged", "accepted"):
        df[c] = df[c].astype(bool)
    for c in ("model_id", "reason", "scores", "fdcm_model_id"):
        df[c] = df[c].astype(object)
    return df


class TemplateViews:
    """A :data:`lampflow.d2co.PointSource` over one model's template views.

    Calling it with a pose ``T_C_O`` returns ``(view_id, points, point_dirs)`` of the view
    whose direction (object → camera, frame O) is nearest the pose's line of sight
    (``lampflow.templatedb.nearest_views``): visibility depends on where the camera is
    relative to the lamp, not on the in-plane roll.
    """

    def __init__(self, db: ArrayTree, model_id: str):
        sub = db.subtree(f"models/{model_id}")
        self.model = {k: np.asarray(sub[k]) for k in ("view_dir_O", "pt_offsets", "points",
                                                        "point_dirs")}

    def __call__(self, T_C_O: np.ndarray):
        v = int(nearest_views(self.model, T_C_O, k=1)[0][0])
        pts, dirs = view_slice(self.model, v, "points")
        return v, np.asarray(pts, float), np.asarray(dirs, float)


def elevation_deg(T_C_O: np.ndarray) -> float:
    """Angle (deg) between the lamp → camera line of sight and the lamp's emitter plane."""
    cam_O = -T_C_O[:3, :3].T @ T_C_O[:3, 3]
    return float(np.degrees(np.arcsin(min(1.0, abs(cam_O[2]) / max(np.linalg.norm(cam_O), 1e-12)))))


def _roi_tensor(blob_id: int, rois: pd.DataFrame, tensors: ArrayTree, key: str):
    """The DT3 of the ROI holding ``blob_id`` (``None`` if there is none)."""
    for r in rois.itertuples(index=False):
        ids = json.loads(r.blob_ids) if isinstance(r.blob_ids, str) else list(r.blob_ids)
        if int(blob_id) in [int(i) for i in ids]:
            name = f"roi_{int(r.roi_id)}/{key}"
            if name not in tensors:
                name = f"roi_{int(r.roi_id)}/dt3"
            if name not in tensors:
                return None
            return DistanceTensor(np.asarray(tensors[name]), x0=float(r.x0), y0=float(r.y0))
    return None


def refine_detections(frame: np.ndarray, camera: Camera, selection: pd.DataFrame,
                      tensors: ArrayTree, rois: pd.DataFrame, templates: ArrayTree,
                      catalogue=None, *, params: dict) -> dict:
    """Refine, score and identify every selected blob of one frame (paper §3.4).

    Parameters
    ----------
    frame : (H, W) uint8 greyscale frame.
    camera : frame intrinsics.
    selection : this frame's ``selection`` table (CONTRACTS §4).
    tensors, rois : this frame's ``tensors`` stage outputs.
    templates : the template DB.
    catalogue : the lamp catalogue (only model ids are needed; the templates carry geometry).
    params : ``max_iterations``, ``huber_delta`` (px), ``loss`` (huber | cauchy | soft_l1 …), ``score_threshold``,
        ``grad_threshold`` (normalised gradient magnitude, intensity/px in [0, 1] units),
        ``offimage_score``, ``runner_up_margin`` (FDCM cost units, [0, 1]),
        ``reselect_every`` (iterations), ``max_points``, ``min_depth_m``, ``tensor``
        (which ROI array: ``dt3_smooth`` or ``dt3``).

    Returns
    -------
    ``{"detections": DataFrame}``
    """
    if selection is None or len(selection) == 0:
        return {"detections": empty_detections()}
    sel = selection[selection["model_id"].astype(str) != ""].copy()
    sel = sel[np.isfinite(sel["cost"].to_numpy(float))]
    if len(sel) == 0:
        return {"detections": empty_detections()}
    gradient = ImageGradient.from_image(frame)
    views: dict[str, TemplateViews] = {}
    opt = dict(max_iterations=int(params["max_iterations"]),
               huber_delta=float(params["huber_delta"]),
               loss=str(params.get("loss", "huber")),
               reselect_every=int(params["reselect_every"]),
               max_points=int(params["max_points"]),
               min_depth_m=float(params["min_depth_m"]))
    score_opt = dict(grad_threshold=float(params["grad_threshold"]),
                     offimage_score=float(params["offimage_score"]))
    rows = []
    for blob_id, group in sel.groupby("blob_id", sort=True):
        group = group.sort_values(["rank", "model_id"], kind="stable")
        chosen = group.iloc[0]
        margin = float(params["runner_up_margin"])
        todo = group[group["cost"].to_numpy(float) <= float(chosen["cost"]) + margin]
        tensor = _roi_tensor(int(blob_id), rois, tensors, str(params["tensor"]))
        base = {"blob_id": int(blob_id), "fdcm_model_id": str(chosen["model_id"])}
        if tensor is None:
            T = pose_from_row(chosen)
            rows.append({**base, "model_id": str(chosen["model_id"]), **pose_to_row(T),
                         "score": 0.0, "iterations": 0, "converged": False, "accepted": False,
                         "reason": "no_tensor", "scores": json.dumps({}),
                         "distance_m": float(np.linalg.norm(T[:3, 3])),
                         "elevation_deg": elevation_deg(T)})
            continue
        results = {}
        for r in todo.itertuples(index=False):
            m = str(r.model_id)
            if m not in views:
                views[m] = TemplateViews(templates, m)
            res = refine_pose(tensor, camera, pose_from_row(r._asdict()), views[m], **opt)
            _, pts, dirs = views[m](res.T_C_O)
            s = score_pose(gradient, camera, res.T_C_O, pts, dirs, **score_opt)
            results[m] = (s, res)
        # Highest score wins; ties (rare) go to the better FDCM rank (dict keeps rank order).
        best = max(results, key=lambda m: results[m][0])
        s, res = results[best]
        accepted = s >= float(params["score_threshold"])
        rows.append({**base, "model_id": best, **pose_to_row(res.T_C_O), "score": float(s),
                     "iterations": int(res.iterations), "converged": bool(res.converged),
                     "accepted": bool(accepted),
                     "reason": "" if accepted else "score_below_threshold",
                     "scores": json.dumps({m: round(float(v[0]), 6) for m, v in results.items()}),
                     "distance_m": float(np.linalg.norm(res.T_C_O[:3, 3])),
                     "elevation_deg": elevation_deg(res.T_C_O)})
    df = pd.DataFrame(rows)
    df.insert(0, "det_id", np.arange(len(df), dtype=np.int64))
    df = df[DETECTION_COLUMNS]
    return {"detections": df.reset_index(drop=True)}
