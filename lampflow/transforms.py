"""Rigid transforms: the one place poses are built, composed and converted.

Conventions (DESIGN §2): a pose is a 4×4 homogeneous matrix ``T_a_b`` mapping
points from frame b into frame a (``p_a = T_a_b @ p_b``). Quaternions follow
scipy's scalar-last order ``(qx, qy, qz, qw)``. Tables store a pose as the seven
columns ``tx, ty, tz, qx, qy, qz, qw`` (optionally with a prefix, e.g.
``cam_tx``); use :func:`pose_to_row` / :func:`pose_from_row` to cross between
the two, never ad-hoc code.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

POSE_COLUMNS = ("tx", "ty", "tz", "qx", "qy", "qz", "qw")


def make_pose(R: np.ndarray | Rotation, t: Sequence[float]) -> np.ndarray:
    """4×4 pose from a rotation (3×3 matrix or scipy ``Rotation``) and a translation (m)."""
    T = np.eye(4)
    T[:3, :3] = R.as_matrix() if isinstance(R, Rotation) else np.asarray(R, float)
    T[:3, 3] = np.asarray(t, float)
    return T


def pose_from_tq(tq: Sequence[float]) -> np.ndarray:
    """4×4 pose from ``[tx, ty, tz, qx, qy, qz, qw]``."""
    tq = np.asarray(tq, float)
    return make_pose(Rotation.from_quat(tq[3:7]), tq[:3])


def pose_to_tq(T: np.ndarray) -> np.ndarray:
    """``[tx, ty, tz, qx, qy, qz, qw]`` of a 4×4 pose (quaternion with qw ≥ 0)."""
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    if q[3] < 0:
        q = -q
    return np.concatenate([T[:3, 3], q])


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4×4 pose (exact, no general matrix inversion)."""
    R, t = T[:3, :3], T[:3, 3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ t
    return Ti


def compose(*poses: np.ndarray) -> np.ndarray:
    """Product ``T_1 · T_2 · …`` of 4×4 poses."""
    out = np.eye(4)
    for T in poses:
        out = out @ T
    return out


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 4×4 pose to (N, 3) points."""
    pts = np.asarray(pts, float)
    return pts @ T[:3, :3].T + T[:3, 3]


def pose_from_rvec_tvec(rvec: Sequence[float], tvec: Sequence[float]) -> np.ndarray:
    """4×4 pose from OpenCV's Rodrigues vector and translation (``T_C_O`` from solvePnP)."""
    return make_pose(Rotation.from_rotvec(np.ravel(rvec)), np.ravel(tvec))


def pose_to_rvec_tvec(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's ``(rvec, tvec)`` of a 4×4 pose."""
    return Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3].copy()


def pose_to_row(T: np.ndarray, prefix: str = "") -> dict[str, float]:
    """Table columns ``{prefix}tx … {prefix}qw`` of a pose."""
    return {prefix + c: float(v) for c, v in zip(POSE_COLUMNS, pose_to_tq(T))}


def pose_from_row(row: Mapping[str, float], prefix: str = "") -> np.ndarray:
    """Inverse of :func:`pose_to_row` (works on a dict, a pandas row or a namedtuple-like mapping)."""
    return pose_from_tq([row[prefix + c] for c in POSE_COLUMNS])


def poses_from_table(df, prefix: str = "") -> np.ndarray:
    """(N, 4, 4) poses from the pose columns of a DataFrame, vectorized."""
    cols = [prefix + c for c in POSE_COLUMNS]
    tq = df[cols].to_numpy(float)
    T = np.tile(np.eye(4), (len(tq), 1, 1))
    if len(tq):
        T[:, :3, :3] = Rotation.from_quat(tq[:, 3:7]).as_matrix()
        T[:, :3, 3] = tq[:, :3]
    return T


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Geodesic angle between two rotation matrices, in degrees."""
    return float(np.degrees(Rotation.from_matrix(Ra.T @ Rb).magnitude()))
