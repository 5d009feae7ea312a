"""Stages ``reports`` and ``timing``: what the user reads after a run (paper §4, Results).

``reports`` (global, cached, deterministic) turns the cached artifacts of every stage into
the survey's reports directory: the inventory, the accuracy figures of the paper's Results
section for this survey (when it has ground truth), and one self-contained page,
``index.html``. Identical inputs give byte-identical files (matplotlib PNGs are written
without a Software/date stamp, every table is sorted, no randomness).

``timing`` (global, **volatile**: run at every publish from the cache's metadata records,
never cached) writes ``timing.html`` and ``timing.json``: per-stage times and memory, the
cache size, and the paper's Table 3 / Table 4 comparison of the distance tensors over the
whole image and over the ROIs. That comparison is timed by the cached global stage
``tensor_comparison`` (once per survey and parameters, not at every publish). ``index.html`` links to it (a cached page cannot embed
volatile data).

Files of ``reports`` (output ``report``, format ``files``)
------------------------------------------------------------
``lamps.csv``            one row per fused lamp: ``lamp_id, model_id, x, y, z`` (m, frame W),
                         ``qx, qy, qz, qw`` (``T_W_O`` rotation), ``score`` (mean D²CO score),
                         ``n_detections``, ``space_id`` ('' = outside every Space)
``detections.parquet``   ``refinement.detections`` of all frames plus ``lamp_id`` (fused lamp,
                         -1 = none) and, with ground truth, ``gt_lamp_id, gt_model_id, iou,
                         correct`` (see :func:`lampflow.evaluation.match_detections`)
``building.xml``         the gbXML written by the ``bim`` stage
``metrics.json``         see below
``confusion.png``        identification confusion matrix (ground truth only)
``scatter_distance_angle.png``, ``scatter_distance_score.png``, ``scatter_angle_score.png``
                         the paper's scatter plots of accepted detections (green = correctly
                         identified, red = wrong model, grey = on no lamp; without ground
                         truth coloured by model)
``recall_bins.png``      per-frame detection recall / precision by distance and angle bins
``map.png``              top-down map: Spaces of the building, fused lamps (emitter outline,
                         coloured by model; lamps outside every Space ringed in red with their
                         distance to the nearest Space), ground-truth lamps (×), camera path
``gallery_{frame}.png``  sample frames with blobs, ROIs and refined model edges drawn (accepted
                         detections labelled with model and score, the label green / red / grey
                         for correct model / wrong model / on no lamp with ground truth)
``index.html``           the page (PNG inlined as base64 data URIs, inline CSS, no script)

metrics.json keys
-----------------
``frames``: ``total, ok, skipped`` (counts) and ``skipped_by_reason`` {reason: count}
(from ``frame_index``).
``pipeline``: ``blobs, hypotheses, hypotheses_kept, rois, detections, detections_accepted,
lamps, lamps_unassigned`` (counts) and ``lamps_by_model`` {model: count}.
``inventory``: list per Space (building order, then ``""`` = unassigned) of ``space_id,
name, lamps, by_model`` {model: count}, ``power_w, lumens`` (totals from catalogue meta:
luminaire power; lumens × lamps per luminaire), ``truth`` (ground-truth lamp count or null)
and ``truth_by_model``.
``totals``: ``lamps, power_w, lumens``.
``lamps``: list per fused lamp (by ``lamp_id``) of ``lamp_id, model_id, x, y, z, score,
n_detections, space_id`` (as ``lamps.csv``), ``outside_m`` (distance to the nearest Space when
outside every Space, from ``bim.assignments``, else null) and, with ground truth (else null):
``truth`` (``matched`` | ``duplicate`` | ``false``, as in ``ground_truth.lamps``),
``truth_lamp_id, truth_model_id`` (the matched true lamp; for a duplicate the nearest one),
``position_error_m`` (distance to that true lamp), ``orientation_error_deg`` (matched lamps
only; up to the emitter's symmetry).
``ground_truth``: null without ground truth, else

* ``detection``: per-frame detection of lamps (a ground-truth lamp of a frame is detected
  when an accepted detection's projected emitter overlaps its emitter with IoU ≥
  ``match_iou``): ``n_eligible`` (lamp sightings that should be found: visible fraction ≥
  ``min_visible_fraction``, distance ≤ ``max_distance_m``, elevation ≥ ``min_elevation_deg``),
  ``n_eligible_detected``, ``recall`` (= their ratio), ``n_accepted`` (accepted detections),
  ``n_true_positive`` (accepted detections on some visible lamp), ``precision``;
  ``by_distance`` / ``by_angle``: lists of ``{lo, hi, n_lamps, recall, n_detections,
  precision}`` per bin of ``distance_bins_m`` / ``angle_bins_deg`` (lamps with visible
  fraction ≥ ``min_visible_fraction`` binned by their true distance / elevation; detections
  binned by their own).
* ``identification``: ``n_matched`` (accepted detections on a lamp), ``n_correct`` (same
  model as the lamp), ``accuracy`` (ratio, the paper's 96.9 %), ``n_wrong`` (= n_matched −
  n_correct), ``below_score`` (wrong ones with score < ``confidence_score``, the paper's
  observation), ``confusion``: ``{rows, columns, counts}``
  (rows = true model + "false", columns = identified model + "missed").
* ``lamps``: fused lamps against the ground-truth lamps (one-to-one within
  ``lamp_match_distance_m``): ``n_truth, n_observable`` (lamps eligible in at least one
  frame), ``n_fused, n_matched, recall`` (matched / n_truth), ``recall_observable``,
  ``precision`` (matched / n_fused), ``duplicates`` (unmatched fused lamps within the
  distance of an already matched truth lamp), ``model_accuracy`` (matched with the right
  model), ``position_error_m`` and ``orientation_error_deg`` (``{mean, median, p95, max}``
  over matched lamps; orientation up to the emitter's symmetry), ``spaces_correct``
  (Spaces whose lamp count equals the truth), ``spaces_correct_by_model`` (Spaces whose count
  of every model equals the truth) and ``spaces_total``.

``params``: the stage's parameters used.

NaN (e.g. a recall without lamps) is written as null.

Files of ``timing`` (output ``timing``, format ``files``)
---------------------------------------------------------
``timing.json``: ``entry_load_1min`` {min, median, max, n}: the machine's 1-minute load
average when this plan's entries were committed (from their records; null for entries recorded
before it was kept) and ``cpu_count`` — the page is a function of the records (the engine memoizes it
per records digest, so a rerun that computed nothing does not redraw it); ``cache_bytes`` (the whole
cache directory but the engine's memo, entries of earlier code and params included); ``stages`` {stage: ``entries, frames, total_s, frame_median_ms,
frame_p95_ms, frame_mean_ms, peak_rss_mb`` (largest sampled RSS of the process computing an
entry: the whole process, so an upper bound when stages share a process), ``rss_growth_mb``
(largest growth of that RSS during one entry of the stage, above what the process held when
the entry started: the stage's own memory, a lower bound since freed memory is reused), ``bytes`` (this
plan's entries on disk), ``runs``}; ``parallel_rois``; ``tensors``: ``samples`` (list per
sample frame of ``frame_id``, ``whole`` {edge_ms … total_ms, mb, pixels} and ``rois`` {n,
edge_ms … total_ms (summed over the ROIs), par_ms (wall time with the ROIs in
``parallel_rois`` threads: the paper's PAR column), mb, pixels} both timed by this stage one
after the other, ``rois_recorded`` {n, edge_ms … total_ms, mb, pixels, stage_ms} as the
tensors stage recorded them in its run; ``rois``/``rois_recorded`` null without ROIs),
``mean_whole_ms, mean_rois_ms, mean_rois_par_ms, mean_rois_recorded_ms``, ``ratio`` /
``ratio_par`` (mean ROI / mean whole over the samples with ROIs),
``mean_whole_all_samples_ms``, ``per_frame`` {frame_id: recorded summed ROI total_ms}.
``timing.html`` and ``tensor_times.png`` (per-frame tensor time plot).
"""
from __future__ import annotations

import base64
import html
import io
import copy
import json
import math
import time
from typing import Any

import cv2
import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Polygon as MplPolygon

from lampflow import evaluation as ev
from lampflow.artifacts import to_jsonable
from lampflow.transforms import POSE_COLUMNS, pose_from_row, poses_from_table

DEFAULT_PARAMS: dict[str, Any] = {
    "match_iou": 0.5,
    "min_visible_fraction": 0.9,
    "max_distance_m": 10.0,
    "min_elevation_deg": 10.0,
    "lamp_match_distance_m": 0.5,
    "distance_bins_m": [0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 15.0],
    "angle_bins_deg": [0.0, 10.0, 20.0, 30.0, 45.0, 60.0, 90.0],
    "confidence_score": 0.85,
    "dpi": 100,
}

LAMP_CSV_COLUMNS = ["lamp_id", "model_id", "x", "y", "z", "qx", "qy", "qz", "qw", "score",
                    "n_detections", "space_id"]

#: one colour per catalogue model (matplotlib's tab10, catalogue order)
PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
           "#7f7f7f", "#bcbd22", "#17becf"]
C_OK, C_WRONG, C_FALSE = "#2e9d4b", "#d43d3d", "#9a9a9a"


# ------------------------------------------------------------------------------ helpers
def _params(params: dict | None) -> dict:
    return {**DEFAULT_PARAMS, **(params or {})}


def _clean(obj):
    """JSON-able with NaN/inf → None (strict JSON)."""
    obj = to_jsonable(obj)
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _ratio(a: float, b: float) -> float:
    return float(a) / float(b) if b else float("nan")


def _stats(values) -> dict:
    v = np.asarray(list(values), float)
    v = v[np.isfinite(v)]
    if not v.size:
        return {"mean": None, "median": None, "p95": None, "max": None}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "max": float(v.max())}


def _model_colours(models: list[str]) -> dict[str, str]:
    return {m: PALETTE[i % len(PALETTE)] for i, m in enumerate(models)}


def _png(fig: Figure, dpi: int, tight: bool = False) -> bytes:
    """PNG bytes of a figure, without the Software stamp (byte-identical reruns).

    ``tight``: crop to the drawn content (the map: an equal-aspect axes plus a legend beside it,
    which the constrained layout clipped)."""
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    extra = {"bbox_inches": "tight", "pad_inches": 0.12} if tight else {}
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None}, **extra)
    return buf.getvalue()


def _figure(w_in: float, h_in: float) -> Figure:
    fig = Figure(figsize=(w_in, h_in), layout="constrained")
    return fig


def _style(ax) -> None:
    ax.spines[["top", "right"]].set_visible(False)
    ax.grid(True, color="#e6e6e6", lw=0.8)
    ax.set_axisbelow(True)


def _meta_power_w(meta: dict) -> float:
    """Input power of one luminaire, W (luminaire_power_w, else power_w × lamps per luminaire)."""
    if meta.get("luminaire_power_w") is not None:
        return float(meta["luminaire_power_w"])
    return float(meta.get("power_w") or 0.0) * float(meta.get("lamps_per_luminaire") or 1)


def _meta_lumens(meta: dict) -> float:
    """Luminous flux of one luminaire, lm (lumens per lamp × lamps per luminaire)."""
    return float(meta.get("lumens") or 0.0) * float(meta.get("lamps_per_luminaire") or 1)


def _bins(values: np.ndarray, edges: list[float]) -> np.ndarray:
    """Bin index of each value (−1 outside [edges[0], edges[-1]]; the last bin is closed)."""
    e = np.asarray(edges, float)
    idx = np.searchsorted(e, values, side="right") - 1
    idx[values == e[-1]] = len(e) - 2
    idx[(values < e[0]) | (values > e[-1]) | ~np.isfinite(values)] = -1
    return idx


# ------------------------------------------------------------------------------ tables
def lamps_table(lamps: pd.DataFrame, assignments: pd.DataFrame | None) -> pd.DataFrame:
    """``lamps.csv``: the fused lamps with their Space (``LAMP_CSV_COLUMNS``), by lamp_id."""
    if lamps is None or not len(lamps):
        return pd.DataFrame({c: [] for c in LAMP_CSV_COLUMNS})
    df = lamps.copy()
    space = {}
    if assignments is not None and len(assignments):
        space = dict(zip(assignments["lamp_id"].astype(np.int64), assignments["space_id"].astype(str)))
    df["space_id"] = [space.get(int(i), "") for i in df["lamp_id"]]
    for c, src in (("x", "tx"), ("y", "ty"), ("z", "tz")):
        if c not in df:
            df[c] = df[src]
    return df[LAMP_CSV_COLUMNS].sort_values("lamp_id", kind="stable").reset_index(drop=True)


def inventory(lamp_rows: pd.DataFrame, catalogue, spaces: list, truth: pd.DataFrame | None) -> list[dict]:
    """Per-Space inventory (building order, then unassigned ''): counts, power and lumens per model."""
    models = getattr(catalogue, "models", {}) or {}
    order = [(s.id, s.name) for s in spaces]
    ids = [s for s, _ in order]
    extra = sorted(set(lamp_rows["space_id"].astype(str)) - set(ids) - {""}) if len(lamp_rows) else []
    if truth is not None:
        extra += sorted(set(truth["space_id"].fillna("").astype(str)) - set(ids) - set(extra) - {""})
    order += [(s, "") for s in extra] + [("", "outside every Space")]
    out = []
    for sid, name in order:
        rows = lamp_rows[lamp_rows["space_id"].astype(str) == sid] if len(lamp_rows) else lamp_rows
        by_model = {str(k): int(v) for k, v in sorted(rows["model_id"].astype(str).value_counts().items())} \
            if len(rows) else {}
        power = sum(n * _meta_power_w(models[m].meta) for m, n in by_model.items() if m in models)
        lumens = sum(n * _meta_lumens(models[m].meta) for m, n in by_model.items() if m in models)
        rec = {"space_id": sid, "name": name, "lamps": int(len(rows)), "by_model": by_model,
               "power_w": float(power), "lumens": float(lumens), "truth": None, "truth_by_model": None}
        if truth is not None:
            t = truth[truth["space_id"].fillna("").astype(str) == sid]
            rec["truth"] = int(len(t))
            rec["truth_by_model"] = {str(k): int(v) for k, v in sorted(t["model_id"].astype(str).value_counts().items())}
        if sid == "" and rec["lamps"] == 0 and not rec["truth"]:
            continue
        out.append(rec)
    return out


def _bin_table(values_lamps, detected, values_dets, correct_dets, edges) -> list[dict]:
    bl, bd = _bins(np.asarray(values_lamps, float), edges), _bins(np.asarray(values_dets, float), edges)
    detected, correct_dets = np.asarray(detected, bool), np.asarray(correct_dets, bool)
    rows = []
    for b in range(len(edges) - 1):
        ml, md = bl == b, bd == b
        rows.append({"lo": float(edges[b]), "hi": float(edges[b + 1]), "n_lamps": int(ml.sum()),
                     "recall": _ratio(detected[ml].sum(), ml.sum()), "n_detections": int(md.sum()),
                     "precision": _ratio(correct_dets[md].sum(), md.sum())})
    return rows


def accuracy(dets: pd.DataFrame, sightings: pd.DataFrame, lamps: pd.DataFrame, lamp_rows: pd.DataFrame,
             gt, catalogue, inv: list[dict], p: dict) -> tuple[dict, pd.DataFrame, list]:
    """``metrics.json``'s ``ground_truth`` section, the confusion matrix and the lamp matches.

    ``dets``/``sightings``: :func:`lampflow.evaluation.match_detections` tables; ``lamps``:
    fused lamps (``T_W_O``); ``lamp_rows``: :func:`lamps_table`.
    """
    models = list(getattr(catalogue, "models", {}) or {})
    acc = dets[dets["accepted"]]
    on_lamp = acc[acc["gt_lamp_id"] != ""]
    elig = sightings[sightings["eligible"]]
    vis = sightings[sightings["visible_fraction"] >= float(p["min_visible_fraction"])]
    detection = {
        "n_eligible": int(len(elig)), "n_eligible_detected": int((elig["det_id"] >= 0).sum()),
        "recall": _ratio((elig["det_id"] >= 0).sum(), len(elig)),
        "n_accepted": int(len(acc)), "n_true_positive": int(len(on_lamp)),
        "precision": _ratio(len(on_lamp), len(acc)),
        "by_distance": _bin_table(vis["distance_m"], vis["det_id"] >= 0, acc["distance_m"],
                                  acc["gt_lamp_id"] != "", p["distance_bins_m"]),
        "by_angle": _bin_table(vis["elevation_deg"], vis["det_id"] >= 0, acc["elevation_deg"],
                               acc["gt_lamp_id"] != "", p["angle_bins_deg"]),
    }
    cm = ev.confusion_counts(dets, sightings, models)
    n_correct = int(on_lamp["correct"].sum())
    wrong = on_lamp[~on_lamp["correct"].astype(bool)]
    identification = {
        "n_matched": int(len(on_lamp)), "n_correct": n_correct, "accuracy": _ratio(n_correct, len(on_lamp)),
        "below_score": int((wrong["score"] < float(p["confidence_score"])).sum()), "n_wrong": int(len(wrong)),
        "confusion": {"rows": list(cm.index), "columns": list(cm.columns), "counts": cm.to_numpy().tolist()}}

    truth = gt.lamps.reset_index(drop=True)
    pred_xyz = lamps[["tx", "ty", "tz"]].to_numpy(float) if len(lamps) else np.zeros((0, 3))
    gt_xyz = truth[["x", "y", "z"]].to_numpy(float)
    matches = ev.match_lamps(pred_xyz, gt_xyz, float(p["lamp_match_distance_m"]))
    matched_gt = {j for _, j, _ in matches}
    matched_pred = {i for i, _, _ in matches}
    dup = 0
    for i in range(len(pred_xyz)):
        if i in matched_pred or not len(gt_xyz):
            continue
        d = np.linalg.norm(gt_xyz - pred_xyz[i], axis=1)
        j = int(np.argmin(d))
        dup += int(d[j] <= float(p["lamp_match_distance_m"]) and j in matched_gt)
    Tp = poses_from_table(lamps) if len(lamps) else np.zeros((0, 4, 4))
    Tg = poses_from_table(truth.rename(columns={"x": "tx", "y": "ty", "z": "tz"}))
    cat_models = getattr(catalogue, "models", {}) or {}
    pos_err, rot_err, model_ok = [], [], 0
    for i, j, d in matches:
        pos_err.append(d)
        gm = str(truth["model_id"].iloc[j])
        rot_err.append(ev.orientation_error_deg(Tp[i][:3, :3], Tg[j][:3, :3], cat_models.get(gm)))
        model_ok += int(str(lamps["model_id"].iloc[i]) == gm)
    observable = set(elig["lamp_id"].astype(str))
    obs_matched = sum(1 for j in matched_gt if str(truth["lamp_id"].iloc[j]) in observable)
    spaces_cmp = [r for r in inv if r["space_id"] != ""]     # real Spaces, not the "outside" bucket
    lamp_metrics = {
        "n_truth": int(len(truth)), "n_observable": int(len(observable)), "n_fused": int(len(pred_xyz)),
        "n_matched": int(len(matches)), "recall": _ratio(len(matches), len(truth)),
        "recall_observable": _ratio(obs_matched, len(observable)),
        "precision": _ratio(len(matches), len(pred_xyz)), "duplicates": int(dup),
        "model_accuracy": _ratio(model_ok, len(matches)),
        "position_error_m": _stats(pos_err), "orientation_error_deg": _stats(rot_err),
        "spaces_correct": int(sum(r["lamps"] == r["truth"] for r in spaces_cmp)),
        "spaces_correct_by_model": int(sum(r["by_model"] == r["truth_by_model"] for r in spaces_cmp)),
        "spaces_total": int(len(spaces_cmp))}
    return {"detection": detection, "identification": identification, "lamps": lamp_metrics}, cm, matches


def lamp_list(lamps: pd.DataFrame, assignments: pd.DataFrame | None, truth: pd.DataFrame | None, matches: list,
              catalogue, match_distance_m: float) -> list[dict]:
    """``metrics.json``'s ``lamps``: one record per fused lamp (by lamp_id) with its Space and, with
    ground truth, the true lamp it matches.

    ``outside_m``: distance to the nearest Space when the lamp is outside every Space (the ``bim``
    assignment's distance), else null. ``truth``: ``matched`` (paired one-to-one with a true lamp),
    ``duplicate`` (unpaired, within ``match_distance_m`` of an already paired true lamp) or ``false``
    (no true lamp that near); null without ground truth.
    """
    if lamps is None or not len(lamps):
        return []
    lamps = lamps.reset_index(drop=True)
    asg = {}
    if assignments is not None and len(assignments):
        asg = {int(r.lamp_id): (str(r.space_id), float(getattr(r, "distance_m", np.nan)))
               for r in assignments.itertuples(index=False)}
    cat_models = getattr(catalogue, "models", {}) or {}
    pair = {i: (j, d) for i, j, d in matches}
    paired_truth = {j for _, j, _ in matches}
    if truth is not None:
        truth = truth.reset_index(drop=True)
        gt_xyz = truth[["x", "y", "z"]].to_numpy(float)
        Tg = poses_from_table(truth.rename(columns={"x": "tx", "y": "ty", "z": "tz"})) if len(truth) else []
    Tp = poses_from_table(lamps)
    out = []
    for i, r in enumerate(lamps.itertuples(index=False)):
        sid, dist = asg.get(int(r.lamp_id), ("", float("nan")))
        rec = {"lamp_id": int(r.lamp_id), "model_id": str(r.model_id), "x": float(r.tx), "y": float(r.ty),
               "z": float(r.tz), "score": float(r.score), "n_detections": int(r.n_detections), "space_id": sid,
               "outside_m": dist if sid == "" else None, "truth": None, "truth_lamp_id": None,
               "truth_model_id": None, "position_error_m": None, "orientation_error_deg": None}
        if truth is not None:
            if i in pair:
                j, d = pair[i]
                gm = str(truth["model_id"].iloc[j])
                rec.update(truth="matched", truth_lamp_id=str(truth["lamp_id"].iloc[j]), truth_model_id=gm,
                           position_error_m=float(d),
                           orientation_error_deg=ev.orientation_error_deg(Tp[i][:3, :3], Tg[j][:3, :3],
                                                                          cat_models.get(gm)))
            else:
                d = np.linalg.norm(gt_xyz - Tp[i][:3, 3], axis=1) if len(gt_xyz) else np.zeros(0)
                j = int(np.argmin(d)) if d.size else -1
                near = j >= 0 and d[j] <= match_distance_m
                rec["truth"] = "duplicate" if near and j in paired_truth else "false"
                if near:
                    rec.update(truth_lamp_id=str(truth["lamp_id"].iloc[j]), truth_model_id=str(truth["model_id"].iloc[j]),
                               position_error_m=float(d[j]))
        out.append(rec)
    return sorted(out, key=lambda x: x["lamp_id"])


# ------------------------------------------------------------------------------ figures
def confusion_figure(cm: pd.DataFrame, dpi: int) -> bytes:
    """Heat map of the confusion matrix with the counts written in the cells."""
    n_r, n_c = cm.shape
    fig = _figure(1.3 + 0.75 * n_c, 1.1 + 0.6 * n_r)
    ax = fig.add_subplot()
    a = cm.to_numpy(float)
    norm = a / np.maximum(a.sum(axis=1, keepdims=True), 1)
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1, aspect="auto")
    for r in range(n_r):
        for c in range(n_c):
            v = int(cm.iat[r, c])
            ax.text(c, r, str(v), ha="center", va="center", fontsize=11,
                    color="white" if norm[r, c] > 0.6 else ("#222" if v else "#bbb"))
    ax.set_xticks(range(n_c), [str(c) for c in cm.columns], rotation=30, ha="right")
    ax.set_yticks(range(n_r), [str(r) for r in cm.index])
    ax.set_xlabel("identified as")
    ax.set_ylabel("true lamp model")
    ax.axhline(n_r - 1.5, color="#555", lw=1)
    ax.axvline(n_c - 1.5, color="#555", lw=1)
    return _png(fig, dpi)


def scatter_figure(dets: pd.DataFrame, x: str, y: str, xlabel: str, ylabel: str, models: list[str],
                   with_truth: bool, dpi: int, score_line: float | None = None) -> bytes:
    """Accepted detections, ``x`` vs ``y``: marker per identified model; colour correct / wrong / on no lamp
    (with ground truth; else colour per model). One legend above the axes: colours, then markers."""
    from matplotlib.lines import Line2D

    fig = _figure(5.2, 4.0)
    ax = fig.add_subplot()
    _style(ax)
    markers = ["o", "s", "^", "D", "v", "P", "X", "*"]
    colours = _model_colours(models)
    acc = dets[dets["accepted"]] if len(dets) else dets
    handles = []
    groups_seen = set()
    for k, m in enumerate(models + sorted(set(acc["model_id"]) - set(models)) if len(acc) else models):
        d = acc[acc["model_id"] == m] if len(acc) else acc
        if not len(d):
            continue
        mk = markers[k % len(markers)]
        if with_truth:
            groups = [(d[d["correct"]], C_OK, "correct model"),
                      (d[(d["gt_lamp_id"] != "") & ~d["correct"]], C_WRONG, "wrong model"),
                      (d[d["gt_lamp_id"] == ""], C_FALSE, "on no lamp")]
            for g, col, lab in groups:
                if len(g):
                    groups_seen.add(lab)
                    ax.scatter(g[x], g[y], s=26, marker=mk, c=col, alpha=0.75, edgecolors="white", linewidths=0.4)
            handles.append(Line2D([], [], ls="none", marker=mk, ms=6, mfc="#666", mec="white", label=f"as {m}"))
        else:
            ax.scatter(d[x], d[y], s=26, marker=mk, c=colours.get(m, "#555"), alpha=0.8, edgecolors="white",
                       linewidths=0.4)
            handles.append(Line2D([], [], ls="none", marker=mk, ms=6, mfc=colours.get(m, "#555"), mec="white",
                                  label=m))
    if with_truth:
        handles = [Line2D([], [], ls="none", marker="o", ms=6, mfc=c, mec="white", label=lab)
                   for c, lab in ((C_OK, "correct model"), (C_WRONG, "wrong model"), (C_FALSE, "on no lamp"))
                   if lab in groups_seen] + handles
    if score_line is not None:
        (ax.axhline if y == "score" else ax.axvline)(score_line, color="#999", ls="--", lw=1)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if with_truth and handles:     # row 1: the colours, row 2: the markers (legend fills column by column)
        n_c = len([h for h in handles if not h.get_label().startswith("as ")])
        cols, marks = handles[:n_c], handles[n_c:]
        n = max(len(cols), len(marks))
        blank = Line2D([], [], ls="none", label=" ")
        cols, marks = cols + [blank] * (n - len(cols)), marks + [blank] * (n - len(marks))
        handles = [h for pair in zip(cols, marks) for h in pair]
        ncol = n
    else:
        ncol = min(len(handles), 4)
    if handles:
        fig.legend(handles=handles, fontsize=7.5, frameon=False, loc="outside upper center", ncol=ncol,
                   handletextpad=0.1, columnspacing=0.9)
    else:
        ax.text(0.5, 0.5, "no accepted detections", transform=ax.transAxes, ha="center", color="#888")
    return _png(fig, dpi)


def bins_figure(detection: dict, dpi: int) -> bytes:
    """Recall and precision per distance bin and per angle bin (bars, counts on top)."""
    fig = _figure(9.0, 3.2)
    for k, (key, label) in enumerate((("by_distance", "distance to camera (m)"),
                                      ("by_angle", "angle of view to the ceiling plane (°)"))):
        ax = fig.add_subplot(1, 2, k + 1)
        _style(ax)
        rows = detection[key]
        xs = np.arange(len(rows))
        rec = [r["recall"] if r["recall"] == r["recall"] else 0 for r in rows]
        pre = [r["precision"] if r["precision"] == r["precision"] else 0 for r in rows]
        ax.bar(xs - 0.2, rec, 0.4, color="#3b7dd8", label="recall (lamps)")
        ax.bar(xs + 0.2, pre, 0.4, color="#f0a030", label="precision (detections)")
        for xi, r in zip(xs, rows):
            ax.text(xi - 0.2, 1.02, str(r["n_lamps"]), ha="center", fontsize=7, color="#3b7dd8")
            ax.text(xi + 0.2, 1.02, str(r["n_detections"]), ha="center", fontsize=7, color="#c07010")
        ax.set_xticks(xs, [f"{r['lo']:g}–{r['hi']:g}" for r in rows], fontsize=8)
        ax.set_ylim(0, 1.12)
        ax.set_xlabel(label)
        if k == 0:
            ax.set_ylabel("fraction")
            fig.legend(*ax.get_legend_handles_labels(), fontsize=8, frameon=False, loc="outside upper center", ncol=2)
    return _png(fig, dpi)


def _footprint(space) -> list[np.ndarray]:
    """xy outline(s) of a Space: the union of its faces' xy projections (m)."""
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    polys = []
    for P in space.polygons:
        xy = np.asarray(P, float)[:, :2]
        if len(xy) >= 3:
            g = Polygon(xy)
            if not g.is_valid:
                g = g.buffer(0)
            if g.area > 1e-6:
                polys.append(g)
    if not polys:
        return []
    u = unary_union(polys)
    geoms = getattr(u, "geoms", [u])
    return [np.asarray(g.exterior.coords) for g in geoms if hasattr(g, "exterior")]


def camera_path_xy(frame_poses: pd.DataFrame | None, extrinsic: np.ndarray | None) -> np.ndarray:
    """(n, 2) xy (m, frame W) of the camera centre at each posed frame: ``T_W_C = T_W_D · T_D_C``."""
    if frame_poses is None or not len(frame_poses):
        return np.zeros((0, 2))
    T_W_D = poses_from_table(frame_poses.sort_values("frame_id"))
    T_D_C = np.eye(4) if extrinsic is None else np.asarray(extrinsic, float)
    return (T_W_D @ T_D_C)[:, :2, 3]


def map_figure(spaces: list, lamps: pd.DataFrame, lamp_rows: pd.DataFrame, catalogue, truth: pd.DataFrame | None,
               matches: list, dpi: int, path_xy: np.ndarray | None = None,
               outside_m: dict | None = None) -> bytes:
    """Top-down (x right, y up, m) map of the Spaces, fused lamps, ground-truth lamps and the camera path.

    ``outside_m`` {lamp_id: distance to the nearest Space, m}: lamps outside every Space, ringed
    in red and labelled with that distance."""
    outside_m = outside_m or {}
    models = list(getattr(catalogue, "models", {}) or {})
    colours = _model_colours(models)
    cat_models = getattr(catalogue, "models", {}) or {}
    pts = []
    outlines = [(s, _footprint(s)) for s in spaces]
    for _, fps in outlines:
        pts += [fp for fp in fps]
    if len(lamps):
        pts.append(lamps[["tx", "ty"]].to_numpy(float))
    if truth is not None and len(truth):
        pts.append(truth[["x", "y"]].to_numpy(float))
    if path_xy is not None and len(path_xy):
        pts.append(path_xy)
    allp = np.concatenate(pts) if pts else np.zeros((1, 2))
    pad = np.array([1.5 if outside_m else 0.5, 0.5])      # room for the "outside" labels
    lo, hi = allp.min(0) - pad, allp.max(0) + pad
    span = np.maximum(hi - lo, 1.0)
    w = 9.0
    h = float(np.clip(6.6 * span[1] / span[0], 2.5, 12.0)) + 0.8     # axes ≈ 6.6 in wide beside the legend
    fig = Figure(figsize=(w, h))
    ax = fig.add_subplot()
    ax.set_aspect("equal")
    fills = ["#eef3f8", "#f6f1e7", "#eef6ee", "#f5eef5", "#f4f4ea"]
    for k, (s, fps) in enumerate(outlines):
        for fp in fps:
            ax.add_patch(MplPolygon(fp, closed=True, fc=fills[k % len(fills)], ec="#6b7b8c", lw=1.2, zorder=1))
        if fps:
            big = max(fps, key=lambda f: np.ptp(f[:, 0]) * np.ptp(f[:, 1]))
            c = big.mean(0)
            n = int((lamp_rows["space_id"] == s.id).sum()) if len(lamp_rows) else 0
            ax.text(c[0], big[:, 1].max() - 0.15, f"{s.name or s.id}  ·  {n} lamps", ha="center", va="top",
                    fontsize=9, color="#3b4a5a", zorder=5)
    handles = []
    if path_xy is not None and len(path_xy):
        handles += ax.plot(path_xy[:, 0], path_xy[:, 1], "-", color="#8a96a3", lw=1.2, zorder=2, label="camera path")
        ax.plot(path_xy[:1, 0], path_xy[:1, 1], "o", color="#8a96a3", ms=4, zorder=2)
    if truth is not None and len(truth):
        found = np.zeros(len(truth), bool)
        found[[j for _, j, _ in matches]] = True
        handles.append(ax.scatter(truth["x"][found], truth["y"][found], marker="x", s=40, c="#222", lw=1.2, zorder=4,
                                  label="true lamp, found"))
        handles.append(ax.scatter(truth["x"][~found], truth["y"][~found], marker="x", s=40, c=C_WRONG, lw=1.4,
                                  zorder=4, label="true lamp, not found"))
    for k, r in enumerate(lamps.itertuples(index=False)):
        m = cat_models.get(str(r.model_id))
        T = pose_from_row(r._asdict())
        col = colours.get(str(r.model_id), "#555")
        if m is not None:
            c = (np.asarray(m.emitter_corners, float) @ T[:3, :3].T + T[:3, 3])[:, :2]
            ax.add_patch(MplPolygon(c, closed=True, fc=col, ec=col, alpha=0.85, lw=1.5, zorder=3))
        else:
            ax.scatter([r.tx], [r.ty], c=col, s=20, zorder=3)
        if int(r.lamp_id) in outside_m:
            ax.scatter([r.tx], [r.ty], s=420, facecolors="none", edgecolors=C_WRONG, linewidths=1.3, linestyle="--",
                       zorder=5)
            d = outside_m[int(r.lamp_id)]
            ax.text(r.tx, r.ty + 0.45, f"{r.lamp_id}: outside" + (f", {d:.1f} m" if d is not None and d == d else ""),
                    fontsize=8, ha="center", va="bottom", color=C_WRONG, zorder=6)
        else:
            ax.text(r.tx, r.ty + 0.15, str(r.lamp_id), fontsize=8, ha="center", va="bottom", color="#333", zorder=6)
    if truth is not None:
        for i, j, _ in matches:
            ax.plot([lamps["tx"].iloc[i], truth["x"].iloc[j]], [lamps["ty"].iloc[i], truth["y"].iloc[j]],
                    color="#222", lw=0.6, zorder=4)
    handles = [MplPolygon(np.zeros((3, 2)), fc=colours[m], ec=colours[m], label=f"lamp {m}") for m in models
               if len(lamps) and (lamps["model_id"] == m).any()] + handles
    if outside_m:
        from matplotlib.lines import Line2D
        handles.append(Line2D([], [], ls="none", marker="o", ms=11, mfc="none", mec=C_WRONG, mew=1.3,
                              label="outside every Space"))
    if handles:
        ax.legend(handles=handles, fontsize=8, frameon=False, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.spines[["top", "right"]].set_visible(False)
    return _png(fig, dpi, tight=True)


def _bgr(hex_colour: str) -> tuple[int, int, int]:
    h = hex_colour.lstrip("#")
    r, g, b = (int(h[i:i + 2], 16) for i in (0, 2, 4))
    return (b, g, r)


def _label(img: np.ndarray, text: str, anchor: tuple[float, float], bg: tuple[int, int, int],
           placed: list[tuple[int, int, int, int]], scale: float = 0.45) -> None:
    """Text on a filled box near ``anchor`` (x centre, y bottom), moved down past boxes already placed.

    OpenCV has no label placement: a greedy shift keeps the labels of neighbouring detections
    from overprinting each other (they did with plain outlined text)."""
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    w, h = tw + 6, th + base + 4
    H, W = img.shape[:2]
    x = int(np.clip(anchor[0] - w / 2, 0, max(W - w, 0)))
    y = int(np.clip(anchor[1] - h, 0, max(H - h, 0)))
    for _ in range(40):
        if not any(x < a[2] and a[0] < x + w and y < a[3] and a[1] < y + h for a in placed):
            break
        y = y + h + 1 if y + 2 * h + 1 <= H else max(y - 2 * h - 1, 0)
    placed.append((x, y, x + w, y + h))
    cv2.rectangle(img, (x, y), (x + w - 1, y + h - 1), bg, -1)
    cv2.putText(img, text, (x + 3, y + h - base - 2), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)


def gallery_image(frame: np.ndarray, candidates: pd.DataFrame, rois: pd.DataFrame, detections: pd.DataFrame,
                  templates, camera, models: list[str]) -> np.ndarray:
    """One frame (BGR) with blob polygons (yellow: a kept pose hypothesis, grey: none kept), ROIs
    (cyan boxes) and the refined model edges of each detection: accepted ones thick in the model's
    colour with a label ``model score`` (label box green = correct model, red = wrong model, grey =
    on no lamp when ``detections`` has the ground-truth columns ``gt_model_id, correct``; dark
    otherwise), rejected ones thin and dimmed with a small ``rejected score`` label."""
    from lampflow.stages.tensors import project_template
    from lampflow.templatedb import nearest_views, view_slice

    img = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR) if frame.ndim == 2 else frame.copy()
    img = (img.astype(np.float32) * 0.7).astype(np.uint8)      # dim a little: overlays read better
    colours = _model_colours(models)
    for r in (rois.itertuples(index=False) if len(rois) else []):
        cv2.rectangle(img, (int(r.x0), int(r.y0)), (int(r.x1) - 1, int(r.y1) - 1), (230, 200, 40), 1, cv2.LINE_AA)
    if len(candidates):
        for blob_id, g in candidates.groupby("blob_id", sort=True):
            with_model = g[g["model_id"].astype(str) != ""]
            poly = ev.emitter_polygon((with_model if len(with_model) else g)["corners_px"].iloc[0])
            kept = bool(g["kept"].any())
            col = (40, 220, 255) if kept else (150, 150, 150)
            cv2.polylines(img, [np.round(poly).astype(np.int32)], True, col, 1, cv2.LINE_AA)
    names = set(templates.attrs.get("", {}).get("models", [])) if templates is not None else set()
    with_truth = len(detections) and "correct" in detections
    labels = []
    # rejected first: accepted edges and labels are drawn over them
    order = detections.sort_values("accepted", kind="stable") if len(detections) else detections
    for r in (order.itertuples(index=False) if len(order) else []):
        T = pose_from_row(r._asdict())
        accepted = bool(r.accepted)
        col = _bgr(colours.get(str(r.model_id), "#ffffff"))
        if not accepted:
            col = tuple(int(0.45 * c + 0.55 * 140) for c in col)
        segs = np.zeros((0, 4))
        if str(r.model_id) in names:
            db = templates.subtree(f"models/{r.model_id}")
            v, _ = nearest_views(db, T, k=1)
            segs = project_template(camera, T, view_slice(db, int(v[0]), "segments"))
            segs = segs[np.isfinite(segs).all(axis=1)]
            for s in np.round(segs).astype(np.int32):
                cv2.line(img, (int(s[0]), int(s[1])), (int(s[2]), int(s[3])), col, 2 if accepted else 1, cv2.LINE_AA)
        uv = segs.reshape(-1, 2) if len(segs) else camera.project(T, np.zeros((1, 3)))
        if not np.all(np.isfinite(uv)):
            continue
        if accepted:
            text, bg = f"{r.model_id} {float(r.score):.2f}", (40, 40, 40)
            if with_truth:
                gm = str(r.gt_model_id) if r.gt_model_id is not None else ""
                if bool(r.correct):
                    bg = (75, 157, 46)
                elif gm:
                    text, bg = text + f" (true {gm})", (61, 61, 212)
                else:
                    text, bg = text + " (no lamp)", (110, 110, 110)
            labels.append((0, text, bg, uv))
        else:
            labels.append((1, f"{r.model_id} {float(r.score):.2f} rejected", (60, 60, 60), uv))
    placed: list = []
    for rank, text, bg, uv in sorted(labels, key=lambda x: x[0]):      # accepted labels get the best spots
        _label(img, text, (float(uv[:, 0].mean()), float(uv[:, 1].min()) - 3), bg, placed,
               0.45 if rank == 0 else 0.38)
    return img


def _encode_png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


# ------------------------------------------------------------------------------ HTML
CSS = """
body{font:15px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,"DejaVu Sans",sans-serif;margin:0;color:#1d2733;background:#f4f6f9}
header{background:#1f2d3d;color:#fff;padding:22px 32px 18px}
header h1{margin:0;font-size:24px;font-weight:600}
header p{margin:4px 0 0;color:#b9c6d4;font-size:13px}
main{max-width:1180px;margin:0 auto;padding:20px 28px 40px}
section{background:#fff;border-radius:8px;box-shadow:0 1px 3px rgba(0,0,0,.08);padding:18px 22px;margin:0 0 18px}
h2{font-size:17px;margin:0 0 12px;color:#1f2d3d}
.cards{display:flex;flex-wrap:wrap;gap:12px;margin:0 0 18px}
.card{flex:1 1 110px;background:#fff;border-radius:8px;box-shadow:0 1px 3px rgba(0,0,0,.08);padding:12px 16px}
.card .v{font-size:26px;font-weight:650;color:#1f2d3d}
.card .l{font-size:12px;color:#667;text-transform:uppercase;letter-spacing:.04em}
.card .s{font-size:12px;color:#889}
table{border-collapse:collapse;font-size:13.5px;width:100%}
th,td{padding:5px 10px;border-bottom:1px solid #e8ebef;text-align:right}
th{background:#f2f4f7;font-weight:600;color:#33414f}
td:first-child,th:first-child,th.l{text-align:left}
td.l{text-align:left}
td.nw{white-space:nowrap}
tr.tot td{font-weight:650;border-top:2px solid #cfd6de}
tr.out td{background:#fdf1f1}
tr.rec td{color:#889}
.ok{color:#2e9d4b;font-weight:600}.bad{color:#d43d3d;font-weight:600}
.grid{display:flex;flex-wrap:wrap;gap:14px;align-items:flex-start}
.grid figure{margin:0;flex:1 1 340px}
figure img{max-width:100%;height:auto;display:block}
figcaption{font-size:12.5px;color:#667;margin-top:4px}
.gallery{display:grid;grid-template-columns:repeat(auto-fill,minmax(480px,1fr));gap:12px}
.gallery figure{margin:0}
.gallery img{width:100%;border-radius:4px}
.note{font-size:13px;color:#667}
a{color:#2a62b8}
.sw{display:inline-block;width:11px;height:11px;border-radius:2px;margin-right:5px;vertical-align:-1px}
"""


def _img(png: bytes, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode()}">'


def _fmt(v, spec="{:.1%}") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return spec.format(v)


def _card(value: str, label: str, sub: str = "") -> str:
    return (f'<div class="card"><div class="v">{value}</div><div class="l">{html.escape(label)}</div>'
            f'<div class="s">{html.escape(sub)}</div></div>')


def index_html(metrics: dict, figs: dict[str, bytes], gallery: list[tuple[int, bytes]], catalogue) -> bytes:
    """The self-contained report page (no script, no network)."""
    models = getattr(catalogue, "models", {}) or {}
    colours = _model_colours(list(models))
    gt = metrics.get("ground_truth")
    fr, pl, tot = metrics["frames"], metrics["pipeline"], metrics["totals"]
    space_names = {r["space_id"]: r["name"] or r["space_id"] for r in metrics["inventory"]}
    E = html.escape
    parts = ['<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">',
             '<meta name="viewport" content="width=device-width,initial-scale=1">',
             '<title>lampflow — lighting inventory</title>', f"<style>{CSS}</style></head><body>",
             '<header><h1>Lighting inventory</h1>',
             f'<p>lampflow report · {fr["ok"]} of {fr["total"]} frames processed · '
             f'{len(models)} catalogue models · <a style="color:#cfe0ff" href="timing.html">timing &amp; memory</a>'
             f' · files: <a style="color:#cfe0ff" href="lamps.csv">lamps.csv</a>, '
             f'<a style="color:#cfe0ff" href="building.xml">building.xml</a>, '
             f'<a style="color:#cfe0ff" href="metrics.json">metrics.json</a>, '
             f'<a style="color:#cfe0ff" href="detections.parquet">detections.parquet</a></p></header><main>']
    cards = [_card(str(tot["lamps"]), "lamps found",
                   ", ".join(f"{n}× {m}" for m, n in pl["lamps_by_model"].items()) or "none"),
             _card(f'{tot["power_w"] / 1000:.2f} kW', "installed power", f'{tot["lumens"] / 1000:.0f} klm'),
             _card(str(pl["detections_accepted"]), "accepted detections",
                   f'of {pl["detections"]} refined, {pl["blobs"]} blobs')]
    if gt:
        L, I, D = gt["lamps"], gt["identification"], gt["detection"]
        cards += [_card(f'{L["n_matched"]}/{L["n_truth"]}', "lamps vs truth",
                        f'recall {_fmt(L["recall"])} · precision {_fmt(L["precision"])} · {L["duplicates"]} duplicates'),
                  _card(_fmt(I["accuracy"]), "identification accuracy", f'{I["n_correct"]} of {I["n_matched"]} detections'),
                  _card(_fmt(L["position_error_m"]["median"], "{:.2f} m"), "median position error",
                        f'orientation {_fmt(L["orientation_error_deg"]["median"], "{:.1f}°")}'),
                  _card(_fmt(D["recall"]), "per-frame recall", f'precision {_fmt(D["precision"])}')]
    parts.append('<div class="cards">' + "".join(cards) + "</div>")

    # inventory: one row per model found or true in the Space (a true model never found shows as 0)
    rows = []
    for r in metrics["inventory"]:
        tbm = r["truth_by_model"] or {}
        ms = sorted(set(r["by_model"]) | set(tbm)) or [""]
        outside = r["space_id"] == ""
        head = (f'<b class="bad">{E(r["name"])}</b><br><span class="note">see <a href="#lamps">the lamp list</a></span>'
                if outside else f'<b>{E(r["name"] or r["space_id"])}</b><br><span class="note">{E(r["space_id"])}</span>')
        head += f'<br><span class="note">{r["lamps"]} found' + (f' · {r["truth"]} true' if r["truth"] is not None
                                                                else "") + "</span>"
        for k, m in enumerate(ms):
            n = r["by_model"].get(m, 0)
            meta = models[m].meta if m in models else {}
            truth = ""
            if r["truth"] is not None:
                t = tbm.get(m, 0)
                truth = f'<span class="{"ok" if t == n else "bad"}">{t}</span>'
            rows.append("<tr>" + (f'<td class="l" rowspan="{len(ms)}">{head}</td>' if k == 0 else "")
                        + (f'<td class="l"><span class="sw" style="background:{colours.get(m, "#999")}"></span>{E(m)}'
                           f'<br><span class="note">{E(str(meta.get("name", "")))}</span></td>' if m else '<td class="l">—</td>')
                        + f"<td>{n}</td>" + (f"<td>{truth}</td>" if gt else "")
                        + f'<td>{n * _meta_power_w(meta):.0f}</td><td>{n * _meta_lumens(meta):,.0f}</td></tr>')
    parts.append('<section><h2>Inventory per Space</h2><table><tr><th>Space</th><th class="l">model</th><th>count</th>'
                 + ("<th>truth</th>" if gt else "") + "<th>power (W)</th><th>lumens (lm)</th></tr>" + "".join(rows)
                 + f'<tr class="tot"><td>total</td><td></td><td>{tot["lamps"]}</td>'
                 + (f'<td>{gt["lamps"]["n_truth"]}</td>' if gt else "")
                 + f'<td>{tot["power_w"]:.0f}</td><td>{tot["lumens"]:,.0f}</td></tr></table></section>')

    lamp_recs = metrics.get("lamps") or []
    n_out = sum(1 for r in lamp_recs if r["space_id"] == "")
    if "map.png" in figs:
        parts.append('<section><h2>Map</h2><figure>' + _img(figs["map.png"], "top-down map")
                     + "<figcaption>Top-down view of the building's Spaces. Filled outlines: fused lamps "
                       "(emitter, coloured by model, with lamp id); grey line: camera path"
                     + ("; ×: ground-truth lamps (black: found, joined to their fused lamp; red: not found)" if gt else "")
                     + (f"; <b class=\"bad\">red dashed rings: the {n_out} fused lamp{'s' if n_out != 1 else ''} "
                        "outside every Space</b> (with the distance to the nearest Space): not in any Space's "
                        "inventory; usually false detections" if n_out else "")
                     + ".</figcaption></figure></section>")
    if lamp_recs:
        status = {"matched": ("ok", "matched"), "duplicate": ("bad", "duplicate"), "false": ("bad", "no true lamp")}
        rows = []
        for r in lamp_recs:
            out = r["space_id"] == ""
            where = (f'<span class="bad">outside every Space ({_fmt(r["outside_m"], "{:.1f} m")} away)</span>' if out
                     else E(space_names.get(r["space_id"], r["space_id"])))
            t = ""
            if gt:
                cls, word = status.get(r["truth"], ("", "–"))
                t = f'<td class="l"><span class="{cls}">{word}</span>'
                if r["truth_lamp_id"] is not None:
                    wrong = r["truth"] == "matched" and r["truth_model_id"] != r["model_id"]
                    t += (f' {E(r["truth_lamp_id"])} (<span class="{"bad" if wrong else ""}">'
                          f'{E(r["truth_model_id"])}</span>)')
                t += (f'</td><td>{_fmt(r["position_error_m"], "{:.2f}")}</td>'
                      f'<td>{_fmt(r["orientation_error_deg"], "{:.1f}")}</td>')
            tr = '<tr class="out">' if out else "<tr>"
            rows.append(f'{tr}<td>{r["lamp_id"]}</td><td class="l nw">'
                        f'<span class="sw" style="background:{colours.get(r["model_id"], "#999")}"></span>'
                        f'{E(r["model_id"])}</td><td class="l">{where}</td>'
                        f'<td>{r["x"]:.2f}</td><td>{r["y"]:.2f}</td><td>{r["z"]:.2f}</td><td>{r["score"]:.2f}</td>'
                        f'<td>{r["n_detections"]}</td>{t}</tr>')
        parts.append('<section id="lamps"><h2>Fused lamps</h2><table><tr><th>lamp</th><th class="l">model</th>'
                     '<th class="l">Space</th><th>x (m)</th><th>y (m)</th><th>z (m)</th><th>score</th>'
                     '<th>detections</th>'
                     + ('<th class="l">ground truth (true model)</th><th>position error (m)</th>'
                        '<th>orientation error (°)</th>' if gt else "")
                     + "</tr>" + "".join(rows) + '</table><p class="note">As in <a href="lamps.csv">lamps.csv</a>. '
                     "Score: mean D²CO score of the lamp's detections."
                     + (" Ground truth: <i>matched</i> one-to-one with a true lamp within "
                        f'{metrics["params"]["lamp_match_distance_m"]} m; <i>duplicate</i>: a second fused lamp on an '
                        "already matched true lamp; <i>no true lamp</i>: none that near (a false lamp). Orientation "
                        "error up to the emitter's symmetry." if gt else "") + "</p></section>")
    if gt:
        L = gt["lamps"]
        pe, oe = L["position_error_m"], L["orientation_error_deg"]
        parts.append(
            '<section><h2>Fused lamps against ground truth</h2><table><tr><th>measure</th><th>value</th>'
            '<th class="l">definition</th></tr>'
            + "".join(f'<tr><td>{a}</td><td>{b}</td><td class="l note">{c}</td></tr>' for a, b, c in (
                ("true lamps", L["n_truth"], f'{L["n_observable"]} of them observable (should be found in at least '
                                              "one frame)"),
                ("fused lamps", L["n_fused"], f"{n_out} outside every Space"),
                ("matched", L["n_matched"], f'one-to-one within {metrics["params"]["lamp_match_distance_m"]} m'),
                ("recall", _fmt(L["recall"]), f'matched / true lamps; of the observable ones: '
                                              f'{_fmt(L["recall_observable"])}'),
                ("precision", _fmt(L["precision"]), "matched / fused lamps"),
                ("duplicates", L["duplicates"], "fused lamps on an already matched true lamp"),
                ("model accuracy", _fmt(L["model_accuracy"]), "matched lamps with the true model"),
                ("position error (m)", _fmt(pe["median"], "{:.3f}"),
                 f'median; mean {_fmt(pe["mean"], "{:.3f}")}, p95 {_fmt(pe["p95"], "{:.3f}")}, '
                 f'max {_fmt(pe["max"], "{:.3f}")}'),
                ("orientation error (°)", _fmt(oe["median"], "{:.1f}"),
                 f'median; mean {_fmt(oe["mean"], "{:.1f}")}, p95 {_fmt(oe["p95"], "{:.1f}")}, '
                 f'max {_fmt(oe["max"], "{:.1f}")}'),
                ("Spaces with the true count", f'{L["spaces_correct"]} / {L["spaces_total"]}',
                 "per-Space lamp counts equal to the truth (inventory above)"),
                ("… and the true count per model", f'{L["spaces_correct_by_model"]} / {L["spaces_total"]}',
                 "every model's count in the Space equal to the truth")))
            + "</table></section>")
    if gt:
        I = gt["identification"]
        parts.append('<section><h2>Identification</h2><div class="grid">'
                     '<figure style="flex:0 1 420px">' + _img(figs["confusion.png"], "confusion matrix")
                     + f'<figcaption>Confusion matrix of accepted detections per frame: {I["n_correct"]} of '
                       f'{I["n_matched"]} correctly identified ({_fmt(I["accuracy"])}); {I["n_wrong"]} wrong, '
                       f'{I["below_score"]} of them with score below {metrics["params"]["confidence_score"]}. Row '
                       '"false": detections on no lamp; column "missed": lamps that should have been found '
                       '(visible, near and high enough) but were not.</figcaption></figure>'
                     '<figure>' + _img(figs["recall_bins.png"], "recall by bins")
                     + "<figcaption>Per-frame detection recall (lamps, by true distance / angle) and precision "
                       "(accepted detections, by their own distance / angle); numbers: counts per bin."
                       "</figcaption></figure></div></section>")
    parts.append('<section><h2>Detections</h2><div class="grid">')
    for name, cap in (("scatter_distance_angle.png", "distance vs angle of view"),
                      ("scatter_distance_score.png", "distance vs score"),
                      ("scatter_angle_score.png", "angle of view vs score")):
        parts.append("<figure>" + _img(figs[name], cap) + f"<figcaption>{cap}"
                     + (" — green: correct model, red: wrong model, grey: on no lamp" if gt else " — by model")
                     + "</figcaption></figure>")
    parts.append("</div></section>")
    if gallery:
        parts.append('<section><h2>Sample frames</h2><p class="note">Cyan boxes: regions of interest where the '
                     'distance tensors are computed; yellow outlines: blobs with a kept pose hypothesis (grey: none '
                     'kept); thick coloured lines: the refined model edges (D²CO pose) of accepted detections, in the '
                     "model's colour, labelled with model and score"
                     + (" — label green: correct model, red: wrong model (true model in brackets), grey: on no "
                        f"lamp (no true emitter overlaps it with IoU ≥ {metrics['params']['match_iou']})" if gt else "")
                     + '; thin dimmed lines: rejected detections.</p><div class="gallery">')
        for fid, png in gallery:
            parts.append("<figure>" + _img(png, f"frame {fid}") + f"<figcaption>frame {fid}</figcaption></figure>")
        parts.append("</div></section>")
    # frames
    sk = fr["skipped_by_reason"]
    parts.append('<section><h2>Frames</h2><p>' + f'{fr["total"]} frames in the source, {fr["ok"]} processed, '
                 f'{fr["skipped"]} skipped' + (": " + ", ".join(f"{n} {E(k)}" for k, n in sk.items()) if sk else "")
                 + f'.</p><table><tr><th>stage output</th><th>count</th></tr>'
                 + "".join(f"<tr><td>{E(k)}</td><td>{v}</td></tr>" for k, v in pl.items() if not isinstance(v, dict))
                 + '</table><p class="note">Times and memory per stage: <a href="timing.html">timing.html</a>.</p>'
                 "</section>")
    parts.append("</main></body></html>")
    return "\n".join(parts).encode()


# ------------------------------------------------------------------------------ stage
def build_reports(detections: pd.DataFrame, candidates: pd.DataFrame, rois: pd.DataFrame, lamps: pd.DataFrame,
                  associations: pd.DataFrame, assignments: pd.DataFrame, gbxml: bytes, catalogue, ground_truth,
                  frame_index: pd.DataFrame, frame_samples: dict, camera, frame_poses: pd.DataFrame,
                  extrinsic: np.ndarray, building: bytes | None, templates, params: dict) -> dict:
    """Global stage ``reports``: inventory, accuracy and figures of a run (paper §4).

    Parameters
    ----------
    detections, candidates, rois : the per-frame tables of all frames (with ``frame_id``).
    lamps, associations : ``fusion`` outputs (``T_W_O`` in metres, frame W).
    assignments, gbxml : ``bim`` outputs.
    catalogue : :class:`lampflow.catalogue.Catalogue` (model metadata for power and lumens).
    ground_truth : :class:`lampflow.evaluation.GroundTruth` or None.
    frame_index : every frame's ``frame_id, t, status, reason``.
    frame_samples : {frame_id: uint8 (H, W) image} for the gallery.
    camera : :class:`lampflow.camera.Camera` (gallery projections).
    frame_poses, extrinsic : ``T_W_D`` per frame and ``T_D_C``: the camera path on the map.
    building : the survey's gbXML bytes (Spaces for the map) or None.
    templates : the template DB (refined model edges in the gallery).
    params : see ``DEFAULT_PARAMS`` (IoU, eligibility, bins, dpi).

    Returns
    -------
    ``{"report": {relative path: bytes}}`` — see the module docstring.
    """
    p = _params(params)
    dpi = int(p["dpi"])
    models = list(getattr(catalogue, "models", {}) or {})
    det = detections if detections is not None and len(detections) else pd.DataFrame(
        {c: [] for c in ["frame_id", "det_id", "blob_id", "model_id", *POSE_COLUMNS, "score", "accepted",
                         "distance_m", "elevation_deg"]})
    det = det.sort_values(["frame_id", "det_id"], kind="stable").reset_index(drop=True)
    det["accepted"] = det["accepted"].astype(bool)
    cand = candidates if candidates is not None and len(candidates) else pd.DataFrame(
        {"frame_id": [], "blob_id": [], "model_id": [], "kept": [], "corners_px": []})
    rois = rois if rois is not None and len(rois) else pd.DataFrame({"frame_id": [], "x0": [], "y0": [], "x1": [], "y1": []})
    lamps = lamps if lamps is not None else pd.DataFrame({c: [] for c in ["lamp_id", "model_id", *POSE_COLUMNS]})
    lamp_rows = lamps_table(lamps, assignments)
    from lampflow.gbxml import read_spaces
    spaces = read_spaces(building) if building else []

    idx = frame_index if frame_index is not None else pd.DataFrame({"frame_id": [], "status": [], "reason": []})
    skipped = idx[idx["status"] != "ok"]
    frames = {"total": int(len(idx)), "ok": int((idx["status"] == "ok").sum()), "skipped": int(len(skipped)),
              "skipped_by_reason": {str(k): int(v) for k, v in sorted(skipped["reason"].value_counts().items())}}
    kept = cand["kept"].astype(bool) if len(cand) else pd.Series([], dtype=bool)
    with_model = cand["model_id"].astype(str) != "" if len(cand) else pd.Series([], dtype=bool)
    pipeline = {"blobs": int(len(cand.groupby(["frame_id", "blob_id"]))) if len(cand) else 0,
                "hypotheses": int(with_model.sum()), "hypotheses_kept": int((kept & with_model).sum()),
                "rois": int(len(rois)), "detections": int(len(det)), "detections_accepted": int(det["accepted"].sum()),
                "lamps": int(len(lamp_rows)), "lamps_unassigned": int((lamp_rows["space_id"] == "").sum()),
                "lamps_by_model": {str(k): int(v) for k, v in sorted(lamp_rows["model_id"].astype(str).value_counts().items())}}
    truth = ground_truth.lamps if ground_truth is not None else None
    inv = inventory(lamp_rows, catalogue, spaces, truth)
    totals = {"lamps": int(len(lamp_rows)), "power_w": float(sum(r["power_w"] for r in inv)),
              "lumens": float(sum(r["lumens"] for r in inv))}

    # detections.parquet: the detections with their fused lamp (and the truth they match)
    out_det = det.copy()
    lamp_of = {}
    if associations is not None and len(associations):
        lamp_of = {(int(f), int(d)): int(l) for f, d, l in associations[["frame_id", "det_id", "lamp_id"]].itertuples(index=False)}
    out_det["lamp_id"] = np.array([lamp_of.get((int(f), int(d)), -1) for f, d in zip(out_det["frame_id"], out_det["det_id"])],
                                  np.int64)
    files: dict[str, bytes] = {}
    figs: dict[str, bytes] = {}
    matches: list = []
    gt_metrics = None
    if ground_truth is not None:
        ok_frames = idx.loc[idx["status"] == "ok", "frame_id"].astype(int).tolist()
        mdets, sightings = ev.match_detections(det, ground_truth, catalogue, camera, ok_frames,
                                               float(p["match_iou"]), float(p["min_visible_fraction"]),
                                               float(p["max_distance_m"]), float(p["min_elevation_deg"]))
        gt_metrics, cm, matches = accuracy(mdets, sightings, lamps.reset_index(drop=True), lamp_rows, ground_truth,
                                           catalogue, inv, p)
        for c in ("gt_lamp_id", "gt_model_id", "iou", "correct"):
            out_det[c] = mdets[c].to_numpy()
        figs["confusion.png"] = confusion_figure(cm, dpi)
        figs["recall_bins.png"] = bins_figure(gt_metrics["detection"], dpi)
        sc = mdets
    else:
        sc = det.assign(gt_lamp_id="", correct=False)
    with_truth = ground_truth is not None
    figs["scatter_distance_angle.png"] = scatter_figure(sc, "distance_m", "elevation_deg", "distance to camera (m)",
                                                        "angle of view to the ceiling plane (°)", models, with_truth, dpi)
    figs["scatter_distance_score.png"] = scatter_figure(sc, "distance_m", "score", "distance to camera (m)", "score",
                                                        models, with_truth, dpi, float(p["confidence_score"]))
    figs["scatter_angle_score.png"] = scatter_figure(sc, "elevation_deg", "score",
                                                     "angle of view to the ceiling plane (°)", "score", models,
                                                     with_truth, dpi, float(p["confidence_score"]))
    lamp_recs = lamp_list(lamps, assignments, truth, matches, catalogue, float(p["lamp_match_distance_m"]))
    if spaces or len(lamps) or truth is not None:
        figs["map.png"] = map_figure(spaces, lamps.reset_index(drop=True), lamp_rows, catalogue, truth, matches, dpi,
                                     camera_path_xy(frame_poses, extrinsic),
                                     {r["lamp_id"]: r["outside_m"] for r in lamp_recs if r["space_id"] == ""})

    gallery = []
    for fid in sorted(frame_samples or {}):
        def of(df):
            return df[df["frame_id"] == fid].drop(columns="frame_id") if len(df) else df
        img = gallery_image(np.asarray(frame_samples[fid]), of(cand), of(rois), of(out_det), templates, camera,
                            models)
        png = _encode_png(img)
        gallery.append((int(fid), png))
        files[f"gallery_{int(fid)}.png"] = png

    metrics = {"frames": frames, "pipeline": pipeline, "inventory": inv, "totals": totals, "lamps": lamp_recs,
               "ground_truth": gt_metrics, "params": {k: p[k] for k in sorted(p)}}
    metrics = _clean(metrics)
    files.update(figs)
    files["metrics.json"] = (json.dumps(metrics, indent=1, sort_keys=False) + "\n").encode()
    files["lamps.csv"] = lamp_rows.to_csv(index=False, float_format="%.6f", lineterminator="\n").encode()
    buf = io.BytesIO()
    out_det.to_parquet(buf, index=False, engine="pyarrow")
    files["detections.parquet"] = buf.getvalue()
    files["building.xml"] = bytes(gbxml) if gbxml is not None else b""
    files["index.html"] = index_html(metrics, figs, gallery, catalogue)
    return {"report": files}


# ------------------------------------------------------------------------------ timing (volatile)
TENSOR_STEPS = ("edge", "dist", "rec", "integ", "smth", "total")
TIMING_DEFAULTS = {"n_bins": 60, "truncate_px": 30.0, "penalty_px_per_bin": 0.5, "dt_mask": "precise",
                   "min_segment_px": 0.0, "whole_image_frames": 6, "parallel_rois": 2, "dpi": 100}


def tensor_comparison(rois: pd.DataFrame, frame_samples: dict, params: dict) -> dict:
    """Global cached stage ``tensor_comparison``: paper Tables 3 and 4 on the sample frames,
    whole-image tensors vs the frame's ROIs.

    Both are timed here, one after the other in this process (the ROIs once sequentially and once
    in ``parallel_rois`` threads: the PAR column), so the two columns share the machine's load; the
    ROI times the tensors stage recorded (``rois``) are reported alongside. Cached, not part of the
    volatile ``timing`` page: re-timing whole-image tensors at every publish was 2.5 s of a 7.3 s
    warm rerun of 600 lab frames (issue 10); the page adds the run records' stage times to it.

    Parameters: ``n_bins, truncate_px, penalty_px_per_bin, dt_mask, min_segment_px`` (as the
    tensors stage), ``whole_image_frames`` (at most this many samples timed), ``parallel_rois``.
    Returns ``{"comparison": {...}}`` (format json): ``samples`` (``frame_id``, ``whole``,
    ``rois``, ``rois_recorded``: per-step ms, MB, pixels), the means and ratios, ``per_frame``
    (ROI ms summed per frame, from ``rois``).
    """
    params = {**TIMING_DEFAULTS, **(params or {})}
    rois = rois if rois is not None and len(rois) else pd.DataFrame({"frame_id": []})
    from lampflow import chamfer
    from lampflow.stages.tensors import build_roi_tensors

    opts = {"n_bins": int(params["n_bins"]), "truncate_px": float(params["truncate_px"]),
            "penalty_px_per_bin": float(params["penalty_px_per_bin"]), "dt_mask": params["dt_mask"],
            "min_segment_px": float(params["min_segment_px"])}
    samples = []
    if frame_samples:   # warm-up, untimed: compiled kernels loaded and buffers touched before anything is timed
        chamfer.build_tensors(np.asarray(frame_samples[sorted(frame_samples)[0]]), None, **opts)

    def tensor_mb(nb):
        return (nb["dt3"] + nb["idt3"] + nb["smooth"]) / 2**20

    for fid in sorted(frame_samples or {})[: int(params["whole_image_frames"])]:
        img = np.asarray(frame_samples[fid])
        T = chamfer.build_tensors(img, None, **opts)
        whole = {f"{k}_ms": float(T.timings_ms[k]) for k in TENSOR_STEPS}
        whole.update(mb=tensor_mb(T.nbytes), pixels=int(img.shape[0] * img.shape[1]))
        del T
        r = rois[rois["frame_id"] == fid] if len(rois) else rois
        recorded = now = None
        if len(r):
            recorded = {f"{k}_ms": float(r[f"{k}_ms"].sum()) for k in TENSOR_STEPS}
            recorded.update(n=int(len(r)), mb=float((r["bytes_dt3"] + r["bytes_idt3"] + r["bytes_smooth"]).sum()) / 2**20,
                            pixels=int(((r["x1"] - r["x0"]) * (r["y1"] - r["y0"])).sum()))
            boxes = [tuple(int(v) for v in b) for b in r[["x0", "y0", "x1", "y1"]].to_numpy()]
            Ts = build_roi_tensors(img, boxes, opts, 1)
            now = {f"{k}_ms": float(sum(t.timings_ms[k] for t in Ts)) for k in TENSOR_STEPS}
            now.update(n=len(boxes), mb=float(sum(tensor_mb(t.nbytes) for t in Ts)), pixels=recorded["pixels"])
            del Ts
            t0 = time.perf_counter()
            Ts = build_roi_tensors(img, boxes, opts, int(params["parallel_rois"]))
            now["par_ms"] = 1e3 * (time.perf_counter() - t0)
            del Ts
        samples.append({"frame_id": int(fid), "whole": whole, "rois": now, "rois_recorded": recorded})
    with_roi = [s for s in samples if s["rois"]]
    mw = float(np.mean([s["whole"]["total_ms"] for s in with_roi])) if with_roi else float("nan")
    mr = float(np.mean([s["rois"]["total_ms"] for s in with_roi])) if with_roi else float("nan")
    mp = float(np.mean([s["rois"]["par_ms"] for s in with_roi])) if with_roi else float("nan")
    mrec = float(np.mean([s["rois_recorded"]["total_ms"] for s in with_roi])) if with_roi else float("nan")
    per_frame = {}
    if len(rois):
        per_frame = {int(k): float(v) for k, v in rois.groupby("frame_id")["total_ms"].sum().items()}
    all_whole = [s["whole"]["total_ms"] for s in samples]
    return {"comparison": _clean({
        "samples": samples, "mean_whole_ms": mw, "mean_rois_ms": mr, "mean_rois_par_ms": mp,
        "mean_rois_recorded_ms": mrec, "ratio": _ratio(mr, mw) if with_roi else None,
        "ratio_par": _ratio(mp, mw) if with_roi else None,
        "mean_whole_all_samples_ms": float(np.mean(all_whole)) if all_whole else None, "per_frame": per_frame})}


def _stage_table(records: dict) -> dict:
    e, fr = records.get("entries"), records.get("frames")
    out = {}
    if e is None or not len(e):
        return out
    for stage, g in e.groupby("stage", sort=False):
        f = fr[fr["stage"] == stage]["seconds"].to_numpy(float) * 1e3 if fr is not None and len(fr) else np.zeros(0)
        out[str(stage)] = {
            "entries": int(len(g)), "frames": int(g["n_frames"].sum()), "total_s": float(g["seconds"].sum()),
            "frame_median_ms": float(np.median(f)) if f.size else None,
            "frame_p95_ms": float(np.percentile(f, 95)) if f.size else None,
            "frame_mean_ms": float(f.mean()) if f.size else None,
            "peak_rss_mb": float(g["peak_rss_bytes"].max()) / 2**20 if g["peak_rss_bytes"].notna().any() else None,
            "rss_growth_mb": (float(g["rss_growth_bytes"].max()) / 2**20
                              if "rss_growth_bytes" in g and g["rss_growth_bytes"].notna().any() else None),
            "bytes": int(g["bytes"].sum()), "runs": int(g["run_id"].nunique())}
    return out


def tensor_time_figure(per_frame: dict, records: dict, comparison: dict, dpi: int) -> bytes:
    """Per-frame tensor time (the paper's Fig. "times"): ROIs summed, stage wall time, whole image."""
    fig = _figure(9.0, 3.8)
    ax = fig.add_subplot()
    _style(ax)
    if per_frame:
        f = np.array(sorted(per_frame))
        ax.plot(f, [per_frame[k] for k in f], "o-", ms=3, lw=1, color="#3b7dd8", label="ROIs, sum of ROI times (run)")
    fr = records.get("frames")
    if fr is not None and len(fr):
        t = fr[fr["stage"] == "tensors"].sort_values("frame_id")
        if len(t):
            ax.plot(t["frame_id"], t["seconds"] * 1e3, "-", lw=1, color="#f0a030",
                    label="tensors stage per frame (parallel ROIs, run)")
    s = comparison["samples"]
    if s:
        ax.scatter([x["frame_id"] for x in s], [x["whole"]["total_ms"] for x in s], marker="s", s=30, color="#d43d3d",
                   zorder=3, label="whole image (samples, timed after the run)")
        r = [x for x in s if x["rois"]]
        if r:
            ax.scatter([x["frame_id"] for x in r], [x["rois"]["total_ms"] for x in r], marker="s", s=30,
                       facecolors="white", edgecolors="#3b7dd8", lw=1.5, zorder=3,
                       label="ROIs (samples, timed after the run)")
    ax.set_xlabel("frame")
    ax.set_ylabel("DT3 + IDT3 time (ms)")
    ax.set_yscale("symlog", linthresh=10)
    if ax.has_data():
        fig.legend(*ax.get_legend_handles_labels(), fontsize=8, frameon=False, loc="outside lower center", ncol=2)
    return _png(fig, dpi)


def timing_html(doc: dict, plot: bytes) -> bytes:
    E = html.escape
    st = doc["stages"]

    def f(v, spec="{:.1f}"):
        return _fmt(v, spec)
    rows = "".join(
        f'<tr><td>{E(s)}</td><td>{v["entries"]}</td><td>{v["frames"]}</td><td>{f(v["total_s"], "{:.2f}")}</td>'
        f'<td>{f(v["frame_median_ms"])}</td><td>{f(v["frame_p95_ms"])}</td><td>{f(v["peak_rss_mb"], "{:.0f}")}</td>'
        f'<td>{f(v.get("rss_growth_mb"), "{:.0f}")}</td>'
        f'<td>{v["bytes"] / 2**20:.2f}</td><td>{v["runs"]}</td></tr>' for s, v in st.items())
    total_s = sum(v["total_s"] for v in st.values())
    plan_mb = sum(v["bytes"] for v in st.values()) / 2**20
    T = doc["tensors"]
    hdr = "".join(f"<th>{k.capitalize() if k != 'total' else 'TOTAL'}</th>" for k in TENSOR_STEPS)
    t3 = []
    for s in T["samples"]:
        w, r, rec = s["whole"], s["rois"], s["rois_recorded"]
        n_rows = 3 if rec else 2
        t3.append(f'<tr><td rowspan="{n_rows}"><b>frame {s["frame_id"]}</b></td><td class="l">Whole</td>'
                  + "".join(f'<td>{w[f"{k}_ms"]:.2f}</td>' for k in TENSOR_STEPS) + "<td>–</td></tr>")
        t3.append('<tr><td class="l">ROIs' + (f' ({r["n"]})' if r else "") + "</td>"
                  + ("".join(f'<td>{r[f"{k}_ms"]:.2f}</td>' for k in TENSOR_STEPS) + f'<td>{r["par_ms"]:.2f}</td>' if r
                     else '<td colspan="7" class="l note">no ROI in this frame</td>') + "</tr>")
        if rec:
            t3.append('<tr class="rec"><td class="l">ROIs, in the run</td>'
                      + "".join(f'<td>{rec[f"{k}_ms"]:.2f}</td>' for k in TENSOR_STEPS)
                      + f'<td>{f(rec["stage_ms"], "{:.2f}")}</td></tr>')
    t4h = "".join(f'<th>ROIs, frame {s["frame_id"]}</th>' for s in T["samples"])
    whole_mb = T["samples"][0]["whole"]["mb"] if T["samples"] else None
    t4 = "".join(f'<td>{s["rois"]["mb"]:.2f}</td>' if s["rois"] else "<td>–</td>" for s in T["samples"])
    ratio, ratio_par = T["ratio"], T.get("ratio_par")
    peak = max((v["peak_rss_mb"] for v in st.values() if v["peak_rss_mb"] is not None), default=None)
    parts = ['<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>lampflow — timing and memory</title>',
             f"<style>{CSS}</style></head><body><header><h1>Timing and memory</h1>"
             '<p>from the cache\'s records of this run · <a style="color:#cfe0ff" href="index.html">back to the report'
             '</a> (frames processed and skipped, with the reasons: its <i>Frames</i> section)'
             + (f' · 1-min load average while its entries were computed {doc["entry_load_1min"]["min"]:.1f}–'
                f'{doc["entry_load_1min"]["max"]:.1f} (median {doc["entry_load_1min"]["median"]:.1f}) on {doc["cpu_count"]} CPUs'
                if doc.get("entry_load_1min") else "") + '</p></header><main>',
             '<div class="cards">' + _card(f"{total_s:.1f} s", "stage time, all entries", "sum of the entries' times")
             + _card(f"{plan_mb:.1f} MB", "this run's cache entries",
                     f'whole cache directory: {doc["cache_bytes"] / 2**20:.1f} MB')
             + _card(f(peak, "{:.0f} MB"), "peak RSS", "largest over the entries (see the note below)")
             + _card(f(T["mean_whole_ms"], "{:.0f} ms"), "tensors: whole image", "mean over sample frames with ROIs")
             + _card(f(T["mean_rois_ms"], "{:.0f} ms"), "tensors: ROIs",
                     (f"{ratio:.0%} of the whole image" if ratio is not None else "")
                     + (f"; parallel: {ratio_par:.0%}" if ratio_par is not None else "")) + "</div>",
             '<section><h2>Per stage</h2><table><tr><th>stage</th><th>entries</th><th>frames</th><th>total (s)</th>'
             '<th>median / frame (ms)</th><th>p95 / frame (ms)</th><th>peak RSS (MB)</th><th>own growth (MB)</th>'
             '<th>on disk (MB)</th>'
             f'<th>runs</th></tr>{rows}</table><p class="note">Times are those of the run that computed each cache '
             "entry; per frame: the stage function's time on one frame (median and 95th percentile over the "
             "frames). <code>frames</code>: frames the stage computed. Peak RSS: the largest resident set, sampled "
             "every 10 ms, of the process that computed an entry of the stage. It is the whole process's memory: "
             "when one process (sync and threads schedulers, or a long-lived worker) runs several stages, it includes "
             "what earlier or concurrent entries still hold, so it bounds the stage's need rather than isolating it. "
             "Own growth: the largest rise of that RSS during one entry above what the process held when the "
             "entry started — what the stage itself added (a lower bound: memory freed earlier is reused). "
             "On disk: the stage's cache entries of this run; <code>runs</code>: distinct runs that computed "
             "them.</p></section>",
             '<section><h2>Distance tensors per frame</h2><figure>' + _img(plot, "tensor time per frame")
             + "<figcaption>DT3<sub>V</sub> + IDT3<sub>V</sub> time per frame over the ROIs and the tensors stage's "
               "wall time per frame, as recorded in the run; squares: whole image and ROIs of the sample frames "
               "timed together once the survey's ROIs were computed (log scale above 10 ms).</figcaption></figure></section>",
             '<section><h2>Whole image vs ROIs (paper Table 3), ms</h2><table><tr><th>image</th><th></th>'
             + hdr + "<th>PAR</th></tr>" + "".join(t3) + '</table><p class="note">Edge: LSD + orientation images, Dist: '
             "distance transforms, Rec: orientation recursion, Integ: integral images, Smth: D²CO smoothing. "
             "<i>Whole</i> and <i>ROIs</i>: timed once the survey's ROIs were computed (cached stage "
             "<code>tensor_comparison</code>, not re-timed on a rerun), one after the other in one process with the tensors stage's "
             "parameters (ROIs: summed over the frame's ROIs; PAR: wall time with the ROIs in "
             f'{doc.get("parallel_rois", 2)} threads), so they share the same machine load. <i>ROIs, in the run</i>: '
             "as the tensors stage recorded them (PAR: its wall time on the frame), under the run's load.</p>"
             "</section>",
             '<section><h2>Tensor memory (paper Table 4), MB</h2><table><tr><th>whole image</th>' + t4h + "</tr><tr><td>"
             + f(whole_mb, "{:.2f}") + "</td>" + t4 + '</tr></table><p class="note">DT3<sub>V</sub> + '
             "IDT3<sub>V</sub> + smoothed DT3 (float32) of the whole image and of each frame's ROIs.</p></section>",
             "</main></body></html>"]
    return "\n".join(parts).encode()


def timing(records: dict, comparison: dict, camera, params: dict) -> dict:
    """Volatile global stage ``timing``: per-stage time and memory, tensors whole image vs ROIs.

    Parameters
    ----------
    records : the engine's ``run_records`` (entries, per-frame seconds, cache size).
    comparison : the cached ``tensor_comparison`` (paper Tables 3 / 4 on the sample frames);
        the tensors stage's recorded wall time of each sample frame is added from ``records``.
    camera : the survey camera (image size, for the record).
    params : ``parallel_rois`` (for the page's note), ``dpi``.

    Returns
    -------
    ``{"timing": {"timing.html": …, "timing.json": …, "tensor_times.png": …}}``
    """
    p = {**TIMING_DEFAULTS, **(params or {})}
    comparison = copy.deepcopy(comparison)
    fr = records.get("frames")
    stage_s = {}
    if fr is not None and len(fr):
        t = fr[fr["stage"] == "tensors"]
        stage_s = dict(zip(t["frame_id"].astype(int), t["seconds"].astype(float)))
    for smp in comparison["samples"]:
        if smp["rois_recorded"]:
            fid = int(smp["frame_id"])
            smp["rois_recorded"]["stage_ms"] = 1e3 * stage_s[fid] if fid in stage_s else None
    per_frame = {int(k): float(v) for k, v in comparison["per_frame"].items()}
    import os
    # the load when the entries were computed (their records), not at publish time: the page is then a
    # function of its inputs and a rerun that computed nothing reuses it (engine: volatile memo)
    e = records.get("entries")
    la = (pd.to_numeric(e["load_avg_1min"], errors="coerce").dropna().to_numpy(float)
          if e is not None and "load_avg_1min" in e else np.zeros(0))
    entry_load = ({"min": float(la.min()), "median": float(np.median(la)), "max": float(la.max()), "n": int(la.size)}
                  if la.size else None)
    doc = {"cache_bytes": int(records.get("cache_bytes") or 0), "stages": _stage_table(records),
           "entry_load_1min": entry_load, "cpu_count": os.cpu_count(),
           "tensors": comparison, "parallel_rois": int(p["parallel_rois"]), "image_size": [int(camera.width), int(camera.height)] if camera is not None else None}
    plot = tensor_time_figure(per_frame, records, comparison, int(p["dpi"]))
    doc = _clean(doc)
    return {"timing": {"timing.json": (json.dumps(doc, indent=1) + "\n").encode(), "tensor_times.png": plot,
                       "timing.html": timing_html(doc, plot)}}
