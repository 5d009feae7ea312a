"""Ground truth of synthetic surveys and matching of per-frame results to it.

The ``ground_truth/`` directory of a survey (docs/CONTRACTS.md §5):

* ``lamps.csv``: ``lamp_id, model_id, x, y, z, qx, qy, qz, qw, space_id`` (``T_W_O``, m).
* ``visibility.csv``: ``frame_id, lamp_id, visible_fraction, gain, distance_m,
  elevation_deg, emitter_px`` (JSON list of [u, v] frame-pixel corners, in the
  catalogue's corner order). ``gain`` (the lamp's emitter radiance that frame relative
  to its steady radiance: < 1 in the dark frames of a flickering tube) is optional:
  surveys rendered before it existed read as 1 (every lamp lit).
* ``camera_poses.tum``: exact ``T_W_C`` per frame, ``t tx ty tz qx qy qz qw``.

:func:`load_ground_truth` is the pipeline's ``ground_truth`` source loader. The
matching helpers compare image polygons (hypotheses of the ``candidates`` stage,
projected detections) with the ground-truth emitter polygons of a frame by
intersection-over-union and by corner distance; they are shared by the
candidates benchmark, the refinement evaluation and the reports.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pandas as pd
from shapely.geometry import Polygon

from .errors import InputError

LAMP_COLUMNS = ["lamp_id", "model_id", "x", "y", "z", "qx", "qy", "qz", "qw", "space_id"]
VISIBILITY_COLUMNS = ["frame_id", "lamp_id", "visible_fraction", "distance_m",
                      "elevation_deg", "emitter_px"]
#: optional visibility column and the value it has when absent (older surveys: lit)
GAIN_COLUMN, DEFAULT_GAIN = "gain", 1.0
#: a lamp counts as lit in a frame (so it must be found) from this gain on. Why 0.5: the
#: candidates' upper threshold T_U sits near saturation, so a lamp is reliably seen lit
#: when its emitter saturates. The synth's emitter radiance is E_MAX = 8 (white surface
#: = 1) × gain × its pattern (intensity × tube profile × dirt, 0.54–1), times the
#: auto-exposure (0.62–1.07 over the 18 benchmark surveys; the synth allows 0.45–2.2)
#: and the vignetting (≥ 0.8 in the central image): at gain 0.5 even the dimmest pattern
#: at the lowest exposure measured is 1.07 × saturation, at 0.25 it is 0.54 ×. So 0.5
#: makes "lit" independent of the scene's exposure; it is conservative. Measured on the
#: flickering lamp-frames otherwise eligible (benchmarks/candidates.py recall by gain,
#: lab+office seeds 101/202/303, 640×480 + 800×600; p90 = 90th percentile of the inner
#: 60 % of the emitter polygon): gain < 0.1 (the synth's 0.05 "off" frames) 0/12 found,
#: p90 172–237 (not saturated); gain 0.1–0.5 22/22 found, p90 ≥ 251; ≥ 0.5 90/90 found.
MIN_LIT_GAIN = 0.5
TUM_COLUMNS = ["t", "tx", "ty", "tz", "qx", "qy", "qz", "qw"]


@dataclass
class GroundTruth:
    """Ground truth of a synthetic survey.

    Attributes
    ----------
    lamps : DataFrame, ``LAMP_COLUMNS`` (``T_W_O`` position m, quaternion scalar-last).
    visibility : DataFrame, ``VISIBILITY_COLUMNS`` plus ``gain`` (``DEFAULT_GAIN`` when
        the file has none), ``emitter_px`` kept as the JSON string;
        :func:`emitter_polygon` parses it.
    camera_poses : DataFrame ``frame_id, t, tx, ty, tz, qx, qy, qz, qw`` (``T_W_C``);
        ``frame_id`` is the 0-based line index of the TUM file (one line per frame).
    """

    lamps: pd.DataFrame
    visibility: pd.DataFrame
    camera_poses: pd.DataFrame


def _read_csv(path: Path, required: Sequence[str]) -> pd.DataFrame:
    if not path.is_file():
        raise InputError(path, None, "ground-truth file does not exist")
    try:
        df = pd.read_csv(path, dtype={"lamp_id": str, "model_id": str, "space_id": str})
    except (pd.errors.ParserError, UnicodeDecodeError, pd.errors.EmptyDataError) as exc:
        raise InputError(path, None, f"not a readable CSV file ({exc})") from None
    missing = [c for c in required if c not in df.columns]
    if missing:
        raise InputError(path, missing[0], f"missing column(s) {missing}; expected {list(required)}")
    return df


def _read_tum(path: Path) -> pd.DataFrame:
    if not path.is_file():
        raise InputError(path, None, "ground-truth file does not exist")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            vals = []
        if len(vals) != 8:
            raise InputError(path, None, "expected 8 numbers 't tx ty tz qx qy qz qw'", lineno)
        rows.append(vals)
    df = pd.DataFrame(rows, columns=TUM_COLUMNS)
    df.insert(0, "frame_id", np.arange(len(df), dtype=np.int64))
    return df


def load_ground_truth(path: str | Path) -> tuple[GroundTruth, list[Path]]:
    """Read a survey's ``ground_truth/`` directory (pipeline source loader).

    Returns ``(GroundTruth, [files read])``; raises :class:`InputError` naming the
    file and column when something is missing or malformed.
    """
    root = Path(path)
    if not root.is_dir():
        raise InputError(root, None, "ground-truth directory does not exist")
    files = [root / "lamps.csv", root / "visibility.csv", root / "camera_poses.tum"]
    lamps = _read_csv(files[0], LAMP_COLUMNS)
    vis = _read_csv(files[1], VISIBILITY_COLUMNS)
    vis["frame_id"] = vis["frame_id"].astype(np.int64)
    if GAIN_COLUMN not in vis.columns:
        vis[GAIN_COLUMN] = DEFAULT_GAIN
    gain = pd.to_numeric(vis[GAIN_COLUMN], errors="coerce")
    bad = np.flatnonzero(~(gain >= 0))          # NaN (unparsable or empty) or negative
    if len(bad):
        raise InputError(files[1], GAIN_COLUMN, "expected a number ≥ 0", int(bad[0]) + 2)
    vis[GAIN_COLUMN] = gain.astype(float)
    for i, s in enumerate(vis["emitter_px"]):
        try:
            pts = np.asarray(json.loads(s), float)
            ok = pts.ndim == 2 and pts.shape[1] == 2 and len(pts) >= 3
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise InputError(files[1], "emitter_px", "expected a JSON list of at least 3 [u, v] pairs",
                             i + 2)
    poses = _read_tum(files[2])
    return GroundTruth(lamps=lamps, visibility=vis, camera_poses=poses), files


# --------------------------------------------------------------------------- polygons
def emitter_polygon(value) -> np.ndarray:
    """(k, 2) float array from a JSON string or a sequence of [u, v] pairs."""
    if isinstance(value, str):
        value = json.loads(value)
    return np.asarray(value, float).reshape(-1, 2)


def polygon_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two simple image polygons (px), 0 when disjoint or degenerate."""
    pa, pb = Polygon(np.asarray(a, float)), Polygon(np.asarray(b, float))
    if not pa.is_valid:
        pa = pa.buffer(0)
    if not pb.is_valid:
        pb = pb.buffer(0)
    union = pa.union(pb).area
    return float(pa.intersection(pb).area / union) if union > 0 else 0.0


def corner_error_px(pred: np.ndarray, gt: np.ndarray, orderings: Iterable[Sequence[int]] | None = None) -> float:
    """Mean corner distance (px) between two k-gons.

    With ``orderings=None`` the best of every cyclic shift of ``pred``, in both
    directions, is taken (the fit error of a polygon regardless of the corner
    correspondence). With ``orderings`` (e.g. a model's ``emitter_symmetries``) only
    ``pred[p]`` for those permutations are compared (the error of a correspondence,
    up to the emitter's symmetry). ``inf`` when the corner counts differ.
    """
    pred, gt = np.asarray(pred, float).reshape(-1, 2), np.asarray(gt, float).reshape(-1, 2)
    k = len(gt)
    if len(pred) != k:
        return float("inf")
    if orderings is None:
        base = np.arange(k)
        orderings = [np.roll(base, s) for s in range(k)] + [np.roll(base[::-1], s) for s in range(k)]
    return float(min(np.linalg.norm(pred[np.asarray(p)] - gt, axis=1).mean() for p in orderings))


def frame_visibility(gt: GroundTruth, frame_id: int) -> pd.DataFrame:
    """Ground-truth visibility rows of one frame."""
    v = gt.visibility
    return v[v["frame_id"] == frame_id]


def match_polygons(pred: Sequence[np.ndarray], gt: Sequence[np.ndarray],
                   min_iou: float = 0.5) -> list[tuple[int, int, float]]:
    """Greedy one-to-one matching by IoU (highest first): list of ``(i_pred, i_gt, iou)`` with IoU ≥ ``min_iou``."""
    pairs = []
    for i, p in enumerate(pred):
        for j, g in enumerate(gt):
            iou = polygon_iou(p, g)
            if iou >= min_iou:
                pairs.append((iou, i, j))
    pairs.sort(key=lambda x: (-x[0], x[1], x[2]))
    used_p, used_g, out = set(), set(), []
    for iou, i, j in pairs:
        if i in used_p or j in used_g:
            continue
        used_p.add(i)
        used_g.add(j)
        out.append((i, j, iou))
    return out


def match_candidates(candidates: pd.DataFrame, visibility: pd.DataFrame,
                     min_iou: float = 0.5) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Match one frame's ``candidates`` table (CONTRACTS §4) to its ground-truth lamps.

    A blob is assigned to the lamp whose emitter polygon overlaps the blob's fitted
    polygon most (IoU ≥ ``min_iou``, one-to-one). Returns

    * ``lamps``: one row per ground-truth lamp of the frame with ``lamp_id,
      visible_fraction, gain`` (``DEFAULT_GAIN`` when ``visibility`` has none),
      ``distance_m, elevation_deg, blob_id`` (-1 if unmatched),
      ``iou, corner_error_px`` (fit error, any correspondence) and ``kept``
      (the blob has at least one kept hypothesis);
    * ``blobs``: one row per blob with ``blob_id, lamp_id`` ("" = distractor),
      ``max_iou`` (against any lamp, matched or not), ``kept``.
    """
    blob_rows = []
    if len(candidates):
        for blob_id, g in candidates.groupby("blob_id", sort=True):
            with_model = g[g["model_id"] != ""]
            poly = emitter_polygon((with_model if len(with_model) else g)["corners_px"].iloc[0])
            blob_rows.append((int(blob_id), poly, bool(g["kept"].any())))
    gt_polys = [emitter_polygon(s) for s in visibility["emitter_px"]]
    matches = match_polygons([b[1] for b in blob_rows], gt_polys, min_iou)
    by_gt = {j: (i, iou) for i, j, iou in matches}
    by_blob = {i: j for i, j, _ in matches}
    lamp_out = []
    for j, (_, row) in enumerate(visibility.reset_index(drop=True).iterrows()):
        rec = {"lamp_id": row["lamp_id"], "visible_fraction": float(row["visible_fraction"]),
               "gain": float(row.get(GAIN_COLUMN, DEFAULT_GAIN)),
               "distance_m": float(row["distance_m"]), "elevation_deg": float(row["elevation_deg"]),
               "blob_id": -1, "iou": 0.0, "corner_error_px": float("nan"), "kept": False}
        if j in by_gt:
            i, iou = by_gt[j]
            rec.update(blob_id=blob_rows[i][0], iou=iou, kept=blob_rows[i][2],
                       corner_error_px=corner_error_px(blob_rows[i][1], gt_polys[j]))
        lamp_out.append(rec)
    blob_out = []
    for i, (blob_id, poly, kept) in enumerate(blob_rows):
        max_iou = max((polygon_iou(poly, g) for g in gt_polys), default=0.0)
        lamp_id = visibility["lamp_id"].iloc[by_blob[i]] if i in by_blob else ""
        blob_out.append({"blob_id": blob_id, "lamp_id": str(lamp_id), "max_iou": max_iou, "kept": kept})
    lamps = pd.DataFrame(lamp_out, columns=["lamp_id", "visible_fraction", "gain", "distance_m",
                                            "elevation_deg", "blob_id", "iou",
                                            "corner_error_px", "kept"])
    blobs = pd.DataFrame(blob_out, columns=["blob_id", "lamp_id", "max_iou", "kept"])
    return lamps, blobs


def recall(flags: Iterable[bool]) -> float:
    """Fraction of true values (NaN for an empty set)."""
    f = np.asarray(list(flags), bool)
    return float(f.mean()) if f.size else float("nan")


def precision_recall(n_true_positive: int, n_predicted: int, n_ground_truth: int) -> tuple[float, float]:
    """``(precision, recall)``; NaN where the denominator is zero."""
    p = n_true_positive / n_predicted if n_predicted else float("nan")
    r = n_true_positive / n_ground_truth if n_ground_truth else float("nan")
    return float(p), float(r)


def eligible_lamps(lamps: pd.DataFrame, min_visible: float = 0.9, max_distance_m: float = 10.0,
                   min_elevation_deg: float = 10.0, min_gain: float = MIN_LIT_GAIN) -> pd.Series:
    """Boolean mask of lamps the candidate stage must find (issue 5: ≥ 90 % visible, ≤ 10 m, ≥ 10°),
    lit in that frame (``gain`` ≥ ``min_gain``, see :data:`MIN_LIT_GAIN`; a table without
    ``gain``, or a missing value, counts as lit)."""
    gain = lamps[GAIN_COLUMN].fillna(DEFAULT_GAIN) if GAIN_COLUMN in lamps.columns else DEFAULT_GAIN
    return ((lamps["visible_fraction"] >= min_visible) & (lamps["distance_m"] <= max_distance_m)
            & (lamps["elevation_deg"] >= min_elevation_deg) & (gain >= min_gain))


# --------------------------------------------------------------------------- reports (issue 9)
# Frame-level detection matching, the identification confusion matrix and lamp-level
# matching, shared by stages/reports.py and its tests.

#: the extra row and column labels of the identification confusion matrix
FALSE_LABEL, MISSED_LABEL = "false", "missed"


def detection_polygons(detections: pd.DataFrame, catalogue, camera) -> list[np.ndarray | None]:
    """Image polygon (k, 2 px) of each detection: its model's emitter corners (frame O)
    projected with the detection's refined ``T_C_O``; None for an unknown model or a
    pose with an emitter corner behind the camera."""
    from .transforms import poses_from_table

    out: list[np.ndarray | None] = []
    if detections is None or len(detections) == 0:
        return out
    T = poses_from_table(detections)
    models = getattr(catalogue, "models", {}) or {}
    for Ti, mid in zip(T, detections["model_id"].astype(str)):
        m = models.get(mid)
        if m is None:
            out.append(None)
            continue
        pts = np.asarray(m.emitter_corners, float)
        z = pts @ Ti[2, :3] + Ti[2, 3]
        out.append(camera.project(Ti, pts) if np.all(z > 1e-3) else None)
    return out


def match_detections(detections: pd.DataFrame, gt: GroundTruth, catalogue, camera,
                     frame_ids: Iterable[int], min_iou: float = 0.5, min_visible: float = 0.9,
                     max_distance_m: float = 10.0, min_elevation_deg: float = 10.0
                     ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Match the accepted detections of every evaluated frame to its ground-truth lamps.

    Per frame, the accepted detections' projected emitter polygons
    (:func:`detection_polygons`) are matched one-to-one to the ground-truth emitter
    polygons of *every* lamp visible in that frame (:func:`match_polygons`, IoU ≥
    ``min_iou``), so a detection of a partly visible lamp is not a false detection.
    A lamp is *eligible* — it should have been found, so it counts as missed when it
    is not — when :func:`eligible_lamps` says so (``min_visible``, ``max_distance_m``,
    ``min_elevation_deg``) and the lamp is lit in that frame (``gain``, :data:`MIN_LIT_GAIN`).

    Returns
    -------
    dets : one row per detection of ``detections`` (all frames, input order):
        ``frame_id, det_id, model_id, accepted, score, distance_m, elevation_deg,
        gt_lamp_id`` ('' = no lamp), ``gt_model_id, iou, correct`` (matched and same model).
    lamps : one row per (evaluated frame, visible ground-truth lamp): ``frame_id,
        lamp_id, model_id, visible_fraction, gain, distance_m, elevation_deg, eligible,
        det_id`` (-1 = not detected), ``det_model_id`` ('' when not detected), ``iou``.
    """
    frame_ids = sorted({int(f) for f in frame_ids})
    model_of = dict(zip(gt.lamps["lamp_id"].astype(str), gt.lamps["model_id"].astype(str)))
    det = detections if detections is not None and len(detections) else pd.DataFrame(
        {c: [] for c in ("frame_id", "det_id", "model_id", "accepted", "score", "distance_m", "elevation_deg")})
    det = det.reset_index(drop=True)
    polys = detection_polygons(det, catalogue, camera)
    gt_lamp = np.full(len(det), "", dtype=object)
    iou_of = np.zeros(len(det))
    vis = gt.visibility[gt.visibility["frame_id"].isin(frame_ids)].copy()
    vis["lamp_id"] = vis["lamp_id"].astype(str)
    vis = vis.sort_values(["frame_id", "lamp_id"], kind="stable").reset_index(drop=True)
    vis["eligible"] = eligible_lamps(vis, min_visible, max_distance_m, min_elevation_deg).to_numpy()
    lamp_det = np.full(len(vis), -1, np.int64)
    lamp_det_model = np.full(len(vis), "", dtype=object)
    lamp_iou = np.zeros(len(vis))
    det_frames = det["frame_id"].to_numpy(np.int64) if len(det) else np.zeros(0, np.int64)
    accepted = det["accepted"].to_numpy(bool) if len(det) else np.zeros(0, bool)
    vis_frames = vis["frame_id"].to_numpy(np.int64)
    for fid in frame_ids:
        di = [i for i in np.flatnonzero((det_frames == fid) & accepted) if polys[i] is not None]
        gi = np.flatnonzero(vis_frames == fid)
        if not len(di) or not len(gi):
            continue
        gpolys = [emitter_polygon(vis["emitter_px"].iloc[j]) for j in gi]
        for a, b, iou in match_polygons([polys[i] for i in di], gpolys, min_iou):
            i, j = di[a], gi[b]
            gt_lamp[i], iou_of[i] = vis["lamp_id"].iloc[j], iou
            lamp_det[j], lamp_iou[j] = int(det["det_id"].iloc[i]), iou
            lamp_det_model[j] = str(det["model_id"].iloc[i])
    dets = pd.DataFrame({
        "frame_id": det_frames, "det_id": det["det_id"].to_numpy(np.int64) if len(det) else np.zeros(0, np.int64),
        "model_id": det["model_id"].astype(str).to_numpy(), "accepted": accepted,
        "score": det["score"].to_numpy(float), "distance_m": det["distance_m"].to_numpy(float),
        "elevation_deg": det["elevation_deg"].to_numpy(float), "gt_lamp_id": gt_lamp.astype(str),
        "gt_model_id": np.array([model_of.get(l, "") for l in gt_lamp], dtype=object).astype(str),
        "iou": iou_of})
    dets["correct"] = (dets["gt_lamp_id"] != "") & (dets["gt_model_id"] == dets["model_id"])
    lamps = pd.DataFrame({
        "frame_id": vis_frames, "lamp_id": vis["lamp_id"].to_numpy(),
        "model_id": np.array([model_of.get(l, "") for l in vis["lamp_id"]], dtype=object).astype(str),
        "visible_fraction": vis["visible_fraction"].to_numpy(float),
        "gain": (vis[GAIN_COLUMN].fillna(DEFAULT_GAIN).to_numpy(float) if GAIN_COLUMN in vis.columns
                 else np.full(len(vis), DEFAULT_GAIN)),
        "distance_m": vis["distance_m"].to_numpy(float), "elevation_deg": vis["elevation_deg"].to_numpy(float),
        "eligible": vis["eligible"].to_numpy(bool), "det_id": lamp_det,
        "det_model_id": lamp_det_model.astype(str), "iou": lamp_iou})
    return dets, lamps


def confusion_counts(dets: pd.DataFrame, lamps: pd.DataFrame, models: Sequence[str]) -> pd.DataFrame:
    """Identification confusion matrix from :func:`match_detections` tables.

    Rows: the true model, plus ``"false"`` (an accepted detection on no lamp); columns:
    the identified model, plus ``"missed"`` (an eligible lamp with no accepted detection).
    Cell (true m, identified n) counts accepted detections matched to a lamp of model m
    and identified as n. The ("false", "missed") cell is always 0. Models outside
    ``models`` are appended in sorted order.
    """
    acc = dets[dets["accepted"].astype(bool)] if len(dets) else dets
    seen = set(acc["model_id"]) | set(acc.loc[acc["gt_lamp_id"] != "", "gt_model_id"]) if len(acc) else set()
    seen |= set(lamps.loc[lamps["eligible"], "model_id"]) if len(lamps) else set()
    labels = list(models) + sorted(seen - set(models) - {""})
    cm = pd.DataFrame(0, index=labels + [FALSE_LABEL], columns=labels + [MISSED_LABEL], dtype=np.int64)
    for r in acc.itertuples(index=False):
        cm.loc[r.gt_model_id if r.gt_lamp_id != "" else FALSE_LABEL, r.model_id] += 1
    if len(lamps):
        for m in lamps.loc[lamps["eligible"] & (lamps["det_id"] < 0), "model_id"]:
            cm.loc[m, MISSED_LABEL] += 1
    return cm


def match_lamps(pred_xyz: np.ndarray, gt_xyz: np.ndarray, max_distance_m: float) -> list[tuple[int, int, float]]:
    """One-to-one matching of fused lamps to ground-truth lamps by 3D distance (m).

    Minimum total distance (Hungarian, ``scipy.optimize.linear_sum_assignment``) over
    the pairs closer than ``max_distance_m``; returns ``(i_pred, i_gt, distance_m)``
    sorted by ``i_pred``.
    """
    from scipy.optimize import linear_sum_assignment

    P, G = np.asarray(pred_xyz, float).reshape(-1, 3), np.asarray(gt_xyz, float).reshape(-1, 3)
    if not len(P) or not len(G):
        return []
    D = np.linalg.norm(P[:, None] - G[None], axis=-1)
    big = 1e9
    rows, cols = linear_sum_assignment(np.where(D <= max_distance_m, D, big))
    return sorted((int(r), int(c), float(D[r, c])) for r, c in zip(rows, cols) if D[r, c] <= max_distance_m)


def orientation_error_deg(R_pred: np.ndarray, R_gt: np.ndarray, model=None) -> float:
    """Rotation error (deg) between two ``R_W_O`` up to the emitter's symmetry.

    The smallest geodesic angle between ``R_gt`` and ``R_pred·S`` over the symmetry
    rotations S of the model (a rectangle turned 180° about its normal is the same
    lamp); for a circular emitter (continuous symmetry about z) the angle between the
    two emission directions (+z_O).
    """
    from scipy.spatial.transform import Rotation

    R_pred, R_gt = np.asarray(R_pred, float), np.asarray(R_gt, float)
    if getattr(model, "emitter_kind", "") == "circle":
        c = float(np.clip(R_pred[:, 2] @ R_gt[:, 2], -1.0, 1.0))
        return float(np.degrees(np.arccos(c)))
    from .stages.fusion import symmetry_rotations   # the rotations fusion aligns by

    syms = symmetry_rotations(model)
    return float(min(np.degrees(Rotation.from_matrix(R_gt.T @ R_pred @ S).magnitude()) for S in syms))
