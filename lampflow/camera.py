"""Pinhole camera with OpenCV distortion; intrinsics file I/O (OpenCV FileStorage YAML).

Camera frame is OpenCV's (x right, y down, z forward). Points are undistorted
point-wise (``cv2.undistortPoints``), never by remapping whole frames.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError


@dataclass(frozen=True)
class Camera:
    """Intrinsics: ``K`` (3×3, px), ``dist`` (OpenCV coefficients), image size in px."""

    K: np.ndarray
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def project(self, T_C_O: np.ndarray, pts_O: np.ndarray) -> np.ndarray:
        """Project (N,3) object points with pose ``T_C_O`` to (N,2) distorted pixels."""
        rvec, _ = cv2.Rodrigues(np.ascontiguousarray(T_C_O[:3, :3]))
        uv, _ = cv2.projectPoints(np.asarray(pts_O, np.float64).reshape(-1, 1, 3), rvec,
                                  T_C_O[:3, 3].astype(np.float64), self.K, self.dist)
        return uv.reshape(-1, 2)

    def project_undistorted(self, pts_C: np.ndarray) -> np.ndarray:
        """Project (N,3) camera-frame points with K only (ideal pinhole), (N,2) px."""
        pts_C = np.asarray(pts_C, float)
        z = pts_C[:, 2:3]
        return (pts_C[:, :2] / z) * [self.fx, self.fy] + [self.cx, self.cy]

    def undistort_points(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels → ideal-pinhole pixels (same K)."""
        if not np.any(self.dist):
            return np.asarray(uv, float).reshape(-1, 2)
        out = cv2.undistortPoints(np.asarray(uv, np.float64).reshape(-1, 1, 2), self.K,
                                  self.dist, P=self.K)
        return out.reshape(-1, 2)

    def scaled(self, width: int, height: int) -> "Camera":
        """The same camera at another resolution (K scaled; distortion unchanged)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0] *= sx
        K[1] *= sy
        return Camera(K=K, width=width, height=height, dist=self.dist.copy())


def write_camera_yaml(path: str | Path, cam: Camera) -> None:
    """Write intrinsics as OpenCV FileStorage YAML (camera_matrix, distortion_coefficients, image_width, image_height)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", int(cam.width))
    fs.write("image_height", int(cam.height))
    fs.write("camera_matrix", np.asarray(cam.K, np.float64))
    fs.write("distortion_coefficients", np.asarray(cam.dist, np.float64).reshape(1, -1))
    fs.release()


def read_camera_yaml(path: str | Path) -> Camera:
    """Read intrinsics written by OpenCV calibration tools (FileStorage YAML/XML).

    Raises :class:`InputError` naming the file and field when a node is missing or malformed.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, None, "camera intrinsics file does not exist")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise InputError(path, None, f"not an OpenCV FileStorage file ({exc.msg.strip()})") from None
    if not fs.isOpened():
        raise InputError(path, None, "not an OpenCV FileStorage file")
    try:
        K = fs.getNode("camera_matrix").mat()
        if K is None or K.shape != (3, 3):
            raise InputError(path, "camera_matrix", "expected a 3×3 matrix (opencv-matrix)")
        dnode = fs.getNode("distortion_coefficients")
        dist = dnode.mat() if not dnode.empty() else None
        dist = np.zeros(5) if dist is None else np.asarray(dist, float).ravel()
        if dist.size not in (4, 5, 8, 12, 14):
            raise InputError(path, "distortion_coefficients", "expected 4, 5, 8, 12 or 14 coefficients")
        sizes = {}
        for key in ("image_width", "image_height"):
            node = fs.getNode(key)
            if node.empty() or not node.isReal() and not node.isInt():
                raise InputError(path, key, "expected a positive integer (pixels)")
            sizes[key] = int(node.real())
            if sizes[key] <= 0:
                raise InputError(path, key, "expected a positive integer (pixels)")
    finally:
        fs.release()
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(path, "camera_matrix", "focal lengths fx, fy must be positive")
    return Camera(K=np.asarray(K, float), width=sizes["image_width"], height=sizes["image_height"], dist=dist)
