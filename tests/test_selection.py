"""Tests of stages/selection.py: FDCM model selection on rendered frames of known lamps."""
import json

import cv2
import numpy as np
import pandas as pd
import pytest

from lampflow import chamfer

from lampflow.templatedb import camera_dir_O
from lampflow.transforms import pose_from_row, pose_to_row, poses_from_table
from lampflow.stages.candidates import detect_candidates
from lampflow.stages import selection as sstage
from lampflow.stages.tensors import compute_tensors

from test_tensors import CAMERA, catalogue, lamp_pose, render_lamps, templates  # noqa: F401 (fixtures)

# upright camera ≈2.5 m below-and-aside of a ceiling lamp at 2.5 m: views for which the
# candidates stage keeps a hypothesis of the lamp's own model within 10 % of the true
# distance for all four models (the selection cannot pick a model it is not offered)
VIEWS = [[-1.5, -1.0, 0.6], [-2.0, 0.5, 0.7], [1.5, 1.2, 0.6]]


def run_frame(catalogue, templates, model_id, cam_W, params=None):
    T_true = lamp_pose(cam_W)
    img = render_lamps([(catalogue.models[model_id], T_true)])
    cand = detect_candidates(img, CAMERA, catalogue, {})["candidates"]
    tens = compute_tensors(img, CAMERA, cand, templates, {})
    sel = sstage.select_models(CAMERA, cand, templates, tens["rois"], tens["tensors"], params or {})["selection"]
    return sel, cand, T_true


@pytest.mark.parametrize("model_id", ["model_1", "model_4", "model_2", "model_3"])
@pytest.mark.parametrize("view", range(len(VIEWS)))
def test_rendered_lamp_selects_its_model(catalogue, templates, model_id, view):
    sel, cand, T_true = run_frame(catalogue, templates, model_id, VIEWS[view])
    assert list(sel.columns) == sstage.COLUMNS
    own = cand[cand.kept & (cand.model_id == model_id)]
    err = [np.linalg.norm(T[:3, 3] - T_true[:3, 3]) for T in poses_from_table(own)]
    assert err and min(err) < 0.1 * np.linalg.norm(T_true[:3, 3])   # precondition
    blob = int(own.blob_id.iloc[int(np.argmin(err))])
    mine = sel[sel.blob_id == blob]
    kept_models = set(cand.loc[cand.kept & (cand.blob_id == blob), "model_id"])
    own_rows = mine[mine.hyp_model_id == mine.model_id]
    own_rows = own_rows[own_rows.hyp_id.isin(cand.loc[cand.kept, "hyp_id"])]
    assert set(own_rows.model_id) == kept_models        # every model's cost is kept (others: borrow_starts)
    assert mine.loc[mine.chosen, "model_id"].item() == model_id
    assert (mine.cost.between(0, 1)).all() and mine["rank"].tolist() == list(range(len(mine)))
    if model_id in ("model_1", "model_4"):  # the twins share the emitter: only the frame differs
        twin = {"model_1": "model_4", "model_4": "model_1"}[model_id]
        assert twin in set(mine.model_id)
    # the coarse pose is close to the truth
    best = mine[mine.chosen].iloc[0]
    T = pose_from_row(best)
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.08 * np.linalg.norm(T_true[:3, 3])


def test_translation_search_recovers_an_image_shift(catalogue, templates):
    T_true = lamp_pose(VIEWS[0])
    img = render_lamps([(catalogue.models["model_3"], T_true)])
    cand = detect_candidates(img, CAMERA, catalogue, {})["candidates"]
    row = cand[cand.kept & (cand.model_id == "model_3")].iloc[0].to_dict()
    # hypothesis = true pose whose image is moved by (+4, −4) px
    T_off = sstage.shifted_pose(T_true, 4.0, -4.0, CAMERA)
    hyp = pd.DataFrame([{**row, **pose_to_row(T_off)}])
    tens = compute_tensors(img, CAMERA, hyp, templates, {})
    sel = sstage.select_models(CAMERA, hyp, templates, tens["rois"], tens["tensors"],
                               {"depth_search_steps": 0, "view_neighbours": 1, "pnp_prior": 0.0,
                                "search_radius_px": 6, "search_step_px": 2})["selection"]
    best = sel.iloc[0]
    # within one grid step of the shift that undoes the offset (perspective and the
    # coarse view grid of the test DB move the optimum by ≤ 1 step)
    assert abs(best.du_px + 4.0) <= 2.0 and abs(best.dv_px - 4.0) <= 2.0
    assert (best.du_px, best.dv_px) != (0.0, 0.0)
    err = np.linalg.norm(pose_from_row(best)[:3, 3] - T_true[:3, 3])
    assert err < 0.6 * np.linalg.norm(T_off[:3, 3] - T_true[:3, 3])


def test_turn_to_view_and_grids():
    T = lamp_pose(VIEWS[1])
    d = np.array([0.2, -0.3, 0.9])
    T2 = sstage.turn_to_view(T, d)
    np.testing.assert_allclose(camera_dir_O(T2), d / np.linalg.norm(d), atol=1e-9)
    np.testing.assert_allclose(T2[:3, 3], T[:3, 3])
    g = sstage.translation_grid(6, 2)
    assert len(g) == 49 and tuple(g[0]) == (0.0, 0.0) and np.abs(g).max() == 6
    assert sstage.depth_grid(0.1, 2).tolist() == pytest.approx([1.0, 0.95, 1.05, 0.9, 1.1])


def test_dropped_hypotheses_appear_with_reason(catalogue, templates):
    T_true = lamp_pose(VIEWS[0])
    img = render_lamps([(catalogue.models["model_2"], T_true)])
    cand = detect_candidates(img, CAMERA, catalogue, {})["candidates"]
    row = cand[cand.kept].iloc[0].to_dict()
    far = T_true.copy()
    far[0, 3] += 30.0
    hyp = pd.DataFrame([{**row, "blob_id": 9, "hyp_id": 77, **pose_to_row(far)}])
    tens = compute_tensors(img, CAMERA, hyp, templates, {})
    sel = sstage.select_models(CAMERA, hyp, templates, tens["rois"], tens["tensors"], {})["selection"]
    assert len(sel) == 1 and sel.reason.item() == "off_image" and np.isnan(sel.cost.item())
    assert not sel.chosen.item()


def test_backward_cost_tells_a_template_from_its_sub_template():
    # image: a bright rectangle crossed by a dark bar; template A = the rectangle and
    # the bar's edges, template B = the rectangle only (a sub-template of the image)
    img = np.full((160, 220), 40, np.uint8)
    cv2.rectangle(img, (40, 40), (180, 120), 230, -1)
    cv2.rectangle(img, (100, 40), (112, 120), 90, -1)
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    T = chamfer.build_tensors(img, None)
    rect = np.array([[40, 40, 180, 40], [180, 40, 180, 120], [180, 120, 40, 120], [40, 120, 40, 40]], float)
    bar = np.array([[100, 40, 100, 120], [112, 40, 112, 120]], float)
    full = np.vstack([rect, bar])
    zero = np.zeros((1, 2))
    fwd_a, fwd_b = sstage.template_costs(T, full, zero)[0], sstage.template_costs(T, rect, zero)[0]
    assert fwd_a < 0.1 and fwd_b < 0.1 and abs(fwd_a - fwd_b) < 0.01   # template → image: both fit
    back_a, back_b = sstage.backward_cost(T, full, 3.0), sstage.backward_cost(T, rect, 3.0)
    assert back_a < 0.08 and back_b > 3 * back_a  # image → template: B leaves the bar unexplained
    # image edges far outside the template's hull do not count
    assert sstage.backward_cost(T, rect + [300, 0, 300, 0], 3.0) == 0.0


def test_emitter_interior_marks_only_segments_across_the_emitter(catalogue):
    T = lamp_pose(VIEWS[0])
    em = np.asarray(catalogue.models["model_1"].emitter_corners, float)   # 1.23 × 0.16 m rectangle
    L, W = em[:, 0].max(), em[:, 1].max()
    segs_O = np.array([[0.2, -W, 0, 0.2, W, 0],                 # a louvre blade across the opening
                       [-L, -W, 0, L, -W, 0],                   # the emitter's own long side
                       [0.2, W + 0.05, 0, 0.2, W + 0.2, 0],     # outside, beyond the long side
                       [-0.1, 0.0, 0, 0.1, 0.0, 0]])            # fully inside
    uv = CAMERA.project(T, segs_O.reshape(-1, 3)).reshape(-1, 4)
    got = sstage.emitter_interior(CAMERA, T, em, uv, 2.0)
    assert got.tolist() == [True, False, False, True]
    assert not sstage.emitter_interior(CAMERA, T, em, uv, 1e4).any()   # margin wider than the emitter


def test_one_call_search_equals_trial_by_trial_search(catalogue, templates):
    # evaluate_hypothesis projects all trials at once and costs all trials × shifts in
    # one numba call; the reference projects each trial with project_template and costs
    # it with template_costs (segment_costs), as the stage did before
    from lampflow.stages.tensors import project_template, roi_tensors
    from lampflow.templatedb import nearest_views, view_slice
    T_true = lamp_pose(VIEWS[1])
    img = render_lamps([(catalogue.models["model_2"], T_true)])
    cand = detect_candidates(img, CAMERA, catalogue, {})["candidates"]
    tens = compute_tensors(img, CAMERA, cand, templates, {})
    R = roi_tensors(tens["tensors"], 0, smooth=False, dt3=False)
    hyp_ids = set(json.loads(tens["rois"].hyp_ids.iloc[0]))
    rows = cand[cand.hyp_id.isin(hyp_ids)]
    assert len(rows)
    shifts, depths = sstage.translation_grid(6, 2), sstage.depth_grid(0.1, 2)
    for _, row in rows.iterrows():
        T0 = pose_from_row(row)
        db = templates.subtree(f"models/{row.model_id}")
        got = sstage.evaluate_hypothesis(CAMERA, T0, db, R, 4, shifts, depths)
        ref = []
        views, _ = nearest_views(db, T0, k=4)
        for f in depths:
            Tf = T0.copy()
            Tf[:3, 3] *= f
            for v in views:
                for src, T in (("pnp", Tf), ("view", sstage.turn_to_view(Tf, np.asarray(db["view_dir_O"])[v]))):
                    segs = project_template(CAMERA, T, view_slice(db, int(v), "segments"))
                    c = sstage.template_costs(R, segs[np.isfinite(segs).all(axis=1)], shifts)
                    if np.isfinite(c).any():
                        ref.append((float(np.nanmin(c)), int(v), src, float(f)))
        assert len(got["alternatives"]) == len(ref)
        for a, (c, v, src, f) in zip(sorted(got["alternatives"], key=lambda r: (r["depth_scale"], r["view_id"], r["pose_source"])),
                                     sorted(ref, key=lambda r: (r[3], r[1], r[2]))):
            assert (a["view_id"], a["pose_source"], a["depth_scale"]) == (v, src, f)
            assert a["cost"] == pytest.approx(c, rel=1e-9, abs=1e-12)
        assert got["cost"] == pytest.approx(min(r[0] for r in ref), rel=1e-9)


def test_projection_without_jacobian_equals_opencv():
    rng = np.random.default_rng(3)
    pts = np.c_[rng.uniform(-2, 2, (500, 2)), rng.uniform(0.3, 8, 500)]
    for dist in (np.zeros(5), np.array([-0.06, 0.012, 4e-4, -3e-4, 0.001]),
                 np.array([-0.2, 0.05, 1e-3, 2e-3, -0.01, 0.1, -0.02, 0.003]), np.zeros(4)):
        cam = type(CAMERA)(K=CAMERA.K, width=CAMERA.width, height=CAMERA.height, dist=dist)
        ref = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist)[0].reshape(-1, 2)
        np.testing.assert_allclose(sstage.project_camera_points(cam, pts), ref, rtol=0, atol=1e-9)


@pytest.mark.parametrize("mode", ["twins", "all"])
def test_model_without_a_kept_hypothesis_gets_a_start(catalogue, templates, mode):
    # rendered model_1; the candidates stage is made to keep no model_1 hypothesis (as its
    # filters do on the lab survey): "twins" — model_4, the same emitter, keeps its own;
    # "all" — model_4 dropped too, model_1's own PnP rows only marked not kept, a model_2 row kept
    T_true = lamp_pose(VIEWS[2])
    img = render_lamps([(catalogue.models["model_1"], T_true)])
    cand = detect_candidates(img, CAMERA, catalogue, {})["candidates"]
    own = cand[cand.kept & (cand.model_id == "model_1")]
    err = [np.linalg.norm(T[:3, 3] - T_true[:3, 3]) for T in poses_from_table(own)]
    assert err and min(err) < 0.05 * np.linalg.norm(T_true[:3, 3])   # precondition: a PnP pose to use
    cand = cand[cand.blob_id == int(own.blob_id.iloc[int(np.argmin(err))])].copy()
    drop = cand.model_id.isin(["model_1"] if mode == "twins" else ["model_1", "model_4"])
    cut = cand.copy()
    cut.loc[drop, "kept"] = False
    cut.loc[drop, "reason"] = "world_tilt"
    if mode == "all":   # as on the lab survey: model_2's PnP on model_1's polygon kept, model_1's not
        lender = cut.index[cut.model_id == "model_2"][:1]
        cut.loc[lender, "kept"], cut.loc[lender, "reason"] = True, ""
    assert cut.kept.any()
    tens = compute_tensors(img, CAMERA, cut, templates, {})
    params = {}   # shipped defaults
    sel = {m: sstage.select_models(CAMERA, cut, templates, tens["rois"], tens["tensors"],
                                   dict(params, borrow_starts=m))["selection"] for m in ("none", mode)}
    assert "model_1" not in set(sel["none"].model_id)      # before: refinement's area-scaled guess only
    got = sel[mode][sel[mode].model_id == "model_1"]
    assert len(got) == 1 and np.isfinite(got.cost.item()) and got.reason.item() == ""
    T_got = pose_from_row(got.iloc[0])
    assert np.linalg.norm(T_got[:3, 3] - T_true[:3, 3]) < 0.03 * np.linalg.norm(T_true[:3, 3])
    assert got.hyp_model_id.item() == ("model_4" if mode == "twins" else "model_1")
    rest = sel[mode][sel[mode].model_id != "model_1"].reset_index(drop=True)
    if mode == "twins":
        # the twin's PnP pose is model_1's own: the same row as if model_1's had been kept
        full = compute_tensors(img, CAMERA, cand, templates, {})
        ref = sstage.select_models(CAMERA, cand, templates, full["rois"], full["tensors"], params)["selection"]
        ref = ref[ref.model_id == "model_1"].iloc[0]
        np.testing.assert_allclose(T_got, pose_from_row(ref), atol=1e-6)
        assert (got.view_id.item(), got.depth_scale.item()) == (ref.view_id, ref.depth_scale)
        assert got.cost.item() == pytest.approx(ref.cost, abs=1e-6)
        pd.testing.assert_frame_equal(rest.drop(columns=["rank", "chosen"]),   # other rows untouched
                                      sel["none"].drop(columns=["rank", "chosen"]).reset_index(drop=True))
    else:
        # a start from a dropped hypothesis is never the blob's FDCM choice
        assert not got.chosen.item() and got["rank"].item() > 0
        assert sel[mode].loc[sel[mode].chosen, "model_id"].tolist() == ["model_2"]
        assert set(sel[mode].model_id) == {"model_1", "model_2", "model_3", "model_4"}

def test_corner_displacement_and_the_pnp_prior(catalogue, templates):
    T = lamp_pose(VIEWS[1])
    em = np.asarray(catalogue.models["model_1"].emitter_corners, float)
    shifts = np.array([[0.0, 0.0], [3.0, 4.0]])
    far = T.copy()
    far[:3, 3] *= 1.1
    d = sstage.corner_displacement(CAMERA, T, [T, far], em, shifts)
    assert d[0].tolist() == pytest.approx([0.0, 5.0], abs=1e-9)
    uv0, uv1 = CAMERA.project(T, em), CAMERA.project(far, em)
    assert d[1, 0] == pytest.approx(np.linalg.norm(uv1 - uv0, axis=1).mean(), rel=1e-9)
    # the prior keeps an exact PnP pose where FDCM's grid would move it (rendered model_1)
    img = render_lamps([(catalogue.models["model_1"], T)])
    cand = detect_candidates(img, CAMERA, catalogue, {})["candidates"]
    row = cand[cand.kept & (cand.model_id == "model_1")].iloc[0].to_dict()
    hyp = pd.DataFrame([{**row, **pose_to_row(T)}])
    tens = compute_tensors(img, CAMERA, hyp, templates, {})
    out = {}
    for lam in (0.0, 1.0):
        out[lam] = sstage.select_models(CAMERA, hyp, templates, tens["rois"], tens["tensors"],
                                        {"pnp_prior": lam})["selection"].iloc[0]
    strong = out[1.0]
    assert (strong.depth_scale, strong.du_px, strong.dv_px, strong.pose_source) == (1.0, 0.0, 0.0, "pnp")
    np.testing.assert_allclose(pose_from_row(strong)[:3, 3], T[:3, 3], atol=1e-9)
    assert out[0.0].cost <= strong.cost + 1e-12       # the prior trades cost for staying on the fit
