"""D²CO: direct directional chamfer optimisation of a lamp pose, and its score (paper §3.4).

The paper refines each pose selected by FDCM (§3.3) with D²CO (Imperoli & Pretto): the
6-DoF pose ``T_C_O`` (camera ← lamp model) is the minimiser of

    Σ_i ρ( DT3( u_i(Ω), v_i(Ω), θ_i(Ω) ) )

over the visible template edge points ``p_i`` (frame O, metres) of the template view
nearest the current pose, where ``(u_i, v_i)`` is the projection of ``p_i`` (frame pixels,
with the camera's distortion), ``θ_i`` the angle of the projected edge at ``p_i``, DT3 the
orientation-aware distance tensor of the ROI (``lampflow.chamfer``; pixels), looked up
bilinearly in the image and linearly, cyclically in orientation, and ρ the Huber loss
(δ = 1 px as in D²CO). The Jacobian is analytic: the projection derivatives (OpenCV's
distortion model) of each point and of a second point one small step along its 3D edge
direction (which gives the derivative of θ), chained with the tensor's bilinear spatial
and linear orientation slopes. Cheirality: ``t_z`` is bounded below so the lamp stays in
front of the camera. The optimizer is a compiled (numba) trust-region Levenberg–Marquardt
(:func:`_lm_round`) that follows scipy's ``least_squares`` trf step for step in what
matters (robust-loss model, radius rules, tolerances); ``least_squares`` itself with
``cv2.projectPoints`` derivatives stays as the reference (``optimizer="scipy"``).

The score of a pose is D²CO's (and the paper's eq. in §3.4)

    φ(Ω) = 1/n Σ_i s_i,   s_i = |cos(g(p_i) − n(p_i))|

with ``g`` the image gradient direction (Scharr) at the projected point and ``n`` the
normal of the projected edge there. As in the D²CO reference code: a point whose
normalised gradient magnitude (bilinear) does not exceed ``grad_threshold`` scores 0 (no
edge under it), a point that projects outside the image scores a fixed
``offimage_score`` = 0.6 (unknown, not evidence against). The normalised magnitude is the
intensity slope per pixel with intensities scaled to [0, 1] (Scharr response / 32), so the
threshold does not depend on the frame size or on the brightest edge in view.

After D²CO, :func:`polish_pose` optionally polishes the pose to sub-pixel accuracy on the
ROI's LSD segments (point-to-line ICP with a gate; the saturated emitter's outline taken
at :func:`saturation_shoulder`), see the section "Sub-pixel polish" below.

Orientation convention: angles are image angles ``atan2(dv, du)`` in radians (image
x right, y down), taken mod π. The tensor is indexed by the *edge direction* angle with
bin ``k = floor(θ·N/π)`` (bin centres at ``(k + ½)·π/N``), as built by
:func:`lampflow.chamfer` and FDCM; a tensor indexed by the normal angle (D²CO's own
convention) is handled by ``DistanceTensor(angle="normal")``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import cv2
import numba
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .camera import Camera

#: A point source gives, for a pose ``T_C_O``, the template view to use and its visible
#: edge points: ``(view_id, points (N,3) frame O metres, point_dirs (N,3) unit, frame O)``.
#: Optional fast paths :func:`refine_pose` uses when present: a ``view_of(T_C_O)`` method
#: (the view id alone), and ``accepts_max_points = True`` when the callable takes a keyword
#: ``max_points`` and then returns the :func:`subsample` of its points itself (so it need
#: not copy the ~10⁴ points of a view for the 300 used), and a ``round_points(T_C_O,
#: max_points, step_m)`` method returning ``(view_id, P, D, P + step_m·D)`` (C-contiguous
#: float64, what the compiled optimizer's round needs; :func:`gather_round`).
PointSource = Callable[[np.ndarray], tuple[int, np.ndarray, np.ndarray]]


@dataclass
class DistanceTensor:
    """An orientation-aware distance tensor DT3 over an ROI of the frame.

    Parameters
    ----------
    values : (N, h, w) float array, px. Channel ``k`` holds the distance to the nearest
        edge of orientation bin ``k`` (plus the orientation penalty); pixel ``[r, c]`` of the
        ROI is frame pixel ``(u, v) = (x0 + c, y0 + r)`` (pixel centres at integers).
    x0, y0 : frame-pixel offset of the ROI's top-left pixel.
    angle : ``"direction"`` when channels are indexed by the edge direction angle,
        ``"normal"`` when by the edge normal angle (both mod π).
    outside_cost : value for points outside the ROI (default: the tensor's maximum, i.e.
        the truncation distance) — such points are not pulled back (zero slope).
    """

    values: np.ndarray
    x0: float = 0.0
    y0: float = 0.0
    angle: str = "direction"
    outside_cost: float | None = None

    def __post_init__(self):
        self.values = np.ascontiguousarray(self.values, dtype=np.float32)
        if self.values.ndim != 3:
            raise ValueError("DT3 values must be (n_bins, h, w)")
        if self.angle not in ("direction", "normal"):
            raise ValueError("angle must be 'direction' or 'normal'")
        if self.outside_cost is None:
            self.outside_cost = float(self.values.max()) if self.values.size else 0.0

    @property
    def n_bins(self) -> int:
        return self.values.shape[0]

    def sample(self, u: np.ndarray, v: np.ndarray, theta_dir: np.ndarray):
        """DT3 at frame pixels ``(u, v)`` and edge-direction angles ``theta_dir`` (rad).

        Bilinear in the image, linear and cyclic in orientation (mod π).

        Returns
        -------
        value, d_du, d_dv, d_dtheta : (M,) float64 arrays — the value (px) and its partial
            derivatives (px/px, px/px, px/rad). Outside the ROI: ``outside_cost`` and 0 slopes.
        """
        u = np.ascontiguousarray(u, np.float64).ravel()
        v = np.ascontiguousarray(v, np.float64).ravel()
        th = np.ascontiguousarray(np.broadcast_to(np.asarray(theta_dir, np.float64), u.shape)).ravel()
        out = np.empty((4, len(u)))
        _sample_many(self.values, float(self.x0), float(self.y0), self.angle_offset,
                     float(self.outside_cost), u, v, th, out)
        return out[0], out[1], out[2], out[3]

    @property
    def angle_offset(self) -> float:
        """Added to an edge-direction angle to get the angle the channels are indexed by."""
        return np.pi / 2 if self.angle == "normal" else 0.0


def project_edges(camera: Camera, R: np.ndarray, t: np.ndarray, points: np.ndarray,
                  dirs: np.ndarray, step_m: float = 0.01):
    """Project edge points and the angle of their projected edge direction.

    Parameters
    ----------
    camera : intrinsics and distortion.
    R, t : pose ``T_C_O`` as rotation (3,3) and translation (3,) m.
    points, dirs : (N,3) points and unit edge directions, frame O.
    step_m : length of the step along the edge used to project its direction (m); the
        direction of a straight 3D edge is exact for any step without distortion.

    Returns
    -------
    uv : (N,2) px; theta : (N,) rad, image direction angle ``atan2(dv, du)`` of the
    projected edge (not reduced mod π).
    """
    P = np.asarray(points, float).reshape(-1, 3)
    Pd = P + step_m * np.asarray(dirs, float).reshape(-1, 3)
    if numba_supported(camera):
        uv, theta, _, _ = _project_compiled(camera, R, t, P, Pd, jacobian=False)
        return uv, theta
    R = np.asarray(R, float)
    uv, theta, _, _ = _project_local(camera, np.zeros(3), t, P @ R.T, Pd @ R.T, jacobian=False)
    return uv, theta


def _project_local(camera: Camera, rvec: np.ndarray, tvec: np.ndarray, Q: np.ndarray,
                   Qd: np.ndarray, jacobian: bool = True):
    """Project ``Rodrigues(rvec)·Q + tvec`` (and ``Qd``, points a step along each edge).

    Returns uv (N,2), theta (N,), and with ``jacobian`` the exact derivatives of uv
    (N,2,6) and theta (N,6) w.r.t. ``(rvec, tvec)`` — from ``cv2.projectPoints``, which
    includes the distortion model; θ's by the quotient rule on the projected step.
    """
    n = len(Q)
    both = np.ascontiguousarray(np.concatenate([Q, Qd]).reshape(-1, 1, 3), dtype=np.float64)
    uv_all, J_all = cv2.projectPoints(both, np.asarray(rvec, np.float64).reshape(3),
                                      np.asarray(tvec, np.float64).reshape(3),
                                      camera.K, camera.dist)
    uv_all = uv_all.reshape(-1, 2)
    uv, uvd = uv_all[:n], uv_all[n:]
    e = uvd - uv
    theta = np.arctan2(e[:, 1], e[:, 0])
    if not jacobian:
        return uv, theta, None, None
    J = J_all[:, :6].reshape(-1, 2, 6)
    J_uv, J_uvd = J[:n], J[n:]
    J_e = J_uvd - J_uv
    e2 = np.maximum(np.einsum("ij,ij->i", e, e), 1e-12)
    J_theta = (e[:, 0:1] * J_e[:, 1] - e[:, 1:2] * J_e[:, 0]) / e2[:, None]
    return uv, theta, J_uv, J_theta


# --------------------------------------------------------------------------------------
# Compiled kernels of the refinement's inner loop (hand-written in numba: per iteration the
# scipy/OpenCV path spent ~1 ms in Python overhead — trf's bookkeeping, projectPoints'
# argument marshalling, numpy temporaries for ~300 points — against ~10 µs of arithmetic).
#
# Camera parameter vector ``cam`` (16,): fx, fy, cx, cy, then OpenCV's distortion
# coefficients k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 (missing ones 0). OpenCV's
# tilted-sensor model (τx, τy, coefficients 13–14) is not implemented: a camera using it
# is refined by the scipy/OpenCV reference path (:func:`numba_supported`).

#: curvature model of the compiled optimizer (0 scipy's robust-loss correction, 1 IRLS); see
#: _robust. Measured on tests/test_d2co.py's 30 rendered perturbed starts: 0 converges on 30
#: (as scipy), IRLS on 21 (its outlier curvature lets the depth drift into a wrong basin).
LM_CURVATURE = 0

#: least_squares' x_scale of (ω rad, t m), both optimizers
_X_SCALE = 0.01

#: robust losses, scipy's names → kernel codes (ρ(z), z = (r/δ)², as scipy.optimize.least_squares)
_LOSSES = {"linear": 0, "huber": 1, "soft_l1": 2, "cauchy": 3, "arctan": 4}


def camera_vector(camera: Camera) -> np.ndarray:
    """``cam`` vector of the kernels (see above) of an OpenCV camera."""
    cam = np.zeros(16)
    dist = np.asarray(camera.dist, float).ravel()[:12]
    cam[:4] = camera.fx, camera.fy, camera.cx, camera.cy
    cam[4:4 + len(dist)] = dist  # (np.r_ here cost more than a compiled projection)
    return cam


def numba_supported(camera: Camera) -> bool:
    """True when the compiled projection covers the camera's distortion model."""
    dist = np.asarray(camera.dist, float).ravel()
    return not (len(dist) > 12 and np.any(dist[12:] != 0))


@numba.njit(cache=True, nogil=True)
def _dt3_at(F, x, y, theta, outside):
    """DT3 value and slopes (d/dx, d/dy px/px, d/dθ px/rad) at ROI pixel (x, y), angle θ."""
    N, h, w = F.shape
    if not (x >= 0.0 and x <= w - 1 and y >= 0.0 and y <= h - 1):
        return outside, 0.0, 0.0, 0.0
    ix = min(int(math.floor(x)), max(w - 2, 0))
    iy = min(int(math.floor(y)), max(h - 2, 0))
    fx = x - ix
    fy = y - iy
    ix1 = min(ix + 1, w - 1)
    iy1 = min(iy + 1, h - 1)
    m = theta - math.pi * math.floor(theta / math.pi)
    c = m * (N / math.pi) - 0.5  # bin k is centred at (k + 1/2)·π/N
    cb = math.floor(c)
    fb = c - cb
    b0 = int(cb)
    if b0 < 0:
        b0 += N
    elif b0 >= N:
        b0 -= N
    b1 = b0 + 1 if b0 + 1 < N else 0
    va, xa, ya = _bilinear(F, b0, ix, iy, ix1, iy1, fx, fy)
    vb, xb, yb = _bilinear(F, b1, ix, iy, ix1, iy1, fx, fy)
    return va + fb * (vb - va), xa + fb * (xb - xa), ya + fb * (yb - ya), (vb - va) * (N / math.pi)


@numba.njit(cache=True, nogil=True, inline="always")
def _bilinear(F, b, ix, iy, ix1, iy1, fx, fy):
    v00 = F[b, iy, ix]
    v01 = F[b, iy, ix1]
    v10 = F[b, iy1, ix]
    v11 = F[b, iy1, ix1]
    top = v00 + fx * (v01 - v00)
    bot = v10 + fx * (v11 - v10)
    return top + fy * (bot - top), (1 - fy) * (v01 - v00) + fy * (v11 - v10), bot - top


@numba.njit(cache=True, nogil=True)
def _sample_many(F, x0, y0, angle_offset, outside, u, v, theta, out):
    for i in range(u.shape[0]):
        a, b, c, d = _dt3_at(F, u[i] - x0, v[i] - y0, theta[i] + angle_offset, outside)
        out[0, i] = a
        out[1, i] = b
        out[2, i] = c
        out[3, i] = d


@numba.njit(cache=True, nogil=True)
def _project(X, Y, Z, cam):
    """OpenCV's projection (cv2.projectPoints: rational radial, tangential, thin prism) of a
    camera-frame point and its derivatives ∂(u, v)/∂(X, Y, Z)."""
    fx, fy = cam[0], cam[1]
    k1, k2, p1, p2, k3, k4, k5, k6 = cam[4], cam[5], cam[6], cam[7], cam[8], cam[9], cam[10], cam[11]
    s1, s2, s3, s4 = cam[12], cam[13], cam[14], cam[15]
    iz = 1.0 / Z if Z != 0.0 else 1.0  # as OpenCV
    x = X * iz
    y = Y * iz
    r2 = x * x + y * y
    a = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    da = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    if k4 == 0.0 and k5 == 0.0 and k6 == 0.0:  # the usual 5-coefficient model: no division
        rad, drad = a, da
    else:
        b = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
        ib = 1.0 / b if b != 0.0 else 1.0
        rad = a * ib
        drad = (da * b - a * (k4 + r2 * (2 * k5 + 3 * k6 * r2))) * ib * ib
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + r2 * (s1 + s2 * r2)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + r2 * (s3 + s4 * r2)
    sx = s1 + 2 * s2 * r2
    sy = s3 + 2 * s4 * r2
    dxd_dx = rad + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x + 2 * x * sx
    dxd_dy = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y + 2 * y * sx
    dyd_dx = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y + 2 * x * sy
    dyd_dy = rad + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x + 2 * y * sy
    # x = X/Z, y = Y/Z
    du_dx, du_dy = fx * dxd_dx, fx * dxd_dy
    dv_dx, dv_dy = fy * dyd_dx, fy * dyd_dy
    return (fx * xd + cam[2], fy * yd + cam[3],
            du_dx * iz, du_dy * iz, -(du_dx * x + du_dy * y) * iz,
            dv_dx * iz, dv_dy * iz, -(dv_dx * x + dv_dy * y) * iz)


@numba.njit(cache=True, nogil=True, inline="always")
def _project_uv(X, Y, Z, cam):
    """(u, v) of :func:`_project` alone — the same operations, without the derivatives
    (for the scoring kernel, which does not use them)."""
    fx, fy = cam[0], cam[1]
    k1, k2, p1, p2, k3, k4, k5, k6 = cam[4], cam[5], cam[6], cam[7], cam[8], cam[9], cam[10], cam[11]
    s1, s2, s3, s4 = cam[12], cam[13], cam[14], cam[15]
    iz = 1.0 / Z if Z != 0.0 else 1.0  # as OpenCV
    x = X * iz
    y = Y * iz
    r2 = x * x + y * y
    a = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    if k4 == 0.0 and k5 == 0.0 and k6 == 0.0:
        rad = a
    else:
        b = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
        ib = 1.0 / b if b != 0.0 else 1.0
        rad = a * ib
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + r2 * (s1 + s2 * r2)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + r2 * (s3 + s4 * r2)
    return fx * xd + cam[2], fy * yd + cam[3]


@numba.njit(cache=True, nogil=True, inline="always")
def _rotate_row(R, A, i):
    """``R · A[i]`` as three scalars (inlined into the kernels: no array per point)."""
    return (R[0, 0] * A[i, 0] + R[0, 1] * A[i, 1] + R[0, 2] * A[i, 2],
            R[1, 0] * A[i, 0] + R[1, 1] * A[i, 1] + R[1, 2] * A[i, 2],
            R[2, 0] * A[i, 0] + R[2, 1] * A[i, 1] + R[2, 2] * A[i, 2])


@numba.njit(cache=True, nogil=True)
def _project_edges_kernel(R, t, P, Pd, cam, uv, theta, J_uv, J_th, want_jac):
    """Project ``R·P + t`` and ``R·Pd + t``: uv (N,2), edge angle θ (N,), and with
    ``want_jac`` their derivatives (N,2,6), (N,6) w.r.t. (ω, t) of the left-multiplied small
    rotation ``Rodrigues(ω)·R`` at ω = 0 (dX/dω = −[R·P]×) and the translation."""
    for i in range(P.shape[0]):
        Y0, Y1, Y2 = _rotate_row(R, P, i)
        W0, W1, W2 = _rotate_row(R, Pd, i)
        u, v, a0, a1, a2, c0, c1, c2 = _project(Y0 + t[0], Y1 + t[1], Y2 + t[2], cam)
        ud, vd, b0, b1, b2, d0, d1, d2 = _project(W0 + t[0], W1 + t[1], W2 + t[2], cam)
        eu = ud - u
        ev = vd - v
        uv[i, 0] = u
        uv[i, 1] = v
        theta[i] = math.atan2(ev, eu)
        if not want_jac:
            continue
        e2 = max(eu * eu + ev * ev, 1e-12)
        # rows: [Y × a | a] for the point, [W × b | b] for the step point
        Ju = (Y1 * a2 - Y2 * a1, Y2 * a0 - Y0 * a2, Y0 * a1 - Y1 * a0, a0, a1, a2)
        Jv = (Y1 * c2 - Y2 * c1, Y2 * c0 - Y0 * c2, Y0 * c1 - Y1 * c0, c0, c1, c2)
        Jud = (W1 * b2 - W2 * b1, W2 * b0 - W0 * b2, W0 * b1 - W1 * b0, b0, b1, b2)
        Jvd = (W1 * d2 - W2 * d1, W2 * d0 - W0 * d2, W0 * d1 - W1 * d0, d0, d1, d2)
        for k in range(6):
            J_uv[i, 0, k] = Ju[k]
            J_uv[i, 1, k] = Jv[k]
            J_th[i, k] = (eu * (Jvd[k] - Jv[k]) - ev * (Jud[k] - Ju[k])) / e2


@numba.njit(cache=True, nogil=True)
def _residuals(F, x0, y0, angle_offset, outside, R, t, P, Pd, cam, r, J, want_jac):
    """Residuals DT3(u_i, v_i, θ_i) (px) and, with ``want_jac``, their Jacobian (N,6)
    w.r.t. (ω, t) at ω = 0."""
    for i in range(P.shape[0]):
        Y0, Y1, Y2 = _rotate_row(R, P, i)
        W0, W1, W2 = _rotate_row(R, Pd, i)
        u, v, a0, a1, a2, c0, c1, c2 = _project(Y0 + t[0], Y1 + t[1], Y2 + t[2], cam)
        ud, vd, b0, b1, b2, d0, d1, d2 = _project(W0 + t[0], W1 + t[1], W2 + t[2], cam)
        eu = ud - u
        ev = vd - v
        val, su, sv, st = _dt3_at(F, u - x0, v - y0, math.atan2(ev, eu) + angle_offset, outside)
        r[i] = val
        if not want_jac:
            continue
        # chain rule: dr = su·du + sv·dv + st·dθ, dθ = (eu·(dvd − dv) − ev·(dud − du)) / |e|²
        e2 = max(eu * eu + ev * ev, 1e-12)
        gu = su + st * ev / e2
        gv = sv - st * eu / e2
        gud = -st * ev / e2
        gvd = st * eu / e2
        w0 = gu * a0 + gv * c0
        w1 = gu * a1 + gv * c1
        w2 = gu * a2 + gv * c2
        q0 = gud * b0 + gvd * d0
        q1 = gud * b1 + gvd * d1
        q2 = gud * b2 + gvd * d2
        J[i, 0] = Y1 * w2 - Y2 * w1 + W1 * q2 - W2 * q1
        J[i, 1] = Y2 * w0 - Y0 * w2 + W2 * q0 - W0 * q2
        J[i, 2] = Y0 * w1 - Y1 * w0 + W0 * q1 - W1 * q0
        J[i, 3] = w0 + q0
        J[i, 4] = w1 + q1
        J[i, 5] = w2 + q2


@numba.njit(cache=True, nogil=True)
def _robust(r, loss, delta, curvature):
    """Robust cost ½δ²Σρ(z), z = (r/δ)² (scipy's convention), the gradient weights ρ'(z)
    and the curvature weights of the Gauss–Newton model: with ``curvature`` 0 scipy's
    (Triggs' correction ρ' + 2zρ'', floored at machine ε — a Huber outlier adds gradient but
    no curvature), with 1 IRLS's (ρ')."""
    n = r.shape[0]
    w = np.empty(n)
    wc = np.empty(n)
    cost = 0.0
    for i in range(n):
        z = (r[i] / delta) ** 2
        if loss == 0:
            rho, d1, d2 = z, 1.0, 0.0
        elif loss == 1:
            if z <= 1.0:
                rho, d1, d2 = z, 1.0, 0.0
            else:
                sz = math.sqrt(z)
                rho, d1, d2 = 2 * sz - 1, 1.0 / sz, -0.5 / (z * sz)
        elif loss == 2:
            s = math.sqrt(1 + z)
            rho, d1, d2 = 2 * (s - 1), 1.0 / s, -0.5 / ((1 + z) * s)
        elif loss == 3:
            rho, d1, d2 = math.log1p(z), 1.0 / (1 + z), -1.0 / (1 + z) ** 2
        else:
            rho, d1, d2 = math.atan(z), 1.0 / (1 + z * z), -2 * z / (1 + z * z) ** 2
        cost += rho
        w[i] = d1
        wc[i] = d1 if curvature == 1 else max(d1 + 2 * z * d2, 2.220446049250313e-16)
    return 0.5 * delta * delta * cost, w, wc


@numba.njit(cache=True, nogil=True)
def _normal_equations(r, J, w, wc, A, g):
    """A = Σ wc·JᵀJ (model curvature), g = Σ w·r·J (the exact gradient of the robust cost)."""
    A[:, :] = 0.0
    g[:] = 0.0
    for i in range(r.shape[0]):
        for a in range(6):
            g[a] += w[i] * r[i] * J[i, a]
            wa = wc[i] * J[i, a]
            for b in range(a, 6):
                A[a, b] += wa * J[i, b]
    for a in range(6):
        for b in range(a):
            A[a, b] = A[b, a]


@numba.njit(cache=True, nogil=True)
def _trust_region_step_eig(lam, V, a, Delta, step):
    """Minimiser of gᵀs + ½sᵀAs subject to |s| ≤ Delta (A symmetric PSD, 6×6): the
    Gauss–Newton step if it fits, else (A + μI)s = −g with μ > 0 found by bisection on the
    monotone |s(μ)| = Delta — given A's eigen-decomposition ``lam, V = eigh(A)`` and
    ``a = Vᵀg`` (so every trial μ is O(36); the optimizer's rejected trial steps only
    shrink Delta and reuse the decomposition).
    Returns (predicted reduction −(gᵀs + ½sᵀAs), whether the step is on the boundary)."""
    lmax = max(lam[5], 0.0)
    tiny = 1e-12 * lmax + 1e-300
    inside = True
    n0 = 0.0
    for i in range(6):
        if lam[i] <= tiny:
            inside = False
            break
        n0 += (a[i] / lam[i]) ** 2
    mu = 0.0
    if not inside or math.sqrt(n0) > Delta:
        lo, hi = 0.0, math.sqrt(np.sum(a * a)) / Delta
        for _ in range(100):
            mu = 0.5 * (lo + hi)
            nm = 0.0
            for i in range(6):
                nm += (a[i] / (max(lam[i], 0.0) + mu)) ** 2
            if math.sqrt(nm) > Delta:
                lo = mu
            else:
                hi = mu
            if hi - lo <= 1e-12 * hi:
                break
        mu = hi
    c = np.empty(6)
    for i in range(6):
        c[i] = -a[i] / (max(lam[i], 0.0) + mu)
    s = V @ c
    pred = 0.0
    for i in range(6):
        step[i] = s[i]
        pred -= a[i] * c[i] + 0.5 * max(lam[i], 0.0) * c[i] * c[i]
    return pred, mu > 0.0


@numba.njit(cache=True, nogil=True)
def _rotvec_left(w, R):
    """Rodrigues(w)·R."""
    th = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if th < 1e-12:
        s, c = 1.0, 0.5  # sin(θ)/θ, (1 − cos θ)/θ² limits
    else:
        s, c = math.sin(th) / th, (1.0 - math.cos(th)) / (th * th)
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    Rw = np.eye(3) + s * K + c * (K @ K)
    return Rw @ R


@numba.njit(cache=True, nogil=True)
def _tilt_terms(G, R, A, g, weight):
    """Level-mounting (gravity) prior: residuals r = G·z_C, z_C = R[:, 2] the lamp's z axis
    in the camera frame and G (2,3) = the x, y rows of R_W_C divided by σ (rad), so r is
    the horizontal part of the lamp axis in the world — sin(world tilt) / σ per component.
    Returns ``weight``·Σr² and, with A.shape[0] == 6, adds ``weight``·JᵀJ to A and
    ``weight``·Jᵀr to g (J w.r.t. ω, a small rotation left-multiplying R:
    ∂(Rot(ω)z)/∂ω = −[z]×; t does not enter). G with no rows: no prior, 0."""
    if G.shape[0] == 0:
        return 0.0
    z0, z1, z2 = R[0, 2], R[1, 2], R[2, 2]
    c = 0.0
    for k in range(G.shape[0]):
        rk = G[k, 0] * z0 + G[k, 1] * z1 + G[k, 2] * z2
        # row k of −G·[z]×, [z]× = [[0,−z2,z1],[z2,0,−z0],[−z1,z0,0]]
        j0 = -(G[k, 1] * z2 - G[k, 2] * z1)
        j1 = -(-G[k, 0] * z2 + G[k, 2] * z0)
        j2 = -(G[k, 0] * z1 - G[k, 1] * z0)
        c += rk * rk
        if A.shape[0] == 6:
            jk = (j0, j1, j2)
            for a in range(3):
                g[a] += weight * jk[a] * rk
                for b in range(3):
                    A[a, b] += weight * jk[a] * jk[b]
    return weight * c


@numba.njit(cache=True, nogil=True)
def _lm_round(F, x0, y0, angle_offset, outside, R, t, P, Pd, cam, loss, delta, min_depth,
              max_nfev, ftol, xtol, gtol, curvature, x_scale, G, r_init, J_init):
    """Levenberg–Marquardt in trust-region form — scipy's ``least_squares`` ``trf`` step
    for step (its reference, tests/test_d2co.py) — on one point set, from (R, t).

    Each iteration linearises at the current pose (a small rotation left-multiplied, so
    the Jacobian is exact at ω = 0 and no Rodrigues derivative is needed) and takes the
    minimiser of the robust loss's Gauss–Newton model (:func:`_robust`) within the trust
    radius, in trf's scaled variables: ``x_scale`` for all six, and Coleman–Li's scaling of
    the bounded ``t_z`` (while the gradient pushes it towards ``min_depth``, its step is
    scaled by √((t_z − min_depth)/x_scale) and the model gets trf's diagonal term). A step
    that would cross the bound is cut short of it (trf: step back by θ = max(0.995,
    1 − |g|)). The radius follows trf: it starts at |x / x_scale / √v|, becomes ¼ of the
    step when the gain ratio is < ¼ and doubles when > ¾ on the boundary. Function
    evaluations count against ``max_nfev`` and the termination tests are trf's (gtol on
    |g·v|∞; per trial step ftol: dF < ftol·F with ratio > ¼, xtol: |step| < xtol·(xtol + |x|),
    x = (ω accumulated over the round, t)).

    ``G`` (2,3) adds the level-mounting prior ½|G·z_C|² (:func:`_tilt_terms`, not
    robustified: a Gaussian on the lamp's world tilt) to the cost, gradient and model;
    G of shape (0, 3): none.

    ``r_init``, ``J_init``: the residuals and Jacobian at (R, t) of these very points when
    the caller has them (the previous round ended there with the same points; shape (0,)
    / (0, 6): none): the start evaluation is then not recomputed — it still counts against
    ``max_nfev``, so the steps are exactly those without it.

    Returns (R, t, status, nfev, njev, cost, r, J): status 0 = budget spent, 1 gtol, 2 ftol,
    3 xtol, 4 ftol and xtol (scipy's codes); cost = ½δ²Σρ (+ the prior); r, J at the
    returned pose.
    """
    n = P.shape[0]
    r = np.empty(n)
    J = np.empty((n, 6))
    r_new = np.empty(n)
    J_new = np.empty((n, 6))
    A = np.empty((6, 6))
    A_h = np.empty((6, 6))
    no_A = np.empty((0, 0))
    g = np.empty(6)
    g_h = np.empty(6)
    d = np.empty(6)
    p_h = np.empty(6)
    step = np.empty(6)
    omega = np.zeros(3)  # trf's x[:3]: the round's rotation steps, summed
    eps_b = 1e-10 * max(1.0, abs(min_depth))  # trf starts strictly feasible (make_strictly_feasible)
    if t[2] - min_depth <= eps_b:
        t = t.copy()
        t[2] = min_depth + eps_b
        _residuals(F, x0, y0, angle_offset, outside, R, t, P, Pd, cam, r, J, True)
    elif r_init.shape[0] == n and J_init.shape[0] == n:
        r[:] = r_init
        J[:, :] = J_init
    else:
        _residuals(F, x0, y0, angle_offset, outside, R, t, P, Pd, cam, r, J, True)
    nfev = 1
    njev = 1
    cost, w, wc = _robust(r, loss, delta, curvature)
    _normal_equations(r, J, w, wc, A, g)
    cost += _tilt_terms(G, R, A, g, 0.5)
    # Coleman–Li scaling of t_z (lower bound only), scaled by 1/x_scale as in trf
    v5 = (t[2] - min_depth) / x_scale if g[5] > 0 else 1.0
    Delta = math.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2] / v5) / x_scale
    if Delta == 0.0:
        Delta = 1.0
    status = 0
    while True:
        bounded = g[5] > 0
        v5 = t[2] - min_depth if bounded else 1.0
        gmax = abs(g[5] * v5)
        for a in range(5):
            gmax = max(gmax, abs(g[a]))
        if gmax < gtol:
            status = 1
            break
        if nfev >= max_nfev:
            break
        for a in range(5):
            d[a] = x_scale
        d[5] = math.sqrt(v5 / x_scale) * x_scale if bounded else x_scale
        for a in range(6):
            g_h[a] = d[a] * g[a]
            for b in range(6):
                A_h[a, b] = d[a] * A[a, b] * d[b]
        if bounded:
            A_h[5, 5] += g[5] * x_scale
        theta = max(0.995, 1.0 - gmax)
        actual = -1.0
        lam, V = np.linalg.eigh(A_h)  # once per linearisation, not per trial radius
        a_h = V.T @ g_h
        while actual <= 0 and nfev < max_nfev:
            pred, on_boundary = _trust_region_step_eig(lam, V, a_h, Delta, p_h)
            for a in range(6):
                step[a] = d[a] * p_h[a]
            if step[5] < 0 and t[2] + step[5] <= min_depth:
                # cut the step short of the bound (trf's strictly feasible step-back)
                alpha = theta * (t[2] - min_depth) / -step[5]
                pred = 0.0
                for a in range(6):
                    p_h[a] *= alpha
                    step[a] *= alpha
                for a in range(6):
                    Ap = 0.0
                    for b in range(6):
                        Ap += A_h[a, b] * p_h[b]
                    pred -= p_h[a] * (g_h[a] + 0.5 * Ap)
            R_new = _rotvec_left(step[:3], R)
            t_new = t + step[3:]
            # trial point with its Jacobian (only ~20 % dearer than the residuals alone,
            # cheaper than a second pass after each accepted step)
            _residuals(F, x0, y0, angle_offset, outside, R_new, t_new, P, Pd, cam, r_new, J_new, True)
            nfev += 1
            cost_new, w_new, wc_new = _robust(r_new, loss, delta, curvature)
            cost_new += _tilt_terms(G, R_new, no_A, g, 0.5)
            actual = cost - cost_new
            step_h_norm = math.sqrt(np.sum(p_h * p_h))
            if pred > 0:
                ratio = actual / pred
            elif pred == 0 and actual == 0:
                ratio = 1.0
            else:
                ratio = 0.0
            if ratio < 0.25:
                Delta = 0.25 * step_h_norm
            elif ratio > 0.75 and step_h_norm > 0.95 * Delta:
                Delta *= 2.0
            step_norm = math.sqrt(np.sum(step * step))
            x_norm = math.sqrt(np.sum(omega * omega) + t[0] * t[0] + t[1] * t[1] + t[2] * t[2])
            f_ok = actual < ftol * cost and ratio > 0.25
            x_ok = step_norm < xtol * (xtol + x_norm)
            status = 4 if f_ok and x_ok else 2 if f_ok else 3 if x_ok else 0
            if status != 0:
                break
        if actual > 0:
            R = R_new
            t = t_new
            omega += step[:3]
            r, r_new = r_new, r
            J, J_new = J_new, J
            cost = cost_new
            njev += 1
            _normal_equations(r, J, w_new, wc_new, A, g)
            _tilt_terms(G, R, A, g, 0.5)
        if status != 0 or nfev >= max_nfev:
            break
    return R, t, status, nfev, njev, cost, r, J


@numba.njit(cache=True, nogil=True)
def _max_motion_px(R0, t0, R1, t1, P, cam):
    """Largest image displacement (px, with the distortion model) of the points ``P``
    (frame O) between poses (R0, t0) and (R1, t1): the stopping test's measure of how far
    a round moved the pose, in the units the residuals live in."""
    m = 0.0
    for i in range(P.shape[0]):
        X0, X1, X2 = _rotate_row(R0, P, i)
        Y0, Y1, Y2 = _rotate_row(R1, P, i)
        u0, v0 = _project_uv(X0 + t0[0], X1 + t0[1], X2 + t0[2], cam)
        u1, v1 = _project_uv(Y0 + t1[0], Y1 + t1[1], Y2 + t1[2], cam)
        m = max(m, math.sqrt((u1 - u0) ** 2 + (v1 - v0) ** 2))
    return m


def _project_compiled(camera: Camera, R: np.ndarray, t: np.ndarray, P: np.ndarray,
                      Pd: np.ndarray, jacobian: bool = True):
    """The compiled kernel's projection of ``R·P + t`` and of ``R·Pd + t`` (points a step
    along each edge): uv (N,2), theta (N,), and with ``jacobian`` the derivatives of uv
    (N,2,6) and theta (N,6) w.r.t. (ω, t), ω a small rotation left-multiplying ``R``
    (at ω = 0: what :func:`_project_local` gives for ``Q = R·P`` with rvec = 0)."""
    P = np.ascontiguousarray(P, np.float64).reshape(-1, 3)
    Pd = np.ascontiguousarray(Pd, np.float64).reshape(-1, 3)
    n = len(P)
    uv, th = np.empty((n, 2)), np.empty(n)
    J_uv, J_th = np.empty((n if jacobian else 0, 2, 6)), np.empty((n if jacobian else 0, 6))
    _project_edges_kernel(np.ascontiguousarray(R, np.float64), np.asarray(t, np.float64).reshape(3),
                          P, Pd, camera_vector(camera), uv, th, J_uv, J_th, bool(jacobian))
    return uv, th, (J_uv if jacobian else None), (J_th if jacobian else None)


@numba.njit(cache=True, nogil=True)
def _gather_round(pts, dirs, idx, step_m, max_points):
    # (P, D, P + step_m·D) of the points pts[idx] (all of them when idx has a negative
    # first entry), with max_points > 0 their subsample (np.linspace(0, n − 1, k).round():
    # i·step, the last n − 1, half to even): refine_pose's gathers, subsample and
    # P + step·D (float64 multiply, then add, as numpy) in one pass
    n = pts.shape[0] if (idx.shape[0] > 0 and idx[0] < 0) else idx.shape[0]
    k = n if (max_points <= 0 or n <= max_points) else max_points
    P = np.empty((k, 3))
    D = np.empty((k, 3))
    Pd = np.empty((k, 3))
    step = (n - 1) / (k - 1) if k > 1 else 0.0
    for i in range(k):
        j = i
        if k < n:  # (np.linspace of one point is its start)
            j = int(np.rint(i * step)) if (i < k - 1 or k == 1) else n - 1
        if not (idx.shape[0] > 0 and idx[0] < 0):
            j = idx[j]
        for a in range(3):
            P[i, a] = pts[j, a]
            D[i, a] = dirs[j, a]
            Pd[i, a] = pts[j, a] + step_m * dirs[j, a]
    return P, D, Pd


_ALL = np.array([-1], np.int64)


def gather_round(pts: np.ndarray, dirs: np.ndarray, idx: np.ndarray | None, step_m: float,
                 max_points: int = 0):
    """``(P, D, P + step_m·D)`` of ``pts[idx]``, ``dirs[idx]`` (all with ``idx`` None), with
    ``max_points`` > 0 their :func:`subsample`: what :func:`refine_pose` builds for a compiled
    round from a point source's output (the same values, one compiled pass)."""
    return _gather_round(np.ascontiguousarray(pts, np.float64), np.ascontiguousarray(dirs, np.float64),
                         _ALL if idx is None else np.ascontiguousarray(idx, np.int64), float(step_m),
                         int(max_points))


def subsample(n: int, max_points: int) -> np.ndarray:
    """Indices of at most ``max_points`` of ``n`` points, evenly strided (deterministic)."""
    if max_points <= 0 or n <= max_points:
        return np.arange(n)
    # strictly increasing for n > max_points (stride > 1), so no duplicates to remove
    return np.linspace(0, n - 1, max_points).round().astype(np.int64)


@dataclass
class RefineResult:
    """Outcome of :func:`refine_pose`.

    ``T_C_O`` refined pose (4×4); ``iterations`` optimizer iterations (Jacobian
    evaluations) over all re-selection rounds; ``converged`` True when the last round
    stopped on a tolerance (not the iteration budget) with the template view unchanged;
    ``cost`` mean robust loss per point at the end (px); ``view_id`` last template view;
    ``n_points`` points used in the last round.
    """

    T_C_O: np.ndarray
    iterations: int
    converged: bool
    cost: float
    view_id: int
    n_points: int
    evaluations: int = 0  # residual evaluations (compiled optimizer; scipy: Jacobian evaluations)


def refine_pose(tensor: DistanceTensor, camera: Camera, T_init: np.ndarray,
                point_source: PointSource, *, max_iterations: int = 50,
                huber_delta: float = 1.0, loss: str = "huber", reselect_every: int = 10,
                max_points: int = 300, min_depth_m: float = 0.1,
                direction_step_m: float = 0.01, optimizer: str = "lm",
                R_W_C: np.ndarray | None = None, tilt_sigma_deg: float = 0.0,
                stop_motion_px: float = 0.0, max_rounds: int = 0) -> RefineResult:
    """D²CO refinement of ``T_C_O`` on a DT3 tensor (paper §3.4).

    Minimises Σ ρ(DT3(u_i, v_i, θ_i)) (ρ Huber by default) over the 6-DoF pose subject to
    the cheirality bound ``t_z ≥ min_depth_m``, with the analytic Jacobian. Points come
    from ``point_source(T)`` (the template view nearest the current pose); they are
    re-selected every ``reselect_every`` iterations, when the pose is re-anchored
    (rotation parametrised as a small rotation vector ω left-multiplying the anchor
    rotation, about the lamp origin, so no Rodrigues singularity near 180° — ceiling lamps
    seen from below are near 180° from the camera frame).

    ``optimizer``:

    * ``"lm"`` (default): the compiled Levenberg–Marquardt of :func:`_lm_round` (IRLS
      robust weights, projected ``t_z`` bound, OpenCV's distortion model), ~20× faster.
    * ``"scipy"``: ``scipy.optimize.least_squares`` (trust-region reflective, which takes
      the robust loss and the bound) with ``cv2.projectPoints`` derivatives — the
      reference the compiled one is tested against (tests/test_d2co.py), and the path
      for a camera whose distortion the kernel does not cover (:func:`numba_supported`).

    Both count an iteration as a Jacobian evaluation and stop a round on scipy's
    tolerances (ftol 1e-6, xtol 1e-7, gtol 1e-8) or its evaluation budget.

    Level-mounting prior (not in the paper or D²CO): with the frame's camera rotation
    ``R_W_C`` (world z up, from the survey's pose sensor) and ``tilt_sigma_deg`` > 0, two
    residuals (x, y of the lamp's z axis in the world, divided by σ in rad: the world tilt
    over σ) join the DT3 residuals (px, unit weight): ceiling luminaires hang level, and
    the roll of a long narrow lamp about its axis, which moves its edges by a fraction of
    a pixel per degree, is otherwise held only by biased edges. The compiled LM adds it
    as a Gaussian term (:func:`_tilt_terms`); scipy's ``least_squares`` applies its robust
    loss to it as to the others. No ``R_W_C`` (a frame without a pose) or σ ≤ 0: no prior.

    Stopping on motion (``stop_motion_px`` > 0, compiled optimizer): the fit also stops,
    as converged, after a round that moved no point of the round by more than
    ``stop_motion_px`` in the image (:func:`_max_motion_px`) and left the template view
    unchanged. scipy's tolerances (ftol 1e-6 relative on a piecewise-bilinear cost, xtol
    1e-7 relative to |t| ≈ 4 m, i.e. 10⁻⁴ px) seldom fire on the DT3 cost within a
    round of ``reselect_every`` evaluations: on the lab survey 95 % of rounds ended on the
    budget, a third of them having moved the pose by < 0.05 px; and a round whose trial
    steps were all rejected (the trust region shrinking onto a kink of the bilinear DT3) is
    charged the whole budget, which is what put 92 of the 94 fits that reported 100
    iterations there (the pose had stopped). With the stop such a round reports the
    iterations it spent and converged. Measured (same cached inputs, ``/tmp/s5c/rerun.py``): 0.02 px keeps the
    identifications and pose medians of both surveys; each round restarting with trf's
    |x|-sized trust radius matters — carrying the last round's radius over (with a 0.05 px
    stop) lost 6 (lab) and 15 (demo, ≤ 10 m, ≥ 10°) correct identifications.

    Parameters
    ----------
    tensor : DT3 of the ROI (px).
    camera : frame intrinsics.
    T_init : (4,4) initial ``T_C_O`` (from FDCM selection), m.
    point_source : see :data:`PointSource`.
    max_iterations : total iteration budget (D²CO: 50–100).
    huber_delta : robust loss threshold, px (D²CO: 1.0).
    loss : ``linear | huber | soft_l1 | cauchy | arctan`` (scipy's definitions).
    reselect_every : iterations between template-view re-selections.
    max_points : at most this many points per round, evenly strided along the template.
    min_depth_m : lower bound of ``t_z`` (cheirality).
    direction_step_m : see :func:`project_edges`.
    optimizer : ``lm`` | ``scipy`` (see above).
    R_W_C, tilt_sigma_deg : the level-mounting prior (see above).
    stop_motion_px : see "Stopping on motion" (0: scipy's rules only).
    max_rounds : > 0: stop after this many re-selection rounds (not converged unless a
        round stopped on a tolerance). Refining on from the result continues exactly as
        one call would have (every round starts afresh from its pose): the early phase of
        the stage's early rejection (``stages/refinement.py``).
    """
    if optimizer not in ("lm", "scipy"):
        raise ValueError(f"optimizer must be lm | scipy, not {optimizer!r}")
    if loss not in _LOSSES:
        raise ValueError(f"loss must be one of {sorted(_LOSSES)}, not {loss!r}")
    compiled = optimizer == "lm" and numba_supported(camera)
    cam = camera_vector(camera) if compiled else None
    G = tilt_prior_matrix(R_W_C, tilt_sigma_deg)
    T = np.array(T_init, float)
    if T[2, 3] <= min_depth_m:
        T[2, 3] = min_depth_m + 1e-3
    total = 0
    converged = False
    prev_view = None
    view_id, n_pts, cost = -1, 0, float("nan")
    presampled = bool(getattr(point_source, "accepts_max_points", False))
    view_of = getattr(point_source, "view_of", None) or (lambda T_: point_source(T_)[0])
    rounds = 0
    no_r, no_J = np.zeros(0), np.zeros((0, 6))
    last = None  # (P, D, r, J) at the end of the previous round
    evals = 0
    # the round's points, their subsample and P + step·D in one compiled gather (issue 10)
    round_points = getattr(point_source, "round_points", None) if compiled else None
    while total < max_iterations and not (0 < max_rounds <= rounds):
        rounds += 1
        if round_points is not None:
            view_id, P, D, Pd = round_points(T, max_points, direction_step_m)
        else:
            view_id, P, D = point_source(T, max_points=max_points) if presampled else point_source(T)
            P, D = np.asarray(P, float), np.asarray(D, float)
            if 0 < max_points < len(P):  # (else subsample is every point: no gather, no copy)
                idx = subsample(len(P), max_points)
                P, D = P[idx], D[idx]
        n_pts = len(P)
        if n_pts == 0:
            break
        budget = int(min(reselect_every, max_iterations - total))
        if compiled:
            if round_points is None:
                Pd = np.ascontiguousarray(P + direction_step_m * D)
                P = np.ascontiguousarray(P)
            R0, t0 = np.ascontiguousarray(T[:3, :3]), T[:3, 3].copy()
            # the same points as the previous round (same view, same visible subset): its
            # final residuals and Jacobian are this round's first evaluation
            same = (last is not None and last[0].shape == P.shape and last[1].shape == D.shape
                    and bool((last[0] == P).all()) and bool((last[1] == D).all()))  # (np.array_equal's test)
            R, t, status, nfev, njev, c, r_end, J_end = _lm_round(
                tensor.values, float(tensor.x0), float(tensor.y0), tensor.angle_offset,
                float(tensor.outside_cost), R0, t0, P, Pd, cam, _LOSSES[loss], float(huber_delta),
                float(min_depth_m), budget, 1e-6, 1e-7, 1e-8, LM_CURVATURE, _X_SCALE, G,
                last[2] if same else no_r, last[3] if same else no_J)
            last = (P, D, r_end, J_end)
            if stop_motion_px > 0 and _max_motion_px(R0, t0, R, t, P, cam) < stop_motion_px:
                status = max(status, 5)  # stopped moving: a tolerance in px
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = t
        else:
            T, status, njev, c = _scipy_round(tensor, camera, T, P, D, loss, huber_delta,
                                              min_depth_m, direction_step_m, budget, G)
            nfev = njev
        total += int(max(njev, 1))
        evals += int(nfev) - (1 if compiled and same else 0)  # (a reused start is not recomputed)
        cost = float(2 * c / n_pts)
        stopped_on_tolerance = status > 0
        if not stopped_on_tolerance and njev <= 1:
            # no step accepted in the whole round: T is unchanged, so every further round
            # would get the same view and points and repeat this one exactly (a kink of the
            # piecewise-bilinear DT3 that no descent step gets past) — charge them, skip them
            total = max(total, max_iterations)
            break
        if stopped_on_tolerance and view_id == prev_view:
            converged = True
            break
        if stopped_on_tolerance and view_of(T) == view_id:
            converged = True
            break
        prev_view = view_id
    return RefineResult(T_C_O=T, iterations=total, converged=converged, cost=cost,
                        view_id=int(view_id), n_points=int(n_pts), evaluations=evals)


def tilt_prior_matrix(R_W_C: np.ndarray | None, tilt_sigma_deg: float) -> np.ndarray:
    """G (2,3) of the level-mounting prior (:func:`_tilt_terms`): the x, y rows of
    ``R_W_C`` over σ (rad); shape (0, 3) — no prior — without a rotation or with σ ≤ 0."""
    if R_W_C is None or not tilt_sigma_deg or tilt_sigma_deg <= 0:
        return np.zeros((0, 3))
    R = np.asarray(R_W_C, float).reshape(3, 3)
    if not np.all(np.isfinite(R)):
        return np.zeros((0, 3))
    return np.ascontiguousarray(R[:2, :] / math.radians(float(tilt_sigma_deg)))


def world_tilt_deg(T_C_O: np.ndarray, R_W_C: np.ndarray) -> float:
    """Angle (deg) between the lamp's z axis (emission direction) and world down −z_W."""
    n = np.asarray(R_W_C, float) @ np.asarray(T_C_O, float)[:3, 2]
    return math.degrees(math.acos(float(np.clip(-n[2], -1.0, 1.0))))


def _scipy_round(tensor: DistanceTensor, camera: Camera, T: np.ndarray, P: np.ndarray,
                 D: np.ndarray, loss: str, huber_delta: float, min_depth_m: float,
                 direction_step_m: float, budget: int, G: np.ndarray | None = None):
    """One re-selection round of the reference optimizer (``optimizer="scipy"``):
    ``least_squares`` trf from ``T`` with ω about the anchor ``T``'s rotation.
    Returns (T, status, njev, cost ½δ²Σρ)."""
    R0 = T[:3, :3].copy()
    Q = P @ R0.T
    Qd = (P + direction_step_m * D) @ R0.T
    cache: dict = {}

    def evaluate(x):
        key = x.tobytes()
        if key not in cache:
            cache.clear()
            uv, th, J_uv, J_th = _project_local(camera, x[:3], x[3:], Q, Qd)
            val, du, dv, dt = tensor.sample(uv[:, 0], uv[:, 1], th)
            J = du[:, None] * J_uv[:, 0] + dv[:, None] * J_uv[:, 1] + dt[:, None] * J_th
            if G is not None and len(G):
                # prior residuals G·Rot(x)·z0 with cv2.Rodrigues' exact rotvec derivative
                Rx, dR = cv2.Rodrigues(np.asarray(x[:3], float).reshape(3, 1))
                z0 = R0[:, 2]
                Jp = np.zeros((len(G), 6))
                Jp[:, :3] = G @ np.stack([dR[k].reshape(3, 3) @ z0 for k in range(3)], axis=1)
                val = np.concatenate([val, G @ (Rx @ z0)])
                J = np.vstack([J, Jp])
            cache[key] = (val, J)
        return cache[key]

    x0 = np.concatenate([np.zeros(3), T[:3, 3]])
    lb = np.array([-np.inf] * 5 + [min_depth_m])
    res = least_squares(lambda x: evaluate(x)[0], x0, jac=lambda x: evaluate(x)[1],
                        bounds=(lb, np.full(6, np.inf)), method="trf", loss=loss,
                        f_scale=huber_delta, max_nfev=budget, x_scale=np.full(6, _X_SCALE),
                        ftol=1e-6, xtol=1e-7, gtol=1e-8)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(res.x[:3]).as_matrix() @ R0
    T[:3, 3] = res.x[3:]
    return T, int(res.status), int(res.njev or 0), float(res.cost)


@dataclass
class ImageGradient:
    """Scharr gradient of a greyscale frame for scoring.

    ``gx``, ``gy`` (H,W) the normalised gradient: intensity slope per pixel with
    intensities scaled to [0, 1]; ``magnitude`` (H,W) its norm; ``direction`` (H,W) rad =
    atan2(g_v, g_u), computed on first access — scoring and the edge map only need it at
    a few thousand pixels (:meth:`direction_at`), and the whole-frame arctan2 was a third
    of the per-frame cost of the stage.
    """

    gx: np.ndarray
    gy: np.ndarray
    magnitude: np.ndarray

    @classmethod
    def from_image(cls, image: np.ndarray) -> "ImageGradient":
        img = np.asarray(image, np.float32) / 255.0
        # The Scharr kernel's response to a unit ramp is 32: scale to get the slope per px.
        gx = cv2.Scharr(img, cv2.CV_32F, 1, 0)
        gy = cv2.Scharr(img, cv2.CV_32F, 0, 1)
        gx /= 32.0  # exact (a power of two)
        gy /= 32.0
        return cls(gx=gx, gy=gy, magnitude=np.hypot(gx, gy))

    @property
    def direction(self) -> np.ndarray:
        if getattr(self, "_direction", None) is None:
            self._direction = np.arctan2(self.gy, self.gx)
        return self._direction

    def direction_at(self, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``direction[v, u]`` at integer pixels, without the whole-frame arctan2."""
        return np.arctan2(self.gy[v, u], self.gx[v, u])


def score_points(gradient: ImageGradient, uv: np.ndarray, theta_dir: np.ndarray, *,
                 grad_threshold: float = 0.02, offimage_score: float = 0.6) -> np.ndarray:
    """Per-point D²CO score |cos(g − n)| (see module docstring for the rules).

    Parameters
    ----------
    gradient : the frame's :class:`ImageGradient`.
    uv : (N,2) projected points, frame px.
    theta_dir : (N,) projected edge direction angles (rad); the normal is θ + π/2.
    grad_threshold : normalised magnitude a point's pixel must exceed to count.
    offimage_score : fixed score of a point outside the image.
    """
    H, W = gradient.magnitude.shape
    u, v = uv[:, 0], uv[:, 1]
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    s = np.full(len(uv), float(offimage_score))
    if inside.any():
        ui, vi = u[inside], v[inside]
        mag = cv2.remap(gradient.magnitude, ui.astype(np.float32).reshape(-1, 1),
                        vi.astype(np.float32).reshape(-1, 1), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE).ravel()
        g = gradient.direction_at(np.rint(vi).astype(int), np.rint(ui).astype(int))
        n = theta_dir[inside] + np.pi / 2
        s_in = np.abs(np.cos(g - n))
        s_in[mag <= grad_threshold] = 0.0
        s[inside] = s_in
    return s


@numba.njit(cache=True, nogil=True)
def _project_score_kernel(R, t, P, D, idx, step_m, cam, mag, gx, gy, grad_threshold, offimage, uv, theta):
    """:func:`project_edges` + :func:`score_points` of the points ``P[idx]`` (dirs ``D[idx]``)
    in one pass, without gathering them: fills ``uv`` (n,2), ``theta`` (n,) as
    project_edges does and returns the sum of the per-point scores. Hand-written (issue
    10): the two numpy/OpenCV passes over a full view (~7·10³ points) were ~1.3 ms per
    scored model. The magnitude is read as ``cv2.remap`` INTER_LINEAR reads a float32
    image at float32 coordinates (to an ulp: bilinear in float64, rounded to float32);
    the gradient at the nearest pixel (half to even, as ``np.rint``), its angle to the
    edge normal as a normalised cross product (score_points' float32 arctan2 and cos agree
    to ~1e-7 per point); ``grad_threshold`` compared as a float32 (numpy 2's weak
    python-float scalar)."""
    H, W = mag.shape
    thr = np.float32(grad_threshold)
    tot = 0.0
    half_pi = math.pi / 2
    for j in range(idx.shape[0]):
        i = idx[j]
        Y0, Y1, Y2 = _rotate_row(R, P, i)
        q0 = P[i, 0] + step_m * D[i, 0]
        q1 = P[i, 1] + step_m * D[i, 1]
        q2 = P[i, 2] + step_m * D[i, 2]
        W0 = R[0, 0] * q0 + R[0, 1] * q1 + R[0, 2] * q2
        W1 = R[1, 0] * q0 + R[1, 1] * q1 + R[1, 2] * q2
        W2 = R[2, 0] * q0 + R[2, 1] * q1 + R[2, 2] * q2
        u, v = _project_uv(Y0 + t[0], Y1 + t[1], Y2 + t[2], cam)
        ud, vd = _project_uv(W0 + t[0], W1 + t[1], W2 + t[2], cam)
        th = math.atan2(vd - v, ud - u)
        uv[j, 0] = u
        uv[j, 1] = v
        theta[j] = th
        if not (u >= 0 and u <= W - 1 and v >= 0 and v <= H - 1):
            tot += offimage
            continue
        # cv2.remap (OpenCV 5) reads at the float32 coordinates, bilinear, BORDER_REPLICATE;
        # its float32 result is matched to an ulp (tests/test_d2co.py)
        uf = float(np.float32(u))
        vf = float(np.float32(v))
        sx = int(math.floor(uf))
        sy = int(math.floor(vf))
        fx = uf - sx
        fy = vf - sy
        x1 = min(sx + 1, W - 1)
        y1 = min(sy + 1, H - 1)
        m = np.float32((mag[sy, sx] * (1 - fx) + mag[sy, x1] * fx) * (1 - fy)
                       + (mag[y1, sx] * (1 - fx) + mag[y1, x1] * fx) * fy)
        if m <= thr:
            continue
        pu = int(np.rint(u))
        pv = int(np.rint(v))
        # |cos(g − (θ + π/2))| with g = atan2(g_v, g_u) at the pixel, e = (eu, ev) the projected
        # edge step (θ = atan2(ev, eu)): |g_u·(−ev) + g_v·eu| / (|g|·|e|) — no arctan2 or cos
        a = float(gx[pv, pu])
        b = float(gy[pv, pu])
        eu = ud - u
        ev = vd - v
        ng = math.sqrt(a * a + b * b) * math.sqrt(eu * eu + ev * ev)
        if ng > 0.0:
            tot += abs(b * eu - a * ev) / ng
        else:  # atan2(0, 0) = 0: |cos(θ + π/2)|
            tot += abs(math.cos(th + half_pi))
    return tot


def project_and_score(gradient: ImageGradient, camera: Camera, T_C_O: np.ndarray, points: np.ndarray,
                      dirs: np.ndarray, idx: np.ndarray | None = None, *, grad_threshold: float = 0.02,
                      offimage_score: float = 0.6, direction_step_m: float = 0.01):
    """``(φ, uv, theta)`` of the points ``points[idx]`` (all with ``idx`` None) at ``T_C_O``:
    :func:`project_edges` and the mean of :func:`score_points`, in one compiled pass
    (:func:`_project_score_kernel`; the numpy path for a camera it does not cover).
    Measured against the two-pass path on every scored model of the demo and lab surveys:
    the same uv and theta, φ equal to 1e-6 (the float32 arctan2 may differ by an ulp)."""
    P = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
    D = np.ascontiguousarray(dirs, np.float64).reshape(-1, 3)
    idx = np.arange(len(P)) if idx is None else np.ascontiguousarray(idx, np.int64)
    n = len(idx)
    if n == 0:
        return 0.0, np.zeros((0, 2)), np.zeros(0)
    if not numba_supported(camera):
        uv, th = project_edges(camera, T_C_O[:3, :3], T_C_O[:3, 3], P[idx], D[idx], direction_step_m)
        return float(score_points(gradient, uv, th, grad_threshold=grad_threshold,
                                  offimage_score=offimage_score).mean()), uv, th
    uv, th = np.empty((n, 2)), np.empty(n)
    tot = _project_score_kernel(np.ascontiguousarray(T_C_O[:3, :3], np.float64),
                                np.ascontiguousarray(T_C_O[:3, 3], np.float64), P, D, idx,
                                float(direction_step_m), camera_vector(camera), gradient.magnitude,
                                gradient.gx, gradient.gy, float(grad_threshold), float(offimage_score), uv, th)
    return tot / n, uv, th


def score_pose(gradient: ImageGradient, camera: Camera, T_C_O: np.ndarray,
               points: np.ndarray, dirs: np.ndarray, *, grad_threshold: float = 0.02,
               offimage_score: float = 0.6, direction_step_m: float = 0.01) -> float:
    """D²CO score φ(Ω) ∈ [0, 1] of pose ``T_C_O`` with the given template points (§3.4)."""
    if len(points) == 0:
        return 0.0
    uv, th = project_edges(camera, T_C_O[:3, :3], T_C_O[:3, 3], points, dirs, direction_step_m)
    return float(score_points(gradient, uv, th, grad_threshold=grad_threshold,
                              offimage_score=offimage_score).mean())


# --------------------------------------------------------------------------------------
# Edge coverage (an identification term added to the paper's score; see stages/refinement.py)
#
# φ only asks whether the model's points lie on image edges: a smaller model whose
# outline fits inside a bigger lamp (model_3 inside model_1; model_1 inside model_4,
# same emitter, narrower frame, no louvres) scores as high as the true one. Coverage
# adds the converse: of the image edges inside the lamp's image region, which fraction
# the model explains. Both directions count a match when an edge of similar direction
# (same or adjacent of ``n_bins`` orientation bins over [0, π)) lies within ``radius_px``;
# the tolerance (not φ's exact-pixel gradient) is what makes sub-pixel structures such
# as 2 mm louvres count. Image edges: OpenCV Canny with hysteresis thresholds in the
# same normalised-gradient units as ``grad_threshold`` (Sobel's response to a unit
# slope of the 0..255 image is 8: threshold·255·8).


@dataclass
class EdgeMap:
    """Canny edges of a frame with the orientation bin of each edge's direction.

    ``bins`` (H, W) int8: orientation bin of the edge direction (gradient + π/2, mod π)
    in ``n_bins`` bins, −1 where there is no edge pixel.
    """

    bins: np.ndarray
    n_bins: int

    @classmethod
    def from_image(cls, image: np.ndarray, gradient: ImageGradient, low: float = 0.02,
                   high: float = 0.05, n_bins: int = 8) -> "EdgeMap":
        img = np.ascontiguousarray(image, np.uint8)
        ev, eu = np.nonzero(cv2.Canny(img, low * 255 * 8, high * 255 * 8, L2gradient=True))
        theta = np.mod(gradient.direction_at(ev, eu) + np.pi / 2, np.pi)  # at edge pixels only
        b = np.full(img.shape[:2], -1, np.int8)
        b[ev, eu] = np.minimum((theta * (n_bins / np.pi)).astype(np.int16), n_bins - 1).astype(np.int8)
        return cls(bins=b, n_bins=int(n_bins))


def _bin_distances(bins: np.ndarray, n_bins: int) -> np.ndarray:
    """(n_bins, h, w) distance (px) to the nearest marked pixel of bin b−1, b or b+1 (cyclic)."""
    h, w = bins.shape
    dt = np.empty((n_bins, h, w), np.float32)
    for b in range(n_bins):
        free = np.where(bins == b, 0, 255).astype(np.uint8)
        dt[b] = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) if (free == 0).any() \
            else np.float32(1e6)
    return np.minimum(np.minimum(dt, np.roll(dt, 1, axis=0)), np.roll(dt, -1, axis=0))


@dataclass
class Coverage:
    """Edge agreement of a projected model: ``precision`` fraction of its (in-image) points
    with an image edge nearby, ``recall`` fraction of the region's image edge pixels with a
    model point nearby, ``f`` their harmonic mean, ``n_edges`` image edge pixels counted."""

    precision: float
    recall: float
    f: float
    n_edges: int


def region_edge_pixels(edges: EdgeMap, region: np.ndarray) -> np.ndarray:
    """(E, 3) int64 ``(v, u, bin)`` of the image edge pixels inside the polygon ``region``
    (M,2) px — what :func:`edge_coverage`'s recall counts; computed once per blob and
    passed to it for every model compared."""
    H, W = edges.bins.shape
    rr = np.rint(np.asarray(region, float)).astype(np.int64).reshape(-1, 2)
    if len(rr) == 0:
        return np.zeros((0, 3), np.int64)
    x0, y0 = max(0, int(rr[:, 0].min())), max(0, int(rr[:, 1].min()))
    x1, y1 = min(W, int(rr[:, 0].max()) + 1), min(H, int(rr[:, 1].max()) + 1)
    if x1 <= x0 or y1 <= y0:
        return np.zeros((0, 3), np.int64)
    crop = edges.bins[y0:y1, x0:x1]
    mask = np.zeros(crop.shape, np.uint8)
    cv2.fillConvexPoly(mask, (rr - [x0, y0]).astype(np.int32).reshape(-1, 1, 2), 1)
    ev, eu = np.nonzero((mask > 0) & (crop >= 0))
    return np.stack([ev + y0, eu + x0, crop[ev, eu].astype(np.int64)], axis=1).astype(np.int64)


@numba.njit(cache=True, nogil=True)
def _bins_near(bins, oy, ox, pv, pu, pb, n_bins, radius):
    # For each query pixel (pv, pu) (frame px) of bin pb: is a pixel of ``bins`` (origin
    # (oy, ox), −1 = none) of the same or an adjacent (cyclic) bin within ``radius`` px?
    # The same test as the exact Euclidean distance transform per bin (DIST_MASK_PRECISE)
    # ≤ radius, by scanning the (2R+1)² window: 16 transforms per model were most of the
    # coverage's cost.
    h, w = bins.shape
    R = int(math.floor(radius))
    r2 = radius * radius
    out = np.zeros(pv.shape[0], np.bool_)
    for k in range(pv.shape[0]):
        y = pv[k] - oy
        x = pu[k] - ox
        b = pb[k]
        hit = False
        for dy in range(-R, R + 1):
            yy = y + dy
            if yy < 0 or yy >= h:
                continue
            for dx in range(-R, R + 1):
                xx = x + dx
                if xx < 0 or xx >= w or dx * dx + dy * dy > r2:
                    continue
                c = bins[yy, xx]
                if c < 0:
                    continue
                d = abs(int(c) - b) % n_bins
                if min(d, n_bins - d) <= 1:
                    hit = True
                    break
            if hit:
                break
        out[k] = hit
    return out


@numba.njit(cache=True, nogil=True)
def _raster(h, w, oy, ox, pv, pu, pb):
    # model points → a bin map (origin (oy, ox)); a later point overwrites an earlier one
    # on the same pixel, as numpy's fancy assignment does
    out = np.full((h, w), -1, np.int8)
    for k in range(pv.shape[0]):
        y = pv[k] - oy
        x = pu[k] - ox
        if 0 <= y < h and 0 <= x < w:
            out[y, x] = pb[k]
    return out


@numba.njit(cache=True, nogil=True)
def _coverage_points(uv, theta, H, W, B):
    # (pv, pu, pb) of the points whose nearest pixel (np.rint: half to even) lies in the
    # H×W image, in order, pb = min(int(mod(θ, π)·B/π), B − 1) — edge_coverage's numpy
    # passes (rint, astype, mask, mod, three gathers: ~20 array operations per model) in
    # one. np.mod's floats: fmod, plus π when negative (npy_divmod); a NaN angle gives
    # astype's INT64_MIN. The in-image test is on the rounded floats (astype of an
    # out-of-range value is INT64_MIN on x86: outside, as here).
    n = uv.shape[0]
    pv = np.empty(n, np.int64)
    pu = np.empty(n, np.int64)
    pb = np.empty(n, np.int64)
    scale = B / math.pi
    m = 0
    for i in range(n):
        ru = np.rint(uv[i, 0])
        rv = np.rint(uv[i, 1])
        if not (ru >= 0 and ru < W and rv >= 0 and rv < H):
            continue
        th = theta[i]
        md = th if -math.pi < th < math.pi else np.fmod(th, math.pi)  # (fmod of |θ| < π is θ: atan2's range)
        if md != 0.0:
            if md < 0:
                md += math.pi
        else:
            md = 0.0
        x = md * scale
        b = np.int64(-9223372036854775808) if x != x else np.int64(x)
        pu[m] = np.int64(ru)
        pv[m] = np.int64(rv)
        pb[m] = min(b, B - 1)
        m += 1
    return pv[:m], pu[:m], pb[:m]


def edge_coverage(edges: EdgeMap, uv: np.ndarray, theta_dir: np.ndarray, region: np.ndarray,
                  radius_px: float = 2.0, region_pixels: np.ndarray | None = None) -> Coverage:
    """Coverage of projected model points ``uv`` (N,2) px with directions ``theta_dir`` (rad)
    against the image edges inside the polygon ``region`` (M,2) px (the lamp's image region,
    common to every model compared for a blob). ``region_pixels``: that region's
    :func:`region_edge_pixels`, if the caller holds them (else computed here).

    A model point counts at its nearest pixel (points off the image do not count); a point
    and an edge pixel match when their orientation bins are equal or adjacent and their
    pixel centres are within ``radius_px`` (:func:`_edge_coverage_dt` is the same by
    per-bin distance transforms, the definition the tests check this against)."""
    H, W = edges.bins.shape
    B = edges.n_bins
    uv = np.ascontiguousarray(uv, np.float64).reshape(-1, 2)
    if len(uv) == 0:
        return Coverage(0.0, 0.0, 0.0, 0)
    th = np.ascontiguousarray(np.broadcast_to(np.asarray(theta_dir, np.float64), (len(uv),)))
    pv, pu, pb = _coverage_points(uv, th, H, W, B)  # the in-image points' pixels and bins, in order
    if not len(pv):
        return Coverage(0.0, 0.0, 0.0, 0)
    prec = float(np.count_nonzero(_bins_near(edges.bins, 0, 0, pv, pu, pb, B, float(radius_px)))) / len(pv)
    rp = region_edge_pixels(edges, region) if region_pixels is None else region_pixels
    if len(rp) == 0:
        rec = 1.0
    else:
        m = int(np.floor(radius_px)) + 1
        y0, x0 = max(0, int(rp[:, 0].min()) - m), max(0, int(rp[:, 1].min()) - m)
        y1, x1 = min(H, int(rp[:, 0].max()) + m + 1), min(W, int(rp[:, 1].max()) + m + 1)
        model = _raster(y1 - y0, x1 - x0, y0, x0, pv, pu, pb)
        rec = float(np.count_nonzero(_bins_near(model, y0, x0, np.ascontiguousarray(rp[:, 0]),
                                                np.ascontiguousarray(rp[:, 1]), np.ascontiguousarray(rp[:, 2]),
                                                B, float(radius_px)))) / len(rp)
    f = 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
    return Coverage(prec, rec, f, int(len(rp)))


def _edge_coverage_dt(edges: EdgeMap, uv: np.ndarray, theta_dir: np.ndarray, region: np.ndarray,
                      radius_px: float = 2.0) -> Coverage:
    """:func:`edge_coverage` by per-bin distance transforms of a crop (its first
    implementation, 16 ``cv2.distanceTransform`` per model): the reference the window scan
    is tested against."""
    H, W = edges.bins.shape
    B = edges.n_bins
    pad = int(np.ceil(radius_px)) + 2
    x0 = int(max(0, np.floor(min(region[:, 0].min(), uv[:, 0].min())) - pad))
    y0 = int(max(0, np.floor(min(region[:, 1].min(), uv[:, 1].min())) - pad))
    x1 = int(min(W, np.ceil(max(region[:, 0].max(), uv[:, 0].max())) + pad + 1))
    y1 = int(min(H, np.ceil(max(region[:, 1].max(), uv[:, 1].max())) + pad + 1))
    if x1 <= x0 or y1 <= y0 or len(uv) == 0:
        return Coverage(0.0, 0.0, 0.0, 0)
    img_bins = edges.bins[y0:y1, x0:x1]
    h, w = img_bins.shape
    # model points → pixels of the crop, with their bins
    pu = np.rint(uv[:, 0] - x0).astype(np.int64)
    pv = np.rint(uv[:, 1] - y0).astype(np.int64)
    inside = (pu >= 0) & (pu < w) & (pv >= 0) & (pv < h)
    pb = np.minimum((np.mod(theta_dir, np.pi) * (B / np.pi)).astype(np.int64), B - 1)
    if not inside.any():
        return Coverage(0.0, 0.0, 0.0, 0)
    d_img = _bin_distances(img_bins, B)
    prec = float(np.mean(d_img[pb[inside], pv[inside], pu[inside]] <= radius_px))
    model_bins = np.full((h, w), -1, np.int8)
    model_bins[pv[inside], pu[inside]] = pb[inside]
    d_mod = _bin_distances(model_bins, B)
    mask = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(mask, np.rint(region - [x0, y0]).astype(np.int32).reshape(-1, 1, 2), 1)
    ev, eu = np.nonzero((mask > 0) & (img_bins >= 0))
    if len(ev) == 0:
        rec = 1.0
    else:
        rec = float(np.mean(d_mod[img_bins[ev, eu], ev, eu] <= radius_px))
    f = 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
    return Coverage(prec, rec, f, int(len(ev)))


# --------------------------------------------------------------------------------------
# Sub-pixel polish on the ROI's line segments (after the DT3 refinement)
#
# DT3 is built from segments rasterised to integer pixels (lampflow.chamfer: LINE_8), and
# a bilinear V has its minimum at a pixel node, so the D²CO minimum is only pixel-accurate
# (±0.5 px per straight edge); its Huber loss also keeps a unit pull on template edges
# with no image edge under them (a housing against a same-grey background) from up to the
# truncation distance. The polish minimises instead, over the same 6-DoF pose, the exact
# signed distance (px) of each projected template point to the *line* of the LSD segment
# of similar direction it lies on (ICP point-to-line: associations fixed within a round,
# re-made between rounds), with a gate — a point with no such segment within
# ``max_dist_px`` has no residual at all. Hand-written (numba): ~20 segments × 300 points
# and a 6×6 Levenberg–Marquardt per round, a few µs each, where a scipy/KD-tree round trip
# would cost more than the whole D²CO refinement.


@dataclass
class SegmentSet:
    """Image line segments for :func:`polish_pose`: start points ``a`` (S,2) px, unit
    directions ``d`` (S,2), unit normals ``n`` (S,2), lengths (S,) px, direction angles
    ``angle`` (S,) rad in [0, π)."""

    a: np.ndarray
    d: np.ndarray
    n: np.ndarray
    length: np.ndarray
    angle: np.ndarray

    @classmethod
    def from_array(cls, segs: np.ndarray, offset_px: float = 0.0,
                   min_length_px: float = 0.0) -> "SegmentSet":
        """From (S,4) ``(x0, y0, x1, y1)`` frame px (the tensors stage's ``segments``);
        ``offset_px`` is added to every coordinate (OpenCV's LSD at scale 0.8 reports
        edges 0.125 px up-left of the pixel-centre convention, lampflow.chamfer)."""
        s = np.asarray(segs, np.float64).reshape(-1, 4) + float(offset_px)
        e = s[:, 2:] - s[:, :2]
        L = np.hypot(e[:, 0], e[:, 1])
        keep = L > max(float(min_length_px), 1e-9)
        s, e, L = s[keep], e[keep], L[keep]
        d = e / L[:, None]
        return cls(a=np.ascontiguousarray(s[:, :2]), d=np.ascontiguousarray(d),
                   n=np.ascontiguousarray(np.stack([-d[:, 1], d[:, 0]], axis=1)),
                   length=np.ascontiguousarray(L),
                   angle=np.ascontiguousarray(np.mod(np.arctan2(d[:, 1], d[:, 0]), np.pi)))

    def __len__(self) -> int:
        return len(self.length)

    def subset(self, keep: np.ndarray) -> "SegmentSet":
        keep = np.asarray(keep, bool)
        return SegmentSet(*(np.ascontiguousarray(x[keep]) for x in (self.a, self.d, self.n, self.length, self.angle)))

    def bright_side(self, image: np.ndarray, offset_px: float = 1.5, n_samples: int = 5) -> np.ndarray:
        """(S,) median over ``n_samples`` points along each segment of the brighter of the
        two image intensities (bilinear) ``offset_px`` either side of it: a segment on the
        boundary of a saturated region has ~255 there (the lit emitter's outline, dilated
        by saturation and glare)."""
        if not len(self):
            return np.zeros(0)
        f = (np.arange(n_samples) + 0.5) / n_samples
        q = self.a[:, None, :] + f[None, :, None] * self.length[:, None, None] * self.d[:, None, :]
        side = []
        for sgn in (1.0, -1.0):
            pq = (q + sgn * offset_px * self.n[:, None, :]).reshape(-1, 2).astype(np.float32)
            side.append(cv2.remap(np.asarray(image, np.float32), pq[:, :1].copy(), pq[:, 1:].copy(),
                                  cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(len(self), n_samples))
        return np.median(np.maximum(side[0], side[1]), axis=1)


@numba.njit(cache=True, nogil=True)
def _associate(uv, th, A, D, N, L, ang, ang_tol, max_dist, ext, idx):
    """For each point (uv, direction θ): the segment of direction within ``ang_tol`` (mod π)
    whose extent (± ``ext`` px along it) holds the point's foot and whose line is nearest,
    if nearer than ``max_dist`` (px); −1 if none. Returns the number associated."""
    cnt = 0
    for i in range(uv.shape[0]):
        t = th[i] - math.pi * math.floor(th[i] / math.pi)
        best = -1
        bd = max_dist
        for j in range(A.shape[0]):
            da = abs(t - ang[j])
            da = min(da, math.pi - da)
            if da > ang_tol:
                continue
            px = uv[i, 0] - A[j, 0]
            py = uv[i, 1] - A[j, 1]
            s = px * D[j, 0] + py * D[j, 1]
            if s < -ext or s > L[j] + ext:
                continue
            dp = abs(px * N[j, 0] + py * N[j, 1])
            if dp < bd:
                bd = dp
                best = j
        idx[i] = best
        if best >= 0:
            cnt += 1
    return cnt


@numba.njit(cache=True, nogil=True)
def _line_residuals(R, t, P, w, cam, A, N, idx, r, J):
    """Signed distance (px) of each associated projected point to its segment's line,
    and its Jacobian w.r.t. (ω, t) (ω left-multiplying R); ``w`` per-point weights
    (applied to r and J). Returns Σ (w·r)² ."""
    c = 0.0
    for i in range(P.shape[0]):
        j = idx[i]
        if j < 0:
            r[i] = 0.0
            for k in range(6):
                J[i, k] = 0.0
            continue
        Y0, Y1, Y2 = _rotate_row(R, P, i)
        u, v, a0, a1, a2, c0, c1, c2 = _project(Y0 + t[0], Y1 + t[1], Y2 + t[2], cam)
        nx, ny = N[j, 0], N[j, 1]
        wi = w[i]
        r[i] = wi * (nx * (u - A[j, 0]) + ny * (v - A[j, 1]))
        g0 = wi * (nx * a0 + ny * c0)
        g1 = wi * (nx * a1 + ny * c1)
        g2 = wi * (nx * a2 + ny * c2)
        J[i, 0] = Y1 * g2 - Y2 * g1
        J[i, 1] = Y2 * g0 - Y0 * g2
        J[i, 2] = Y0 * g1 - Y1 * g0
        J[i, 3] = g0
        J[i, 4] = g1
        J[i, 5] = g2
        c += r[i] * r[i]
    return c


@numba.njit(cache=True, nogil=True)
def _huber_cost(r, delta):
    c = 0.0
    for i in range(r.shape[0]):
        a = abs(r[i])
        c += a * a if a <= delta else 2 * delta * a - delta * delta
    return c


@numba.njit(cache=True, nogil=True)
def _polish_round(R, t, P, w, cam, A, N, idx, delta, max_iter, min_depth, prior, acc0, G):
    """Levenberg–Marquardt (IRLS Huber, δ px) on the point-to-line residuals with fixed
    associations, from (R, t); ``prior`` (6,6) PSD adds the quadratic pull ΔxᵀQΔx (px²) to
    an anchor pose, Δx the (ω, Δt) from the anchor, ``acc0`` at the start (steps add up:
    first order in ω). ``G`` (2,3): the level-mounting prior |G·z_C|² (:func:`_tilt_terms`,
    same units as the squared px residuals); shape (0, 3): none.
    Returns (R, t, iterations, cost)."""
    n = P.shape[0]
    r = np.empty(n)
    J = np.empty((n, 6))
    rn = np.empty(n)
    Jn = np.empty((n, 6))
    H = np.empty((6, 6))
    g = np.empty(6)
    R0 = R.copy()
    t0 = t.copy()
    acc = acc0.copy()  # accumulated (ω, Δt) from the anchor, for the prior
    Q = prior
    no_A = np.empty((0, 0))
    _line_residuals(R, t, P, w, cam, A, N, idx, r, J)
    cost = _huber_cost(r, delta)
    cost += acc @ (Q @ acc)
    cost += _tilt_terms(G, R, no_A, g, 1.0)
    lam = 1e-3
    it = 0
    while it < max_iter:
        it += 1
        H[:, :] = 0.0
        g[:] = 0.0
        for i in range(n):
            ai = abs(r[i])
            wi = 1.0 if ai <= delta else delta / ai
            for a in range(6):
                g[a] += wi * r[i] * J[i, a]
                for b in range(a, 6):
                    H[a, b] += wi * J[i, a] * J[i, b]
        for a in range(6):
            for b in range(a):
                H[a, b] = H[b, a]
        _tilt_terms(G, R, H, g, 1.0)
        H += Q
        g += Q @ acc
        improved = False
        for _ in range(10):
            M = H.copy()
            for a in range(6):
                M[a, a] += lam * max(H[a, a], 1e-12)
            s = np.linalg.solve(M, -g)
            Rn = _rotvec_left(s[:3], R)
            tn = t + s[3:]
            if tn[2] < min_depth:
                lam *= 4.0
                continue
            _line_residuals(Rn, tn, P, w, cam, A, N, idx, rn, Jn)
            cn = _huber_cost(rn, delta)
            cn += _tilt_terms(G, Rn, no_A, g, 1.0)
            an = acc + s
            cn += an @ (Q @ an)
            if cn < cost:
                R, t = Rn, tn
                r, rn = rn, r
                J, Jn = Jn, J
                acc += s
                small = cost - cn < 1e-10 * (1.0 + cost)
                cost = cn
                lam = max(lam / 3.0, 1e-9)
                improved = True
                break
            lam *= 4.0
        if not improved or small:
            break
        sn = s[0] ** 2 + s[1] ** 2 + s[2] ** 2 + 1e4 * (s[3] ** 2 + s[4] ** 2 + s[5] ** 2)
        if sn < 1e-12:  # < 1 µrad and 0.01 mm
            break
    return R, t, it, cost, acc


@numba.njit(cache=True, nogil=True)
def _polish_round_offset(R, t, P, w, cam, A, N, idx, delta, max_iter, min_depth, G, nseg, b0, b_weight):
    """:func:`_polish_round` (no anchor prior) with a 7th unknown ``b`` (px): one outward
    offset common to the shoulder targets (association index ≥ ``nseg``; their normals point
    outwards), residual n·(uv − a) + b there. Where the lit region's edge leaves saturation
    relative to the emitter's outline depends on the emitter's brightness at its rim (the
    synth: intensity, dirt, the tube pattern), so the shoulder lies a lamp-dependent
    ±0.4 px off it (lab s303 f600 at ground-truth poses, /tmp/s8b/h/shoulder.py): with ``b``
    free, that offset no longer reads as a scale, i.e. a depth error. ``b_weight`` (1/σ²,
    px⁻²) is the pull of b towards 0 (a residual √b_weight·b). Returns (R, t, it, cost, b)."""
    n = P.shape[0]
    r = np.empty(n)
    J = np.empty((n, 6))
    rn = np.empty(n)
    Jn = np.empty((n, 6))
    H = np.empty((7, 7))
    g = np.empty(7)
    g6 = np.empty(6)
    H6 = np.empty((6, 6))
    no_A = np.empty((0, 0))
    b = b0
    _line_residuals(R, t, P, w, cam, A, N, idx, r, J)
    for i in range(n):
        if idx[i] >= nseg:
            r[i] += w[i] * b
    cost = _huber_cost(r, delta) + b_weight * b * b + _tilt_terms(G, R, no_A, g6, 1.0)
    lam = 1e-3
    it = 0
    small = False
    while it < max_iter:
        it += 1
        H[:, :] = 0.0
        g[:] = 0.0
        for i in range(n):
            ai = abs(r[i])
            wi = 1.0 if ai <= delta else delta / ai
            jb = w[i] if idx[i] >= nseg else 0.0
            for a in range(6):
                g[a] += wi * r[i] * J[i, a]
                for c in range(a, 6):
                    H[a, c] += wi * J[i, a] * J[i, c]
                H[a, 6] += wi * J[i, a] * jb
            g[6] += wi * r[i] * jb
            H[6, 6] += wi * jb * jb
        for a in range(7):
            for c in range(a):
                H[a, c] = H[c, a]
        H6[:, :] = 0.0
        g6[:] = 0.0
        _tilt_terms(G, R, H6, g6, 1.0)
        for a in range(6):
            g[a] += g6[a]
            for c in range(6):
                H[a, c] += H6[a, c]
        H[6, 6] += b_weight
        g[6] += b_weight * b
        improved = False
        for _ in range(10):
            M = H.copy()
            for a in range(7):
                M[a, a] += lam * max(H[a, a], 1e-12)
            s = np.linalg.solve(M, -g)
            Rn = _rotvec_left(s[:3], R)
            tn = t + s[3:6]
            bn = b + s[6]
            if tn[2] < min_depth:
                lam *= 4.0
                continue
            _line_residuals(Rn, tn, P, w, cam, A, N, idx, rn, Jn)
            for i in range(n):
                if idx[i] >= nseg:
                    rn[i] += w[i] * bn
            cn = _huber_cost(rn, delta) + b_weight * bn * bn + _tilt_terms(G, Rn, no_A, g6, 1.0)
            if cn < cost:
                R, t, b = Rn, tn, bn
                r, rn = rn, r
                J, Jn = Jn, J
                small = cost - cn < 1e-10 * (1.0 + cost)
                cost = cn
                lam = max(lam / 3.0, 1e-9)
                improved = True
                break
            lam *= 4.0
        if not improved or small:
            break
        sn = s[0] ** 2 + s[1] ** 2 + s[2] ** 2 + 1e4 * (s[3] ** 2 + s[4] ** 2 + s[5] ** 2) + 1e-4 * s[6] ** 2
        if sn < 1e-12:
            break
    return R, t, it, cost, b


def saturation_shoulder(image: np.ndarray, uv: np.ndarray, theta: np.ndarray, *,
                        search_px: float = 4.0, step_px: float = 0.25, drop: float = 6.0,
                        min_plateau: float = 230.0, min_contrast: float = 40.0):
    """Where each point's intensity profile across its edge leaves saturation.

    The lit emitter is saturated, and saturation plus glare spread its light outwards: the
    grey-level step an edge detector (LSD) finds lies ≈ 1.5 px outside the emitter's true
    outline (measured on the demo survey at ground-truth poses: the median profile across
    the rim is flat at the clip level up to the outline, then decays over 2–3 px, with its
    half level and steepest slope 1.5 px out). The outline is where the profile *leaves*
    the plateau: the first crossing of (plateau − ``drop``) going outwards.

    For each point ``uv`` (N,2) px with projected edge direction ``theta`` (N,), the profile
    is sampled (bilinear) along the edge normal over ±``search_px``; the bright side is
    "inside". Returns ``(ok, s, n)``: ``ok`` (N,) bool — a plateau ≥ ``min_plateau`` on the
    inside end, a crossing, and ≥ ``min_contrast`` grey levels of fall by the outside end;
    ``s`` (N,) px signed offset of the crossing along ``n``; ``n`` (N,2) the unit normal
    pointing outwards (from the bright side)."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    n = np.stack([-np.sin(theta), np.cos(theta)], axis=1)
    xs = np.arange(-search_px, search_px + 1e-9, step_px)
    img = np.asarray(image, np.float32)
    q = (uv[:, None, :] + xs[None, :, None] * n[:, None, :]).reshape(-1, 2).astype(np.float32)
    prof = cv2.remap(img, q[:, :1].copy(), q[:, 1:].copy(), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).reshape(len(uv), len(xs))
    flip = prof[:, 0] < prof[:, -1]  # bright side must be at negative x
    prof[flip] = prof[flip, ::-1]
    n[flip] *= -1
    plateau = prof[:, 0]
    level = plateau - drop
    below = prof < level[:, None]
    k = np.argmax(below, axis=1)  # first sample under the level, from inside
    ok = (plateau >= min_plateau) & below.any(axis=1) & (k > 0) & (plateau - prof[:, -1] >= min_contrast)
    k = np.maximum(k, 1)
    r = np.arange(len(uv))
    p0, p1 = prof[r, k - 1], prof[r, k]
    frac = np.where(p0 > p1, (p0 - level) / np.maximum(p0 - p1, 1e-6), 0.0)
    s = xs[k - 1] + frac * step_px
    return ok, s, n


@dataclass
class PolishResult:
    """Outcome of :func:`polish_pose`: the pose, LM iterations over all rounds, the number
    of points associated in the last round and the RMS point-to-line distance there (px);
    ``shoulder_offset_px``: the shoulder targets' fitted common outward offset (px; 0 unless
    ``shoulder_offset_sigma_px`` > 0)."""

    T_C_O: np.ndarray
    iterations: int
    n_associated: int
    rms_px: float
    rounds: int
    shoulder_offset_px: float = 0.0


def polish_pose(segments: SegmentSet, camera: Camera, T_init: np.ndarray,
                point_source: PointSource, *, max_points: int = 300,
                max_dist_px: float = 2.0, angle_tol_deg: float = 10.0, extend_px: float = 1.0,
                huber_delta: float = 0.5, rounds: int = 4, iterations: int = 10,
                min_associated: int = 12, prior_rot: float = 0.0, prior_t: float = 0.0,
                R_W_C: np.ndarray | None = None, tilt_sigma_deg: float = 0.0,
                min_depth_m: float = 0.1,
                weights: Callable | None = None, max_step_px: float = 1.5,
                image: np.ndarray | None = None, rim: Callable | None = None,
                rim_drop: float = 6.0, rim_search_px: float = 4.0,
                shoulder_offset_sigma_px: float = 0.0) -> PolishResult:
    """Sub-pixel polish of a refined pose on the ROI's line segments (see the section
    comment above). Each round takes the points of the template view nearest the current
    pose (``point_source``), projects them, associates each with the segment of similar
    direction (``angle_tol_deg``) whose line is nearest within ``max_dist_px`` (its foot
    within the segment ± ``extend_px``), then runs ``iterations`` of LM with those
    associations fixed. It stops when the associations repeat. With fewer than
    ``min_associated`` associated points, or when the polished pose moves any used point
    by more than ``max_step_px`` from where the refined pose put it, the input pose is
    returned unchanged (the polish is a local correction, not a second search).
    ``weights(P)`` (optional) gives per-point weights of the residuals. ``prior_rot`` (px
    per rad) and ``prior_t`` (px per m) pull the pose towards the input one (a residual
    per unknown; 0 = none): the roll of a long narrow lamp about its axis moves its
    edges by a fraction of a pixel per degree and is easily dragged by a biased edge.
    ``R_W_C`` and ``tilt_sigma_deg`` > 0 add the level-mounting prior instead (as in
    :func:`refine_pose`: the lamp's world tilt over σ, against the px residuals).

    Emitter outline: with ``image`` and ``rim(P)`` (bool mask of the template points on the
    emitter outline), those points are not matched to segments but to the
    :func:`saturation_shoulder` of the image profile across them (their own target line
    through the shoulder, along the projected edge), which is where the saturated
    emitter ends rather than where its glare fades; rim points without a clear shoulder
    get no residual. How far out the clipped region reaches still depends on the emitter's
    brightness at its rim (±0.4 px per lamp at ground-truth poses, lab s303 f600): with
    ``shoulder_offset_sigma_px`` > 0 (and no ``prior_rot`` / ``prior_t``) one outward
    offset common to the shoulder targets is fitted with the pose (prior N(0, σ²) px,
    :func:`_polish_round_offset`), so it is not taken for a depth change; the housing's
    segments then set the scale (``PolishResult.shoulder_offset_px``)."""
    T = np.array(T_init, float)
    if len(segments) == 0 or camera is None or not numba_supported(camera):
        return PolishResult(T, 0, 0, float("nan"), 0)
    cam = camera_vector(camera)
    presampled = bool(getattr(point_source, "accepts_max_points", False))
    tol = math.radians(float(angle_tol_deg))
    total, n_ass, rms, prev, k = 0, 0, float("nan"), None, 0
    R, t = np.ascontiguousarray(T[:3, :3]), T[:3, 3].copy()
    P = None
    acc = np.zeros(6)
    Q = np.diag(np.array([prior_rot] * 3 + [prior_t] * 3, np.float64) ** 2)
    G = tilt_prior_matrix(R_W_C, tilt_sigma_deg)

    def points_at(R, t):
        Tk = np.eye(4)
        Tk[:3, :3], Tk[:3, 3] = R, t
        _, P, D = point_source(Tk, max_points=max_points) if presampled else point_source(Tk)
        idx_s = subsample(len(P), max_points)
        return np.ascontiguousarray(np.asarray(P, float)[idx_s]), np.asarray(D, float)[idx_s]

    def targets(R, t, P, D):
        """Association of each point: index into the (segment + rim-target) lines A, N."""
        uv, th = project_edges(camera, R, t, P, D)
        idx = np.empty(len(P), np.int64)
        _associate(uv, th, segments.a, segments.d, segments.n, segments.length,
                   segments.angle, tol, float(max_dist_px), float(extend_px), idx)
        A, N = segments.a, segments.n
        if image is not None and rim is not None:
            if hasattr(rim, "classify"):  # the lit outline for this camera position (RimMask)
                on_rim, drop = rim.classify(P, -R.T @ t)
                idx[drop] = -1
            else:
                on_rim = np.asarray(rim(P), bool)
            idx[on_rim] = -1
            ri = np.flatnonzero(on_rim)
            if len(ri):
                ok, sh, nr = saturation_shoulder(image, uv[ri], th[ri], drop=rim_drop, search_px=rim_search_px)
                ok &= np.abs(sh) <= max_dist_px
                ri, sh, nr = ri[ok], sh[ok], nr[ok]
                A = np.ascontiguousarray(np.concatenate([A, uv[ri] + sh[:, None] * nr]))
                N = np.ascontiguousarray(np.concatenate([N, nr]))
                idx[ri] = len(segments) + np.arange(len(ri))
        return idx, A, N, int(np.sum(idx >= 0))

    T_guard = T
    # shoulder targets' common outward offset as a 7th unknown (σ > 0; needs the shoulder
    # targets, and no anchor prior: prior_rot / prior_t are not combined with it)
    use_b = (shoulder_offset_sigma_px > 0 and image is not None and rim is not None
             and prior_rot == 0 and prior_t == 0)
    b_off, b_weight = 0.0, (1.0 / float(shoulder_offset_sigma_px) ** 2 if shoulder_offset_sigma_px > 0 else 0.0)
    for k in range(1, int(rounds) + 1):
        P, D = points_at(R, t)
        if len(P) == 0:
            break
        idx, A, N, n_ass = targets(R, t, P, D)
        if n_ass < min_associated:
            break
        if prev is not None and len(prev) == len(idx) and np.array_equal(prev, idx):
            break
        prev = idx
        w = np.ones(len(P)) if weights is None else np.ascontiguousarray(weights(P), np.float64)
        if use_b:
            R, t, it, c, b_off = _polish_round_offset(R, t, P, w, cam, A, N, idx, float(huber_delta),
                                                      int(iterations), float(min_depth_m), G,
                                                      len(segments), b_off, b_weight)
        else:
            R, t, it, c, acc = _polish_round(R, t, P, w, cam, A, N, idx,
                                             float(huber_delta), int(iterations), float(min_depth_m),
                                             Q, acc, G)
        total += int(it)
        rms = math.sqrt(2 * c / max(n_ass, 1))  # ~RMS for inliers (Huber cost ~ r² there)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, t
    if n_ass < min_associated or P is None or not len(P):
        return PolishResult(T, total, n_ass, rms, k)
    # local-correction guard: no point of the final set may move more than max_step_px
    uv0, _ = project_edges(camera, T_guard[:3, :3], T_guard[:3, 3], P, np.zeros_like(P) + [1.0, 0, 0])
    uv1, _ = project_edges(camera, out[:3, :3], out[:3, 3], P, np.zeros_like(P) + [1.0, 0, 0])
    if np.max(np.hypot(*(uv1 - uv0).T)) > max_step_px:
        return PolishResult(T, total, n_ass, rms, k)
    return PolishResult(out, total, n_ass, rms, k, float(b_off))
