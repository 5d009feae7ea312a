"""Algorithm 1 "Fit polygon" (paper §3.2.2) on known polygons."""
import cv2
import numpy as np
import pytest
from shapely.geometry import Polygon

from lampflow.polyfit import _outer_scores, convex_hull, fit_polygon, signed_area


def rasterized_rectangle(center, size, angle_deg, shape=(300, 400)):
    """Boundary points of a filled rotated rectangle drawn into a binary image, and its true corners."""
    box = cv2.boxPoints((center, size, angle_deg))
    mask = np.zeros(shape, np.uint8)
    cv2.fillPoly(mask, [np.round(box * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return contours[0].reshape(-1, 2).astype(float), box.astype(float)


def corner_dists(fitted, truth):
    return np.array([np.min(np.linalg.norm(fitted - c, axis=1)) for c in truth])


@pytest.mark.parametrize("variant", ["combined", "outer"])
@pytest.mark.parametrize("angle", [0.0, 17.0, 62.0])
def test_noisy_rectangle_gives_its_four_corners(variant, angle):
    rng = np.random.default_rng(3)
    pts, truth = rasterized_rectangle((200, 150), (180, 40), angle)
    pts = pts + rng.normal(0, 0.4, pts.shape)
    fitted = fit_polygon(pts, 4, variant)
    assert fitted.shape == (4, 2)
    # Contour points are boundary pixel centres (≤ ~1 px inside the edge) plus 0.4 px noise.
    assert corner_dists(fitted, truth).max() < 2.5
    assert signed_area(fitted) > 0


@pytest.mark.parametrize("variant", ["combined", "inner", "outer"])
@pytest.mark.parametrize("angle", [0.0, 17.0, 62.0])
def test_rasterized_rectangle_gives_its_four_corners(variant, angle):
    # Inner-only is not asserted on noisy points: there it can slice off a sharp
    # corner as a thin low-area sliver (measured: up to 17 px along the long side),
    # which is why the paper combines both scores.
    pts, truth = rasterized_rectangle((200, 150), (180, 40), angle)
    assert corner_dists(fit_polygon(pts, 4, variant), truth).max() < 1.5


@pytest.mark.parametrize("seed", range(5))
def test_inner_and_outer_bound_the_hull(seed):
    rng = np.random.default_rng(seed)
    pts = rng.normal(0, 1, (200, 2)) * [40, 12] + [100, 100]
    hull = Polygon(convex_hull(pts))
    inner = Polygon(fit_polygon(pts, 4, "inner"))
    outer = Polygon(fit_polygon(pts, 4, "outer"))
    combined = Polygon(fit_polygon(pts, 4, "combined"))
    assert inner.area < hull.area < outer.area
    assert hull.buffer(1e-6).contains(inner)
    assert outer.buffer(1e-6).contains(hull)
    for poly in (inner, outer, combined):
        assert poly.is_valid and len(poly.exterior.coords) == 5
    # The combined choice is neither strictly inner nor outer but stays close to the hull.
    assert abs(combined.area - hull.area) <= max(hull.area - inner.area, outer.area - hull.area)


def test_inner_removes_the_least_area_vertex():
    # A square with one vertex barely pushed out: inner removal must drop exactly that vertex.
    pts = np.array([[0, 0], [10, 0], [10, 10], [5, 10.2], [0, 10]], float)
    out = fit_polygon(pts, 4, "inner")
    assert sorted(map(tuple, out.tolist())) == [(0, 0), (0, 10), (10, 0), (10, 10)]


def test_outer_extends_neighbouring_edges_to_their_intersection():
    # Square with a cut corner: the outer move restores the corner at (10, 10).
    pts = np.array([[0, 0], [10, 0], [10, 9], [9, 10], [0, 10]], float)
    out = fit_polygon(pts, 4, "outer")
    assert np.min(np.linalg.norm(out - [10, 10], axis=1)) < 1e-9
    assert Polygon(out).area == pytest.approx(100.0)
    # combined: the outer triangle (0.5) and inner triangle (0.5) tie; either is a valid 4-gon
    assert len(fit_polygon(pts, 4, "combined")) == 4


def test_outer_guard_parallel_and_diverging_lines():
    rect = np.array([[0, 0], [4, 0], [4, 1], [0, 1]], float)
    score, _ = _outer_scores(rect)
    assert np.all(np.isinf(score))     # each edge's neighbours are parallel
    tri = np.array([[0, 0], [4, 0], [2, 3]], float)
    score, _ = _outer_scores(tri)
    assert np.all(np.isinf(score))     # neighbours of each triangle edge meet behind it
    pent = np.array([[np.cos(a), np.sin(a)] for a in np.linspace(0, 2 * np.pi, 6)[:-1]])
    score, apex = _outer_scores(pent)
    assert np.all(np.isfinite(score))
    assert np.all(np.linalg.norm(apex, axis=1) > 1.0)   # apexes lie outside the pentagon


def test_circle_as_many_sided_polygon_and_small_hulls():
    a = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    circle = np.c_[50 + 30 * np.cos(a), 60 + 30 * np.sin(a)]
    fitted = fit_polygon(circle, 16)
    assert len(fitted) == 16
    assert np.allclose(np.linalg.norm(fitted - [50, 60], axis=1), 30, atol=1.5)   # circumscribed 16-gon: r/cos(π/16) = 30.6
    assert Polygon(fitted).area == pytest.approx(np.pi * 30 ** 2, rel=0.03)
    tri = np.array([[0, 0], [3, 0], [1, 2], [1, 0.5]], float)
    assert len(fit_polygon(tri, 4)) == 3      # the hull has fewer vertices than k: returned as is
    with pytest.raises(ValueError):
        fit_polygon(circle, 2)


# ------------------------------------------------------------------ cut edges (image border)
def clipped_rectangle_points(x_cut, angle_deg=20.0):
    """Dense outline of a rotated 200×40 rectangle clipped to x ≥ x_cut (shapely), its true corners."""
    from shapely.geometry import box
    from shapely import affinity
    rect = affinity.rotate(box(-100, -20, 100, 20), angle_deg, origin=(0, 0))
    truth = np.asarray(rect.exterior.coords)[:4]
    vis = rect.intersection(box(x_cut, -500, 500, 500))
    ring = np.asarray(vis.exterior.coords)
    pts = np.concatenate([np.linspace(a, b, 40, endpoint=False) for a, b in zip(ring[:-1], ring[1:])])
    return pts, truth


def test_corner_cut_by_the_border_is_completed_by_its_neighbours_apex():
    x_cut = -90.0                                   # takes one corner off: the visible part is a pentagon
    pts, truth = clipped_rectangle_points(x_cut)

    def on_cut(a, b):
        return a[0] <= x_cut + 1e-6 and b[0] <= x_cut + 1e-6

    fitted = fit_polygon(pts, 4, is_cut=on_cut, max_cut_frac=0.15)
    assert corner_dists(fitted, truth).max() < 0.01           # the hidden corner is the apex of its sides
    plain = fit_polygon(pts, 4)
    assert corner_dists(plain, truth).max() > 5.0             # Algorithm 1 alone keeps the cut as a side
    # the added triangle is bounded: with a 1 % limit the cut stays
    assert corner_dists(fit_polygon(pts, 4, is_cut=on_cut, max_cut_frac=0.01), truth).max() > 5.0


def test_cut_across_the_sides_is_not_completed():
    from lampflow.polyfit import extend_cut_edges
    # the border cuts the rectangle's end off: the cut's neighbours are the (parallel) long sides
    pts, _ = clipped_rectangle_points(-60.0, angle_deg=0.0)
    hull = convex_hull(pts)

    def on_cut(a, b):
        return a[0] <= -60 + 1e-6 and b[0] <= -60 + 1e-6

    out = extend_cut_edges(hull, on_cut)
    assert len(out) == len(hull) and np.allclose(out, hull)    # parallel neighbours: nothing to extend to
    assert sum(on_cut(out[i], out[(i + 1) % len(out)]) for i in range(len(out))) == 1


def _reduce_by_arrays(C, k, variant):
    """Algorithm 1's loop with every score recomputed by the array functions at each step
    (the implementation before issue 10), for comparison."""
    from lampflow.polyfit import _inner_scores
    C = np.asarray(C, float).copy()
    while len(C) > k:
        n = len(C)
        s_in = _inner_scores(C) if variant != "outer" else np.full(n, np.inf)
        s_out, apex = _outer_scores(C) if variant != "inner" else (np.full(n, np.inf), C)
        if not np.isfinite(s_out).any() and not np.isfinite(s_in).any():
            s_in = _inner_scores(C)
        m_in, m_out = int(np.argmin(s_in)), int(np.argmin(s_out))
        if s_out[m_out] < s_in[m_in]:
            C[m_out] = apex[m_out]
            m = m_out
        else:
            m = m_in
        C = np.delete(C, (m + 1) % n, axis=0)
    return C


@pytest.mark.parametrize("seed", range(4))
def test_incremental_reduce_takes_the_same_moves(seed):
    from lampflow.polyfit import _reduce
    rng = np.random.default_rng(seed)
    for trial in range(150):
        m = int(rng.integers(5, 300))
        if trial % 3 == 0:
            pts = rng.normal(size=(m, 2)) * rng.uniform(1, 50, 2)
        elif trial % 3 == 1:        # a thin band's sub-pixel outline
            t = rng.uniform(0, 2 * np.pi, m)
            pts = np.c_[np.cos(t), np.sin(t)] * [40, 3] + rng.normal(scale=0.3, size=(m, 2))
        else:                       # pixel corners: many ties
            pts = np.round(rng.uniform(0, 30, size=(m, 2)) @ rng.normal(size=(2, 2)) * 2) / 2
        C = convex_hull(pts)
        for k in (3, 4, 6):
            for v in ("combined", "inner", "outer"):
                assert np.array_equal(_reduce(C, k, v), _reduce_by_arrays(C, k, v))


def test_alternatives_hold_the_corner_a_cut_removed():
    from lampflow.polyfit import polygon_alternatives
    # an oblique square (demo seed 303, frame 15: model_3 at 4 m, ground truth `quad`) whose left
    # corner is dark; `seen` is Algorithm 1's 5-gon of that blob's hull (stages/candidates.py)
    quad = np.array([[189.8, 413.2], [218.9, 425.1], [251.1, 417.2], [222.8, 404.5]])
    seen = np.array([[253.0, 417.9], [219.1, 426.3], [199.1, 417.4], [205.6, 408.7], [222.1, 404.6]])
    best = fit_polygon(seen, 4)

    def err(p):         # mean distance of the true corners to the nearest fitted ones
        return float(np.mean(np.min(np.linalg.norm(quad[:, None] - p[None], axis=2), axis=1)))

    alts = polygon_alternatives(seen, 4, 2.0)
    assert err(best) > 3.0                              # the cheapest move makes a spike of the top corner
    assert alts and min(err(a) for a in alts) < 1.5     # a near-tied one restores the hidden corner
    assert all(len(a) == 4 for a in alts)
    assert polygon_alternatives(seen, 4, 1.0) == []     # ratio 1: only exact ties
    assert polygon_alternatives(quad, 4, 2.0) == []     # nothing to choose for a whole quadrangle


@pytest.mark.parametrize("seed", range(3))
def test_numba_reduce_equals_the_python_loop(seed):
    # issue 10 (s7d): Algorithm 1's loop in numba makes the moves of the plain-float loop, bit for bit
    from lampflow.polyfit import _reduce, _reduce_py
    rng = np.random.default_rng(100 + seed)
    for trial in range(200):
        m = int(rng.integers(3, 200))
        if trial % 3 == 0:
            pts = rng.normal(size=(m, 2)) * rng.uniform(1, 100, 2)
        elif trial % 3 == 1:
            t = rng.uniform(0, 2 * np.pi, m)
            pts = np.c_[np.cos(t), np.sin(t)] * [60, 2] + rng.normal(scale=0.2, size=(m, 2))
        else:
            pts = (np.round(rng.normal(size=(m, 2)) * 15)[:, None, :] + [[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5],
                                                                        [-0.5, 0.5]]).reshape(-1, 2)
        C = convex_hull(pts)
        for k in (3, 4, 5, 8):
            for v in ("combined", "inner", "outer"):
                assert np.array_equal(_reduce(C, k, v), _reduce_py(C, k, v))


def test_signed_area_equals_the_roll_formula():
    from lampflow.polyfit import signed_area
    rng = np.random.default_rng(7)
    for n in range(1, 12):
        p = rng.normal(size=(n, 2)) * 50
        x, y = p[:, 0], p[:, 1]
        assert signed_area(p) == 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))
    assert signed_area(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])) == 0.5
