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
unnecessary at these sizes and not used). This is ``fdcm_cost``.

Two-way cost (``backward_weight`` w > 0): FDCM's cost goes from the template to the
image only, so a template whose edges are (nearly) a subset of another model's image
scores as well as the right one — on the demo survey model_1's template matched
model_4 lamps better than model_4's own, also at the ground-truth pose (0.23 vs 0.27,
0.16 vs 0.23 …): model_4's louvres, tall frame and rods show no contrast in the
frames. At each hypothesis' best FDCM pose the image → template cost is computed
too (:func:`backward_cost`: the ROI's LSD segments near the projected template,
looked up in the template's own DT3_V/IDT3_V), and ``cost = (1 − w)·fdcm_cost +
w·backward_cost``. Measured on the 150 demo frames (cached candidates; blobs on a
true lamp whose model had a kept hypothesis, n = 271): chosen = true model 82 % with
w = 0 (the paper's FDCM), 86 % with w = 0.5, 84 % with w = 0.75; model_1/model_4
contests 50 → 58 of 92 (w = 0.5). Re-ranking more than the best trial pose
(``backward_candidates``) and leaving out template edges inside the saturated
emitter (``emitter_interior_px``) measured worse and are off by default.

The best (lowest-cost) hypothesis per model is kept; the model with the lowest
cost is the blob's choice (paper: "keep the one with the lowest distance").

Output ``selection`` (parquet), one row per (blob, model) with a kept hypothesis:

============== ====== ===================================================================
blob_id        int    candidate blob
model_id       str    catalogue model
hyp_id         int    the model's best hypothesis (candidates.hyp_id)
view_id        int    template view whose visible edges gave the best cost
pose_source    str    "pnp" or "view" (see above) — extra column
depth_scale    float  factor applied to the PnP translation (see above) — extra column
cost           float  selection cost ∈ [0, 1]: the two-way cost above (= fdcm_cost when
                      backward_weight = 0); NaN when every hypothesis was dropped
fdcm_cost      float  FDCM template → image cost ∈ [0, 1] at the pose — extra column
backward_cost  float  image → template cost ∈ [0, 1] at the pose (NaN when w = 0) — extra column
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
import shapely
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
    "emitter_interior_px": -1.0,
    "backward_weight": 0.5,
    "backward_region_px": 3.0,
    "backward_candidates": 1,
}

COLUMNS = (["blob_id", "model_id", "hyp_id", "view_id", "pose_source", "depth_scale", "cost",
            "fdcm_cost", "backward_cost", "du_px", "dv_px"]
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


def emitter_interior(camera, T_C_O: np.ndarray, emitter_O: np.ndarray, segs_px: np.ndarray,
                     margin_px: float) -> np.ndarray:
    """(S,) bool: projected template segments lying inside the projected emitter, ``margin_px`` from its border.

    The candidate blob is the saturated emitter: no image edge can be found inside it,
    so template edges seen through or on it (louvres, lamp tubes, the reflector's
    folds) are unobservable. A segment counts as inside when its midpoint is at
    least ``margin_px`` inside every side of the (convex) projected emitter polygon
    and its end points are at most ``margin_px`` outside (louvre blades span the
    whole opening); the emitter's own outline stays (its midpoints lie on the border).
    """
    poly = camera.project(T_C_O, np.asarray(emitter_O, float).reshape(-1, 3))
    if len(poly) < 3 or len(segs_px) == 0 or not np.isfinite(poly).all():
        return np.zeros(len(segs_px), bool)
    a, b = poly, np.roll(poly, -1, axis=0)
    e = b - a
    area2 = float(np.sum(a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1]))  # > 0: counter-clockwise (x right, y down)
    n = np.c_[-e[:, 1], e[:, 0]] * (1.0 if area2 > 0 else -1.0)   # inward normals
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    pts = np.stack([segs_px[:, :2], segs_px[:, 2:], 0.5 * (segs_px[:, :2] + segs_px[:, 2:])], axis=1)  # (S,3,2)
    d = np.einsum("spk,ek->spe", pts, n) - np.sum(a * n, axis=1)   # signed distance inside each side
    return (d[:, 2] >= margin_px).all(axis=1) & (d[:, :2] >= -margin_px).all(axis=(1, 2))


def backward_cost(tensors: chamfer.DistanceTensors, segs_px: np.ndarray, region_px: float,
                  dt_mask="precise") -> float:
    """Image → template directional chamfer cost ∈ [0, 1] of a projected template (S, 4) px.

    The ROI's LSD segments whose midpoint lies within ``region_px`` of the convex hull
    of the projected template are looked up in the template's own DT3_V / IDT3_V
    (:func:`lampflow.chamfer.segment_tensors`, same bins, truncation and penalty as
    the ROI's): Σ costs / (Σ lengths · truncate_px). It charges image edges the
    template does not explain — FDCM's template → image cost alone cannot tell a
    template from a sub-template (model_1's edges are nearly a subset of model_4's
    image, so model_1 scores at least as well on a model_4 lamp). 0 when no image
    segment lies in the region.
    """
    img = np.asarray(tensors.segments, np.float64).reshape(-1, 4)
    segs_px = np.asarray(segs_px, np.float64).reshape(-1, 4)
    if len(img) == 0 or len(segs_px) == 0:
        return 0.0
    hull = shapely.MultiPoint(segs_px.reshape(-1, 2)).convex_hull.buffer(float(region_px))
    mid = 0.5 * (img[:, :2] + img[:, 2:])
    near = shapely.contains_xy(hull, mid[:, 0], mid[:, 1])
    if not near.any():
        return 0.0
    img = img[near]
    r = int(np.ceil(tensors.truncate_px)) + 2  # DT exact on the image segments: box grown by the reach
    lo = np.floor(np.minimum(img[:, :2], img[:, 2:]).min(axis=0)).astype(int) - r
    hi = np.ceil(np.maximum(img[:, :2], img[:, 2:]).max(axis=0)).astype(int) + r + 1
    T = chamfer.segment_tensors(segs_px, (lo[0], lo[1], hi[0], hi[1]), n_bins=tensors.n_bins,
                                truncate_px=tensors.truncate_px,
                                penalty_px_per_bin=tensors.penalty_px_per_bin, dt_mask=dt_mask)
    costs, lengths = chamfer.segment_costs(T, img)
    return chamfer.template_cost(costs, lengths, tensors.truncate_px)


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
                        depth_scales=(1.0,), emitter_interior_px: float = -1.0) -> dict[str, Any] | None:
    """Best (cost, view, pose source, depth scale, shift, pose) of one hypothesis.

    Searched: ``depth_scales`` (factors on the PnP translation) × the ``view_neighbours``
    nearest views × (PnP rotation | rotation turned onto the view) × image ``shifts``.
    ``emitter_interior_px`` ≥ 0: template segments inside the projected emitter by
    this margin are not scored (:func:`emitter_interior`); < 0: every segment is.
    """
    emitter = np.asarray(db_model["emitter_corners"], float) if emitter_interior_px >= 0 else None
    views, _ = nearest_views(db_model, T_C_O, k=max(int(view_neighbours), 1))
    dirs = np.asarray(db_model["view_dir_O"], float)
    trials = []
    for f in depth_scales:
        Tf = np.array(T_C_O, float, copy=True)
        Tf[:3, 3] *= float(f)  # along the viewing ray: same image centre, other scale
        for v in views:
            trials.append(("pnp", int(v), float(f), Tf))
            trials.append(("view", int(v), float(f), turn_to_view(Tf, dirs[v])))
    found, n_eval = [], 0
    for source, v, f, T in trials:
        segs = project_template(camera, T, view_slice(db_model, v, "segments"))
        segs = segs[np.isfinite(segs).all(axis=1)]
        if emitter is not None:
            segs = segs[~emitter_interior(camera, T, emitter, segs, emitter_interior_px)]
        c = template_costs(tensors, segs, shifts)
        n_eval += len(shifts)
        if not np.isfinite(c).any():
            continue
        k = int(np.nanargmin(c))
        found.append({"cost": float(c[k]), "view_id": v, "pose_source": source, "depth_scale": f,
                      "du_px": float(shifts[k, 0]), "dv_px": float(shifts[k, 1]),
                      "T": shifted_pose(T, shifts[k, 0], shifts[k, 1], camera)})
    if not found:
        return None
    found.sort(key=lambda r: r["cost"])  # stable: ties keep the trial order
    best = dict(found[0], n_evaluated=n_eval, alternatives=found)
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
        ``depth_search_frac`` (fraction of the PnP distance), ``depth_search_steps``,
        ``backward_weight`` (w ∈ [0, 1], 0 = FDCM only), ``backward_region_px`` (px around the
        template's hull whose image segments count), ``backward_candidates`` (best trial
        poses re-ranked by the two-way cost), ``emitter_interior_px`` (px; < 0 = off).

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
    w_back, emitter_px = float(p["backward_weight"]), float(p["emitter_interior_px"])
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
                                  cache[rid], int(p["view_neighbours"]), shifts, depth_scales,
                                  float(p["emitter_interior_px"]))
        if res is None:
            if not np.isfinite(entry["cost"]):
                entry["reason"] = "empty_template"
            continue
        alternatives = res.pop("alternatives")
        res["fdcm_cost"] = res["cost"]
        res["backward_cost"] = np.nan
        if w_back > 0:  # re-rank the best poses of the best trials by the two-way cost
            db_model = templates.subtree(f"models/{row.model_id}")
            scored = []
            for alt in alternatives[:max(int(p["backward_candidates"]), 1)]:
                segs = project_template(camera, alt["T"], view_slice(db_model, alt["view_id"], "segments"))
                segs = segs[np.isfinite(segs).all(axis=1)]
                if emitter_px >= 0:
                    segs = segs[~emitter_interior(camera, alt["T"], db_model["emitter_corners"], segs, emitter_px)]
                back = backward_cost(cache[rid], segs, float(p["backward_region_px"]),
                                     tensors.attrs.get("", {}).get("dt_mask", "precise"))
                scored.append(dict(alt, fdcm_cost=alt["cost"], backward_cost=back,
                                   cost=(1.0 - w_back) * alt["cost"] + w_back * back))
            res.update(min(scored, key=lambda r: r["cost"]))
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
                     "cost": e["cost"], "fdcm_cost": e.get("fdcm_cost", np.nan),
                     "backward_cost": e.get("backward_cost", np.nan),
                     "du_px": e.get("du_px", np.nan), "dv_px": e.get("dv_px", np.nan),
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
    floats = ["cost", "fdcm_cost", "backward_cost", "depth_scale", "du_px", "dv_px"] + list(POSE_COLUMNS)
    return {"selection": df.astype({**{c: "int64" for c in ints}, **{c: "float64" for c in floats},
                                    "model_id": "str", "pose_source": "str", "reason": "str",
                                    "chosen": "bool"})}
