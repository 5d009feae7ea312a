"""Stage ``refinement`` (per frame): D²CO pose refinement, scoring and lamp identification (paper §3.4).

For every blob of the frame's ``selection`` table, the FDCM-chosen model (rank 0), every
runner-up model whose FDCM cost is within ``runner_up_margin`` of the chosen one's and —
with ``refine_missing_models`` — every catalogue model FDCM had no hypothesis for (the
candidates stage's PnP filters drop a model's hypotheses independently; such a model
starts from the chosen model's coarse pose with the translation scaled by the square
root of the emitter-area ratio: the same image polygon is a bigger emitter farther
away) is refined by D²CO on the blob's ROI tensor (``lampflow.d2co.refine_pose``) and
scored with the points of the template view nearest the refined pose.

Template points used (refinement and scoring alike):

* ``exclude_suspension``: points beyond the body height (``meta.dimensions_m[2]``) —
  wires, rods, canopy — are dropped. The suspension length is the installation's, not the
  model's (scenes hang the same model 0.4 or 0.5 m), and 4 mm wires are ≤ 1 px wide at
  survey distances; measured on the demo survey they made half of model_1/model_2's
  points and pulled D²CO off by decimetres (benchmarks/refinement.py).
* ``exclude_behind_emitter``: points seen *through* the lit emitter polygon are dropped
  (:func:`behind_emitter`): the saturated emitter hides what lies behind it (model_4's
  louvre blades and recessed reflector), which the template's depth test cannot know
  because in the mesh the emitter of a louvred luminaire is an opening.

Scores per refined model:

* ``phi`` — the paper's score, unchanged: mean over points of |cos(g − n)| with D²CO's
  rules for weak gradient (0) and off-image points (``offimage_score``), see
  ``lampflow.d2co``.
* edge coverage (added term, ``lampflow.d2co.edge_coverage``): precision = fraction of the
  model's points with a Canny edge of similar direction within ``coverage_radius_px``;
  recall = fraction of the Canny edge pixels inside the blob's lamp region (convex hull of
  every refined model's projection, the same region for all models of the blob) that a
  model point explains; F = their harmonic mean. φ alone cannot see a smaller model whose
  outline fits inside a bigger lamp (model_3 in model_1, model_1 in model_4): recall can.

Sub-pixel polish (``polish: winner``, lampflow.d2co.polish_pose): the identified model's
D²CO pose is polished on the ROI's LSD segments (tensors stage ``roi_{i}/segments``):
point-to-line residuals of the template points to segments of similar direction within a
2 px gate, segments along a saturated region (the emitter's glare edge, ≈ 1.5 px outside
its outline) not matched, and the emitter-outline points matched to the image profile's
saturation shoulder instead (d2co.saturation_shoulder). The lit outline is the emitter's
rim only where the bezel lip (6 mm on model_1/2, 4 mm on model_3/4: the mesh's largest z)
does not hide it: on the sides the camera is beyond it is the lip's inner bottom edge,
which then takes the shoulder target, and on the other sides that edge lies outside the lit
outline and gets no target (``polish_lip``, :meth:`RimMask.classify`). Before, it was matched
to segments, i.e. to the glare edge: median signed residual −0.7 px at ground-truth poses
(lab s303 model_1, /tmp/s6c/h/diag.py). With ``polish_max_dist_px`` 2 → 1.5, correct ids
≤ 5 m (/tmp/s6c/h/replay.py, the recorded D²CO poses polished again): lab s303 3.63 →
3.04 cm, 2.13 → 1.71°; demo 3.38 → 3.35 cm, 0.98 → 0.88°; lab s505 4.44 → 3.28 cm, 1.13 →
0.87°. The error left is along the line of sight (lateral 0.2–0.6 cm). The polished pose is kept only
when its φ is not lower (``polish_max_phi_loss``) and it moves no point by more than
``polish_max_step_px``; φ, ``scores`` and the pose are then the polished pose's, while
identification, coverage and ``id_score`` stay those of the D²CO poses. Measured (same
cached inputs, /tmp/s4c/rerun.py): demo 150 frames, correct ids ≤ 5 m, median 9.08 →
3.74 cm, 1.64 → 1.47°; lab seed 303: 8.82 → 7.60 cm but 4.61 → 5.92° (roll of the long
model_1 about its axis); identifications unchanged on both; ≤ 2 m demo 1.0 → 1.5 cm.

Level-mounting (gravity) prior (not in the paper; inputs ``frame_poses`` + ``extrinsic``):
ceiling luminaires hang level and the survey's pose sensor gives the camera's rotation
in the world for every frame, so D²CO and the polish get two extra residuals, the
horizontal part of the lamp's z axis in the world over ``tilt_sigma_deg`` /
``polish_tilt_sigma_deg`` (``lampflow.d2co.refine_pose``). It holds the roll of a long lamp
about its axis, which the image barely constrains. A frame without a pose gets no prior.

Lamps cut by the image border (not in the paper; ``border_cut_px`` ≥ 0, ``identify_in_image``):
the candidates stage fits such a blob with the horizontal-emitter PnP that lets the emitter run
on out of view, but off-image template points weigh against the true, longer model here. A point
projected off the image costs D²CO the truncation distance and scores φ 0.6, so early rejection
dropped model_1 lamps 49–60 % in view even started at their ground-truth pose (27.7–28.4 px per
point), and φ preferred model_2 fitted inside the visible part. Three rules, all scoped to
models that run out of view:

* on a blob whose chosen emitter the border cuts across one end (:func:`border_cut_end`), a
  model whose emitter goes more than ``border_cut_px`` beyond the border is refined on instead
  of being early-rejected (:func:`continue_cut_models`);
* identification uses φ over the in-image points (:func:`identify_in_image`), while the
  detection's ``score`` stays φ;
* a model FDCM had no hypothesis for starts with the chosen model's in-image end kept
  (:func:`missing_model_start`) when the border cuts the chosen emitter across one end and ≥
  ``border_min_inside_frac`` of the new emitter is then in view.

Measured (/tmp/s7b/h/run.py: candidates → tensors → selection → refinement on every frame,
the same code with the rules off and on; accepted sightings ≤ 10 m, ≥ 10°): lab s303
330/340 → 334/341, lab s404 237/243 → 240/244, demo 278/278 unchanged. The poses of
sightings right in both runs are bit-identical. Left out, measured: taking off-image points
out of D²CO itself (lab 346/351, but pose median 3.11 → 3.42 cm on the common sightings).

Far, grazing lamps (not in the paper; ``identify_level_sigma_deg`` > 0, :func:`identify_level`): a
shorter model traces a far lamp's thin outline by tilting 5–10° from level (model_2 on model_1 lamps
at 7–10 m, 11–16°), and at its tilted pose its φ·F·IoU² ties with or beats the true model's. When a
larger rival scores within ``identify_level_ratio`` of the winner and its pose is nearer level by
``identify_level_tilt_margin_deg``, both are refined on with a strong level prior and compared
there; only the choice changes. Lab s303, 600 frames, every 5th (/tmp/s7b/h/run.py): ids ≤ 10 m,
≥ 10° 521/532 → 528/532, all accepted sightings on a lamp 566 → 586/607; lab s303 120 frames
338/340 → 339/340 (frame 81, a lamp the border cuts); lab s404 and demo: no detection changed.
Poses of the sightings identified as before are bit-identical.

Emitter term (``emitter_iou_power`` > 0, :func:`emitter_overlap`): each refined model's
identification score is multiplied by the IoU of its projected emitter with the blob's
saturated region, to that power: a shorter model fitted on part of a longer lamp's
outline leaves part of the lit emitter uncovered. With ``emitter_region: visible`` (the
default; ``polygon`` is the old term, see the end of this paragraph) that IoU is multiplied by ρ = min(a, o) / max(a, o), where a is the share of the
model's projected opening through which its own mesh lets the camera see its lit surface
(:class:`LitRegion`, :func:`visible_lit_mask`: the emitter polygon at the emissive depth
minus the model's faces in front of it, rasterised at 4×) and o the saturated share of
that opening in the frame. That is the one image difference between the twins model_1
and model_4 (same emitter polygon) inside the lit blob: model_4's reflector sits 40 mm up
a cavity behind 15 transverse louvre blades, so seen at an angle its lit part is a row of
cells (a ≈ 0.5 at 40°, 0 below ≈ 28° above the emitter plane along the lamp, ≈ 14°
across), while model_1's flush diffuser stays whole (a ≈ 1 less a 6 mm bezel strip).
Every model is scored this way. Shares, not the IoU of the predicted cells (tried and
removed): a 1–2 px pose error moves model_4's cells off the lit ones and cost the true
model_4 the decision in a rendered case (model_4 at 5.5 m, 50° above the
emitter plane, both seeds: /tmp/s6b/twin_probe.py). ``polygon`` = the old term, ρ = 1: the twins then get the same
term and φ·F alone decides between them. ``emitter_in_image``: the IoU's union counts only
the in-frame part of the projected polygon (a lamp cut by the frame border). Measured on
the same cached candidates (/tmp/s6b/rerun.py; tensors + selection at HEAD params), ids
≤ 10 m, ≥ 10°, polygon → visible + in_image: lab s303 264 → 267/271, lab s404 (not used by
the tests) 232/242 → 239/241, demo 270/270 both; poses unchanged; refinement 1.12–1.20×.
The 20,000-frame demo route (/tmp/long/demo20k) seemed to contradict it (ids 252/324 → 225/309,
model_4 30/97 → 3/82 on 500 stride-40 frames), but its frames predate the synth's recessed
reflector: model_4 is lit flush over its louvres there (ground truth 0.99 visible at 11°, where
the mesh shows none of it), a lamp the catalogue does not hold. Those frames re-rendered with
the current synth (/tmp/s7a/r40): predicted share = ground truth within 0.02 (median, lit model_4
in frame), ids 222/228 with either term; lab s303/s404/s505 +3 each, demo the same (s7a).

The blob's model maximises ``identify_by`` (default ``phi_f`` = φ·F, times the emitter
term); the detection is
accepted when φ ≥ ``score_threshold`` and F ≥ ``coverage_threshold``. Optional
coarse-to-fine over models (``prune_after_iterations`` > 0): every model gets that many
iterations, only the best ``prune_keep`` by the identification score get the rest
(measured on the demo survey with the compiled optimizer, 296 eligible sightings: 10, 20
or 30 iterations before pruning cost 4–6 correct identifications of 248 for 0.76–0.89×
the CPU time — off by default).

Cost (issue 10; measured with /tmp/s5c/timing2.py, HEAD code and this code interleaved
frame by frame on the same cached inputs):

* ``stop_motion_px`` (lampflow.d2co.refine_pose): a round that moves no template point by
  more than 0.02 px ends the fit as converged. scipy's tolerances fired in 5 % of rounds
  on the DT3 cost, and a round whose ten trial steps were all rejected (the trust region
  shrinking onto a kink of the bilinear tensor) was charged the whole budget: that, not
  work, made the median iteration count 100 (92 of 94 such models, lab seed 303).
* ``early_reject_ratio`` (:func:`refine_with_early_rejection`): after one round, a model
  whose cost per point is over 4× the blob's best is neither refined further nor scored
  nor identified (``fit`` lists it with ``"rejected": true``; ``scores`` leaves it out).
* Per-frame and per-round bookkeeping without pandas row access
  (:func:`_blob_groups`), the point source's visibility + subsample in one compiled pass
  (:func:`_visible_strided`), template views kept across frames (:func:`template_views`),
  the lamp region's hull from its Akl–Toussaint candidates (:func:`_hull_candidates`).
  These give the same detections bit for bit.
* φ of a refined model (:func:`self_eval`) in one compiled pass over the view's visible
  points (``lampflow.d2co.project_and_score``: projection, magnitude, direction, |cos|,
  no gather), the nearest template view compiled and kept for the pose a round ended at
  (:func:`_nearest_view`), every model's ``fit`` pose converted with one scipy call
  (:func:`_poses_tq`). Same ``fit`` JSON and poses; φ equal to 1e-8 (/tmp/s6e/eq.py).

Output ``detections`` (parquet), one row per blob that had at least one selected model
(docs/CONTRACTS.md §4):

==================  ==========================================================================
``det_id``          0-based index of the detection in the frame
``blob_id``         the candidate blob
``model_id``        identified model (highest ``identify_by`` value)
``tx..qw``          refined ``T_C_O`` (camera ← lamp), m and scalar-last quaternion
``score``           D²CO score φ ∈ [0, 1] of that model's refined pose (the paper's)
``iterations``      optimizer iterations spent on that model
``converged``       the optimizer stopped on a tolerance (or ``stop_motion_px``) with a stable
                    template view
``accepted``        ``score >= score_threshold`` and ``coverage >= coverage_threshold``
``reason``          "" when accepted, else ``score_below_threshold`` / ``no_tensor``
``scores``          JSON ``{model_id: φ}`` of every model refined for the blob
``distance_m``      ‖t‖ of the refined pose, m
``elevation_deg``   angle between the line of sight (lamp → camera) and the lamp's emitter
                    plane (O's xy plane), degrees; 90 = seen straight from below
``fdcm_model_id``   (extra) the model FDCM chose (rank 0), to show what refinement changed
``coverage``        (extra) edge-coverage F of the identified model
``id_score``        (extra) the ``identify_by`` value of the identified model
``fit``             (extra) JSON ``{model_id: {phi, p, r, f, id, it, pose[, e][, lv]}}`` per refined model
==================  ==========================================================================
"""
from __future__ import annotations

import json

import cv2
import numba
import numpy as np
import pandas as pd
from shapely import contains_xy
from shapely.geometry import Polygon
from shapely.geometry import box as shapely_box

from lampflow.artifacts import ArrayTree
from lampflow.camera import Camera
from lampflow.d2co import (Coverage, DistanceTensor, EdgeMap, ImageGradient, SegmentSet,
                           edge_coverage, gather_round, polish_pose, project_and_score, project_edges,
                           refine_pose, region_edge_pixels, score_points, subsample)
from lampflow.templatedb import camera_dir_O, view_slice
from lampflow.transforms import POSE_COLUMNS, pose_from_tq, pose_to_row

from .candidates import inside_fraction
from .tensors import has_roi_array, roi_array

DETECTION_COLUMNS = (["det_id", "blob_id", "model_id", *POSE_COLUMNS, "score", "iterations",
                      "converged", "accepted", "reason", "scores", "distance_m",
                      "elevation_deg", "fdcm_model_id", "coverage", "id_score", "fit"])


def empty_detections() -> pd.DataFrame:
    """A detections table with no rows and the contract's column types."""
    global _EMPTY
    if _EMPTY is None:  # built once: the 16 typed columns cost ~10 ms per frame (pandas)
        _EMPTY = _empty_detections()
    return _EMPTY.copy()


_EMPTY = None


def _empty_detections() -> pd.DataFrame:
    df = pd.DataFrame({c: pd.Series(dtype="float64") for c in DETECTION_COLUMNS})
    for c in ("det_id", "blob_id", "iterations"):
        df[c] = df[c].astype("int64")
    for c in ("converged", "accepted"):
        df[c] = df[c].astype(bool)
    for c in ("model_id", "reason", "scores", "fdcm_model_id", "fit"):
        df[c] = df[c].astype(object)
    return df


class TemplateViews:
    """A :data:`lampflow.d2co.PointSource` over one model's template views.

    Calling it with a pose ``T_C_O`` returns ``(view_id, points, point_dirs)`` of the view
    whose direction (object → camera, frame O) is nearest the pose's line of sight
    (``lampflow.templatedb.nearest_views``): visibility depends on where the camera is
    relative to the lamp, not on the in-plane roll.
    """

    def __init__(self, db: ArrayTree, model_id: str, z_min_O: float = -np.inf,
                 emitter_xy: np.ndarray | None = None, emitter_margin_m: float = 0.003):
        sub = db.subtree(f"models/{model_id}")
        self.model = {k: np.asarray(sub[k]) for k in ("view_dir_O", "pt_offsets", "points",
                                                        "point_dirs")}
        self.z_min_O = float(z_min_O)
        self._views: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.emitter = None
        if emitter_xy is not None and len(emitter_xy) >= 3:
            poly = Polygon(np.asarray(emitter_xy, float)[:, :2]).buffer(-float(emitter_margin_m))
            self.emitter = poly if not poly.is_empty else None
        self._dirs = np.ascontiguousarray(self.model["view_dir_O"], float)
        self._ring = _simple_ring(self.emitter) if self.emitter is not None else None
        self._last_view = None  # (T_C_O bytes, view id) of the last nearest_view call

    def view(self, v: int):
        if v not in self._views:
            pts, dirs = view_slice(self.model, v, "points")
            pts, dirs = np.asarray(pts, float), np.asarray(dirs, float)
            keep = pts[:, 2] >= self.z_min_O
            self._views[v] = (pts[keep], dirs[keep])
        return self._views[v]

    def _above(self, v: int) -> np.ndarray:
        """Indices of view ``v``'s points on or above the emitter plane (z < 1 mm, frame O):
        the only ones the emitter can hide."""
        key = ("above", v)
        if key not in self._views:
            self._views[key] = np.flatnonzero(self.view(v)[0][:, 2] < 1e-3)
        return self._views[key]

    def nearest_view(self, T_C_O: np.ndarray) -> int:
        """``nearest_views(…, k=1)`` without the sort: the first view of largest cosine
        (what the stable argsort puts first). The line of sight is not normalised (a
        positive scale does not move the argmax), and the last pose's answer is kept:
        the optimizer asks again for the pose a round ended at (issue 10)."""
        key = T_C_O.tobytes()
        if self._last_view is not None and self._last_view[0] == key:
            return self._last_view[1]
        v = _nearest_view(self._dirs, np.ascontiguousarray(T_C_O, np.float64))
        if v < 0:  # camera at the lamp origin: camera_dir_O's rotation-only fallback
            v = int(np.argmax(self._dirs @ camera_dir_O(T_C_O)))
        self._last_view = (key, v)
        return v

    accepts_max_points = True  # see lampflow.d2co.PointSource

    def view_of(self, T_C_O: np.ndarray) -> int:
        return self.nearest_view(T_C_O)

    def __call__(self, T_C_O: np.ndarray, max_points: int = 0):
        """``(view_id, points, dirs)``; with ``max_points`` > 0 only
        ``lampflow.d2co.subsample`` of them (the same points, without copying the rest)."""
        v, pts, dirs, idx = self.visible(T_C_O, max_points)
        if idx is None:
            return v, pts, dirs
        return v, pts[idx], dirs[idx]

    def round_points(self, T_C_O: np.ndarray, max_points: int, step_m: float):
        """``(view_id, P, D, P + step_m·D)`` of :meth:`__call__`'s points, for a compiled
        optimizer round (``lampflow.d2co.refine_pose``): one compiled gather, no numpy temporaries."""
        v, pts, dirs, idx = self.visible(T_C_O, max_points)
        return (v, *gather_round(pts, dirs, idx, step_m))

    def visible(self, T_C_O: np.ndarray, max_points: int = 0):
        """``(view_id, view points, view dirs, idx)``: what :meth:`__call__` returns is
        ``points[idx], dirs[idx]`` (all of them when ``idx`` is None), without the gather."""
        v = self.nearest_view(T_C_O)
        pts, dirs = self.view(v)
        idx = None
        if self.emitter is not None and len(pts):
            c = -T_C_O[:3, :3].T @ T_C_O[:3, 3]
            if self._ring is not None and c[2] > 0:
                # one compiled pass: the points behind_emitter keeps, then their subsample
                return v, pts, dirs, _visible_strided(pts, self._above(v), c, 1e-3, self._ring, int(max_points))
            if self._ring is not None:  # the compiled path of behind_emitter, as kept indices
                idx = _visible_ring(pts, c, 1e-3, self._ring) if c[2] > 0 else None
            else:
                idx = np.flatnonzero(~behind_emitter(pts, T_C_O, self.emitter))
        n = len(pts) if idx is None else len(idx)
        if 0 < max_points < n:
            sub = subsample(n, max_points)
            idx = sub if idx is None else idx[sub]
        return v, pts, dirs, idx


_VIEWS: dict = {}  # id(templates) -> (weakref to it, {(model, z_min, emitter): TemplateViews})


def template_views(templates: ArrayTree, model_id: str, z_min_O: float, emitter_xy) -> TemplateViews:
    """The :class:`TemplateViews` of a model, kept per process for as long as the template
    DB object lives (the engine memoises global inputs per process): each view's
    suspension-filtered points are then built once, not again in every frame."""
    import weakref
    ent = _VIEWS.get(id(templates))
    if ent is None or ent[0]() is not templates:
        for k in [k for k, (ref, _) in _VIEWS.items() if ref() is None]:
            del _VIEWS[k]
        ent = _VIEWS[id(templates)] = (weakref.ref(templates), {})
    key = (model_id, float(z_min_O), None if emitter_xy is None else np.asarray(emitter_xy, float).tobytes())
    tv = ent[1].get(key)
    if tv is None:
        tv = ent[1][key] = TemplateViews(templates, model_id, z_min_O, emitter_xy)
    return tv


def behind_emitter(points_O: np.ndarray, T_C_O: np.ndarray, emitter, eps_m: float = 1e-3,
                   ring: np.ndarray | None = None) -> np.ndarray:
    """Mask of points seen *through* the emitter polygon (frame O, z = 0) from the camera.

    The lit emitter is the brightest, usually saturated, surface in view (what the
    candidates stage thresholds): structure behind it — a recessed reflector, louvre
    blades seen through the opening — does not show as edges. A point on or above the
    emitter plane (z < eps, O's +z points to the floor) is hidden when the ray from the
    camera to it crosses z = 0 inside the emitter polygon (shrunk by a margin, so the
    opening's rim stays): louvre blades' bottom edges lie on the plane itself. The template views'
    depth test cannot know this: in the mesh the emitter of a louvred luminaire is an
    opening. ``ring``: the polygon's exterior ring (:func:`_simple_ring`), if the caller
    holds it already.
    """
    c = -T_C_O[:3, :3].T @ T_C_O[:3, 3]
    P = np.asarray(points_O, float)
    if c[2] <= 0:
        return np.zeros(len(P), bool)
    ring = _simple_ring(emitter) if ring is None else ring
    if ring is not None:
        return _behind_ring(np.ascontiguousarray(P), c, float(eps_m), ring)
    above = P[:, 2] < eps_m
    out = np.zeros(len(P), bool)
    if not above.any():
        return out
    Pa = P[above]
    s = c[2] / (c[2] - Pa[:, 2])
    x = c[0] + s * (Pa[:, 0] - c[0])
    y = c[1] + s * (Pa[:, 1] - c[1])
    out[above] = contains_xy(emitter, x, y)
    return out


def _simple_ring(poly):
    """(M, 2) exterior ring of a polygon without holes (``None`` otherwise: use shapely)."""
    if getattr(poly, "geom_type", "") != "Polygon" or len(poly.interiors):
        return None
    return np.ascontiguousarray(np.asarray(poly.exterior.coords, float)[:, :2])


@numba.njit(cache=True, nogil=True)
def _nearest_view(dirs, T):
    # argmax over views of dirs · (−Rᵀt) (the unnormalised line of sight, frame O): the
    # first of the largest, as np.argmax; −1 when the camera sits at the lamp origin.
    # Hand-written: the numpy version (transpose, two matmuls, argmax) was a third of the
    # point source's cost per optimizer round.
    d0 = -(T[0, 0] * T[0, 3] + T[1, 0] * T[1, 3] + T[2, 0] * T[2, 3])
    d1 = -(T[0, 1] * T[0, 3] + T[1, 1] * T[1, 3] + T[2, 1] * T[2, 3])
    d2 = -(T[0, 2] * T[0, 3] + T[1, 2] * T[1, 3] + T[2, 2] * T[2, 3])
    if d0 == 0.0 and d1 == 0.0 and d2 == 0.0:
        return -1
    best, arg = -np.inf, 0
    for k in range(dirs.shape[0]):
        c = dirs[k, 0] * d0 + dirs[k, 1] * d1 + dirs[k, 2] * d2
        if c > best:
            best, arg = c, k
    return arg


@numba.njit(cache=True, nogil=True)
def _visible_ring(P, c, eps, ring):
    # indices of the points _behind_ring does not hide (np.flatnonzero(~mask) in one pass)
    hidden = _behind_ring(P, c, eps, ring)
    out = np.empty(P.shape[0], np.int64)
    n = 0
    for k in range(P.shape[0]):
        if not hidden[k]:
            out[n] = k
            n += 1
    return out[:n]


@numba.njit(cache=True, nogil=True, inline="always")
def _in_ring(x, y, ring, m):
    """Even-odd crossing test of (x, y) against the closed ring's first m edges."""
    inside = False
    for i in range(m):
        yi, yj = ring[i, 1], ring[i + 1, 1]
        if (yi > y) != (yj > y):
            xi, xj = ring[i, 0], ring[i + 1, 0]
            if x < xi + (y - yi) * (xj - xi) / (yj - yi):
                inside = not inside
    return inside


@numba.njit(cache=True, nogil=True, inline="always")
def _ring_box(ring):
    """(xmin, xmax, ymin, ymax) of the ring's vertices."""
    xmin, xmax = ring[0, 0], ring[0, 0]
    ymin, ymax = ring[0, 1], ring[0, 1]
    for i in range(1, ring.shape[0]):
        xmin = min(xmin, ring[i, 0])
        xmax = max(xmax, ring[i, 0])
        ymin = min(ymin, ring[i, 1])
        ymax = max(ymax, ring[i, 1])
    return xmin, xmax, ymin, ymax


@numba.njit(cache=True, nogil=True, inline="always")
def _ray_in_ring(P, k, c, eps, ring, m, xmin, xmax, ymin, ymax):
    """Whether the ray from c through point k (z < eps) crosses z = 0 inside the ring
    (within its bounding box first: outside it no odd number of crossings is possible)."""
    if not P[k, 2] < eps:
        return False
    s = c[2] / (c[2] - P[k, 2])
    x = c[0] + s * (P[k, 0] - c[0])
    y = c[1] + s * (P[k, 1] - c[1])
    if x < xmin or x > xmax or y < ymin or y > ymax:
        return False
    return _in_ring(x, y, ring, m)


@numba.njit(cache=True, nogil=True)
def _visible_strided(P, above, c, eps, ring, max_points):
    # TemplateViews.__call__'s indices in one pass: the points _behind_ring keeps (testing
    # only ``above``, the points with z < eps, and only those whose ray crosses z = 0
    # inside the ring's bounding box: outside it the even–odd test cannot count an odd
    # number of crossings), then with max_points > 0 lampflow.d2co.subsample of them
    # (np.linspace(0, n − 1, max_points).round(): i·step, last = n − 1, half to even).
    # Hand-written: the numpy version (mask, flatnonzero, linspace, two gathers) cost a
    # fifth of each optimizer round.
    N = P.shape[0]
    m = ring.shape[0] - 1
    xmin, xmax, ymin, ymax = _ring_box(ring)
    # the hidden points as a sorted index list (``above`` is np.flatnonzero's: increasing),
    # not an N-long mask: most views hide none (no ray crosses the ring's box), and then the
    # kept points are range(N) and its subsample i·step, without a pass over N
    hid = np.empty(above.shape[0], np.int64)
    nh = 0
    for j in range(above.shape[0]):
        k = above[j]
        if _ray_in_ring(P, k, c, eps, ring, m, xmin, xmax, ymin, ymax):
            if nh > 0 and k <= hid[nh - 1]:
                return _visible_strided_mask(P, above, c, eps, ring, max_points)  # not increasing
            hid[nh] = k
            nh += 1
    n = N - nh
    if max_points <= 0 or n <= max_points:
        vis = np.empty(n, np.int64)
        h, j = 0, 0
        for k in range(N):
            if h < nh and hid[h] == k:
                h += 1
            else:
                vis[j] = k
                j += 1
        return vis
    out = np.empty(max_points, np.int64)
    if max_points == 1:
        out[0] = _kth_kept(0, hid, nh, 0)[0]
        return out
    step = (n - 1) / (max_points - 1)
    h = 0
    for i in range(max_points):
        yv = i * step if i < max_points - 1 else float(n - 1)
        out[i], h = _kth_kept(int(np.rint(yv)), hid, nh, h)
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _kth_kept(j, hid, nh, h):
    """(index of the j-th point (0-based) not in the sorted list ``hid[:nh]``, the number of
    hidden indices below it); ``h``: that number for an earlier (smaller) j, to walk on from."""
    while h < nh and hid[h] <= j + h:
        h += 1
    return j + h, h


@numba.njit(cache=True, nogil=True)
def _visible_strided_mask(P, above, c, eps, ring, max_points):
    # _visible_strided by an N-long mask (its first form), for an ``above`` not increasing
    N = P.shape[0]
    hidden = np.zeros(N, np.bool_)
    m = ring.shape[0] - 1
    xmin, xmax, ymin, ymax = _ring_box(ring)
    for j in range(above.shape[0]):
        k = above[j]
        hidden[k] = _ray_in_ring(P, k, c, eps, ring, m, xmin, xmax, ymin, ymax)
    vis = np.empty(N, np.int64)
    n = 0
    for k in range(N):
        if not hidden[k]:
            vis[n] = k
            n += 1
    if max_points <= 0 or n <= max_points:
        return vis[:n]
    out = np.empty(max_points, np.int64)
    if max_points == 1:
        out[0] = vis[0]
        return out
    step = (n - 1) / (max_points - 1)
    for i in range(max_points):
        yv = i * step if i < max_points - 1 else float(n - 1)
        out[i] = vis[int(np.rint(yv))]
    return out


@numba.njit(cache=True, nogil=True)
def _behind_ring(P, c, eps, ring):
    # behind_emitter for a polygon without holes, in one pass: even–odd crossing test of
    # each ray's z = 0 crossing. Hand-written: shapely's contains_xy (plus numpy masks) on
    # the ~10⁴ points of a view, once per optimizer round, cost more than the optimizer.
    # A point exactly on the ring may go either way (shapely: outside); the ring is the
    # emitter shrunk by a margin, which template points do not lie on.
    out = np.zeros(P.shape[0], np.bool_)
    m = ring.shape[0] - 1
    for k in range(P.shape[0]):
        if not P[k, 2] < eps:
            continue
        s = c[2] / (c[2] - P[k, 2])
        x = c[0] + s * (P[k, 0] - c[0])
        y = c[1] + s * (P[k, 1] - c[1])
        out[k] = _in_ring(x, y, ring, m)
    return out


def body_z_min(catalogue, model_id: str) -> float:
    """Lowest z (frame O, m) of the luminaire body: the suspension (wires, rods, canopy)
    lies beyond the body height ``meta.dimensions_m[2]`` (catalogue: body without
    suspension) towards the ceiling (−z). Suspension length depends on the installation
    (scenes hang the same model 0.4 or 0.5 m), and 4 mm wires are ≤ 1 px wide at survey
    distances, so their template points are excluded from refinement and scoring. The
    4 mm tolerance is the synthetic builder's (lampflow/synth/build.py)."""
    models = getattr(catalogue, "models", None) or {}
    m = models.get(model_id)
    dims = (getattr(m, "meta", None) or {}).get("dimensions_m") if m is not None else None
    if dims is None or len(dims) < 3:
        return -np.inf
    return -(float(dims[2]) + 0.004)


def catalogue_ids(catalogue) -> list[str]:
    return list(getattr(catalogue, "models", {}) or {})


def _blob_groups(sel: pd.DataFrame) -> list:
    """``[(blob_id, [(model_id, cost, T_C_O), …]), …]`` by ascending blob id (rows with a
    model id and a finite cost), each blob's
    rows in (rank, model_id) order (a stable sort: ties keep table order) — what
    ``sel.sort_values(["rank", "model_id"], kind="stable").groupby("blob_id")`` iterates,
    on plain arrays: pandas' per-blob ``groupby``/``itertuples`` (string columns) cost more
    per frame than a refined model's optimisation."""
    blob = sel["blob_id"].to_numpy(np.int64)
    model = [str(m) for m in sel["model_id"].tolist()]
    rank = sel["rank"].to_numpy()
    cost = sel["cost"].to_numpy(float)
    tq = np.stack([sel[c].to_numpy(float) for c in POSE_COLUMNS], axis=1)
    # only rows with a model and a finite FDCM cost take part
    order = sorted((i for i in range(len(blob)) if model[i] != "" and np.isfinite(cost[i])),
                   key=lambda i: (rank[i], model[i]))
    groups: dict = {}
    for i in order:
        groups.setdefault(int(blob[i]), []).append(i)
    return [(b, [(model[i], float(cost[i]), pose_from_tq(tq[i])) for i in groups[b]])
            for b in sorted(groups)]


def templates_models(templates: ArrayTree) -> set[str]:
    return {k.split("/")[1] for k in templates.keys() if k.startswith("models/") and k.endswith("/points")}


def emitter_polygon_O(catalogue, model_id: str):
    models = getattr(catalogue, "models", None) or {}
    return np.asarray(models[model_id].emitter_corners, float) if model_id in models else None


def emitter_area(catalogue, model_id: str) -> float:
    """Emitter polygon area (m²) of a catalogue model (shoelace, frame O xy)."""
    c = np.asarray(catalogue.models[model_id].emitter_corners, float)[:, :2]
    return float(abs(np.dot(c[:, 0], np.roll(c[:, 1], -1)) - np.dot(c[:, 1], np.roll(c[:, 0], -1))) / 2)


def identification_score(phi: float, cov: Coverage, how: str) -> float:
    """The value the blob's model is chosen by (highest wins)."""
    if how == "phi":
        return float(phi)
    if how == "f":
        return float(cov.f)
    if how == "phi_f":
        return float(phi * cov.f)
    if how == "phi_r":
        return float(phi * cov.recall)
    raise ValueError(f"identify_by must be phi | f | phi_f | phi_r, not {how!r}")


def elevation_deg(T_C_O: np.ndarray) -> float:
    """Angle (deg) between the lamp → camera line of sight and the lamp's emitter plane."""
    cam_O = -T_C_O[:3, :3].T @ T_C_O[:3, 3]
    return float(np.degrees(np.arcsin(min(1.0, abs(cam_O[2]) / max(np.linalg.norm(cam_O), 1e-12)))))


def _roi_of_blob(rois: pd.DataFrame) -> dict:
    """blob id → the first ROI row (in table order) whose ``blob_ids`` hold it."""
    out: dict = {}
    # plain column lists, not itertuples/to_dict: pandas' row access costs ms per frame
    cols = [c for c in ("roi_id", "x0", "y0", "x1", "y1", "blob_ids") if c in rois.columns]
    for r in (_Row(zip(cols, vals)) for vals in zip(*(rois[c].tolist() for c in cols))):
        ids = json.loads(r.blob_ids) if isinstance(r.blob_ids, str) else list(r.blob_ids)
        for i in ids:
            out.setdefault(int(i), r)
    return out


class _Row(dict):
    """A table row as a dict with attribute access (``r.roi_id``)."""
    __getattr__ = dict.__getitem__


def _roi_row(blob_id: int, rois: pd.DataFrame, cache: dict):
    """The ``rois`` row of the ROI holding ``blob_id`` (``None`` if none); the blob → ROI map
    is built once per frame in ``cache``."""
    if "_roi_of_blob" not in cache:
        cache["_roi_of_blob"] = _roi_of_blob(rois)
    return cache["_roi_of_blob"].get(int(blob_id))


def _roi_tensor(blob_id: int, rois: pd.DataFrame, tensors: ArrayTree, key: str,
                cache: dict | None = None):
    """The DT3 of the ROI holding ``blob_id`` (``None`` if there is none); ``cache`` (per
    frame) keeps the blob → ROI map and each ROI's tensor for the other blobs it holds."""
    cache = {} if cache is None else cache
    r = _roi_row(blob_id, rois, cache)
    if r is None:
        return None
    name = f"roi_{int(r.roi_id)}/{key}"
    if not has_roi_array(tensors, name):  # (dt3_smooth may be stored as a residual: tensors.roi_array)
        name = f"roi_{int(r.roi_id)}/dt3"
    if not has_roi_array(tensors, name):
        return None
    if name not in cache:
        cache[name] = DistanceTensor(roi_array(tensors, name), x0=float(r.x0), y0=float(r.y0))
    return cache[name]


def _roi_segments(blob_id: int, rois: pd.DataFrame, tensors: ArrayTree, params: dict,
                  cache: dict) -> SegmentSet | None:
    """The LSD segments (tensors stage: ``roi_{i}/segments``, frame px) of the ROI holding
    ``blob_id``, as a :class:`lampflow.d2co.SegmentSet` for the polish (``None`` if none)."""
    r = _roi_row(blob_id, rois, cache)
    if r is None:
        return None
    name = f"roi_{int(r.roi_id)}/segments"
    if name not in tensors:
        return None
    key = "_seg_" + name
    if key not in cache:
        segs = SegmentSet.from_array(np.asarray(tensors[name]),
                                     offset_px=float(params.get("polish_lsd_offset_px", 0.125)),
                                     min_length_px=float(params.get("polish_min_segment_px", 0.0)))
        glare = float(params.get("polish_glare_level", 240.0))
        if glare > 0 and "_frame" in cache and len(segs):
            # segments along a saturated region's boundary: the emitter's glare edge,
            # ≈ 1.5 px outside its outline (d2co.saturation_shoulder) — not matched
            segs = segs.subset(segs.bright_side(cache["_frame"]) < glare)
        cache[key] = segs
    return cache[key]


class RimMask:
    """Template points (frame O) on a model's emitter outline: within ``tol_m`` of the
    emitter polygon's boundary in O's xy and of its plane z = 0.

    With ``lip_m`` > 0 (the bezel lip: the mesh's lowest point below the emitter plane,
    +z), :meth:`classify` also takes the lip's inner bottom edge — the points on the
    emitter polygon's xy at ``tol_m`` < z ≤ ``lip_m`` + ``tol_m``. On a side the camera is
    beyond ("near": the side's outward normal points towards the camera), the lip hides
    the emitter's rim and the lit region ends at that edge, so it gets the saturation
    shoulder as its target; on the other sides it lies outside the lit outline (the lip's
    inner wall is between) and gets no target: matched to segments it would take the
    emitter's glare edge, 0.7–0.8 px outside it (median signed residual at the
    ground-truth pose, lab seed 303 model_1, /tmp/s6c/h/diag.py)."""

    def __init__(self, emitter_xy: np.ndarray, tol_m: float = 0.003, lip_m: float = 0.0):
        from shapely.geometry import LinearRing
        xy = np.asarray(emitter_xy, float)[:, :2]
        self.ring = LinearRing(xy)
        self.tol = float(tol_m)
        self.lip = float(lip_m)
        self._xy = xy
        # outward normals of the polygon's sides (either orientation of the corners)
        e = np.roll(xy, -1, axis=0) - xy
        nrm = np.stack([e[:, 1], -e[:, 0]], axis=1) / np.maximum(np.hypot(e[:, 0], e[:, 1]), 1e-12)[:, None]
        area2 = np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])
        self._n = nrm if area2 > 0 else -nrm

    def __call__(self, P: np.ndarray) -> np.ndarray:
        from shapely import distance, points
        P = np.asarray(P, float)
        return (np.abs(P[:, 2]) < self.tol) & (distance(self.ring, points(P[:, :2])) < self.tol)

    def classify(self, P: np.ndarray, c_O: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(target, drop)`` bool masks of ``P`` for a camera at ``c_O`` (frame O):
        ``target`` — the lit outline's points (rim at z = 0, and the lip's inner bottom
        edge on near sides), to be matched to the saturation shoulder; ``drop`` — the
        lip's inner edge on the other sides: no residual."""
        from shapely import distance, points
        P = np.asarray(P, float)
        on_ring = distance(self.ring, points(P[:, :2])) < self.tol
        rim = on_ring & (np.abs(P[:, 2]) < self.tol)
        if self.lip <= self.tol:
            return rim, np.zeros(len(P), bool)
        lip = on_ring & (P[:, 2] >= self.tol) & (P[:, 2] <= self.lip + self.tol)
        # the side each lip point is on: the polygon side nearest it
        a, b = self._xy, np.roll(self._xy, -1, axis=0)
        ab = b - a
        q = P[:, None, :2] - a[None]
        f = np.clip(np.sum(q * ab[None], axis=2) / np.maximum(np.sum(ab * ab, axis=1), 1e-12)[None], 0, 1)
        d = np.hypot(*(q - f[..., None] * ab[None]).transpose(2, 0, 1))
        side = np.argmin(d, axis=1)
        near = np.sum(self._n[side] * (np.asarray(c_O, float)[None, :2] - P[:, :2]), axis=1) > 0
        return rim | (lip & near), lip & ~near


def rim_mask(catalogue, model_id: str, lip: bool = True):
    """The :class:`RimMask` of a model (``None`` without an emitter polygon); ``lip``: with
    its bezel lip, the mesh's largest z (below the emitter plane)."""
    poly = emitter_polygon_O(catalogue, model_id)
    if poly is None or len(poly) < 3:
        return None
    lip_m = 0.0
    if lip:
        mesh = getattr(catalogue.models[model_id], "mesh", None)
        if mesh is not None:
            lip_m = max(float(np.asarray(mesh.bounds)[1, 2]), 0.0)
    return RimMask(poly, lip_m=lip_m)


def polish_result(m: str, res, segments: SegmentSet | None, views: dict, camera: Camera,
                  params: dict, frame: np.ndarray | None = None, rim=None):
    """``res`` with its pose polished on the ROI's segments (:func:`lampflow.d2co.polish_pose`)."""
    if segments is None or not len(segments):
        return res
    pr = polish_pose(segments, camera, res.T_C_O, views[m], max_points=int(params["max_points"]),
                     max_dist_px=float(params.get("polish_max_dist_px", 2.0)),
                     angle_tol_deg=float(params.get("polish_angle_tol_deg", 10.0)),
                     huber_delta=float(params.get("polish_huber_px", 0.5)),
                     rounds=int(params.get("polish_rounds", 4)),
                     R_W_C=params.get("_R_W_C"),
                     tilt_sigma_deg=float(params.get("polish_tilt_sigma_deg", TILT_SIGMA_DEG)),
                     prior_rot=float(params.get("polish_prior_rot", 0.0)),
                     prior_t=float(params.get("polish_prior_t", 0.0)),
                     max_step_px=float(params.get("polish_max_step_px", 1.5)),
                     min_depth_m=float(params["min_depth_m"]),
                     image=frame if params.get("polish_shoulder", True) else None, rim=rim,
                     rim_drop=float(params.get("polish_shoulder_drop", 6.0)),
                     shoulder_offset_sigma_px=float(params.get("polish_shoulder_offset_sigma_px", 0.0)))
    return type(res)(T_C_O=pr.T_C_O, iterations=res.iterations, converged=res.converged,
                     cost=res.cost, view_id=res.view_id, n_points=res.n_points)


def refine_with_early_rejection(tensor, camera: Camera, starts: list, views: dict, opt: dict,
                                ratio: float, after: int) -> tuple[dict, dict]:
    """D²CO of a blob's models with early rejection: every model gets ``after`` iterations
    (``refine_pose`` with that budget: whole rounds of ``reselect_every``), then a model
    whose robust cost per point (``RefineResult.cost``, px) exceeds ``ratio`` × the lowest
    one's is dropped, and the others continue from where they stopped with the rest of the
    budget (a round boundary: the trust radius restarts every round anyway, so a kept
    model's fit is the one it would have had, tests/test_refinement.py). ``after``: rounds.
    Measured after one round (/tmp/s5c/early.py, early_an.py), the ratio of the model
    identified without rejection reached 3.74× (lab seed 303, 277 blobs) and 2.29× (demo,
    289 blobs), the true model's 3.06× (lab; a blob identified wrongly anyway) and 2.40×:
    4.0 keeps them all and drops 25 % of the models. Returns ``({model: RefineResult} of the
    kept, {model: RefineResult} of the rejected, at their early pose)``; a model without
    points (cost NaN) is kept."""
    early = {m: refine_pose(tensor, camera, T0, views[m], **dict(opt, max_rounds=after))
             for m, T0 in starts}
    costs = [r.cost for r in early.values() if np.isfinite(r.cost)]
    if not costs:
        return early, {}
    limit = ratio * min(costs) + 1e-9
    kept, rejected = {}, {}
    for m, r0 in early.items():
        if r0.cost > limit:
            rejected[m] = r0
        elif r0.converged or r0.iterations >= opt["max_iterations"]:
            kept[m] = r0
        else:
            r1 = refine_pose(tensor, camera, r0.T_C_O, views[m],
                             **dict(opt, max_iterations=opt["max_iterations"] - r0.iterations))
            r1.iterations += r0.iterations
            r1.evaluations += r0.evaluations
            kept[m] = r1
    return kept, rejected


def self_eval(m: str, res, views: dict, camera: Camera, gradient: ImageGradient, score_opt: dict) -> dict:
    """φ of a refined pose, with the projected points kept for the coverage."""
    ps = views[m]
    if hasattr(ps, "visible"):  # one compiled pass over the view's points, no gather (issue 10)
        _, pts, dirs, idx = ps.visible(res.T_C_O)
        s, uv, th = project_and_score(gradient, camera, res.T_C_O, pts, dirs, idx, **score_opt)
        return {"phi": float(s), "res": res, "uv": uv, "th": th}
    _, pts, dirs = ps(res.T_C_O)
    uv, th = project_edges(camera, res.T_C_O[:3, :3], res.T_C_O[:3, 3], pts, dirs)
    s = float(score_points(gradient, uv, th, **score_opt).mean()) if len(pts) else 0.0
    return {"phi": s, "res": res, "uv": uv, "th": th}


def _hull_candidates(p: np.ndarray) -> np.ndarray:
    """``p`` without the points strictly inside the quadrilateral of its extreme points
    (leftmost, topmost, rightmost, bottommost; Akl–Toussaint): they cannot be hull
    vertices, so ``cv2.convexHull`` gives the same polygon from far fewer of the blob's
    ~3·10⁴ projected points (the sort was 5 % of the stage). Degenerate quadrilaterals
    (repeated extremes) filter nothing. A float32 (N, 2) ``p`` without NaN is filtered by
    the octagon of eight extremes instead (:func:`_hull_keep`, a subset of the same
    candidates: the same hull)."""
    if len(p) < 8:
        return p
    if p.dtype == np.float32 and p.ndim == 2 and p.shape[1] == 2:
        keep = _hull_keep(np.ascontiguousarray(p))  # the octagon's candidates (fewer: a subset of these)
        if keep is not None:
            return p[keep]
    q = p[[np.argmin(p[:, 0]), np.argmin(p[:, 1]), np.argmax(p[:, 0]), np.argmax(p[:, 1])]].astype(np.float64)
    x, y = p[:, 0].astype(np.float64), p[:, 1].astype(np.float64)
    cross = [(q[(i + 1) % 4, 0] - q[i, 0]) * (y - q[i, 1]) - (q[(i + 1) % 4, 1] - q[i, 1]) * (x - q[i, 0])
             for i in range(4)]
    inside = ((cross[0] > 0) & (cross[1] > 0) & (cross[2] > 0) & (cross[3] > 0)) | \
             ((cross[0] < 0) & (cross[1] < 0) & (cross[2] < 0) & (cross[3] < 0))
    return np.ascontiguousarray(p[~inside])


@numba.njit(cache=True, nogil=True)
def _hull_keep(p):
    # indices (in order) of the points of a float32 (N, 2) array not strictly inside the
    # octagon of its extreme points in the directions x, x+y, y, y−x, −x, −x−y, −y, x−y
    # (float64 sums of the float32 values; the first extreme of each, as argmax): they cannot
    # be hull vertices or lie on the hull, so cv2.convexHull gives the same polygon from a
    # third of the quadrilateral's candidates (lab s303: 20.8k points, quadrilateral 7.6k,
    # octagon 2.5k; hull 2.1× faster). Strictly inside = strictly on one side of all eight
    # edges (all float64 cross products > 0, or all < 0; repeated extremes are one vertex,
    # fewer than 3: nothing filtered). None when a coordinate is NaN: the numpy path.
    n = p.shape[0]
    best = np.empty(8)
    arg = np.zeros(8, np.int64)
    for k in range(n):
        x = np.float64(p[k, 0])
        y = np.float64(p[k, 1])
        if x != x or y != y:
            return None
        val = (x, x + y, y, y - x, -x, -(x + y), -y, x - y)
        for j in range(8):
            if k == 0 or val[j] > best[j]:
                best[j] = val[j]
                arg[j] = k
    # the octagon's vertices without repeats (a repeated extreme is a zero-length edge,
    # whose cross product 0 would keep every point)
    qx = np.empty(9)
    qy = np.empty(9)
    nv = 0
    for j in range(8):
        x = np.float64(p[arg[j], 0])
        y = np.float64(p[arg[j], 1])
        if nv == 0 or x != qx[nv - 1] or y != qy[nv - 1]:
            qx[nv] = x
            qy[nv] = y
            nv += 1
    while nv > 1 and qx[nv - 1] == qx[0] and qy[nv - 1] == qy[0]:
        nv -= 1
    keep = np.empty(n, np.int64)
    if nv < 3:
        for k in range(n):
            keep[k] = k
        return keep
    qx[nv] = qx[0]
    qy[nv] = qy[0]
    m = 0
    for k in range(n):
        x = np.float64(p[k, 0])
        y = np.float64(p[k, 1])
        pos = 0
        neg = 0
        for i in range(nv):
            c = (qx[i + 1] - qx[i]) * (y - qy[i]) - (qy[i + 1] - qy[i]) * (x - qx[i])
            pos += c > 0
            neg += c < 0
        if not (pos == nv or neg == nv):
            keep[m] = k
            m += 1
    return keep[:m]


def score_results(results: dict, edges: EdgeMap, params: dict) -> None:
    """Edge coverage and identification score of every refined model of a blob, against
    the blob's lamp region: the convex hull of every refined model's projection."""
    allp = np.concatenate([v["uv"] for v in results.values() if len(v["uv"])] or [np.zeros((0, 2))])
    region = cv2.convexHull(_hull_candidates(allp.astype(np.float32))).reshape(-1, 2).astype(float) \
        if len(allp) >= 3 else None
    pixels = region_edge_pixels(edges, region) if region is not None else None  # once per blob
    for v in results.values():
        cov = (edge_coverage(edges, v["uv"], v["th"], region, float(params.get("coverage_radius_px", 2.0)),
                             region_pixels=pixels)
               if region is not None and len(v["uv"]) else Coverage(0.0, 0.0, 0.0, 0))
        v["cov"] = cov
        v["id"] = identification_score(v["phi"], cov, str(params.get("identify_by", "phi_f")))


STOP_MOTION_PX = 0.02  # shipped default of stop_motion_px (pipeline.yaml)
TILT_SIGMA_DEG = 0.5  # shipped default of tilt_sigma_deg / polish_tilt_sigma_deg (pipeline.yaml)


def frame_rotation_in_world(frame_poses, extrinsic=None) -> np.ndarray | None:
    """``R_W_C`` of this frame (``T_W_C = T_W_D · T_D_C``, world z up, DESIGN §2) from its
    row of the engine's ``frame_poses`` (``tx … qw`` = ``T_W_D``) or a 4×4 ``T_W_D``;
    ``extrinsic`` ``T_D_C`` (None = identity). None without a (finite) pose."""
    if frame_poses is None:
        return None
    if isinstance(frame_poses, pd.DataFrame):
        if not set(POSE_COLUMNS) <= set(frame_poses.columns):
            return None
        tq = np.stack([frame_poses[c].to_numpy(float) for c in POSE_COLUMNS], axis=1)  # (dropna: ms per frame)
        ok = np.flatnonzero(np.isfinite(tq).all(axis=1))
        if not len(ok):
            return None
        T_W_D = pose_from_tq(tq[ok[0]])
    else:
        T_W_D = np.asarray(frame_poses, float).reshape(4, 4)
    T_D_C = np.eye(4) if extrinsic is None else np.asarray(extrinsic, float).reshape(4, 4)
    R = (T_W_D @ T_D_C)[:3, :3]
    return R if np.all(np.isfinite(R)) else None


def _densify(poly: np.ndarray, n: int = 8) -> np.ndarray:
    """A closed polygon's vertices with ``n`` points per edge (distortion bends its edges)."""
    P = np.asarray(poly, float)
    s = np.arange(n)[:, None] / n
    return np.concatenate([P[i] + s * (P[(i + 1) % len(P)] - P[i]) for i in range(len(P))])


class _BoxTree:
    """The box queries trimesh's ray broad phase (``ray_triangle_candidates``) asks of an rtree
    of the triangles' bounds, one call per ray, answered from one numpy test of all the rays'
    boxes (``ray_boxes``, trimesh's own ``ray_bounds``) against all triangles: the rtree's per-ray
    ctypes calls were 0.81 s of the 1.0 s it took to build the four catalogue models'
    :class:`LitRegion` (once per process). Inclusive box overlap, like the rtree's; these are
    only candidates, trimesh tests each exactly. Any other box is tested when asked."""

    def __init__(self, triangles: np.ndarray, ray_boxes: np.ndarray):
        self.lo, self.hi = triangles.min(1), triangles.max(1)
        self.bounds = np.r_[self.lo.min(0), self.hi.max(0)]  # rtree's interleaved (min xyz, max xyz)
        B = np.asarray(ray_boxes, float)
        C = np.ones((len(B), len(self.lo)), bool)
        for a in range(3):  # axis by axis: 2-D comparisons (an .all over a length-3 axis was 3× slower)
            C &= (self.lo[:, a] <= B[:, 3 + a, None]) & (self.hi[:, a] >= B[:, a, None])
        r, c = np.nonzero(C)
        self.known = dict(zip([b.tobytes() for b in B], np.split(c, np.cumsum(np.bincount(r, minlength=len(B)))[:-1])))

    def intersection(self, b):
        b = np.asarray(b, float)
        hit = self.known.get(b.tobytes())
        return hit if hit is not None else np.flatnonzero((self.lo <= b[3:]).all(1) & (self.hi >= b[:3]).all(1))


class LitRegion:
    """What of a model's lit surface a camera can see, from the catalogue mesh (frame O).

    The emissive surface is the emitter polygon at the depth ``z_e`` of the first surface a
    ray going up (−z) through the polygon meets (median over a grid; trimesh's ray caster):
    the diffuser on the opening (z_e = 0) for models 1–3, the reflector 40 mm up the
    louvred cavity for model_4 — what the synthetic surveys render lit (lampflow.synth.build
    does the same). The occluders are the model's own faces in front of that surface
    (the floor side, z > z_e; faces crossing the plane sliced at it): the bezel (6 mm) of a
    flush diffuser, the cavity walls (44 mm) and 15 transverse louvre blades of model_4.
    Seen from below at an angle, the blades and walls hide most of model_4's reflector
    (cut-off ≈ 28° above the emitter plane along the lamp, ≈ 14° across), while model_1's
    diffuser stays whole: the one image difference between the twins inside the lit blob.
    """

    def __init__(self, model, grid: int = 41, inset_m: float = 0.002):
        import trimesh  # the catalogue's own mesh library
        corners = np.asarray(model.emitter_corners, float)
        poly = Polygon(corners[:, :2]).buffer(-inset_m)
        x0, y0, x1, y1 = poly.bounds
        X, Y = np.meshgrid(np.linspace(x0, x1, grid), np.linspace(y0, y1, grid))
        X, Y = X.ravel(), Y.ravel()
        k = contains_xy(poly, X, Y)
        zs = model.mesh.bounds[1, 2] + 1.0
        # trimesh's ray caster (mesh.ray.intersects_location's own call), its broad phase given
        # _BoxTree instead of the mesh's rtree
        from trimesh.ray.ray_triangle import ray_bounds, ray_triangle_id
        tris = np.asarray(model.mesh.triangles, float)
        o = np.c_[X[k], Y[k], np.full(int(k.sum()), zs)]
        d = np.tile([0.0, 0.0, -1.0], (int(k.sum()), 1))
        lo = tris.reshape(-1, 3).min(0)
        tree = _BoxTree(tris, ray_bounds(o, d, np.r_[lo, tris.reshape(-1, 3).max(0)]))
        hit = ray_triangle_id(tris, o, d, triangles_normal=model.mesh.face_normals, tree=tree,
                              multiple_hits=False)[2]
        self.z_e = float(np.median(hit[:, 2])) if len(hit) else 0.0
        self.poly_O = _densify(np.c_[corners[:, :2], np.full(len(corners), self.z_e)])
        self.open_O = _densify(np.c_[corners[:, :2], np.zeros(len(corners))])
        V, F = trimesh.intersections.slice_faces_plane(
            np.asarray(model.mesh.vertices, float), np.asarray(model.mesh.faces),
            plane_normal=[0.0, 0.0, 1.0], plane_origin=[0.0, 0.0, self.z_e + 2e-4])[:2]
        tri = V[F]
        self.normal_O = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.centre_O = tri.mean(1)
        # each triangle as a closed polygon with its long edges densified (≤ 10 cm): the
        # lens distortion bends a 1.2 m edge by up to a pixel
        self.outline, pts = [], []
        for t in tri:
            ring = []
            for i in range(3):
                a, b = t[i], t[(i + 1) % 3]
                n = max(1, int(np.ceil(np.linalg.norm(b - a) / 0.1)))
                ring.append(a + (np.arange(n)[:, None] / n) * (b - a))
            ring = np.concatenate(ring)
            n0 = self.outline[-1].stop if self.outline else 0  # points so far
            self.outline.append(slice(n0, n0 + len(ring)))
            pts.append(ring)
        self.points_O = np.concatenate(pts) if pts else np.zeros((0, 3))
        self.starts = np.array([o.start for o in self.outline], np.int64)
        # lit polygon and opening in one array, one projectPoints per pose, and the occluder
        # points of camera-facing faces only in a second (three calls of all points were a fifth
        # of visible_lit_mask's time; cv2.projectPoints is per point, so the pixels are the same)
        self.all_O = np.concatenate([self.poly_O, self.open_O])
        self.n_poly, self.n_open = len(self.poly_O), len(self.open_O)
        self.n_pts = np.diff(np.r_[self.starts, len(self.points_O)]).astype(np.int64)  # points per face
        self.face_of_point = np.repeat(np.arange(len(self.starts)), self.n_pts)
        # the opening is emitter_overlap's densified emitter polygon (corners at z = 0): its
        # projection there is reused
        self.open_is_emitter = bool(np.array_equal(self.open_O, _densify(corners)))


_LIT: dict = {}


def lit_region(catalogue, model_id: str) -> LitRegion:
    """The model's :class:`LitRegion`, built once per catalogue model object."""
    model = catalogue.models[model_id]
    hit = _LIT.get(model_id)
    if hit is None or hit[0] is not model:
        hit = _LIT[model_id] = (model, LitRegion(model))
    return hit[1]


def visible_lit_mask(camera: Camera, T_C_O: np.ndarray, lit: LitRegion, shape: tuple,
                     supersample: int = 4, min_depth_m: float = 0.05):
    """``(opening, fraction, (x0, y0))`` of the model at pose ``T_C_O``, over the bounding
    box (clipped to an image of ``shape`` (H, W)) of its projected opening and lit polygon,
    at offset (x0, y0):

    * ``opening``: the pixels at least half inside the emitter polygon (z = 0, the opening);
    * ``fraction``: the share of the opening's projected area through which the lit
      surface is seen: its polygon minus every occluder face projected over it (painter's
      rule: all occluders lie between the lit plane and a camera on the floor side); 1 for
      a flush diffuser seen squarely, model_4 at 40° ≈ 0.5.

    Rasterised at ``supersample``× (2 mm blades are 0.3 px at 4 m). None when the polygon
    is behind the camera or outside the image; fraction 0 when its lit side faces away."""
    r = _lit_mask(camera, T_C_O, lit, shape, supersample, min_depth_m)
    return None if r is None else r[:3]


def _lit_mask(camera: Camera, T_C_O: np.ndarray, lit: LitRegion, shape: tuple, supersample: int,
              min_depth_m: float):
    """:func:`visible_lit_mask`'s ``(opening, fraction, (x0, y0), uv_opening)`` (None as it):
    also the projected opening polygon (``lit.open_O``, = :func:`emitter_overlap`'s densified
    emitter polygon), so that the caller need not project it again."""
    R, t = T_C_O[:3, :3], T_C_O[:3, 3]
    n0, n1 = lit.n_poly, lit.n_poly + lit.n_open
    if np.any(lit.poly_O @ R[2] + t[2] <= min_depth_m) or np.any(lit.open_O @ R[2] + t[2] <= min_depth_m):
        return None
    # camera.project's two calls, the rotation vector kept for the occluders' projection below
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(R))
    tvec = t.astype(np.float64)
    uv_all = cv2.projectPoints(lit.all_O.reshape(-1, 1, 3), rvec, tvec, camera.K, camera.dist)[0].reshape(-1, 2)
    uv0, uvo = uv_all[:n0], uv_all[n0:n1]
    H, W = shape[:2]
    x0, y0 = np.clip(np.floor(np.minimum(uv0.min(0), uvo.min(0))).astype(int), 0, [W, H])
    x1, y1 = np.clip(np.ceil(np.maximum(uv0.max(0), uvo.max(0))).astype(int) + 1, 0, [W, H])
    if x1 <= x0 or y1 <= y0:
        return None
    S = int(supersample)
    h, w = y1 - y0, x1 - x0

    def fine(uv):  # pixel coordinates → the fine grid (pixel centres at integers), 4 fractional bits
        return np.round(((uv - [x0, y0] + 0.5) * S - 0.5) * 16).astype(np.int32)

    op = np.zeros((h * S, w * S), np.uint8)
    cv2.fillPoly(op, [fine(uvo)], S * S, cv2.LINE_8, 4)
    # pixels at least half covered: INTER_AREA sums S×S blocks of S²-valued cells
    opening = cv2.resize(op, (w, h), interpolation=cv2.INTER_AREA) >= (S * S + 1) // 2
    c_O = -R.T @ t
    if c_O[2] <= lit.z_e:  # the lit side faces away from the camera
        return opening, 0.0, (x0, y0), uvo
    n_open = float(np.count_nonzero(op))
    if np.array_equal(uv0, uvo):
        # a flush lit surface (models 1–3: z_e = 0) projects to the opening itself: its fill
        # is op's, so op (no longer needed) becomes the lit mask instead of a second fill
        mk, poly = op, fine(uvo)
    else:
        mk = np.zeros((h * S, w * S), np.uint8)
        poly = fine(uv0)
        cv2.fillPoly(mk, [poly], S * S, cv2.LINE_8, 4)
    lo, hi = poly.min(0), poly.max(0)
    front = np.einsum("ij,ij->i", lit.normal_O, c_O - lit.centre_O) > 0
    if front.any():
        Xc = lit.points_O @ R.T + t
        if np.all(Xc[:, 2] > min_depth_m):
            P = lit.points_O[front[lit.face_of_point]]  # the camera-facing faces' points, face by face
            uv = fine(cv2.projectPoints(P.reshape(-1, 1, 3), rvec, tvec, camera.K, camera.dist)[0].reshape(-1, 2))
            n = lit.n_pts[front]
            starts = np.r_[0, np.cumsum(n)[:-1]]
            fmax = np.maximum.reduceat(uv, starts, axis=0)
            fmin = np.minimum.reduceat(uv, starts, axis=0)
            hit = (fmax >= lo).all(1) & (fmin <= hi).all(1)
            fill, line8 = cv2.fillPoly, cv2.LINE_8
            for s, e in zip(starts[hit].tolist(), (starts + n)[hit].tolist()):
                # one fill per face: cv2.fillPoly's even-odd rule would cancel overlaps
                fill(mk, [uv[s:e]], 0, line8, 4)
    fraction = float(np.count_nonzero(mk)) / max(n_open, 1.0)
    return opening, fraction, (x0, y0), uvo


def emitter_overlap(frame: np.ndarray, camera: Camera, poses: dict, catalogue, T_ref: np.ndarray,
                    ref_model: str, level: float, min_depth_m: float = 0.05,
                    min_best_iou: float = 0.3, visible: bool = False, share_tol: float = 0.1,
                    in_image: bool = False) -> dict:
    """IoU of each model's projected emitter polygon (at its refined pose, ``poses``) with
    the blob's saturated region: the pixels ≥ ``level`` of the 8-connected components that
    touch the emitter projected at the blob's coarse pose (``T_ref``, model ``ref_model``:
    the PnP pose the blob's hypotheses came from). The lit emitter is the one thing in the
    frame that certainly is the lamp; a shorter model fitted on part of a longer lamp's
    outline (model_2 on model_1 at 0.69× the distance) leaves half of it uncovered, which
    the edge terms (φ, coverage) do not see. ``{}`` (no information: the caller leaves
    the scores alone) when there is no saturated pixel there, or when no model reaches
    ``min_best_iou``: the lit region is then not one emitter (glare flooding into a bright
    surround). On the demo and lab surveys the best model's IoU was ≥ 0.75 in every
    accepted sighting (/tmp/s4e/emit.py).

    ``visible`` (True): each IoU is multiplied by ρ = min(1, (min(a, o) + ``share_tol``) /
    max(a, o)), a = the share of the model's projected opening its own mesh lets the lit
    surface show through, o = the blob's share of that opening (:func:`visible_lit_mask`);
    this tells model_1 from model_4. The tolerance absorbs what glare and blur do to a
    thin occluded strip (a flush diffuser's 6 mm bezel hides ~20 % of the opening at 10°
    elevation, which the saturated region barely shows); ``min_best_iou`` is tested on the
    IoU without ρ. ``in_image``: the union counts only the
    part of the projected polygon inside the frame (a lamp cut by the frame border is lit
    only up to it; else the whole model_1 polygon counts and a shorter model_2 fitted on the
    visible part wins the term)."""
    H, W = frame.shape[:2]

    def proj(m, T):
        P = _densify(emitter_polygon_O(catalogue, m))
        Xc = P @ T[:3, :3].T + T[:3, 3]
        if np.any(Xc[:, 2] <= min_depth_m):
            return None
        return camera.project(T, P)

    ref = proj(ref_model, T_ref)
    if ref is None:
        return {}
    lo, hi = ref.min(0), ref.max(0)
    pad = np.maximum(hi - lo, 10.0)
    x0, y0 = np.clip(np.floor(lo - pad).astype(int), 0, [W, H])
    x1, y1 = np.clip(np.ceil(hi + pad).astype(int) + 1, 0, [W, H])
    if x1 - x0 < 2 or y1 - y0 < 2:
        return {}
    sub = (frame[y0:y1, x0:x1] >= level).astype(np.uint8)
    if not sub.any():
        return {}
    n, lab = cv2.connectedComponents(sub, connectivity=8)

    def mask(uv):  # (inside, rows, cols): the polygon filled over its own bounding box in sub only
        # (sub is 3× the lamp each way); an integer-pixel shift of the 4-bit fixed-point vertices
        # (multiples of 16) leaves cv2.fillPoly's pixels unchanged, so the counts are the full fill's
        p = np.round((uv - [x0, y0]) * 16).astype(np.int32)
        a = np.maximum((p.min(0) >> 4) - 1, 0)
        b = np.minimum((p.max(0) >> 4) + 2, [sub.shape[1], sub.shape[0]])
        if np.any(b <= a):
            return np.zeros((0, 0), bool), slice(0, 0), slice(0, 0)
        mk = np.zeros((b[1] - a[1], b[0] - a[0]), np.uint8)
        cv2.fillPoly(mk, [p - (a << 4).astype(np.int32)], 1, cv2.LINE_8, 4)
        return mk.astype(bool), slice(a[1], b[1]), slice(a[0], b[0])

    mr, rr, cc = mask(ref)
    touch = np.unique(lab[rr, cc][mr & (sub[rr, cc] > 0)])
    touch = touch[touch > 0]
    if not len(touch):
        return {}
    blob = (lab == touch[0]) if len(touch) == 1 else np.isin(lab, touch)  # (the same mask; isin's sort is 10x dearer)
    a_blob = float(np.count_nonzero(blob))
    out, raw, fill = {}, {}, {}
    for m, T in poses.items():
        rho, uv = 1.0, None
        if visible:  # the part of the model's lit surface its own frame and louvres let through
            lit = lit_region(catalogue, m)
            r = _lit_mask(camera, T, lit, frame.shape, 4, min_depth_m)
            if r is None:
                out[m] = raw[m] = 0.0
                continue
            po, frac, (u0, v0), uvo = r
            if lit.open_is_emitter:  # the same points, the same pose: proj(m, T) would give uvo
                uv = uvo
            a0, b0 = max(u0, x0), max(v0, y0)
            a1, b1 = min(u0 + po.shape[1], x1), min(v0 + po.shape[0], y1)
            ov = (slice(b0 - v0, b1 - v0), slice(a0 - u0, a1 - u0)), (slice(b0 - y0, b1 - y0), slice(a0 - x0, a1 - x0))
            # the saturated share of the opening against the predicted lit share: cell for
            # cell alignment of model_4's louvres would make a 1-2 px pose error cost as much
            # as the wrong twin
            obs = float((po[ov[0]] & blob[ov[1]]).sum()) / max(float(po.sum()), 1.0) if a1 > a0 and b1 > b0 else 0.0
            rho = min(1.0, (min(frac, obs) + share_tol) / max(frac, obs)) if max(frac, obs) > 0 else 1.0
        if uv is None:
            uv = proj(m, T)
        if uv is None:
            out[m] = raw[m] = 0.0
            continue
        mu, rr, cc = mask(uv)
        fill[m] = (rho, uv, float((mu & blob[rr, cc]).sum()))
    if in_image and fill:  # the part of the emitter beyond the frame border cannot be lit in it
        # shapely's vectorised buffer/intersection/area: the same GEOS operations, one call for all models
        import shapely
        areas = shapely.area(shapely.intersection(
            shapely.buffer([Polygon(v[1]) for v in fill.values()], 0),
            shapely_box(-0.5, -0.5, W - 0.5, H - 0.5)))
    else:
        areas = [abs(cv2.contourArea(v[1].astype(np.float32))) for v in fill.values()]
    for (m, (rho, uv, inter)), area in zip(fill.items(), areas):
        raw[m] = inter / max(float(area) + a_blob - inter, 1.0)
        out[m] = rho * raw[m]
    out, raw = {m: out[m] for m in poses}, {m: raw[m] for m in poses}  # poses' order, as before
    # the "one emitter" test is on the polygon IoU: a louvred lamp's cells must not switch it off
    return out if raw and max(raw.values()) >= min_best_iou else {}


def apply_emitter_term(results: dict, frame: np.ndarray, camera: Camera, catalogue, T_ref: np.ndarray,
                       ref_model: str, params: dict) -> None:
    """Multiply each model's identification score by its :func:`emitter_overlap` to the
    power ``emitter_iou_power`` (0 = off); the IoU is kept as ``results[m]["e"]``."""
    k = float(params.get("emitter_iou_power", EMITTER_IOU_POWER))
    if k <= 0 or catalogue is None:
        return
    iou = emitter_overlap(frame, camera, {m: v["res"].T_C_O for m, v in results.items()}, catalogue,
                          T_ref, ref_model, float(params.get("emitter_level", 230.0)),
                          min_best_iou=float(params.get("emitter_min_iou", 0.3)),
                          visible={"polygon": False, "visible": True}[
                              str(params.get("emitter_region", EMITTER_REGION))],
                          share_tol=float(params.get("emitter_share_tol", EMITTER_SHARE_TOL)),
                          in_image=bool(params.get("emitter_in_image", EMITTER_IN_IMAGE)))
    for m, v in results.items():
        v["e"] = iou.get(m, float("nan"))
        if iou:
            v["id"] *= iou[m] ** k


EMITTER_IOU_POWER = 2.0  # shipped default of emitter_iou_power (pipeline.yaml)
EMITTER_REGION = "visible"  # shipped default of emitter_region (pipeline.yaml): polygon | visible
EMITTER_SHARE_TOL = 0.1  # shipped default of emitter_share_tol (pipeline.yaml)
EMITTER_IN_IMAGE = True  # shipped default of emitter_in_image (pipeline.yaml)


# --------------------------------------------------------------------------- lamps cut by the image border
def emitter_off_image_px(T_C_O: np.ndarray, corners_O: np.ndarray, camera: Camera) -> np.ndarray:
    """(k,) how far (px; ≤ 0: inside) each emitter corner projected with ``T_C_O`` lies beyond
    the image border (pixel-square outline, edges at −0.5 and W−0.5 / H−0.5). Pinhole: the
    distortion model is not defined far outside the image. +inf for a corner behind the camera."""
    X = np.asarray(corners_O, float) @ T_C_O[:3, :3].T + T_C_O[:3, 3]
    out = np.full(len(X), np.inf)
    front = X[:, 2] > 1e-6
    uv = X[front, :2] / X[front, 2:3] @ camera.K[:2, :2].T + camera.K[:2, 2]
    out[front] = np.max(np.stack([-0.5 - uv[:, 0], uv[:, 0] - (camera.width - 0.5),
                                  -0.5 - uv[:, 1], uv[:, 1] - (camera.height - 0.5)]), axis=0)
    return out


def border_cut_end(T_C_O: np.ndarray, corners_O: np.ndarray, camera: Camera, border_px: float) -> int:
    """The end of the emitter's long axis (x_O) that the image border cuts across: +1 or −1 when
    every corner of that end (x_O = ±a), and no corner of the other, comes within ``border_px``
    of the border or goes beyond it; 0 otherwise (whole in view, a corner only — demo frames
    30–32, a model_1 lamp 93 % in view —, both ends, or ``border_px`` < 0)."""
    if border_px < 0:
        return 0
    c = np.asarray(corners_O, float)
    near = emitter_off_image_px(T_C_O, c, camera) > -float(border_px)
    near_any = [bool(np.any(near[np.sign(c[:, 0]) == sg])) for sg in (1.0, -1.0)]
    near_all = [bool(np.all(near[np.sign(c[:, 0]) == sg])) for sg in (1.0, -1.0)]
    return 1 if near_all[0] and not near_any[1] else -1 if near_all[1] and not near_any[0] else 0


def missing_model_start(T0: np.ndarray, chosen_model: str, model_id: str, catalogue, camera: Camera,
                        border_px: float = -1.0, min_inside: float = 0.3) -> np.ndarray:
    """Start pose of a catalogue model FDCM had no hypothesis for, from the chosen model's
    coarse pose ``T0``.

    Whole in view: the translation scaled by √(emitter area ratio), as before — the same
    image polygon is a bigger emitter farther away.

    Cut by the image border at one end of the chosen model's long axis (x_O; within
    ``border_px`` of the border, :func:`border_cut_end`; −1 = never): the blob is the part of a
    lamp the image shows, so the area ratio is wrong (lab s303 frame 86, a model_1 lamp 51 %
    in view: model_2 chosen, model_1 started at 1.46× its depth, 1.2 m off). The end inside the
    image stays where it is instead: the depth is scaled by the emitter *width* ratio (the
    width, across x_O, is what the image shows whole) and the centre moved along x_O so that
    the new model's interior end lies on the chosen one's; the new model then runs on beyond
    the border. Only if at least ``min_inside`` of the new emitter's area then lies in the image
    (pinhole, as the candidates stage's ``border_min_inside_frac``): else the visible part is too
    short to tell that model from a shorter one, and the old rule stands (demo frames 26–27, a
    model_2 lamp 74 % in view: model_1 started 5 % inside won by φ 0.654 against 0.647). That
    share, measured through a pose fitted to the cut part, is rough: 0.48 for lab s303 frame
    86's lamp (51 % in view), 0.39 for the test's (49 %; tests/test_refinement.py), since a
    chosen model shorter than the visible part is fitted nearer than the lamp.
    """
    T = T0.copy()
    e0 = np.asarray(catalogue.models[chosen_model].emitter_corners, float)
    cut = border_cut_end(T0, e0, camera, border_px)
    a0, b0 = np.abs(e0[:, 0]).max(), np.abs(e0[:, 1]).max()
    if cut and a0 > 0 and b0 > 0:
        e1 = np.asarray(catalogue.models[model_id].emitter_corners, float)
        a1, b1 = np.abs(e1[:, 0]).max(), np.abs(e1[:, 1]).max()
        s = b1 / b0
        # the interior end x_O = −cut·a0 of the chosen model, seen at s× the depth, is the new one's −cut·a1
        T[:3, 3] = s * T0[:3, 3] + cut * (a1 - s * a0) * T0[:3, 0]
        if inside_fraction(T, e1, camera) >= min_inside:
            return T
        T = T0.copy()
    a_0 = emitter_area(catalogue, chosen_model)
    T[:3, 3] *= np.sqrt(emitter_area(catalogue, model_id) / a_0) if a_0 > 0 else 1.0
    return T


def continue_cut_models(tensor, camera: Camera, kept: dict, rejected: dict, views: dict, opt: dict,
                        catalogue, border_px: float, T_chosen: np.ndarray, chosen_model: str) -> None:
    """On a blob the image border cuts across one end of the chosen emitter (:func:`border_cut_end`
    at its coarse pose ``T_chosen``), take back from early rejection
    (:func:`refine_with_early_rejection`) the models whose emitter runs on beyond the image border
    at their early pose (a corner more than ``border_px`` out), and refine them on with the rest of
    the budget as the kept ones are. In place. Not on other blobs: there a model running out of
    view is a wrong one gone astray, and refining it on only widens the blob's lamp region for the
    coverage of the others (lab s404 frame 57, a model_1 lamp 98 % in view lost to model_4).

    Why: the rejection compares the cost per template point, and a point projected off the
    image costs the truncation distance (``DistanceTensor.outside_cost``, 30 px), so the true
    model of a lamp the image cuts was rejected on the points the image cannot show: lab s303
    frames 87 and 92, model_1 60 % / 59 % in view, 27.7–28.4 px per point even started at the
    ground-truth pose, and model_2 fitted inside the visible part won."""
    if catalogue is None or not border_cut_end(T_chosen, catalogue.models[chosen_model].emitter_corners,
                                               camera, border_px):
        return
    for m in [m for m, r in rejected.items()
              if np.any(emitter_off_image_px(
                  r.T_C_O, catalogue.models[m].emitter_corners, camera) > border_px)]:
        r0 = rejected.pop(m)
        if r0.converged or r0.iterations >= opt["max_iterations"]:
            kept[m] = r0
            continue
        r1 = refine_pose(tensor, camera, r0.T_C_O, views[m],
                         **dict(opt, max_iterations=opt["max_iterations"] - r0.iterations))
        r1.iterations += r0.iterations
        r1.evaluations += r0.evaluations
        kept[m] = r1


def identify_in_image(results: dict, camera: Camera, params: dict) -> None:
    """Identification score with φ over each model's in-image points, for the models some of
    whose points project off the image. In place, after :func:`score_results`, before the
    emitter term.

    φ gives an off-image point ``offimage_score`` (0.6, D²CO's "unknown"), so of the models of
    a lamp the image border cuts, the true, longer one — running on out of view — averages its
    in-image points with 0.6 for half its points, while a shorter model fitted inside the
    visible part does not (lab s303 frame 81, model_1 55 % in view, from the ground-truth pose:
    φ 0.749 against model_2's 0.867; over the in-image points 0.874 against 0.888). Edge
    coverage already counts in-image points only. φ_in = (n·φ − n_out·offimage_score) / n_in
    is exact for φ's rule (the in-image test of ``lampflow.d2co.score_points``) and equals φ when
    every point is in the image; a model with fewer than ``identify_in_image_min`` of its points
    in the image keeps φ. The detection's ``score`` (acceptance) stays the paper's φ."""
    W, H = camera.width, camera.height
    off = float(params["offimage_score"])
    lo = float(params.get("identify_in_image_min", 0.4))
    how = str(params.get("identify_by", "phi_f"))
    for v in results.values():
        uv = v["uv"]
        n = len(uv)
        if n == 0:
            continue
        n_in = int(np.count_nonzero((uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)))
        if n_in == n or n_in < lo * n:
            continue
        v["id"] = identification_score((v["phi"] * n - off * (n - n_in)) / n_in, v["cov"], how)


def identify_level(results: dict, best: str, tensor, camera: Camera, views: dict, opt: dict, gradient, score_opt: dict,
                   edges, frame, catalogue, T_chosen, chosen_model: str, params: dict) -> str:
    """The blob's model, checked against a larger rival that fits the lamp nearer level
    (``identify_level_sigma_deg`` > 0, needs the frame's pose; not in the paper).

    A model shorter than the lamp can trace a far, grazing lamp's outline — a thin parallelogram,
    widened by glare — by tilting: model_2 on model_1 lamps at 7–10 m and 11–16° above the emitter
    plane, refined to 0.7× the distance and 5–10° from level (the level-mounting prior of
    ``tilt_sigma_deg`` gives way to 300 points' residuals), while model_1's own fit, drawn short by
    the glare edge, covers the lit blob less well. φ·F·IoU² then ties or goes to model_2: 7 of the
    11 identification errors of lab s303's 600-frame survey (every 5th frame).

    Rivals: models with a larger emitter (area > 1.1×) whose identification score is at least
    ``identify_level_ratio`` × the winner's and whose D²CO pose is at least
    ``identify_level_tilt_margin_deg`` nearer level (world tilt through the frame's ``R_W_C``) than
    the winner's. The winner and its rivals are refined on from their poses with the level prior at
    σ = ``identify_level_sigma_deg`` (``identify_level_iterations`` more iterations), scored as
    usual (φ, coverage, in-image φ, the emitter term), and the best of them there is the blob's
    model. Only the choice changes: the model's pose, φ and ``fit`` entry stay those of the
    ordinary refinement (the level fits' identification scores are ``fit[m]["lv"]``).

    Only larger rivals (``identify_level_larger_only``, the default): a lamp partly hidden or cut by
    the border shows a level shorter lamp, and there a shorter rival refined level took the
    sighting from the true model. With rivals of either size (σ 0.2, tilt margin 0 or 1.5°) every switch
    from model_1 to model_2 was wrong: 5 on lab s303's 600 frames (475 L034, 56 % visible; 80
    L003, cut by the border; 120 L025 and two beyond 10 m), 1 on its 120 frames (119 L025)."""
    from lampflow.d2co import world_tilt_deg
    ratio = float(params.get("identify_level_ratio", 0.7))
    margin = float(params.get("identify_level_tilt_margin_deg", 0.5))
    larger = bool(params.get("identify_level_larger_only", True))
    top = results[best]["id"]
    if not top > 0:
        return best
    R_W_C = opt["R_W_C"]
    a_best = emitter_area(catalogue, best)
    t_best = world_tilt_deg(results[best]["res"].T_C_O, R_W_C)
    rivals = [m for m, v in results.items()
              if m != best and v["id"] >= ratio * top
              and (emitter_area(catalogue, m) > 1.1 * a_best if larger
                   else abs(emitter_area(catalogue, m) - a_best) > 0.1 * a_best)
              and t_best - world_tilt_deg(v["res"].T_C_O, R_W_C) >= margin]
    if not rivals:
        return best
    o = dict(opt, tilt_sigma_deg=float(params["identify_level_sigma_deg"]),
             max_iterations=int(params.get("identify_level_iterations", 30)))
    con = [best] + rivals
    lv = {m: dict(v) for m, v in results.items()}  # the other models keep their fits (the lamp region)
    for m in con:
        lv[m] = self_eval(m, refine_pose(tensor, camera, results[m]["res"].T_C_O, views[m], **o), views, camera,
                          gradient, score_opt)
    score_results(lv, edges, params)
    if params.get("identify_in_image", False):
        identify_in_image(lv, camera, params)
    apply_emitter_term(lv, frame, camera, catalogue, T_chosen, chosen_model, params)
    for m in con:
        results[m]["lv"] = lv[m]["id"]
    return max(con, key=lambda m: lv[m]["id"])


def _poses_tq(Ts: list) -> np.ndarray:
    """``lampflow.transforms.pose_to_tq`` of several 4×4 poses, (N, 7), with one
    ``Rotation.from_matrix`` call (bit-identical: scipy treats each matrix of a stack
    alike); one call per pose cost ~0.1 ms each, 3 % of the stage (issue 10)."""
    from scipy.spatial.transform import Rotation
    Ts = np.asarray(Ts, float).reshape(-1, 4, 4)
    q = Rotation.from_matrix(Ts[:, :3, :3]).as_quat()
    q[q[:, 3] < 0] *= -1  # qw >= 0, as pose_to_tq
    return np.concatenate([Ts[:, :3, 3], q], axis=1)


def refine_detections(frame: np.ndarray, camera: Camera, selection: pd.DataFrame,
                      tensors: ArrayTree, rois: pd.DataFrame, templates: ArrayTree,
                      catalogue=None, frame_poses=None, extrinsic=None, *, params: dict) -> dict:
    """Refine, score and identify every selected blob of one frame (paper §3.4).

    Parameters
    ----------
    frame : (H, W) uint8 greyscale frame.
    camera : frame intrinsics.
    selection : this frame's ``selection`` table (CONTRACTS §4).
    tensors, rois : this frame's ``tensors`` stage outputs.
    templates : the template DB.
    catalogue : the lamp catalogue (model ids, emitter polygons, body heights).
    frame_poses, extrinsic : optional, this frame's row of the engine's ``frame_poses``
        (``T_W_D``) and ``T_D_C``: with them (and ``tilt_sigma_deg`` /
        ``polish_tilt_sigma_deg`` > 0) D²CO and the polish get the level-mounting prior
        (``lampflow.d2co.refine_pose``); without a pose, none.
    params : ``max_iterations``, ``huber_delta`` (px, the loss's f_scale), ``loss`` (huber |
        cauchy | arctan | soft_l1), ``score_threshold`` (φ), ``coverage_threshold`` (F),
        ``grad_threshold`` (normalised gradient magnitude, intensity/px in [0, 1] units),
        ``offimage_score``, ``runner_up_margin`` (FDCM cost units, [0, 1]),
        ``refine_missing_models``, ``identify_by`` (phi | f | phi_f | phi_r),
        ``coverage_radius_px``, ``coverage_bins``, ``edge_low``/``edge_high`` (Canny, same
        units as ``grad_threshold``), ``exclude_suspension``, ``exclude_behind_emitter``,
        ``reselect_every`` (iterations), ``max_points``, ``min_depth_m``, ``tensor``
        (which ROI array: ``dt3_smooth`` or ``dt3``), ``optimizer`` (``lm`` | ``scipy``,
        see ``lampflow.d2co.refine_pose``), ``prune_after_iterations``/``prune_keep``,
        ``max_depth_change`` (0 = off), ``tilt_sigma_deg``, ``polish_tilt_sigma_deg``
        (deg, 0 = no level-mounting prior), ``emitter_iou_power`` (0 = off) and
        ``emitter_level`` (grey level of the saturated region), ``polish`` (winner | all | none) and the
        ``polish_*`` options of :func:`polish_result` / :func:`_roi_segments` (pipeline.yaml).
        Missing optional keys take the shipped defaults (pipeline.yaml).

    Returns
    -------
    ``{"detections": DataFrame}``
    """
    if selection is None or len(selection) == 0:
        return {"detections": empty_detections()}
    blobs = _blob_groups(selection)  # rows with a model and a finite FDCM cost
    if not blobs:
        return {"detections": empty_detections()}
    gradient = ImageGradient.from_image(frame)
    edges = EdgeMap.from_image(frame, gradient, float(params.get("edge_low", 0.02)),
                               float(params.get("edge_high", 0.05)), int(params.get("coverage_bins", 8)))
    views: dict[str, TemplateViews] = {}
    in_db = templates_models(templates)
    opt = dict(max_iterations=int(params["max_iterations"]),
               huber_delta=float(params["huber_delta"]),
               loss=str(params.get("loss", "huber")),
               reselect_every=int(params["reselect_every"]),
               max_points=int(params["max_points"]),
               min_depth_m=float(params["min_depth_m"]),
               optimizer=str(params.get("optimizer", "lm")),
               R_W_C=frame_rotation_in_world(frame_poses, extrinsic),
               tilt_sigma_deg=float(params.get("tilt_sigma_deg", TILT_SIGMA_DEG)),
               stop_motion_px=float(params.get("stop_motion_px", STOP_MOTION_PX)))
    params = {**params, "_R_W_C": opt["R_W_C"]}  # for polish_result
    score_opt = dict(grad_threshold=float(params["grad_threshold"]),
                     offimage_score=float(params["offimage_score"]))
    rows = []
    roi_tensors: dict = {}
    margin = float(params["runner_up_margin"])
    for blob_id, group in blobs:
        chosen = group[0]  # (model_id, cost, T_C_O) of rank 0
        chosen_model, T_chosen = chosen[0], chosen[2]
        todo = [g for g in group if g[1] <= chosen[1] + margin]
        tensor = _roi_tensor(int(blob_id), rois, tensors, str(params["tensor"]), roi_tensors)
        base = {"blob_id": int(blob_id), "fdcm_model_id": chosen_model}
        if tensor is None:
            T = T_chosen.copy()
            rows.append({**base, "model_id": chosen_model, **pose_to_row(T),
                         "score": 0.0, "iterations": 0, "converged": False, "accepted": False,
                         "reason": "no_tensor", "scores": json.dumps({}),
                         "distance_m": float(np.linalg.norm(T[:3, 3])),
                         "elevation_deg": elevation_deg(T), "coverage": 0.0, "id_score": 0.0,
                         "fit": json.dumps({})})
            continue
        starts = [(m, T.copy()) for m, _, T in todo]
        if params.get("refine_missing_models", True) and catalogue is not None:
            # models FDCM could not evaluate (candidates kept no hypothesis for them): start
            # from the chosen model's coarse pose, depth scaled by the emitter size ratio
            # (the same image polygon is a bigger emitter farther away), or with the end in
            # view kept on a blob the image border cuts (missing_model_start)
            have = {m for m, _ in starts} | {g[0] for g in group}
            for m in catalogue_ids(catalogue):
                if m not in have and m in in_db:
                    starts.append((m, missing_model_start(T_chosen, chosen_model, m, catalogue, camera,
                                                          float(params.get("border_cut_px", -1.0)),
                                                          float(params.get("border_min_inside_frac", 0.3)))))
        for m, _ in starts:
            if m not in views:
                views[m] = template_views(
                    templates, m,
                    body_z_min(catalogue, m) if params.get("exclude_suspension", True) else -np.inf,
                    emitter_polygon_O(catalogue, m) if params.get("exclude_behind_emitter", True) else None)
        # coarse-to-fine over models: with more than ``prune_keep`` models, all get
        # ``prune_after_iterations`` iterations, then only the best ``prune_keep`` (by the
        # identification score) get the rest of the budget (0 = no pruning)
        prune_it = int(params.get("prune_after_iterations", 0))
        keep = int(params.get("prune_keep", 2))
        first = dict(opt, max_iterations=prune_it) if 0 < prune_it < opt["max_iterations"] and len(starts) > keep else opt
        rejected: dict = {}
        if first is opt and float(params.get("early_reject_ratio", 0.0)) > 0 and len(starts) > 1:
            fits, rejected = refine_with_early_rejection(
                tensor, camera, starts, views, opt, float(params["early_reject_ratio"]),
                int(params.get("early_reject_rounds", 1)))
            if rejected and float(params.get("border_cut_px", -1.0)) >= 0:
                continue_cut_models(tensor, camera, fits, rejected, views, opt, catalogue,
                                    float(params["border_cut_px"]), T_chosen, chosen_model)
        else:
            fits = {m: refine_pose(tensor, camera, T_start, views[m], **first) for m, T_start in starts}
        results = {m: self_eval(m, r, views, camera, gradient, score_opt) for m, r in fits.items()}
        drift_max = float(params.get("max_depth_change", 0.0))
        if drift_max > 0:
            for m, T_start in starts:
                d0 = float(np.linalg.norm(T_start[:3, 3]))
                d1 = float(np.linalg.norm(results[m]["res"].T_C_O[:3, 3]))
                if d0 > 0 and abs(d1 - d0) > drift_max * d0:
                    results[m]["phi"] = 0.0  # left its candidate's depth: not a refinement of it
        polish = str(params.get("polish", "winner"))
        roi_tensors["_frame"] = frame
        segs = _roi_segments(int(blob_id), rois, tensors, params, roi_tensors) if polish != "none" else None
        if polish != "none" and catalogue is not None:
            for m in results:
                if "_rim_" + m not in roi_tensors:
                    roi_tensors["_rim_" + m] = rim_mask(catalogue, m, bool(params.get("polish_lip", True)))
        rim_of = (lambda m: roi_tensors.get("_rim_" + m))
        loss_max = float(params.get("polish_max_phi_loss", 0.0))
        if polish == "all" and first is opt:
            for m, v in list(results.items()):
                pol = self_eval(m, polish_result(m, v["res"], segs, views, camera, params, frame, rim_of(m)),
                                views, camera, gradient, score_opt)
                if pol["phi"] >= v["phi"] - loss_max:
                    results[m] = pol
        score_results(results, edges, params)
        if params.get("identify_in_image", False):
            identify_in_image(results, camera, params)
        apply_emitter_term(results, frame, camera, catalogue, T_chosen, chosen_model, params)
        if first is not opt:
            for m in sorted(results, key=lambda m: -results[m]["id"])[:keep]:
                r0 = results[m]["res"]
                r1 = refine_pose(tensor, camera, r0.T_C_O, views[m],
                                 **dict(opt, max_iterations=max(opt["max_iterations"] - r0.iterations, 1)))
                r1.iterations += r0.iterations
                results[m] = self_eval(m, r1, views, camera, gradient, score_opt)
            score_results(results, edges, params)
            if params.get("identify_in_image", False):
                identify_in_image(results, camera, params)
            apply_emitter_term(results, frame, camera, catalogue, T_chosen, chosen_model, params)
        # Highest identification score wins; ties (rare) go to the better FDCM rank (dict order).
        best = max(results, key=lambda m: results[m]["id"])
        if float(params.get("identify_level_sigma_deg", 0.0)) > 0 and opt["R_W_C"] is not None and catalogue is not None:
            best = identify_level(results, best, tensor, camera, views, opt, gradient, score_opt, edges, frame,
                                  catalogue, T_chosen, chosen_model, params)
        if polish == "winner":
            # the identified model only: its pose polished, φ re-scored at that pose
            # (identification, coverage and id_score stay those of the D²CO pose)
            pol = self_eval(best, polish_result(best, results[best]["res"], segs, views, camera, params,
                                                frame, rim_of(best)),
                            views, camera, gradient, score_opt)
            if pol["phi"] >= results[best]["phi"] - loss_max:
                results[best] = {**results[best], "phi": pol["phi"], "res": pol["res"]}
        b = results[best]
        s, res, cov = b["phi"], b["res"], b["cov"]
        # the winner's row and every refined model's fit pose: pose_to_tq of each, in one scipy call
        tq = _poses_tq([res.T_C_O] + [v["res"].T_C_O for v in results.values()] + [r.T_C_O for r in rejected.values()])
        fit_tq = dict(zip([*results, *rejected], tq[1:]))
        accepted = (s >= float(params["score_threshold"])
                    and cov.f >= float(params.get("coverage_threshold", 0.0)))
        rows.append({**base, "model_id": best, **{c: float(x) for c, x in zip(POSE_COLUMNS, tq[0])}, "score": float(s),
                     "iterations": int(res.iterations), "converged": bool(res.converged),
                     "accepted": bool(accepted),
                     "reason": "" if accepted else "score_below_threshold",
                     "scores": json.dumps({m: round(float(v["phi"]), 6) for m, v in results.items()}),
                     "distance_m": float(np.linalg.norm(res.T_C_O[:3, 3])),
                     "elevation_deg": elevation_deg(res.T_C_O),
                     "coverage": float(cov.f), "id_score": float(b["id"]),
                     "fit": json.dumps({m: {"phi": round(v["phi"], 4), "p": round(v["cov"].precision, 4),
                                            "r": round(v["cov"].recall, 4), "f": round(v["cov"].f, 4),
                                            "id": round(v["id"], 4), "it": int(v["res"].iterations),
                                            **({"e": round(float(v["e"]), 4)} if np.isfinite(v.get("e", np.nan)) else {}),
                                            **({"lv": round(float(v["lv"]), 4)} if "lv" in v else {}),
                                            "pose": [round(float(x), 5) for x in fit_tq[m]]}
                                        for m, v in results.items()}
                                     | {m: {"rejected": True, "it": int(r.iterations), "cost": round(float(r.cost), 4),
                                            "pose": [round(float(x), 5) for x in fit_tq[m]]}
                                        for m, r in rejected.items()})})
    df = pd.DataFrame(rows)
    df.insert(0, "det_id", np.arange(len(df), dtype=np.int64))
    df = df[DETECTION_COLUMNS]
    return {"detections": df.reset_index(drop=True)}
