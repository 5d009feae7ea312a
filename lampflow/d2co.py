"""D²CO: direct directional chamfer optimisation of a lamp pose, and its score (paper §3.4).

The paper refines each pose selected by FDCM (§3.3) with D²CO (Imperoli & Pretto): the
6-DoF pose ``T_C_O`` (camera ← lamp model) is the minimiser of

    Σ_i ρ( DT3( u_i(Ω), v_i(Ω), θ_i(Ω) ) )

over the visible template edge points ``p_i`` (frame O, metres) of the template view
nearest the current pose, where ``(u_i, v_i)`` is the projection of ``p_i`` (frame pixels,
with the camera's distortion), ``θ_i`` the angle of the projected edge at ``p_i``, DT3 the
orientation-aware distance tensor of the ROI (``lampflow.chamfer``; pixels), looked up
bilinearly in the image and linearly, cyclically in orientation, and ρ the Huber loss
(δ = 1 px as in D²CO). The Jacobian is analytic: OpenCV's ``projectPoints`` derivatives of
each point and of a second point one small step along its 3D edge direction (which gives
the derivative of θ), chained with the tensor's bilinear spatial and linear orientation
slopes. Cheirality: ``t_z`` is bounded below so the lamp stays in front of the camera.

The score of a pose is D²CO's (and the paper's eq. in §3.4)

    φ(Ω) = 1/n Σ_i s_i,   s_i = |cos(g(p_i) − n(p_i))|

with ``g`` the image gradient direction (Scharr) at the projected point and ``n`` the
normal of the projected edge there. As in the D²CO reference code: a point whose
normalised gradient magnitude (bilinear) does not exceed ``grad_threshold`` scores 0 (no
edge under it), a point that projects outside the image scores a fixed
``offimage_score`` = 0.6 (unknown, not evidence against). The normalised magnitude is the
intensity slope per pixel with intensities scaled to [0, 1] (Scharr response / 32), so the
threshold does not depend on the frame size or on the brightest edge in view.

Orientation convention: angles are image angles ``atan2(dv, du)`` in radians (image
x right, y down), taken mod π. The tensor is indexed by the *edge direction* angle with
bin ``k = floor(θ·N/π)`` (bin centres at ``(k + ½)·π/N``), as built by
:func:`lampflow.chamfer` and FDCM; a tensor indexed by the normal angle (D²CO's own
convention) is handled by ``DistanceTensor(angle="normal")``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .camera import Camera

#: A point source gives, for a pose ``T_C_O``, the template view to use and its visible
#: edge points: ``(view_id, points (N,3) frame O metres, point_dirs (N,3) unit, frame O)``.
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
        self._flat = self.values.ravel()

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
        N, h, w = self.values.shape
        theta = np.asarray(theta_dir, float) + (np.pi / 2 if self.angle == "normal" else 0.0)
        x = np.asarray(u, float) - self.x0
        y = np.asarray(v, float) - self.y0
        inside = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
        xc = np.clip(x, 0, max(w - 1 - 1e-9, 0))
        yc = np.clip(y, 0, max(h - 1 - 1e-9, 0))
        ix = np.minimum(np.floor(xc).astype(np.int64), max(w - 2, 0))
        iy = np.minimum(np.floor(yc).astype(np.int64), max(h - 2, 0))
        fx, fy = xc - ix, yc - iy
        ix1 = np.minimum(ix + 1, w - 1)
        iy1 = np.minimum(iy + 1, h - 1)
        # Continuous bin coordinate: bin k is centred at (k + 1/2)·π/N.
        c = np.mod(theta, np.pi) * (N / np.pi) - 0.5
        cb = np.floor(c)
        fb = c - cb
        b0 = np.mod(cb.astype(np.int64), N)
        b1 = np.mod(b0 + 1, N)
        hw = h * w
        F = self._flat

        def bilinear(b):
            base = b * hw
            v00 = F[base + iy * w + ix].astype(float)
            v01 = F[base + iy * w + ix1].astype(float)
            v10 = F[base + iy1 * w + ix].astype(float)
            v11 = F[base + iy1 * w + ix1].astype(float)
            top = v00 + fx * (v01 - v00)
            bot = v10 + fx * (v11 - v10)
            val = top + fy * (bot - top)
            ddx = (1 - fy) * (v01 - v00) + fy * (v11 - v10)
            ddy = bot - top
            return val, ddx, ddy

        val0, dx0, dy0 = bilinear(b0)
        val1, dx1, dy1 = bilinear(b1)
        value = val0 + fb * (val1 - val0)
        d_du = dx0 + fb * (dx1 - dx0)
        d_dv = dy0 + fb * (dy1 - dy0)
        d_dt = (val1 - val0) * (N / np.pi)
        out = ~inside
        value[out] = self.outside_cost
        d_du[out] = 0.0
        d_dv[out] = 0.0
        d_dt[out] = 0.0
        return value, d_du, d_dv, d_dt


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
    P = np.asarray(points, float)
    Q = P @ np.asarray(R, float).T
    Qd = (P + step_m * np.asarray(dirs, float)) @ np.asarray(R, float).T
    uv, theta, _, _ = _project_local(camera, np.zeros(3), t, Q, Qd, jacobian=False)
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


def subsample(n: int, max_points: int) -> np.ndarray:
    """Indices of at most ``max_points`` of ``n`` points, evenly strided (deterministic)."""
    if max_points <= 0 or n <= max_points:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_points).round().astype(np.int64))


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


def refine_pose(tensor: DistanceTensor, camera: Camera, T_init: np.ndarray,
                point_source: PointSource, *, max_iterations: int = 50,
                huber_delta: float = 1.0, loss: str = "huber", reselect_every: int = 10,
                max_points: int = 300, min_depth_m: float = 0.1,
                direction_step_m: float = 0.01) -> RefineResult:
    """D²CO refinement of ``T_C_O`` on a DT3 tensor (paper §3.4).

    Minimises Σ Huber(DT3(u_i, v_i, θ_i)) over the 6-DoF pose with
    ``scipy.optimize.least_squares`` (trust-region reflective: it takes a robust loss and
    the cheirality bound ``t_z ≥ min_depth_m``; plain 'lm' takes neither), with the analytic
    Jacobian. Points come from ``point_source(T)`` (the template view nearest the current
    pose); they are re-selected every ``reselect_every`` iterations, when the pose is
    re-anchored (rotation parametrised as a small rotation vector ω left-multiplying the
    anchor rotation, about the lamp origin, so no Rodrigues singularity near 180° —
    ceiling lamps seen from below are near 180° from the camera frame).

    Parameters
    ----------
    tensor : DT3 of the ROI (px).
    camera : frame intrinsics.
    T_init : (4,4) initial ``T_C_O`` (from FDCM selection), m.
    point_source : see :data:`PointSource`.
    max_iterations : total iteration budget (D²CO: 50–100).
    huber_delta : Huber loss threshold, px (D²CO: 1.0).
    reselect_every : iterations between template-view re-selections.
    max_points : at most this many points per round, evenly strided along the template.
    min_depth_m : lower bound of ``t_z`` (cheirality).
    direction_step_m : see :func:`project_edges`.
    """
    T = np.array(T_init, float)
    if T[2, 3] <= min_depth_m:
        T[2, 3] = min_depth_m + 1e-3
    total = 0
    converged = False
    prev_view = None
    view_id, n_pts, cost = -1, 0, float("nan")
    while total < max_iterations:
        view_id, P, D = point_source(T)
        idx = subsample(len(P), max_points)
        P, D = np.asarray(P, float)[idx], np.asarray(D, float)[idx]
        n_pts = len(P)
        if n_pts == 0:
            break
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
                cache[key] = (val, J)
            return cache[key]

        x0 = np.concatenate([np.zeros(3), T[:3, 3]])
        lb = np.array([-np.inf] * 5 + [min_depth_m])
        budget = int(min(reselect_every, max_iterations - total))
        res = least_squares(lambda x: evaluate(x)[0], x0, jac=lambda x: evaluate(x)[1],
                            bounds=(lb, np.full(6, np.inf)), method="trf", loss=loss,
                            f_scale=huber_delta, max_nfev=budget, x_scale=np.r_[[0.01] * 3, [0.01] * 3],
                            ftol=1e-6, xtol=1e-7, gtol=1e-8)
        total += int(max(res.njev or 0, 1))
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(res.x[:3]).as_matrix() @ R0
        T[:3, 3] = res.x[3:]
        cost = float(2 * res.cost / n_pts)
        stopped_on_tolerance = res.status > 0
        if stopped_on_tolerance and view_id == prev_view:
            converged = True
            break
        if stopped_on_tolerance and point_source(T)[0] == view_id:
            converged = True
            break
        prev_view = view_id
    return RefineResult(T_C_O=T, iterations=total, converged=converged, cost=cost,
                        view_id=int(view_id), n_points=int(n_pts))


@dataclass
class ImageGradient:
    """Scharr gradient of a greyscale frame for scoring.

    ``direction`` (H,W) rad = atan2(g_v, g_u); ``magnitude`` (H,W) the normalised
    magnitude: intensity slope per pixel with intensities scaled to [0, 1].
    """

    direction: np.ndarray
    magnitude: np.ndarray

    @classmethod
    def from_image(cls, image: np.ndarray) -> "ImageGradient":
        img = np.asarray(image, np.float32) / 255.0
        # The Scharr kernel's response to a unit ramp is 32: divide to get the slope per px.
        gx = cv2.Scharr(img, cv2.CV_32F, 1, 0) / 32.0
        gy = cv2.Scharr(img, cv2.CV_32F, 0, 1) / 32.0
        return cls(direction=np.arctan2(gy, gx), magnitude=np.hypot(gx, gy))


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
        g = gradient.direction[np.rint(vi).astype(int), np.rint(ui).astype(int)]
        n = theta_dir[inside] + np.pi / 2
        s_in = np.abs(np.cos(g - n))
        s_in[mag <= grad_threshold] = 0.0
        s[inside] = s_in
    return s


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
        e = cv2.Canny(img, low * 255 * 8, high * 255 * 8, L2gradient=True) > 0
        theta = np.mod(gradient.direction + np.pi / 2, np.pi)
        b = np.minimum((theta * (n_bins / np.pi)).astype(np.int16), n_bins - 1).astype(np.int8)
        b[~e] = -1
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


def edge_coverage(edges: EdgeMap, uv: np.ndarray, theta_dir: np.ndarray, region: np.ndarray,
                  radius_px: float = 2.0) -> Coverage:
    """Coverage of projected model points ``uv`` (N,2) px with directions ``theta_dir`` (rad)
    against the image edges inside the polygon ``region`` (M,2) px (the lamp's image region,
    common to every model compared for a blob)."""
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
