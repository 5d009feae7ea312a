"""Tests of stages/selection.py: FDCM model selection on rendered frames of known lamps."""
import numpy as np
import pandas as pd
import pytest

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
    assert set(mine.model_id) == kept_models            # every model's cost is kept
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
                               {"depth_search_steps": 0, "view_neighbours": 1})["selection"]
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
