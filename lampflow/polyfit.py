"""Algorithm 1 "Fit polygon" of the paper (§3.2, "Shape estimation").

A bright blob's outline is reduced to a ``k``-gon that approximates the lamp's
light-emitting surface: start from the convex hull of the blob's points and
repeatedly remove the vertex (or edge) whose removal changes the area least,
until ``k`` vertices remain.

Two score/generator pairs (paper eqs. innerAS–outerAG), indices circular:

* inner: ``S_inner(P, i) = A(P_i, P_{i+1}, P_{i+2})`` and ``G_inner(P, i) = P_i`` —
  drop vertex ``P_{i+1}``; the polygon shrinks by exactly that triangle
  (the result stays inside the hull).
* outer: ``S_outer(P, i) = A(P_i, I(P, i), P_{i+1})`` and ``G_outer(P, i) = I(P, i)``,
  ``I(P, i)`` the intersection of the lines ``P_{i-1}P_i`` and ``P_{i+1}P_{i+2}`` —
  replace edge ``P_iP_{i+1}`` by the apex ``I``; the polygon grows by exactly that
  triangle (the result contains the hull).

The paper combines them by "generating two scores for each point": every vertex
carries both scores, the overall minimum picks the vertex *and* the generator.
The outer move is only defined when the two neighbouring edges converge beyond
the removed edge (``I`` lies ahead of ``P_i`` along ``P_{i-1}→P_i`` and ahead of
``P_{i+1}`` along ``P_{i+2}→P_{i+1}``); with parallel or diverging lines its
score is +inf, so a triangle-like hull falls back to inner moves.

Written by hand because it is the paper's own contribution (OpenCV's
``approxPolyDP`` does Douglas–Peucker, which neither fixes ``k`` nor bounds the area).

Deviation from the listing: Algorithm 1 recomputes only ``S_m`` after a removal,
but the scores of the neighbours ``m-2 … m+1`` also depend on the changed
vertices; we recompute them all (vectorized, negligible cost at hull sizes of
tens to a few hundred points) so every step really takes the cheapest move.
"""
from __future__ import annotations

import math

import cv2
import numba
import numpy as np

VARIANTS = ("combined", "inner", "outer")

# numba's on-disk cache records the module's name and imports it again when loading: cache only
# for the package's own module (a copy loaded under another name, e.g. for an A/B comparison,
# compiles in memory instead of failing on a cache written under another name)
_NB_CACHE = __name__.startswith("lampflow.")


def signed_area(poly: np.ndarray) -> float:
    """Shoelace signed area of an (n, 2) polygon (positive = counter-clockwise in x-right/y-up axes)."""
    p = np.asarray(poly, float)
    x, y = p[:, 0], p[:, 1]
    if not len(p):
        return 0.0
    # np.roll(·, -1) by concatenation: the same vectors without np.roll's overhead (hot: ~50 calls per frame)
    return 0.5 * float(np.dot(x, np.concatenate((y[1:], y[:1]))) - np.dot(np.concatenate((x[1:], x[:1])), y))


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Convex hull (m, 2) float64 of (n, 2) points, counter-clockwise in x-right/y-up axes.

    Collinear points are dropped (``cv2.convexHull``); ordering is normalised so
    that :func:`signed_area` is positive, which the outer score's side test relies on.
    """
    pts = np.asarray(points, np.float32).reshape(-1, 2)
    if len(pts) < 3:
        return pts.astype(float)
    hull = cv2.convexHull(pts, clockwise=False).reshape(-1, 2).astype(float)
    if signed_area(hull) < 0:
        hull = hull[::-1]
    return hull


def _tri_area(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Unsigned area of triangles (a, b, c), each (n, 2)."""
    return 0.5 * np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1])
                        - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def _inner_scores(C: np.ndarray) -> np.ndarray:
    """``S_inner(C, i) = A(C_i, C_{i+1}, C_{i+2})`` for every i."""
    return _tri_area(C, np.roll(C, -1, 0), np.roll(C, -2, 0))


def _outer_scores(C: np.ndarray, eps: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """``S_outer(C, i) = A(C_i, I(C, i), C_{i+1})`` and the apexes ``I(C, i)``.

    ``I(C, i)`` = intersection of line (C_{i-1}, C_i) with line (C_{i+1}, C_{i+2}).
    Score +inf where the lines are parallel or meet on the wrong side.
    """
    return _outer_from(np.roll(C, 1, 0), C, np.roll(C, -1, 0), np.roll(C, -2, 0), eps)


def _outer_from(prev: np.ndarray, cur: np.ndarray, nxt: np.ndarray, nxt2: np.ndarray,
                eps: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_outer_scores` of the vertices ``cur`` given their neighbours (rows of (m, 2) arrays):
    element-wise, so a subset of vertices gets bit-identical scores (:func:`_reduce`)."""
    d1 = cur - prev            # direction of the incoming edge, continued beyond C_i
    d2 = nxt - nxt2            # direction of the outgoing edge, continued backwards beyond C_{i+1}
    # Solve cur + s·d1 = nxt + t·d2.
    denom = d1[:, 0] * (-d2[:, 1]) - d1[:, 1] * (-d2[:, 0])
    r = nxt - cur
    scale = np.linalg.norm(d1, axis=1) * np.linalg.norm(d2, axis=1)
    ok = np.abs(denom) > eps * np.maximum(scale, eps)
    safe = np.where(ok, denom, 1.0)
    s = (r[:, 0] * (-d2[:, 1]) - r[:, 1] * (-d2[:, 0])) / safe
    t = (d1[:, 0] * r[:, 1] - d1[:, 1] * r[:, 0]) / safe
    ok &= (s > 0) & (t > 0)
    apex = cur + s[:, None] * d1
    score = np.where(ok, _tri_area(cur, apex, nxt), np.inf)
    apex[~ok] = cur[~ok]
    return score, apex


def extend_cut_edges(C: np.ndarray, is_cut, max_added_frac: float = np.inf, k_min: int = 3) -> np.ndarray:
    """Replace the hull edges that are not sides of the shape by the apex of their neighbours.

    ``is_cut(a, b) -> bool`` marks an edge ``C_i C_{i+1}`` that is a cut of the shape
    rather than one of its sides (e.g. it lies on the image border: the shape goes on
    beyond it). Each such edge is replaced by ``I(C, i)``, the intersection of the lines
    of its two neighbouring edges — Algorithm 1's outer generator ``G_outer`` — when
    those lines converge beyond the edge (the cut took off a corner) and the triangle
    added (``S_outer``) is at most ``max_added_frac`` of the hull's area; otherwise the
    edge stays (a shape cut along a side cannot be completed from its outline). Stops
    at ``k_min`` vertices. ``C`` as :func:`convex_hull` returns it; returns a new array.
    """
    C = np.asarray(C, float).copy()
    area0 = abs(signed_area(C))
    added = 0.0
    while len(C) > k_min:
        n = len(C)
        score, apex = _outer_scores(C)
        cut = [i for i in range(n) if np.isfinite(score[i]) and added + score[i] <= max_added_frac * area0
               and is_cut(C[i], C[(i + 1) % n])]
        if not cut:
            break
        i = min(cut, key=lambda j: score[j])
        added += float(score[i])
        C[i] = apex[i]                              # G_outer: C_i <- I(C, i)
        C = np.delete(C, (i + 1) % n, axis=0)       # RemoveElement(C, i+1)
    return C


def fit_polygon(points: np.ndarray, k: int, variant: str = "combined", is_cut=None,
                max_cut_frac: float = np.inf) -> np.ndarray:
    """Algorithm 1: approximate the points' convex hull by a ``k``-gon.

    Parameters
    ----------
    points : (n, 2) array, px (any 2D frame); a blob contour or any point set.
    k : number of vertices of the result (≥ 3).
    variant : ``"combined"`` (the paper's choice: both scores per vertex, minimum
        over both), ``"inner"`` (result ⊆ hull) or ``"outer"`` (result ⊇ hull).
    is_cut, max_cut_frac : optional, not in the paper: hull edges for which
        ``is_cut(a, b)`` is true (the image border cutting a lamp's corner off) are first
        replaced by their neighbours' apex (:func:`extend_cut_edges`), then Algorithm 1
        runs as usual. Why: Algorithm 1 removes the cheapest vertex by area, and the
        missing corner of a lamp cut by the border is not the cheapest, so its quadrangle
        was a wrong shape (and the blob was rejected).

    Returns
    -------
    (k', 2) float64 vertices, counter-clockwise in x-right/y-up axes (i.e. with
    positive :func:`signed_area`; in image axes with y down that is clockwise on
    screen). ``k' = k`` unless the hull itself has fewer than ``k`` vertices, in
    which case the hull is returned unchanged.
    """
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    if k < 3:
        raise ValueError("k must be at least 3")
    C = convex_hull(points)
    if is_cut is not None and len(C) > k:
        # Algorithm 1 down to k + (number of cut edges): the visible part of the shape, its
        # sides plus the cuts (a hull's short edges near a cut are no guide to the sides'
        # directions); then each cut is replaced by the apex of the sides next to it
        n_cut = sum(bool(is_cut(C[i], C[(i + 1) % len(C)])) for i in range(len(C)))
        if n_cut:
            C = _reduce(C, k + n_cut, variant)
            C = extend_cut_edges(C, is_cut, max_cut_frac, k)
    return _reduce(C, k, variant)


def _reduce(C: np.ndarray, k: int, variant: str) -> np.ndarray:
    """Algorithm 1's loop: remove the cheapest vertex (inner / outer score) until ``k`` remain.

    Plain Python floats, not numpy: the hulls have ~10–30 vertices, where numpy's per-call
    overhead (a dozen array calls per step) cost ~0.8 ms per step, 16 % of the stage's time
    on 20 lab + 20 office frames (cProfile, closing note of issue 10). The scores are those of
    :func:`_inner_scores` / :func:`_outer_from` computed by the same IEEE operations in the same
    order (so bit-identical; tests/test_polyfit.py compares with the array version), kept between
    steps; only the 6 around a move are recomputed. Ties go to the lowest index, as ``np.argmin``.
    """
    P = np.ascontiguousarray(np.asarray(C, float).reshape(-1, 2))
    if len(P) <= k:
        return P.copy()
    # the loop below as one numba call (same operations, same ties: bit-identical; ~0.5 ms → µs
    # per call, 6 calls per frame); the Python loop is kept as the reference (_reduce_py)
    return _reduce_nb(P, int(k), variant != "outer", variant != "inner")


def _reduce_py(C: np.ndarray, k: int, variant: str) -> np.ndarray:
    """:func:`_reduce` in plain Python floats (the reference of :func:`_reduce_nb`)."""
    P = [(float(x), float(y)) for x, y in np.asarray(C, float).reshape(-1, 2)]
    if len(P) <= k:
        return np.array(P, float).reshape(-1, 2)
    inner_on, outer_on = variant != "outer", variant != "inner"
    inf = math.inf
    n = len(P)
    s_in = [_tri_py(P[i], P[(i + 1) % n], P[(i + 2) % n]) if inner_on else inf for i in range(n)]
    s_out, apex = [inf] * n, list(P)
    if outer_on:
        for i in range(n):
            s_out[i], apex[i] = _outer_py(P[i - 1], P[i], P[(i + 1) % n], P[(i + 2) % n])
    while len(P) > k:
        n = len(P)
        s_in_now = s_in
        if not any(math.isfinite(v) for v in s_out) and not any(math.isfinite(v) for v in s_in):
            # Outer-only with no convergent edge pair (impossible for a convex
            # polygon with n ≥ 5, whose exterior angles sum to 2π): fall back to an
            # inner move so the loop terminates.
            s_in_now = [_tri_py(P[i], P[(i + 1) % n], P[(i + 2) % n]) for i in range(n)]
        m_in = min(range(n), key=s_in_now.__getitem__)
        m_out = min(range(n), key=s_out.__getitem__)
        if s_out[m_out] < s_in_now[m_in]:
            P[m_out] = apex[m_out]          # G_outer: C_m <- I(C, m)
            m = m_out
        else:
            m = m_in                         # G_inner: C_m <- C_m (unchanged)
        r = (m + 1) % n
        del P[r], s_in[r], s_out[r], apex[r]     # RemoveElement(C, m+1)
        n -= 1
        if n <= k:
            break
        mm = m if r > m else m - 1          # the moved vertex in the shortened polygon
        for i in sorted({(mm + d) % n for d in range(-3, 3)}):
            if inner_on:
                s_in[i] = _tri_py(P[i], P[(i + 1) % n], P[(i + 2) % n])
            if outer_on:
                s_out[i], apex[i] = _outer_py(P[i - 1], P[i], P[(i + 1) % n], P[(i + 2) % n])
    return np.array(P, float).reshape(-1, 2)


def _tri_py(a, b, c) -> float:
    """:func:`_tri_area` of one triangle, same operations."""
    return 0.5 * abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))


def _outer_py(prev, cur, nxt, nxt2, eps: float = 1e-12):
    """:func:`_outer_from` of one vertex, same operations: ``(score, apex)``."""
    d1x, d1y = cur[0] - prev[0], cur[1] - prev[1]
    d2x, d2y = nxt[0] - nxt2[0], nxt[1] - nxt2[1]
    denom = d1x * (-d2y) - d1y * (-d2x)
    rx, ry = nxt[0] - cur[0], nxt[1] - cur[1]
    scale = math.sqrt(d1x * d1x + d1y * d1y) * math.sqrt(d2x * d2x + d2y * d2y)
    ok = abs(denom) > eps * max(scale, eps)
    safe = denom if ok else 1.0
    s = (rx * (-d2y) - ry * (-d2x)) / safe
    t = (d1x * ry - d1y * rx) / safe
    if not (ok and s > 0 and t > 0):
        return math.inf, cur
    ap = (cur[0] + s * d1x, cur[1] + s * d1y)
    return _tri_py(cur, ap, nxt), ap


@numba.njit(cache=_NB_CACHE, nogil=True)
def _tri_nb(ax, ay, bx, by, cx, cy):
    return 0.5 * abs((bx - ax) * (cy - ay) - (by - ay) * (cx - ax))


@numba.njit(cache=_NB_CACHE, nogil=True)
def _outer_nb(px, py, cx, cy, nx, ny, n2x, n2y):
    """:func:`_outer_py` (same operations): ``(score, apex x, apex y)``."""
    eps = 1e-12
    d1x, d1y = cx - px, cy - py
    d2x, d2y = nx - n2x, ny - n2y
    denom = d1x * (-d2y) - d1y * (-d2x)
    rx, ry = nx - cx, ny - cy
    scale = math.sqrt(d1x * d1x + d1y * d1y) * math.sqrt(d2x * d2x + d2y * d2y)
    big = eps if eps > scale else scale              # Python's max(scale, eps)
    ok = abs(denom) > eps * big
    safe = denom if ok else 1.0
    s = (rx * (-d2y) - ry * (-d2x)) / safe
    t = (d1x * ry - d1y * rx) / safe
    if not (ok and s > 0 and t > 0):
        return math.inf, cx, cy
    apx, apy = cx + s * d1x, cy + s * d1y
    return _tri_nb(cx, cy, apx, apy, nx, ny), apx, apy


@numba.njit(cache=_NB_CACHE, nogil=True)
def _score_nb(X, Y, n, i, inner_on, outer_on, s_in, s_out, ax, ay):
    """Inner and outer scores (and the outer move's apex) of vertex ``i`` of the ``n``-gon X, Y."""
    if inner_on:
        s_in[i] = _tri_nb(X[i], Y[i], X[(i + 1) % n], Y[(i + 1) % n], X[(i + 2) % n], Y[(i + 2) % n])
    if outer_on:
        j = (i - 1) % n
        s_out[i], ax[i], ay[i] = _outer_nb(X[j], Y[j], X[i], Y[i], X[(i + 1) % n], Y[(i + 1) % n],
                                           X[(i + 2) % n], Y[(i + 2) % n])


@numba.njit(cache=_NB_CACHE, nogil=True)
def _reduce_nb(C, k, inner_on, outer_on):
    """:func:`_reduce_py` on arrays: the same scores, moves and ties (first minimum)."""
    n = C.shape[0]
    X, Y = C[:, 0].copy(), C[:, 1].copy()
    s_in = np.full(n, math.inf)
    s_out = np.full(n, math.inf)
    ax, ay = X.copy(), Y.copy()
    for i in range(n):
        _score_nb(X, Y, n, i, inner_on, outer_on, s_in, s_out, ax, ay)
    s_now = np.empty(n)
    while n > k:
        any_fin = False
        for i in range(n):
            if math.isfinite(s_out[i]) or math.isfinite(s_in[i]):
                any_fin = True
                break
        for i in range(n):
            if any_fin:
                s_now[i] = s_in[i]
            else:       # no move defined: inner scores (see _reduce_py)
                s_now[i] = _tri_nb(X[i], Y[i], X[(i + 1) % n], Y[(i + 1) % n], X[(i + 2) % n], Y[(i + 2) % n])
        m_in = 0
        for i in range(1, n):
            if s_now[i] < s_now[m_in]:
                m_in = i
        m_out = 0
        for i in range(1, n):
            if s_out[i] < s_out[m_out]:
                m_out = i
        if s_out[m_out] < s_now[m_in]:
            X[m_out], Y[m_out] = ax[m_out], ay[m_out]
            m = m_out
        else:
            m = m_in
        r = (m + 1) % n
        for i in range(r, n - 1):       # RemoveElement(C, m+1)
            X[i], Y[i], s_in[i], s_out[i], ax[i], ay[i] = X[i + 1], Y[i + 1], s_in[i + 1], s_out[i + 1], ax[i + 1], ay[i + 1]
        n -= 1
        if n <= k:
            break
        mm = m if r > m else m - 1
        for d in range(-3, 3):
            _score_nb(X, Y, n, (mm + d) % n, inner_on, outer_on, s_in, s_out, ax, ay)
    out = np.empty((n, 2))
    out[:, 0] = X[:n]
    out[:, 1] = Y[:n]
    return out


def polygon_alternatives(points: np.ndarray, k: int, ratio: float, variant: str = "combined") -> list[np.ndarray]:
    """The other ``k``-gons of Algorithm 1's last step whose score is within ``ratio`` × the cheapest.

    Not in the paper. Algorithm 1 reduces the hull to ``k + 1`` vertices as usual; its last
    step then takes the cheapest of the ``2(k + 1)`` moves (inner or outer, per vertex). When
    a corner of the emitter is missing from the blob (dimmed, or hidden by a lamp in front),
    the hull is the emitter with that corner cut, and the move that restores it (the outer
    apex of the two sides next to the cut) can cost about as much as a wrong one (an apex
    of a long side and the short cut: a spike). Returns the polygons of the other moves
    with score ≤ ``ratio`` × the minimum, cheapest first (the chosen one,
    :func:`fit_polygon`'s result, excluded); empty when the hull has ≤ ``k + 1`` … ``k``
    vertices or nothing is that close. Measured: demo seed 303, frame 15, a model_3 at
    4 m with its left corner dark: scores 56.8 (chosen; model_3 PnP reprojection 5.4 px)
    and 58.8 (the apex restoring the corner; 0.06 px).
    """
    C = convex_hull(points)
    if len(C) <= k:
        return []
    C = _reduce(C, k + 1, variant)
    if len(C) != k + 1:
        return []
    n = len(C)
    s_in = _inner_scores(C) if variant != "outer" else np.full(n, np.inf)
    s_out, apex = _outer_scores(C) if variant != "inner" else (np.full(n, np.inf), C)
    moves = sorted([(float(s_in[i]), "in", i) for i in range(n) if np.isfinite(s_in[i])]
                   + [(float(s_out[i]), "out", i) for i in range(n) if np.isfinite(s_out[i])])
    if not moves:
        return []
    best = moves[0][0]
    out = []
    for sc, kind, i in moves[1:]:
        if sc > ratio * best:
            break
        Q = C.copy()
        if kind == "out":
            Q[i] = apex[i]
        out.append(np.delete(Q, (i + 1) % n, axis=0))
    return out


def fit_polygon_from_mask(mask: np.ndarray, k: int, variant: str = "combined") -> np.ndarray:
    """Convenience: :func:`fit_polygon` of the outer contour points of a binary mask (px)."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pts = np.concatenate([c.reshape(-1, 2) for c in contours]) if contours else np.zeros((0, 2))
    return fit_polygon(pts, k, variant)


def refine_polygon_sides(poly: np.ndarray, points: np.ndarray, normals: np.ndarray | None = None,
                         band_px: float = 1.5, end_frac: float = 0.15, min_points: int = 4,
                         max_shift_px: float = 3.0, max_normal_deg: float = 40.0,
                         max_spread_px: float = np.inf) -> np.ndarray:
    """Sub-pixel corners: fit a line to the edge points of each side, intersect neighbours.

    Algorithm 1 works on the convex hull of pixel-quantised outline points, so each
    corner it returns is a hull vertex (or the apex of two hull edges) and carries
    the quantisation and the rounding of the blob's corners by blur. Here every side
    ``P_i P_{i+1}`` of ``poly`` collects the ``points`` (e.g. a sub-pixel iso-contour
    of the image at the blob's threshold) that lie within ``band_px`` of it, project
    inside its central part (``end_frac`` of its length excluded at both ends: the
    rounded corners) and — when ``normals`` (unit, pointing from dark to bright, i.e.
    the image gradient) are given — whose normal is within ``max_normal_deg`` of the
    side's inward normal (this rejects the edges of internal dark bars and of the
    opposite side of a thin blob). ``cv2.fitLine`` (Huber) gives the side's line; the
    refined corner ``i`` is the intersection of the lines of sides ``i−1`` and ``i``.
    A side with fewer than ``min_points`` points, or whose points scatter about the
    fitted line by more than ``max_spread_px`` (RMS; a ragged edge such as the ends
    of a louvre's cells, where the hull's outer envelope is the better edge), keeps
    its original line; a corner
    that would move by more than ``max_shift_px`` (near-parallel neighbours) keeps
    its original position. Returns a (k, 2) float64 array in the order of ``poly``.
    """
    P = np.asarray(poly, float).reshape(-1, 2)
    k = len(P)
    pts = np.asarray(points, float).reshape(-1, 2)
    if k < 3 or len(pts) < min_points:
        return P.copy()
    sgn = 1.0 if signed_area(P) > 0 else -1.0      # inward normal of side i = sgn · rot90(t)
    lines = []                                       # (point on line, unit direction) per side
    # once, not per side (the same values)
    nrm = np.asarray(normals, float).reshape(-1, 2) if normals is not None else None
    cos_max = np.cos(np.radians(max_normal_deg))
    for i in range(k):
        a, b = P[i], P[(i + 1) % k]
        d = b - a
        L = float(np.hypot(*d))
        if L <= 0:
            lines.append((a, np.array([1.0, 0.0])))
            continue
        t = d / L
        n_in = sgn * np.array([-t[1], t[0]])
        rel = pts - a
        s = rel @ t
        off = rel @ n_in
        sel = (s >= end_frac * L) & (s <= (1 - end_frac) * L) & (np.abs(off) <= band_px)
        if nrm is not None:
            sel &= (nrm @ n_in) >= cos_max
        if int(sel.sum()) < min_points:
            lines.append((a, t))
            continue
        vx, vy, x0, y0 = cv2.fitLine(pts[sel].astype(np.float32), cv2.DIST_HUBER, 0, 0.01, 0.01).ravel()
        u = np.array([vx, vy], float)
        spread = float(np.sqrt(np.mean(((pts[sel] - [x0, y0]) @ np.array([-u[1], u[0]])) ** 2)))
        if spread > max_spread_px:
            lines.append((a, t))
            continue
        lines.append((np.array([x0, y0], float), u if u @ t >= 0 else -u))
    out = P.copy()
    for i in range(k):
        (p1, u1), (p2, u2) = lines[i - 1], lines[i]
        den = u1[0] * u2[1] - u1[1] * u2[0]
        if abs(den) < 1e-6:
            continue
        r = p2 - p1
        s = (r[0] * u2[1] - r[1] * u2[0]) / den
        c = p1 + s * u1
        if np.hypot(*(c - P[i])) <= max_shift_px:
            out[i] = c
    return out
