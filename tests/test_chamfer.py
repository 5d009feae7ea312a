"""Tests of lampflow.chamfer: DT3_V / IDT3_V against brute-force evaluations of their definitions."""
import math
from concurrent.futures import ThreadPoolExecutor

import cv2
import numba
import numpy as np
import pytest
from scipy import ndimage

from lampflow import chamfer as ch


def brute_dt3(dt, d):
    n = dt.shape[0]
    out = np.empty_like(dt)
    for i in range(n):
        cands = [dt[j] + d * min(abs(i - j), n - abs(i - j)) for j in range(n)]
        out[i] = np.min(cands, axis=0)
    return out


@pytest.mark.parametrize("n,d,seed", [(8, 0.5, 0), (9, 1.7, 1), (60, 0.5, 2), (60, 0.314, 3)])
def test_dt3_equals_definition(n, d, seed):
    rng = np.random.default_rng(seed)
    dt = (rng.random((n, 5, 7)) * 30).astype(np.float32)
    # sparse small values so that minima travel far, also across the 0 / N-1 wrap
    dt[rng.random(dt.shape) < 0.9] = 30.0
    got = ch.orientation_recursion(dt, d)
    np.testing.assert_allclose(got, brute_dt3(dt, d), atol=1e-4)


def test_dt3_wraps_around_orientation():
    n, d = 60, 0.5
    dt = np.full((n, 1, 1), 30.0, np.float32)
    dt[0] = 0.0  # only bin 0 has an edge here
    got = ch.orientation_recursion(dt, d)[:, 0, 0]
    assert got[n - 1] == pytest.approx(d)          # one bin away across the wrap
    assert got[n - 5] == pytest.approx(5 * d)
    assert got[n // 2] == pytest.approx(min(30.0, n // 2 * d))


def _rect_image():
    img = np.full((120, 160), 30, np.uint8)
    cv2.rectangle(img, (30, 25), (120, 85), 220, -1)
    pts = np.array([[130, 20], [155, 60], [140, 110]], np.int32)
    cv2.fillPoly(img, [pts], 160)
    return cv2.GaussianBlur(img, (5, 5), 1.0)


def test_windowed_dt_equals_full_image_dt_and_exact_edt():
    img = _rect_image()
    segs = ch.detect_segments(img)
    assert len(segs) >= 5
    n, trunc = 60, 30.0
    full = ch.distance_transforms(ch.draw_orientation_images(segs, img.shape, n), trunc)
    wins = ch.edge_windows(segs, img.shape, n, trunc)
    windowed = ch.windowed_distance_transforms(wins, img.shape, n, trunc)
    np.testing.assert_allclose(windowed, full, atol=1e-4)
    # "precise" is the exact Euclidean DT (scipy's EDT as the independent reference)
    edges = ch.draw_orientation_images(segs, img.shape, n)
    for i in np.unique(ch.direction_bin(np.arctan2(segs[:, 3] - segs[:, 1], segs[:, 2] - segs[:, 0]))):
        ref = np.minimum(ndimage.distance_transform_edt(edges[i] != 0), trunc)
        np.testing.assert_allclose(full[i], ref, atol=1e-3)



def _reference_windows(segs, shape, n, trunc):
    """Plain-Python grouping by definition: per bin, merge any two overlapping grown boxes
    into their bounding box until none overlap (what edge_windows' numba plan must give)."""
    h, w = shape
    r = int(math.ceil(trunc)) + 2
    out = set()
    bins = ch.direction_bin(np.arctan2(segs[:, 3] - segs[:, 1], segs[:, 2] - segs[:, 0]), n)
    for b in set(bins.tolist()):
        boxes = []
        for x0, y0, x1, y1 in segs[bins == b]:
            bx = (max(math.floor(min(x0, x1)) - r, 0), max(math.floor(min(y0, y1)) - r, 0),
                  min(math.ceil(max(x0, x1)) + r + 1, w), min(math.ceil(max(y0, y1)) + r + 1, h))
            if bx[0] < bx[2] and bx[1] < bx[3]:
                boxes.append(bx)
        merged = True
        while merged:
            merged = False
            for i in range(len(boxes)):
                for j in range(i + 1, len(boxes)):
                    A, C = boxes[i], boxes[j]
                    if A[0] < C[2] and C[0] < A[2] and A[1] < C[3] and C[1] < A[3]:
                        boxes[i] = (min(A[0], C[0]), min(A[1], C[1]), max(A[2], C[2]), max(A[3], C[3]))
                        del boxes[j]
                        merged = True
                        break
                if merged:
                    break
        out |= {(int(b), tuple(int(v) for v in bx)) for bx in boxes}
    return out


@pytest.mark.parametrize("n,trunc,seed", [(60, 30.0, 0), (12, 8.0, 1), (6, 4.5, 2)])
def test_edge_windows_equal_the_definition_and_give_the_full_image_dt(n, trunc, seed):
    # many segments, some partly or wholly off the image (beyond the truncation reach),
    # few bins and short truncations so that a bin has several windows and chains of merges
    rng = np.random.default_rng(seed)
    shape = (90, 130)
    segs = _random_segments(rng, 150, -60, 190, 40).astype(np.float32)
    wins = ch.edge_windows(segs, shape, n, trunc)
    assert {(b, box) for b, box, _ in wins} == _reference_windows(segs, shape, n, trunc)
    assert len(wins) > len({b for b, _, _ in wins})  # some bin has several windows
    full_edges = ch.draw_orientation_images(segs, shape, n)
    for b, (x0, y0, x1, y1), win in wins:  # a window's drawing = the bin's image there
        np.testing.assert_array_equal(win, full_edges[b, y0:y1, x0:x1])
    for i in range(n):  # outside the windows a bin has no edge pixel
        inside = np.zeros(shape, bool)
        for b, (x0, y0, x1, y1), _ in wins:
            inside[y0:y1, x0:x1] |= b == i
        assert (full_edges[i][~inside] == 255).all()
    for mask in ("precise", 5):
        got = ch.windowed_distance_transforms(wins, shape, n, trunc, mask)
        np.testing.assert_allclose(got, ch.distance_transforms(full_edges, trunc, mask), atol=1e-4)
    assert ch.edge_windows(np.zeros((0, 4), np.float32), shape, n, trunc) == []


def test_reused_lsd_detector_finds_what_a_fresh_one_finds():
    # detect_segments keeps one LSD per thread; its output must not depend on earlier calls
    img = _rect_image()
    crops = [img, img[10:90, 20:150], img[:40, :60], np.full((30, 30), 77, np.uint8), img[5:115, 3:100]]

    def fresh(c):
        lines = cv2.createLineSegmentDetector().detect(np.ascontiguousarray(c))[0]
        return np.zeros((0, 4), np.float32) if lines is None else lines.reshape(-1, 4)

    ref = [fresh(c) for c in crops]
    assert sum(len(r) > 0 for r in ref) >= 4
    for order in (crops, crops[::-1]):
        got = [ch.detect_segments(c) for c in order]
        for g, r in zip(got, ref if order is crops else ref[::-1]):
            np.testing.assert_array_equal(g, r)
    with ThreadPoolExecutor(2) as pool:
        got = list(pool.map(ch.detect_segments, crops * 3))
    for g, r in zip(got, ref * 3):
        np.testing.assert_array_equal(g, r)


def _brute_segment_sum(dt3, seg, b, trunc):
    """Σ DT3 over bin b's rasterized line through the rounded start, major range (m0, m1]."""
    n, h, w = dt3.shape
    th = (b + 0.5) * math.pi / n
    c, s = math.cos(th), math.sin(th)
    x_major = abs(c) >= abs(s)
    slope = s / c if x_major else c / s
    x0, y0, x1, y1 = seg
    ma, na, mb = (x0, y0, x1) if x_major else (y0, x0, y1)
    if mb < ma:
        ma, na, mb = (x1, y1, x0) if x_major else (y1, x1, y0)
    m0, n0, m1 = math.floor(ma + 0.5), math.floor(na + 0.5), math.floor(mb + 0.5)
    off = lambda m: math.floor(slope * m + 0.5)
    total = 0.0
    for m in range(m0 + 1, m1 + 1):
        nn = n0 + off(m) - off(m0)
        x, y = (m, nn) if x_major else (nn, m)
        total += dt3[b, y, x] if (0 <= x < w and 0 <= y < h) else trunc
    return total * math.sqrt(1 + slope * slope), (m1 - m0) * math.sqrt(1 + slope * slope)


def test_idt3_lookup_equals_direct_sum_along_rasterized_segment():
    rng = np.random.default_rng(7)
    n, h, w, trunc = 60, 40, 50, 30.0
    dt3 = ch.orientation_recursion((rng.random((n, h, w)) * trunc).astype(np.float32), 0.5)
    idt3 = ch.integral_images(dt3)
    origin = (100, 200)  # tensor of an ROI: lookups take frame pixels
    segs, bins = [], []
    for k in range(400):
        p = rng.uniform([-15, -15], [w + 15, h + 15])
        ang = rng.uniform(-math.pi, math.pi)  # all directions: atan2 < 0 and ≈ ±π wrap to bins 0 / N-1
        if k % 10 == 0:
            ang = rng.choice([math.pi - 1e-3, -1e-3, 1e-3, -math.pi + 1e-3])
        L = rng.uniform(0, 45)
        q = p + L * np.array([math.cos(ang), math.sin(ang)])
        segs.append([p[0], p[1], q[0], q[1]])
    segs = np.array(segs)
    bins = ch.direction_bin(np.arctan2(segs[:, 3] - segs[:, 1], segs[:, 2] - segs[:, 0]))
    assert {0, n - 1} <= set(bins.tolist())
    costs, lengths = ch.segment_costs((idt3, origin, trunc), segs + [origin[0], origin[1]] * 2)
    n_partial = 0
    for k in range(len(segs)):
        ref, ref_len = _brute_segment_sum(dt3, segs[k], bins[k], trunc)
        assert costs[k] == pytest.approx(ref, rel=1e-4, abs=1e-2), (k, segs[k], bins[k])
        assert lengths[k] == pytest.approx(ref_len)
        inside = (0 <= segs[k, [0, 2]]).all() and (segs[k, [0, 2]] < w).all() \
            and (0 <= segs[k, [1, 3]]).all() and (segs[k, [1, 3]] < h).all()
        n_partial += not inside
    assert n_partial > 50  # the clipping path is exercised


def test_idt3_is_cumulative_sum_along_each_bin_direction():
    rng = np.random.default_rng(3)
    n, h, w = 12, 9, 11
    dt3 = (rng.random((n, h, w)) * 30).astype(np.float32)
    idt3 = ch.integral_images(dt3)
    x_major, slope, offsets = ch.minor_offsets(n, h, w)
    for i in range(n):
        for y in range(h):
            for x in range(w):
                # walk back along the line until leaving the tensor
                total, (mx, mn) = 0.0, ((x, y) if x_major[i] else (y, x))
                base = mn - offsets[i, mx]
                for m in range(mx, -1, -1):
                    nn = base + offsets[i, m]
                    if not (0 <= nn < (h if x_major[i] else w)):
                        break
                    total += dt3[i, nn, m] if x_major[i] else dt3[i, m, nn]
                assert idt3[i, y, x] == pytest.approx(total, rel=1e-5)


def test_segment_cost_separates_true_edge_from_shifted_edge():
    img = _rect_image()
    T = ch.build_tensors(img, (10, 5, 150, 115))
    edge = np.array([[30.0, 25.0, 120.0, 25.0], [120, 25, 120, 85], [120, 85, 30, 85], [30, 85, 30, 25]])
    c0, l0 = ch.segment_costs(T, edge)
    c5, l5 = ch.segment_costs(T, edge + [0, 5, 0, 5])
    on = ch.template_cost(c0, l0, T.truncate_px)
    off = ch.template_cost(c5, l5, T.truncate_px)
    assert on < 0.05
    assert off > 2 * on and off > 0.05
    # on the edge pixels, an orientation k bins away costs the penalty d·k (until truncation)
    u, v = np.arange(40, 110, 5.0), np.full(14, 25.0)
    right = ch.sample_tensor(T.dt3, T.origin, u, v, np.full(14, (0 + 0.5) * np.pi / 60))
    wrong = ch.sample_tensor(T.dt3, T.origin, u, v, np.full(14, (15 + 0.5) * np.pi / 60))
    assert right.max() < 1.5
    assert wrong.min() > 15 * T.penalty_px_per_bin - 1.5


def test_smoothing_and_sampling_conventions():
    rng = np.random.default_rng(5)
    n = 60
    dt3 = (rng.random((n, 6, 8)) * 30).astype(np.float32)
    sm = ch.smooth_orientation(dt3)
    np.testing.assert_allclose(sm[0], 0.25 * dt3[n - 1] + 0.5 * dt3[0] + 0.25 * dt3[1], rtol=1e-6)
    origin = (10, 20)
    centres = (np.arange(n) + 0.5) * np.pi / n
    # at a pixel and a bin centre: the tensor value; between bins N-1 and 0: linear, cyclic
    v = ch.sample_tensor(dt3, origin, [13.0], [22.0], [centres[7]])
    assert v[0] == pytest.approx(dt3[7, 2, 3], rel=1e-5)
    v = ch.sample_tensor(dt3, origin, [13.0], [22.0], [0.0])  # halfway between centres N-1 and 0
    assert v[0] == pytest.approx(0.5 * (dt3[n - 1, 2, 3] + dt3[0, 2, 3]), rel=1e-5)
    v = ch.sample_tensor(dt3, origin, [13.5], [22.0], [centres[7] + np.pi])  # direction mod π
    assert v[0] == pytest.approx(0.5 * (dt3[7, 2, 3] + dt3[7, 2, 4]), rel=1e-5)
    assert ch.sample_tensor(dt3, origin, [0.0], [0.0], [0.0])[0] == 30.0  # off the tensor
    # D2CO normals: the normal of a horizontal edge is vertical → bin of direction 0
    assert ch.direction_bin(ch.normal_to_direction(np.pi / 2)) == 0


def test_build_tensors_roi_is_crop_of_frame_coordinates():
    img = _rect_image()
    T = ch.build_tensors(img, (20, 15, 130, 95), penalty_px_per_bin=0.5)
    assert T.dt3.shape == (60, 80, 110) and T.origin == (20, 15) and T.box == (20, 15, 130, 95)
    assert T.dt3_smooth.shape == T.dt3.shape and T.idt3.dtype == np.float32
    assert set(T.timings_ms) == {"edge", "dist", "rec", "integ", "smth", "total"}
    assert T.nbytes["dt3"] == T.dt3.nbytes
    # the rectangle's top edge (frame y = 25) is at tensor row 10; bin 0 distance there ≈ 0
    horiz = ch.direction_bin(0.0)
    assert T.dt3[horiz, 10, 50 - 20] < 1.5
    assert T.dt3[horiz, 10 + 20, 50 - 20] > 10
    assert (T.segments[:, [0, 2]] >= 20).all() and (T.segments[:, [1, 3]] >= 15).all()


def test_segment_tensors_equal_build_tensors_on_its_segments_and_ignore_far_segments():
    img = _rect_image()
    full = ch.build_tensors(img, None, smooth=False)
    got = ch.segment_tensors(full.segments, (0, 0, img.shape[1], img.shape[0]))
    np.testing.assert_array_equal(got.dt3, full.dt3)
    np.testing.assert_array_equal(got.idt3, full.idt3)
    # a segment beyond the truncation reach of the box changes nothing (and does not fail)
    far = np.vstack([full.segments, [[400.0, 10.0, 450.0, 12.0]]]).astype(np.float32)
    np.testing.assert_array_equal(ch.segment_tensors(far, (0, 0, 160, 120)).dt3, full.dt3)
    # a sub-box: frame-pixel origin, exact farther than the truncation reach inside the box
    sub = ch.segment_tensors(full.segments, (40, 30, 150, 110))
    assert sub.origin == (40, 30) and sub.dt3.shape == (60, 80, 110)
    r = 32
    np.testing.assert_array_equal(sub.dt3[:, r:80 - r, r:110 - r], full.dt3[:, 30 + r:110 - r, 40 + r:150 - r])


def _random_segments(rng, n, lo, hi, max_len):
    p = rng.uniform(lo, hi, (n, 2))
    ang = rng.uniform(-math.pi, math.pi, n)
    L = rng.uniform(0, max_len, n)
    return np.c_[p, p + L[:, None] * np.c_[np.cos(ang), np.sin(ang)]]


@pytest.mark.parametrize("shifts", [[(0, 0), (2, -4), (-6, 6), (4, 0)], [(0.5, -1.25), (3.7, 2.2)]])
def test_shift_costs_equal_segment_costs_of_each_shifted_template(shifts):
    # the selection's one-call search (integer-shift and general kernels) against
    # segment_costs + template_cost of every template at every shift
    rng = np.random.default_rng(11)
    n, h, w, trunc = 60, 70, 90, 30.0
    dt3 = ch.orientation_recursion((rng.random((n, h, w)) * trunc).astype(np.float32), 0.5)
    T = (ch.integral_images(dt3), (300, 200), trunc)
    temps = [_random_segments(rng, int(rng.integers(0, 30)), [290, 190], [400, 280], 40) for _ in range(7)]
    temps[3] = np.zeros((0, 4))  # a template with no segment: NaN everywhere
    starts = np.r_[0, np.cumsum([len(t) for t in temps])]
    shifts = np.array(shifts, float)
    got = ch.shift_costs(T, np.concatenate(temps), starts, shifts)
    assert got.shape == (len(temps), len(shifts)) and np.isnan(got[3]).all()
    for t, segs in enumerate(temps):
        for j, (du, dv) in enumerate(shifts):
            if len(segs) == 0:
                continue
            c, L = ch.segment_costs(T, segs + [du, dv, du, dv])
            assert got[t, j] == pytest.approx(ch.template_cost(c, L, trunc), rel=1e-12, abs=1e-12)
    if np.array_equal(shifts, np.round(shifts)):
        general = ch.shift_costs(T, np.concatenate(temps), starts, shifts, integer_path=False)
        np.testing.assert_allclose(got, general, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("d", [0.5, 0.314, 1.7])
def test_direct_segment_costs_equal_the_tensor_route(d):
    # the selection's backward cost evaluates DT3 at the query pixels only; it must equal
    # segment_costs on segment_tensors (exact Euclidean DT), up to float32 rounding there
    rng = np.random.default_rng(int(d * 1000))
    for trial in range(6):
        edges = _random_segments(rng, int(rng.integers(1, 120)), -20, 200, 50)
        query = _random_segments(rng, int(rng.integers(1, 60)), -10, 190, 70)
        box = (int(rng.integers(-30, 5)), int(rng.integers(-30, 5)), int(rng.integers(140, 230)), int(rng.integers(140, 230)))
        ref = ch.segment_tensors(edges, box, penalty_px_per_bin=d)
        c0, l0 = ch.segment_costs(ref, query)
        c1, l1 = ch.segment_costs_direct(edges, box, query, penalty_px_per_bin=d)
        np.testing.assert_array_equal(l1, l0)
        err = np.abs(c1 - c0) / (30.0 * np.maximum(l0, 1.0))  # per px of segment, in units of the truncation
        assert err.max(initial=0.0) < 1e-5, (trial, err.max())
    # edge pixels are those edge_windows draws: a bin's pixels, all segments of it
    segs = _random_segments(rng, 40, 0, 100, 30).astype(np.float32)
    ex, ey, start, gbin, pbox = ch.raster_segments(segs, (100, 100), 60)
    wins = ch.edge_windows(segs, (100, 100), 60, 30.0)
    ref = {(b, int(y) + y0, int(x) + x0) for b, (x0, y0, _, _), win in wins for y, x in zip(*np.nonzero(win == 0))}
    got = {(int(gbin[g]), int(ey[p]), int(ex[p])) for g in range(len(gbin)) for p in range(start[g], start[g + 1])}
    assert got == ref
    assert all((pbox[g, 0] <= ex[start[g]:start[g + 1]]).all() and (ex[start[g]:start[g + 1]] <= pbox[g, 2]).all()
               for g in range(len(gbin)))


def test_float16_storage_conversions_are_exact():
    rng = np.random.default_rng(5)
    dt3 = ch.orientation_recursion((rng.random((60, 23, 31)) * 30).astype(np.float32), 0.5)
    dt3[:, 0, :5] = [0.0, 30.0, 6.1e-5, 3e-6, 29.99]  # zero, truncation, subnormal halves
    d16, s16 = ch.float16_tensors(dt3)
    assert d16.dtype == s16.dtype == np.float16
    np.testing.assert_array_equal(d16.view(np.uint16), dt3.astype(np.float16).view(np.uint16))
    np.testing.assert_array_equal(s16.view(np.uint16), ch.smooth_orientation(dt3).astype(np.float16).view(np.uint16))
    d16b, s32 = ch.float16_tensors(dt3, smooth_float32=True)
    np.testing.assert_array_equal(d16b.view(np.uint16), d16.view(np.uint16))
    assert s32.dtype == np.float32
    np.testing.assert_array_equal(s32, ch.smooth_orientation(dt3))
    # every 97th float32 bit pattern (not NaN) rounds as numpy rounds
    u = np.arange(3, 1 << 32, 9973, dtype=np.uint64).astype(np.uint32)
    f = u.view(np.float32)
    f = f[~np.isnan(f)]
    with np.errstate(over="ignore"):
        ref = f.astype(np.float16)
    out = np.empty((3, len(f)), np.uint16)
    row = np.empty(len(f), np.float32)
    ch._smooth_f16_kernel(np.ascontiguousarray(np.stack([f, f, f])).view(np.uint32), row, row.view(np.uint32),
                          out, np.empty((3, len(f)), np.uint16))
    np.testing.assert_array_equal(out[1], ref.view(np.uint16))
    # IDT3 of the stored float16 DT3 = IDT3 of its float32 values
    np.testing.assert_array_equal(ch.integral_images(d16), ch.integral_images(d16.astype(np.float32)))


@pytest.mark.parametrize("penalty", [0.5, 1e-6])
def test_stored_tensors_are_build_tensors_bits(penalty):
    """The fused stored form (tensors stage) = build_tensors' tensors cast, bit for bit, in every
    store mode, for an ROI and the whole frame; a 1e-6 px/bin penalty makes float16
    subnormals (DT3 of 1e-6..3e-5 px), whose residuals need the int32 fallback."""
    img = _rect_image()
    rng = np.random.default_rng(3)
    img = np.clip(img.astype(float) + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
    for box in [(10, 5, 97, 71), None]:
        ref = ch.build_tensors(img, box, penalty_px_per_bin=penalty)
        bits = lambda a: a.view(np.uint32 if a.dtype == np.float32 else np.uint16).tobytes()  # noqa: E731
        for store in ("float32", "float16", "residual"):
            S = ch.stored_tensors(img, box, penalty_px_per_bin=penalty, store=store)
            assert S.origin == ref.origin and S.box == ref.box and S.idt3 is None
            np.testing.assert_array_equal(S.segments, ref.segments)
            assert S.dt3.dtype == np.float16 and bits(S.dt3) == bits(ref.dt3.astype(np.float16))
            if store == "float32":
                assert S.dt3_smooth.dtype == np.float32 and bits(S.dt3_smooth) == bits(ref.dt3_smooth)
            elif store == "float16":
                assert bits(S.dt3_smooth) == bits(ref.dt3_smooth.astype(np.float16))
            else:
                assert S.dt3_smooth is None
                assert S.dt3_res.dtype == (np.int16 if penalty == 0.5 else np.int32)
                assert bits(ch.dt3_from_residual(S.dt3, S.dt3_res)) == bits(ref.dt3)
                assert bits(ch.smooth_from_residual(S.dt3, S.dt3_res)) == bits(ref.dt3_smooth)
            assert set(S.cpu_ms) == set(ref.cpu_ms) and S.cpu_ms["total"] >= S.cpu_ms["rec"] > 0
    if penalty == 0.5:
        with pytest.raises(ValueError):
            ch.stored_tensors(img, None, store="int8")
        with pytest.raises(ValueError):
            ch.dt3_from_residual(S.dt3, S.dt3_res[:, :-1])


@pytest.mark.parametrize("penalty,mask", [(0.5, "precise"), (1e-6, "precise"), (0.314, 5)])
def test_dt3_from_windows_gives_the_stored_tensors_bits(penalty, mask):
    """store="windows" keeps only the per-bin DT windows; dt3_from_windows rebuilds from them the
    float16 DT3 and the float32 smoothed DT3 of build_tensors bit for bit (the same kernel), for
    an ROI and the whole frame, a non-dyadic penalty, the 5x5 mask, and float16 subnormals (1e-6)."""
    img = _rect_image()
    rng = np.random.default_rng(3)
    img = np.clip(img.astype(float) + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
    bits = lambda a: a.view(np.uint32 if a.dtype == np.float32 else np.uint16).tobytes()  # noqa: E731
    for box in [(10, 5, 97, 71), None]:
        ref = ch.build_tensors(img, box, penalty_px_per_bin=penalty, dt_mask=mask)
        W = ch.stored_tensors(img, box, penalty_px_per_bin=penalty, dt_mask=mask, store="windows")
        assert W.dt3 is None and W.dt3_smooth is None and W.dt3_res is None and W.idt3 is None
        assert W.box == ref.box and W.windows_shape == ref.dt3.shape and W.n_bins == 60
        np.testing.assert_array_equal(W.segments, ref.segments)
        m = W.dt_windows_meta
        assert W.dt_windows.dtype == np.float32 and m.dtype == np.int32 and len(m) > 0
        assert W.dt_windows.size == ((m[:, 3] - m[:, 1]) * (m[:, 4] - m[:, 2])).sum() < 0.6 * ref.dt3.size
        assert W.dt_windows.max() <= 30.0
        args = (W.dt_windows, m, W.windows_shape, 30.0, penalty)
        d16 = ch.dt3_from_windows(*args, out="float16")
        assert d16.dtype == np.float16 and bits(d16) == bits(ref.dt3.astype(np.float16))
        s = ch.dt3_from_windows(*args, out="smooth")
        assert s.dtype == np.float32 and bits(s) == bits(ref.dt3_smooth)
    with pytest.raises(ValueError):
        ch.dt3_from_windows(W.dt_windows[:-1], *args[1:])
    bad = m.copy()
    bad[0, [1, 2, 3, 4]] = bad[0, [3, 4, 1, 2]]     # x1 < x0 and y1 < y0: the same element count
    with pytest.raises(ValueError):
        ch.dt3_from_windows(W.dt_windows, bad, *args[2:])
    bad = m.copy()
    bad[0, 0] = 60                                   # a bin outside the tensor
    with pytest.raises(ValueError):
        ch.dt3_from_windows(W.dt_windows, bad, *args[2:])
    with pytest.raises(ValueError):
        ch.dt3_from_windows(*args, out="int8")


@numba.njit
def _fast_vs_exact(u):
    out = np.zeros(3, np.int64)  # compared, mismatching, outside the fast range
    for k in range(u.shape[0]):
        hb, back, other = ch._f16_fast(u[k])
        if other:
            out[2] += 1
            continue
        out[0] += 1
        if hb != ch._f16_bits(u[k]) or back != ch._F16_TABLE_BITS[ch._f16_bits(u[k])]:
            out[1] += 1
    return out


def test_branchless_float16_conversion_equals_the_exact_one():
    # every 9973rd float32 bit pattern and the neighbours of every float16 rounding boundary
    u = np.arange(3, 1 << 32, 9973, dtype=np.uint64).astype(np.uint32)
    h = np.arange(0, 0x7C00, dtype=np.uint32)
    mids = ((h.astype(np.uint64) << 13) + 0x38000000 + 0x1000).astype(np.uint32)  # halfway points
    u = np.concatenate([u, mids, mids - 1, mids + 1, mids | 0x80000000, np.uint32([0, 0x80000000])])
    u = u[~np.isnan(u.view(np.float32))]
    n, bad, other = _fast_vs_exact(u)
    assert bad == 0 and n > 0.4 * len(u) and other > 0
