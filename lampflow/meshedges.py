"""Visible edges of a triangle mesh from a viewpoint (paper §3.1, "Model registration").

Two steps, as in the paper:

1. candidate edges — an edge between faces with unit normals nₐ, n_b is kept if it is
   *sharp*, ⟨nₐ, n_b⟩ < V (V = 0.92), or on the *outline* for the viewpoint,
   ⟨nₐ, c⟩·⟨n_b, c⟩ ≤ 0 with c the viewing direction. We use the exact perspective
   line of sight from the camera centre to the edge midpoint for c (the paper's c_z is
   the optical axis; both agree for a distant camera). Two coplanar faces never make
   an outline (their product is ⟨n, c⟩² ≥ 0, and = 0 only when seen exactly edge-on,
   which the paper's "≤" would otherwise turn into a spurious diagonal), so coplanar
   pairs are excluded explicitly. Boundary edges (one face) and non-manifold edges
   (≥ 3 faces, e.g. where two parts meet) are always candidates. On a closed mesh,
   edges whose two faces both face away from the camera are dropped (self-occlusion,
   exact; see :func:`candidate_edges`).
2. occlusion — the candidate edges are sampled every ``step`` (1.5 mm) and a sample is
   kept when the depth buffer of a render of the mesh with the same camera does not
   show a surface in front of it (see :func:`visible_samples`). Consecutive visible
   samples of one edge are recomposed into 3D segments.

All geometry in the mesh frame O (m). Hand-written because no library does the
paper's sharp/outline test with depth-buffer occlusion; trimesh supplies adjacency.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from .camera import Camera


@dataclass
class EdgeSet:
    """Unique edges of a mesh with their samples, precomputed once per mesh (frame O, m).

    ``p0, p1`` (E,3) edge end points; ``n_a, n_b`` (E,3) normals of two incident faces
    (equal for boundary edges); ``always`` (E,) bool: sharp, boundary or non-manifold;
    ``coplanar`` (E,) bool; ``sample_edge`` (N,) edge index of each sample,
    ``sample_t0, sample_t1`` (N,) the parameter interval each sample stands for,
    ``samples`` (N,3) the interval midpoints, ``n_samples`` (E,) samples per edge.
    """

    p0: np.ndarray
    p1: np.ndarray
    n_a: np.ndarray
    n_b: np.ndarray
    always: np.ndarray
    coplanar: np.ndarray
    samples: np.ndarray
    sample_edge: np.ndarray
    sample_t0: np.ndarray
    sample_t1: np.ndarray
    n_samples: np.ndarray
    closed: bool = False

    @property
    def directions(self) -> np.ndarray:
        d = self.p1 - self.p0
        return d / np.linalg.norm(d, axis=1, keepdims=True)


def mesh_edges(mesh: trimesh.Trimesh, sharp_threshold: float = 0.92, step: float = 0.0015,
               coplanar_tol: float = 1e-6) -> EdgeSet:
    """Classify the unique edges of ``mesh`` and sample them every ``step`` metres.

    ``sharp_threshold`` is the paper's V: an edge is sharp when ⟨nₐ, n_b⟩ < V.
    Each edge of length ℓ gets n = ceil(ℓ/step) samples at the midpoints of n equal
    intervals (so no sample sits on a vertex, where depth is ambiguous).
    """
    normals = np.asarray(mesh.face_normals)
    edges = np.asarray(mesh.edges_unique)
    inv = np.asarray(mesh.edges_unique_inverse)
    face_of = np.repeat(np.arange(len(mesh.faces)), 3)   # face of each directed edge
    order = np.argsort(inv, kind="stable")
    counts = np.bincount(inv, minlength=len(edges))
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    fa = face_of[order[starts]]
    fb = face_of[order[np.minimum(starts + 1, len(order) - 1)]]
    fb = np.where(counts >= 2, fb, fa)
    n_a, n_b = normals[fa], normals[fb]
    dot = np.einsum("ij,ij->i", n_a, n_b)
    boundary = counts == 1
    nonmanifold = counts >= 3
    always = (dot < sharp_threshold) | boundary | nonmanifold
    coplanar = (dot > 1.0 - coplanar_tol) & ~boundary & ~nonmanifold
    p0 = np.asarray(mesh.vertices)[edges[:, 0]]
    p1 = np.asarray(mesh.vertices)[edges[:, 1]]
    length = np.linalg.norm(p1 - p0, axis=1)
    n = np.maximum(1, np.ceil(length / step - 1e-9)).astype(np.int64)
    sample_edge = np.repeat(np.arange(len(edges)), n)
    first = np.r_[0, np.cumsum(n)[:-1]]
    k = np.arange(int(n.sum())) - np.repeat(first, n)
    nn = n[sample_edge].astype(float)
    t0, t1 = k / nn, (k + 1) / nn
    tm = (t0 + t1) / 2
    samples = p0[sample_edge] + tm[:, None] * (p1 - p0)[sample_edge]
    closed = bool(mesh.is_watertight and mesh.is_winding_consistent)
    return EdgeSet(p0, p1, n_a, n_b, always, coplanar, samples, sample_edge, t0, t1, n, closed)


def candidate_edges(es: EdgeSet, cam_pos_O: np.ndarray) -> np.ndarray:
    """(E,) bool: sharp/boundary edges, or outline edges seen from camera centre ``cam_pos_O``.

    On a closed (watertight, consistently wound) mesh an edge whose two faces both face
    away from the camera is hidden by the solid itself, so it is dropped here already:
    this is exact, whereas the depth-buffer test is uncertain within a pixel of an
    outline, where such edges project.
    """
    mid = (es.p0 + es.p1) / 2
    c = mid - np.asarray(cam_pos_O, float)
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    ca = np.einsum("ij,ij->i", es.n_a, c)
    cb = np.einsum("ij,ij->i", es.n_b, c)
    cand = es.always | ((ca * cb <= 0.0) & ~es.coplanar)
    if es.closed:
        cand &= (ca <= 0.0) | (cb <= 0.0)
    return cand


def visible_samples(points_O: np.ndarray, depth: np.ndarray, camera: Camera, T_C_O: np.ndarray,
                    tol: float, window: int = 1) -> np.ndarray:
    """(N,) bool: samples not hidden by the surface seen in the depth buffer.

    A sample at camera depth z is hidden when every pixel of the (2·window+1)² window
    around its projection shows a surface nearer than z − tol. Looking at the window's
    farthest surface (background = ∞) keeps samples on creases and outlines, whose own
    pixel may be covered by an adjacent face at grazing incidence; ``tol`` (m) absorbs
    depth-buffer quantization and the depth change across one pixel.
    """
    P = points_O @ T_C_O[:3, :3].T + T_C_O[:3, 3]
    z = P[:, 2]
    uv = camera.project_undistorted(P)
    H, W = depth.shape
    u = np.rint(uv[:, 0]).astype(np.int64)
    v = np.rint(uv[:, 1]).astype(np.int64)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (z > 0)
    vis = np.ones(len(P), bool)         # off-image samples: nothing is known to hide them
    ui, vi, zi = u[inside], v[inside], z[inside] - tol
    # gather the window at the samples only (cheaper than max-filtering the whole image)
    seen = np.zeros(len(ui), bool)
    for dy in range(-window, window + 1):
        vv = np.clip(vi + dy, 0, H - 1)
        for dx in range(-window, window + 1):
            d = depth[vv, np.clip(ui + dx, 0, W - 1)]
            seen |= (d == 0) | (d >= zi)
    vis[inside] = seen
    return vis


def visible_edges(es: EdgeSet, cam_pos_O: np.ndarray, depth: np.ndarray | None,
                  camera: Camera | None, T_C_O: np.ndarray | None, tol: float = 0.003,
                  window: int = 1):
    """Visible edge geometry for one view.

    Returns ``segments (S,6)``, ``points (P,3)``, ``point_dirs (P,3)`` in frame O (m):
    the recomposed runs of visible samples of candidate edges, and the visible samples
    with their unit edge direction. ``depth=None`` skips the occlusion test.
    """
    cand = candidate_edges(es, cam_pos_O)
    sel = cand[es.sample_edge]
    idx = np.nonzero(sel)[0]
    if depth is not None:
        vis = visible_samples(es.samples[idx], depth, camera, T_C_O, tol, window)
        idx = idx[vis]
    e = es.sample_edge[idx]
    dirs = es.directions
    points = es.samples[idx]
    point_dirs = dirs[e]
    if len(idx) == 0:
        return np.zeros((0, 6)), points, point_dirs
    # runs: consecutive sample indices of one edge
    brk = np.r_[True, (np.diff(idx) != 1) | (np.diff(e) != 0)]
    run_start = np.nonzero(brk)[0]
    run_end = np.r_[run_start[1:], len(idx)] - 1
    re = e[run_start]
    ta = es.sample_t0[idx[run_start]][:, None]
    tb = es.sample_t1[idx[run_end]][:, None]
    d = es.p1[re] - es.p0[re]
    segments = np.hstack([es.p0[re] + ta * d, es.p0[re] + tb * d])
    return segments, points, point_dirs
