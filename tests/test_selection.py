"""Tests of stages/selection.py: FDCM model selection on rendered frames of known lamps."""
import json

import cv2
import numpy as np
import pandas as pd
import pytest

from lampflow import chamfer

from lampflow.templatedb import camera_dir_O
from lampflow.transforms import POSE_COLUMNS, pose_from_row, pose_to_row, poses_from_table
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
        # the same row as if model_1's own hypothesis had been kept with the twin's PnP pose
        # (the candidates stage may fit the twins' poses a little differently)
        src = cand[cand.hyp_id == got.hyp_id.item()].iloc[0]
        cand = cand.copy()
        m1 = cand.kept & (cand.model_id == "model_1")
        cand.loc[m1, list(POSE_COLUMNS)] = src[list(POSE_COLUMNS)].to_numpy(float)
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


# ---- the stage's faster routes give the same bits as the routes they replace (s6f)

def test_line_raster_equals_cv2_line():
    # chamfer._line8_shift4 (numba) draws what cv2.line(..., LINE_8, shift=4) draws, incl.
    # end points off the image (clipped), reversed and degenerate segments
    rng = np.random.default_rng(5)
    for t in range(4000):
        h, w = int(rng.integers(1, 50)), int(rng.integers(1, 50))
        lim = [(-160, 16 * (max(h, w) + 10)), (0, 16 * max(h, w)), (-3200, 3200)][t % 3]
        p = rng.integers(*lim, 4)
        if t % 50 == 0:
            p[2:] = p[:2]
        a = np.full((h, w), 255, np.uint8)
        b = a.copy()
        cv2.line(a, (int(p[0]), int(p[1])), (int(p[2]), int(p[3])), 0, 1, cv2.LINE_8, 4)
        chamfer._line8_shift4(b, *(int(v) for v in p))
        assert np.array_equal(a, b), (h, w, p)


def test_fast_raster_and_direct_costs_equal_the_originals():
    rng = np.random.default_rng(6)
    for t in range(300):
        h, w = int(rng.integers(5, 160)), int(rng.integers(5, 160))
        m = int(rng.integers(0, 120))
        a = np.c_[rng.uniform(-20, w + 20, m), rng.uniform(-20, h + 20, m)]
        th = rng.uniform(0, 2 * np.pi, m)
        segs = np.c_[a, a + rng.exponential(15, m)[:, None] * np.c_[np.cos(th), np.sin(th)]]
        for x, y in zip(chamfer.raster_segments(segs, (h, w), 60), chamfer.raster_segments_fast(segs, (h, w), 60)):
            assert x.dtype == y.dtype and np.array_equal(x, y)
        if m and t % 10 == 0:
            q = segs[rng.permutation(m)[: max(m // 2, 1)]] + rng.normal(0, 2, (max(m // 2, 1), 4))
            box = (-5, -5, w + 5, h + 5)
            for x, y in zip(chamfer.segment_costs_direct(segs, box, q),
                            chamfer.segment_costs_direct_fast(segs, box, q)):
                assert np.array_equal(x, y)


def test_costs_from_stored_dt3_equal_costs_from_idt3(catalogue, templates):
    # the stage reads the float16 DT3 the tensors stage stores and sums along the looked-up
    # lines only (chamfer.shift_costs_dt3): the same bits as integrating IDT3 first
    from lampflow.stages.tensors import project_template, roi_tensors
    from lampflow.templatedb import view_slice
    T_true = lamp_pose(VIEWS[0])
    img = render_lamps([(catalogue.models["model_4"], T_true)])
    cand = detect_candidates(img, CAMERA, catalogue, {})["candidates"]
    tens = compute_tensors(img, CAMERA, cand, templates, {})
    rng = np.random.default_rng(7)
    for rid in tens["rois"].roi_id:
        R = roi_tensors(tens["tensors"], rid, smooth=False, dt3=False)
        D = sstage.roi_dt3(tens["tensors"], rid)
        assert D.idt3 is None and D.dt3.dtype == np.float16
        db = templates.subtree("models/model_4")
        tmpl = [project_template(CAMERA, T_true, view_slice(db, v, "segments")) for v in range(0, 40, 7)]
        x0, y0, x1, y1 = R.box
        a = np.c_[rng.uniform(x0 - 30, x1 + 30, 300), rng.uniform(y0 - 30, y1 + 30, 300)]   # incl. off-ROI
        th = rng.uniform(0, 2 * np.pi, 300)
        tmpl.append(np.c_[a, a + rng.uniform(0, 60, 300)[:, None] * np.c_[np.cos(th), np.sin(th)]])
        segs = np.concatenate(tmpl)
        starts = np.r_[0, np.cumsum([len(s) for s in tmpl])]
        for shifts in (np.zeros((1, 2)), sstage.translation_grid(4, 2)):
            ref = chamfer.shift_costs(R, segs, starts, shifts)
            assert np.isfinite(ref).all() and (ref < 1).any()
            assert np.array_equal(chamfer.shift_costs_dt3(D, segs, starts, shifts), ref)
            fresh = sstage.roi_dt3(tens["tensors"], rid)   # integrates IDT3 itself when the shifts need it
            assert np.array_equal(sstage.fdcm_costs(fresh, segs, starts, shifts), ref)


def test_batched_rotations_equal_one_by_one():
    rng = np.random.default_rng(8)
    for t in range(200):
        T = lamp_pose(VIEWS[t % 3])
        T[:3, 3] *= rng.uniform(0.5, 3)
        D = rng.normal(size=(4, 3))
        D[0] = camera_dir_O(T) * 3.0   # no turn
        got = sstage.turn_to_views(T, D)
        assert all(np.array_equal(g, sstage.turn_to_view(T, d)[:3, :3]) for g, d in zip(got, D))
    Ts = [lamp_pose(v) for v in VIEWS]
    assert sstage.pose_rows_of(Ts) == [pose_to_row(T) for T in Ts]


def test_selection_table_is_the_same_from_idt3(catalogue, templates, monkeypatch):
    # the whole table from the stored DT3 route = the table from fully integrated IDT3
    from lampflow.stages.tensors import roi_tensors
    img = render_lamps([(catalogue.models["model_1"], lamp_pose(VIEWS[2])),
                        (catalogue.models["model_3"], lamp_pose(VIEWS[0]))])
    cand = detect_candidates(img, CAMERA, catalogue, {})["candidates"]
    tens = compute_tensors(img, CAMERA, cand, templates, {})
    fast = sstage.select_models(CAMERA, cand, templates, tens["rois"], tens["tensors"], {})["selection"]
    monkeypatch.setattr(sstage, "roi_dt3", lambda t, rid: roi_tensors(t, rid, smooth=False, dt3=False))
    ref = sstage.select_models(CAMERA, cand, templates, tens["rois"], tens["tensors"], {})["selection"]
    assert len(ref) >= 2 and ref.chosen.any()
    pd.testing.assert_frame_equal(fast, ref, check_exact=True)


def test_backward_cost_equals_the_reference_route(catalogue, templates):
    # backward_cost (LineString hull, numba raster, bin-ordered DT search) = the route it
    # replaced: MultiPoint hull buffered by BaseGeometry.buffer, segment_costs_direct
    import shapely
    from lampflow.stages.tensors import project_template
    from lampflow.templatedb import view_slice
    T_true = lamp_pose(VIEWS[1])
    img = render_lamps([(catalogue.models["model_4"], T_true)])
    cand = detect_candidates(img, CAMERA, catalogue, {})["candidates"]
    tens = compute_tensors(img, CAMERA, cand, templates, {})
    R = sstage.roi_dt3(tens["tensors"], int(tens["rois"].roi_id.iloc[0]))
    db = templates.subtree("models/model_4")
    rng = np.random.default_rng(9)
    n_nonzero = 0
    for t in range(12):
        T = sstage.shifted_pose(T_true, *rng.normal(0, 3, 2), CAMERA)
        segs = project_template(CAMERA, T, view_slice(db, int(rng.integers(0, 40)), "segments"))
        got = sstage.backward_cost(R, segs, 3.0)
        img_s = np.asarray(R.segments, np.float64)
        hull = shapely.MultiPoint(segs.reshape(-1, 2)).convex_hull.buffer(3.0)
        mid = 0.5 * (img_s[:, :2] + img_s[:, 2:])
        near = img_s[shapely.contains_xy(hull, mid[:, 0], mid[:, 1])]
        if len(near) == 0:
            assert got == 0.0
            continue
        r = int(np.ceil(R.truncate_px)) + 2
        lo = np.floor(np.minimum(near[:, :2], near[:, 2:]).min(axis=0)).astype(int) - r
        hi = np.ceil(np.maximum(near[:, :2], near[:, 2:]).max(axis=0)).astype(int) + r + 1
        c, l = chamfer.segment_costs_direct(segs, (lo[0], lo[1], hi[0], hi[1]), near, n_bins=R.n_bins,
                                            truncate_px=R.truncate_px, penalty_px_per_bin=R.penalty_px_per_bin)
        assert got == chamfer.template_cost(c, l, R.truncate_px)
        n_nonzero += got > 0
    assert n_nonzero >= 6
