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
trials of a hypothesis (depths × views × pose sources) are projected together and all
trials × shifts are costed in one numba call (:func:`lampflow.chamfer.shift_costs`;
Liu's early termination is not used: an exact version of it measured 5 % faster on
the demo frames, not worth a second kernel). This is ``fdcm_cost``.

Two-way cost (``backward_weight`` w > 0): FDCM's cost goes from the template to the
image only, so a template whose edges are (nearly) a subset of another model's image
scores as well as the right one — on the demo survey model_1's template matched
model_4 lamps better than model_4's own, also at the ground-truth pose (0.23 vs 0.27,
0.16 vs 0.23 …): model_4's louvres, tall frame and rods show no contrast in the
frames. At each hypothesis' best FDCM pose the image → template cost is computed
too (:func:`backward_cost`: the ROI's LSD segments near the projected template,
looked up in the template's own DT3_V/IDT3_V — evaluated at those segments' pixels only,
:func:`lampflow.chamfer.segment_costs_direct`, the same values as building the template's
tensors up to float rounding), and ``cost = (1 − w)·fdcm_cost +
w·backward_cost``. Measured on the 150 demo frames (cached candidates; blobs on a
true lamp whose model had a kept hypothesis, n = 271): chosen = true model 82 % with
w = 0 (the paper's FDCM), 86 % with w = 0.5, 84 % with w = 0.75; model_1/model_4
contests 50 → 58 of 92 (w = 0.5). Re-ranking more than the best trial pose
(``backward_candidates``) and leaving out template edges inside the saturated
emitter (``emitter_interior_px``) measured worse and are off by default.

PnP prior (``pnp_prior`` λ > 0): the trial × shift kept per hypothesis minimises
``cost + λ·d``, d = mean image distance (px) of the emitter corners from where the PnP pose
puts them (:func:`corner_displacement`) — the hypothesis' pose was fitted to the blob's
emitter polygon, FDCM's template cost is nearly flat in depth and image shift around it.
Measured on the cached candidates of the demo (150 frames) and lab seed 303 (120 frames)
surveys, over sightings ≤ 10 m, ≥ 10° of the true model: FDCM's search (λ = 0) moved the
start from the PnP pose's median 3.7 / 9.0 cm to 14.2 / 15.2 cm off (better than PnP in
4 % / 25 % of the blobs; depth scale 1.1, the grid's end, chosen most often on the demo),
and D²CO's end error follows its start (starts ≤ 2 cm end 1.4 cm off, > 20 cm end 25 cm
off, lab). ``cost``, ``fdcm_cost`` and the model ranking stay the unpenalised costs.
At λ = 0.03 (shipped) 99.5 % / 99.8 % of the rows keep the PnP pose exactly, and turning
the depth and translation search off (``depth_search_steps: 0``, ``search_radius_px: 0``,
shipped) gave identical detections on both surveys at a fraction of the cost: the FDCM
cost then scores the PnP pose over the ``view_neighbours`` views and the two rotations
(model choice, hypothesis choice among corner orderings). λ = 0.003 / 0.01 let FDCM move
more starts and measured worse (pipeline.yaml).

Starts for models without a kept hypothesis (``borrow_starts``, :func:`borrow_starts`): the
candidates stage's filters drop a model's PnP poses on their own, and refinement would
start such a model from the chosen model's pose scaled by the emitter-area ratio (0.4–1.9 m
off on the lab survey). ``twins``: a model whose emitter polygon equals another's in the
object frame (model_1 / model_4) is evaluated at that model's hypotheses — the same PnP
pose; ``all``: also the model's own PnP poses the candidates stage solved but did not keep
(a cheaper search, and such rows rank after every kept one: they are refinement starts, not
evidence for the FDCM choice). ``hyp_model_id`` names the model of the ``hyp_id`` row.

The best (lowest-cost) hypothesis per model is kept; the model with the lowest
cost is the blob's choice (paper: "keep the one with the lowest distance").

CPU (issue 10; every route below gives the same bits as the one it replaced — the selection
tables of all 120 lab seed 303 and 150 demo frames are identical, ``assert_frame_equal``
with ``check_exact``): without the translation search the ROI's IDT3 is not integrated —
the FDCM lookups sum the stored float16 DT3 along the ~550 lines a hypothesis meets,
in integral_images' order (:func:`fdcm_costs`, :func:`lampflow.chamfer.shift_costs_dt3`;
integrating was 19 % of the stage); the backward cost rasterises the template in one numba
call (:func:`lampflow.chamfer.segment_costs_direct_fast`: 5.7 → 0.6 ms per hypothesis at load 28,
cv2.line reproduced exactly); the view turns, PnP poses and output quaternions are built in
one scipy call each, the backward cost's hull from one LineString instead of a point per
vertex; ``dropped_hypotheses`` is only read for ``borrow_starts: all``. Measured against the
previous module in one process, frames interleaved, thread CPU time, shipped params
(/tmp/s6f/ab.py, load 26–32 on 2 cores): lab seed 303 (120 frames) 35.8 → 19.1 ms per frame
(0.53×), demo (150 frames) 25.0 → 12.8 ms (0.51×).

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
hyp_model_id   str    model of the candidates row ``hyp_id`` (≠ model_id: a twin's
                      hypothesis, ``borrow_starts``) — extra column
============== ====== ===================================================================
"""
from __future__ import annotations

import json
from typing import Any

import cv2
import numpy as np
import pandas as pd
import shapely
from scipy.spatial.transform import Rotation

from lampflow import chamfer
from lampflow.artifacts import ArrayTree
from lampflow.templatedb import camera_dir_O, nearest_views, view_slice
from lampflow.transforms import POSE_COLUMNS, pose_from_row

from .tensors import kept_hypotheses, project_template, roi_tensors, stored_dt3

DEFAULT_PARAMS: dict[str, Any] = {
    "view_neighbours": 4,
    "search_radius_px": 0,
    "search_step_px": 2,
    "depth_search_frac": 0.1,
    "depth_search_steps": 0,
    "emitter_interior_px": -1.0,
    "backward_weight": 0.5,
    "backward_region_px": 3.0,
    "backward_candidates": 1,
    "pnp_prior": 0.03,
    "borrow_starts": "twins",
    "borrow_views": 2,
}

COLUMNS = (["blob_id", "model_id", "hyp_id", "view_id", "pose_source", "depth_scale", "cost",
            "fdcm_cost", "backward_cost", "du_px", "dv_px"]
           + list(POSE_COLUMNS) + ["n_evaluated", "rank", "chosen", "reason", "hyp_model_id"])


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


def turn_to_views(T_C_O: np.ndarray, view_dirs_O: np.ndarray) -> list[np.ndarray]:
    """``turn_to_view(T_C_O, d)[:3, :3]`` for each row d of ``view_dirs_O``: the same bits, with
    the line of sight computed once and the rotations built in one scipy call (one call per
    view was ~0.3 ms, 7 % of the stage on the lab frames)."""
    c = camera_dir_O(T_C_O)
    D = np.asarray(view_dirs_O, float).reshape(-1, 3)
    D = np.stack([d / np.linalg.norm(d) for d in D]) if len(D) else D
    axes = np.cross(D, c)  # row by row the same values as np.cross(d, c)
    R = T_C_O[:3, :3]
    out: list = [None] * len(D)
    vecs, where = [], []
    for k, (d, axis) in enumerate(zip(D, axes)):
        s, cos = np.linalg.norm(axis), float(np.clip(d @ c, -1, 1))
        if s < 1e-12:
            out[k] = R @ np.eye(3)
        else:
            vecs.append(axis / s * np.arctan2(s, cos))
            where.append(k)
    if vecs:
        for k, Q in zip(where, Rotation.from_rotvec(np.stack(vecs)).as_matrix()):
            out[k] = R @ Q
    return out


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
    # the convex hull of a LineString through the end points is the points' hull (GEOS reads the
    # coordinates; one geometry instead of one per point, 5x faster); quad_segs 16 is
    # BaseGeometry.buffer's default, which the stage used (shapely.buffer's is 8)
    hull = shapely.buffer(shapely.convex_hull(shapely.linestrings(segs_px.reshape(-1, 2))), float(region_px),
                          quad_segs=16)
    mid = 0.5 * (img[:, :2] + img[:, 2:])
    near = shapely.contains_xy(hull, mid[:, 0], mid[:, 1])
    if not near.any():
        return 0.0
    img = img[near]
    r = int(np.ceil(tensors.truncate_px)) + 2  # DT exact on the image segments: box grown by the reach
    lo = np.floor(np.minimum(img[:, :2], img[:, 2:]).min(axis=0)).astype(int) - r
    hi = np.ceil(np.maximum(img[:, :2], img[:, 2:]).max(axis=0)).astype(int) + r + 1
    box = (lo[0], lo[1], hi[0], hi[1])
    opts = dict(n_bins=tensors.n_bins, truncate_px=tensors.truncate_px,
                penalty_px_per_bin=tensors.penalty_px_per_bin)
    if chamfer._dist_mask(dt_mask) == cv2.DIST_MASK_PRECISE:
        # exact Euclidean DT: evaluated at the image segments' pixels only (same values
        # as the template's tensors up to float rounding, measured ≤ 4e-6 of the cost)
        costs, lengths = chamfer.segment_costs_direct_fast(segs_px, box, img, **opts)  # = segment_costs_direct
    else:
        T = chamfer.segment_tensors(segs_px, box, dt_mask=dt_mask, **opts)
        costs, lengths = chamfer.segment_costs(T, img)
    return chamfer.template_cost(costs, lengths, tensors.truncate_px)


def project_camera_points(camera, pts_C: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points → (N, 2) distorted px, OpenCV's model (``cv2.projectPoints``).

    Written out for up to 8 coefficients (k1 k2 p1 p2 [k3 [k4 k5 k6]]) because
    ``cv2.projectPoints`` always computes its Jacobian too (measured 2 ms per 12k points,
    the selection's largest cost after the FDCM lookups); other models go to OpenCV.
    Agrees with ``cv2.projectPoints`` to 1e-9 px (tests/test_selection.py).
    """
    pts_C = np.asarray(pts_C, np.float64).reshape(-1, 3)
    d = np.asarray(camera.dist, np.float64).ravel()
    if len(d) not in (0, 4, 5, 8):
        uv, _ = cv2.projectPoints(pts_C.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), camera.K, camera.dist)
        return uv.reshape(-1, 2)
    k = np.zeros(8)
    k[:len(d)] = d
    z = pts_C[:, 2]
    z = np.where(z != 0, 1.0 / np.where(z != 0, z, 1.0), 1.0)
    x, y = pts_C[:, 0] * z, pts_C[:, 1] * z
    r2 = x * x + y * y
    r4, r6 = r2 * r2, r2 * r2 * r2
    radial = (1 + k[0] * r2 + k[1] * r4 + k[4] * r6) / (1 + k[5] * r2 + k[6] * r4 + k[7] * r6)
    a1, a2, a3 = 2 * x * y, r2 + 2 * x * x, r2 + 2 * y * y
    xd = x * radial + k[2] * a1 + k[3] * a2
    yd = y * radial + k[2] * a3 + k[3] * a1
    K = camera.K
    return np.stack([xd * K[0, 0] + K[0, 2], yd * K[1, 1] + K[1, 2]], axis=1)  # np.c_ was 10 % of this


def project_templates(camera, poses: list, segments_O: list) -> list[np.ndarray]:
    """:func:`lampflow.stages.tensors.project_template` of many (pose, segments) pairs at once:
    the points are moved into the camera frame here, per distinct segment array all its
    poses in one product, and projected together (:func:`project_camera_points`, OpenCV's
    model). List of (S', 4) px with finite coordinates (segments with an end at or behind
    z = 1 cm left out)."""
    n = len(poses)
    out: list = [None] * n
    groups: dict[int, list[int]] = {}
    for t, seg in enumerate(segments_O):  # trials sharing a view share its segment array
        groups.setdefault(id(seg), []).append(t)
    chunks, where, counts = [], [], []
    for idx in groups.values():
        seg = np.asarray(segments_O[idx[0]], np.float64).reshape(-1, 6)
        if len(seg) == 0:
            for t in idx:
                out[t] = np.zeros((0, 4))
            continue
        R = np.stack([poses[t][:3, :3] for t in idx])            # (P, 3, 3)
        tr = np.stack([poses[t][:3, 3] for t in idx])            # (P, 3)
        pts = seg.reshape(1, -1, 3) @ R.transpose(0, 2, 1) + tr[:, None, :]  # (P, 2S, 3)
        front = (pts[:, :, 2].reshape(len(idx), -1, 2) > 0.01).all(axis=2)     # (P, S)
        if front.all():  # the usual case: every trial keeps every segment
            chunks.append(pts.reshape(-1, 3))
            where += idx
            counts += [len(seg)] * len(idx)
            continue
        for q, t in enumerate(idx):
            chunks.append(pts[q].reshape(-1, 2, 3)[front[q]].reshape(-1, 3))
            where.append(t)
            counts.append(int(front[q].sum()))
    if chunks:
        uv = project_camera_points(camera, np.concatenate(chunks)).reshape(-1, 4)
        finite = np.isfinite(uv).all(axis=1)
        all_finite = bool(finite.all())
        o = 0
        for t, c in zip(where, counts):
            out[t] = uv[o:o + c] if all_finite else uv[o:o + c][finite[o:o + c]]
            o += c
    return out


def roi_dt3(tensors: ArrayTree, roi_id: int) -> chamfer.DistanceTensors:
    """The ROI's :class:`lampflow.chamfer.DistanceTensors` as stored: float16 ``dt3``, IDT3 not integrated
    (:func:`fdcm_costs` integrates it when a search needs it), no smoothed DT3. An artifact that
    holds ``idt3`` or a float32 ``dt3`` goes through :func:`lampflow.stages.tensors.roi_tensors`."""
    g = f"roi_{int(roi_id)}"
    stored = stored_dt3(tensors, roi_id)  # stored, or rebuilt from the DT windows (store_dt3: windows)
    if f"{g}/idt3" in tensors or stored.dtype != np.float16:
        return roi_tensors(tensors, roi_id, smooth=False, dt3=False)
    a = tensors.attrs.get(g, {})
    return chamfer.DistanceTensors(
        dt3=stored, idt3=None, dt3_smooth=None, origin=tuple(int(v) for v in a["origin"]),
        truncate_px=float(a["truncate_px"]), penalty_px_per_bin=float(a["penalty_px_per_bin"]),
        segments=(np.asarray(tensors[f"{g}/segments"], np.float32).reshape(-1, 4)
                  if f"{g}/segments" in tensors else np.zeros((0, 4), np.float32)))


def fdcm_costs(tensors: chamfer.DistanceTensors, segs_px: np.ndarray, starts: np.ndarray,
               shifts: np.ndarray) -> np.ndarray:
    """(T, K) FDCM costs of the templates ``starts[t]:starts[t+1]`` of ``segs_px`` at each shift.

    From IDT3 (:func:`lampflow.chamfer.shift_costs`) when the ROI has it, or when the lookups
    would walk more pixels than integrating it (``shifts`` × segments × ROI side > N·h·w: a
    translation search) — it is then integrated once and kept on ``tensors``. Otherwise from
    the stored float16 DT3 along the looked-up lines only (:func:`lampflow.chamfer.shift_costs_dt3`,
    the same bits). Measured on the lab seed 303 frames without search (cProfile, /tmp/s6f/prof.py):
    the integral was 19 % of the stage (~2 ROIs of 60 × ~220 × 180 px per frame, 6.8 ms each with
    its fresh 9 MB output); the lookups meet ~550 distinct lines per hypothesis (~1300 segments).
    """
    if tensors.idt3 is None:
        n, h, w = tensors.dt3.shape
        if len(shifts) * len(segs_px) * max(h, w) > n * h * w:
            tensors.idt3 = chamfer.integral_images(tensors.dt3)
        else:
            return chamfer.shift_costs_dt3(tensors, segs_px, starts, shifts)
    return chamfer.shift_costs(tensors, segs_px, starts, shifts)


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


def corner_displacement(camera, T_pnp: np.ndarray, poses: list, corners_O: np.ndarray,
                        shifts: np.ndarray, ref_corners_O=None) -> np.ndarray:
    """(trials, shifts) mean image distance (px) of the emitter corners under each trial pose
    shifted by each (du, dv) from their image under the PnP pose ``T_pnp``.

    The PnP pose was fitted to the blob's emitter polygon: this measures how far a trial
    moved away from that fit (depth scale, view turn, image shift alike). A shift is taken
    as moving every corner by (du, dv) — exact for the origin, the lateral move of
    :func:`shifted_pose` keeps depth.
    """
    c = np.asarray(corners_O, float).reshape(-1, 3)
    r = c if ref_corners_O is None else np.asarray(ref_corners_O, float).reshape(-1, 3)
    R = np.stack([T[:3, :3] for T in poses]); t = np.stack([T[:3, 3] for T in poses])
    # both point sets in one projection call (per point the same values)
    pts = (c[None] @ R.transpose(0, 2, 1) + t[:, None]).reshape(-1, 3)
    both = project_camera_points(camera, np.concatenate([r @ T_pnp[:3, :3].T + T_pnp[:3, 3], pts]))
    c0, ct = both[:len(r)], both[len(r):]                                               # (4, 2), (P·4, 2)
    off = ct.reshape(len(poses), -1, 2) - c0[None]                                     # (P, 4, 2)
    d = off[:, None, :, :] + shifts[None, :, None, :]                                  # (P, K, 4, 2)
    return np.sqrt((d * d).sum(axis=3)).mean(axis=2)


def evaluate_hypothesis(camera, T_C_O: np.ndarray, db_model: ArrayTree, tensors: chamfer.DistanceTensors,
                        view_neighbours: int, shifts: np.ndarray,
                        depth_scales=(1.0,), emitter_interior_px: float = -1.0,
                        view_segments: dict | None = None, pnp_prior: float = 0.0,
                        sources=("pnp", "view"), prior_corners_O=None) -> dict[str, Any] | None:
    """Best (cost, view, pose source, depth scale, shift, pose) of one hypothesis.

    Searched: ``depth_scales`` (factors on the PnP translation) × the ``view_neighbours``
    nearest views × (PnP rotation | rotation turned onto the view) × image ``shifts``.
    ``emitter_interior_px`` ≥ 0: template segments inside the projected emitter by
    this margin are not scored (:func:`emitter_interior`); < 0: every segment is.
    ``view_segments``: {view: (S, 6) segments} of this model, filled and reused across
    the hypotheses of a frame (the template DB is read once per view).
    All trials are projected in one call (:func:`project_templates`) and all trials ×
    shifts are costed in one numba call (:func:`lampflow.chamfer.shift_costs`).
    ``pnp_prior`` > 0: the trial × shift kept is the one minimising ``cost + pnp_prior·d``,
    d = mean image distance (px) of the emitter corners from where the PnP pose projects
    them (:func:`corner_displacement`); ``cost`` stays the unpenalised FDCM cost, the
    penalised one is returned as ``prior_cost``. ``prior_corners_O``: the emitter corners whose
    image under ``T_C_O`` is the reference (default: this model's — a hypothesis borrowed
    from another model passes that model's, whose PnP fitted the blob).
    ``sources``: which of the two rotations each view is tried with.
    """
    emitter = np.asarray(db_model["emitter_corners"], float) if emitter_interior_px >= 0 else None
    views, _ = nearest_views(db_model, T_C_O, k=max(int(view_neighbours), 1))
    dirs = np.asarray(db_model["view_dir_O"], float)
    view_segs = view_segments if view_segments is not None else {}
    # the line of sight does not change with the depth scale: turn once per view
    turned = dict(zip((int(v) for v in views), turn_to_views(T_C_O, dirs[views])))
    trials = []
    for f in depth_scales:
        Tf = np.array(T_C_O, float, copy=True)
        Tf[:3, 3] *= float(f)  # along the viewing ray: same image centre, other scale
        for v in views:
            Tv = Tf.copy()
            Tv[:3, :3] = turned[int(v)]
            if "pnp" in sources:
                trials.append(("pnp", int(v), float(f), Tf))
            if "view" in sources:
                trials.append(("view", int(v), float(f), Tv))
    segs_O = []
    for _, v, _, _ in trials:
        if v not in view_segs:
            view_segs[v] = np.asarray(view_slice(db_model, v, "segments"), np.float64).reshape(-1, 6)
        segs_O.append(view_segs[v])
    projected = project_templates(camera, [T for *_, T in trials], segs_O)
    if emitter is not None:
        projected = [sg[~emitter_interior(camera, T, emitter, sg, emitter_interior_px)]
                     for sg, (*_, T) in zip(projected, trials)]
    starts = np.concatenate([[0], np.cumsum([len(sg) for sg in projected])]).astype(np.int64)
    allsegs = np.concatenate(projected) if starts[-1] else np.zeros((0, 4))
    # every trial × shift in one numba call (chamfer.shift_costs / shift_costs_dt3)
    cost = fdcm_costs(tensors, allsegs, starts, shifts)
    found, n_eval = [], len(trials) * len(shifts)
    finite = np.isfinite(cost)
    pen = cost
    if pnp_prior > 0:
        pen = cost + pnp_prior * corner_displacement(camera, T_C_O, [T for *_, T in trials],
                                                     np.asarray(db_model["emitter_corners"], float), shifts,
                                                     prior_corners_O)
    best_k = np.argmin(np.where(finite, pen, np.inf), axis=1)  # = nanargmin per trial
    for (source, v, f, T), c, p, ok, k in zip(trials, cost, pen, finite.any(axis=1), best_k.tolist()):
        if not ok:
            continue
        found.append({"cost": float(c[k]), "prior_cost": float(p[k]), "view_id": v, "pose_source": source,
                      "depth_scale": f, "du_px": float(shifts[k, 0]), "dv_px": float(shifts[k, 1]),
                      "T": shifted_pose(T, shifts[k, 0], shifts[k, 1], camera)})
    if not found:
        return None
    found.sort(key=lambda r: r["prior_cost"])  # stable: ties keep the trial order
    best = dict(found[0], n_evaluated=n_eval, alternatives=found)
    return best


def same_emitter(a_O, b_O, tol_m: float = 1e-3) -> bool:
    """True when two models' emitter polygons coincide in their object frames (corner by corner)."""
    a, b = np.asarray(a_O, float).reshape(-1, 3), np.asarray(b_O, float).reshape(-1, 3)
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= tol_m))


def dropped_hypotheses(candidates: pd.DataFrame) -> dict[tuple[int, str], list[dict]]:
    """{(blob, model): [rows]} of the candidates the candidates stage did not keep but solved a finite pose for."""
    if candidates is None or len(candidates) == 0:
        return {}
    m = ~candidates["kept"].to_numpy(bool) & (candidates["model_id"].astype(str).to_numpy() != "")
    m &= np.isfinite(candidates[list(POSE_COLUMNS)].to_numpy(float)).all(axis=1)
    sub = candidates[m]
    out: dict[tuple[int, str], list[dict]] = {}
    cols = ("blob_id", "model_id", "hyp_id", *POSE_COLUMNS)
    for vals in zip(*(sub[c].tolist() for c in cols)):
        r = dict(zip(cols, vals))
        out.setdefault((int(r["blob_id"]), str(r["model_id"])), []).append(r)
    return out


def borrow_starts(best: dict, p: dict, camera, templates: ArrayTree, subtrees: dict, view_segments: dict,
                  cache: dict, hyp_roi: dict, hyp_rows: dict, shifts: np.ndarray, depth_scales: np.ndarray,
                  two_way, dropped_rows: dict) -> None:
    """In place: an evaluated start for each template-DB model that has no evaluated hypothesis on a
    blob where another model has one (``borrow_starts``: ``twins`` | ``all`` | ``none``).

    The candidates stage drops a model's PnP hypotheses on its own filters; refinement then
    starts it from the chosen model's pose scaled by the emitter-area ratio, which measured
    0.4–1.9 m off (lab seed 303). Here:

    * a **twin** (same emitter polygon in its object frame, e.g. model_1 / model_4): the
      lender's PnP pose fits the blob's polygon exactly as well for the borrower — it is
      evaluated like the borrower's own hypothesis (same views, depths, shifts). The
      lender is the twin with the lowest cost.
    * otherwise (``all``): the model's own PnP poses on this blob that the candidates stage
      solved but did not keep (its ``reason``: roll, tilt, world_tilt …) are evaluated in the
      ROI of the blob's chosen model, with a cheap search (PnP rotation only,
      ``borrow_views`` views; the usual depths and shifts). Measured: an area-scaled or
      depth-scanned start from another model's pose (different emitter aspect) went to the
      far end of any depth range (FDCM's cost is flat there).

    The row keeps the hypothesis' ``hyp_id``; ``hyp_model_id`` names the candidates row's model.
    """
    mode = str(p["borrow_starts"])
    models = [str(m) for m in templates.attrs.get("", {}).get("models", [])]
    blobs: dict[int, dict[str, dict]] = {}
    for (blob, model), e in best.items():
        blobs.setdefault(blob, {})
        if np.isfinite(e["cost"]):
            blobs[blob][model] = e
    for m in models:
        if m not in subtrees:
            subtrees[m] = templates.subtree(f"models/{m}")
    emitters = {m: np.asarray(subtrees[m]["emitter_corners"], float) for m in models}
    for blob, have in blobs.items():
        if not have:
            continue
        for m in models:
            if m in have:
                continue
            twins = [o for o in have if same_emitter(emitters[m], emitters[o])]
            if twins:
                lender = min(twins, key=lambda o: have[o]["cost"])
                scales, views, sources = depth_scales, int(p["view_neighbours"]), ("pnp", "view")
                lends = [(hyp_rows.get(int(have[lender]["hyp_id"])), lender)]
                scales, views, sources = depth_scales, int(p["view_neighbours"]), ("pnp", "view")
            elif mode == "all":
                # the model's own PnP poses the candidates stage did not keep, in the ROI of
                # the blob's chosen model (cheap search: PnP rotation, ``borrow_views`` views)
                lender = min(have, key=lambda o: have[o]["cost"])
                rid_ = hyp_roi.get(int(have[lender]["hyp_id"]))
                lends = [(dict(r, _rid=rid_), m) for r in dropped_rows.get((blob, m), [])]
                scales, views, sources = depth_scales, int(p["borrow_views"]), ("pnp",)
            else:
                continue
            for row, owner in lends:
                if row is None:
                    continue
                hyp = int(row["hyp_id"])
                rid = row.get("_rid", hyp_roi.get(hyp))
                if rid is None:
                    continue
                res = evaluate_hypothesis(camera, pose_from_row(row), subtrees[m], cache[rid], views,
                                          shifts, scales, float(p["emitter_interior_px"]),
                                          view_segments.setdefault(m, {}), float(p["pnp_prior"]), sources,
                                          emitters[owner])
                if res is None:
                    continue
                two_way(res, subtrees[m], cache[rid])
                e = best.get((blob, m), {})
                prev = e.get("n_evaluated", 0)
                if np.isfinite(e.get("cost", np.nan)) and e["prior_cost"] <= res["prior_cost"]:
                    e["n_evaluated"] = prev + res["n_evaluated"]
                    continue
                best[(blob, m)] = dict(res, hyp_id=hyp, reason="", hyp_model_id=owner,
                                       n_evaluated=prev + res["n_evaluated"], fallback=not twins)


def pose_rows_of(poses: list) -> list[dict]:
    """``[pose_to_row(T) for T in poses]`` with the quaternions from one scipy call (the same bits)."""
    if not poses:
        return []
    Ts = np.stack(poses)
    q = Rotation.from_matrix(Ts[:, :3, :3]).as_quat()
    q = np.where(q[:, 3:4] < 0, -q, q)  # qw >= 0, as pose_to_tq
    return [dict(zip(POSE_COLUMNS, row)) for row in np.c_[Ts[:, :3, 3], q].tolist()]


class _Row(dict):
    """A hypothesis row: attribute access and ``_asdict`` like the namedtuple it replaces."""
    __getattr__ = dict.__getitem__

    def _asdict(self):
        return self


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
        poses re-ranked by the two-way cost), ``emitter_interior_px`` (px; < 0 = off),
        ``pnp_prior`` (cost per px of emitter-corner displacement from the PnP pose; 0 = off),
        ``borrow_starts`` (none | twins | all), ``borrow_views`` (views of a start from a
        dropped hypothesis).

    Returns
    -------
    ``{"selection": DataFrame}`` with the columns of the module docstring.
    """
    p = {**DEFAULT_PARAMS, **(params or {})}
    shifts = translation_grid(float(p["search_radius_px"]), float(p["search_step_px"]))
    depth_scales = depth_grid(float(p["depth_search_frac"]), int(p["depth_search_steps"]))
    dropped = {int(k): v for k, v in tensors.attrs.get("", {}).get("dropped", {}).items()}
    hyp_roi = {}
    for rid_, hyps_ in zip(rois["roi_id"].tolist(), rois["hyp_ids"].tolist()):
        for h in json.loads(hyps_):
            hyp_roi[int(h)] = int(rid_)
    w_back, emitter_px = float(p["backward_weight"]), float(p["emitter_interior_px"])
    dt_mask = tensors.attrs.get("", {}).get("dt_mask", "precise")

    def two_way(res: dict, db_model: ArrayTree, roi: chamfer.DistanceTensors) -> None:
        """In place: re-rank the best poses of the best trials of ``res`` by the two-way cost."""
        alternatives = res.pop("alternatives")
        res["fdcm_cost"] = res["cost"]
        res["backward_cost"] = np.nan
        if w_back <= 0:
            return
        scored = []
        for alt in alternatives[:max(int(p["backward_candidates"]), 1)]:
            segs = project_template(camera, alt["T"], view_slice(db_model, alt["view_id"], "segments"))
            segs = segs[np.isfinite(segs).all(axis=1)]
            if emitter_px >= 0:
                segs = segs[~emitter_interior(camera, alt["T"], db_model["emitter_corners"], segs, emitter_px)]
            back = backward_cost(roi, segs, float(p["backward_region_px"]), dt_mask)
            cost2 = (1.0 - w_back) * alt["cost"] + w_back * back
            scored.append(dict(alt, fdcm_cost=alt["cost"], backward_cost=back, cost=cost2,
                               prior_cost=cost2 + alt["prior_cost"] - alt["cost"]))
        res.update(min(scored, key=lambda r: r["prior_cost"]))

    cache: dict[int, chamfer.DistanceTensors] = {}
    view_segments: dict[str, dict] = {}  # model → {view: segments}, read once per frame
    best: dict[tuple[int, str], dict] = {}
    # the rows of kept_hypotheses(candidates) as plain dicts, columns read once as arrays
    # (itertuples builds a namedtuple class per call, DataFrame row selection ~2 ms per frame)
    kcols = ("blob_id", "model_id", "hyp_id", *POSE_COLUMNS)
    kept_rows: list[dict] = []
    if candidates is not None and len(candidates):
        km = candidates["kept"].to_numpy(bool) & (candidates["model_id"].astype(str).to_numpy() != "")
        kept_rows = [dict(zip(kcols, vals))
                     for vals in zip(*(candidates[c].to_numpy()[km].tolist() for c in kcols))]
    # their PnP poses in one scipy call (the same bits as pose_from_row row by row)
    tq = np.array([[r[c] for c in POSE_COLUMNS] for r in kept_rows], float).reshape(-1, 7)
    kept_T = np.tile(np.eye(4), (len(tq), 1, 1))   # = poses_from_table, without a DataFrame
    if len(tq):
        kept_T[:, :3, :3] = Rotation.from_quat(tq[:, 3:7]).as_matrix()
        kept_T[:, :3, 3] = tq[:, :3]
    subtrees: dict[str, ArrayTree] = {}
    for row, T_row in zip(kept_rows, kept_T):
        row = _Row(row)
        key, hyp = (int(row.blob_id), str(row.model_id)), int(row.hyp_id)
        entry = best.setdefault(key, {"cost": np.nan, "hyp_id": hyp, "reason": "", "n_evaluated": 0})
        if hyp not in hyp_roi:
            if not np.isfinite(entry["cost"]):
                entry["reason"] = dropped.get(hyp, "no_roi")
            continue
        rid = hyp_roi[hyp]
        if rid not in cache:
            cache[rid] = roi_dt3(tensors, rid)  # the stored DT3; IDT3 only if a search needs it (fdcm_costs)
        if row.model_id not in subtrees:
            subtrees[row.model_id] = templates.subtree(f"models/{row.model_id}")
        res = evaluate_hypothesis(camera, T_row, subtrees[row.model_id],
                                  cache[rid], int(p["view_neighbours"]), shifts, depth_scales,
                                  float(p["emitter_interior_px"]),
                                  view_segments.setdefault(str(row.model_id), {}),
                                  float(p["pnp_prior"]))
        if res is None:
            if not np.isfinite(entry["cost"]):
                entry["reason"] = "empty_template"
            continue
        two_way(res, subtrees[row.model_id], cache[rid])
        n_prev = entry["n_evaluated"]
        if not np.isfinite(entry["cost"]) or res["prior_cost"] < entry.get("prior_cost", entry["cost"]):
            entry.clear()
            entry.update(res, hyp_id=hyp, reason="", hyp_model_id=str(row.model_id))
        entry["n_evaluated"] = n_prev + res["n_evaluated"]
    if p["borrow_starts"] != "none":
        borrow_starts(best, p, camera, templates, subtrees, view_segments, cache, hyp_roi,
                      {int(r["hyp_id"]): r for r in kept_rows}, shifts, depth_scales, two_way,
                      dropped_hypotheses(candidates) if p["borrow_starts"] == "all" else {})  # only "all" reads it
    rows = []
    nan_pose = {c: float("nan") for c in POSE_COLUMNS}
    pose_rows = iter(pose_rows_of([e["T"] for e in best.values() if "T" in e]))
    for (blob, model), e in best.items():
        rows.append({"blob_id": blob, "model_id": model, "hyp_id": e["hyp_id"],
                     "view_id": e.get("view_id", -1), "pose_source": e.get("pose_source", ""),
                     "depth_scale": e.get("depth_scale", np.nan),
                     "cost": e["cost"], "fdcm_cost": e.get("fdcm_cost", np.nan),
                     "backward_cost": e.get("backward_cost", np.nan),
                     "du_px": e.get("du_px", np.nan), "dv_px": e.get("dv_px", np.nan),
                     **(next(pose_rows) if "T" in e else nan_pose),
                     "n_evaluated": e["n_evaluated"], "reason": e["reason"],
                     "hyp_model_id": e.get("hyp_model_id", model), "_fallback": bool(e.get("fallback", False))})
    # sort (blob, cost with NaN last, model), stable, then rank within the blob — in
    # Python: the pandas sort/groupby/astype chain cost ~10 ms per frame for a few rows
    # rows from hypotheses the candidates stage dropped (borrow_starts "all") rank after the
    # others: they are starts for refinement, not evidence for the FDCM choice
    rows.sort(key=lambda r: (r["blob_id"], r["_fallback"], r["cost"] if np.isfinite(r["cost"]) else np.inf,
                             r["model_id"]))
    prev = None
    for r in rows:
        r["rank"] = r_ = 0 if r["blob_id"] != prev else r_ + 1
        prev = r["blob_id"]
        r["chosen"] = r_ == 0 and bool(np.isfinite(r["cost"]))
    ints = ["blob_id", "hyp_id", "view_id", "n_evaluated", "rank"]
    floats = ["cost", "fdcm_cost", "backward_cost", "depth_scale", "du_px", "dv_px"] + list(POSE_COLUMNS)
    types = {**{c: np.int64 for c in ints}, **{c: np.float64 for c in floats}, "chosen": np.bool_}
    cols = {c: (np.array([r[c] for r in rows], dtype=types[c]) if c in types
                else pd.array([str(r[c]) for r in rows], dtype="str")) for c in COLUMNS}
    return {"selection": pd.DataFrame(cols, columns=COLUMNS)}
