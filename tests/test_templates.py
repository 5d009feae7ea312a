"""Visible-edge extraction and the template DB (paper §3.1 "Model registration")."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from lampflow.catalogue import load_catalogue
from lampflow.meshedges import candidate_edges, mesh_edges, visible_edges
from lampflow.templatedb import look_at_R_C_O, nearest_views, view_directions, view_slice
from lampflow.stages import templates as stage
from lampflow.stages.templates import build_templates, model_templates, render_camera_for

ROOT = Path(__file__).resolve().parent.parent
D = 3.0                                     # camera distance (m)


def view_pose(v):
    T = np.eye(4)
    T[:3, :3] = look_at_R_C_O(v)
    T[2, 3] = D
    return T


def render_view(mesh, v, size=768):
    from lampflow.render import render_mesh_depth
    cam = render_camera_for(float(np.linalg.norm(mesh.vertices, axis=1).max()), D, size)
    T = view_pose(np.asarray(v, float))
    return render_mesh_depth(mesh, cam, T, znear=1.0, zfar=5.0), cam, T


def on_segment(points, a, b, tol=1e-6):
    """(N,) bool: points on the segment a–b."""
    ab = b - a
    t = np.clip((points - a) @ ab / (ab @ ab), 0, 1)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1) < tol


def box_edges(lo, hi):
    """The 12 edges of an axis-aligned box as (a, b) pairs."""
    c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    out = []
    for i in range(8):
        for j in range(i + 1, 8):
            if np.count_nonzero(c[i] != c[j]) == 1:
                out.append((c[i], c[j]))
    return out


BOX_LO, BOX_HI = np.array([-0.2, -0.1, -0.1]), np.array([0.2, 0.1, 0.0])


def visible_box_edges(v):
    box = trimesh.creation.box(bounds=[BOX_LO, BOX_HI])
    es = mesh_edges(box)
    depth, cam, T = render_view(box, v)
    segs, pts, dirs = visible_edges(es, D * np.asarray(v), depth, cam, T)
    cover = []
    for a, b in box_edges(BOX_LO, BOX_HI):
        on = on_segment(pts, a, b)
        cover.append(on.sum() * 0.0015 / np.linalg.norm(b - a))
        if on.any():   # directions of the samples are the edge's direction
            assert np.allclose(np.abs(dirs[on] @ (b - a)) / np.linalg.norm(b - a), 1.0, atol=1e-6)
    assert on_segment(pts, *box_edges(BOX_LO, BOX_HI)[0]).shape == (len(pts),)
    return np.array(cover), box_edges(BOX_LO, BOX_HI), pts


def test_box_from_below_shows_exactly_its_bottom_rectangle():
    cover, edges, pts = visible_box_edges([0.0, 0.0, 1.0])
    bottom = np.array([a[2] == 0 and b[2] == 0 for a, b in edges])
    assert np.all(cover[bottom] > 0.99) and np.all(cover[bottom] < 1.01)
    assert np.all(cover[~bottom] == 0)       # vertical and top edges hidden by the box
    assert len(pts) == pytest.approx(2 * (0.4 + 0.2) / 0.0015, abs=4)


def test_box_oblique_view_shows_bottom_front_face_and_its_outline():
    v = np.array([np.cos(np.radians(45)), 0.0, np.sin(np.radians(45))])   # camera at +x, below
    cover, edges, _ = visible_box_edges(v)
    expected = []
    for a, b in edges:
        bottom = a[2] == 0 and b[2] == 0
        front_face = a[0] == 0.2 and b[0] == 0.2          # the +x side faces the camera
        expected.append(bottom or front_face)
    expected = np.array(expected)
    assert expected.sum() == 7
    assert np.all(cover[expected] > 0.99) and np.all(cover[expected] < 1.01), cover
    assert np.all(cover[~expected] == 0), cover


def test_flat_diagonals_are_never_edges_even_seen_edge_on():
    box = trimesh.creation.box(bounds=[BOX_LO, BOX_HI])
    es = mesh_edges(box)
    assert len(es.p0) == 18                         # 12 box edges + 6 face diagonals
    diagonal = np.count_nonzero(np.abs(es.p1 - es.p0) > 1e-12, axis=1) > 1
    assert diagonal.sum() == 6 and np.all(es.coplanar == diagonal)
    # camera exactly in the plane of the bottom face (z = 0) and of the side faces
    for cam, n_expected in (([3.0, 0.0, 0.0], 7), ([0.0, 3.0, 0.0], 7), ([0.0, 0.0, 3.0], 4),
                            ([2.0, 2.0, 0.0], 9), ([0.2, 0.0, 3.0], 7)):
        cam = np.array(cam)
        cand = candidate_edges(es, cam)
        assert not cand[diagonal].any()
        # box edges are all sharp (<na, nb> = 0 < 0.92); kept unless both faces turn away
        expected = []
        for a, b in zip(es.p0[~diagonal], es.p1[~diagonal]):
            faces = [(ax, BOX_HI[ax] if a[ax] == BOX_HI[ax] else BOX_LO[ax])
                     for ax in range(3) if a[ax] == b[ax]]
            expected.append(any((cam[ax] - bound) * (1 if bound == BOX_HI[ax] else -1) >= 0
                                for ax, bound in faces))
        assert np.array_equal(cand[~diagonal], expected) and sum(expected) == n_expected


def test_outline_of_a_smooth_cylinder():
    r = 0.05
    cyl = trimesh.creation.cylinder(radius=r, segment=[[-0.5, 0, -0.1], [0.5, 0, -0.1]], sections=64)
    es = mesh_edges(cyl)
    dirs = es.directions
    lateral = np.abs(dirs[:, 0]) > 1 - 1e-12        # generator lines along the axis
    assert lateral.sum() == 64 and not es.always[lateral].any()   # 5.6° apart: not sharp
    assert es.coplanar[(np.abs(dirs[:, 0]) > 0.999) & ~lateral].all()   # quad diagonals: flat
    cand = candidate_edges(es, np.array([0.0, 0.0, D]))
    ys = es.p0[lateral & cand, 1]
    assert len(ys) == 2 and ys.min() < 0 < ys.max()
    assert np.all(np.abs(ys) >= r * np.cos(2 * np.pi / 64) - 1e-9)
    # the end caps' rims are sharp (90°) and always candidates
    rad = lambda p: np.hypot(p[:, 1], p[:, 2] + 0.1)  # noqa: E731
    rim = (np.abs(dirs[:, 0]) < 1e-9) & np.isclose(rad(es.p0), r) & np.isclose(rad(es.p1), r)
    assert rim.sum() == 2 * 64 and es.always[rim].all()
    spokes = (np.abs(dirs[:, 0]) < 1e-9) & ~rim     # cap triangulation: flat, never an edge
    assert spokes.any() and es.coplanar[spokes].all()


def test_edges_hidden_behind_another_part_are_removed():
    plate = trimesh.creation.box(bounds=[[-0.2, -0.2, -0.01], [0.2, 0.2, 0.0]])
    block = trimesh.creation.box(bounds=[[0.1, -0.05, -0.2], [0.4, 0.05, -0.1]])
    mesh = trimesh.util.concatenate([plate, block])
    es = mesh_edges(mesh)
    v = np.array([0.0, 0.0, 1.0])
    depth, cam, T = render_view(mesh, v)
    _, pts_all, _ = visible_edges(es, D * v, None, None, None)
    _, pts, _ = visible_edges(es, D * v, depth, cam, T)
    on_block = pts_all[:, 2] <= -0.1 + 1e-9
    assert on_block.sum() > 100                     # without occlusion the block's edges count
    blk = pts[pts[:, 2] <= -0.1 + 1e-9]
    # the plate edge x = 0.2 at depth 3.0 m hides the block up to x = 0.2·(3 + z_b)/3 …
    x_shadow = 0.2 * (D + 0.1) / D
    assert not np.any(blk[:, 0] < x_shadow - 0.004)
    # … and the block's bottom-face edges beyond the plate stay visible
    bottom_out = (pts_all[:, 2] == -0.1) & (pts_all[:, 0] > x_shadow + 0.004)
    assert bottom_out.sum() > 50
    kept = {tuple(p) for p in np.round(blk, 7)}
    assert all(tuple(p) in kept for p in np.round(pts_all[bottom_out], 7))
    # the plate's own top face edges (behind the plate) are hidden
    assert not np.any(np.isclose(pts[:, 2], -0.01) & (np.abs(pts[:, 0]) < 0.19) & (np.abs(pts[:, 1]) < 0.19))


@pytest.fixture(scope="module")
def db():
    cat, _ = load_catalogue(ROOT / "catalogue" / "lamps.yaml")
    params = {**stage.DEFAULT_PARAMS, "view_step_deg": 30.0, "render_size_px": 512}
    return cat, params, build_templates(cat, params)["db"]


def test_db_layout_follows_the_contract(db):
    cat, params, tree = db
    root = tree.attrs[""]
    assert root["models"] == cat.ids and root["nominal_distance_m"] == 3.0
    assert np.asarray(root["render_camera"]["K"]).shape == (3, 3)
    V = len(view_directions(params["min_elevation_deg"], params["view_step_deg"]))
    for mid in cat.ids:
        g = tree.subtree(f"models/{mid}")
        assert g["view_R_C_O"].shape == (V, 3, 3) and g["view_R_C_O"].dtype == np.float64
        assert g["view_dir_O"].shape == (V, 3)
        # elevation from the ceiling plane ≥ the minimum, full azimuth
        elev = np.degrees(np.arcsin(g["view_dir_O"][:, 2]))
        assert elev.min() == pytest.approx(params["min_elevation_deg"]) and elev.max() == 90.0
        az = np.degrees(np.arctan2(g["view_dir_O"][:, 1], g["view_dir_O"][:, 0]))
        assert az.min() < -135 and az.max() > 135
        # the camera looks at the origin: its optical axis is −view_dir
        assert np.allclose(g["view_R_C_O"][:, 2, :], -g["view_dir_O"])
        for arr, off, w in (("segments", "seg_offsets", 6), ("points", "pt_offsets", 3)):
            assert g[arr].dtype == np.float32 and g[arr].shape[1] == w
            o = g[off]
            assert o.dtype == np.int64 and o[0] == 0 and o[-1] == len(g[arr]) and np.all(np.diff(o) > 0)
        assert np.allclose(np.linalg.norm(g["point_dirs"], axis=1), 1.0, atol=1e-5)
        assert g["bbox_extent_O"].shape == (8, 3)
        # every point lies on the mesh surface
        sample = g["points"][:: max(1, len(g["points"]) // 2000)]
        _, dist, _ = trimesh.proximity.closest_point(cat[mid].mesh, sample)
        assert dist.max() < 1e-5
        attrs = tree.attrs[f"models/{mid}"]
        assert attrs["brand"] == cat[mid].meta["brand"] and attrs["n_views"] == V
        assert attrs["n_points"] == len(g["points"])


def test_model_4_differs_from_model_1_only_by_edges(db):
    cat, _, tree = db
    m1, m4 = tree.subtree("models/model_1"), tree.subtree("models/model_4")
    assert np.array_equal(m1["emitter_corners"], m4["emitter_corners"])
    p1, _ = view_slice(m1, 0)                       # nadir view
    p4, _ = view_slice(m4, 0)
    inside = lambda p: (np.abs(p[:, 0]) < 0.6) & (np.abs(p[:, 1]) < 0.07)  # noqa: E731
    assert inside(p1).sum() == 0                    # flat diffuser: nothing inside the emitter
    assert inside(p4).sum() > 1000                  # louvre blades


def test_mirrored_views_match_rendered_views(db, monkeypatch):
    """Views computed as mirror images of another view equal the views rendered directly."""
    _, params, _ = db
    plate = trimesh.creation.box(bounds=[[-0.3, -0.15, -0.01], [0.3, 0.15, 0.0]])
    blocks = [trimesh.creation.box(bounds=np.sort([[sx * 0.05, sy * 0.02, -0.12],
                                                   [sx * 0.25, sy * 0.12, -0.04]], axis=0))
              for sx in (-1, 1) for sy in (-1, 1)]
    mesh = trimesh.util.concatenate([plate, *blocks])
    dirs = view_directions(params["min_elevation_deg"], params["view_step_deg"])
    cam = render_camera_for(0.4, 3.0, 512)
    mirrored = model_templates(mesh, dirs, cam, 3.0, params)
    assert stage.mirror_symmetric(mesh, mesh_edges(mesh), 0)
    monkeypatch.setattr(stage, "mirror_symmetric", lambda *a, **k: False)
    direct = model_templates(mesh, dirs, cam, 3.0, params)
    assert np.array_equal(direct["view_R_C_O"], mirrored["view_R_C_O"])
    from lampflow.render import render_mesh_depth
    for v in range(len(dirs)):
        a = {tuple(p) for p in np.round(view_slice(direct, v)[0], 5)}
        b = {tuple(p) for p in np.round(view_slice(mirrored, v)[0], 5)}
        assert len(a) > 500 and len(a ^ b) <= 0.06 * len(a | b), v
        if not a ^ b:
            continue
        # the views differ only where a render cannot decide: within 2 px of a depth jump
        T = view_pose(dirs[v])
        d = render_mesh_depth(mesh, cam, T, znear=2.0, zfar=4.0)
        d = np.where(d > 0, d, 10.0)
        jump = np.zeros(d.shape, bool)
        jump[:, 1:] |= np.abs(np.diff(d, axis=1)) > 0.01
        jump[1:, :] |= np.abs(np.diff(d, axis=0)) > 0.01
        jy, jx = np.nonzero(jump)
        diff = np.array(sorted(a ^ b))
        uv = cam.project_undistorted(diff @ T[:3, :3].T + T[:3, 3])
        dist = np.min(np.hypot(uv[:, :1] - jx[None], uv[:, 1:] - jy[None]), axis=1)
        assert dist.max() <= 2.5, (v, dist.max())


def test_nearest_views(db):
    _, _, tree = db
    g = tree.subtree("models/model_1")
    for v in (0, 5, len(g["view_dir_O"]) - 1):
        T = np.eye(4)
        T[:3, :3] = g["view_R_C_O"][v]
        T[2, 3] = 4.0
        idx, ang = nearest_views(g, T, k=3)
        assert idx[0] == v and ang[0] == pytest.approx(0, abs=1e-6) and np.all(np.diff(ang) >= 0)
        idx_r, _ = nearest_views(g, g["view_R_C_O"][v], k=1)
        assert idx_r[0] == v


def test_build_is_deterministic(db):
    cat, params, tree = db
    from lampflow.catalogue import Catalogue
    one = Catalogue(models={"model_3": cat["model_3"]}, path=cat.path)
    # the render camera depends on the largest model: compare with the same camera
    again = model_templates(cat["model_3"].mesh,
                            view_directions(params["min_elevation_deg"], params["view_step_deg"]),
                            render_camera_for(max(float(np.linalg.norm(m.mesh.vertices, axis=1).max())
                                                  for m in cat), 3.0, params["render_size_px"]),
                            3.0, params)
    for k, arr in again.items():
        assert np.array_equal(arr, tree[f"models/model_3/{k}"]), k
    assert build_templates(one, params)["db"].attrs["models/model_3"]["n_views"] > 0


# ------------------------------------------------------------------ cache invalidation
def _templates_key(tmp_path, name):
    """The templates entry key the engine plans for the demo survey on a copy of the catalogue."""
    from lampflow.engine import build_plan
    from lampflow.pipeline import load_pipeline
    from lampflow.survey import load_survey
    pipeline = ROOT / "pipeline.yaml"
    survey_dir = tmp_path / "survey"
    if not survey_dir.exists():
        shutil.copytree(ROOT / "examples" / "demo", survey_dir)
        text = (survey_dir / "survey.yaml").read_text().replace("../../catalogue/lamps.yaml",
                                                                 "../catalogue/lamps.yaml")
        (survey_dir / "survey.yaml").write_text(text)
    survey = load_survey(survey_dir / "survey.yaml", load_pipeline(pipeline))
    plan = build_plan(pipeline, survey, tmp_path / f"cache_{name}")
    (task,) = plan.stage_tasks("templates")
    return task.key


def test_db_is_rebuilt_only_when_catalogue_mesh_or_parameter_changes(tmp_path):
    shutil.copytree(ROOT / "catalogue", tmp_path / "catalogue")
    base = _templates_key(tmp_path, "a")
    assert _templates_key(tmp_path, "b") == base                       # nothing changed
    mesh = tmp_path / "catalogue" / "meshes" / "model_3.obj"
    original = mesh.read_bytes()
    mesh.write_bytes(original + b"\n# touched\n")
    assert _templates_key(tmp_path, "c") != base                       # a mesh file
    mesh.write_bytes(original)
    assert _templates_key(tmp_path, "d") == base
    yml = tmp_path / "catalogue" / "lamps.yaml"
    yml.write_text(yml.read_text().replace("cost_eur: 95.0", "cost_eur: 96.0", 1))
    assert _templates_key(tmp_path, "e") != base                       # the catalogue file
    yml.write_text(yml.read_text().replace("cost_eur: 96.0", "cost_eur: 95.0", 1))
    assert _templates_key(tmp_path, "f") == base
    survey = tmp_path / "survey" / "survey.yaml"
    survey.write_text(survey.read_text() + "params:\n  templates:\n    view_step_deg: 20.0\n")
    assert _templates_key(tmp_path, "g") != base                       # a parameter
    survey.write_text(survey.read_text().replace("view_step_deg: 20.0", "view_step_deg: 15.0"))
    assert _templates_key(tmp_path, "h") == base                       # the default, spelled out


def test_db_zarr_round_trip_preserves_every_array_and_attribute(db, tmp_path):
    from lampflow.artifacts import to_jsonable
    from lampflow.cache import read_zarr, write_zarr
    _, _, tree = db
    write_zarr(tmp_path / "db.zarr", tree)
    back = read_zarr(tmp_path / "db.zarr")
    assert sorted(back) == sorted(tree) and len(tree) > 20
    for k in tree:
        a, b = np.asarray(tree[k]), back[k]
        assert b.dtype == a.dtype and b.shape == a.shape and np.array_equal(b, a), k
    assert sorted(back.attrs) == sorted(tree.attrs)
    for k in tree.attrs:
        assert back.attrs[k] == to_jsonable(tree.attrs[k]), k
