"""Shared offscreen renderer: colour and depth of a pyrender scene seen by a :class:`Camera`.

One OpenGL context per process *and thread* lives in this importable module (an EGL
context is bound to the thread that made it, and a renderer held in a ``__main__``
global crashes dask workers — DESIGN §5, §9). Callers never create
``pyrender.OffscreenRenderer`` themselves; they call :func:`render` (a whole
``pyrender.Scene``) or :func:`render_mesh_depth` (one ``trimesh`` mesh).

Back ends, in order: EGL (headless Mesa llvmpipe), OSMesa (needs PyOpenGL ≥ 3.1.5),
and — only if there is no GL at all — a numpy z-buffer rasterizer (depth and flat
base-colour, no lighting), announced by a :class:`RuntimeWarning`. The platform is
picked once, before PyOpenGL is imported, unless ``PYOPENGL_PLATFORM`` is already set.

Depth-only renders are sampled at pixel centres (multisampling off); colour renders
are 4× multisampled by pyrender, and their depth then comes from one sub-sample
(≈ 0.4 px off centre) — use ``depth_only=True`` when depth must be exact.

Conventions: the camera pose ``T_W_C`` is OpenCV's (x right, y down, z forward,
DESIGN §2); the OpenGL axis flip (y up, looking down −z) happens inside. Depth is the
metric z in the camera frame (m), 0 where no surface was hit. Pixel (u, v) of the
returned images is the OpenCV pixel whose centre is at integer (u, v): the half-pixel
offset between OpenCV and OpenGL pixel centres is corrected in the projection.
"""
from __future__ import annotations

import ctypes.util
import os
import threading
import warnings

import numpy as np

np.infty = np.inf  # pyrender 0.1.45 still uses np.infty, removed in numpy 2 (DESIGN §9)

from .camera import Camera  # noqa: E402


def _pick_platform() -> str | None:
    """The PyOpenGL platform to use: the user's choice, else EGL, else OSMesa, else None."""
    chosen = os.environ.get("PYOPENGL_PLATFORM")
    if chosen:
        return chosen
    if ctypes.util.find_library("EGL"):
        os.environ["PYOPENGL_PLATFORM"] = "egl"
        return "egl"
    if ctypes.util.find_library("OSMesa"):
        os.environ["PYOPENGL_PLATFORM"] = "osmesa"
        return "osmesa"
    return None


PLATFORM = _pick_platform()

try:  # importing pyrender imports PyOpenGL, which reads PYOPENGL_PLATFORM once
    import pyrender  # noqa: E402
except Exception as exc:  # pragma: no cover - only on machines without any GL library
    pyrender = None
    _IMPORT_ERROR: Exception | None = exc
else:
    _IMPORT_ERROR = None

#: OpenCV camera axes → OpenGL camera axes (flip y and z).
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])

_local = threading.local()
_warned = False


def backend() -> str:
    """Name of the back end this thread renders with: 'egl', 'osmesa', … or 'numpy'."""
    return "numpy" if _gl_renderer(1, 1) is None else str(PLATFORM)


def _gl_renderer(width: int, height: int):
    """This thread's ``pyrender.OffscreenRenderer``, resized to (width, height); None without GL."""
    global _warned
    if getattr(_local, "failed", False) or pyrender is None:
        if not _warned:
            warnings.warn("lampflow.render: no OpenGL (EGL/OSMesa) available "
                          f"({_IMPORT_ERROR or getattr(_local, 'error', '')}); falling back to a "
                          "slow numpy z-buffer", RuntimeWarning, stacklevel=3)
            _warned = True
        return None
    r = getattr(_local, "renderer", None)
    if r is None:
        try:
            r = pyrender.OffscreenRenderer(width, height)
        except Exception as exc:  # no usable GL context on this machine/thread
            _local.failed, _local.error = True, exc
            return _gl_renderer(width, height)
        _local.renderer = r
    elif (r.viewport_width, r.viewport_height) != (width, height):
        r.viewport_width, r.viewport_height = width, height
    return r


def close() -> None:
    """Release this thread's GL context (optional; contexts die with their process)."""
    r = getattr(_local, "renderer", None)
    if r is not None:
        r.delete()
        _local.renderer = None


def gl_camera(camera: Camera, znear: float = 0.05, zfar: float = 100.0):
    """A ``pyrender.IntrinsicsCamera`` equivalent to ``camera`` (K only; no distortion).

    +0.5 px on the principal point: OpenGL pixel centres sit at half-integers, OpenCV's
    at integers.
    """
    return pyrender.IntrinsicsCamera(fx=camera.fx, fy=camera.fy, cx=camera.cx + 0.5,
                                     cy=camera.cy + 0.5, znear=znear, zfar=zfar)


def render(scene, camera: Camera, T_W_C: np.ndarray, *, depth_only: bool = False,
           flags: int | None = None, znear: float = 0.05, zfar: float = 100.0):
    """Render ``scene`` (a ``pyrender.Scene`` in world frame W) from the OpenCV pose ``T_W_C``.

    Parameters
    ----------
    scene : pyrender.Scene without a camera of its own (one is added and removed here).
    camera : intrinsics (K, width, height); distortion is ignored (ideal pinhole image).
    T_W_C : 4×4 world ← camera, OpenCV axes.
    depth_only : return ``(None, depth)`` (faster).
    flags : extra ``pyrender.RenderFlags`` (e.g. ``RGBA``, ``FLAT``, ``SKIP_CULL_FACES``).
    znear, zfar : clip planes (m); keep them tight for depth precision.

    Returns
    -------
    color : (H, W, 3) uint8 (or (H, W, 4) with RGBA), None if ``depth_only``.
    depth : (H, W) float32, camera-frame z in m, 0 = background.
    """
    W, H = int(camera.width), int(camera.height)
    r = _gl_renderer(W, H)
    if r is None:
        return _numpy_render_scene(scene, camera, T_W_C, depth_only, znear, zfar)
    node = scene.add(gl_camera(camera, znear, zfar), pose=np.asarray(T_W_C, float) @ CV_TO_GL)
    prev_main = scene.main_camera_node
    scene.main_camera_node = node
    try:
        f = flags or 0
        seg = None
        if depth_only:
            # pyrender reads depth from multisample 0, which is not the pixel centre
            # (measured: −0.125, +0.375 px); its SEG mode disables multisampling, so
            # depth is sampled at pixel centres. Every mesh node gets a dummy colour.
            f |= pyrender.RenderFlags.DEPTH_ONLY | pyrender.RenderFlags.SEG
            seg = {n: (255, 255, 255) for n in scene.mesh_nodes}
        out = r.render(scene, flags=f, seg_node_map=seg)
    finally:
        scene.remove_node(node)
        if prev_main is not None and prev_main in scene.nodes:
            scene.main_camera_node = prev_main
    if depth_only:
        return None, out
    color, depth = out
    return color, depth


def mesh_scene(mesh) -> "pyrender.Scene":
    """A scene holding one trimesh at the origin (flat-shaded, culling off in :func:`render_mesh_depth`)."""
    scene = pyrender.Scene(ambient_light=np.ones(3) * 0.3)
    scene.add(pyrender.Mesh.from_trimesh(mesh, smooth=False))
    return scene


def render_mesh_depth(mesh, camera: Camera, T_C_O: np.ndarray, *, scene=None,
                      znear: float = 0.05, zfar: float = 100.0) -> np.ndarray:
    """Depth image (m, 0 = background) of a mesh given in frame O, seen with pose ``T_C_O``.

    Back faces are rendered too (``SKIP_CULL_FACES``): an occluder's inside counts.
    Pass a prebuilt ``scene`` (:func:`mesh_scene`) to render many views of one mesh.
    """
    T_O_C = np.linalg.inv(np.asarray(T_C_O, float))
    if _gl_renderer(int(camera.width), int(camera.height)) is None:
        return zbuffer(np.asarray(mesh.vertices), np.asarray(mesh.faces), camera, T_C_O,
                       znear, zfar)[0]
    scene = scene if scene is not None else mesh_scene(mesh)
    _, depth = render(scene, camera, T_O_C, depth_only=True,
                      flags=pyrender.RenderFlags.SKIP_CULL_FACES, znear=znear, zfar=zfar)
    return depth


# --------------------------------------------------------------------------- numpy fallback

def zbuffer(vertices: np.ndarray, faces: np.ndarray, camera: Camera, T_C_O: np.ndarray,
            znear: float = 0.05, zfar: float = 100.0, face_values: np.ndarray | None = None):
    """Rasterize triangles into a depth buffer with numpy (the no-GL fallback).

    Perspective-correct depth (1/z interpolated), pixel centres at integer (u, v),
    no clipping beyond discarding triangles with a vertex outside [znear, zfar].
    Returns ``(depth (H,W) float32 with 0 = background, face_index (H,W) int, −1 = none)``;
    ``face_values`` is unused here and kept for callers that colour by face.
    """
    W, H = int(camera.width), int(camera.height)
    P = np.asarray(vertices, float) @ T_C_O[:3, :3].T + T_C_O[:3, 3]
    z = P[:, 2]
    uv = camera.project_undistorted(np.where(z[:, None] > 1e-9, P, np.nan))
    inv_depth = np.zeros((H, W))
    fidx = np.full((H, W), -1, int)
    for fi, (a, b, c) in enumerate(np.asarray(faces)):
        za, zb, zc = z[a], z[b], z[c]
        if min(za, zb, zc) < znear or max(za, zb, zc) > zfar:
            continue
        (ua, va), (ub, vb), (uc, vc) = uv[a], uv[b], uv[c]
        area = (ub - ua) * (vc - va) - (uc - ua) * (vb - va)
        if abs(area) < 1e-12:
            continue
        u0, u1 = max(int(np.ceil(min(ua, ub, uc))), 0), min(int(np.floor(max(ua, ub, uc))), W - 1)
        v0, v1 = max(int(np.ceil(min(va, vb, vc))), 0), min(int(np.floor(max(va, vb, vc))), H - 1)
        if u0 > u1 or v0 > v1:
            continue
        uu, vv = np.meshgrid(np.arange(u0, u1 + 1), np.arange(v0, v1 + 1))
        w0 = ((ub - uu) * (vc - vv) - (uc - uu) * (vb - vv)) / area
        w1 = ((uc - uu) * (va - vv) - (ua - uu) * (vc - vv)) / area
        w2 = 1.0 - w0 - w1
        inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
        if not inside.any():
            continue
        iz = w0 / za + w1 / zb + w2 / zc
        cur = inv_depth[v0:v1 + 1, u0:u1 + 1]
        win = inside & (iz > cur)
        cur[win] = iz[win]
        fidx[v0:v1 + 1, u0:u1 + 1][win] = fi
    depth = np.where(inv_depth > 0, 1.0 / np.where(inv_depth > 0, inv_depth, 1.0), 0.0)
    return depth.astype(np.float32), fidx


def _numpy_render_scene(scene, camera, T_W_C, depth_only, znear, zfar):
    """Fallback of :func:`render`: z-buffer of all mesh primitives, flat base colours."""
    T_C_W = np.linalg.inv(np.asarray(T_W_C, float))
    verts, faces, colours, base = [], [], [], 0
    for node in scene.mesh_nodes:
        T_W_N = scene.get_pose(node)
        for prim in node.mesh.primitives:
            v = np.asarray(prim.positions, float) @ T_W_N[:3, :3].T + T_W_N[:3, 3]
            f = (np.asarray(prim.indices).reshape(-1, 3) if prim.indices is not None
                 else np.arange(len(v)).reshape(-1, 3))
            col = getattr(prim.material, "baseColorFactor", None)
            col = np.ones(4) if col is None else np.asarray(col, float)
            verts.append(v)
            faces.append(f + base)
            colours.append(np.tile(col[:3], (len(f), 1)))
            base += len(v)
    if not verts:
        depth = np.zeros((camera.height, camera.width), np.float32)
        return (None if depth_only else np.zeros((*depth.shape, 3), np.uint8)), depth
    depth, fidx = zbuffer(np.vstack(verts), np.vstack(faces), camera, T_C_W, znear, zfar)
    if depth_only:
        return None, depth
    colour_per_face = np.vstack(colours)
    color = np.zeros((*depth.shape, 3), np.uint8)
    hit = fidx >= 0
    color[hit] = np.clip(colour_per_face[fidx[hit]] * 255, 0, 255).astype(np.uint8)
    return color, depth
