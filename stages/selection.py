"""Stage ``selection``: FDCM pose and model selection on the ROI tensors (paper §3.3).

For every kept hypothesis of a blob (one per model and corner ordering, PnP pose
``T_C_O``), candidate template poses are evaluated with the Fast Directional Chamfer
Matching cost (Liu et al.) read from the ROI's IDT3_V (:mod:`lampflow.chamfer`):

* the PnP pose itself, with the visible edges of the nearest template view
  (``pose_source = "pnp"``), and
* for each of the ``view_neighbours`` template viewpoints nearest to the line of
  sight (:func:`lampflow.templatedb.nearest_views`), the pose whose line of sight is
  that viewpoint — the PnP rotation turned by the smallest rotation taking the PnP
  viewing direction onto the view's, translation kept — with that view's visible
  edges (``pose_source = "view"``);
* each at depths ``t·(1 + depth_search_frac·k/depth_search_steps)``,
  k = −steps…steps (the paper selects templates "close in position": the PnP
  distance from a fitted emitter polygon is its least certain coordinate — an
  inner/outer polygon fit a few px off changes it by several %),
* each projected template is shifted over image translations (du, dv) on a
  ``search_step_px`` grid within ``search_radius_px`` (Liu's translation search).

Cost of a template = Σ over its projected segments of the IDT3 segment cost (two
lookups each: O(segments), :func:`lampflow.chamfer.segment_costs`) / (template
length · ``truncate_px``) ∈ [0, 1]; portions outside the ROI cost the maximum. All
shifts of a template are evaluated in one vectorized call (Liu's early termination is
unnecessary at these sizes and not used). The best (lowest-cost) hypothesis per
model is kept; the model with the lowest cost is the blob's choice (paper: "keep
the one with the lowest distance").

Output ``selection`` (parquet), one row per (blob, model) with a kept hypothesis:

============== ====== ===================================================================
blob_id        int    candidate blob
model_id       str    catalogue model
hyp_id         int    the model's best hypothesis (candidates.hyp_id)
view_id        int    template view whose visible edges gave the best cost
pose_source    str    "pnp" or "view" (see above) — extra column
depth_scale    float  factor applied to the PnP translation (see above) — extra column
cost           float  FDCM cost ∈ [0, 1] (NaN when every hypothesis was dropped)
du_px, dv_px   float  best image translation of the projected template, px
tx … qw        float  coarse ``T_C_O``: the evaluated pose moved laterally so that its
                      projection shifts by (du, dv) (t += (du·tz/fx, dv·tz/fy, 0))
n_evaluated    int    templates × shifts evaluated for this model — extra column
rank           int    0 = the blob's chosen model, by increasing cost
chosen         bool   rank == 0 and finite cost
reason         str    "" or why the model could not be evaluated (the tensors stage's
                      drop reason, or ``no_roi``) — extra column
============== ====== ===================================================================
"""
from __future__ import annotations

import json
from typing import Any

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from lampflow import chamfer
from lampflow.artifacts import ArrayTree
from lampflow.templatedb import camera_dir_O, nearest_views, view_slice
from lampflow.transforms import POSE_COLUMNS, pose_from_row, pose_to_row

from .tensors import kept_hypotheses, project_template, roi_tensors

DEFAULT_PARAMS: dict[str, Any] = {
    "view_neighbours": 4,
    "search_radius_px": 6,
    "search_step_px": 2,
    "depth_search_frac": 0.1,
    "depth_search_steps": 2,
}

COLUMNS = (["blob_id", "model_id", "hyp_id", "view_id", "pose_source", "depth_scale", "cost",
            "du_px", "dv_px"]
           + list(POSE_COLUMNS) + ["n_evaluated", "rank", "chosen", "reason"])


def translation_grid(radius_px: float, step_px: float) -> np.ndarray:
    """(K, 2) image shifts (du, dv) px on a square grid of ``step_px`` within ±``radius_px``, (0,0) first."""
    r = int(np.floor(radius_px / step_px)) if step_px > 0 else 0
    g = np.arange(-r, r + 1) * float(step_px)
    du, dv = np.meshgrid(g, g)
    shifts = np.c_[du.ravel(), dv.ravel()]
    order = np.argsort(np.hypot(shifts[:, 0], shifts[:, 1]), kind="stable")
    return shifts[order]


def depth_grid(frac: float, steps: int) -> np.ndarray:
    """Factors 1 + frac·k/steps, k = −steps…steps, on the PnP translation (1 first)."""
    if steps <= 0 or frac <= 0:
        return np.array([1.0])
    k = np.arange(-steps, steps + 1)
    f = 1.0 + frac * k / steps
    return f[np.argsort(np.abs(k), kind="stable")]


def turn_to_view(T_C_O: np.ndarray, view_dir_O: np.ndarray) -> np.ndarray:
    """``T_C_O`` rotated (about the object origin, in O) so that its line of sight is ``view_dir_O``.

    R' = R·Q with Q the smallest rotation taking ``view_dir_O`` onto the current
    viewing direction c (object → camera, O): then −R'ᵀt/|t| = Qᵀc = view_dir_O.
    The translation (where the object is in the image) is kept.
    """
    c = camera_dir_O(T_C_O)
    d = np.asarray(view_dir_O, float)
    d = d / np.linalg.norm(d)
    axis = np.cross(d, c)
    s, cos = np.linalg.norm(axis), float(np.clip(d @ c, -1, 1))
    if s < 1e-12:
        Q = np.eye(3)
    else:
        Q = Rotation.from_rotvec(axis / s * np.arctan2(s, cos)).as_matrix()
    T = np.array(T_C_O, float, copy=True)
    T[:3, :3] = T_C_O[:3, :3] @ Q
    return T


def shifted_pose(T_C_O: np.ndarray, du: float, dv: float, camera) -> np.ndarray:
    """The pose moved parallel to the image plane so that its origin's image moves by (du, dv) px."""
    T = np.array(T_C_O, float, copy=True)
    T[0, 3] += du * T[2, 3] / camera.fx
    T[1, 3] += dv * T[2, 3] / camera.fy
    return T


def template_costs(tensors: chamfer.DistanceTensors, segs_px: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """FDCM cost ∈ [0, 1] of a projected template (S, 4) px at each image shift (K, 2) px."""
    K, S = len(shifts), len(segs_px)
    if S == 0:
        return np.full(K, np.nan)
    all_segs = (segs_px[None, :, :] + np.tile(shifts, (1, 2))[:, None, :]).reshape(-1, 4)
    bins = chamfer.direction_bin(np.arctan2(segs_px[:, 3] - segs_px[:, 1], segs_px[:, 2] - segs_px[:, 0]),
                                 tensors.n_bins)  # a shift keeps every direction
    costs, lengths = chamfer.segment_costs(tensors, all_segs, np.tile(bins, K))
    costs, lengths = costs.reshape(K, S).sum(axis=1), lengths.reshape(K, S).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(lengths > 0, costs / (lengths * tensors.truncate_px), np.nan)


def evaluate_hypothesis(camera, T_C_O: np.ndarray, db_model: ArrayTree, tensors: chamfer.DistanceTensors,
                        view_neighbours: int, shifts: np.ndarray,
                        depth_scales=(1.0,)) -> dict[str, Any] | None:
    """Best (cost, view, pose source, depth scale, shift, pose) of one hypothesis.

    Searched: ``depth_scales`` (factors on the PnP translation) × the ``view_neighbours``
    nearest views × (PnP rotation | rotation turned onto the view) × image ``shifts``.
    """
    views, _ = nearest_views(db_model, T_C_O, k=max(int(view_neighbours), 1))
    dirs = np.asarray(db_model["view_dir_O"], float)
    trials = []
    for f in depth_scales:
        Tf = np.array(T_C_O, float, copy=True)
        Tf[:3, 3] *= float(f)  # along the viewing ray: same image centre, other scale
        for v in views:
            trials.append(("pnp", int(v), float(f), Tf))
            trials.append(("view", int(v), float(f), turn_to_view(Tf, dirs[v])))
    best, n_eval = None, 0
    for source, v, f, T in trials:
        segs = project_template(camera, T, view_slice(db_model, v, "segments"))
        segs = segs[np.isfinite(segs).all(axis=1)]
        c = template_costs(tensors, segs, shifts)
        n_eval += len(shifts)
        if not np.isfinite(c).any():
            continue
        k = int(np.nanargmin(c))
        if best is None or c[k] < best["cost"]:
            best = {"cost": float(c[k]), "view_id": v, "pose_source": source, "depth_scale": f,
                    "du_px": float(shifts[k, 0]), "dv_px": float(shifts[k, 1]),
                    "T": shifted_pose(T, shifts[k, 0], shifts[k, 1], camera)}
    if best is not None:
        best["n_evaluated"] = n_eval
    return best


def select_models(camera, candidates: pd.DataFrame, templates: ArrayTree, rois: pd.DataFrame,
                  tensors: ArrayTree, params: dict) -> dict[str, pd.DataFrame]:
    """Per-frame stage: FDCM model and coarse pose selection per blob (paper §3.3).

    Parameters
    ----------
    camera : :class:`lampflow.camera.Camera` of the frame.
    candidates : this frame's ``candidates`` table.
    templates : the template DB (``templates.db``).
    rois, tensors : this frame's outputs of the ``tensors`` stage.
    params : ``view_neighbours`` (views), ``search_radius_px`` (px), ``search_step_px`` (px),
        ``depth_search_frac`` (fraction of the PnP distance), ``depth_search_steps``.

    Returns
    -------
    ``{"selection": DataFrame}`` with the columns of the module docstring.
    """
    p = {**DEFAULT_PARAMS, **(params or {})}
    shifts = translation_grid(float(p["search_radius_px"]), float(p["search_step_px"]))
    depth_scales = depth_grid(float(p["depth_search_frac"]), int(p["depth_search_steps"]))
    dropped = {int(k): v for k, v in tensors.attrs.get("", {}).get("dropped", {}).items()}
    hyp_roi = {}
    for r in rois.itertuples(index=False):
        for h in json.loads(r.hyp_ids):
            hyp_roi[int(h)] = int(r.roi_id)
    cache: dict[int, chamfer.DistanceTensors] = {}
    best: dict[tuple[int, str], dict] = {}
    for row in kept_hypotheses(candidates).itertuples(index=False):
        key, hyp = (int(row.blob_id), str(row.model_id)), int(row.hyp_id)
        entry = best.setdefault(key, {"cost": np.nan, "hyp_id": hyp, "reason": "", "n_evaluated": 0})
        if hyp not in hyp_roi:
            if not np.isfinite(entry["cost"]):
                entry["reason"] = dropped.get(hyp, "no_roi")
            continue
        rid = hyp_roi[hyp]
        if rid not in cache:
            cache[rid] = roi_tensors(tensors, rid)
        res = evaluate_hypothesis(camera, pose_from_row(row._asdict()), templates.subtree(f"models/{row.model_id}"),
                                  cache[rid], int(p["view_neighbours"]), shifts, depth_scales)
        if res is None:
            if not np.isfinite(entry["cost"]):
                entry["reason"] = "empty_template"
            continue
        n_prev = entry["n_evaluated"]
        if not np.isfinite(entry["cost"]) or res["cost"] < entry["cost"]:
            entry.clear()
            entry.update(res, hyp_id=hyp, reason="")
        entry["n_evaluated"] = n_prev + res["n_evaluated"]
    rows = []
    nan_pose = {c: float("nan") for c in POSE_COLUMNS}
    for (blob, model), e in best.items():
        rows.append({"blob_id": blob, "model_id": model, "hyp_id": e["hyp_id"],
                     "view_id": e.get("view_id", -1), "pose_source": e.get("pose_source", ""),
                     "depth_scale": e.get("depth_scale", np.nan),
                     "cost": e["cost"], "du_px": e.get("du_px", np.nan), "dv_px": e.get("dv_px", np.nan),
                     **(pose_to_row(e["T"]) if "T" in e else nan_pose),
                     "n_evaluated": e["n_evaluated"], "reason": e["reason"]})
    df = pd.DataFrame(rows, columns=[c for c in COLUMNS if c not in ("rank", "chosen")])
    if len(df):
        df["_c"] = df["cost"].fillna(np.inf)
        df = df.sort_values(["blob_id", "_c", "model_id"], kind="stable").drop(columns="_c")
        df["rank"] = df.groupby("blob_id").cumcount()
        df["chosen"] = (df["rank"] == 0) & np.isfinite(df["cost"])
    else:
        df["rank"], df["chosen"] = pd.Series(dtype="int64"), pd.Series(dtype="bool")
    df = df[COLUMNS].reset_index(drop=True)
    ints = ["blob_id", "hyp_id", "view_id", "n_evaluated", "rank"]
    floats = ["cost", "depth_scale", "du_px", "dv_px"] + list(POSE_COLUMNS)
    return {"selection": df.astype({**{c: "int64" for c in ints}, **{c: "float64" for c in floats},
                                    "model_id": "str", "pose_source": "str", "reason": "str",
                                    "chosen": "bool"})}
