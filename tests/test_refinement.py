"""Tests of the ``refinement`` stage on rendered frames of the shipped catalogue meshes (paper §3.4).

A frame is rendered with lampflow.render (pyrender, headless) from the catalogue mesh of
a lamp at a known pose ``T_C_O`` under a grey ceiling, faces flat-shaded by their normal
(so the mesh's real 3D edges — housing, frame, louvres, wires — show) and the emitter
white. Templates come from the templates stage's own builder (a few views around the
test's line of sight, to keep the test fast), tensors from lampflow.chamfer, and the
selection table is what the selection stage would hand over, with coarse poses
perturbed from the truth. model_1 and model_4 share exactly the same emitter, so only
the frame and louvres tell them apart: the hardest identification in the catalogue.
"""
from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pandas as pd
import pytest
import yaml
from scipy.spatial.transform import Rotation

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from lampflow import chamfer  # noqa: E402
from lampflow import render as rendering  # noqa: E402
from lampflow.artifacts import ArrayTree  # noqa: E402
from lampflow.camera import Camera  # noqa: E402
from lampflow.catalogue import load_catalogue  # noqa: E402
from lampflow.d2co import ImageGradient, score_pose  # noqa: E402
from lampflow.d2co import subsample  # noqa: E402
from lampflow.stages.refinement import (DETECTION_COLUMNS, TemplateViews, behind_emitter,  # noqa: E402
                                       body_z_min, refine_detections)
from lampflow.stages.templates import (DEFAULT_PARAMS, model_templates,  # noqa: E402
                                       render_camera_for)
from lampflow.templatedb import camera_dir_O, nearest_views, view_slice  # noqa: E402
from lampflow.transforms import invert, make_pose, pose_from_row, pose_to_row, rotation_angle_deg  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CAM = Camera(K=np.array([[700.0, 0, 400], [0, 700.0, 300], [0, 0, 1]]), width=800, height=600)
with open(os.path.join(ROOT, "pipeline.yaml")) as fh:
    PARAMS = yaml.safe_load(fh)["stages"]["refinement"]["params"]  # the shipped defaults
MODELS = ("model_1", "model_4")


def lamp_pose(yaw_deg, tilt_deg, t):
    """T_C_O of a ceiling lamp seen from below: O's +z (emission) towards the camera."""
    R = (Rotation.from_euler("x", 180 - tilt_deg, degrees=True)
         * Rotation.from_euler("z", yaw_deg, degrees=True))
    return make_pose(R, t)


def render_lamp(model, T_C_O, seed=0, camera=None, dome=False):
    import trimesh
    mesh = model.mesh.copy()
    n, c = mesh.face_normals, mesh.triangles_center
    shade = 0.45 + 0.25 * np.clip(n[:, 2], 0, 1) + 0.2 * n[:, 0] + 0.1 * n[:, 1]
    grey = np.clip(shade * 255, 0, 255)
    e = np.asarray(model.emitter_corners)
    emitter = ((np.abs(c[:, 2]) < 1e-3) & (np.abs(n[:, 2]) > 0.9)
               & (np.abs(c[:, 0]) < np.abs(e[:, 0]).max()) & (np.abs(c[:, 1]) < np.abs(e[:, 1]).max()))
    grey[emitter] = 255
    mesh.visual = trimesh.visual.ColorVisuals(
        mesh, face_colors=np.c_[grey, grey, grey, np.full(len(grey), 255)].astype(np.uint8))
    return render_under_ceiling([mesh], T_C_O, seed, camera, dome)


def render_under_ceiling(parts, T_C_O, seed, camera=None, dome=False):
    """Flat-shaded render of ``parts`` (the first: the lamp body) below a grey ceiling, with noise;
    with ``camera`` (default CAM); with ``dome`` the ceiling 400 m across and a grey sphere (60 m)
    around the scene, for grazing views that would see past an 8 m ceiling."""
    import pyrender
    import trimesh
    zc = parts[0].bounds[0, 2] - 0.05
    h = 200.0 if dome else 4.0
    ceiling = trimesh.Trimesh(vertices=[[-h, -h, zc], [h, -h, zc], [h, h, zc], [-h, h, zc]],
                              faces=[[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]])
    ceiling.visual = trimesh.visual.ColorVisuals(
        ceiling, face_colors=np.tile([125, 125, 125, 255], (4, 1)).astype(np.uint8))
    extra = []
    if dome:
        sphere = trimesh.creation.icosphere(subdivisions=2, radius=60.0)
        sphere = trimesh.Trimesh(sphere.vertices, np.r_[sphere.faces, sphere.faces[:, ::-1]], process=False)
        sphere.visual = trimesh.visual.ColorVisuals(
            sphere, face_colors=np.tile([90, 90, 90, 255], (len(sphere.faces), 1)).astype(np.uint8))
        extra.append(sphere)
    scene = pyrender.Scene(ambient_light=np.ones(3))
    for part in (*parts, ceiling, *extra):
        scene.add(pyrender.Mesh.from_trimesh(part, smooth=False))
    color, _ = rendering.render(scene, CAM if camera is None else camera, invert(T_C_O), flags=pyrender.RenderFlags.FLAT)
    img = color[..., 0].astype(float)
    img += np.random.default_rng(seed).normal(0, 1.5, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def catalogue():
    cat = load_catalogue(os.path.join(ROOT, "catalogue", "lamps.yaml"))
    return cat[0] if isinstance(cat, tuple) else cat


def templates_near(catalogue, T_list, models=MODELS):
    """A template DB (templates-stage layout) with views around the given poses' lines of sight."""
    p = dict(DEFAULT_PARAMS)
    radius = max(float(np.linalg.norm(m.mesh.vertices, axis=1).max()) for m in catalogue)
    rcam = render_camera_for(radius, p["nominal_distance_m"], 512)
    dirs = []
    for T in T_list:
        d = camera_dir_O(T)
        a = np.cross(d, [1.0, 0, 0])
        a /= np.linalg.norm(a)
        dirs.append(d)
        for k in range(3):  # three views 6° away
            ax = Rotation.from_rotvec(d * (2 * np.pi * k / 3)).apply(a)
            dirs.append(Rotation.from_rotvec(ax * np.radians(6)).apply(d))
    dirs = np.asarray(dirs)
    db = ArrayTree()
    for m in models:
        arrays = model_templates(catalogue.models[m].mesh, dirs, rcam, p["nominal_distance_m"], p)
        for k, v in arrays.items():
            db[f"models/{m}/{k}"] = v
    return db


def perturb(T, rng, rot_deg=1.5, trans_m=0.02):
    Tp = T.copy()
    Tp[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * np.radians(rot_deg)).as_matrix() @ T[:3, :3]
    Tp[:3, 3] += rng.normal(size=3) * trans_m
    return Tp


def frame_inputs(model, T, db, rng, seed, img=None):
    img = render_lamp(model, T, seed) if img is None else img
    uv = CAM.project(T, np.asarray(db[f"models/{model.id}/bbox_extent_O"], float))
    x0, y0 = np.floor(uv.min(0) - 30).astype(int)
    x1, y1 = np.ceil(uv.max(0) + 30).astype(int)
    tens = chamfer.build_tensors(img, (x0, y0, x1, y1), penalty_px_per_bin=6 * np.pi / 60)
    tensors = ArrayTree({"roi_0/dt3_smooth": tens.dt3_smooth, "roi_0/segments": tens.segments})
    x0, y0, x1, y1 = tens.box
    rois = pd.DataFrame([{"roi_id": 0, "x0": x0, "y0": y0, "x1": x1, "y1": y1,
                          "blob_ids": json.dumps([0])}])
    rows = []
    for rank, m in enumerate([model.id] + [m for m in MODELS if m != model.id]):
        rows.append({"blob_id": 0, "model_id": m, "hyp_id": rank, "view_id": 0,
                     "cost": 0.10 + 0.01 * rank, "du_px": 0.0, "dv_px": 0.0,
                     **pose_to_row(perturb(T, rng)), "rank": rank, "chosen": rank == 0})
    return img, tensors, rois, pd.DataFrame(rows)


def render_lit_lamp(model, T_C_O, seed=0):
    """As :func:`render_lamp`, but the lit surface is the one the synthetic surveys light
    (lampflow.synth.build): the emitter polygon at the emissive depth — model_1's diffuser
    on the opening, model_4's reflector 40 mm up its louvred cavity, so that its own
    blades and frame walls hide part of it as in a survey frame."""
    import trimesh
    from lampflow.synth.build import _housing_parts
    mesh, _, _, z_e = _housing_parts(model)  # the body without suspension and emissive faces
    n = mesh.face_normals
    grey = np.clip((0.45 + 0.25 * np.clip(n[:, 2], 0, 1) + 0.2 * n[:, 0] + 0.1 * n[:, 1]) * 255, 0, 255)
    mesh.visual = trimesh.visual.ColorVisuals(
        mesh, face_colors=np.c_[grey, grey, grey, np.full(len(grey), 255)].astype(np.uint8))
    e = np.c_[np.asarray(model.emitter_corners)[:, :2], np.full(len(model.emitter_corners), z_e)]
    lit = trimesh.Trimesh(vertices=e, faces=[[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]], process=False)
    lit.visual = trimesh.visual.ColorVisuals(lit, face_colors=np.tile([255, 255, 255, 255], (4, 1)).astype(np.uint8))
    return render_under_ceiling([mesh, lit], T_C_O, seed)


def twin_inputs(model, T, db, rng, seed):
    """:func:`frame_inputs` on :func:`render_lit_lamp`'s frame, with the twins model_1 and
    model_4 given the same start (one perturbed PnP pose: their emitters are identical, so
    the candidates stage solves the same pose for both) and the wrong twin ranked first."""
    img = render_lit_lamp(model, T, seed)
    _, tensors, rois, sel = frame_inputs(model, T, db, rng, seed, img=img)
    T0 = perturb(T, rng)
    sel[list(pose_to_row(T0))] = list(pose_to_row(T0).values())
    sel["rank"] = sel["rank"].max() - sel["rank"]
    sel["chosen"] = sel["rank"] == 0
    return img, tensors, rois, sel


# (A third case, model_4 at 3.5 m / 35° tilt / yaw 70° started 2 cm off, did not converge
# back: D2CO's basin on DT3 is a few pixels wide — reported as a known gap.)
CASES = [("model_1", 20.0, 45.0, (0.3, -0.2, 3.0), 0), ("model_4", -35.0, 60.0, (-0.2, 0.1, 2.5), 1)]


@pytest.fixture(scope="module")
def db(catalogue):
    return templates_near(catalogue, [lamp_pose(y, a, t) for _, y, a, t, _ in CASES])


@pytest.mark.parametrize("model_id,yaw,tilt,t,seed", CASES)
def test_refinement_converges_back_and_identifies(catalogue, db, model_id, yaw, tilt, t, seed):
    T = lamp_pose(yaw, tilt, t)
    rng = np.random.default_rng(seed)
    img, tensors, rois, selection = frame_inputs(catalogue.models[model_id], T, db, rng, seed)
    # the FDCM choice is deliberately *wrong* half the time: refinement + score must fix it
    if seed % 2 == 1:
        selection["rank"] = selection["rank"].max() - selection["rank"]
        selection["chosen"] = selection["rank"] == 0
    out = refine_detections(img, CAM, selection, tensors, rois, db, catalogue, params=PARAMS)
    det = out["detections"]
    assert list(det.columns) == DETECTION_COLUMNS
    assert len(det) == 1
    d = det.iloc[0]
    scores, fit = json.loads(d["scores"]), json.loads(d["fit"])
    assert set(fit) == set(MODELS)  # both within the runner-up margin → both refined ...
    rejected = {m for m, v in fit.items() if v.get("rejected")}  # ... or rejected after one round
    assert model_id not in rejected and set(scores) == set(MODELS) - rejected
    assert d["model_id"] == model_id
    assert d["accepted"] == (d["score"] >= PARAMS["score_threshold"])
    assert d["reason"] == ("" if d["accepted"] else "score_below_threshold")
    assert all(scores[model_id] > v for m, v in scores.items() if m != model_id)
    T_ref = np.eye(4)
    T_ref[:3, :3] = Rotation.from_quat(d[["qx", "qy", "qz", "qw"]].to_numpy(float)).as_matrix()
    T_ref[:3, 3] = d[["tx", "ty", "tz"]].to_numpy(float)
    e_t = np.linalg.norm(T_ref[:3, 3] - T[:3, 3])
    # the emitter is a rectangle: the 180° turn about z is the same physical pose
    e_r = min(rotation_angle_deg(T_ref[:3, :3], T[:3, :3] @ S) for S in (np.eye(3), np.diag([-1.0, -1, 1])))
    # in the image — what DT3 constrains — the refined lamp lies on the true one: the
    # mean reprojection error of the whole mesh is well under the start's
    V = np.asarray(catalogue.models[model_id].mesh.vertices)
    V = V[V[:, 2] > -0.1]  # the luminaire body, not the suspension wires
    T0 = pose_from_row(selection[selection["model_id"] == model_id].iloc[0])
    err_px = np.linalg.norm(CAM.project(T_ref, V) - CAM.project(T, V), axis=1).mean()
    err0_px = np.linalg.norm(CAM.project(T0, V) - CAM.project(T, V), axis=1).mean()
    assert err_px < 2.0 and err_px < err0_px, (err_px, err0_px, e_t, e_r)
    assert e_t < 0.03, e_t
    # roll about the long axis of a 1.3 m × 0.2 m lamp is weakly observable at 3 m; the
    # suspension wires (drawn here, ≤ 1 px and often invisible in survey frames) are not
    # used (exclude_suspension), which costs this case ~0.3° of roll
    assert e_r < 3.0, e_r
    assert 0 < d["iterations"] <= PARAMS["max_iterations"] * len(MODELS)
    assert d["distance_m"] == pytest.approx(np.linalg.norm(t), abs=0.03)
    assert d["elevation_deg"] == pytest.approx(90 - np.degrees(np.arccos(abs(camera_dir_O(T)[2]))), abs=3.0)


def test_true_pose_scores_above_wrong_models_best_pose(catalogue, db):
    model_id, yaw, tilt, t, seed = CASES[1]
    T = lamp_pose(yaw, tilt, t)
    img = render_lamp(catalogue.models[model_id], T, seed)
    grad = ImageGradient.from_image(img)

    def score(m, pose):
        v = int(nearest_views(db.subtree(f"models/{m}"), pose)[0][0])
        pts, dirs = view_slice(db.subtree(f"models/{m}"), v)
        return score_pose(grad, CAM, pose, np.asarray(pts, float), np.asarray(dirs, float))

    s_true = score(model_id, T)
    # the wrong model's best pose: refined by the stage from the truth itself
    rng = np.random.default_rng(5)
    _, tensors, rois, selection = frame_inputs(catalogue.models[model_id], T, db, rng, seed)
    wrong = selection[selection["model_id"] != model_id].copy()
    wrong[["tx", "ty", "tz", "qx", "qy", "qz", "qw"]] = list(pose_to_row(T).values())
    wrong["rank"], wrong["chosen"] = 0, True
    det = refine_detections(img, CAM, wrong, tensors, rois, db, catalogue,
                            params={**PARAMS, "refine_missing_models": False})["detections"]
    assert det["model_id"].iloc[0] != model_id
    assert s_true > 0.6
    assert s_true > det["score"].iloc[0] + 0.05


def test_empty_selection_gives_empty_typed_table(catalogue, db):
    out = refine_detections(np.zeros((10, 10), np.uint8), CAM, pd.DataFrame(), ArrayTree(),
                            pd.DataFrame(), db, catalogue, params=PARAMS)["detections"]
    assert list(out.columns) == DETECTION_COLUMNS and len(out) == 0
    assert out["accepted"].dtype == bool


def test_model_missing_from_selection_is_refined_and_identified(catalogue, db):
    """FDCM had no hypothesis for the true model (candidates dropped it): refinement starts
    it from the other model's pose and still identifies the lamp."""
    model_id, yaw, tilt, t, seed = CASES[1]          # a model_4 lamp
    T = lamp_pose(yaw, tilt, t)
    rng = np.random.default_rng(7)
    img, tensors, rois, selection = frame_inputs(catalogue.models[model_id], T, db, rng, seed)
    only_other = selection[selection["model_id"] != model_id].assign(rank=0, chosen=True)
    det = refine_detections(img, CAM, only_other, tensors, rois, db, catalogue, params=PARAMS)["detections"]
    d = det.iloc[0]
    fit = json.loads(d["fit"])
    assert set(fit) == set(MODELS)
    assert d["model_id"] == model_id
    assert fit[model_id]["id"] > max(v["id"] for m, v in fit.items() if m != model_id)
    assert d["fdcm_model_id"] != model_id


def test_suspension_and_points_behind_the_emitter_are_not_used(catalogue, db):
    T = lamp_pose(*CASES[1][1:4])
    for m in MODELS:
        model = catalogue.models[m]
        z_min = body_z_min(catalogue, m)
        assert z_min == pytest.approx(-(model.meta["dimensions_m"][2] + 0.004))
        _, P_all, _ = TemplateViews(db, m)(T)
        _, P, _ = TemplateViews(db, m, z_min, model.emitter_corners)(T)
        assert (P_all[:, 2] < z_min).sum() > 100       # the wires are in the template ...
        assert (P[:, 2] >= z_min).all()                # ... and not used
        e = np.abs(np.asarray(model.emitter_corners))[:, :2].max(0)
        inner = (np.abs(P_all[:, 0]) < e[0] - 0.01) & (np.abs(P_all[:, 1]) < e[1] - 0.01) & (P_all[:, 2] < 1e-3)
        inner_kept = (np.abs(P[:, 0]) < e[0] - 0.01) & (np.abs(P[:, 1]) < e[1] - 0.01) & (P[:, 2] < 1e-3)
        if m == "model_4":
            assert inner.sum() > 1000                  # louvres through the opening ...
        assert inner_kept.sum() <= 0.02 * inner.sum()  # ... are hidden by the lit emitter
        # the emitter's rim (its outline) stays
        on_x = (np.abs(np.abs(P[:, 0]) - e[0]) < 0.002) & (np.abs(P[:, 1]) <= e[1] + 0.002)
        on_y = (np.abs(np.abs(P[:, 1]) - e[1]) < 0.002) & (np.abs(P[:, 0]) <= e[0] + 0.002)
        rim = (on_x | on_y) & (np.abs(P[:, 2]) < 1e-3)
        assert rim.sum() > 50


def test_point_source_fast_paths_give_the_same_points(catalogue, db):
    """The compiled behind-emitter test equals shapely's contains_xy, and the point source's
    presampled answer (what refine_pose asks for) is exactly the subsample of the full one."""
    from shapely import contains_xy
    rng = np.random.default_rng(11)
    n_hidden = 0
    for m in MODELS:
        tv = TemplateViews(db, m, body_z_min(catalogue, m), catalogue.models[m].emitter_corners)
        for _, y, a, t, _ in CASES:
            T = perturb(lamp_pose(y, a, t), rng, rot_deg=5.0, trans_m=0.2)
            P, _ = tv.view(tv.view_of(T))
            c = -T[:3, :3].T @ T[:3, 3]
            above = P[:, 2] < 1e-3
            s = c[2] / (c[2] - P[above, 2])
            ref = np.zeros(len(P), bool)
            ref[above] = contains_xy(tv.emitter, c[0] + s * (P[above, 0] - c[0]), c[1] + s * (P[above, 1] - c[1]))
            got = behind_emitter(P, T, tv.emitter)
            np.testing.assert_array_equal(got, ref)
            n_hidden += got.sum()
            v, P_all, D_all = tv(T)
            v2, P_sub, D_sub = tv(T, max_points=300)
            idx = subsample(len(P_all), 300)
            assert v == v2 and len(P_sub) == 300
            np.testing.assert_array_equal(P_sub, P_all[idx])
            np.testing.assert_array_equal(D_sub, D_all[idx])
            # the compiled one-pass path (visibility + subsample) against shapely's answer
            keep = np.flatnonzero(~ref)
            np.testing.assert_array_equal(P_all, P[keep])
            np.testing.assert_array_equal(P_sub, P[keep[subsample(len(keep), 300)]])
            # the compiled nearest view (no cached answer) is templatedb's, and visible() is
            # __call__'s answer without the gather
            tv._last_view = None
            assert tv.nearest_view(T) == v == int(nearest_views(db.subtree(f"models/{m}"), T)[0][0])
            v3, P3, D3, i3 = tv.visible(T)
            assert v3 == v
            np.testing.assert_array_equal(P3[i3], P_all)
            np.testing.assert_array_equal(D3[i3], D_all)
    assert n_hidden > 1000


def test_stopping_on_motion_keeps_the_pose_on_rendered_frames(catalogue, db):
    """The shipped ``stop_motion_px`` against scipy's tolerances alone, with the stage's
    point source (view re-selection every round) on the rendered frames, every model from
    perturbed starts: every fit ends converged, never later, at the same pose — measured
    worst 0.10 mm / 0.019°, most bit-identical; where the tolerances never fired the
    baseline was charged the whole budget (100) and the stop reports what it spent."""
    from lampflow.d2co import DistanceTensor, refine_pose
    assert PARAMS["stop_motion_px"] > 0
    its, d_t, d_r = {"cap": [], "stop": []}, [], []
    for model_id, yaw, tilt, t, seed in CASES:
        T = lamp_pose(yaw, tilt, t)
        rng = np.random.default_rng(seed)
        _, tensors, rois, _ = frame_inputs(catalogue.models[model_id], T, db, rng, seed)
        dt = DistanceTensor(tensors["roi_0/dt3_smooth"], x0=float(rois.x0[0]), y0=float(rois.y0[0]))
        for m in MODELS:
            src = TemplateViews(db, m, body_z_min(catalogue, m), catalogue.models[m].emitter_corners)
            for _ in range(3):
                T0 = perturb(T, rng)
                kw = dict(max_iterations=PARAMS["max_iterations"], reselect_every=PARAMS["reselect_every"],
                          max_points=PARAMS["max_points"])
                a = refine_pose(dt, CAM, T0, src, **kw)
                b = refine_pose(dt, CAM, T0, src, stop_motion_px=PARAMS["stop_motion_px"], **kw)
                assert b.converged and b.iterations <= a.iterations
                its["cap"].append(a.iterations)
                its["stop"].append(b.iterations)
                d_t.append(np.linalg.norm(a.T_C_O[:3, 3] - b.T_C_O[:3, 3]))
                d_r.append(rotation_angle_deg(a.T_C_O[:3, :3], b.T_C_O[:3, :3]))
    assert sum(its["stop"]) < sum(its["cap"]), its
    assert max(d_t) < 3e-4 and max(d_r) < 0.05, (d_t, d_r)
    assert np.median(d_t) < 1e-5, d_t


def test_early_rejection_drops_only_models_that_would_lose(catalogue, db):
    """``early_reject_ratio``: a model whose cost per point after the first round is over
    that ratio × the blob's best is not refined further. On the rendered frames (both
    cases, FDCM's order right and reversed, and the true model missing from the selection)
    no rejected model is the one identified without rejection, and the identified model
    and its pose are the same with and without it."""
    assert PARAMS["early_reject_ratio"] > 0
    n_rejected = 0
    for model_id, yaw, tilt, t, seed in CASES:
        T = lamp_pose(yaw, tilt, t)
        for variant, s in (("right", 0), ("reversed", 0), ("missing", 0), ("right", 20), ("reversed", 20)):
            rng = np.random.default_rng(seed + s)
            img, tensors, rois, sel = frame_inputs(catalogue.models[model_id], T, db, rng, seed)
            if variant == "reversed":
                sel["rank"] = sel["rank"].max() - sel["rank"]
            elif variant == "missing":
                sel = sel[sel["model_id"] != model_id].assign(rank=0, chosen=True)
            run = lambda ratio: refine_detections(img, CAM, sel, tensors, rois, db, catalogue,
                                                  params=dict(PARAMS, early_reject_ratio=ratio))["detections"].iloc[0]
            full, early = run(0.0), run(PARAMS["early_reject_ratio"])
            rejected = {m for m, v in json.loads(early["fit"]).items() if v.get("rejected")}
            n_rejected += len(rejected)
            assert full["model_id"] not in rejected
            assert early["model_id"] == full["model_id"] == model_id
            np.testing.assert_allclose(pose_from_row(early), pose_from_row(full), atol=1e-9)
    assert n_rejected >= 1  # the test exercises the rejection


def test_blob_groups_follow_the_pandas_order():
    """``_blob_groups`` (plain arrays) iterates exactly what the stable (rank, model_id) sort
    and groupby over ``blob_id`` did."""
    from lampflow.stages.refinement import _blob_groups
    rng = np.random.default_rng(2)
    n = 40
    sel = pd.DataFrame({"blob_id": rng.integers(0, 6, n), "model_id": rng.choice(["model_1", "model_2", "model_4"], n),
                        "rank": rng.integers(0, 3, n), "cost": rng.random(n),
                        **{c: rng.normal(size=n) for c in ("tx", "ty", "tz")},
                        **dict(zip(("qx", "qy", "qz", "qw"), Rotation.random(n, random_state=3).as_quat().T))})
    ref = sel.sort_values(["rank", "model_id"], kind="stable")
    got = _blob_groups(sel)
    assert [b for b, _ in got] == sorted(sel.blob_id.unique())
    for (b, group), (b2, g2) in zip(got, ref.groupby("blob_id", sort=True)):
        assert b == b2
        assert [m for m, _, _ in group] == list(g2.model_id)
        assert [c for _, c, _ in group] == list(g2.cost)
        for (_, _, T), r in zip(group, g2.itertuples(index=False)):
            np.testing.assert_array_equal(T, pose_from_row(r._asdict()))


def test_polish_sharpens_the_pose_and_never_lowers_the_score(catalogue, db):
    """The sub-pixel polish on the ROI's segments (``polish: winner``) against none, same
    starts. model_4 case: measured 0.67–0.83 cm → 0.05 cm. model_1 case: this render's
    emitter is flat white without glare, so its saturation shoulder lies inside the
    outline and the polish would pull the lamp too small (7.7 cm, φ 0.79 against 0.89):
    the φ guard (``polish_max_phi_loss`` 0) keeps the D²CO pose."""
    for (model_id, yaw, tilt, t, seed), n in ((CASES[1], 3), (CASES[0], 2)):
        T = lamp_pose(yaw, tilt, t)
        errs = {"none": [], "winner": []}
        for s in range(n):
            rng = np.random.default_rng(seed + 10 * s)
            img, tensors, rois, selection = frame_inputs(catalogue.models[model_id], T, db, rng, seed)
            got = {}
            for pol in ("none", "winner"):
                d = refine_detections(img, CAM, selection, tensors, rois, db, catalogue,
                                      params=dict(PARAMS, polish=pol))["detections"].iloc[0]
                assert d["model_id"] == model_id
                got[pol] = d
                errs[pol].append(np.linalg.norm(pose_from_row(d)[:3, 3] - T[:3, 3]))
            assert got["winner"]["score"] >= got["none"]["score"] - 1e-12
            assert json.loads(got["winner"]["scores"])[model_id] == pytest.approx(got["winner"]["score"], abs=1e-6)
        if model_id == "model_4":
            assert np.median(errs["winner"]) < 0.5 * np.median(errs["none"]), errs
            assert np.median(errs["winner"]) < 0.003, errs
        else:
            assert np.all(np.array(errs["winner"]) <= np.array(errs["none"]) + 0.005), errs


def test_level_mounting_prior_pulls_a_wrong_roll_back_to_level(catalogue, db):
    """With the frame's pose (``frame_poses`` row = ``T_W_D``, ``extrinsic`` = ``T_D_C``)
    D²CO and the polish get the level-mounting prior (``tilt_sigma_deg``): the rendered
    model_1 — 1.27 m long, hung level — started rolled 3° / 5° about its long axis (3.5° /
    5.5° from level). Measured: without the prior it ends 2.7° from level, with σ 0.5°
    (shipped) 1.2° (σ 0.25°: 0.86°, 0.1°: 0.28°), 3.4 cm from the true position. Without
    a pose there is no prior: the detections are exactly those of ``tilt_sigma_deg`` 0."""
    from lampflow.d2co import world_tilt_deg
    model_id, yaw, tilt, t, seed = CASES[0]
    T = lamp_pose(yaw, tilt, t)
    sigma = float(PARAMS["tilt_sigma_deg"])
    assert sigma > 0
    # a world in which this lamp hangs level (O's +z = world down) and the camera looks up at it
    R_W_O = Rotation.from_euler("z", 30, degrees=True).as_matrix() @ np.diag([1.0, -1, -1])
    T_W_C = make_pose(Rotation.from_matrix(R_W_O @ T[:3, :3].T), (2.0, 1.0, 1.5))
    T_D_C = make_pose(Rotation.from_euler("xyz", [2.0, -91.0, 1.0], degrees=True), (0.05, 0.0, -0.1))
    poses = pd.DataFrame([{"t": 0.0, **pose_to_row(T_W_C @ invert(T_D_C))}])
    R_W_C = T_W_C[:3, :3]
    assert world_tilt_deg(T, R_W_C) < 1e-6
    for roll in (3.0, 5.0):
        rng = np.random.default_rng(seed)
        img, tensors, rois, selection = frame_inputs(catalogue.models[model_id], T, db, rng, seed)
        for i in range(len(selection)):
            T0 = pose_from_row(selection.iloc[i])
            T0[:3, :3] = T0[:3, :3] @ Rotation.from_euler("x", roll, degrees=True).as_matrix()
            for k, v in pose_to_row(T0).items():
                selection.loc[i, k] = v
        start = world_tilt_deg(pose_from_row(selection.iloc[0]), R_W_C)
        run = lambda **kw: refine_detections(img, CAM, selection, tensors, rois, db, catalogue, **kw)["detections"]  # noqa: E731
        free = run(params=dict(PARAMS, tilt_sigma_deg=0.0, polish_tilt_sigma_deg=0.0))
        nopose = run(params=PARAMS)
        pd.testing.assert_frame_equal(nopose, free)  # no pose, no prior
        level = run(params=PARAMS, frame_poses=poses, extrinsic=T_D_C)
        assert free.iloc[0]["model_id"] == level.iloc[0]["model_id"] == model_id
        t_free = world_tilt_deg(pose_from_row(free.iloc[0]), R_W_C)
        t_level = world_tilt_deg(pose_from_row(level.iloc[0]), R_W_C)
        e_t = np.linalg.norm(pose_from_row(level.iloc[0])[:3, 3] - T[:3, 3])
        assert t_level < 0.6 * t_free and t_level < 1.5 and t_level < 0.5 * start, (roll, start, t_free, t_level)
        assert e_t < 0.04, e_t


def test_emitter_overlap_sees_a_shorter_model_fitted_inside_the_lamp(catalogue, db):
    """``emitter_overlap`` (the ``emitter_iou_power`` identification term): on the rendered
    model_1 (emitter white, saturated) its own emitter at the true pose covers the lit
    region; model_2 (model_1's cross-section, half its length) where the missing-model
    start puts it — same image centre, 0.69× the distance — covers only part of it;
    model_4 has model_1's emitter exactly, so the term cannot tell those two apart. A
    frame with nothing saturated gives no term ({})."""
    from lampflow.stages.refinement import emitter_overlap
    model_id, yaw, tilt, t, seed = CASES[0]
    T = lamp_pose(yaw, tilt, t)
    img = render_lamp(catalogue.models[model_id], T, seed)
    T2 = T.copy()
    T2[:3, 3] *= np.sqrt((0.58 * 0.16) / (1.23 * 0.16))
    T_ref = perturb(T, np.random.default_rng(3))
    iou = emitter_overlap(img, CAM, {"model_1": T, "model_2": T2, "model_4": T}, catalogue, T_ref,
                          "model_1", 230.0)
    assert iou["model_1"] > 0.85, iou
    assert iou["model_2"] < 0.8 * iou["model_1"], iou
    assert iou["model_4"] == pytest.approx(iou["model_1"]), iou
    assert emitter_overlap(np.full_like(img, 120), CAM, {"model_1": T}, catalogue, T_ref, "model_1", 230.0) == {}


# model_1 / model_4 (identical emitters) rendered in one pose, 6 m, 38° above the emitter
# plane, seen 40° off the lamp's long axis: both twins start from the same pose. Here the
# old term (emitter_region: polygon) identified the model_4 lamp as model_1
# (/tmp/s6b/twin_probe.py: id 0.0654 vs 0.0649)
TWIN_POSE = (40.0, 52.0, (-0.2, 0.1, 6.0))


@pytest.fixture(scope="module")
def twin_db(catalogue):
    return templates_near(catalogue, [lamp_pose(*TWIN_POSE)])


@pytest.mark.parametrize("model_id", MODELS)
def test_twins_rendered_in_the_same_pose_are_told_apart_by_their_lit_region(catalogue, twin_db, model_id):
    """model_4 differs from model_1 only in frame/housing and louvres. Its lit reflector sits
    40 mm up the cavity behind 15 transverse blades: seen at 38° it shows as a row of lit
    cells, model_1's diffuser as one whole rectangle. The emitter term (``emitter_region:
    visible``) predicts, through each model's own mesh, the share of its opening through
    which the lit surface shows and compares it with the saturated share, so the twin whose
    prediction matches the frame must win — from the same start, with the wrong twin ranked
    first by FDCM. (With ``emitter_region: polygon``, the old term, both twins get the same
    polygon: their e are within 11 % of each other and the model_4 lamp goes to model_1.)"""
    T = lamp_pose(*TWIN_POSE)
    img, tensors, rois, sel = twin_inputs(catalogue.models[model_id], T, twin_db, np.random.default_rng(1), 1)
    assert sel.loc[sel["chosen"], "model_id"].iloc[0] != model_id
    params = {**PARAMS, "emitter_region": "visible"}    # the term under test (the shipped default since s7a)
    d = refine_detections(img, CAM, sel, tensors, rois, twin_db, catalogue, params=params)["detections"].iloc[0]
    fit = json.loads(d["fit"])
    other = next(m for m in MODELS if m != model_id)
    assert d["model_id"] == model_id, fit
    # the lit-region evidence itself (old term: the twins' e within 11 % of each other here)
    assert fit[model_id]["e"] > max(1.5 * fit[other]["e"], fit[other]["e"] + 0.1), fit
    # the louvres really are in the frame: model_4's saturated blob is cut into cells
    lit = (img >= 230).astype(np.uint8)
    n_parts = cv2.connectedComponents(lit, connectivity=8)[0] - 1
    assert (n_parts >= 8) == (model_id == "model_4"), n_parts


# (model, yaw, tilt, distance): lamp_pose's yaw 0 views the lamp across its long axis, yaw 90
# along it; elevation above the emitter plane = 90° − tilt. model_4's cut-off is ≈ 14°
# across (the 44 mm cavity walls over the 160 mm opening) and ≈ 28° along (the blades at
# a 77 mm pitch): 20° across still shows a fifth of its reflector, 20° along none of it
LIT_SHARE_VIEWS = [("model_4", 0.0, 40.0, 3.0), ("model_4", 0.0, 62.0, 3.0), ("model_4", 0.0, 70.0, 3.0),
                   ("model_4", 90.0, 55.0, 2.5), ("model_4", 90.0, 70.0, 2.5), ("model_4", 45.0, 50.0, 3.0),
                   ("model_1", 0.0, 70.0, 3.0), ("model_1", 90.0, 75.0, 2.5)]


def test_predicted_lit_share_matches_the_rendered_lit_surface(catalogue):
    """``visible_lit_mask``'s lit share (from the catalogue mesh, at the true pose) is the
    share of the projected opening through which the synthetic surveys' render
    (:func:`render_lit_lamp`: the lit surface of lampflow.synth.build, model_4's reflector
    behind its own blades and walls) shows lit (≥ 230), within 0.06, across and along the
    lamp, above and below model_4's cut-off. Issue 7's 20,000-frame demo route showed
    model_4's opening fully lit at 10–45° (its frames were rendered with the emitter flush
    on the opening, before the synth recessed it): a flush model (share ≈ 0.95 at every
    view) fails here on each model_4 view but the first."""
    from lampflow.stages.refinement import lit_region, visible_lit_mask
    got = {}
    for model_id, yaw, tilt, dist in LIT_SHARE_VIEWS:
        T = lamp_pose(yaw, tilt, (0.0, 0.0, dist))
        img = render_lit_lamp(catalogue.models[model_id], T)
        opening, share, (x0, y0) = visible_lit_mask(CAM, T, lit_region(catalogue, model_id), img.shape)
        sub = img[y0:y0 + opening.shape[0], x0:x0 + opening.shape[1]]
        rendered = float(((sub >= 230) & opening).sum()) / float(opening.sum())
        got[(model_id, yaw, tilt)] = (round(share, 3), round(rendered, 3))
        assert abs(share - rendered) <= 0.06, got
    # the views span model_4's range: none of its reflector below the cut-off along the
    # lamp, a fifth at 20° across, two thirds at 50°; model_1's diffuser nearly whole
    assert got[("model_4", 90.0, 70.0)][1] < 0.02 and 0.1 < got[("model_4", 0.0, 70.0)][1] < 0.3, got
    assert got[("model_4", 0.0, 40.0)][1] > 0.55 and min(got[("model_1", 0.0, 70.0)]) > 0.8, got


# ------------------------------------------------------------------ a lamp cut by the image border
# model_1 running out of the bottom of the image, 49 % of its emitter in view, 3.7 m away at
# 30° (lab s303 frames 81-92: model_1 lamps 49-60 % in view at 25-29°, called model_2)
BORDER_T = lamp_pose(80.0, 30.0, (0.3, 1.38, 3.4))
BORDER_MODELS = ("model_1", "model_2")


@pytest.fixture(scope="module")
def border_db(catalogue):
    return templates_near(catalogue, [BORDER_T], models=BORDER_MODELS)


def border_inputs(catalogue, db, seed):
    """A rendered model_1 lamp cut by the image border, its frame pose (the lamp hangs level:
    R_W_O = diag(1, −1, −1), T_W_D = R_W_C with the identity extrinsic) and the selection the
    candidates stage hands over for such a blob: model_2 chosen, at the horizontal-emitter fit of
    the cut polygon (``solve_horizontal_emitter_pose`` with the border corners cut, as the stage
    solves it), model_1 from a perturbed true pose."""
    from shapely.geometry import Polygon, box
    from lampflow.polyfit import fit_polygon
    from lampflow.stages.candidates import border_cut_corners, order_like_emitter, solve_horizontal_emitter_pose
    T = BORDER_T
    img, tensors, rois, _ = frame_inputs(catalogue.models["model_1"], T, db, np.random.default_rng(seed), seed)
    uv = CAM.project(T, catalogue.models["model_1"].emitter_corners)
    vis = Polygon(uv).intersection(box(-0.5, -0.5, CAM.width - 0.5, CAM.height - 0.5))
    assert 0.45 < vis.area / Polygon(uv).area < 0.55
    poly = order_like_emitter(fit_polygon(np.asarray(vis.exterior.coords)[:-1], 4))
    cut = border_cut_corners(poly, CAM.width, CAM.height, 1.5)
    assert cut.sum() == 2
    R_W_C = np.diag([1.0, -1.0, -1.0]) @ T[:3, :3].T
    T_W_D = np.eye(4)
    T_W_D[:3, :3] = R_W_C
    fits = [solve_horizontal_emitter_pose(catalogue.models["model_2"].emitter_corners, np.roll(poly, -s, axis=0),
                                          CAM, R_W_C, cut=np.roll(cut, -s)) for s in range(4)]
    # the shift of the lamp's own orientation (the other is the same emitter turned 180°, whose
    # template views this test does not build)
    T2 = min([g for g in fits if g is not None and rotation_angle_deg(g[0][:3, :3], T[:3, :3]) < 90],
             key=lambda g: g[1])[0]
    T1 = perturb(T, np.random.default_rng(seed + 1))
    sel = pd.DataFrame([{"blob_id": 0, "model_id": m, "hyp_id": rank, "view_id": 0, "cost": 0.10 + 0.01 * rank,
                         "du_px": 0.0, "dv_px": 0.0, **pose_to_row(Tm), "rank": rank, "chosen": rank == 0}
                        for rank, (m, Tm) in enumerate((("model_2", T2), ("model_1", T1)))])
    return img, tensors, rois, sel, T_W_D


@pytest.mark.parametrize("variant", ["model_1_hypothesis", "model_1_missing"])
def test_lamp_cut_by_the_border_keeps_its_model(catalogue, border_db, variant):
    """A model_1 lamp half out of the image, with model_2 fitted inside its visible part chosen by
    FDCM: refinement identifies model_1 within 6 % / 4° of its pose, whether the candidates kept
    a model_1 hypothesis or not (then it starts from ``missing_model_start``). With the old rules
    (``border_cut_px`` −1, ``identify_in_image`` off) it is model_2: model_1 is early-rejected on
    the 30 px cost of its off-image points, or started at 1.46× model_2's depth."""
    img, tensors, rois, sel, T_W_D = border_inputs(catalogue, border_db, 3)
    if variant == "model_1_missing":
        sel = sel[sel["model_id"] == "model_2"]
    T = BORDER_T

    def run(**over):
        return refine_detections(img, CAM, sel, tensors, rois, border_db, catalogue, T_W_D,
                                 params={**PARAMS, **over})["detections"].iloc[0]

    assert PARAMS["border_cut_px"] >= 0 and PARAMS["identify_in_image"]
    d = run()
    assert d["model_id"] == "model_1", d["fit"]
    Td = pose_from_row(d)
    e_t = np.linalg.norm(Td[:3, 3] - T[:3, 3])
    e_r = min(rotation_angle_deg(Td[:3, :3], T[:3, :3] @ S) for S in (np.eye(3), np.diag([-1.0, -1.0, 1.0])))
    assert e_t < 0.06 * np.linalg.norm(T[:3, 3]) and e_r < 4.0, (e_t, e_r)
    # the old rules include the old emitter term (emitter_region visible, the default since s7a,
    # alone gives model_1 here)
    assert run(border_cut_px=-1.0, identify_in_image=False, emitter_region="polygon")["model_id"] == "model_2"


def test_missing_model_start_keeps_the_end_in_view(catalogue):
    """``missing_model_start``: on a blob the border cuts across one end, the new model's interior
    end projects where the chosen model's does (its corners to < 0.01 px) and the new model runs on
    out of view; whole in view, cut at a corner only, with the rule off, or with too little of the
    new emitter in view, the translation is scaled by √(area ratio) as before."""
    from lampflow.stages.candidates import inside_fraction
    from lampflow.stages.refinement import border_cut_end, emitter_area, emitter_off_image_px, missing_model_start
    e1 = np.asarray(catalogue.models["model_1"].emitter_corners, float)
    e2 = np.asarray(catalogue.models["model_2"].emitter_corners, float)
    T2 = lamp_pose(80.0, 30.0, (0.3, 1.2, 3.4))         # model_2, its −x end 8–15 px out of the bottom
    off2 = emitter_off_image_px(T2, e2, CAM)
    assert np.all(off2[e2[:, 0] < 0] > 5) and np.all(off2[e2[:, 0] > 0] < -100)
    assert border_cut_end(T2, e2, CAM, 5.0) == -1
    T1 = missing_model_start(T2, "model_2", "model_1", catalogue, CAM, 5.0)
    by_y = lambda c: c[np.argsort(c[:, 1])]
    np.testing.assert_allclose(CAM.project(T1, by_y(e1[e1[:, 0] > 0])), CAM.project(T2, by_y(e2[e2[:, 0] > 0])),
                               atol=0.01)
    assert np.all(emitter_off_image_px(T1, e1, CAM)[e1[:, 0] < 0] > 100)        # runs on out of view
    share = inside_fraction(T1, e1, CAM)
    assert 0.3 < share < 0.6
    k = np.sqrt(emitter_area(catalogue, "model_1") / emitter_area(catalogue, "model_2"))
    T_in = lamp_pose(80.0, 30.0, (0.3, 0.9, 3.4))        # whole in view, 50 px from the border
    T_corner = lamp_pose(80.0, 30.0, (0.3, 1.15, 3.4))  # one corner out only: turned 15° about its normal
    T_corner[:3, :3] = T_corner[:3, :3] @ Rotation.from_euler("z", -15.0, degrees=True).as_matrix()
    off_c = emitter_off_image_px(T_corner, e2, CAM)
    assert np.sum(off_c > -5) == 1 and border_cut_end(T_corner, e2, CAM, 5.0) == 0
    for T0, bp, lo in ((T_in, 5.0, 0.3), (T_corner, 5.0, 0.3), (T2, -1.0, 0.3), (T2, 5.0, share + 0.01)):
        np.testing.assert_allclose(missing_model_start(T0, "model_2", "model_1", catalogue, CAM, bp, lo)[:3, 3],
                                   k * T0[:3, 3], rtol=1e-12)


# ------------------------------------------------------------------ the emitter term's cost (issue 10, s7g)
def test_lit_region_ray_cast_is_the_mesh_ray_casters():
    """``LitRegion`` finds the emissive depth with trimesh's ray caster but answers its broad
    phase with ``_BoxTree`` (one numpy test of all rays' boxes instead of an rtree query per
    ray, 2.6× faster build). Its candidate sets must be exactly the mesh rtree's, and the depth
    and the lit polygon exactly those of ``mesh.ray.intersects_location``, for every catalogue
    model (model_4's reflector 40 mm up, the flush diffusers at 0)."""
    from shapely import contains_xy
    from shapely.geometry import Polygon as P
    from trimesh.ray.ray_triangle import ray_bounds
    from lampflow.stages.refinement import LitRegion, _BoxTree
    cat = load_catalogue(os.path.join(ROOT, "catalogue", "lamps.yaml"))
    cat = cat[0] if isinstance(cat, tuple) else cat
    for model_id, model in cat.models.items():
        lit = LitRegion(model)
        c = np.asarray(model.emitter_corners, float)
        poly = P(c[:, :2]).buffer(-0.002)
        x0, y0, x1, y1 = poly.bounds
        X, Y = (a.ravel() for a in np.meshgrid(np.linspace(x0, x1, 41), np.linspace(y0, y1, 41)))
        k = contains_xy(poly, X, Y)
        o = np.c_[X[k], Y[k], np.full(int(k.sum()), model.mesh.bounds[1, 2] + 1.0)]
        d = np.tile([0.0, 0.0, -1.0], (len(o), 1))
        hit = model.mesh.ray.intersects_location(o, d, multiple_hits=False)[0]
        assert lit.z_e == float(np.median(hit[:, 2])), model_id
        assert np.array_equal(lit.poly_O[:, 2], np.full(len(lit.poly_O), lit.z_e)), model_id
        tree, tris = model.mesh.triangles_tree, np.asarray(model.mesh.triangles, float)
        boxes = ray_bounds(o, d, tree.bounds)
        ours = _BoxTree(tris, boxes)
        for b in boxes[:: 37]:
            assert sorted(ours.intersection(b).tolist()) == sorted(tree.intersection(b)), model_id
        # a box it was not built for is answered too (tested when asked)
        b = boxes[0] + np.r_[0.01, 0.01, 0.0, 0.01, 0.01, 0.0]
        assert sorted(ours.intersection(b).tolist()) == sorted(tree.intersection(b)), model_id
    assert {m: LitRegion(cat.models[m]).z_e for m in ("model_1", "model_4")} == pytest.approx(
        {"model_1": 0.0, "model_4": -0.04}, abs=1e-9)


def _full_frame_emitter_term(img, catalogue, poses, T_ref, ref_model, level=230.0, share_tol=0.1):
    """emitter_overlap's definition computed over the whole frame (full-size masks, frame-wide
    components), without its crops and shared projections: polygon IoU (in-image union) and,
    with the lit share, ρ × IoU."""
    from shapely.geometry import Polygon as P, box as sbox
    from lampflow.stages.refinement import _densify, lit_region, visible_lit_mask
    H, W = img.shape[:2]

    def fill(uv):
        mk = np.zeros((H, W), np.uint8)
        cv2.fillPoly(mk, [np.round(uv * 16).astype(np.int32)], 1, cv2.LINE_8, 4)
        return mk.astype(bool)

    proj = {m: CAM.project(T, _densify(np.asarray(catalogue.models[m].emitter_corners, float)))
            for m, T in {**poses, "_ref": T_ref}.items() if m != "_ref"}
    proj["_ref"] = CAM.project(T_ref, _densify(np.asarray(catalogue.models[ref_model].emitter_corners, float)))
    _, lab = cv2.connectedComponents((img >= level).astype(np.uint8), connectivity=8)
    touch = np.unique(lab[fill(proj["_ref"]) & (lab > 0)])
    blob = np.isin(lab, touch[touch > 0])
    raw, vis = {}, {}
    for m, T in poses.items():
        inter = float((fill(proj[m]) & blob).sum())
        area = P(proj[m]).buffer(0).intersection(sbox(-0.5, -0.5, W - 0.5, H - 0.5)).area
        raw[m] = inter / max(area + float(blob.sum()) - inter, 1.0)
        po, frac, (u0, v0) = visible_lit_mask(CAM, T, lit_region(catalogue, m), img.shape)
        obs = float((po & blob[v0:v0 + po.shape[0], u0:u0 + po.shape[1]]).sum()) / float(po.sum())
        vis[m] = min(1.0, (min(frac, obs) + share_tol) / max(frac, obs)) * raw[m]
    return raw, vis


@pytest.mark.parametrize("case", ["whole", "cut_by_border"])
def test_emitter_term_equals_its_full_frame_definition(catalogue, case):
    """``emitter_overlap`` fills each model's polygon over its own bounding box only, reuses
    the lit mask's projection of the opening and asks shapely once for all models' in-image
    areas (s7g: the term's cost). On a rendered model_1 lamp — whole, and running out of the
    image (``BORDER_T``, 49 % in view, where the crop meets the frame edge) — both the polygon
    IoU and the lit-share term must equal the same quantities computed over the whole frame,
    for the true model, a shorter model_2 and the louvred twin model_4."""
    from lampflow.stages.refinement import emitter_overlap
    if case == "whole":
        model_id, yaw, tilt, t, seed = CASES[0]
        T = lamp_pose(yaw, tilt, t)
    else:
        T, seed = BORDER_T, 2
    img = render_lamp(catalogue.models["model_1"], T, seed)
    T2 = T.copy()
    T2[:3, 3] *= np.sqrt((0.58 * 0.16) / (1.23 * 0.16))
    poses = {"model_1": T, "model_2": T2, "model_4": perturb(T, np.random.default_rng(5), 0.5, 0.005)}
    T_ref = perturb(T, np.random.default_rng(3))
    raw, vis = _full_frame_emitter_term(img, catalogue, poses, T_ref, "model_1")
    got_raw = emitter_overlap(img, CAM, poses, catalogue, T_ref, "model_1", 230.0, in_image=True)
    got_vis = emitter_overlap(img, CAM, poses, catalogue, T_ref, "model_1", 230.0, in_image=True,
                              visible=True, share_tol=0.1)
    assert list(got_raw) == list(poses) and list(got_vis) == list(poses)
    assert got_raw == pytest.approx(raw, rel=1e-12, abs=1e-12), (got_raw, raw)
    assert got_vis == pytest.approx(vis, rel=1e-12, abs=1e-12), (got_vis, vis)
    assert raw["model_1"] > 0.8 and raw["model_2"] < 0.8 * raw["model_1"], raw
    if case == "cut_by_border":  # the polygon really runs out of the frame
        uv = CAM.project(T, np.asarray(catalogue.models["model_1"].emitter_corners, float))
        assert uv[:, 1].max() > CAM.height, uv


# A far, grazing model_1 lamp (12 m, 12° above its emitter plane, seen end-on) with the lab's
# camera (f 520 px, 640×480): its saturated emitter is an 8 × 11 px patch, widened by the camera's
# glare. The selection is what the candidates stage hands over there: model_4 / model_1 at the PnP
# of the blob (0.83× the distance: the glare-widened outline looks nearer) and model_2 at its own
# PnP on those corners (grown 1.5 px), 14° from level. Refined, model_2 (0.80× the distance, 5.7°
# from level) beats model_1 (0.83×, 2.4°) on its emitter IoU, as in the lab's 600-frame survey.
FAR_CAM = Camera(K=np.array([[520.0, 0, 320], [0, 520.0, 240], [0, 0, 1]]), width=640, height=480)
FAR_T = lamp_pose(90.0, 79.0, (0.1, 0.2, 12.0))
FAR_MODELS = ("model_1", "model_2", "model_4")


@pytest.fixture(scope="module")
def far_db(catalogue):
    return templates_near(catalogue, [FAR_T], models=FAR_MODELS)


def far_inputs(catalogue, db, seed=5):
    """:func:`render_lamp` with FAR_CAM, a grey dome around the scene (the ceiling reaches the
    horizon at 12°) and the synthetic camera's glare (``lampflow.synth.effects``: the emitter 10×
    over saturation, bloom, sensor blur and noise); tensors, ROI, the selection above and a frame
    pose in which the lamp hangs level."""
    import cv2
    from lampflow.synth.effects import bloom, sensor
    T = FAR_T
    img = render_lamp(catalogue.models["model_1"], T, seed, camera=FAR_CAM, dome=True)
    rad = img.astype(np.float32) / 255.0 * 0.85
    rad[img >= 254] = 10.0
    rng = np.random.default_rng(seed)
    img = sensor(bloom(rad), rng)
    uv = FAR_CAM.project(T, np.asarray(db["models/model_1/bbox_extent_O"], float))
    x0, y0 = np.floor(uv.min(0) - 30).astype(int)
    x1, y1 = np.ceil(uv.max(0) + 30).astype(int)
    tens = chamfer.build_tensors(img, (x0, y0, x1, y1), penalty_px_per_bin=6 * np.pi / 60)
    tensors = ArrayTree({"roi_0/dt3_smooth": tens.dt3_smooth, "roi_0/segments": tens.segments})
    x0, y0, x1, y1 = tens.box
    rois = pd.DataFrame([{"roi_id": 0, "x0": x0, "y0": y0, "x1": x1, "y1": y1, "blob_ids": json.dumps([0])}])
    T1 = perturb(T, rng, 1.0, 0.02)
    T1[:3, 3] *= 0.83
    c = FAR_CAM.project(T, catalogue.models["model_1"].emitter_corners)
    c = c + 1.5 * (c - c.mean(0)) / np.linalg.norm(c - c.mean(0), axis=1, keepdims=True)
    ok, rv, tv = cv2.solvePnP(np.asarray(catalogue.models["model_2"].emitter_corners, float), c.reshape(-1, 1, 2),
                              FAR_CAM.K, FAR_CAM.dist, flags=cv2.SOLVEPNP_IPPE)
    assert ok
    T2 = make_pose(Rotation.from_rotvec(rv.ravel()), tv.ravel())
    sel = pd.DataFrame([{"blob_id": 0, "model_id": m, "hyp_id": r, "view_id": 0, "cost": 0.10 + 0.01 * r,
                         "du_px": 0.0, "dv_px": 0.0, **pose_to_row(Tm), "rank": r, "chosen": r == 0}
                        for r, (m, Tm) in enumerate((("model_4", T1), ("model_1", T1), ("model_2", T2)))])
    T_W_D = np.eye(4)
    T_W_D[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ T[:3, :3].T
    return img, tensors, rois, sel, T_W_D


def test_far_grazing_lamp_is_not_taken_for_a_shorter_tilted_model(catalogue, far_db):
    """``identify_level_sigma_deg``: the far, grazing model_1 lamp above is identified as model_1,
    its pose within 20 % of the distance and nearer the truth than model_2's. Without the rule (0)
    it is model_2, which traces the thin outline only 5.7° from level: refined level, model_2 no
    longer fits (its level identification score below half of model_1's)."""
    from lampflow.d2co import world_tilt_deg
    from lampflow.transforms import pose_from_tq
    img, tensors, rois, sel, T_W_D = far_inputs(catalogue, far_db)
    R_W_C = T_W_D[:3, :3]
    assert world_tilt_deg(FAR_T, R_W_C) < 1e-6 and world_tilt_deg(pose_from_row(sel.iloc[2]), R_W_C) > 3.0

    def run(**over):
        return refine_detections(img, FAR_CAM, sel, tensors, rois, far_db, catalogue, T_W_D,
                                 params={**PARAMS, **over})["detections"].iloc[0]

    assert PARAMS["identify_level_sigma_deg"] > 0
    old = run(identify_level_sigma_deg=0.0)
    assert old["model_id"] == "model_2", old["fit"]
    fit = json.loads(old["fit"])
    assert world_tilt_deg(pose_from_tq(fit["model_2"]["pose"]), R_W_C) > world_tilt_deg(
        pose_from_tq(fit["model_1"]["pose"]), R_W_C) + PARAMS["identify_level_tilt_margin_deg"]
    d = run()
    assert d["model_id"] == "model_1", d["fit"]
    fit = json.loads(d["fit"])
    assert fit["model_2"]["lv"] < 0.5 * fit["model_1"]["lv"], fit
    # D²CO fits this lamp's glare-widened outline 17 % short (the lab's far sightings: 15-20 %)
    e_t = np.linalg.norm(pose_from_row(d)[:3, 3] - FAR_T[:3, 3])
    e_old = np.linalg.norm(pose_from_row(old)[:3, 3] - FAR_T[:3, 3])
    assert e_t < 0.2 * np.linalg.norm(FAR_T[:3, 3]) and e_t < e_old, (e_t, e_old)


def test_round_points_are_the_point_sources_points(catalogue, db):
    """TemplateViews.round_points (refine_pose's compiled round) gives the points and
    directions of ``tv(T, max_points)`` and their step points P + 0.01·D bit for bit."""
    rng = np.random.default_rng(12)
    for m in MODELS:
        tv = TemplateViews(db, m, body_z_min(catalogue, m), catalogue.models[m].emitter_corners)
        for _, y, a, t, _ in CASES:
            T = perturb(lamp_pose(y, a, t), rng, rot_deg=5.0, trans_m=0.2)
            for mp in (0, 300):
                v, P, D = tv(T, max_points=mp)
                v2, P2, D2, Pd = tv.round_points(T, mp, 0.01)
                assert v2 == v and P2.flags.c_contiguous and Pd.flags.c_contiguous
                assert P2.tobytes() == np.ascontiguousarray(P).tobytes()
                assert D2.tobytes() == np.ascontiguousarray(D).tobytes()
                assert Pd.tobytes() == np.ascontiguousarray(P + 0.01 * D).tobytes()


def test_hull_candidates_keep_the_hull():
    """The octagon filter of _hull_candidates (float32 points) keeps a subset of the
    quadrilateral's candidates, and cv2.convexHull of them is the hull of all the points."""
    from lampflow.stages.refinement import _hull_candidates
    rng = np.random.default_rng(13)
    fewer = 0
    for trial in range(300):
        n = int(rng.integers(8, 4000))
        p = (rng.normal(size=(n, 2)) * rng.uniform(1, 200, 2) + rng.uniform(0, 600, 2)).astype(np.float32)
        if trial % 3 == 0:
            p = np.round(p)  # ties and collinear points
        if trial % 4 == 0:
            p[rng.integers(0, n, 6)] = p[0]
        kept = _hull_candidates(p)
        quad = _hull_candidates(p.astype(np.float64)).astype(np.float32)  # the numpy quadrilateral
        assert kept.dtype == np.float32 and len(kept) <= len(quad)
        assert {tuple(x) for x in kept.tolist()} <= {tuple(x) for x in quad.tolist()}
        np.testing.assert_array_equal(cv2.convexHull(kept), cv2.convexHull(p))
        fewer += len(kept) < len(quad)
    assert fewer > 250
    p = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5], [np.nan, 0.2], [0.2, 0.3], [0.7, 0.4]], np.float32)
    np.testing.assert_array_equal(_hull_candidates(p), p)  # NaN: nothing filtered (numpy's argmin rule)
