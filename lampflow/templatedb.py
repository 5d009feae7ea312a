"""Template database helpers: viewpoints and lookups shared by the templates, selection
and refinement stages (paper §3.1). Layout of the DB: ``stages/templates.py``.

Viewpoints live on the lower hemisphere of the lamp model frame O (its +z points to
the floor): a view is the unit vector ``view_dir_O`` from the object origin to the
camera centre. Its *elevation* is the angle above the ceiling plane as seen from the
lamp, ``asin(view_dir_O.z)``: 90° = camera straight below.
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np


def view_rings(min_elevation_deg: float, view_step_deg: float) -> list[tuple[float, int]]:
    """(elevation_deg, n_azimuths) of each ring of viewpoints, nadir first.

    Rings are evenly spaced in elevation from 90° down to exactly ``min_elevation_deg``
    with a spacing ≤ ``view_step_deg``; each ring has about 2π·cos(e)/step azimuths,
    rounded up to a multiple of 4 so that the view set is mirror-symmetric about the
    xz and yz planes of O (lets symmetric lamps compute one quadrant only).
    """
    span = 90.0 - float(min_elevation_deg)
    K = max(1, int(math.ceil(span / float(view_step_deg) - 1e-9)))
    rings = [(90.0, 1)]
    for k in range(1, K + 1):
        e = 90.0 - k * span / K
        n = 2 * math.pi * math.cos(math.radians(e)) / math.radians(view_step_deg)
        rings.append((e, 4 * max(1, int(math.ceil(n / 4 - 1e-9)))))
    return rings


def view_directions(min_elevation_deg: float, view_step_deg: float) -> np.ndarray:
    """(V,3) unit view directions (object → camera, frame O) over the lower hemisphere cap.

    Latitude rings (:func:`view_rings`) with azimuths at (j + ½)·2π/n: full azimuth,
    near-uniform density, deterministic, symmetric under x → −x and y → −y. View 0 is
    the nadir (camera straight below the lamp).
    """
    out = []
    for e, n in view_rings(min_elevation_deg, view_step_deg):
        ce, se = math.cos(math.radians(e)), math.sin(math.radians(e))
        if n == 1:
            out.append([0.0, 0.0, 1.0])
            continue
        phi = (np.arange(n) + 0.5) * 2 * math.pi / n
        out += np.c_[ce * np.cos(phi), ce * np.sin(phi), np.full(n, se)].tolist()
    return np.asarray(out, float)


def look_at_R_C_O(view_dir_O: np.ndarray) -> np.ndarray:
    """Rotation camera ← object of a camera at ``view_dir_O`` looking at the origin.

    OpenCV camera axes; the in-plane roll puts the image x axis along the projection of
    O's x axis (O's y when looking along x). Edge visibility does not depend on roll.
    """
    v = np.asarray(view_dir_O, float)
    z_c = -v / np.linalg.norm(v)
    ref = np.array([1.0, 0, 0]) if abs(z_c[0]) < 0.99 else np.array([0, 1.0, 0])
    x_c = ref - z_c * (ref @ z_c)
    x_c /= np.linalg.norm(x_c)
    y_c = np.cross(z_c, x_c)
    return np.vstack([x_c, y_c, z_c])        # rows = camera axes in O = R_C_O


def camera_dir_O(T_or_R_C_O: np.ndarray) -> np.ndarray:
    """Unit direction object → camera in frame O of a 4×4 ``T_C_O`` (true line of sight)
    or a 3×3 ``R_C_O`` (assumes the object on the optical axis)."""
    M = np.asarray(T_or_R_C_O, float)
    if M.shape == (4, 4):
        d = -M[:3, :3].T @ M[:3, 3]
        nrm = np.linalg.norm(d)
        if nrm > 0:
            return d / nrm
        M = M[:3, :3]
    return -M[2, :]


def nearest_views(db_model: Mapping[str, np.ndarray], T_or_R_C_O: np.ndarray,
                  k: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` views of one model whose direction is nearest to a pose's line of sight.

    Parameters
    ----------
    db_model : the model's group of the template DB (``db.subtree("models/<id>")`` or
        any mapping with ``view_dir_O``).
    T_or_R_C_O : 4×4 ``T_C_O`` (uses the camera centre: exact) or 3×3 ``R_C_O``.
    k : number of views.

    Returns
    -------
    (indices (k,) int, angles (k,) rad), nearest first.
    """
    dirs = np.asarray(db_model["view_dir_O"], float)
    c = camera_dir_O(T_or_R_C_O)
    cos = np.clip(dirs @ c, -1.0, 1.0)
    k = min(int(k), len(dirs))
    idx = np.argsort(-cos, kind="stable")[:k]
    return idx, np.arccos(cos[idx])


def view_slice(db_model: Mapping[str, np.ndarray], view: int, what: str = "points"):
    """Rows of ``points``/``point_dirs`` (what="points") or ``segments`` (what="segments") of a view."""
    if what == "segments":
        o = db_model["seg_offsets"]
        return np.asarray(db_model["segments"][o[view]:o[view + 1]])
    o = db_model["pt_offsets"]
    return (np.asarray(db_model["points"][o[view]:o[view + 1]]),
            np.asarray(db_model["point_dirs"][o[view]:o[view + 1]]))
