"""Stage ``templates``: the template database of the lamp catalogue (paper §3.1, "Model registration").

For every lamp model and every viewpoint of the lower hemisphere of its frame O
(elevation from the ceiling plane ≥ ``min_elevation_deg``, full azimuth, mean spacing
``view_step_deg``; :func:`lampflow.templatedb.view_directions`), the visible edges:
sharp (⟨nₐ,n_b⟩ < ``sharp_threshold``) or outline (⟨nₐ,c⟩⟨n_b,c⟩ ≤ 0) edges, sampled
every ``edge_step_m`` and cleared of occluded samples with the depth buffer of an
offscreen render (:mod:`lampflow.render`) of the model seen from the viewpoint at
``nominal_distance_m`` (:mod:`lampflow.meshedges`). Everything is stored in the model
frame O, so matching stages project it with any pose; views only select *which*
edges are visible (use :func:`lampflow.templatedb.nearest_views`).

Zarr layout (``db``, an ArrayTree; docs/CONTRACTS.md §4 "templates")
---------------------------------------------------------------------
Root attrs: ``models`` (list of ids, catalogue order), ``params`` (this stage's
params), ``render_camera`` ({K (3×3 list), width, height}: the occlusion camera, its
focal chosen so the largest model's bounding sphere about its origin fills the image
at the nominal distance), ``nominal_distance_m``, ``backend`` (renderer used).

Per model ``m``, group ``models/{m}``:

=================  =============  ===========================================================
array              shape, dtype   meaning
=================  =============  ===========================================================
``view_R_C_O``     (V,3,3) f64    rotation camera ← object of each viewpoint (OpenCV axes;
                                  camera at ``nominal_distance_m · view_dir_O`` looking at
                                  the origin, image x along O's x projected)
``view_dir_O``     (V,3) f64      unit vector from the object origin towards the camera, O
``seg_offsets``    (V+1,) i64     view v's segments are ``segments[seg_offsets[v]:seg_offsets[v+1]]``
``segments``       (S,6) f32      visible 3D edge segments (x0,y0,z0,x1,y1,z1), frame O, m
``pt_offsets``     (V+1,) i64     view v's points are ``points[pt_offsets[v]:pt_offsets[v+1]]``
``points``         (P,3) f32      visible edge sample points (every ``edge_step_m``), O, m
``point_dirs``     (P,3) f32      unit 3D edge direction at each point, O
``bbox_extent_O``  (8,3) f32      corners of the model's axis-aligned bounding box, O, m
                                  (project with a pose to bound the ROI of all its views)
``emitter_corners``(k,3) f64      the catalogue emitter polygon, O, m (for convenience)
=================  =============  ===========================================================

Group attrs: the catalogue entry's ``meta`` plus ``emitter_kind``,
``emitter_symmetries``, ``n_views``, ``n_points``, ``n_segments``.
"""
from __future__ import annotations

import math

import numpy as np

from lampflow import render as rendering
from lampflow.artifacts import ArrayTree, to_jsonable
from lampflow.camera import Camera
from lampflow.catalogue import Catalogue
from lampflow.errors import InputError
from lampflow.meshedges import mesh_edges, visible_edges
from lampflow.templatedb import look_at_R_C_O, view_directions

DEFAULT_PARAMS = {
    "min_elevation_deg": 10.0,
    "view_step_deg": 15.0,
    "sharp_threshold": 0.92,
    "edge_step_m": 0.0015,
    "render_size_px": 1024,
    "nominal_distance_m": 3.0,
    "depth_tolerance_m": 0.003,
    "occlusion_window_px": 1,
}


def render_camera_for(radius_m: float, distance_m: float, size_px: int) -> Camera:
    """Square pinhole camera whose image just holds a sphere of ``radius_m`` at ``distance_m``.

    5 % margin; the principal point at the image centre (the object origin projects there).
    """
    half_angle = math.asin(min(radius_m / distance_m, 0.999))
    f = (size_px / 2) / math.tan(half_angle) / 1.05
    c = (size_px - 1) / 2
    return Camera(K=np.array([[f, 0, c], [0, f, c], [0, 0, 1.0]]), width=size_px, height=size_px)


def mirror_symmetric(mesh, es, axis: int, tol: float = 1e-6) -> bool:
    """Whether negating coordinate ``axis`` maps the mesh's vertices and its feature edges
    (all but the flat diagonals of planar faces, which are never visible) onto themselves.

    Triangulations of planar faces need not be symmetric (trimesh boxes are not); the
    visible-edge result does not depend on them, so they are not compared.
    """
    from scipy.spatial import cKDTree

    V = np.asarray(mesh.vertices)
    M = V.copy()
    M[:, axis] *= -1
    dist, idx = cKDTree(V).query(M)
    if dist.max() > tol * max(1.0, float(np.abs(V).max())):
        return False
    E = np.asarray(mesh.edges_unique)[~es.coplanar]
    feature = set(map(tuple, np.sort(E, axis=1).tolist()))
    mapped = set(map(tuple, np.sort(idx[E], axis=1).tolist()))
    return feature == mapped


def model_templates(mesh, view_dirs: np.ndarray, camera: Camera, distance_m: float,
                    params: dict) -> dict[str, np.ndarray]:
    """Arrays of one model's group (see the module docstring) for the given views.

    A mesh that is mirror-symmetric about the xz and/or yz plane of O has the mirrored
    visible edges in the mirrored view, so only one view per mirror orbit is rendered
    and the others are mirrored copies (4× fewer renders for the usual lamps; the view
    set of :func:`lampflow.templatedb.view_directions` is closed under these mirrors).
    """
    es = mesh_edges(mesh, sharp_threshold=params["sharp_threshold"], step=params["edge_step_m"])
    radius = float(np.linalg.norm(mesh.vertices, axis=1).max())
    znear, zfar = max(distance_m - radius * 1.1, 1e-3), distance_m + radius * 1.1
    scene = rendering.mesh_scene(mesh) if rendering.backend() != "numpy" else None
    sym = [mirror_symmetric(mesh, es, 0), mirror_symmetric(mesh, es, 1)]
    computed: dict[tuple, tuple] = {}
    Rs, segs, pts, dirs = [], [], [], []
    seg_off, pt_off = [0], [0]
    for v in view_dirs:
        flip = np.ones(3)
        for ax in (0, 1):
            if sym[ax] and v[ax] < -1e-12:
                flip[ax] = -1.0
        canon = v * flip
        key = tuple(np.round(canon, 9))
        if key not in computed:
            T_C_O = np.eye(4)
            T_C_O[:3, :3] = look_at_R_C_O(canon)
            T_C_O[2, 3] = distance_m
            depth = rendering.render_mesh_depth(mesh, camera, T_C_O, scene=scene, znear=znear,
                                                zfar=zfar)
            computed[key] = visible_edges(es, distance_m * canon, depth, camera, T_C_O,
                                          tol=params["depth_tolerance_m"],
                                          window=int(params["occlusion_window_px"]))
        s, p, d = computed[key]
        s, p, d = s * np.tile(flip, 2), p * flip, d * flip
        Rs.append(look_at_R_C_O(v))
        segs.append(s.astype(np.float32))
        pts.append(p.astype(np.float32))
        dirs.append(d.astype(np.float32))
        seg_off.append(seg_off[-1] + len(s))
        pt_off.append(pt_off[-1] + len(p))
    (x0, y0, z0), (x1, y1, z1) = mesh.bounds
    bbox = np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], np.float32)
    return {
        "view_R_C_O": np.asarray(Rs, np.float64).reshape(-1, 3, 3),
        "view_dir_O": np.asarray(view_dirs, np.float64).reshape(-1, 3),
        "seg_offsets": np.asarray(seg_off, np.int64),
        "segments": np.concatenate(segs).reshape(-1, 6),
        "pt_offsets": np.asarray(pt_off, np.int64),
        "points": np.concatenate(pts).reshape(-1, 3),
        "point_dirs": np.concatenate(dirs).reshape(-1, 3),
        "bbox_extent_O": bbox,
    }


def build_templates(catalogue: Catalogue, params: dict) -> dict[str, ArrayTree]:
    """Build the template DB of ``catalogue`` (paper §3.1). Pure: no I/O, deterministic.

    Parameters
    ----------
    catalogue : :class:`lampflow.catalogue.Catalogue` (meshes in frame O, metres).
    params : ``min_elevation_deg`` (deg, from the ceiling plane), ``view_step_deg``
        (deg, mean spacing of viewpoints), ``sharp_threshold`` (the paper's V),
        ``edge_step_m`` (m), ``render_size_px`` (px, square occlusion render),
        ``nominal_distance_m`` (m, camera distance of the occlusion render),
        ``depth_tolerance_m`` (m), ``occlusion_window_px`` (px, half window).

    Returns
    -------
    ``{"db": ArrayTree}`` laid out as in the module docstring.
    """
    p = {**DEFAULT_PARAMS, **(params or {})}
    if not 0.0 <= p["min_elevation_deg"] < 90.0:
        raise InputError(None, "templates.min_elevation_deg", "expected a value in [0, 90) degrees")
    if not 0.5 <= p["view_step_deg"] <= 60.0:
        raise InputError(None, "templates.view_step_deg", "expected a value in [0.5, 60] degrees")
    if not p["edge_step_m"] > 0:
        raise InputError(None, "templates.edge_step_m", "expected a positive length (m)")
    radius = max(float(np.linalg.norm(m.mesh.vertices, axis=1).max()) for m in catalogue)
    distance = float(p["nominal_distance_m"])
    if distance < 1.2 * radius:
        raise InputError(None, "templates.nominal_distance_m",
                         f"must be ≥ 1.2 × the largest model radius ({1.2 * radius:.2f} m)")
    camera = render_camera_for(radius, distance, int(p["render_size_px"]))
    view_dirs = view_directions(p["min_elevation_deg"], p["view_step_deg"])
    db = ArrayTree()
    db.attrs[""] = to_jsonable({
        "models": list(catalogue.models),
        "params": p,
        "render_camera": {"K": camera.K, "width": camera.width, "height": camera.height},
        "nominal_distance_m": distance,
        "backend": rendering.backend(),
    })
    for m in catalogue:
        arrays = model_templates(m.mesh, view_dirs, camera, distance, p)
        g = f"models/{m.id}"
        for name, arr in arrays.items():
            db[f"{g}/{name}"] = arr
        db[f"{g}/emitter_corners"] = np.asarray(m.emitter_corners, np.float64)
        db.attrs[g] = to_jsonable({
            **m.meta,
            "emitter_kind": m.emitter_kind,
            "emitter_symmetries": m.emitter_symmetries,
            "n_views": len(view_dirs),
            "n_points": len(arrays["points"]),
            "n_segments": len(arrays["segments"]),
        })
    return {"db": db}
