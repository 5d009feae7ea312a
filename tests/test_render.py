"""The shared offscreen renderer: OpenCV camera conventions, depth, threads, numpy fallback."""
from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from lampflow import render as R
from lampflow.camera import Camera
from lampflow.transforms import invert, make_pose

K = np.array([[500.0, 0, 319.5], [0, 520.0, 241.0], [0, 0, 1]])
CAM = Camera(K=K, width=640, height=480)
BOX = trimesh.creation.box(bounds=[[-0.2, -0.1, -0.05], [0.2, 0.1, 0.05]])
T_C_O = make_pose(Rotation.from_euler("xyz", [20, -10, 35], degrees=True), [0.05, -0.03, 2.0])


def hull_distance(mask, uv):
    """Signed distance (px, + inside) of every mask pixel centre to the convex hull of uv."""
    hull = cv2.convexHull(uv.astype(np.float32))
    ys, xs = np.nonzero(mask)
    return np.array([cv2.pointPolygonTest(hull, (float(x), float(y)), True) for x, y in zip(xs, ys)])


def test_depth_render_follows_opencv_projection():
    depth = R.render_mesh_depth(BOX, CAM, T_C_O, znear=1.0, zfar=3.0)
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    uv = CAM.project(T_C_O, BOX.vertices)
    d = hull_distance(depth > 0, uv)
    assert d.min() > -0.75                   # no pixel centre outside the projected box
    hull = cv2.convexHull(uv.astype(np.float32))
    grid = [(x, y) for y in range(0, 480, 3) for x in range(0, 640, 3)
            if cv2.pointPolygonTest(hull, (float(x), float(y)), True) > 0.75]
    assert all(depth[y, x] > 0 for x, y in grid)   # every pixel centre inside is covered
    # depth is the camera-frame z of the surface: ray through the centre of the +z face
    p_C = T_C_O[:3, :3] @ np.array([0, 0, 0.05]) + T_C_O[:3, 3]
    u, v = CAM.project_undistorted(p_C[None])[0]
    if T_C_O[:3, :3][:, 2] @ -T_C_O[:3, 3] > 0:      # that face is seen
        assert depth[int(round(v)), int(round(u))] == pytest.approx(p_C[2], abs=2e-3)
    assert np.all(depth[depth > 0] > 1.7) and np.all(depth[depth > 0] < 2.3)
    # exact depth at pixel centres: compare with ray casting through (u, v)
    mesh_C = trimesh.Trimesh(BOX.vertices @ T_C_O[:3, :3].T + T_C_O[:3, 3], BOX.faces)
    ys, xs = np.nonzero(cv2.erode((depth > 0).astype(np.uint8), np.ones((5, 5), np.uint8)))
    sel = np.arange(0, len(xs), 23)
    rays = np.c_[(xs[sel] - K[0, 2]) / K[0, 0], (ys[sel] - K[1, 2]) / K[1, 1], np.ones(len(sel))]
    loc, ray_idx, _ = mesh_C.ray.intersects_location(np.zeros_like(rays), rays, multiple_hits=False)
    assert len(ray_idx) == len(sel)
    assert np.abs(depth[ys[sel][ray_idx], xs[sel][ray_idx]] - loc[:, 2]).max() < 1e-4


def test_scene_render_with_pose_and_colour():
    import pyrender
    scene = pyrender.Scene(bg_color=[0, 0, 0, 0], ambient_light=[1.0, 1.0, 1.0])
    mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 0.0, 0.0, 1.0])
    scene.add(pyrender.Mesh.from_trimesh(BOX, material=mat, smooth=False),
              pose=make_pose(np.eye(3), [1.0, 2.0, 3.0]))      # the box somewhere in W
    T_W_O = make_pose(np.eye(3), [1.0, 2.0, 3.0])
    T_W_C = T_W_O @ invert(T_C_O)
    color, depth = R.render(scene, CAM, T_W_C, znear=1.0, zfar=3.0)
    assert color.shape == (480, 640, 3)
    hit = depth > 0
    assert hit.sum() > 1000
    assert color[hit][:, 0].mean() > 100 and color[hit][:, 1:].mean() < 30   # red box
    # background stays black but for the multisampled (anti-aliased) outline pixels
    near = cv2.dilate(hit.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert np.all(color[~near] == 0) and np.count_nonzero(color[~hit].sum(1)) < 0.05 * hit.sum()
    assert len(scene.camera_nodes) == 0                    # the temporary camera is removed
    ref = R.render_mesh_depth(BOX, CAM, T_C_O, znear=1.0, zfar=3.0) > 0
    border = cv2.dilate(ref.astype(np.uint8), np.ones((3, 3), np.uint8)) != cv2.erode(
        ref.astype(np.uint8), np.ones((3, 3), np.uint8))
    assert np.all(border[ref != hit])           # same silhouette up to the outline pixels


def test_renders_in_another_thread():
    out = {}

    def work():
        out["depth"] = R.render_mesh_depth(BOX, CAM, T_C_O, znear=1.0, zfar=3.0)
        R.close()

    t = threading.Thread(target=work)
    t.start()
    t.join()
    ref = R.render_mesh_depth(BOX, CAM, T_C_O, znear=1.0, zfar=3.0)
    assert np.array_equal(out["depth"], ref)


def test_numpy_zbuffer_matches_gl():
    gl = R.render_mesh_depth(BOX, CAM, T_C_O, znear=1.0, zfar=3.0)
    zb, face = R.zbuffer(BOX.vertices, BOX.faces, CAM, T_C_O, znear=1.0, zfar=3.0)
    a, b = gl > 0, zb > 0
    border = cv2.dilate(a.astype(np.uint8), np.ones((3, 3), np.uint8)) != cv2.erode(
        a.astype(np.uint8), np.ones((3, 3), np.uint8))
    assert np.all(border[a != b])                           # differ on the outline only
    inner = cv2.erode((a & b).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert np.abs(gl[inner] - zb[inner]).max() < 1e-3
    assert set(np.unique(face[b])) <= set(range(len(BOX.faces)))
