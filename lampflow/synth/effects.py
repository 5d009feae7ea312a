"""Camera effects that turn a clean linear radiance render into a webcam frame.

Order (physical): lens distortion (remap of the pinhole render), motion blur over the
exposure, auto-exposure gain, bloom/glow of over-exposed light (veiling glare, so
emitters saturate with a soft falloff), vignetting, lens softness, sensor noise
(shot + read), 8-bit quantisation. All randomness comes from the ``rng`` passed in.
"""
from __future__ import annotations

import cv2
import numpy as np


def distortion_maps(cam, K_render: np.ndarray):
    """remap() maps taking the pinhole render (intrinsics ``K_render``) to the distorted camera image."""
    W, H = cam.width, cam.height
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    uv = np.stack([u.ravel(), v.ravel()], -1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(uv, cam.K, cam.dist, P=K_render).reshape(H, W, 2)
    return und[..., 0].astype(np.float32), und[..., 1].astype(np.float32)


def motion_blur(img: np.ndarray, flow_px: np.ndarray) -> np.ndarray:
    """Blur along the image motion ``flow_px`` (2,) accumulated over the exposure (line kernel)."""
    L = float(np.hypot(*flow_px))
    if L < 0.75:
        return img
    n = int(np.ceil(L)) | 1
    k = np.zeros((n, n), np.float32)
    c = n // 2
    d = flow_px / L
    for s in np.linspace(-L / 2, L / 2, 4 * n):
        x, y = c + s * d[0], c + s * d[1]
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        fx, fy = x - x0, y - y0
        for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
            if 0 <= x0 + dx < n and 0 <= y0 + dy < n:
                k[y0 + dy, x0 + dx] += w
    k /= k.sum()
    return cv2.filter2D(img, -1, k, borderType=cv2.BORDER_REPLICATE)


class AutoExposure:
    """A webcam's auto-exposure: the gain follows the mean brightness with a lag (τ ≈ 0.5 s)."""

    def __init__(self, target: float = 0.42, tau_s: float = 0.5, lo: float = 0.45, hi: float = 2.2):
        self.target, self.tau, self.lo, self.hi = target, tau_s, lo, hi
        self.gain = None

    def update(self, radiance: np.ndarray, dt: float) -> float:
        small = cv2.resize(radiance, (64, 48), interpolation=cv2.INTER_AREA)
        # metering on a clipped, centre-weighted mean: a few saturated lamps do not
        # darken the frame fully, a window does
        h, w = small.shape
        yy, xx = np.mgrid[0:h, 0:w]
        wgt = np.exp(-(((xx - w / 2) / (0.6 * w)) ** 2 + ((yy - h / 2) / (0.6 * h)) ** 2))
        m = float((np.minimum(small, 2.0) * wgt).sum() / wgt.sum())
        want = float(np.clip(self.target / max(m, 1e-3), self.lo, self.hi))
        if self.gain is None:
            self.gain = want
        else:
            a = 1 - np.exp(-dt / self.tau)
            self.gain += a * (want - self.gain)
        return self.gain


def bloom(radiance: np.ndarray) -> np.ndarray:
    """Radiance plus the glow of its over-exposed part (two Gaussian halos; glare of the lens)."""
    excess = np.maximum(radiance - 0.9, 0.0)
    if not excess.any():
        return radiance
    excess = np.minimum(excess, 12.0)
    g1 = cv2.GaussianBlur(excess, (0, 0), 2.0)
    g2 = cv2.GaussianBlur(excess, (0, 0), 9.0)
    return radiance + 0.10 * g1 + 0.05 * g2


def vignetting_map(w: int, h: int, strength: float = 0.35) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
    return (1 - strength * r2 - 0.1 * strength * r2 * r2).astype(np.float32)


def sensor(radiance: np.ndarray, rng, read_sigma: float = 1.6, shot: float = 0.08,
           row_sigma: float = 0.5) -> np.ndarray:
    """Linear radiance (1 = saturation) → noisy 8-bit frame (shot + read + row noise)."""
    dn = np.clip(radiance, 0, 1.0) * 255.0
    soft = cv2.GaussianBlur(dn, (0, 0), 0.6)
    sigma = np.sqrt(read_sigma ** 2 + shot * soft)
    noisy = soft + sigma * rng.standard_normal(soft.shape, dtype=np.float32)
    noisy += row_sigma * rng.standard_normal((soft.shape[0], 1), dtype=np.float32)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
