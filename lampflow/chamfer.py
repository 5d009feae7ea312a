"""Directional chamfer distance tensors (DT3_V, IDT3_V) and FDCM segment costs (paper §3.3).

This module holds the tensor algorithms of Fast Directional Chamfer Matching
(Liu et al., FDCM) as the paper uses them, computed over a region of interest
(ROI) of a frame or over the whole frame, plus the orientation-smoothed variant
that D2CO (refinement, paper §3.4) reads.

API (stable; other stages rely on it)
-------------------------------------
``build_tensors(image, box=None, *, n_bins=60, truncate_px=30.0,
penalty_px_per_bin=0.5, dt_mask="precise", smooth=True, min_segment_px=0.0)``
    → :class:`DistanceTensors` for ``image[y0:y1, x0:x1]`` (``box = (x0, y0, x1, y1)``,
    x1/y1 exclusive, frame pixels; ``None`` = whole frame).
:class:`DistanceTensors` fields
    ``dt3``        (N, h, w) float32 — DT3_V, px.
    ``idt3``       (N, h, w) float32 — IDT3_V, px·px (integral of ``dt3`` along each bin's direction);
                   None when built with ``integral=False``.
    ``dt3_smooth`` (N, h, w) float32 or None — ``dt3`` smoothed [0.25, 0.5, 0.25] along orientation.
    ``origin``     (x0, y0) int — frame pixel of tensor index ``[:, 0, 0]``. A frame pixel
                   (u, v) is tensor index ``[:, v - y0, u - x0]``. Every function below that
                   takes coordinates takes FRAME pixels and subtracts ``origin`` itself.
    ``segments``   (S, 4) float32 — LSD segments (x0, y0, x1, y1), frame pixels.
    ``timings_ms`` dict edge, dist, rec, integ, smth, total (the paper's Table 3 columns), wall ms;
    ``cpu_ms`` the same in CPU time of the computing thread (robust to other load).
    ``nbytes``     dict dt3, idt3, smooth (Table 4).
``segment_tensors(segs_px, box, ...)``: the same tensors of given segments (no LSD) — the
    selection's image → template term looks the frame's segments up in its template's.
``segment_costs(tensors, segs_px)``: (M, 4) frame-pixel segments → (M,) summed DT3 along
    each segment (px·px) and (M,) segment lengths (px); FDCM cost of a template =
    Σ costs / (Σ lengths · truncate_px) ∈ [0, 1] (:func:`template_cost`).
``shift_costs(tensors, segs_px, starts, shifts)``: FDCM costs of many templates (rows
    ``starts[t]:starts[t+1]``) at many image shifts in one numba call → (T, K) (the selection's search).
``segment_costs_direct(edge_segs_px, box, query_px)``: ``segment_costs(segment_tensors(...), query_px)``
    evaluated at the query segments' pixels only (exact Euclidean DT; the selection's backward term).
``float16_tensors(dt3, smooth_float32=False)``: float16 DT3 and (float16 or float32) smoothed DT3
    in one pass; ``integral_images`` also takes a float16 DT3.
``stored_tensors(image, box, ..., store="float32"|"float16"|"residual")``: the tensors stage's
    stored form, :func:`build_tensors` + the casts in one fused pass (same bits): float16 DT3 and
    the smoothed DT3 (float32 / float16), or ``dt3_res`` (int16: float32 bits of DT3 minus those
    of its float16); ``dt3_from_residual`` / ``smooth_from_residual`` give the float32 DT3 / the
    float32 smoothed DT3 back bit for bit; ``store="windows"`` keeps only the per-bin DT windows
    (``dt_windows``, ``dt_windows_meta``: ~6 % of N·h·w on lab frames), from which
    :func:`dt3_from_windows` runs the recursion and conversion again (the same kernel, so the
    same bits as the other layouts' arrays) — the tensors stage's default storage.
``sample_tensor(tensor, origin, u, v, theta)``: bilinear in (u, v), linear-cyclic in
    orientation (D2CO's residual lookup); off-tensor points get ``truncate_px``.
``direction_bin(theta, n_bins)`` / ``normal_to_direction(phi)``.

Orientation convention (ONE convention for the whole project)
-------------------------------------------------------------
Every tensor here is indexed by the **edge direction** angle θ ∈ [0, π) measured in
the image frame (x right, y down): θ = atan2(dy, dx) mod π of the segment/edge,
bin = floor(θ·N/π) (FDCM's convention). Bin i's centre is (i + 0.5)·π/N; IDT3
integrates bin i along the direction of its centre. D2CO indexes its tensor by the
*normal* angle mod π instead; since the normal is the direction turned by π/2, a
normal angle φ maps to θ = φ − π/2 (:func:`normal_to_direction`), i.e. the bin is
shifted by N/2 — callers holding normals convert, the tensors never change.

Orientation penalty
-------------------
``penalty_px_per_bin`` (d): DT3(x, i) = min_j [DT_j(x) + d·circ|i − j|], in pixels of
distance per orientation bin (FDCM: 0.5 with N = 60). D2CO states λ = 6 per radian,
i.e. λ·π/N px per bin (0.314 with N = 60); the paper's "λ = 100" has no unit.
The stage default is chosen by measurement (see stages/tensors.py).

Implementation notes: LSD is OpenCV's; the per-bin distance transform is
``cv2.distanceTransform`` (exact Euclidean with ``dt_mask="precise"``, the 5×5 mask
with ``5``), run only on the bounding box of each bin's edges grown by the truncation
radius — outside that box every pixel is farther than ``truncate_px`` from the bin's
edges, so the truncated result is exact and empty bins cost nothing. The orientation
recursion, directional integral images and smoothing have no library equivalent and
are written as numba loops (pure numpy needed ~1 s for the shear+cumsum alone at
800×600×60); they release the GIL so ROIs run in parallel threads.
Fixed costs per call matter for ROIs (a frame has ~6 of ~100×100 px): LSD keeps one
detector per thread, the windows are planned in one numba call (:func:`_window_plan`)
and the per-window DTs share one aligned scratch buffer. Measured against the module
without them on the 12 office frames of benchmarks/tensors.py and their ROIs (warm
memory, CPU ms, median of frames, min of 5): ROIs 20.6 → 18.9 ms per frame (Edge
5.7 → 4.0), whole frame 151 → 148 ms; same bits in every tensor.
The stored form (:func:`stored_tensors`) never builds the (N, h, w) float32 DT and DT3:
build_tensors fills, copies into, recurses over and then converts tensors larger than the
cache (4 passes over memory, and fresh pages to fault in for each). It keeps the window DTs
(7 % of the ROI's N·h·w on lab frames) in one buffer and runs truncation, recursion and the
conversion image row by image row on an (N, w) row in cache (:func:`_rows_kernel`; the
float16 rounding in a branch-free form that vectorizes, the exact one for values outside its
range). Lab s303, 30 frames, in-process A/B (/tmp/s6d/ab.py, load 21–29): the stage's
compute 33.1 → 26.6 ms per frame with the float32 layout unchanged (together with that
stage's array-based ROI planning; 23.2 with ``store="residual"``).
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import cv2
import numba
import numpy as np

__all__ = [
    "DistanceTensors", "build_tensors", "detect_segments", "direction_bin",
    "normal_to_direction", "draw_orientation_images", "distance_transforms",
    "edge_windows", "windowed_distance_transforms",
    "orientation_recursion", "integral_images", "smooth_orientation",
    "minor_offsets", "segment_costs", "template_cost", "sample_tensor", "segment_tensors",
    "shift_costs", "raster_segments", "segment_costs_direct", "float16_tensors",
    "stored_tensors", "dt3_from_residual", "smooth_from_residual", "dt3_from_windows",
]


# --------------------------------------------------------------------------- angles
def direction_bin(theta: np.ndarray | float, n_bins: int = 60) -> np.ndarray:
    """Orientation bin of an edge direction angle ``theta`` (rad, image frame), FDCM's floor(θ·N/π)."""
    t = np.mod(np.asarray(theta, float), np.pi)
    return np.minimum((t * n_bins / np.pi).astype(np.int64), n_bins - 1)


def normal_to_direction(phi: np.ndarray | float) -> np.ndarray:
    """Edge direction angle (rad, mod π) of an edge whose normal angle is ``phi`` (D2CO's index)."""
    return np.mod(np.asarray(phi, float) - np.pi / 2, np.pi)


def bin_centre(n_bins: int) -> np.ndarray:
    """(N,) direction angle of each bin's centre, rad."""
    return (np.arange(n_bins) + 0.5) * np.pi / n_bins


def minor_offsets(n_bins: int, h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rasterization of each bin's direction, as in Liu's FDCM (major-axis stepping).

    Returns ``x_major`` (N,) bool — True when |cos θ| ≥ |sin θ| (step along x),
    ``slope`` (N,) — minor/major ratio (dy/dx for x-major, dx/dy for y-major), and
    ``offsets`` (N, max(h, w)) int64 — ``round(slope · m)`` for major coordinate m.
    The pixels of bin i's line through (m0, n0) (major, minor) are
    ``(m, n0 + offsets[i, m] − offsets[i, m0])``.
    """
    x_major, slope, _ = _bin_geometry(n_bins)
    return x_major, slope, _offsets_table(slope, max(h, w))


# --------------------------------------------------------------------------- edges
_LSD = threading.local()


def detect_segments(image: np.ndarray, min_length_px: float = 0.0) -> np.ndarray:
    """LSD line segments of a greyscale uint8 image: (S, 4) float32 (x0, y0, x1, y1), px of ``image``.

    OpenCV's LSD (default scale 0.8) reports a step edge about −0.125 px off in x and y
    from where the pixel-centres-at-integers convention puts it (it maps the subsampled
    coordinates back with ``x / scale``; measured: −0.123 ± 0.02 px on slanted step
    edges, either polarity; 0.000 at scale 1). The offset is deliberately *not* added
    back: the segments are then rasterised onto the integer pixel grid for the distance
    transform, which moves each edge by up to ±0.5 px anyway, and the measured end
    result is better without it — tests/test_refinement.py's two rendered cases, 8
    perturbed starts each (2 cm / 1.5°): median pose error model_1 2.3 cm with the
    plain LSD against 4.0 cm with the offset added, model_4 0.68 against 1.13 cm with
    0 against 2 starts off by > 5 cm (demo survey, every third frame: 8.8 against
    9.2 cm within 5 m). A sub-pixel distance transform would make the correction
    count; it is not done.
    """
    lsd = getattr(_LSD, "detector", None)
    if lsd is None:  # one detector per thread (not thread-safe): a fresh one costs its
        # first detect ~40-90 us more on ROI crops; reused, it returns the same segments
        # (tests/test_chamfer.py)
        lsd = _LSD.detector = cv2.createLineSegmentDetector()
    lines = lsd.detect(np.ascontiguousarray(image))[0]
    if lines is None:
        return np.zeros((0, 4), np.float32)
    segs = np.asarray(lines, np.float32).reshape(-1, 4)
    if min_length_px > 0:
        segs = segs[np.hypot(segs[:, 2] - segs[:, 0], segs[:, 3] - segs[:, 1]) >= min_length_px]
    return segs


def draw_orientation_images(segs: np.ndarray, shape: tuple[int, int], n_bins: int) -> np.ndarray:
    """One binary image per direction bin: (N, h, w) uint8, 0 on edge pixels, 255 elsewhere.

    ``segs`` are (S, 4) px of the image (x0, y0, x1, y1). Zero-valued edges are what
    ``cv2.distanceTransform`` measures distance to.
    """
    h, w = shape
    imgs = np.full((n_bins, h, w), 255, np.uint8)
    if len(segs) == 0:
        return imgs
    bins = direction_bin(np.arctan2(segs[:, 3] - segs[:, 1], segs[:, 2] - segs[:, 0]), n_bins)
    shift = 4  # sub-pixel endpoints (cv2.line fixed point, 1/16 px)
    pts = np.round(np.asarray(segs, np.float64) * (1 << shift)).astype(np.int64)
    for (a, b, c, d), i in zip(pts, bins):
        cv2.line(imgs[i], (int(a), int(b)), (int(c), int(d)), 0, 1, cv2.LINE_8, shift)
    return imgs


def distance_transforms(edge_imgs: np.ndarray, truncate_px: float, mask="precise") -> np.ndarray:
    """Per-bin Euclidean distance to the nearest edge pixel, truncated: (N, h, w) float32, px.

    Reference form over full binary images (0 = edge), as in FDCM. :func:`build_tensors`
    uses the equivalent, faster :func:`windowed_distance_transforms`.
    """
    n, h, w = edge_imgs.shape
    out = np.empty((n, h, w), np.float32)
    msk = _dist_mask(mask)
    for i in range(n):
        d = _dist(edge_imgs[i], msk)
        np.minimum(d, np.float32(truncate_px), out=out[i])
    return out


def _aligned_empty(shape, align: int = 64) -> np.ndarray:
    """float32 array whose data starts on an ``align``-byte boundary.

    OpenCV's exact DT rounds differently (1 ulp) in its SIMD body and scalar head, and
    where the head ends depends on the output address: with an aligned destination
    the result depends on the input only (measured: repeated calls otherwise differ).
    """
    n = int(np.prod(shape))
    buf = np.empty(n + align // 4, np.float32)
    off = (-buf.ctypes.data % align) // 4
    return buf[off:off + n].reshape(shape)


def _dist(img: np.ndarray, msk: int) -> np.ndarray:
    return cv2.distanceTransform(img, cv2.DIST_L2, msk, dst=_aligned_empty(img.shape))


def _dist_mask(mask) -> int:
    return cv2.DIST_MASK_PRECISE if mask in ("precise", 0, "0") else int(mask)


def edge_windows(segs: np.ndarray, shape: tuple[int, int], n_bins: int, truncate_px: float):
    """Group each bin's segments into windows whose truncate-grown boxes are disjoint.

    A pixel outside every window of bin i is farther than ``truncate_px`` from all of
    bin i's edges, and a pixel inside a window is farther than ``truncate_px`` from
    the edges of the bin's other windows; so the truncated DT of each window drawn
    alone, with ``truncate_px`` elsewhere, equals the truncated DT of the whole image.
    Returns a list of ``(bin, (x0, y0, x1, y1), binary window uint8 0 = edge)``, by bin.
    Boxes, grouping and end points are one numba call (:func:`_window_plan`): the numpy
    and Python merge steps it replaces cost ~100 us per call, as much as LSD on a small ROI.
    """
    h, w = shape
    out = []
    if len(segs) == 0:
        return out
    segs = np.asarray(segs, np.float32).reshape(-1, 4)
    bins = direction_bin(np.arctan2(segs[:, 3] - segs[:, 1], segs[:, 2] - segs[:, 0]), n_bins)
    shift = 4  # sub-pixel endpoints (cv2.line fixed point, 1/16 px)
    pts = np.round(segs.astype(np.float64) * (1 << shift)).astype(np.int64)
    first, gbox, gbin, pts = _window_plan(segs, bins, pts, w, h, int(math.ceil(truncate_px)) + 2, shift)
    first, pts_l = first.tolist(), pts.tolist()
    for g, ((x0, y0, x1, y1), b) in enumerate(zip(gbox.tolist(), gbin.tolist())):
        win = np.full((y1 - y0, x1 - x0), 255, np.uint8)
        for a_, b_, c_, d_ in pts_l[first[g]:first[g + 1]]:
            cv2.line(win, (a_, b_), (c_, d_), 0, 1, cv2.LINE_8, shift)
        out.append((b, (x0, y0, x1, y1), win))
    return out


@numba.njit(cache=True, nogil=True)
def _window_plan(segs, bins, pts, w, h, r, shift):
    """The windows of :func:`edge_windows`.

    Each segment's box (end points' floor/ceil grown by ``r`` px, clipped to the w×h
    image; segments whose box is empty — beyond the truncation reach of the image — are
    left out). Per bin, boxes are added one at a time; a new box absorbs every window it
    overlaps (growing to their bounding box) until it overlaps none, so a bin's windows
    stay pairwise disjoint; each merge is forced (two overlapping boxes end in one
    window in any disjoint grouping), so this is the unique finest such grouping.
    Returns ``first`` (G+1,), ``box`` (G, 4) x0,y0,x1,y1, ``bin`` (G,) and ``pts`` (S', 4):
    window g holds rows ``first[g]:first[g+1]`` of ``pts``, the 1/2^shift px end points
    relative to the window's origin; windows by ascending bin.
    """
    S = segs.shape[0]
    box = np.empty((S, 4), np.int64)
    keep = np.empty(S, np.int64)
    ns = 0
    for k in range(S):
        x0 = max(int(math.floor(min(segs[k, 0], segs[k, 2]))) - r, 0)
        y0 = max(int(math.floor(min(segs[k, 1], segs[k, 3]))) - r, 0)
        x1 = min(int(math.ceil(max(segs[k, 0], segs[k, 2]))) + r + 1, w)
        y1 = min(int(math.ceil(max(segs[k, 1], segs[k, 3]))) + r + 1, h)
        box[k, 0], box[k, 1], box[k, 2], box[k, 3] = x0, y0, x1, y1
        if x0 < x1 and y0 < y1:
            keep[ns] = k
            ns += 1
    idx = keep[:ns][np.argsort(bins[keep[:ns]], kind="mergesort")]
    parent = np.arange(ns)
    gb = box[idx].copy()
    alive = np.zeros(ns, np.bool_)
    s = 0
    while s < ns:
        e = s
        while e < ns and bins[idx[e]] == bins[idx[s]]:
            e += 1
        for k in range(s, e):
            alive[k] = True
            changed = True
            while changed:
                changed = False
                for g in range(s, k):
                    if alive[g] and gb[g, 0] < gb[k, 2] and gb[k, 0] < gb[g, 2] \
                            and gb[g, 1] < gb[k, 3] and gb[k, 1] < gb[g, 3]:
                        gb[k, 0] = min(gb[k, 0], gb[g, 0])
                        gb[k, 1] = min(gb[k, 1], gb[g, 1])
                        gb[k, 2] = max(gb[k, 2], gb[g, 2])
                        gb[k, 3] = max(gb[k, 3], gb[g, 3])
                        alive[g] = False
                        parent[g] = k
                        changed = True
        s = e
    wid = np.full(ns, -1)
    n_w = 0
    for k in range(ns):
        if alive[k]:
            wid[k] = n_w
            n_w += 1
    count = np.zeros(n_w + 1, np.int64)
    group = np.empty(ns, np.int64)
    for k in range(ns):
        root = k
        while not alive[root]:
            root = parent[root]
        group[k] = wid[root]
        count[wid[root] + 1] += 1
    first = np.cumsum(count)
    out_box = np.empty((n_w, 4), np.int64)
    out_bin = np.empty(n_w, np.int64)
    for k in range(ns):
        if alive[k]:
            out_box[wid[k]] = gb[k]
            out_bin[wid[k]] = bins[idx[k]]
    out_pts = np.empty((ns, 4), np.int64)
    fill = first[:-1].copy()
    for k in range(ns):  # segments in their original order within a window (drawing order)
        g = group[k]
        j = fill[g]
        fill[g] += 1
        sx, sy = out_box[g, 0] << shift, out_box[g, 1] << shift
        q = idx[k]
        out_pts[j, 0], out_pts[j, 1] = pts[q, 0] - sx, pts[q, 1] - sy
        out_pts[j, 2], out_pts[j, 3] = pts[q, 2] - sx, pts[q, 3] - sy
    return first, out_box, out_bin, out_pts


def windowed_distance_transforms(windows, shape, n_bins: int, truncate_px: float,
                                 mask="precise") -> np.ndarray:
    """Truncated per-bin DT from :func:`edge_windows`: (N, h, w) float32, px."""
    h, w = shape
    t = np.float32(truncate_px)
    out = np.full((n_bins, h, w), t, np.float32)
    msk = _dist_mask(mask)
    if windows:  # one aligned scratch for all windows (each DT starts at its aligned base)
        buf = _aligned_empty((max(win.size for _, _, win in windows),))
    for b, (x0, y0, x1, y1), win in windows:
        d = cv2.distanceTransform(win, cv2.DIST_L2, msk, dst=buf[:win.size].reshape(win.shape))
        np.minimum(d, t, out=out[b, y0:y1, x0:x1])
    return out


# --------------------------------------------------------------------------- numba kernels
@numba.njit(cache=True, nogil=True)
def _recursion_kernel(dt, d):
    n, h, w = dt.shape
    steps = n + n // 2  # 1.5 cycles each way (FDCM)
    for y in range(h):
        for k in range(1, steps + 1):  # forward: i gets i-1
            i = k % n
            j = (k - 1) % n
            for x in range(w):
                dt[i, y, x] = min(dt[i, y, x], dt[j, y, x] + d)
        for k in range(steps, 0, -1):  # backward: i gets i+1
            i = (k - 1) % n
            j = k % n
            for x in range(w):
                dt[i, y, x] = min(dt[i, y, x], dt[j, y, x] + d)


@numba.njit(cache=True, nogil=True)
def _integral_kernel(dt3, x_major, offsets, out):
    # Loops keep x innermost (contiguous memory) for every bin: x-major lines step
    # one row per column at most, so rows are visited in the order that makes the
    # predecessor (x-1, y-dy) already final (ascending rows for dy >= 0, else descending).
    n, h, w = dt3.shape
    for i in range(n):
        if x_major[i]:
            ascending = offsets[i, w - 1] >= 0
            for r in range(h):
                y = r if ascending else h - 1 - r
                out[i, y, 0] = dt3[i, y, 0]
                for x in range(1, w):
                    yp = y - (offsets[i, x] - offsets[i, x - 1])
                    if 0 <= yp < h:
                        out[i, y, x] = dt3[i, y, x] + out[i, yp, x - 1]
                    else:
                        out[i, y, x] = dt3[i, y, x]
        else:
            for x in range(w):
                out[i, 0, x] = dt3[i, 0, x]
            for y in range(1, h):
                dx = offsets[i, y] - offsets[i, y - 1]
                for x in range(w):
                    xp = x - dx
                    if 0 <= xp < w:
                        out[i, y, x] = dt3[i, y, x] + out[i, y - 1, xp]
                    else:
                        out[i, y, x] = dt3[i, y, x]


@numba.njit(cache=True, nogil=True)
def _integral_f16_kernel(bits, table, x_major, offsets, out):
    # _integral_kernel reading float16 DT3 (its bits, decoded exactly by ``table``).
    # Loops keep x innermost (contiguous memory) for every bin: x-major lines step
    # one row per column at most, so rows are visited in the order that makes the
    # predecessor (x-1, y-dy) already final (ascending rows for dy >= 0, else descending).
    n, h, w = bits.shape
    for i in range(n):
        if x_major[i]:
            ascending = offsets[i, w - 1] >= 0
            for r in range(h):
                y = r if ascending else h - 1 - r
                out[i, y, 0] = table[bits[i, y, 0]]
                for x in range(1, w):
                    yp = y - (offsets[i, x] - offsets[i, x - 1])
                    if 0 <= yp < h:
                        out[i, y, x] = table[bits[i, y, x]] + out[i, yp, x - 1]
                    else:
                        out[i, y, x] = table[bits[i, y, x]]
        else:
            for x in range(w):
                out[i, 0, x] = table[bits[i, 0, x]]
            for y in range(1, h):
                dx = offsets[i, y] - offsets[i, y - 1]
                for x in range(w):
                    xp = x - dx
                    if 0 <= xp < w:
                        out[i, y, x] = table[bits[i, y, x]] + out[i, y - 1, xp]
                    else:
                        out[i, y, x] = table[bits[i, y, x]]


@numba.njit(cache=True, nogil=True)
def _smooth_kernel(dt3, out):
    n, m = dt3.shape  # (N, h*w)
    for i in range(n):
        a = (i - 1) % n
        b = (i + 1) % n
        for p in range(m):
            out[i, p] = np.float32(0.25) * (dt3[a, p] + dt3[b, p]) + np.float32(0.5) * dt3[i, p]


@numba.njit(cache=True, nogil=True)
def _offset(slope, m):
    return int(math.floor(slope * m + 0.5))


@numba.njit(cache=True, nogil=True)
def _segment_line(a0, a1, b0, b1, xm, s):
    """Rasterized line of one segment in bin geometry (x-major ``xm``, slope ``s``):
    (m0, m1, base, arc) — pixels (m, base + offset(s, m)) for m in (m0, m1] (major, minor)."""
    if xm:
        ma, na, mb, nb = a0, a1, b0, b1
    else:
        ma, na, mb, nb = a1, a0, b1, b0
    if mb < ma:  # walk in increasing major coordinate
        ma, na, mb, nb = mb, nb, ma, na
    m0 = int(math.floor(ma + 0.5))
    n0 = int(math.floor(na + 0.5))
    m1 = int(math.floor(mb + 0.5))
    return m0, m1, n0 - _offset(s, m0), math.sqrt(1.0 + s * s)


@numba.njit(cache=True, nogil=True)
def _one_segment_cost(idt3, a0, a1, b0, b1, i, xm, s, truncate):
    """(cost, length) of one segment (tensor px) of bin ``i`` from IDT3: two lookups."""
    n, h, w = idt3.shape
    if xm:
        size_m, size_n = w, h
    else:
        size_m, size_n = h, w
    m0, m1, base, arc = _segment_line(a0, a1, b0, b1, xm, s)
    npix = m1 - m0  # the rasterized line's pixels with major coordinate in (m0, m1]
    length = npix * arc
    if npix <= 0:
        return 0.0, length
    lo = max(m0 + 1, 0)  # minor(m) = base + offset(m), monotone in m
    hi = min(m1, size_m - 1)
    while lo <= hi and not (0 <= base + _offset(s, lo) < size_n):
        lo += 1
    while hi >= lo and not (0 <= base + _offset(s, hi) < size_n):
        hi -= 1
    if hi < lo:
        return npix * truncate * arc, length
    nh = base + _offset(s, hi)
    top = idt3[i, nh, hi] if xm else idt3[i, hi, nh]
    bot = 0.0
    if lo - 1 >= 0:
        nl = base + _offset(s, lo - 1)
        if 0 <= nl < size_n:  # else the line enters the tensor at lo: integral starts at 0
            bot = idt3[i, nl, lo - 1] if xm else idt3[i, lo - 1, nl]
    inside = hi - lo + 1
    return (top - bot + (npix - inside) * truncate) * arc, length


@numba.njit(cache=True, nogil=True)
def _segment_costs_kernel(idt3, segs, bins, x_major, slope, truncate, costs, lengths):
    for k in range(segs.shape[0]):
        i = bins[k]
        costs[k], lengths[k] = _one_segment_cost(idt3, segs[k, 0], segs[k, 1], segs[k, 2], segs[k, 3],
                                                 i, x_major[i], slope[i], truncate)


@numba.njit(cache=True, nogil=True)
def _shift_costs_kernel(idt3, ox, oy, segs, bins, trial, order, n_t, shifts, x_major, slope, truncate, out):
    # Every template (segment k belongs to template trial[k]) at every shift in one call.
    # Segments are visited in ``order`` (by bin, then row): one bin's IDT3 plane stays in
    # cache across all templates; the shift loop is innermost for the same reason
    # (measured 3x faster than template by template on a 60x180x180 ROI).
    # Coordinates are formed as (seg + shift) - origin, the order segment_costs uses.
    K = shifts.shape[0]
    cost = np.zeros((n_t, K))
    length = np.zeros((n_t, K))
    for kk in range(order.shape[0]):
        k = order[kk]
        t = trial[k]
        i = bins[k]
        xm, s = x_major[i], slope[i]
        for j in range(K):
            du, dv = shifts[j, 0], shifts[j, 1]
            c, l = _one_segment_cost(idt3, (segs[k, 0] + du) - ox, (segs[k, 1] + dv) - oy,
                                     (segs[k, 2] + du) - ox, (segs[k, 3] + dv) - oy,
                                     i, xm, s, truncate)
            cost[t, j] += c
            length[t, j] += l
    for t in range(n_t):
        for j in range(K):
            out[t, j] = cost[t, j] / (length[t, j] * truncate) if length[t, j] > 0 else np.nan


@numba.njit(cache=True, nogil=True, inline="always")
def _rounded_segment(segs, k, ox, oy, xm, h, w):
    """Segment ``k`` along its bin's major axis in tensor px (origin ``ox, oy``), ends ordered:
    its rounded first / last major coordinates and first minor one, and the major / minor
    axis sizes (the shift kernels' common start)."""
    if xm:
        ma, na, mb = segs[k, 0] - ox, segs[k, 1] - oy, segs[k, 2] - ox
        if mb < ma:
            ma, na, mb = mb, segs[k, 3] - oy, ma
        size_m, size_n = w, h
    else:
        ma, na, mb = segs[k, 1] - oy, segs[k, 0] - ox, segs[k, 3] - oy
        if mb < ma:
            ma, na, mb = mb, segs[k, 2] - ox, ma
        size_m, size_n = h, w
    return int(math.floor(ma + 0.5)), int(math.floor(na + 0.5)), int(math.floor(mb + 0.5)), size_m, size_n


@numba.njit(cache=True, nogil=True, inline="always")
def _in_tensor_run(offsets, i, s, m0, m1, n0, size_m, size_n):
    """The rasterized line of bin ``i`` through major ``m0`` / minor ``n0``: its minor base
    (minor = base + offsets[i, m]) and the run ``lo … hi`` of major coordinates in
    (m0, m1] whose pixels are inside the tensor (``hi < lo``: none)."""
    o0 = offsets[i, m0] if 0 <= m0 < size_m else _offset(s, m0)
    base = n0 - o0
    lo = max(m0 + 1, 0)
    hi = min(m1, size_m - 1)
    while lo <= hi and not (0 <= base + offsets[i, lo] < size_n):
        lo += 1
    while hi >= lo and not (0 <= base + offsets[i, hi] < size_n):
        hi -= 1
    return base, lo, hi


@numba.njit(cache=True, nogil=True)
def _shift_costs_int_kernel(idt3, ox, oy, segs, bins, trial, order, n_t, ishifts, x_major, slope,
                            offsets, truncate, out):
    # _shift_costs_kernel for whole-pixel shifts: the rounded end points of a shifted
    # segment are the unshifted ones plus the shift (floor(a + k + 0.5) = floor(a + 0.5) + k),
    # so each segment is rounded once and the minor offsets come from ``offsets``
    # (_offsets_table, covering every in-tensor major coordinate). Same values as the
    # general kernel (which rounds (seg + shift) - origin in float64).
    n, h, w = idt3.shape
    K = ishifts.shape[0]
    cost = np.zeros((n_t, K))
    length = np.zeros((n_t, K))
    for kk in range(order.shape[0]):
        k = order[kk]
        t = trial[k]
        i = bins[k]
        xm, s = x_major[i], slope[i]
        m0u, n0u, m1u, size_m, size_n = _rounded_segment(segs, k, ox, oy, xm, h, w)
        arc = math.sqrt(1.0 + s * s)
        npix = m1u - m0u
        for j in range(K):
            dm, dn = (ishifts[j, 0], ishifts[j, 1]) if xm else (ishifts[j, 1], ishifts[j, 0])
            length[t, j] += npix * arc
            if npix <= 0:
                continue
            base, lo, hi = _in_tensor_run(offsets, i, s, m0u + dm, m1u + dm, n0u + dn, size_m, size_n)
            if hi < lo:
                cost[t, j] += npix * truncate * arc
                continue
            nh = base + offsets[i, hi]
            top = idt3[i, nh, hi] if xm else idt3[i, hi, nh]
            bot = 0.0
            if lo - 1 >= 0:
                nl = base + offsets[i, lo - 1]
                if 0 <= nl < size_n:
                    bot = idt3[i, nl, lo - 1] if xm else idt3[i, lo - 1, nl]
            cost[t, j] += (top - bot + (npix - (hi - lo + 1)) * truncate) * arc
    for t in range(n_t):
        for j in range(K):
            out[t, j] = cost[t, j] / (length[t, j] * truncate) if length[t, j] > 0 else np.nan


@numba.njit(cache=True, nogil=True)
def _zero_pixels(imgs):
    n, h, w = imgs.shape
    cnt = 0
    for i in range(n):
        for y in range(h):
            for x in range(w):
                if imgs[i, y, x] == 0:
                    cnt += 1
    lb = np.empty(cnt, np.int64)
    ys = np.empty(cnt, np.int64)
    xs = np.empty(cnt, np.int64)
    c = 0
    for i in range(n):
        for y in range(h):
            for x in range(w):
                if imgs[i, y, x] == 0:
                    lb[c], ys[c], xs[c] = i, y, x
                    c += 1
    return lb, ys, xs


@numba.njit(cache=True, nogil=True)
def _direct_costs_kernel(ex, ey, estart, ebin, ebox, q, qbins, x_major, slope, w, h, n,
                         truncate, d, costs, lengths):
    # FDCM segment cost of query segments ``q`` (box px) in the DT3 of edge pixels
    # (ex, ey) grouped per edge segment (estart, bin ebin, pixel box ebox), computed
    # at the query pixels only: DT3(x, i) = min(truncate, min_e |x - e| + d·circ|i - bin(e)|)
    # (the truncated-then-recursed DT3 of build_tensors, for the exact Euclidean DT).
    # A segment whose box is farther than the best value so far is skipped (exact bound).
    n_e = ebin.shape[0]
    for k in range(q.shape[0]):
        i = qbins[k]
        xm, s = x_major[i], slope[i]
        size_m, size_n = (w, h) if xm else (h, w)
        m0, m1, base, arc = _segment_line(q[k, 0], q[k, 1], q[k, 2], q[k, 3], xm, s)
        npix = m1 - m0
        lengths[k] = npix * arc
        acc = 0.0
        for m in range(m0 + 1, m1 + 1):
            nn = base + _offset(s, m)
            if not (0 <= m < size_m and 0 <= nn < size_n):
                acc += truncate
                continue
            x, y = (m, nn) if xm else (nn, m)
            best = truncate
            for e in range(n_e):
                c = abs(i - ebin[e])
                pen = d * min(c, n - c)
                if pen >= best:
                    continue
                gx = max(ebox[e, 0] - x, 0, x - ebox[e, 2])
                gy = max(ebox[e, 1] - y, 0, y - ebox[e, 3])
                if pen + math.sqrt(gx * gx + gy * gy) >= best:
                    continue
                for p in range(estart[e], estart[e + 1]):
                    dx = x - ex[p]
                    dy = y - ey[p]
                    v = pen + math.sqrt(dx * dx + dy * dy)
                    if v < best:
                        best = v
            acc += best
        costs[k] = acc * arc if npix > 0 else 0.0


@numba.njit(cache=True, nogil=True)
def _offsets_table(slope, size):
    n = slope.shape[0]
    out = np.empty((n, size), np.int64)
    for i in range(n):
        for m in range(size):
            out[i, m] = _offset(slope[i], m)
    return out


@numba.njit(cache=True, nogil=True)
def _sample_kernel(t, u, v, c, truncate, out):
    n, h, w = t.shape
    for k in range(u.shape[0]):
        x = u[k]
        y = v[k]
        if not (0.0 <= x <= w - 1 and 0.0 <= y <= h - 1):
            out[k] = truncate
            continue
        x0 = min(int(math.floor(x)), w - 2) if w > 1 else 0
        y0 = min(int(math.floor(y)), h - 2) if h > 1 else 0
        fx = x - x0
        fy = y - y0
        x1 = min(x0 + 1, w - 1)
        y1 = min(y0 + 1, h - 1)
        ci = math.floor(c[k])
        fc = c[k] - ci
        acc = 0.0
        for dz in range(2):
            i = int(ci + dz) % n
            wz = fc if dz == 1 else 1.0 - fc
            val = ((1 - fx) * (1 - fy) * t[i, y0, x0] + fx * (1 - fy) * t[i, y0, x1]
                   + (1 - fx) * fy * t[i, y1, x0] + fx * fy * t[i, y1, x1])
            acc += wz * val
        out[k] = acc


@numba.njit(cache=True, nogil=True, inline="always")
def _f16_bits(x):
    # float32 bits x → float16 bits, round to nearest even: numpy's astype(float16)
    # (tests/test_chamfer.py compares every 97th float32; NaN payloads aside).
    sign = (x >> 16) & 0x8000
    a = x & 0x7FFFFFFF
    if 0x38800000 <= a < 0x477FF000:  # normal half: the common case
        return sign | ((a - 0x38000000 + 0xFFF + ((a >> 13) & 1)) >> 13)
    if a >= 0x7F800000:  # inf / nan
        return sign | (0x7E00 if a > 0x7F800000 else 0x7C00)
    if a >= 0x477FF000:  # rounds to >= 65520: inf
        return sign | 0x7C00
    if a < 0x33000000:  # rounds to zero
        return sign
    sh = 126 - (a >> 23)  # subnormal half, or rounds up to the smallest normal
    m = (a & 0x7FFFFF) | 0x800000
    q = m >> sh
    rem = m & ((1 << sh) - 1)
    half = 1 << (sh - 1)
    if rem > half or (rem == half and (q & 1) == 1):
        q += 1
    return sign | q


@numba.njit(cache=True, nogil=True)
def _smooth_f16_kernel(dt3_bits, row, row_bits, dt3_out, smooth_out):
    # One pass over DT3 (N, h*w) as float32 bits: float16 of DT3 and of its orientation
    # smoothing [0.25, 0.5, 0.25] (cyclic), what the tensors stage stores; the float32
    # smoothed tensor is never materialised (``row``/``row_bits``: one float32 scratch
    # row and its uint32 view — the same memory).
    n, m = dt3_bits.shape
    dt3 = dt3_bits.view(np.float32)
    for i in range(n):
        a = (i - 1) % n
        b = (i + 1) % n
        for p in range(m):
            row[p] = np.float32(0.25) * (dt3[a, p] + dt3[b, p]) + np.float32(0.5) * dt3[i, p]
        for p in range(m):
            smooth_out[i, p] = _f16_bits(row_bits[p])
            dt3_out[i, p] = _f16_bits(dt3_bits[i, p])


_F16_TABLE = np.arange(1 << 16, dtype=np.uint32).astype(np.uint16).view(np.float16).astype(np.float32)


@numba.njit(cache=True, nogil=True)
def _smooth_f32_kernel(dt3_bits, dt3_out, smooth_out):
    # _smooth_f16_kernel with the smoothed DT3 kept float32 (the _smooth_kernel values)
    n, m = dt3_bits.shape
    dt3 = dt3_bits.view(np.float32)
    for i in range(n):
        a = (i - 1) % n
        b = (i + 1) % n
        for p in range(m):
            smooth_out[i, p] = np.float32(0.25) * (dt3[a, p] + dt3[b, p]) + np.float32(0.5) * dt3[i, p]
            dt3_out[i, p] = _f16_bits(dt3_bits[i, p])


def float16_tensors(dt3: np.ndarray, smooth_float32: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``(dt3.astype(float16), smooth_orientation(dt3).astype(float16))`` in one pass (same bits).

    ``smooth_float32``: the smoothed tensor as :func:`smooth_orientation` gives it (float32).
    """
    dt3 = np.ascontiguousarray(dt3, np.float32)
    n = dt3.shape[0]
    d16 = np.empty(dt3.shape, np.uint16)
    if smooth_float32:
        s32 = np.empty(dt3.shape, np.float32)
        _smooth_f32_kernel(dt3.reshape(n, -1).view(np.uint32), d16.reshape(n, -1), s32.reshape(n, -1))
        return d16.view(np.float16), s32
    s16 = np.empty(dt3.shape, np.uint16)
    row = np.empty(dt3[0].size, np.float32)
    _smooth_f16_kernel(dt3.reshape(n, -1).view(np.uint32), row, row.view(np.uint32),
                       d16.reshape(n, -1), s16.reshape(n, -1))
    return d16.view(np.float16), s16.view(np.float16)


# --------------------------------------------------------------------------- tensor steps
def orientation_recursion(dt: np.ndarray, penalty_px_per_bin: float, inplace: bool = False) -> np.ndarray:
    """DT3(x, i) = min_j [DT_j(x) + d·circ|i − j|] (Liu's FDCM), on a float32 copy of ``dt``.

    Circular forward and backward passes of 1.5 cycles each (exact for the
    circular L1 penalty). ``penalty_px_per_bin`` = d, px per bin. Returns (N, h, w) float32.
    ``inplace``: overwrite ``dt`` (must be C-contiguous float32) instead of copying it
    (the copy of a whole-frame tensor, 110 MB, costs as much as the recursion itself).
    """
    if inplace:
        if dt.dtype != np.float32 or not dt.flags.c_contiguous:
            raise ValueError("inplace recursion needs a C-contiguous float32 array")
        out = dt
    else:
        out = np.array(dt, np.float32, copy=True, order="C")
    _recursion_kernel(out, np.float32(penalty_px_per_bin))
    return out


def integral_images(dt3: np.ndarray) -> np.ndarray:
    """IDT3: per bin, the cumulative sum of ``dt3`` along the bin's (centre) direction.

    Major-axis stepping with rounded minor offsets (:func:`minor_offsets`); the sum
    starts where the rasterized line enters the tensor. (N, h, w) float32, px².
    A float16 ``dt3`` (the tensors stage's stored form) gives the integral of its
    float32 values without a float32 copy.
    """
    n, h, w = dt3.shape
    x_major, _, offsets = minor_offsets(n, h, w)
    out = np.empty((n, h, w), np.float32)
    if dt3.dtype == np.float16:  # stored DT3: decoded on the fly, same sums as float32 input
        _integral_f16_kernel(np.ascontiguousarray(dt3).view(np.uint16), _F16_TABLE, x_major, offsets, out)
    else:
        _integral_kernel(np.ascontiguousarray(dt3, np.float32), x_major, offsets, out)
    return out


def smooth_orientation(dt3: np.ndarray) -> np.ndarray:
    """D2CO's optional tensor smoothing: kernel [0.25, 0.5, 0.25] along orientation (cyclic)."""
    n = dt3.shape[0]
    out = np.empty(dt3.shape, np.float32)
    _smooth_kernel(np.ascontiguousarray(dt3, np.float32).reshape(n, -1), out.reshape(n, -1))
    return out


@dataclass
class DistanceTensors:
    """DT3_V / IDT3_V of one ROI (or a whole frame); see the module docstring for the conventions."""

    dt3: np.ndarray | None  # None only from a reader that asked for IDT3 alone
    idt3: np.ndarray | None  # None when built with integral=False
    dt3_smooth: np.ndarray | None
    origin: tuple[int, int]
    truncate_px: float
    penalty_px_per_bin: float
    segments: np.ndarray
    timings_ms: dict = field(default_factory=dict)
    #: the same steps in CPU time of the computing thread, ms (= wall time on an idle machine)
    cpu_ms: dict = field(default_factory=dict)
    #: only from :func:`stored_tensors` with ``store="residual"``: (N, h, w) int16 (int32 if
    #: needed) float32 bits of DT3 minus those of its float16 ``dt3``
    dt3_res: np.ndarray | None = None
    #: only from :func:`stored_tensors` with ``store="windows"`` (then ``dt3`` is None): the
    #: per-bin DT windows, flat float32 (each window's min(DT, truncate_px), row-major, in window
    #: order), their (G, 5) int32 rows bin, x0, y0, x1, y1 (ROI px, x1/y1 exclusive), and the
    #: tensor's (N, h, w); :func:`dt3_from_windows` gives DT3 / the smoothed DT3 from them
    dt_windows: np.ndarray | None = None
    dt_windows_meta: np.ndarray | None = None
    windows_shape: tuple | None = None

    def _shape(self):
        if self.dt3 is None and self.idt3 is None and self.windows_shape is not None:
            return tuple(self.windows_shape)
        return (self.dt3 if self.dt3 is not None else self.idt3).shape

    @property
    def n_bins(self) -> int:
        return int(self._shape()[0])

    @property
    def box(self) -> tuple[int, int, int, int]:
        """(x0, y0, x1, y1) frame pixels covered, x1/y1 exclusive."""
        x0, y0 = self.origin
        _, h, w = self._shape()
        return (x0, y0, x0 + w, y0 + h)

    @property
    def nbytes(self) -> dict:
        b = int(np.prod(self._shape())) * 4  # float32 bytes of one tensor (Table 4), as computed
        return {"dt3": b, "idt3": b, "smooth": b if self.dt3_smooth is not None else 0}


def build_tensors(image: np.ndarray, box: tuple[int, int, int, int] | None = None, *,
                  n_bins: int = 60, truncate_px: float = 30.0, penalty_px_per_bin: float = 0.5,
                  dt_mask="precise", smooth: bool = True,
                  min_segment_px: float = 0.0, integral: bool = True) -> DistanceTensors:
    """Edges → per-bin DT → DT3_V → IDT3_V (→ smoothed DT3 for D2CO) over ``box`` of ``image``.

    Paper §3.3 steps (i)–(v), FDCM (Liu et al.). Parameters
    ----------
    image : (H, W) uint8 greyscale frame.
    box : (x0, y0, x1, y1) frame pixels, x1/y1 exclusive, clipped to the image; None = whole frame.
    n_bins : N orientation bins over [0, π).
    truncate_px : per-bin DT truncation, px (applied before the recursion).
    penalty_px_per_bin : orientation penalty d, px per bin.
    dt_mask : "precise" (exact Euclidean) or 3/5 (OpenCV chamfer masks; D2CO uses 5).
    smooth : also compute ``dt3_smooth``.
    min_segment_px : LSD segments shorter than this are ignored, px.
    integral : also compute ``idt3`` (False: ``idt3`` is None and ``timings_ms["integ"]`` 0 —
        for a caller that stores DT3 and lets its reader integrate, :func:`integral_images`).
    """
    H, W = image.shape[:2]
    if box is None:
        box = (0, 0, W, H)
    x0, y0 = max(int(box[0]), 0), max(int(box[1]), 0)
    x1, y1 = min(int(box[2]), W), min(int(box[3]), H)
    if x1 <= x0 or y1 <= y0:
        raise ValueError(f"empty box {box} for a {W}×{H} image")
    t, c = [time.perf_counter()], [time.thread_time()]

    def tick():
        t.append(time.perf_counter())
        c.append(time.thread_time())

    crop = np.ascontiguousarray(image[y0:y1, x0:x1])
    segs = detect_segments(crop, min_segment_px)
    windows = edge_windows(segs, crop.shape, n_bins, truncate_px)
    tick()
    dt = windowed_distance_transforms(windows, crop.shape, n_bins, truncate_px, dt_mask)
    tick()
    dt3 = orientation_recursion(dt, penalty_px_per_bin, inplace=True)  # dt is ours
    tick()
    idt3 = integral_images(dt3) if integral else None
    tick()
    dt3s = smooth_orientation(dt3) if smooth else None
    tick()
    names = ("edge", "dist", "rec", "integ", "smth")
    timings = {k: 1e3 * (b - a) for k, a, b in zip(names, t[:-1], t[1:])}
    timings["total"] = 1e3 * (t[-1] - t[0])
    cpu = {k: 1e3 * (b - a) for k, a, b in zip(names, c[:-1], c[1:])}
    cpu["total"] = 1e3 * (c[-1] - c[0])
    segs_frame = segs + np.array([x0, y0, x0, y0], np.float32)
    return DistanceTensors(dt3=dt3, idt3=idt3, dt3_smooth=dt3s, origin=(x0, y0),
                           truncate_px=float(truncate_px),
                           penalty_px_per_bin=float(penalty_px_per_bin),
                           segments=segs_frame, timings_ms=timings, cpu_ms=cpu)


# --------------------------------------------------------------------------- stored form, fused
#: ``store`` modes of :func:`stored_tensors` (kernel codes)
_STORE_MODES = {"float32": 0, "float16": 1, "residual": 2, "windows": -1}
#: :func:`_rows_kernel` modes of the readers of ``store="windows"`` (:func:`dt3_from_windows`)
_MODE_F16_ONLY, _MODE_SMOOTH_ONLY = 3, 4
_F16_TABLE_BITS = _F16_TABLE.view(np.uint32)


def _window_dts(windows, truncate_px: float, mask) -> tuple[np.ndarray, np.ndarray]:
    """The DT of every :func:`edge_windows` window into one flat float32 buffer.

    Each window's DT starts on a 64-byte boundary of the buffer — the aligned destination
    :func:`windowed_distance_transforms` gives OpenCV, so the values are the same bits.
    Returns ``(buf, meta)``: meta (G, 6) int64 rows bin, x0, y0, x1, y1, offset into buf.
    """
    meta = np.zeros((len(windows), 6), np.int64)
    off = 0
    for g, (b, (x0, y0, x1, y1), win) in enumerate(windows):
        meta[g] = (b, x0, y0, x1, y1, off)
        off += -(-win.size // 16) * 16  # next window on a 64-byte boundary
    buf = _aligned_empty((max(off, 16),))
    msk = _dist_mask(mask)
    for (b, _, win), m in zip(windows, meta):
        o = int(m[5])
        cv2.distanceTransform(win, cv2.DIST_L2, msk, dst=buf[o:o + win.size].reshape(win.shape))
    return buf, meta


@numba.njit(cache=True, nogil=True, inline="always")
def _f16_fast(u):
    # _f16_bits without branches, for the values DT3 takes (zero and normal halves; the
    # select form vectorizes, _f16_bits' branches do not): (float16 bits, float32 bits of that
    # float16, 1 if ``u`` is outside that range — the caller then uses _f16_bits)
    s = (u >> 16) & 0x8000
    a = u & 0x7FFFFFFF
    normal = a >= 0x38800000
    hb = (s | ((a - 0x38000000 + 0xFFF + ((a >> 13) & 1)) >> 13)) if normal else s
    back = ((s << 16) | (((hb & 0x7FFF) << 13) + 0x38000000)) if normal else (s << 16)
    other = (a >= 0x477FF000) | ((a >= 0x33000000) & (a < 0x38800000))
    return hb, back, other


@numba.njit(cache=True, nogil=True)
def _rows_kernel(buf, meta, h, t, d, mode, row, row_bits, srow, srow_bits, tbits, d16, aux32, aux16):
    # DT3 row by row, then its stored form (one pass over the tensor, the rows stay in cache):
    # per image row y, ``row`` (N, w) gets the truncated per-bin DT of the windows crossing y
    # (t elsewhere: windowed_distance_transforms' values), then the orientation recursion of
    # _recursion_kernel — the same operations on each pixel in the same order, so the same
    # bits — then d16 = float16 bits of DT3 and, by ``mode``: 0 aux32 = smoothed DT3
    # (_smooth_kernel's expression), 1 aux16 = its float16 bits, 2 aux16 = the residual
    # int16 (float32 bits of DT3 − float32 bits of its float16); the readers of the windows
    # layout: 3 d16 only, 4 aux32 only (the smoothed DT3 of mode 0, no d16: pass d16 empty).
    # Returns False when a residual does not fit int16 (the caller then recomputes it in int32).
    n, w = row.shape
    G = meta.shape[0]
    steps = n + n // 2  # 1.5 cycles each way (FDCM)
    fits = True
    for y in range(h):
        for i in range(n):
            for x in range(w):
                row[i, x] = t
        for g in range(G):
            y0, y1 = meta[g, 2], meta[g, 4]
            if y0 <= y < y1:
                b, x0, x1 = meta[g, 0], meta[g, 1], meta[g, 3]
                base = meta[g, 5] + (y - y0) * (x1 - x0) - x0
                for x in range(x0, x1):
                    v = buf[base + x]
                    row[b, x] = v if v < t else t
        for k in range(1, steps + 1):  # forward: i gets i-1
            i = k % n
            j = (k - 1) % n
            for x in range(w):
                a = row[i, x]
                c = row[j, x] + d
                row[i, x] = c if c < a else a
        for k in range(steps, 0, -1):  # backward: i gets i+1
            i = (k - 1) % n
            j = k % n
            for x in range(w):
                a = row[i, x]
                c = row[j, x] + d
                row[i, x] = c if c < a else a
        for i in range(n):
            a_ = (i - 1) % n
            b_ = (i + 1) % n
            other = False
            ub = row_bits[i]
            if mode == 2:  # (and the mode tests stay outside the pixel loops)
                dd = d16[i, y]  # 1-d rows: the pixel loops below vectorize (3-d stores did not: 3x slower)
                rr = aux16[i, y]
                for x in range(w):
                    hb, back, o = _f16_fast(ub[x])
                    r = np.int64(ub[x]) - np.int64(back)
                    dd[x] = hb
                    rr[x] = r
                    other |= o | (r < -32768) | (r > 32767)
            elif mode != 4:
                dd = d16[i, y]
                for x in range(w):
                    hb, back, o = _f16_fast(ub[x])
                    dd[x] = hb
                    other |= o
            if other:  # the exact conversion, element by element
                for x in range(w):
                    hb = _f16_bits(row_bits[i, x])
                    d16[i, y, x] = hb
                    if mode == 2:
                        r = np.int64(row_bits[i, x]) - np.int64(tbits[hb])
                        if r < -32768 or r > 32767:
                            fits = False
                            r = 0
                        aux16[i, y, x] = r
            if mode == 0 or mode == 4:
                ss = aux32[i, y]
                ra, rb, ri = row[a_], row[b_], row[i]
                for x in range(w):
                    ss[x] = np.float32(0.25) * (ra[x] + rb[x]) + np.float32(0.5) * ri[x]
            elif mode == 1:
                other = False
                ra, rb, ri = row[a_], row[b_], row[i]
                for x in range(w):
                    srow[x] = np.float32(0.25) * (ra[x] + rb[x]) + np.float32(0.5) * ri[x]
                ss16 = aux16[i, y]
                for x in range(w):
                    hb, back, o = _f16_fast(srow_bits[x])
                    ss16[x] = hb
                    other |= o
                if other:
                    for x in range(w):
                        aux16[i, y, x] = _f16_bits(srow_bits[x])
    return fits


@numba.njit(cache=True, nogil=True)
def _from_residual_kernel(d16, res, tbits, out_bits):
    # float32 bits of DT3 from its float16 bits and the residual (inverse of _rows_kernel's mode 2)
    for p in range(d16.shape[0]):
        out_bits[p] = np.uint32(np.int64(tbits[d16[p]]) + np.int64(res[p]))


def _stored_times(t, c):
    """stored_tensors' (timings_ms, cpu_ms) from its wall and thread-time ticks."""
    names = ("edge", "dist", "rec")
    timings = {k: 1e3 * (b - a) for k, a, b in zip(names, t[:-1], t[1:])}
    cpu = {k: 1e3 * (b - a) for k, a, b in zip(names, c[:-1], c[1:])}
    for dct, s in ((timings, t), (cpu, c)):
        dct.update(integ=0.0, smth=0.0, total=1e3 * (s[-1] - s[0]))
    return timings, cpu


def stored_tensors(image: np.ndarray, box: tuple[int, int, int, int] | None = None, *,
                   n_bins: int = 60, truncate_px: float = 30.0, penalty_px_per_bin: float = 0.5,
                   dt_mask="precise", min_segment_px: float = 0.0,
                   store: str = "float32") -> DistanceTensors:
    """The tensors stage's stored form of :func:`build_tensors`' tensors, computed in one pass.

    ``dt3`` is DT3 as float16 (``build_tensors(...).dt3.astype(float16)``, same bits) and, by
    ``store``: ``"float32"`` ``dt3_smooth`` = ``build_tensors(...).dt3_smooth`` (same bits);
    ``"float16"`` its float16; ``"residual"`` no ``dt3_smooth`` but ``dt3_res``, from which
    :func:`dt3_from_residual` gives back the float32 DT3 bit for bit (and
    :func:`smooth_from_residual` the float32 smoothed DT3). ``idt3`` is None. ``"windows"``: no
    tensor at all (``dt3`` None) but the per-bin DT windows (``dt_windows``, ``dt_windows_meta``,
    ``windows_shape``), from which :func:`dt3_from_windows` computes ``dt3`` or the float32
    ``dt3_smooth`` (same bits); ``rec`` is then the windows' packing only.

    Same steps as :func:`build_tensors`, but after the per-window DTs (:func:`_window_dts`)
    the truncation, orientation recursion and storage conversion run image row by image row
    in one numba kernel (:func:`_rows_kernel`) on an (N, w) row that stays in cache: the
    float32 (N, h, w) DT and DT3 are never materialised (build_tensors fills, copies into,
    recurses over and converts a tensor that does not fit the cache, 4 passes over memory).
    ``timings_ms`` / ``cpu_ms``: ``edge`` (LSD and windows), ``dist`` (the window DTs),
    ``rec`` (the fused kernel: recursion and conversion), ``integ`` = ``smth`` = 0, ``total``.
    """
    if store not in _STORE_MODES:
        raise ValueError(f"store must be one of {sorted(_STORE_MODES)}, not {store!r}")
    H, W = image.shape[:2]
    if box is None:
        box = (0, 0, W, H)
    x0, y0 = max(int(box[0]), 0), max(int(box[1]), 0)
    x1, y1 = min(int(box[2]), W), min(int(box[3]), H)
    if x1 <= x0 or y1 <= y0:
        raise ValueError(f"empty box {box} for a {W}×{H} image")
    t, c = [time.perf_counter()], [time.thread_time()]

    def tick():
        t.append(time.perf_counter())
        c.append(time.thread_time())

    crop = np.ascontiguousarray(image[y0:y1, x0:x1])
    h, w = crop.shape
    segs = detect_segments(crop, min_segment_px)
    windows = edge_windows(segs, crop.shape, n_bins, truncate_px)
    tick()
    buf, meta = _window_dts(windows, truncate_px, dt_mask)
    tick()
    mode = _STORE_MODES[store]
    if mode < 0:  # windows: packed for storage, the recursion is the readers' (dt3_from_windows)
        packed, wmeta = _pack_windows(buf, meta, float(truncate_px))
        tick()
        timings, cpu = _stored_times(t, c)
        return DistanceTensors(dt3=None, idt3=None, dt3_smooth=None, origin=(x0, y0),
                               truncate_px=float(truncate_px), penalty_px_per_bin=float(penalty_px_per_bin),
                               segments=segs + np.array([x0, y0, x0, y0], np.float32),
                               timings_ms=timings, cpu_ms=cpu, dt_windows=packed, dt_windows_meta=wmeta,
                               windows_shape=(int(n_bins), int(h), int(w)))
    row = np.empty((n_bins, w), np.float32)
    srow = np.empty(w, np.float32)
    d16 = np.empty((n_bins, h, w), np.uint16)
    aux32 = np.empty((n_bins, h, w) if mode == 0 else (0, 0, 0), np.float32)
    aux16 = np.empty((n_bins, h, w) if mode else (0, 0, 0), np.uint16 if mode == 1 else np.int16)
    fits = _rows_kernel(buf, meta, h, np.float32(truncate_px), np.float32(penalty_px_per_bin), mode,
                        row, row.view(np.uint32), srow, srow.view(np.uint32), _F16_TABLE_BITS,
                        d16, aux32, aux16)
    dt3 = d16.view(np.float16)
    res = None
    if mode == 2:
        res = aux16
        if not fits:  # a DT3 value whose float16 is far from it (float16 subnormals: a penalty
            # < 6e-5 px per bin): recompute, i.e. rebuild the float32 DT3 the slow way
            T = build_tensors(image, box, n_bins=n_bins, truncate_px=truncate_px,
                              penalty_px_per_bin=penalty_px_per_bin, dt_mask=dt_mask, smooth=False,
                              min_segment_px=min_segment_px, integral=False)
            res = (T.dt3.view(np.int32).astype(np.int64)
                   - _F16_TABLE_BITS[d16].astype(np.int64)).astype(np.int32)
    tick()
    timings, cpu = _stored_times(t, c)
    return DistanceTensors(dt3=dt3, idt3=None,
                           dt3_smooth=(aux32 if mode == 0 else aux16.view(np.float16) if mode == 1 else None),
                           origin=(x0, y0), truncate_px=float(truncate_px),
                           penalty_px_per_bin=float(penalty_px_per_bin),
                           segments=segs + np.array([x0, y0, x0, y0], np.float32),
                           timings_ms=timings, cpu_ms=cpu, dt3_res=res)


def _pack_windows(buf: np.ndarray, meta: np.ndarray, truncate_px: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_window_dts`' buffer without its alignment gaps, each value min(DT, truncate_px)
    (what :func:`_rows_kernel` takes from it: ``v if v < t else t``), and the (G, 5) int32 rows
    bin, x0, y0, x1, y1 of its windows."""
    sizes = (meta[:, 3] - meta[:, 1]) * (meta[:, 4] - meta[:, 2])
    if len(meta) == 0:
        return np.zeros(0, np.float32), np.zeros((0, 5), np.int32)
    idx = np.concatenate([np.arange(o, o + s) for o, s in zip(meta[:, 5].tolist(), sizes.tolist())])
    packed = np.minimum(buf[idx], np.float32(truncate_px))
    return packed, np.ascontiguousarray(meta[:, :5], np.int32)


def dt3_from_windows(windows: np.ndarray, meta: np.ndarray, shape, truncate_px: float,
                     penalty_px_per_bin: float, out: str = "float16") -> np.ndarray:
    """DT3 from :func:`stored_tensors` ``store="windows"``' per-bin DT windows, by the kernel
    that computes the other layouts (:func:`_rows_kernel`: truncation, orientation recursion,
    conversion; the same operations in the same order, so the same bits). ``out``:
    ``"float16"`` (N, h, w) float16 = ``stored_tensors(...).dt3`` (the selection's DT3);
    ``"smooth"`` (N, h, w) float32 = ``build_tensors(...).dt3_smooth`` (refinement's)."""
    n, h, w = (int(v) for v in shape)
    m = np.ascontiguousarray(meta, np.int64).reshape(-1, 5)
    buf = np.ascontiguousarray(windows, np.float32).reshape(-1)
    sizes = (m[:, 3] - m[:, 1]) * (m[:, 4] - m[:, 2])
    if ((m[:, 3] < m[:, 1]) | (m[:, 4] < m[:, 2]) | (m[:, 0] < 0) | (m[:, 0] >= n) | (m[:, 1] < 0)
            | (m[:, 2] < 0) | (m[:, 3] > w) | (m[:, 4] > h)).any() or int(sizes.sum()) != buf.size:
        # (the kernel does not check its indices: a window outside the tensor is refused here)
        raise ValueError(f"windows {buf.shape} / meta {m.shape} do not describe a {shape} tensor")
    kmeta = np.concatenate([m, (np.cumsum(sizes) - sizes)[:, None]], axis=1)
    row = np.empty((n, w), np.float32)
    srow = np.empty(w, np.float32)
    if out == "float16":
        mode, d16, aux32 = _MODE_F16_ONLY, np.empty((n, h, w), np.uint16), np.empty((0, 0, 0), np.float32)
    elif out == "smooth":
        mode, d16, aux32 = _MODE_SMOOTH_ONLY, np.empty((0, 0, 0), np.uint16), np.empty((n, h, w), np.float32)
    else:
        raise ValueError(f"out must be 'float16' or 'smooth', not {out!r}")
    if n and h and w:
        _rows_kernel(buf, kmeta, h, np.float32(truncate_px), np.float32(penalty_px_per_bin), mode, row,
                     row.view(np.uint32), srow, srow.view(np.uint32), _F16_TABLE_BITS, d16, aux32,
                     np.empty((0, 0, 0), np.int16))
    return d16.view(np.float16) if mode == _MODE_F16_ONLY else aux32


def dt3_from_residual(dt3_f16: np.ndarray, res: np.ndarray) -> np.ndarray:
    """The float32 DT3 of :func:`stored_tensors` ``store="residual"``: its float16 ``dt3`` and
    ``dt3_res`` → (N, h, w) float32, the same bits as :func:`build_tensors`' ``dt3``."""
    d = np.ascontiguousarray(dt3_f16, np.float16).view(np.uint16)
    r = np.ascontiguousarray(res)
    if r.shape != d.shape or r.dtype not in (np.int16, np.int32):
        raise ValueError(f"residual {r.dtype} {r.shape} for a DT3 of shape {d.shape}")
    out = np.empty(d.shape, np.uint32)
    _from_residual_kernel(d.reshape(-1), r.reshape(-1), _F16_TABLE_BITS, out.reshape(-1))
    return out.view(np.float32)


@numba.njit(cache=True, nogil=True)
def _smooth_residual_kernel(d16, res, tbits, sc_bits, sc, out):
    # smooth_orientation(dt3_from_residual(d16, res)) without the float32 DT3: each bin's plane
    # is rebuilt once into a rolling scratch (sc_bits / sc: the same (5, m) memory as uint32
    # and float32; slot j % 3 for plane j, slot 3 plane n-1, slot 4 plane 0 for the wrap-around),
    # then smoothed with _smooth_kernel's expression (the same bits).
    n, m = d16.shape
    for slot, j in ((3, n - 1), (4, 0), (0, 0), (1, min(1, n - 1))):
        for p in range(m):
            sc_bits[slot, p] = np.uint32(np.int64(tbits[d16[j, p]]) + np.int64(res[j, p]))
    for i in range(n):
        if 1 <= i and i + 1 < n:  # planes i-1 and i are in place
            s = (i + 1) % 3
            for p in range(m):
                sc_bits[s, p] = np.uint32(np.int64(tbits[d16[i + 1, p]]) + np.int64(res[i + 1, p]))
        sa = 3 if i == 0 else (i - 1) % 3
        sb = 4 if i == n - 1 else (i + 1) % 3
        si = i % 3
        ra, rb, ri, o = sc[sa], sc[sb], sc[si], out[i]
        for p in range(m):
            o[p] = np.float32(0.25) * (ra[p] + rb[p]) + np.float32(0.5) * ri[p]


def smooth_from_residual(dt3_f16: np.ndarray, res: np.ndarray) -> np.ndarray:
    """``smooth_orientation(dt3_from_residual(dt3_f16, res))``: the float32 smoothed DT3 that
    ``store="float32"`` stores (same bits), in one pass without the float32 DT3 (refinement's
    read; a 60×250×250 tensor: 4.5–5.3 ms CPU against 5.8–6.1 for the two steps)."""
    d = np.ascontiguousarray(dt3_f16, np.float16).view(np.uint16)
    r = np.ascontiguousarray(res)
    if r.shape != d.shape or r.dtype not in (np.int16, np.int32):
        raise ValueError(f"residual {r.dtype} {r.shape} for a DT3 of shape {d.shape}")
    n = d.shape[0]
    out = np.empty(d.shape, np.float32)
    if out.size == 0:
        return out
    sc = np.empty((5, out[0].size), np.float32)
    _smooth_residual_kernel(d.reshape(n, -1), r.reshape(n, -1), _F16_TABLE_BITS, sc.view(np.uint32), sc,
                            out.reshape(n, -1))
    return out


def segment_tensors(segs_px: np.ndarray, box: tuple[int, int, int, int], *, n_bins: int = 60,
                    truncate_px: float = 30.0, penalty_px_per_bin: float = 0.5,
                    dt_mask="precise") -> DistanceTensors:
    """DT3_V / IDT3_V of given segments (frame px) over ``box`` — :func:`build_tensors` without LSD.

    Used for the image → template direction of the selection (the template's edges
    are the "image", the frame's LSD segments are looked up in it). Segments partly
    or wholly outside ``box`` are drawn clipped; values within ``truncate_px`` of the
    box border may miss edges outside it, farther inside they are exact.
    No smoothing; ``timings_ms`` as in :func:`build_tensors`.
    """
    x0, y0, x1, y1 = (int(v) for v in box)
    if x1 <= x0 or y1 <= y0:
        raise ValueError(f"empty box {box}")
    shape = (y1 - y0, x1 - x0)
    segs = np.asarray(segs_px, np.float32).reshape(-1, 4) - np.float32([x0, y0, x0, y0])
    t = [time.perf_counter()]
    windows = edge_windows(segs, shape, n_bins, truncate_px)
    t.append(time.perf_counter())
    dt = windowed_distance_transforms(windows, shape, n_bins, truncate_px, dt_mask)
    t.append(time.perf_counter())
    dt3 = orientation_recursion(dt, penalty_px_per_bin, inplace=True)
    t.append(time.perf_counter())
    idt3 = integral_images(dt3)
    t.append(time.perf_counter())
    timings = {k: 1e3 * (b - a) for k, a, b in zip(("edge", "dist", "rec", "integ"), t[:-1], t[1:])}
    timings.update(smth=0.0, total=1e3 * (t[-1] - t[0]))
    return DistanceTensors(dt3=dt3, idt3=idt3, dt3_smooth=None, origin=(x0, y0),
                           truncate_px=float(truncate_px), penalty_px_per_bin=float(penalty_px_per_bin),
                           segments=segs + np.float32([x0, y0, x0, y0]), timings_ms=timings)


# --------------------------------------------------------------------------- lookups
def segment_costs(tensors: DistanceTensors | tuple, segs_px: np.ndarray,
                  bins: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """FDCM cost of line segments from IDT3_V: two lookups per segment, O(segments).

    Parameters
    ----------
    tensors : :class:`DistanceTensors`, or a tuple ``(idt3, origin, truncate_px)``.
    segs_px : (M, 4) segments (x0, y0, x1, y1) in FRAME pixels.
    bins : (M,) direction bins; default: the bin of each segment's direction.

    Returns
    -------
    costs : (M,) Σ DT3 along each segment's rasterized line, times the arc-length
        factor √(1 + slope²), px². The line is bin i's rasterized line through the
        rounded start point, over the major-axis range (m0, m1] of the segment;
        pixels off the tensor cost ``truncate_px`` each.
    lengths : (M,) the same pixel count times the arc-length factor, px.
    """
    if isinstance(tensors, DistanceTensors):
        idt3, origin, trunc = tensors.idt3, tensors.origin, tensors.truncate_px
    else:
        idt3, origin, trunc = tensors
    n = idt3.shape[0]
    segs = np.asarray(segs_px, np.float64).reshape(-1, 4) - np.array(
        [origin[0], origin[1], origin[0], origin[1]], np.float64)
    if bins is None:
        bins = direction_bin(np.arctan2(segs[:, 3] - segs[:, 1], segs[:, 2] - segs[:, 0]), n)
    x_major, slope, _ = _bin_geometry(n)
    costs = np.empty(len(segs))
    lengths = np.empty(len(segs))
    _segment_costs_kernel(idt3, segs, np.asarray(bins, np.int64), x_major, slope,
                          float(trunc), costs, lengths)
    return costs, lengths


def shift_costs(tensors: DistanceTensors | tuple, segs_px: np.ndarray, starts: np.ndarray,
                shifts: np.ndarray, bins: np.ndarray | None = None, integer_path: bool = True) -> np.ndarray:
    """FDCM template costs of many templates at many image shifts in one call.

    ``segs_px`` (M, 4) frame px holds the templates one after the other, template t
    being rows ``starts[t]:starts[t + 1]``; ``shifts`` (K, 2) px. Returns (T, K): for
    each template and shift Σ costs / (Σ lengths · truncate_px) of the shifted segments
    (:func:`segment_costs` + :func:`template_cost`; NaN for a template without length).
    ``bins``: (M,) direction bins (default: each segment's; a shift keeps directions).
    Whole-pixel shifts take a faster kernel that rounds each segment once
    (``integer_path=False`` forces the general one; both give the same costs up to float
    rounding of the segment sums).
    """
    if isinstance(tensors, DistanceTensors):
        idt3, origin, trunc = tensors.idt3, tensors.origin, tensors.truncate_px
    else:
        idt3, origin, trunc = tensors
    n = idt3.shape[0]
    segs = np.ascontiguousarray(segs_px, np.float64).reshape(-1, 4)
    if bins is None:
        bins = direction_bin(np.arctan2(segs[:, 3] - segs[:, 1], segs[:, 2] - segs[:, 0]), n)
    x_major, slope, _ = _bin_geometry(n)
    starts = np.asarray(starts, np.int64)
    n_t = len(starts) - 1
    trial = np.repeat(np.arange(n_t, dtype=np.int64), np.diff(starts))
    bins = np.asarray(bins, np.int64)
    order = np.lexsort((np.floor(np.minimum(segs[:, 1], segs[:, 3])), bins)).astype(np.int64)
    out = np.empty((n_t, len(shifts)))
    shifts = np.ascontiguousarray(shifts, np.float64).reshape(-1, 2)
    if integer_path and np.array_equal(shifts, np.round(shifts)) and float(origin[0]).is_integer() \
            and float(origin[1]).is_integer():
        _, h, w = idt3.shape
        _shift_costs_int_kernel(idt3, float(origin[0]), float(origin[1]), segs, bins, trial, order, n_t,
                                shifts.astype(np.int64), x_major, slope, _offsets_table(slope, max(h, w)),
                                float(trunc), out)
    else:
        _shift_costs_kernel(idt3, float(origin[0]), float(origin[1]), segs, bins, trial, order, n_t,
                            shifts, x_major, slope, float(trunc), out)
    return out


def raster_segments(segs: np.ndarray, shape: tuple[int, int], n_bins: int, tile_px: int = 16):
    """Edge pixels of each direction bin (px of an image of ``shape``), grouped in tiles.

    The segments are drawn as :func:`draw_orientation_images` / :func:`edge_windows` draw
    them (cv2.line, 1/16 px end points, clipped to the image; a bin's edge pixels are the
    union of its segments'), one image per bin that has segments, then the pixels are
    grouped per bin into ``tile_px`` square tiles. Returns ``(ex, ey, start, bin, pixel_box)``:
    the pixels of group g are ``start[g]:start[g+1]``, its bin ``bin[g]``, their bounding
    box ``pixel_box[g]`` (x0, y0, x1, y1 inclusive).
    """
    h, w = shape
    segs = np.asarray(segs, np.float32).reshape(-1, 4)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(1, np.int64),
             np.zeros(0, np.int64), np.zeros((0, 4), np.int64))
    if len(segs) == 0:
        return empty
    bins = direction_bin(np.arctan2(segs[:, 3] - segs[:, 1], segs[:, 2] - segs[:, 0]), n_bins)
    pts = np.round(segs.astype(np.float64) * 16).astype(np.int64)  # cv2.line fixed point, shift 4
    lo = np.maximum(np.floor(np.minimum(segs[:, :2], segs[:, 2:])).astype(np.int64) - 2, 0)
    hi = np.minimum(np.ceil(np.maximum(segs[:, :2], segs[:, 2:])).astype(np.int64) + 3, [w, h])
    order = np.argsort(bins, kind="stable")
    sb = bins[order]
    first = np.r_[0, np.nonzero(np.diff(sb))[0] + 1]
    wlo = np.minimum.reduceat(lo[order], first)  # per bin: its segments' box + 2 px, clipped
    whi = np.maximum.reduceat(hi[order], first)
    pts_l = (pts[order] - np.repeat(np.c_[wlo, wlo] * 16, np.diff(np.r_[first, len(order)]), axis=0)).tolist()
    xs, ys, bs = [], [], []
    for g, (f0, f1) in enumerate(zip(first.tolist(), np.r_[first[1:], len(order)].tolist())):
        # the bin's window: a segment is clipped by cv2.line only where it leaves the
        # image, as in the whole image
        x0, y0 = int(wlo[g, 0]), int(wlo[g, 1])
        x1, y1 = int(whi[g, 0]), int(whi[g, 1])
        if x1 <= x0 or y1 <= y0:
            continue
        win = np.full((1, y1 - y0, x1 - x0), 255, np.uint8)
        for a, b_, c, d in pts_l[f0:f1]:
            cv2.line(win[0], (a, b_), (c, d), 0, 1, cv2.LINE_8, 4)
        _, yy, xx = _zero_pixels(win)  # np.nonzero(win == 0), faster
        xs.append(xx + x0)
        ys.append(yy + y0)
        bs.append(np.full(len(xx), int(sb[f0]), np.int64))
    if not xs or sum(len(x) for x in xs) == 0:
        return empty
    ex, ey, lb = np.concatenate(xs), np.concatenate(ys), np.concatenate(bs)
    tx, ty = ex // tile_px, ey // tile_px
    key = (lb * ((h + tile_px - 1) // tile_px) + ty) * ((w + tile_px - 1) // tile_px) + tx
    order = np.argsort(key, kind="stable")
    key, ex, ey = key[order], ex[order], ey[order]
    first = np.r_[0, np.nonzero(np.diff(key))[0] + 1]
    start = np.r_[first, len(key)].astype(np.int64)
    pbox = np.stack([np.minimum.reduceat(ex, first), np.minimum.reduceat(ey, first),
                     np.maximum.reduceat(ex, first), np.maximum.reduceat(ey, first)], axis=1)
    return (ex.astype(np.int64), ey.astype(np.int64), start, lb[order][first].astype(np.int64),
            pbox.astype(np.int64))


def segment_costs_direct(edge_segs_px: np.ndarray, box: tuple[int, int, int, int], query_px: np.ndarray, *,
                         n_bins: int = 60, truncate_px: float = 30.0,
                         penalty_px_per_bin: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """``segment_costs(segment_tensors(edge_segs_px, box, dt_mask="precise"), query_px)`` without the tensors.

    The exact Euclidean DT3 is evaluated only at the query segments' rasterized pixels,
    from the edge pixels directly (:func:`raster_segments`): DT3(x, i) =
    min(truncate, min_e |x − e| + d·circ|i − bin(e)|) — what the truncated per-bin DT
    followed by the orientation recursion gives. Equal to the tensor route up to float
    rounding (float64 here, float32 there); for the few hundred query pixels of the
    selection's backward cost it is ~20× cheaper than building the template's tensors.
    """
    x0, y0, x1, y1 = (int(v) for v in box)
    if x1 <= x0 or y1 <= y0:
        raise ValueError(f"empty box {box}")
    w, h = x1 - x0, y1 - y0
    edge = np.asarray(edge_segs_px, np.float32).reshape(-1, 4) - np.float32([x0, y0, x0, y0])
    ex, ey, start, ebin, pbox = raster_segments(edge, (h, w), n_bins)
    q = np.asarray(query_px, np.float64).reshape(-1, 4) - np.array([x0, y0, x0, y0], np.float64)
    qbins = direction_bin(np.arctan2(q[:, 3] - q[:, 1], q[:, 2] - q[:, 0]), n_bins)
    x_major, slope, _ = _bin_geometry(n_bins)
    costs, lengths = np.empty(len(q)), np.empty(len(q))
    _direct_costs_kernel(ex, ey, start, ebin, pbox, q, np.asarray(qbins, np.int64), x_major, slope,
                         w, h, n_bins, float(truncate_px), float(penalty_px_per_bin), costs, lengths)
    return costs, lengths


_GEOMETRY: dict[int, tuple[np.ndarray, np.ndarray, None]] = {}


def _bin_geometry(n: int):
    # Immutable per-N constants (a pure cache, not state that changes results).
    g = _GEOMETRY.get(n)
    if g is None:
        th = bin_centre(n)
        c, s = np.cos(th), np.sin(th)
        x_major = np.abs(c) >= np.abs(s)
        slope = np.where(x_major, s / np.where(x_major, c, 1.0), c / np.where(x_major, 1.0, s))
        g = _GEOMETRY[n] = (x_major, slope, None)
    return g


def template_cost(costs: np.ndarray, lengths: np.ndarray, truncate_px: float) -> float:
    """FDCM template cost Σ costs / (Σ lengths · truncate_px) ∈ [0, 1] (1 = nothing matches)."""
    total = float(np.sum(lengths))
    if total <= 0:
        return 1.0
    return float(np.sum(costs)) / (total * truncate_px)


def sample_tensor(tensor: np.ndarray, origin: tuple[int, int], u: np.ndarray, v: np.ndarray,
                  theta: np.ndarray, truncate_px: float = 30.0) -> np.ndarray:
    """Value of a (N, h, w) tensor at frame pixels (u, v) and edge DIRECTION angle ``theta`` (rad).

    Bilinear in (u, v), linear and cyclic in orientation between bin centres
    (D2CO's residual). Points outside the tensor get ``truncate_px``. For a normal
    angle φ pass ``normal_to_direction(φ)``.
    """
    n = tensor.shape[0]
    u = np.asarray(u, np.float64).ravel() - origin[0]
    v = np.asarray(v, np.float64).ravel() - origin[1]
    c = np.mod(np.asarray(theta, np.float64).ravel(), np.pi) * n / np.pi - 0.5
    out = np.empty(len(u))
    _sample_kernel(np.ascontiguousarray(tensor, np.float32), u, v, c, float(truncate_px), out)
    return out


# ------------------------------------------------- lookups without IDT3 (selection, s6f)
@numba.njit(cache=True, nogil=True)
def _shift_costs_dt3_kernel(bits, table, ox, oy, segs, bins, trial, order, n_t, ishifts, x_major, slope,
                            offsets, truncate, out):
    # _shift_costs_int_kernel reading the float16 DT3 (bits, decoded by ``table``) instead of
    # IDT3: each lookup IDT3[p] is formed as integral_images forms it — the float32 running
    # sum along the bin's line from where the line enters the tensor up to p, in the same
    # order — so the costs are the same bits as integrating the whole tensor first. Each line
    # met is summed once (≤ max(h, w) pixels) and kept for the other segments on it, instead of
    # integrating all N·h·w: cheaper when few templates × shifts are costed in a ROI (the
    # selection without translation search).
    n, h, w = bits.shape
    K = ishifts.shape[0]
    cost = np.zeros((n_t, K))
    length = np.zeros((n_t, K))
    # lines met so far: line_row[bin, base + pad] → row of ``pool`` holding the running sums
    # (templates of one hypothesis share most lines: its views' edges, its two rotations)
    big = max(h, w)
    pad = big + 1
    line_row = np.full((n, h + w + 2 * pad), -1, np.int64)
    pool = np.empty((order.shape[0] * K, big), np.float32)
    line_entry = np.empty(order.shape[0] * K, np.int64)
    line_end = np.empty(order.shape[0] * K, np.int64)
    n_rows = 0
    for kk in range(order.shape[0]):
        k = order[kk]
        t = trial[k]
        i = bins[k]
        xm, s = x_major[i], slope[i]
        m0u, n0u, m1u, size_m, size_n = _rounded_segment(segs, k, ox, oy, xm, h, w)
        arc = math.sqrt(1.0 + s * s)
        npix = m1u - m0u
        for j in range(K):
            dm, dn = (ishifts[j, 0], ishifts[j, 1]) if xm else (ishifts[j, 1], ishifts[j, 0])
            length[t, j] += npix * arc
            if npix <= 0:
                continue
            base, lo, hi = _in_tensor_run(offsets, i, s, m0u + dm, m1u + dm, n0u + dn, size_m, size_n)
            if hi < lo:
                cost[t, j] += npix * truncate * arc
                continue
            r = line_row[i, base + pad]
            if r < 0:  # first lookup on this line: where it enters the tensor (binary search:
                # the in-tensor pixels of a line are one run of m, and lo - 1 … lo are in it)
                r = line_row[i, base + pad] = n_rows
                n_rows += 1
                entry = lo
                if lo - 1 >= 0 and 0 <= base + offsets[i, lo - 1] < size_n:
                    a_, b_ = 0, lo - 1
                    while a_ < b_:
                        mid = (a_ + b_) // 2
                        if 0 <= base + offsets[i, mid] < size_n:
                            b_ = mid
                        else:
                            a_ = mid + 1
                    entry = a_
                line_entry[r] = entry
                line_end[r] = entry - 1
            if line_end[r] < hi:  # running sums filled only as far as a lookup needs them
                m = line_end[r]
                acc = pool[r, m] if m >= line_entry[r] else np.float32(0.0)
                while m < hi:
                    m += 1
                    nn = base + offsets[i, m]
                    acc = table[bits[i, nn, m] if xm else bits[i, m, nn]] + acc
                    pool[r, m] = acc
                line_end[r] = hi
            top = pool[r, hi]
            bot = 0.0
            if lo - 1 >= line_entry[r]:
                bot = pool[r, lo - 1]
            cost[t, j] += (top - bot + (npix - (hi - lo + 1)) * truncate) * arc
    for t in range(n_t):
        for j in range(K):
            out[t, j] = cost[t, j] / (length[t, j] * truncate) if length[t, j] > 0 else np.nan


def shift_costs_dt3(tensors: DistanceTensors, segs_px: np.ndarray, starts: np.ndarray,
                    shifts: np.ndarray, bins: np.ndarray | None = None) -> np.ndarray:
    """:func:`shift_costs` of a :class:`DistanceTensors` holding the stored float16 ``dt3`` and no IDT3.

    Same (T, K) result, the same bits as ``shift_costs`` on ``integral_images(dt3)``, but the
    integral is formed along each looked-up line only (:func:`_shift_costs_dt3_kernel`):
    O(templates · shifts · segments · ROI side) instead of O(N · h · w) for the whole IDT3.
    Whole-pixel shifts and an integer origin only; otherwise (or a float32 ``dt3``) the IDT3
    is integrated and :func:`shift_costs` answers.
    """
    dt3, origin, trunc = tensors.dt3, tensors.origin, tensors.truncate_px
    segs = np.ascontiguousarray(segs_px, np.float64).reshape(-1, 4)
    shifts = np.ascontiguousarray(shifts, np.float64).reshape(-1, 2)
    if dt3.dtype != np.float16 or not np.array_equal(shifts, np.round(shifts)) \
            or not (float(origin[0]).is_integer() and float(origin[1]).is_integer()):
        return shift_costs((integral_images(dt3), origin, trunc), segs, starts, shifts, bins)
    n, h, w = dt3.shape
    if bins is None:
        bins = direction_bin(np.arctan2(segs[:, 3] - segs[:, 1], segs[:, 2] - segs[:, 0]), n)
    x_major, slope, _ = _bin_geometry(n)
    starts = np.asarray(starts, np.int64)
    n_t = len(starts) - 1
    trial = np.repeat(np.arange(n_t, dtype=np.int64), np.diff(starts))
    bins = np.asarray(bins, np.int64)
    order = np.lexsort((np.floor(np.minimum(segs[:, 1], segs[:, 3])), bins)).astype(np.int64)
    out = np.empty((n_t, len(shifts)))
    _shift_costs_dt3_kernel(np.ascontiguousarray(dt3).view(np.uint16), _F16_TABLE, float(origin[0]),
                            float(origin[1]), segs, bins, trial, order, n_t, shifts.astype(np.int64),
                            x_major, slope, _offsets_table(slope, max(h, w)), float(trunc), out)
    return out


@numba.njit(cache=True, nogil=True)
def _line8_shift4(win, ax_, ay_, bx_, by_):
    # cv2.line(win, (ax_, ay_), (bx_, by_), 0, 1, cv2.LINE_8, shift=4) on a uint8 image, written
    # out so that the raster of many short segments runs in one numba call (cv2.line per
    # segment plus its Python loop was ~40 % of the selection's backward cost). The installed
    # OpenCV (5.1) draws such a line as the integer line between the rounded end points
    # ((p + 8) >> 4; checked on 100 k random segments): clipLine to the image, then
    # LineIterator's 8-connected Bresenham walked left to right. tests/test_selection.py
    # compares this with cv2.line on random and clipped segments.
    h, w = win.shape
    if w <= 0 or h <= 0:
        return
    x1, y1, x2, y2 = (ax_ + 8) >> 4, (ay_ + 8) >> 4, (bx_ + 8) >> 4, (by_ + 8) >> 4
    if not (0 <= x1 < w and 0 <= x2 < w and 0 <= y1 < h and 0 <= y2 < h):
        right, bottom = w - 1, h - 1  # clipLine
        c1 = int(x1 < 0) + int(x1 > right) * 2 + int(y1 < 0) * 4 + int(y1 > bottom) * 8
        c2 = int(x2 < 0) + int(x2 > right) * 2 + int(y2 < 0) * 4 + int(y2 > bottom) * 8
        if (c1 & c2) == 0 and (c1 | c2) != 0:
            if c1 & 12:
                a = 0 if c1 < 8 else bottom
                x1 += int(float(a - y1) * (x2 - x1) / (y2 - y1))
                y1 = a
                c1 = int(x1 < 0) + int(x1 > right) * 2
            if c2 & 12:
                a = 0 if c2 < 8 else bottom
                x2 += int(float(a - y2) * (x2 - x1) / (y2 - y1))
                y2 = a
                c2 = int(x2 < 0) + int(x2 > right) * 2
            if (c1 & c2) == 0 and (c1 | c2) != 0:
                if c1:
                    a = 0 if c1 == 1 else right
                    y1 += int(float(a - x1) * (y2 - y1) / (x2 - x1))
                    x1 = a
                    c1 = 0
                if c2:
                    a = 0 if c2 == 1 else right
                    y2 += int(float(a - x2) * (y2 - y1) / (x2 - x1))
                    x2 = a
                    c2 = 0
        if (c1 | c2) != 0:
            return
    if x2 < x1:  # left to right
        x1, y1, x2, y2 = x2, y2, x1, y1
    dx, dy = x2 - x1, y2 - y1
    sy = -1 if dy < 0 else 1
    dy = abs(dy)
    x, y = x1, y1
    if dy > dx:  # y major
        err = dy - 2 * dx
        for _ in range(dy + 1):
            win[y, x] = 0
            if err < 0:
                err += 2 * dy
                x += 1
            err -= 2 * dx
            y += sy
    else:
        err = dx - 2 * dy
        for _ in range(dx + 1):
            win[y, x] = 0
            if err < 0:
                err += 2 * dx
                y += sy
            err -= 2 * dy
            x += 1


@numba.njit(cache=True, nogil=True)
def _raster_bins_kernel(pts, first, wlo, whi, sb):
    # raster_segments' per-bin loop: each bin's window, its segments drawn (_line8_shift4),
    # then its zero pixels in row-major order (= _zero_pixels), windows one after the other.
    n_g = first.shape[0] - 1
    total = 0
    for g in range(n_g):
        total += max(whi[g, 0] - wlo[g, 0], 0) * max(whi[g, 1] - wlo[g, 1], 0)
    ex = np.empty(total, np.int64)
    ey = np.empty(total, np.int64)
    lb = np.empty(total, np.int64)
    c = 0
    for g in range(n_g):
        x0, y0, x1, y1 = wlo[g, 0], wlo[g, 1], whi[g, 0], whi[g, 1]
        if x1 <= x0 or y1 <= y0:
            continue
        win = np.full((y1 - y0, x1 - x0), 255, np.uint8)
        for k in range(first[g], first[g + 1]):
            _line8_shift4(win, pts[k, 0] - 16 * x0, pts[k, 1] - 16 * y0, pts[k, 2] - 16 * x0,
                          pts[k, 3] - 16 * y0)
        for y in range(y1 - y0):
            for x in range(x1 - x0):
                if win[y, x] == 0:
                    ex[c], ey[c], lb[c] = x + x0, y + y0, sb[first[g]]
                    c += 1
    return ex[:c], ey[:c], lb[:c]


def raster_segments_fast(segs: np.ndarray, shape: tuple[int, int], n_bins: int, tile_px: int = 16):
    """:func:`raster_segments` with the drawing in one numba call: the same arrays.

    cv2.line's fixed-point raster is reproduced by :func:`_line8_shift4`; everything else is
    :func:`raster_segments`' code (windows per bin, row-major pixel order, tiles).
    """
    h, w = shape
    segs = np.asarray(segs, np.float32).reshape(-1, 4)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(1, np.int64),
             np.zeros(0, np.int64), np.zeros((0, 4), np.int64))
    if len(segs) == 0:
        return empty
    bins = direction_bin(np.arctan2(segs[:, 3] - segs[:, 1], segs[:, 2] - segs[:, 0]), n_bins)
    pts = np.round(segs.astype(np.float64) * 16).astype(np.int64)  # cv2.line fixed point, shift 4
    if np.abs(pts).max() >= 2 ** 31:  # cv2.line takes int32 points: leave it to the original
        return raster_segments(segs, shape, n_bins, tile_px)
    lo = np.maximum(np.floor(np.minimum(segs[:, :2], segs[:, 2:])).astype(np.int64) - 2, 0)
    hi = np.minimum(np.ceil(np.maximum(segs[:, :2], segs[:, 2:])).astype(np.int64) + 3, [w, h])
    order = np.argsort(bins, kind="stable")
    sb = bins[order].astype(np.int64)
    first = np.r_[0, np.nonzero(np.diff(sb))[0] + 1]
    wlo = np.minimum.reduceat(lo[order], first)
    whi = np.maximum.reduceat(hi[order], first)
    ex, ey, lb = _raster_bins_kernel(np.ascontiguousarray(pts[order]), np.r_[first, len(order)].astype(np.int64),
                                     np.ascontiguousarray(wlo, np.int64), np.ascontiguousarray(whi, np.int64), sb)
    if len(ex) == 0:
        return empty
    tx, ty = ex // tile_px, ey // tile_px
    key = (lb * ((h + tile_px - 1) // tile_px) + ty) * ((w + tile_px - 1) // tile_px) + tx
    order = np.argsort(key, kind="stable")
    key, ex, ey = key[order], ex[order], ey[order]
    first = np.r_[0, np.nonzero(np.diff(key))[0] + 1]
    start = np.r_[first, len(key)].astype(np.int64)
    pbox = np.stack([np.minimum.reduceat(ex, first), np.minimum.reduceat(ey, first),
                     np.maximum.reduceat(ex, first), np.maximum.reduceat(ey, first)], axis=1)
    return (ex.astype(np.int64), ey.astype(np.int64), start, lb[order][first].astype(np.int64),
            pbox.astype(np.int64))


@numba.njit(cache=True, nogil=True)
def _direct_costs_bins_kernel(ex, ey, estart, ebin, ebox, bin_start, q, qbins, x_major, slope, w, h, n,
                              truncate, d, costs, lengths):
    # _direct_costs_kernel visiting the edge groups bin by bin in increasing orientation
    # distance from the query pixel's bin (groups sorted by bin, ``bin_start``), and stopping
    # at the first bin whose penalty alone reaches the best value so far: every bin after it
    # costs at least as much. Only groups that cannot lower the minimum are skipped, so each
    # pixel's value is the same minimum (the same bits); the original loop looked at every
    # group for every pixel.
    for k in range(q.shape[0]):
        i = qbins[k]
        xm, s = x_major[i], slope[i]
        size_m, size_n = (w, h) if xm else (h, w)
        m0, m1, base, arc = _segment_line(q[k, 0], q[k, 1], q[k, 2], q[k, 3], xm, s)
        npix = m1 - m0
        lengths[k] = npix * arc
        acc = 0.0
        for m in range(m0 + 1, m1 + 1):
            nn = base + _offset(s, m)
            if not (0 <= m < size_m and 0 <= nn < size_n):
                acc += truncate
                continue
            x, y = (m, nn) if xm else (nn, m)
            best = truncate
            for c in range(n // 2 + 1):
                pen = d * min(c, n - c)
                if pen >= best:
                    break
                for side in range(2):
                    if side == 1 and (c == 0 or 2 * c == n):
                        break
                    b = (i + c) % n if side == 0 else (i - c) % n
                    for e in range(bin_start[b], bin_start[b + 1]):
                        cc = abs(i - ebin[e])
                        pe = d * min(cc, n - cc)
                        gx = max(ebox[e, 0] - x, 0, x - ebox[e, 2])
                        gy = max(ebox[e, 1] - y, 0, y - ebox[e, 3])
                        if pe + math.sqrt(gx * gx + gy * gy) >= best:
                            continue
                        for p in range(estart[e], estart[e + 1]):
                            dx = x - ex[p]
                            dy = y - ey[p]
                            v = pe + math.sqrt(dx * dx + dy * dy)
                            if v < best:
                                best = v
            acc += best
        costs[k] = acc * arc if npix > 0 else 0.0


def segment_costs_direct_fast(edge_segs_px: np.ndarray, box: tuple[int, int, int, int], query_px: np.ndarray, *,
                              n_bins: int = 60, truncate_px: float = 30.0,
                              penalty_px_per_bin: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """:func:`segment_costs_direct` with the edge pixels from :func:`raster_segments_fast`: the same values."""
    x0, y0, x1, y1 = (int(v) for v in box)
    if x1 <= x0 or y1 <= y0:
        raise ValueError(f"empty box {box}")
    w, h = x1 - x0, y1 - y0
    edge = np.asarray(edge_segs_px, np.float32).reshape(-1, 4) - np.float32([x0, y0, x0, y0])
    ex, ey, start, ebin, pbox = raster_segments_fast(edge, (h, w), n_bins)
    q = np.asarray(query_px, np.float64).reshape(-1, 4) - np.array([x0, y0, x0, y0], np.float64)
    qbins = direction_bin(np.arctan2(q[:, 3] - q[:, 1], q[:, 2] - q[:, 0]), n_bins)
    x_major, slope, _ = _bin_geometry(n_bins)
    costs, lengths = np.empty(len(q)), np.empty(len(q))
    # the groups come sorted by bin (raster_segments' tile key is bin-major)
    bin_start = np.searchsorted(ebin, np.arange(n_bins + 1)).astype(np.int64)
    _direct_costs_bins_kernel(ex, ey, start, ebin, pbox, bin_start, q, np.asarray(qbins, np.int64), x_major,
                              slope, w, h, n_bins, float(truncate_px), float(penalty_px_per_bin), costs, lengths)
    return costs, lengths
