"""Stage ``tensors``: DT3_V / IDT3_V over regions of interest of a frame (paper §3.3).

The paper's headline speed result: the directional distance tensors are computed only
over small regions of interest (ROIs) around the pose candidates, not over the whole
frame (paper Tables 3 and 4). The tensor algorithms live in :mod:`lampflow.chamfer`;
this stage decides where to compute them.

ROI of a blob: for every kept hypothesis of the blob (``candidates`` rows with
``kept``; one per model and corner ordering, pose ``T_C_O`` from PnP), the visible
template edges (template DB, ``lampflow.templatedb.nearest_views``) of the
``view_neighbours`` viewpoints nearest to the hypothesis' line of sight, projected
with the hypothesis pose; the ROI is the union of their bounding boxes grown by
``roi_margin_px``, its origin moved down to a multiple of 5 px (``ROI_ALIGN_PX``: LSD's
0.8 resampling grid), clipped to the frame.
A hypothesis is dropped — and listed in the root attrs ``dropped`` with its reason —
when its template has no segment in front of the camera (``empty_template``) or its
projected template box does not meet the frame (``off_image``).

The margin must cover (a) the selection's translation search radius
(``search_radius_px``; 0 since the PnP prior, so nothing), (b) how far refinement (D²CO)
moves the template from its start, because a template point outside the ROI gets the
tensor's maximum as a constant cost with zero slope (``lampflow.d2co.DistanceTensor``:
it is not pulled back), and (c) the reach of the distance transform: the DT near the ROI
border is computed from the edges inside the ROI only, so a point with clearance c to the
border has its exact DT value only up to c px. Rule: margin ≥ search radius + refinement's
drift (px) + the DT distances refinement relies on (a few px at ``huber_delta`` 1 px).
Measured with the search off (selection, refinement re-run on cached candidates, lab s303
/ demo, /tmp/s5f/rerun.py): 12 px keeps every refined template ≥ 3.6 / 7.3 px inside its
ROI (5th percentile within 10 m: 7.3 / 11.4 px), ids ≤ 10 m / ≥ 10° 263 → 264 of 271 / 270 of 270, pose
≤ 5 m median 3.71 → 3.70 cm, 2.11 → 2.13° / 3.44 → 3.46 cm, 0.99 → 0.97° vs 16 px, with
0.92 / 0.91× the ROI pixels and 0.96 / 0.95× the tensors CPU; 8 px lets refined templates
leave the ROI (lab: 1 past the border, 8 within 2 px) and moves the lab median rotation
to 2.17°.

Overlapping ROIs of one frame are merged into their bounding box when that box has
no more pixels than the two ROIs computed separately (``merge_rois: auto``; ``never``
/ ``always`` for measurement) — the tensor time is proportional to the pixels, so
this rule never costs more pixels than keeping both. ROIs are computed in a thread
pool of ``parallel_rois`` workers (the paper's PAR column; at most the task's thread
budget, OpenCV's thread count as the engine caps it); each ROI is independent
and deterministic, so the results do not depend on the number of workers.

Orientation convention: edge DIRECTION angle, bin = floor(θ·N/π), see
:mod:`lampflow.chamfer` (D2CO users convert normals with ``normal_to_direction``).

Outputs (docs/CONTRACTS.md §4 "tensors")
----------------------------------------
``rois`` (parquet), one row per ROI:

=============== ====== ====================================================================
roi_id          int    index i of ``roi_{i}`` in ``tensors``
x0, y0, x1, y1  int    box in frame px, x1/y1 exclusive; tensor index [:, v-y0, u-x0]
blob_ids        str    JSON list of the candidate blob ids it serves
hyp_ids         str    JSON list of the kept hypothesis ids it serves (extra column)
n_segments      int    LSD segments found in the ROI
edge_ms …       float  sub-step times (ms): edge, dist, rec, integ, smth, total — Table 3;
                       ``integ_ms`` is 0 (IDT3 is integrated by the reader, below),
                       ``rec_ms`` includes the smoothing and conversion for storage (one
                       fused pass, :func:`lampflow.chamfer.stored_tensors`), ``smth_ms`` 0;
                       with ``store_dt3: windows`` the recursion runs in the readers
                       (:func:`roi_array`), and ``rec_ms`` is the windows' packing only
bytes_*         int    bytes of dt3, idt3, dt3_smooth as float32 tensors in memory — Table 4
=============== ====== ====================================================================

``tensors`` (zarr ArrayTree), by ``store_dt3``: ``windows`` (the default, below) or ``float16``:
``roi_{i}/dt3`` (N,h,w) **float16** px (DT3 ≤ ``truncate_px``
= 30: float16 keeps it within 2^-11 relative, ≤ 0.008 px at 16–30 px, ≤ 0.0005 px below
1 px); by ``store_smooth``: ``residual`` (default) ``roi_{i}/dt3_res`` (N,h,w) int16 — the
float32 DT3's bits minus those of its float16 (|·| ≤ 4096; int32 in the rare case one does
not fit, e.g. float16 subnormals at a penalty < 6e-5 px/bin), from which :func:`roi_array`
rebuilds refinement's float32 smoothed DT3 bit for bit; ``float32``
``roi_{i}/dt3_smooth`` (N,h,w) float32 px, the same values stored; ``float16`` that
float16. ``roi_{i}/segments`` (S,4) float32 — the ROI's LSD segments (x0,y0,x1,y1) in
frame px (the selection's image → template term).
Why the residual: the smoothed DT3 is 4 of the 6 bytes per element of the float32 layout
and its noisy low mantissa bits compress worst, while the residual is zero wherever DT3 is
a float16 (0, 30, integers, half-integers: ~50 % of the elements) and compresses 2× better
than float16 DT3 itself. Measured against the float32 layout and the earlier code
(/tmp/s6d/ab.py: both alternating per frame in one process, cache.write_zarr zstd-1 with
1 thread, lazy reads as the engine's; CPU ms per frame, load 21–29 on the 2 cores), lab
s303 30 frames / demo 30 frames: on disk 2.75 → 1.36 / 2.14 → 1.03 MB; compute 33.1 →
23.2 / 30.1 → 18.7 (with the fused pass and the array-based planning below); write 42.4 →
27.9 / 33.5 → 22.7; stage compute + write 75.5 → 51.1 / 63.6 → 41.4 (0.68× / 0.65×);
with selection's and refinement's reads of the artifact 108.5 → 98.3 / 86.2 → 73.3 (0.91× /
0.85×) — refinement's read costs ~5.5 ms more (rebuilding its smoothed DT3, 5.6 ms/frame on
lab, /tmp/s6d/rd.py). Selection's IDT3 and refinement's DistanceTensor values were identical
bit for bit on every frame. IDT3 is **not stored**: it is the
directional integral of DT3, recomputed by :func:`roi_tensors` from the stored DT3 in a
few ms per ROI (:func:`lampflow.chamfer.integral_images` reads the float16 directly;
IDT3 of bin i at a pixel integrates along bin i's rasterized line up to and including
that pixel, from where the line enters the ROI). Measured on 10 demo frames
(/tmp/h2/storage.py, ``lampflow.cache.write_zarr``): 16.6 MB per frame on disk with
float32 DT3 + IDT3 + smoothed DT3, 2.9 MB now (2.2 MB with ``store_smooth: float16``).
Readers that index the arrays directly (refinement: ``dt3_smooth``) get px as before;
``np.asarray(a, np.float32)`` of the float16 DT3 is exact. The selection's costs from the
float16 DT3 differ from float32 ones by ≤ 7e-6 ([0, 1] units) on the demo frames, with
the same chosen model, view, shift and depth for every blob. Refinement (D2CO) is
sensitive to any change of its tensor (±1e-5 px of noise moved non-converged poses by
up to 6 cm on the demo frames), which is why its smoothed DT3 stays exact float32 by
default (stored as the residual, read through :func:`roi_array`).
``store_dt3: windows`` (the default) stores no tensor: ``roi_{i}/dt_windows`` (G·) float32 — the
per-bin distance transforms of the ROI's edges over their windows (each bin's edge box grown by
``truncate_px``, :func:`lampflow.chamfer.edge_windows`; ~6 % of N·h·w on lab frames), each value
min(DT, ``truncate_px``), row-major, window after window — and ``roi_{i}/dt_windows_meta`` (G,5)
int32 (bin, x0, y0, x1, y1 of each window, ROI px). Readers get DT3 through :func:`roi_array` /
:func:`stored_dt3`, which run the truncation, orientation recursion and conversion on them
(:func:`lampflow.chamfer.dt3_from_windows`: the kernel the other layouts are computed with, so the
same bits: the float16 ``dt3`` of ``store_dt3: float16`` for the selection, the float32 smoothed
DT3 of ``store_smooth: float32`` for refinement); ``store_smooth`` does not apply. Why: the DT3
has ~17× the windows' elements, and decoding it costs about what the recursion costs to rebuild
it, while compressing it costs more than both. Measured: the store_dt3 comment in pipeline.yaml.
attrs ``roi_{i}``: ``box`` [x0,y0,x1,y1],
``origin`` [x0,y0], ``n_bins``, ``truncate_px``, ``penalty_px_per_bin``; root attrs:
``n_bins``, ``truncate_px``, ``penalty_px_per_bin``, ``dt_mask``, ``orientation`` (the convention,
in words), ``dropped`` ({hyp_id: reason}).
"""
from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import cv2
import numpy as np
import pandas as pd

from lampflow import chamfer
from lampflow.artifacts import ArrayTree, to_jsonable
from lampflow.templatedb import nearest_views, view_slice
from lampflow.transforms import POSE_COLUMNS, pose_from_tq

DEFAULT_PARAMS: dict[str, Any] = {
    "n_bins": 60,
    "truncate_px": 30.0,
    "penalty_px_per_bin": 0.5,
    "dt_mask": "precise",
    "min_segment_px": 0.0,
    "roi_margin_px": 12,  # px; the rule and its measurement: module docstring
    "view_neighbours": 4,
    "merge_rois": "auto",
    "parallel_rois": 2,
    "store_smooth": "residual",  # refinement's dt3_smooth rebuilt exactly by roi_array: module docstring
    "store_dt3": "windows",      # the per-bin DT windows, DT3 rebuilt by the readers: module docstring
}

ROI_COLUMNS = ["roi_id", "x0", "y0", "x1", "y1", "blob_ids", "hyp_ids", "n_segments",
               "edge_ms", "dist_ms", "rec_ms", "integ_ms", "smth_ms", "total_ms",
               "bytes_dt3", "bytes_idt3", "bytes_smooth"]

#: dtype of the stored DT3 and smoothed DT3 (px, truncated at ``truncate_px`` = 30: float16
#: keeps them to 2^-11 relative, ≤ 0.008 px at 16–30 px and ≤ 0.0005 px below 1 px, and a
#: reader's ``np.asarray(a, np.float32)`` gets px as before). Measured on the demo frames:
#: chosen models and poses unchanged (stages/selection.py, /tmp/h2 notes), 4× fewer bytes.
STORE_DTYPE = np.float16  # what chamfer.float16_tensors writes

#: values of ``store_smooth`` (module docstring)
STORE_SMOOTH = ("float32", "float16", "residual")
#: values of ``store_dt3`` (module docstring)
STORE_DT3 = ("float16", "windows")

ORIENTATION = ("index i = floor(theta*N/pi) of the edge DIRECTION angle theta in [0, pi), "
               "image frame (x right, y down); normals: theta = phi - pi/2")


def project_template(camera, T_C_O: np.ndarray, segments_O: np.ndarray) -> np.ndarray:
    """Project (S, 6) template segments (frame O, m) with ``T_C_O``: (S', 4) frame px.

    Segments with an end at or behind the camera plane (z ≤ 1 cm) are left out.
    """
    seg = np.asarray(segments_O, np.float64).reshape(-1, 6)
    if len(seg) == 0:
        return np.zeros((0, 4))
    pts = seg.reshape(-1, 3)
    z = pts @ T_C_O[2, :3] + T_C_O[2, 3]
    front = (z.reshape(-1, 2) > 0.01).all(axis=1)
    if not front.any():
        return np.zeros((0, 4))
    uv = camera.project(T_C_O, seg[front].reshape(-1, 3))
    return uv.reshape(-1, 4)


def kept_hypotheses(candidates: pd.DataFrame) -> pd.DataFrame:
    """The candidate rows that go on to the tensors (``kept`` and with a model)."""
    if candidates is None or len(candidates) == 0:
        return candidates.iloc[0:0] if candidates is not None else pd.DataFrame()
    m = candidates["kept"].to_numpy(bool) & (candidates["model_id"].astype(str).to_numpy() != "")
    return candidates[m]


def hypothesis_boxes(camera, candidates: pd.DataFrame, templates: ArrayTree,
                     view_neighbours: int) -> tuple[dict[int, tuple], dict[int, str]]:
    """Projected-template bounding box (x0, y0, x1, y1) px of each kept hypothesis.

    Returns ``(boxes {hyp_id: box (unclipped, floats)}, dropped {hyp_id: reason})``.
    """
    kept = kept_hypotheses(candidates)
    if len(kept) == 0:
        return {}, {}
    return _boxes(camera, kept["hyp_id"].to_numpy(np.int64), kept["model_id"].astype(str).to_numpy(),
                  kept[list(POSE_COLUMNS)].to_numpy(np.float64), templates, view_neighbours)


def _kept_columns(candidates: pd.DataFrame | None) -> tuple[np.ndarray, ...] | None:
    """hyp_id, blob_id, model_id (str) and pose columns (float64) of the kept hypotheses
    (:func:`kept_hypotheses`) as arrays, None if there are none."""
    if candidates is None or len(candidates) == 0:
        return None
    mid = candidates["model_id"].astype(str).to_numpy()
    m = candidates["kept"].to_numpy(bool) & (mid != "")
    if not m.any():
        return None
    return (candidates["hyp_id"].to_numpy(np.int64)[m], candidates["blob_id"].to_numpy(np.int64)[m], mid[m],
            candidates[list(POSE_COLUMNS)].to_numpy(np.float64)[m])


def _boxes(camera, hyps, mids, tq, templates: ArrayTree, view_neighbours: int):
    """:func:`hypothesis_boxes` of hypotheses given as arrays (hyp ids, model ids, pose rows).

    Plain arrays, not pandas rows: the DataFrame takes, itertuples/_asdict and a template-DB
    subtree per row cost more than the projections (cProfile of 30 lab s303 frames, with the
    profiler's overhead: plan_rois 14.8 → 9.8 ms per frame; same boxes)."""
    boxes, dropped = {}, {}
    models = set(templates.attrs.get("", {}).get("models", []))
    W, H = camera.width, camera.height
    db: dict[str, ArrayTree] = {}
    for k in range(len(hyps)):
        hyp, mid = int(hyps[k]), str(mids[k])
        if mid not in models:
            dropped[hyp] = "unknown_model"
            continue
        T = pose_from_tq(tq[k])  # pose_from_row of the same floats
        if mid not in db:
            db[mid] = templates.subtree(f"models/{mid}")
        db_model = db[mid]
        views, _ = nearest_views(db_model, T, k=view_neighbours)
        segs = [np.asarray(view_slice(db_model, int(v), "segments"), np.float64).reshape(-1, 6) for v in views]
        uv = project_template(camera, T, np.concatenate(segs) if segs else np.zeros((0, 6)))  # one call
        uv = uv[np.isfinite(uv).all(axis=1)].reshape(-1, 2)
        if len(uv) == 0:
            dropped[hyp] = "empty_template"
            continue
        x0, y0 = uv.min(axis=0)
        x1, y1 = uv.max(axis=0)
        if x1 < 0 or y1 < 0 or x0 >= W or y0 >= H:
            dropped[hyp] = "off_image"
            continue
        boxes[hyp] = (float(x0), float(y0), float(x1), float(y1))
    return boxes, dropped


#: ROI origins are multiples of this (px): OpenCV's LSD first resamples the image by
#: 0.8 = 4/5, so an origin on a multiple of 5 px puts the ROI's resampling grid on
#: the whole frame's — the segments found inside an ROI then do not depend on where
#: the ROI starts (measured on a rendered frame: away from the ROI border 100 % of the
#: ROI's segments equal the whole frame's with aligned origins, 0–57 % otherwise).
ROI_ALIGN_PX = 5


def _snap(v: int) -> int:
    return (int(v) // ROI_ALIGN_PX) * ROI_ALIGN_PX


def _area(b) -> int:
    return max(b[2] - b[0], 0) * max(b[3] - b[1], 0)


def _union(a, b):
    return (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))


def _overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def merge_boxes(rois: list[dict], mode: str = "auto") -> list[dict]:
    """Merge overlapping ROIs (dicts with ``box``, ``blob_ids``, ``hyp_ids``) per ``mode``.

    ``auto``: merge two overlapping ROIs when their bounding box has no more pixels
    than the two separately; ``always``: merge every overlapping pair; ``never``.
    Repeats until stable; output ordered by (y0, x0).
    """
    rois = [dict(r) for r in rois]
    if mode != "never":
        changed = True
        while changed:
            changed = False
            for i in range(len(rois)):
                for j in range(i + 1, len(rois)):
                    a, b = rois[i]["box"], rois[j]["box"]
                    if not _overlap(a, b):
                        continue
                    u = _union(a, b)
                    if mode == "always" or _area(u) <= _area(a) + _area(b):
                        rois[i] = {"box": u, "blob_ids": sorted(set(rois[i]["blob_ids"]) | set(rois[j]["blob_ids"])),
                                   "hyp_ids": sorted(set(rois[i]["hyp_ids"]) | set(rois[j]["hyp_ids"]))}
                        del rois[j]
                        changed = True
                        break
                if changed:
                    break
    return sorted(rois, key=lambda r: (r["box"][1], r["box"][0], r["box"][2], r["box"][3]))


def plan_rois(camera, candidates: pd.DataFrame, templates: ArrayTree, params: dict) -> tuple[list[dict], dict]:
    """ROIs of a frame: per blob the union of its hypotheses' boxes + margin, clipped, merged."""
    p = {**DEFAULT_PARAMS, **(params or {})}
    kept = _kept_columns(candidates)  # the columns used, as arrays (pandas row ops on the
    # whole table cost more than the projections)
    if kept is None:
        return [], {}
    hyps, blobs, mids, tq = kept
    boxes, dropped = _boxes(camera, hyps, mids, tq, templates, int(p["view_neighbours"]))
    margin = int(p["roi_margin_px"])
    W, H = camera.width, camera.height
    per_blob: dict[int, dict] = {}
    for hyp, blob in zip(hyps.tolist(), blobs.tolist()):
        if hyp not in boxes:
            continue
        x0, y0, x1, y1 = boxes[hyp]
        b = (int(np.floor(x0)) - margin, int(np.floor(y0)) - margin,
             int(np.ceil(x1)) + 1 + margin, int(np.ceil(y1)) + 1 + margin)
        b = (max(_snap(b[0]), 0), max(_snap(b[1]), 0), min(b[2], W), min(b[3], H))
        if blob in per_blob:
            r = per_blob[blob]
            r["box"] = _union(r["box"], b)
            r["hyp_ids"].append(hyp)
        else:
            per_blob[blob] = {"box": b, "blob_ids": [blob], "hyp_ids": [hyp]}
    rois = [r for r in per_blob.values() if _area(r["box"]) > 0]
    return merge_boxes(rois, str(p["merge_rois"])), dropped


def tensor_options(params: dict) -> dict:
    """Keyword arguments of :func:`lampflow.chamfer.build_tensors` from the stage params."""
    p = {**DEFAULT_PARAMS, **(params or {})}
    return {"n_bins": int(p["n_bins"]), "truncate_px": float(p["truncate_px"]),
            "penalty_px_per_bin": float(p["penalty_px_per_bin"]), "dt_mask": p["dt_mask"],
            "min_segment_px": float(p["min_segment_px"])}


def _stored_tensors(frame: np.ndarray, box, opts: dict, smooth_dtype: str = "float16") -> chamfer.DistanceTensors:
    """The arrays the stage stores: DT3 as float16, no IDT3, and per ``smooth_dtype`` (the
    ``store_smooth`` param) the smoothed DT3 as float32 / float16, or (``residual``) instead
    of it the int16 residual ``dt3_res`` that gives back the float32 DT3 exactly
    (:func:`lampflow.chamfer.stored_tensors`: the same bits as :func:`lampflow.chamfer.build_tensors`
    then casting, computed in one fused pass; its ``rec`` time includes the conversion).
    """
    return chamfer.stored_tensors(frame, box, **opts, store=smooth_dtype)


def build_roi_tensors(frame: np.ndarray, boxes: list[tuple], params: dict,
                      workers: int = 1, stored: bool = False) -> list[chamfer.DistanceTensors]:
    """:func:`lampflow.chamfer.build_tensors` of each box, in a thread pool of ``workers``.

    ``stored=True``: what the stage stores instead (:func:`_stored_tensors`: float16 DT3 and
    the smoothed DT3 or its residual, ``idt3`` None — :func:`roi_tensors` integrates the stored DT3).
    """
    opts = tensor_options(params)
    sd = str((params or {}).get("store_smooth", DEFAULT_PARAMS["store_smooth"]))
    if sd not in STORE_SMOOTH:
        raise ValueError(f"store_smooth must be one of {STORE_SMOOTH}, not {sd!r}")
    s3 = str((params or {}).get("store_dt3", DEFAULT_PARAMS["store_dt3"]))
    if s3 not in STORE_DT3:
        raise ValueError(f"store_dt3 must be one of {STORE_DT3}, not {s3!r}")
    if s3 == "windows":   # no tensor stored: the per-bin DT windows (module docstring)
        sd = "windows"
    one = ((lambda b: _stored_tensors(frame, b, opts, sd)) if stored
           else (lambda b: chamfer.build_tensors(frame, b, **opts)))
    if workers <= 1 or len(boxes) <= 1:
        return [one(b) for b in boxes]
    with ThreadPoolExecutor(max_workers=int(workers)) as pool:  # kernels release the GIL
        return list(pool.map(one, boxes))


def compute_tensors(frame: np.ndarray, camera, candidates: pd.DataFrame, templates: ArrayTree,
                    params: dict) -> dict[str, Any]:
    """Per-frame stage: ROIs of the kept candidates and their DT3_V / IDT3_V (paper §3.3).

    Parameters
    ----------
    frame : (H, W) uint8 greyscale frame.
    camera : :class:`lampflow.camera.Camera` of the frame.
    candidates : this frame's ``candidates`` table (docs/CONTRACTS.md §4).
    templates : the template DB (``templates.db``).
    params : ``n_bins``, ``truncate_px`` (px), ``penalty_px_per_bin`` (px per bin),
        ``dt_mask``, ``min_segment_px`` (px), ``roi_margin_px`` (px),
        ``view_neighbours`` (views), ``merge_rois`` (auto|never|always),
        ``parallel_rois`` (threads), ``store_smooth`` (residual|float32|float16: how refinement's
        smoothed DT3 is stored), ``store_dt3`` (windows|float16: the per-bin DT windows instead of
        any tensor, or the float16 DT3 and ``store_smooth``).

    Returns
    -------
    ``{"rois": DataFrame, "tensors": ArrayTree}`` as in the module docstring.
    """
    p = {**DEFAULT_PARAMS, **(params or {})}
    rois, dropped = plan_rois(camera, candidates, templates, p)
    # no more ROI threads than this task's thread budget: the engine caps OpenCV's pool to
    # cores // concurrent tasks (lampflow.engine.cap_task_threads), so with 2 workers on 2
    # cores each frame runs its ROIs serially instead of 4 threads contending for 2 cores
    workers = min(int(p["parallel_rois"]), max(1, cv2.getNumThreads()))
    results = build_roi_tensors(frame, [r["box"] for r in rois], p, workers, stored=True)
    tree = ArrayTree()
    tree.attrs[""] = to_jsonable({"n_bins": int(p["n_bins"]), "truncate_px": float(p["truncate_px"]),
                                  "penalty_px_per_bin": float(p["penalty_px_per_bin"]),
                                  "dt_mask": p["dt_mask"], "orientation": ORIENTATION,
                                  "dropped": {str(k): v for k, v in sorted(dropped.items())}})
    cols: dict[str, list] = {c: [] for c in ROI_COLUMNS}
    for i, (roi, T) in enumerate(zip(rois, results)):
        g = f"roi_{i}"
        if T.dt_windows is not None:      # store_dt3: windows — roi_array / stored_dt3 derive DT3
            tree[f"{g}/dt_windows"] = T.dt_windows
            tree[f"{g}/dt_windows_meta"] = T.dt_windows_meta
        else:
            tree[f"{g}/dt3"] = T.dt3        # float16 (STORE_DTYPE)
        if T.dt3_smooth is not None:
            tree[f"{g}/dt3_smooth"] = T.dt3_smooth
        if T.dt3_res is not None:         # store_smooth: residual — roi_array derives dt3_smooth
            tree[f"{g}/dt3_res"] = T.dt3_res
        tree[f"{g}/segments"] = np.asarray(T.segments, np.float32).reshape(-1, 4)
        tree.attrs[g] = to_jsonable({"box": list(T.box), "origin": list(T.origin), "n_bins": T.n_bins,
                                     "truncate_px": T.truncate_px,
                                     "penalty_px_per_bin": T.penalty_px_per_bin})
        x0, y0, x1, y1 = T.box
        tm = T.timings_ms
        nb = int(np.prod(T._shape())) * 4  # float32 in memory (Table 4)
        for c, v in (("roi_id", i), ("x0", x0), ("y0", y0), ("x1", x1), ("y1", y1),
                     ("blob_ids", json.dumps(roi["blob_ids"])), ("hyp_ids", json.dumps(roi["hyp_ids"])),
                     ("n_segments", int(len(T.segments))),
                     *((f"{k}_ms", float(tm[k])) for k in ("edge", "dist", "rec", "integ", "smth", "total")),
                     ("bytes_dt3", nb), ("bytes_idt3", nb), ("bytes_smooth", nb)):
            cols[c].append(v)
    # typed columns directly: the DataFrame of row dicts and its astype cost ~4 ms per frame
    # (cProfile of 30 lab frames), more than a small ROI's tensors
    df = pd.DataFrame({c: (pd.Series(v, dtype="str") if c in ("blob_ids", "hyp_ids")
                           else np.array(v, np.float64 if c.endswith("_ms") else np.int64))
                       for c, v in cols.items()})
    return {"rois": df, "tensors": tree}


def roi_tensors(tensors: ArrayTree, roi_id: int, smooth: bool = True, dt3: bool = True) -> chamfer.DistanceTensors:
    """Rebuild the :class:`lampflow.chamfer.DistanceTensors` of ``roi_{roi_id}`` from the artifact.

    Arrays come back float32 (stored float16, decoded exactly). IDT3 is integrated here
    from the stored DT3 (:func:`lampflow.chamfer.integral_images`, reading the float16
    directly) unless the artifact holds ``idt3`` (older artifacts did). ``smooth=False`` /
    ``dt3=False`` leave ``dt3_smooth`` / ``dt3`` None (the selection reads IDT3 only).
    """
    g = f"roi_{int(roi_id)}"
    a = tensors.attrs.get(g, {})
    stored = stored_dt3(tensors, roi_id)
    idt3 = (np.asarray(tensors[f"{g}/idt3"], np.float32) if f"{g}/idt3" in tensors
            else chamfer.integral_images(stored))
    return chamfer.DistanceTensors(
        dt3=np.ascontiguousarray(stored, dtype=np.float32) if dt3 else None, idt3=idt3,
        dt3_smooth=roi_array(tensors, f"{g}/dt3_smooth") if smooth else None,
        origin=tuple(int(v) for v in a["origin"]), truncate_px=float(a["truncate_px"]),
        penalty_px_per_bin=float(a["penalty_px_per_bin"]),
        segments=(np.asarray(tensors[f"{g}/segments"], np.float32).reshape(-1, 4)
                  if f"{g}/segments" in tensors else np.zeros((0, 4), np.float32)))


def roi_array(tensors: ArrayTree, name: str) -> np.ndarray | None:
    """Array ``name`` (``roi_{i}/dt3``, ``roi_{i}/dt3_smooth``, …) of a tensors artifact as
    float32, None if it has none. ``roi_{i}/dt3_smooth`` of an artifact stored with
    ``store_smooth: residual`` is rebuilt from ``dt3`` and ``dt3_res``
    (:func:`lampflow.chamfer.smooth_from_residual`: the same bits that ``store_smooth: float32``
    stores); a stored array comes back as stored, as float32 (``dt3``: its float16 values).
    The reader for refinement (stages/refinement.py ``_roi_tensor``). An artifact stored with
    ``store_dt3: windows`` gives ``roi_{i}/dt3_smooth`` (float32: the bits ``store_smooth:
    float32`` stores) and ``roi_{i}/dt3`` (its float16 values as float32) from its windows
    (:func:`lampflow.chamfer.dt3_from_windows`)."""
    if name in tensors:
        return np.asarray(tensors[name], np.float32)
    if name.endswith("/dt3_smooth"):
        base = name[:-len("_smooth")]
        if base in tensors and base + "_res" in tensors:
            return chamfer.smooth_from_residual(np.asarray(tensors[base]), np.asarray(tensors[base + "_res"]))
        if _has_windows(tensors, base[:-len("/dt3")]):
            return _from_windows(tensors, base[:-len("/dt3")], "smooth")
    if name.endswith("/dt3") and _has_windows(tensors, name[:-len("/dt3")]):
        return np.asarray(_from_windows(tensors, name[:-len("/dt3")], "float16"), np.float32)
    return None


def stored_dt3(tensors: ArrayTree, roi_id: int) -> np.ndarray:
    """DT3 of ``roi_{roi_id}`` as stored (float16; float32 in old artifacts): the stored
    ``dt3``, or the float16 DT3 rebuilt from the windows of ``store_dt3: windows`` (the same
    bits). The selection's reader (stages/selection.py ``roi_dt3``)."""
    g = f"roi_{int(roi_id)}"
    if f"{g}/dt3" in tensors or not _has_windows(tensors, g):
        return np.asarray(tensors[f"{g}/dt3"])
    return _from_windows(tensors, g, "float16")


def _has_windows(tensors: ArrayTree, g: str) -> bool:
    return f"{g}/dt_windows" in tensors and f"{g}/dt_windows_meta" in tensors


def _from_windows(tensors: ArrayTree, g: str, out: str) -> np.ndarray:
    """DT3 (``out="float16"``) or the float32 smoothed DT3 (``"smooth"``) of group ``g``, from
    its stored windows and attrs (shape: ``n_bins`` × the box)."""
    a = tensors.attrs.get(g, {})
    x0, y0, x1, y1 = (int(v) for v in a["box"])
    return chamfer.dt3_from_windows(np.asarray(tensors[f"{g}/dt_windows"]),
                                    np.asarray(tensors[f"{g}/dt_windows_meta"]),
                                    (int(a["n_bins"]), y1 - y0, x1 - x0), float(a["truncate_px"]),
                                    float(a["penalty_px_per_bin"]), out)


def has_roi_array(tensors: ArrayTree, name: str) -> bool:
    """Whether :func:`roi_array` gives ``name`` (stored, or derivable from the residual or the windows)."""
    if name in tensors:
        return True
    base = name[:-len("_smooth")] if name.endswith("/dt3_smooth") else None
    if base is not None and base in tensors and base + "_res" in tensors:
        return True
    g = (name[:-len("/dt3_smooth")] if name.endswith("/dt3_smooth")
         else name[:-len("/dt3")] if name.endswith("/dt3") else None)
    return g is not None and _has_windows(tensors, g)
