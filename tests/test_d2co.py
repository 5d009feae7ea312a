"""Tests of lampflow.d2co: tensor lookup, analytic Jacobians, refinement and score (paper §3.4).

The frames here are drawn with OpenCV from a known pose (a flat luminaire: bright
emitter inside a darker housing on a grey ceiling, blurred, with sensor noise), so every
assertion is against exact ground truth; the DT3 tensors come from lampflow.chamfer
(LSD edges, the project's builder). Rendered-mesh frames are in tests/test_refinement.py.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lampflow import chamfer
from lampflow.camera import Camera
from lampflow.d2co import (DistanceTensor, EdgeMap, ImageGradient, SegmentSet, _associate,
                           _edge_coverage_dt, _project_compiled, _project_local, edge_coverage,
                           polish_pose, project_and_score, project_edges, refine_pose,
                           region_edge_pixels, saturation_shoulder, score_points, score_pose)
from lampflow.transforms import make_pose, rotation_angle_deg

CAM = Camera(K=np.array([[620.0, 0, 400], [0, 620.0, 300], [0, 0, 1]]), width=800, height=600,
             dist=np.array([-0.05, 0.01, 0.0, 0.0, 0.0]))


def rect_edges(length, width, step=0.0015):
    """Points and unit edge directions along a rectangle's outline (z = 0, frame O)."""
    c = np.array([[length, width], [-length, width], [-length, -width], [length, -width]]) / 2
    c = np.c_[c, np.zeros(4)]
    pts, dirs = [], []
    for i in range(4):
        a, b = c[i], c[(i + 1) % 4]
        n = max(int(np.linalg.norm(b - a) / step), 2)
        s = np.linspace(0, 1, n, endpoint=False)[:, None]
        pts.append(a + s * (b - a))
        dirs.append(np.repeat(((b - a) / np.linalg.norm(b - a))[None], n, 0))
    return np.concatenate(pts), np.concatenate(dirs)


def lamp_edges(emitter=(0.58, 0.16), housing=(0.70, 0.26)):
    pe, de = rect_edges(*emitter)
    ph, dh = rect_edges(*housing)
    return np.concatenate([pe, ph]), np.concatenate([de, dh])


def draw_frame(T_C_O, emitter=(0.58, 0.16), housing=(0.70, 0.26), seed=0, ss=8):
    """A greyscale frame of a flat lamp at pose T_C_O (camera with distortion).

    Drawn ``ss``× supersampled and area-averaged down, so polygon edges land where the
    projection puts them (pixel centres at integer coordinates) to a few hundredths of a px.
    """
    big = np.full((CAM.height * ss, CAM.width * ss), 150, np.uint8)

    def poly(size, value):
        p, _ = rect_edges(*size, step=0.005)
        uv = (CAM.project(T_C_O, p) + 0.5) * ss - 0.5
        cv2.fillPoly(big, [np.round(uv * 16).astype(np.int32)], int(value), cv2.LINE_8, 4)

    poly(housing, 60)
    poly(emitter, 250)
    img = cv2.resize(big, (CAM.width, CAM.height), interpolation=cv2.INTER_AREA).astype(float)
    img = cv2.GaussianBlur(img, (0, 0), 0.7)
    noise = np.random.default_rng(seed).normal(0, 2.0, img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def true_pose(yaw_deg=25.0, tilt_deg=35.0, t=(0.25, -0.15, 2.6)):
    # Lamp +z (emission) points back at the camera, i.e. R_C_O ≈ 180° about x, then tilt/yaw.
    R = (Rotation.from_euler("x", 180 - tilt_deg, degrees=True)
         * Rotation.from_euler("z", yaw_deg, degrees=True))
    return make_pose(R, t)


def tensor_for(img, T, margin=60):
    P, D = lamp_edges()
    uv = CAM.project(T, P)
    x0, y0 = np.floor(uv.min(0) - margin).astype(int)
    x1, y1 = np.ceil(uv.max(0) + margin).astype(int)
    tens = chamfer.build_tensors(img, (x0, y0, x1, y1), penalty_px_per_bin=6 * np.pi / 60)
    return tens, DistanceTensor(tens.dt3_smooth, x0=tens.origin[0], y0=tens.origin[1])


def perturb(T, rng, rot_deg, trans_m):
    dR = Rotation.from_rotvec(rng.normal(size=3) * np.radians(rot_deg)).as_matrix()
    Tp = T.copy()
    Tp[:3, :3] = dR @ T[:3, :3]
    Tp[:3, 3] += rng.normal(size=3) * trans_m
    return Tp


def test_sample_matches_chamfer_and_its_slopes_are_derivatives():
    T = true_pose()
    img = draw_frame(T)
    tens, dt = tensor_for(img, T)
    rng = np.random.default_rng(1)
    x0, y0, x1, y1 = tens.box
    u = rng.uniform(x0 - 5, x1 + 5, 2000)
    v = rng.uniform(y0 - 5, y1 + 5, 2000)
    th = rng.uniform(-np.pi, np.pi, 2000)
    val, du, dv, dth = dt.sample(u, v, th)
    ref = chamfer.sample_tensor(tens.dt3_smooth, tens.origin, u, v, th, tens.truncate_px)
    np.testing.assert_allclose(val, ref, atol=1e-4)
    # slopes against central differences, away from the piecewise-linear kinks
    h = 1e-4
    ok = ((np.abs(np.mod(u - x0, 1) - 0.5) < 0.4) & (np.abs(np.mod(v - y0, 1) - 0.5) < 0.4)
          & (np.abs(np.mod(np.mod(th, np.pi) * 60 / np.pi - 0.5, 1) - 0.5) < 0.4))
    fd_u = (dt.sample(u + h, v, th)[0] - dt.sample(u - h, v, th)[0]) / (2 * h)
    fd_v = (dt.sample(u, v + h, th)[0] - dt.sample(u, v - h, th)[0]) / (2 * h)
    fd_t = (dt.sample(u, v, th + h)[0] - dt.sample(u, v, th - h)[0]) / (2 * h)
    np.testing.assert_allclose(du[ok], fd_u[ok], atol=1e-3)
    np.testing.assert_allclose(dv[ok], fd_v[ok], atol=1e-3)
    np.testing.assert_allclose(dth[ok], fd_t[ok], atol=1e-2)
    assert np.any(np.abs(dth[ok]) > 1)  # the orientation slope is really exercised


def test_projection_jacobian_matches_finite_differences():
    T = true_pose()
    P, D = lamp_edges()
    P, D = P[::50], D[::50]
    Q, Qd = P @ T[:3, :3].T, (P + 0.01 * D) @ T[:3, :3].T
    x = np.r_[0.01, -0.02, 0.015, T[:3, 3]]
    uv, th, J_uv, J_th = _project_local(CAM, x[:3], x[3:], Q, Qd)
    for k in range(6):
        e = np.zeros(6)
        e[k] = 1e-6
        uvp, thp, _, _ = _project_local(CAM, (x + e)[:3], (x + e)[3:], Q, Qd, jacobian=False)
        uvm, thm, _, _ = _project_local(CAM, (x - e)[:3], (x - e)[3:], Q, Qd, jacobian=False)
        np.testing.assert_allclose(J_uv[:, :, k], (uvp - uvm) / 2e-6, rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(J_th[:, k], np.angle(np.exp(1j * (thp - thm))) / 2e-6,
                                   rtol=1e-3, atol=1e-4)
    # the projected edge direction agrees with the image of the edge itself
    uv2 = CAM.project(T, P + 0.002 * D)
    uv1, th1 = project_edges(CAM, T[:3, :3], T[:3, 3], P, D)
    d = uv2 - uv1
    np.testing.assert_allclose(np.cos(th1 - np.arctan2(d[:, 1], d[:, 0])), 1, atol=1e-3)


@pytest.mark.parametrize("dist", [
    [-0.05, 0.01, 0.001, -0.002, 0.003],                                   # k1 k2 p1 p2 k3
    [-0.2, 0.05, 0.001, -0.002, 0.01, 0.02, -0.01, 0.005],                 # + rational k4..k6
    [-0.2, 0.05, 0.001, -0.002, 0.01, 0.02, -0.01, 0.005, 0.001, -0.002, 0.003, 0.0005],  # + thin prism
])
def test_compiled_projection_matches_opencv(dist):
    """The optimizer's compiled projection (values, edge angles and analytic Jacobian)
    against cv2.projectPoints: its rvec derivative at rvec = 0 of the rotated points is
    exactly the left-multiplied small rotation the compiled optimizer linearises."""
    cam = Camera(K=np.array([[620.0, 0, 400], [0, 610.0, 300], [0, 0, 1]]), width=800, height=600,
                 dist=np.array(dist))
    rng = np.random.default_rng(3)
    R = Rotation.from_euler("xyz", [165, 12, 35], degrees=True).as_matrix()
    t = np.array([0.3, -0.2, 2.5])
    P = rng.uniform(-0.6, 0.6, (400, 3))
    D = rng.normal(size=(400, 3))
    D /= np.linalg.norm(D, axis=1)[:, None]
    Pd = P + 0.01 * D
    uv, th, J_uv, J_th = _project_compiled(cam, R, t, P, Pd)
    rvec, _ = cv2.Rodrigues(R)
    ref_uv, _ = cv2.projectPoints(P.reshape(-1, 1, 3), rvec, t, cam.K, cam.dist)
    np.testing.assert_allclose(uv, ref_uv.reshape(-1, 2), atol=1e-8)
    uv0, th0, J_uv0, J_th0 = _project_local(cam, np.zeros(3), t, P @ R.T, Pd @ R.T)
    np.testing.assert_allclose(uv, uv0, atol=1e-8)
    np.testing.assert_allclose(np.angle(np.exp(1j * (th - th0))), 0, atol=1e-9)
    np.testing.assert_allclose(J_uv, J_uv0, rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(J_th, J_th0, rtol=1e-9, atol=1e-9)
    assert np.abs(J_uv[:, :, :3]).max() > 100  # rotation columns are exercised (px/rad)


def rendered_case(seed: int):
    """Seed's rendered lamp: its true pose, distance tensor and the rng of its perturbed starts."""
    T = true_pose(yaw_deg=20 + 30 * seed, tilt_deg=30 + 10 * seed, t=(0.2, -0.1, 2.4 + 0.4 * seed))
    _, dt = tensor_for(draw_frame(T, seed=seed), T)
    return T, dt, np.random.default_rng(100 + seed)


def test_compiled_optimizer_reaches_the_scipy_minimum():
    """scipy's least_squares (trf, Huber, t_z bound) is the reference: from the same
    perturbed starts the compiled trust-region optimizer ends at the same cost and pose
    (it follows trf's steps: same model, scaling, radius rules and tolerances)."""
    P, D = lamp_edges()
    rel, d_t, d_r, n_moved = [], [], [], 0
    for seed in range(3):
        T, dt, rng = rendered_case(seed)
        for _ in range(3):
            T0 = perturb(T, rng, rot_deg=2.0, trans_m=0.02)
            a = refine_pose(dt, CAM, T0, lambda _T: (0, P, D), max_iterations=50, optimizer="lm")
            b = refine_pose(dt, CAM, T0, lambda _T: (0, P, D), max_iterations=50, optimizer="scipy")
            rel.append(abs(a.cost - b.cost) / b.cost)
            d_t.append(np.linalg.norm(a.T_C_O[:3, 3] - b.T_C_O[:3, 3]))
            d_r.append(rotation_angle_deg(a.T_C_O[:3, :3], b.T_C_O[:3, :3]))
            n_moved += b.cost < 0.6  # started several px off (cost ≫ the minimum's)
    assert n_moved >= 7
    # measured: cost within 0.25 %, pose within 4 mm (depth: weakly observable) / 0.2°,
    # half of the runs identical to 0.1 mm
    assert max(rel) < 0.005, rel
    assert np.median(d_t) < 0.0005 and max(d_t) < 0.006, d_t
    assert np.median(d_r) < 0.03 and max(d_r) < 0.3, d_r


def test_compiled_optimizer_honours_the_depth_bound():
    """The cheirality bound t_z ≥ min_depth_m: a lamp at 1.00 m refined from 1.06 m ends
    at its depth without the bound and on the bound (1.03 m) with it — in both optimizers."""
    T = true_pose(t=(0.05, 0.0, 1.0))
    _, dt = tensor_for(draw_frame(T), T)
    P, D = lamp_edges()
    T0 = T.copy()
    T0[2, 3] = 1.06
    for opt in ("lm", "scipy"):
        free = refine_pose(dt, CAM, T0, lambda _T: (0, P, D), min_depth_m=0.1, optimizer=opt)
        assert abs(free.T_C_O[2, 3] - 1.0) < 0.005
        bound = refine_pose(dt, CAM, T0, lambda _T: (0, P, D), min_depth_m=1.03, optimizer=opt)
        assert 1.03 - 1e-12 <= bound.T_C_O[2, 3] < 1.031


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_refinement_converges_back_from_perturbed_pose(seed):
    T, dt, rng = rendered_case(seed)
    P, D = lamp_edges()
    n_ok = 0
    for _ in range(4):
        T0 = perturb(T, rng, rot_deg=2.0, trans_m=0.02)
        res = refine_pose(dt, CAM, T0, lambda _T: (0, P, D), max_iterations=50)
        e_t = np.linalg.norm(res.T_C_O[:3, 3] - T[:3, 3])
        e_r = min(rotation_angle_deg(res.T_C_O[:3, :3], T[:3, :3] @ S)
                  for S in (np.eye(3), np.diag([-1.0, -1, 1])))
        assert res.iterations <= 50
        # a flat lamp's depth is weakly observable (DT3 is flat to ~1 % in scale): 2 cm
        if e_t < 0.02 and e_r < 1.0:
            n_ok += 1
    assert n_ok >= 3


def test_stopping_on_motion_ends_fits_early_at_the_same_pose():
    """``stop_motion_px``: a round that moves no template point by more than 0.02 px ends the
    fit as converged. From the perturbed starts of the convergence test it never takes more
    iterations than scipy's tolerances alone, and ends where they end: measured median
    0.007 mm / 0.000°, worst 1.4 mm / 0.07° (a flat lamp's depth, which the DT3 barely
    constrains, creeps on by a fraction of a pixel per round)."""
    P, D = lamp_edges()
    its, d_t, d_r = {"cap": [], "stop": []}, [], []
    for seed in range(3):
        T, dt, rng = rendered_case(seed)
        for _ in range(4):
            T0 = perturb(T, rng, rot_deg=2.0, trans_m=0.02)
            a = refine_pose(dt, CAM, T0, lambda _T: (0, P, D), max_iterations=100)
            b = refine_pose(dt, CAM, T0, lambda _T: (0, P, D), max_iterations=100, stop_motion_px=0.02)
            assert b.converged and b.iterations <= a.iterations
            its["cap"].append(a.iterations)
            its["stop"].append(b.iterations)
            d_t.append(np.linalg.norm(a.T_C_O[:3, 3] - b.T_C_O[:3, 3]))
            d_r.append(rotation_angle_deg(a.T_C_O[:3, :3], b.T_C_O[:3, :3]))
    assert sum(its["stop"]) < 0.95 * sum(its["cap"]), its
    assert np.median(d_t) < 1e-4 and np.median(d_r) < 0.01, (d_t, d_r)
    assert max(d_t) < 0.003 and max(d_r) < 0.15, (d_t, d_r)


def test_refine_in_rounds_continues_exactly():
    """``max_rounds`` (the early phase of the stage's early rejection): one round, then
    refining on from its result, gives the very pose and iteration count of one call."""
    P, D = lamp_edges()
    T = true_pose()
    _, dt = tensor_for(draw_frame(T), T)
    rng = np.random.default_rng(3)
    for _ in range(3):
        T0 = perturb(T, rng, rot_deg=2.0, trans_m=0.03)
        full = refine_pose(dt, CAM, T0, lambda _T: (0, P, D), max_iterations=100, stop_motion_px=0.02)
        one = refine_pose(dt, CAM, T0, lambda _T: (0, P, D), max_iterations=100, stop_motion_px=0.02,
                          max_rounds=1)
        assert one.iterations <= 10 < full.iterations
        rest = refine_pose(dt, CAM, one.T_C_O, lambda _T: (0, P, D), stop_motion_px=0.02,
                           max_iterations=100 - one.iterations)
        np.testing.assert_array_equal(rest.T_C_O, full.T_C_O)
        assert rest.iterations + one.iterations == full.iterations


def test_score_true_pose_beats_wrong_model_and_wrong_pose():
    T = true_pose()
    img = draw_frame(T)
    grad = ImageGradient.from_image(img)
    _, dt = tensor_for(img, T)
    P, D = lamp_edges()
    s_true = score_pose(grad, CAM, T, P, D)
    assert s_true > 0.85
    # a pose 1.5 cm off scores clearly lower
    T_off = T.copy()
    T_off[:3, 3] += [0.015, 0.0, 0.0]
    assert score_pose(grad, CAM, T_off, P, D) < s_true - 0.2
    # a wrong model (twice as long), refined from the true pose, stays below the true one
    Pw, Dw = lamp_edges(emitter=(1.16, 0.16), housing=(1.20, 0.20))
    res = refine_pose(dt, CAM, T, lambda _T: (0, Pw, Dw))
    assert score_pose(grad, CAM, res.T_C_O, Pw, Dw) < s_true - 0.2


def test_compiled_scoring_pass_equals_project_edges_and_score_points():
    # the one-pass φ (stages/refinement.py self_eval) against the two-pass numpy/OpenCV path,
    # on a rendered frame, at poses on, near and off the lamp, part of it off the image
    T = true_pose()
    img = draw_frame(T)
    grad = ImageGradient.from_image(img)
    P, D = lamp_edges()
    rng = np.random.default_rng(3)
    idx = np.sort(rng.choice(len(P), len(P) // 2, replace=False))
    T_edge = T.copy()
    T_edge[:3, 3] += [1.2, 0.0, 0.0]  # lamp partly beyond the right border
    for Tq in (T, perturb(T, rng, 1.0, 0.01), perturb(T, rng, 4.0, 0.05), T_edge):
        for sel in (None, idx):
            Ps, Ds = (P, D) if sel is None else (P[sel], D[sel])
            uv, th = project_edges(CAM, Tq[:3, :3], Tq[:3, 3], Ps, Ds)
            s_ref = score_points(grad, uv, th, grad_threshold=0.02, offimage_score=0.6)
            phi, uv2, th2 = project_and_score(grad, CAM, Tq, P, D, sel, grad_threshold=0.02,
                                              offimage_score=0.6)
            np.testing.assert_array_equal(uv2, uv)
            np.testing.assert_array_equal(th2, th)
            assert phi == pytest.approx(float(s_ref.mean()), abs=1e-6)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= CAM.width - 1)
    assert 0 < inside.sum() < len(uv)  # the last pose did put points off the image
    assert project_and_score(grad, CAM, T, P[:0], D[:0])[0] == 0.0


def test_score_rules_offimage_and_flat_regions():
    img = np.full((100, 120), 128, np.uint8)
    img[:, 60:] = 200  # one vertical edge at u ≈ 59.5
    grad = ImageGradient.from_image(img)
    uv = np.array([[59.5, 50], [10, 50], [-5, 50], [59.5, 500], [59.5, 20]])
    th = np.array([np.pi / 2, np.pi / 2, 0, 0, 0.0])  # vertical, vertical, -, -, horizontal
    s = score_points(grad, uv, th, grad_threshold=0.02, offimage_score=0.6)
    assert s[0] == pytest.approx(1.0, abs=1e-6)  # edge along the image edge
    assert s[1] == 0.0  # flat region: no gradient
    assert s[2] == 0.6 and s[3] == 0.6  # off-image
    assert s[4] == pytest.approx(0.0, abs=1e-6)  # orthogonal direction


def test_coverage_sees_a_smaller_model_that_fits_inside_the_lamp():
    """φ cannot tell the true lamp from a smaller model whose outline lies on part of the
    lamp's edges; the edge coverage's recall (image edges explained) can."""
    T = true_pose()
    img = draw_frame(T)
    grad = ImageGradient.from_image(img)
    edges = EdgeMap.from_image(img, grad)
    P, D = lamp_edges()
    # the "smaller model": only the halves of the true outlines with x > 0 (frame O)
    half = P[:, 0] > 0
    uv, th = project_edges(CAM, T[:3, :3], T[:3, 3], P, D)
    region = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(float)
    full = edge_coverage(edges, uv, th, region)
    part = edge_coverage(edges, uv[half], th[half], region)
    phi_full = score_points(grad, uv, th).mean()
    phi_part = score_points(grad, uv[half], th[half]).mean()
    assert abs(phi_full - phi_part) < 0.05            # φ: both fit equally well
    assert full.precision > 0.95 and part.precision > 0.95
    assert full.recall > 0.9 and part.recall < 0.7     # the half leaves image edges unexplained
    assert full.f > part.f + 0.15
    # a pose 1.5 cm off explains fewer edges in both directions
    T_off = T.copy()
    T_off[:3, 3] += [0.015, 0.0, 0.0]
    uv_o, th_o = project_edges(CAM, T_off[:3, :3], T_off[:3, 3], P, D)
    assert edge_coverage(edges, uv_o, th_o, region).f < full.f - 0.2


def test_coverage_window_scan_equals_the_distance_transform_definition():
    """edge_coverage (window scan over Canny pixels) gives exactly the per-bin distance
    transform result, for the true model, a partial one and a shifted pose, at several radii."""
    T = true_pose()
    img = draw_frame(T)
    edges = EdgeMap.from_image(img, ImageGradient.from_image(img))
    P, D = lamp_edges()
    uv, th = project_edges(CAM, T[:3, :3], T[:3, 3], P, D)
    region = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(float)
    pixels = region_edge_pixels(edges, region)
    assert len(pixels) > 500
    T_off = T.copy()
    T_off[:3, 3] += [0.01, -0.005, 0.0]
    uv_o, th_o = project_edges(CAM, T_off[:3, :3], T_off[:3, 3], P, D)
    half = P[:, 0] > 0
    n_differs = 0
    for u, t_ in ((uv, th), (uv[half], th[half]), (uv_o, th_o), (uv_o + [395.0, 0.0], th_o)):
        for radius in (1.0, 1.5, 2.0, 3.0):
            a = edge_coverage(edges, u, t_, region, radius, region_pixels=pixels)
            b = _edge_coverage_dt(edges, u, t_, region, radius)
            assert (a.precision, a.recall, a.n_edges) == (b.precision, b.recall, b.n_edges)
            assert a == edge_coverage(edges, u, t_, region, radius)
            n_differs += a.precision != 1.0
    assert n_differs > 4  # the cases are not all trivially perfect


# --------------------------------------------------------------------------------------
# Sub-pixel polish on the LSD segments, with the saturated emitter's outline taken at its
# saturation shoulder (lampflow.d2co.polish_pose / saturation_shoulder)

def draw_saturated_frame(T_C_O, emitter=(0.58, 0.16), housing=(0.70, 0.26), seed=0, ss=8,
                         emitter_radiance=7.0):
    """As :func:`draw_frame`, but in linear radiance (1 = saturation) with the emitter far
    above saturation, through the synthetic camera's own glare and sensor model
    (lampflow.synth.effects.bloom / sensor: clipped, halo of the over-exposed part)."""
    from lampflow.synth.effects import bloom, sensor
    big = np.full((CAM.height * ss, CAM.width * ss), 150 / 255, np.float32)

    def poly(size, value):
        p, _ = rect_edges(*size, step=0.005)
        uv = (CAM.project(T_C_O, p) + 0.5) * ss - 0.5
        cv2.fillPoly(big, [np.round(uv * 16).astype(np.int32)], float(value), cv2.LINE_8, 4)

    poly(housing, 60 / 255)
    poly(emitter, emitter_radiance)
    rad = cv2.resize(big, (CAM.width, CAM.height), interpolation=cv2.INTER_AREA)
    return sensor(bloom(rad), np.random.default_rng(seed))


def _outward_offsets(uv, th, T, targets):
    """Signed offsets (px) of ``targets`` from the points ``uv`` along their outward normals."""
    c = CAM.project(T, np.zeros((1, 3)))[0]
    n = np.stack([-np.sin(th), np.cos(th)], 1)
    n *= np.sign(np.sum(n * (uv - c), 1))[:, None]
    return np.sum((targets - uv) * n, 1)


def test_saturation_shoulder_finds_the_emitter_outline_that_lsd_misses_under_glare():
    T = true_pose()
    img = draw_saturated_frame(T)
    pe, de = rect_edges(0.58, 0.16)
    keep = np.ones(len(pe), bool)
    c = np.abs(pe[:, :2]) > np.array([0.58, 0.16]) / 2 - 0.01  # off the corners
    keep &= ~(c[:, 0] & c[:, 1])
    pe, de = pe[keep], de[keep]
    uv, th = project_edges(CAM, T[:3, :3], T[:3, 3], pe, de)
    ok, s, n = saturation_shoulder(img, uv, th)
    assert ok.mean() > 0.9
    c = CAM.project(T, np.zeros((1, 3)))[0]
    outward = np.sign(np.sum(n * (uv - c), 1))
    assert np.all(outward[ok] > 0)  # the bright side is the emitter's inside
    shoulder = np.median(s[ok])
    # LSD's step on the same edges: the nearest parallel segment's line
    segs = SegmentSet.from_array(chamfer.detect_segments(img), offset_px=0.125)
    idx = np.empty(len(pe), np.int64)
    _associate(uv, th, segs.a, segs.d, segs.n, segs.length, segs.angle, np.radians(10), 4.0, 1.0, idx)
    have = idx >= 0
    lsd = np.median(_outward_offsets(uv[have], th[have], T,
                                     uv[have] - np.sum((uv[have] - segs.a[idx[have]]) * segs.n[idx[have]], 1)[:, None]
                                     * segs.n[idx[have]]))
    assert have.mean() > 0.5
    # measured here: LSD +1.27 px, shoulder −0.56 px (the sensor's blur rounds the
    # shoulder inwards; on the demo survey's renders, whose glare also pushes the clipped
    # region out, the shoulder is at 0 … +0.4 px against LSD's +1.4 … +1.8 px)
    assert lsd > 1.0, lsd                  # the glare boundary lies well outside the outline
    assert abs(shoulder) < 0.75 and abs(shoulder) < 0.5 * lsd, (shoulder, lsd)


def test_polish_brings_the_refined_pose_closer_on_a_saturated_lamp():
    P, D = lamp_edges()
    rim = np.zeros(len(P), bool)
    rim[:len(rect_edges(0.58, 0.16)[0])] = True  # lamp_edges lists the emitter's first
    errs = {"d2co": [], "polish": []}
    for seed in range(3):
        T = true_pose(yaw_deg=20 + 30 * seed, tilt_deg=30 + 10 * seed, t=(0.2, -0.1, 2.4 + 0.4 * seed))
        img = draw_saturated_frame(T, seed=seed)
        tens, dt = tensor_for(img, T)
        segs = SegmentSet.from_array(tens.segments, offset_px=0.125)
        segs = segs.subset(segs.bright_side(img) < 240)  # the glare edge is not matched
        rng = np.random.default_rng(200 + seed)
        src = lambda _T, max_points=0: (0, P, D)  # noqa: E731
        for _ in range(3):
            T0 = perturb(T, rng, rot_deg=1.0, trans_m=0.01)
            res = refine_pose(dt, CAM, T0, src, max_iterations=50)
            pol = polish_pose(segs, CAM, res.T_C_O, src, max_points=len(P), image=img,
                              rim=lambda Q: rim[:len(Q)] if len(Q) == len(P) else np.zeros(len(Q), bool),
                              max_step_px=4.0)
            assert pol.n_associated >= 12
            errs["d2co"].append(np.linalg.norm(res.T_C_O[:3, 3] - T[:3, 3]))
            errs["polish"].append(np.linalg.norm(pol.T_C_O[:3, 3] - T[:3, 3]))
    d2co, polish = np.median(errs["d2co"]), np.median(errs["polish"])
    assert polish < 0.6 * d2co, (polish, d2co)
    assert polish < 0.01, polish


def test_polish_leaves_a_pose_alone_without_segments_or_far_off():
    T = true_pose()
    P, D = lamp_edges()
    src = lambda _T, max_points=0: (0, P, D)  # noqa: E731
    empty = SegmentSet.from_array(np.zeros((0, 4)))
    assert np.array_equal(polish_pose(empty, CAM, T, src).T_C_O, T)
    img = draw_frame(T)
    tens, _ = tensor_for(img, T)
    segs = SegmentSet.from_array(tens.segments)
    far = T.copy()
    far[:3, 3] += [0.05, 0.0, 0.0]  # ~12 px off: nothing within the 2 px gate
    out = polish_pose(segs, CAM, far, src)
    assert out.n_associated < 12 and np.array_equal(out.T_C_O, far)


def test_level_mounting_prior_pulls_a_wrong_roll_back_to_level():
    """The gravity prior (``R_W_C``, ``tilt_sigma_deg``): a level 1.23 m × 0.16 m lamp
    (model_1's emitter) at 3.5 m, started 4° rolled about its long axis, which the image
    barely constrains. Measured: without the prior D²CO ends 3.6° from level, with
    σ 0.5° 1.4–1.6° (scipy's, whose Huber loss also takes the prior: 2.1°), σ 0.25°
    0.6–0.75°. Without a camera rotation there is no prior: the same pose as σ = 0."""
    from lampflow.d2co import tilt_prior_matrix, world_tilt_deg
    EM, HO = (1.23, 0.16), (1.27, 0.20)
    P, D = lamp_edges(EM, HO)
    src = lambda _T, max_points=0: (0, P, D)  # noqa: E731
    T = true_pose(yaw_deg=20.0, tilt_deg=30.0, t=(0.2, -0.1, 3.5))
    R_W_C = (Rotation.from_euler("z", 25, degrees=True).as_matrix() @ np.diag([1.0, -1, -1])) @ T[:3, :3].T
    assert world_tilt_deg(T, R_W_C) < 1e-6  # the lamp hangs level
    img = draw_frame(T, emitter=EM, housing=HO)
    uv = CAM.project(T, P)
    (x0, y0), (x1, y1) = np.floor(uv.min(0) - 60).astype(int), np.ceil(uv.max(0) + 60).astype(int)
    tens = chamfer.build_tensors(img, (x0, y0, x1, y1), penalty_px_per_bin=6 * np.pi / 60)
    dt = DistanceTensor(tens.dt3_smooth, x0=tens.origin[0], y0=tens.origin[1])
    assert tilt_prior_matrix(None, 0.5).shape == (0, 3) and tilt_prior_matrix(R_W_C, 0.0).shape == (0, 3)
    for roll in (4.0, -4.0):
        T0 = T.copy()
        T0[:3, :3] = T[:3, :3] @ Rotation.from_euler("x", roll, degrees=True).as_matrix()
        tilt = {}
        for key, R, s, opt in (("none", None, 0.0, "lm"), ("nopose", None, 0.5, "lm"),
                               ("0.5", R_W_C, 0.5, "lm"), ("0.25", R_W_C, 0.25, "lm"),
                               ("scipy", R_W_C, 0.5, "scipy")):
            res = refine_pose(dt, CAM, T0, src, max_iterations=50, R_W_C=R, tilt_sigma_deg=s, optimizer=opt)
            tilt[key] = world_tilt_deg(res.T_C_O, R_W_C)
            if key == "none":
                base = res.T_C_O
            if key == "nopose":
                assert np.array_equal(res.T_C_O, base)  # no pose: no prior
        assert tilt["none"] > 3.0, tilt
        assert tilt["0.5"] < 0.5 * tilt["none"] and tilt["0.25"] < 1.0, tilt
        assert tilt["0.25"] < tilt["0.5"], tilt
        assert tilt["scipy"] < 0.7 * tilt["none"], tilt


def test_level_mounting_prior_in_the_polish():
    """The polish takes the same prior: on the saturated model_1-sized level lamp, from a
    pose 3° rolled about its long axis, without the prior the polish ends 2.05° from
    level on the segments alone and 0.64° with the emitter's saturation shoulder; with
    σ 0.25° 0.53° and 0.17° (measured)."""
    from lampflow.d2co import subsample, world_tilt_deg
    EM, HO = (1.23, 0.16), (1.27, 0.20)
    P, D = lamp_edges(EM, HO)
    rim = np.zeros(len(P), bool)
    rim[:len(rect_edges(*EM)[0])] = True  # lamp_edges lists the emitter's first
    src = lambda _T, max_points=0: (0, P, D)  # noqa: E731
    T = true_pose(yaw_deg=20.0, tilt_deg=35.0, t=(0.2, -0.1, 3.0))
    R_W_C = (Rotation.from_euler("z", -10, degrees=True).as_matrix() @ np.diag([1.0, -1, -1])) @ T[:3, :3].T
    img = draw_saturated_frame(T, emitter=EM, housing=HO)
    uv = CAM.project(T, P)
    (x0, y0), (x1, y1) = np.floor(uv.min(0) - 60).astype(int), np.ceil(uv.max(0) + 60).astype(int)
    tens = chamfer.build_tensors(img, (x0, y0, x1, y1), penalty_px_per_bin=6 * np.pi / 60)
    segs = SegmentSet.from_array(tens.segments, offset_px=0.125)
    segs = segs.subset(segs.bright_side(img) < 240)
    T0 = T.copy()
    T0[:3, :3] = T[:3, :3] @ Rotation.from_euler("x", 3.0, degrees=True).as_matrix()
    for shoulder in (False, True):
        kw = dict(image=img, rim=lambda Q: rim[subsample(len(P), 300)]) if shoulder else {}
        free = polish_pose(segs, CAM, T0, src, max_points=300, max_step_px=4.0, **kw)
        prior = polish_pose(segs, CAM, T0, src, max_points=300, max_step_px=4.0, R_W_C=R_W_C,
                            tilt_sigma_deg=0.25, **kw)
        assert free.n_associated >= 12 and prior.n_associated >= 12
        t_free, t_prior = world_tilt_deg(free.T_C_O, R_W_C), world_tilt_deg(prior.T_C_O, R_W_C)
        assert t_prior < 0.6 * t_free and t_prior < 0.6, (shoulder, t_free, t_prior)
        assert np.linalg.norm(prior.T_C_O[:3, 3] - T[:3, 3]) < 0.025


def draw_lipped_frame(T_C_O, emitter, housing, lip_m, seed=0, ss=8, emitter_radiance=7.0):
    """As :func:`draw_saturated_frame`, for a lamp whose emitter (z = 0) sits ``lip_m`` above
    the bottom of its bezel (z = +lip_m, towards the camera; the catalogue's model_1/2 have
    a 6 mm lip): the lit region is the emitter seen through the bezel's opening, the
    projected emitter ∩ the projected opening, so on the sides the camera is beyond the
    lip hides the emitter's rim."""
    from shapely.geometry import Polygon
    from lampflow.synth.effects import bloom, sensor
    big = np.full((CAM.height * ss, CAM.width * ss), 150 / 255, np.float32)

    def quad(size, z):
        p, _ = rect_edges(*size, step=0.005)
        return (CAM.project(T_C_O, p + [0.0, 0.0, z]) + 0.5) * ss - 0.5

    def fill(uv, value):
        cv2.fillPoly(big, [np.round(uv * 16).astype(np.int32)], float(value), cv2.LINE_8, 4)

    fill(quad(housing, lip_m), 60 / 255)
    lit = Polygon(quad(emitter, 0.0)).intersection(Polygon(quad(emitter, lip_m)))
    fill(np.asarray(lit.exterior.coords), emitter_radiance)
    rad = cv2.resize(big, (CAM.width, CAM.height), interpolation=cv2.INTER_AREA)
    return sensor(bloom(rad), np.random.default_rng(seed))


def test_polish_takes_the_lip_edge_as_the_lit_outline():
    """A model_1-sized lamp with a 6 mm bezel lip, saturated with glare, polished from its
    true pose: the lip's inner bottom edge bounds the lit region on the sides the camera
    is beyond, and lies outside the lit outline on the others. Matched to segments there
    (``RimMask`` without the lip: the old polish) it takes the glare edge and pulls the lamp
    bigger, i.e. nearer; as the lit outline (saturation shoulder) on near sides and with no
    target on the others (``lip_m``), the depth error is smaller for every pose. Measured:
    depth error −1.1 … −3.9 cm without, +0.2 … −2.4 cm with (median |.| 1.67 → 0.82 cm)."""
    from shapely import contains_xy
    from shapely.geometry import Polygon
    from lampflow.stages.refinement import RimMask
    EM, HO, LIP = (1.23, 0.16), (1.27, 0.20), 0.006
    corners = np.c_[np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * np.array(EM) / 2, np.zeros(4)]
    err = {0.0: [], LIP: []}
    for seed in range(4):
        T = true_pose(yaw_deg=15 + 25 * seed, tilt_deg=40 + 5 * seed, t=(0.2, -0.1, 2.4 + 0.3 * seed))
        img = draw_lipped_frame(T, EM, HO, LIP, seed=seed)
        pr, dr = rect_edges(*EM)
        ph, dh = rect_edges(*HO)
        # the template: the rim (z = 0) where the lip does not hide it, the lip's inner and
        # outer bottom edges (z = +lip)
        vis = contains_xy(Polygon(CAM.project(T, pr + [0, 0, LIP])).buffer(0.3), *CAM.project(T, pr).T)
        P = np.concatenate([pr[vis], pr + [0, 0, LIP], ph + [0, 0, LIP]])
        D = np.concatenate([dr[vis], dr, dh])
        uv = CAM.project(T, P)
        (x0, y0), (x1, y1) = np.floor(uv.min(0) - 40).astype(int), np.ceil(uv.max(0) + 40).astype(int)
        tens = chamfer.build_tensors(img, (x0, y0, x1, y1), penalty_px_per_bin=6 * np.pi / 60)
        segs = SegmentSet.from_array(tens.segments, offset_px=0.125)
        segs = segs.subset(segs.bright_side(img) < 240)  # the glare edge is not matched
        src = lambda _T, max_points=0: (0, P, D)  # noqa: E731
        for lip in err:
            rim = RimMask(corners, lip_m=lip)
            pol = polish_pose(segs, CAM, T, src, max_points=300, image=img, rim=rim, max_step_px=4.0)
            assert pol.n_associated >= 100
            err[lip].append(np.linalg.norm(pol.T_C_O[:3, 3]) - np.linalg.norm(T[:3, 3]))
    old, new = np.abs(err[0.0]), np.abs(err[LIP])
    assert np.all(new < old), (err)
    assert np.median(new) < 0.6 * np.median(old) and np.median(new) < 0.012, err
    # without a lip the classification is the plain rim mask, nothing dropped
    m = RimMask(corners)
    target, drop = m.classify(P, np.array([0.0, 0.0, 3.0]))
    assert np.array_equal(target, m(P)) and not drop.any()


def test_shoulder_offset_unknown_takes_the_glare_level_out_of_the_depth():
    """How far the clipped emitter reaches outside its outline depends on how bright it is:
    the same saturated lamp drawn at emitter radiance 2 and 12 (x saturation), polished
    from its true pose. With the shoulder targets taken as they are, the depth follows the
    brightness (measured: +0.57/+0.98/+2.16 cm at 2 against −0.09/−0.37/−0.51 cm at 12);
    with their common outward offset fitted too (``shoulder_offset_sigma_px``) the two
    agree to 0.03–0.60 cm, and the fitted offset is the larger for the brighter emitter
    (−1.0 against −0.2 px). The default (σ 0) is the plain polish."""
    P, D = lamp_edges()
    rim = np.zeros(len(P), bool)
    rim[:len(rect_edges(0.58, 0.16)[0])] = True
    rim_of = lambda Q: rim[:len(Q)] if len(Q) == len(P) else np.zeros(len(Q), bool)  # noqa: E731
    src = lambda _T, max_points=0: (0, P, D)  # noqa: E731
    for seed in range(3):
        T = true_pose(yaw_deg=20 + 30 * seed, tilt_deg=30 + 10 * seed, t=(0.2, -0.1, 2.4 + 0.4 * seed))
        depth, offset = {0.0: [], 0.5: []}, []
        for radiance in (2.0, 12.0):
            img = draw_saturated_frame(T, seed=seed, emitter_radiance=radiance)
            tens, _ = tensor_for(img, T)
            segs = SegmentSet.from_array(tens.segments, offset_px=0.125)
            segs = segs.subset(segs.bright_side(img) < 240)
            for sigma in depth:
                pol = polish_pose(segs, CAM, T, src, max_points=len(P), image=img, rim=rim_of,
                                  max_step_px=4.0, shoulder_offset_sigma_px=sigma)
                assert pol.n_associated >= 12 and not np.array_equal(pol.T_C_O, T)
                depth[sigma].append(np.linalg.norm(pol.T_C_O[:3, 3]) - np.linalg.norm(T[:3, 3]))
                if sigma:
                    offset.append(pol.shoulder_offset_px)
                else:
                    assert pol.shoulder_offset_px == 0.0
                    plain = polish_pose(segs, CAM, T, src, max_points=len(P), image=img, rim=rim_of, max_step_px=4.0)
                    assert np.array_equal(plain.T_C_O, pol.T_C_O)
        spread = {s: abs(d[1] - d[0]) for s, d in depth.items()}
        assert spread[0.5] < 0.5 * spread[0.0], (seed, depth)
        assert abs(depth[0.5][1]) < 0.02, (seed, depth)
        assert offset[1] > offset[0] + 0.3, (seed, offset)


def test_round_points_fast_path_gives_the_same_fit():
    """refine_pose's compiled round from a point source's ``round_points`` (one compiled gather,
    subsample and P + step·D; issue 10) is the very fit — pose bit for bit, iterations, cost,
    evaluations — of the numpy path from the plain point source."""
    from lampflow.d2co import gather_round, subsample
    P, D = lamp_edges()
    T = true_pose()
    _, dt = tensor_for(draw_frame(T), T)

    class Source:
        accepts_max_points = True

        def __call__(self, T_, max_points=0):
            idx = subsample(len(P), max_points)
            return 0, P[idx], D[idx]

        def round_points(self, T_, max_points, step_m):
            return (0, *gather_round(P, D, None, step_m, max_points))

    rng = np.random.default_rng(5)
    for max_points in (0, 57, 120):
        T0 = perturb(T, rng, rot_deg=2.0, trans_m=0.03)
        a = refine_pose(dt, CAM, T0, lambda _T: (0, P, D), max_iterations=60, max_points=max_points,
                        stop_motion_px=0.02)
        b = refine_pose(dt, CAM, T0, Source(), max_iterations=60, max_points=max_points, stop_motion_px=0.02)
        assert a.T_C_O.tobytes() == b.T_C_O.tobytes()
        assert (a.iterations, a.converged, a.cost, a.n_points, a.evaluations) == \
            (b.iterations, b.converged, b.cost, b.n_points, b.evaluations)
        assert a.n_points == (max_points or len(P))


def test_coverage_points_equal_the_numpy_passes():
    """edge_coverage's compiled pass (_coverage_points) gives the pixels and orientation bins of
    its former numpy lines (rint, the in-image mask, np.mod(θ, π)·B/π, astype, min) exactly,
    at half pixels, multiples of ±π, −0, NaN and ±inf angles and coordinates off the image."""
    from lampflow.d2co import _coverage_points
    rng = np.random.default_rng(7)
    H, W, B = 90, 120, 8
    for trial in range(200):
        n = int(rng.integers(1, 400))
        uv = np.c_[rng.uniform(-5, W + 5, n), rng.uniform(-5, H + 5, n)]
        half = rng.random(n) < 0.2
        uv[half] = np.floor(uv[half]) + 0.5
        th = rng.uniform(-7, 7, n)
        k = rng.random(n)
        th[k < 0.1] = np.pi * rng.integers(-2, 3, int((k < 0.1).sum()))
        th[(k >= 0.1) & (k < 0.15)] = -np.pi / B * rng.integers(0, B + 1, int(((k >= 0.1) & (k < 0.15)).sum()))
        th[(k >= 0.15) & (k < 0.17)] = -0.0
        th[(k >= 0.17) & (k < 0.18)] = np.nan
        th[(k >= 0.18) & (k < 0.19)] = np.inf
        if trial % 5 == 0:
            uv[0] = np.nan
            uv[-1] = 1e300
        pu = np.rint(uv[:, 0]).astype(np.int64)
        pv = np.rint(uv[:, 1]).astype(np.int64)
        inside = (pu >= 0) & (pu < W) & (pv >= 0) & (pv < H)
        with np.errstate(invalid="ignore"):
            pb = np.minimum((np.mod(th, np.pi) * (B / np.pi)).astype(np.int64), B - 1)
        got = _coverage_points(uv, th, H, W, B)
        for a, b in zip(got, (pv[inside], pu[inside], pb[inside])):
            np.testing.assert_array_equal(a, b)
