"""Ground-truth loading and polygon matching (lampflow.evaluation)."""
import json

import numpy as np
import pandas as pd
import pytest

from lampflow.errors import InputError
from lampflow.evaluation import (corner_error_px, eligible_lamps, load_ground_truth,
                                 match_candidates, match_polygons, polygon_iou,
                                 precision_recall, recall)

SQUARE = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)


def write_gt(root, emitter='[[10, 10], [50, 10], [50, 20], [10, 20]]', tum_line="0.0 0 0 1.5 0 0 0 1"):
    root.mkdir(parents=True, exist_ok=True)
    (root / "lamps.csv").write_text("lamp_id,model_id,x,y,z,qx,qy,qz,qw,space_id\n"
                                    "L0,model_1,1.0,2.0,3.0,1,0,0,0,S1\n")
    (root / "visibility.csv").write_text(
        "frame_id,lamp_id,visible_fraction,distance_m,elevation_deg,emitter_px\n"
        f'0,L0,1.0,3.2,40.0,"{emitter}"\n')
    (root / "camera_poses.tum").write_text("# t tx ty tz qx qy qz qw\n" + tum_line + "\n"
                                           "0.1 0 0.1 1.5 0 0 0 1\n")
    return root


def test_load_ground_truth(tmp_path):
    gt, files = load_ground_truth(write_gt(tmp_path / "gt"))
    assert [f.name for f in files] == ["lamps.csv", "visibility.csv", "camera_poses.tum"]
    assert gt.lamps["lamp_id"].tolist() == ["L0"] and gt.lamps["space_id"].tolist() == ["S1"]
    assert gt.visibility["frame_id"].dtype == np.int64
    assert json.loads(gt.visibility["emitter_px"].iloc[0])[1] == [50, 10]
    assert gt.camera_poses["frame_id"].tolist() == [0, 1]
    assert gt.camera_poses["ty"].tolist() == [0.0, 0.1]


def test_load_ground_truth_errors(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_ground_truth(tmp_path / "missing")
    root = write_gt(tmp_path / "a")
    (root / "lamps.csv").write_text("lamp_id,model_id,x\nL0,model_1,1\n")
    with pytest.raises(InputError, match="missing column") as e:
        load_ground_truth(root)
    assert e.value.field == "y"
    root = write_gt(tmp_path / "b", emitter="[[1, 2]]")
    with pytest.raises(InputError) as e:
        load_ground_truth(root)
    assert e.value.field == "emitter_px" and e.value.line == 2
    root = write_gt(tmp_path / "c", tum_line="0.0 0 0 1.5 0 0 1")
    with pytest.raises(InputError) as e:
        load_ground_truth(root)
    assert e.value.line == 2


def test_polygon_iou_and_corner_error():
    assert polygon_iou(SQUARE, SQUARE) == pytest.approx(1.0)
    assert polygon_iou(SQUARE, SQUARE + [5, 0]) == pytest.approx(50 / 150)
    assert polygon_iou(SQUARE, SQUARE + [20, 0]) == 0.0
    shifted = np.roll(SQUARE, 1, axis=0)[::-1] + [0.5, 0]
    assert corner_error_px(shifted, SQUARE) == pytest.approx(0.5)          # any correspondence
    rect = np.array([[0, 0], [40, 0], [40, 10], [0, 10]], float)
    turned = np.roll(rect, 2, axis=0)                                       # the 180° turn
    assert corner_error_px(turned, rect, [[0, 1, 2, 3], [2, 3, 0, 1]]) == pytest.approx(0.0)
    assert corner_error_px(np.roll(rect, 1, axis=0), rect, [[0, 1, 2, 3], [2, 3, 0, 1]]) > 10
    assert corner_error_px(rect[:3], rect) == float("inf")


def test_match_polygons_is_one_to_one():
    preds = [SQUARE + [1, 0], SQUARE, SQUARE + [100, 0]]
    out = match_polygons(preds, [SQUARE], min_iou=0.5)
    assert out == [(1, 0, pytest.approx(1.0))]


def test_match_candidates_and_rates():
    vis = pd.DataFrame({"frame_id": [0, 0], "lamp_id": ["L0", "L1"], "visible_fraction": [1.0, 0.5],
                        "distance_m": [3.0, 12.0], "elevation_deg": [40.0, 20.0],
                        "emitter_px": [json.dumps(SQUARE.tolist()), json.dumps((SQUARE + [50, 0]).tolist())]})
    cands = pd.DataFrame({"blob_id": [0, 0, 1], "model_id": ["m", "m", ""],
                          "corners_px": [json.dumps((SQUARE + [0.5, 0]).tolist())] * 2
                          + [json.dumps((SQUARE + [200, 0]).tolist())],
                          "kept": [False, True, False]})
    lamps, blobs = match_candidates(cands, vis)
    assert lamps["blob_id"].tolist() == [0, -1]
    assert lamps["kept"].tolist() == [True, False]
    assert lamps["corner_error_px"].iloc[0] == pytest.approx(0.5)
    assert blobs["lamp_id"].tolist() == ["L0", ""] and blobs["kept"].tolist() == [True, False]
    assert eligible_lamps(lamps).tolist() == [True, False]
    assert recall(lamps["kept"][eligible_lamps(lamps)]) == 1.0
    assert precision_recall(1, 2, 4) == (0.5, 0.25)
    assert np.isnan(recall([]))


def test_gain_column_is_read_and_optional(tmp_path):
    gt, _ = load_ground_truth(write_gt(tmp_path / "old"))              # a survey without the column
    assert gt.visibility["gain"].tolist() == [1.0]
    root = write_gt(tmp_path / "new")
    (root / "visibility.csv").write_text(
        "frame_id,lamp_id,visible_fraction,gain,distance_m,elevation_deg,emitter_px\n"
        '0,L0,1.0,0.05,3.2,40.0,"[[10, 10], [50, 10], [50, 20], [10, 20]]"\n'
        '1,L0,1.0,0.93,3.2,40.0,"[[10, 10], [50, 10], [50, 20], [10, 20]]"\n')
    gt, _ = load_ground_truth(root)
    assert gt.visibility["gain"].tolist() == [0.05, 0.93]
    for bad in ("-0.2", "dark", ""):
        (root / "visibility.csv").write_text(
            "frame_id,lamp_id,visible_fraction,gain,distance_m,elevation_deg,emitter_px\n"
            '0,L0,1.0,0.5,3.2,40.0,"[[10, 10], [50, 10], [50, 20], [10, 20]]"\n'
            f'1,L0,1.0,{bad},3.2,40.0,"[[10, 10], [50, 10], [50, 20], [10, 20]]"\n')
        with pytest.raises(InputError) as e:
            load_ground_truth(root)
        assert e.value.field == "gain" and e.value.line == 3, bad


def test_eligible_lamps_must_be_lit():
    """A lamp in a dark frame of its flicker (gain < MIN_LIT_GAIN) is not one the stages must
    find; tables without a gain (older surveys) or with a missing value count as lit."""
    from lampflow.evaluation import MIN_LIT_GAIN
    assert MIN_LIT_GAIN == 0.5
    lamps = pd.DataFrame({"visible_fraction": [1.0] * 5 + [0.8], "distance_m": [3.0] * 6,
                          "elevation_deg": [40.0] * 6, "gain": [1.0, 0.5, 0.49, 0.05, np.nan, 1.0]})
    assert eligible_lamps(lamps).tolist() == [True, True, False, False, True, False]
    assert eligible_lamps(lamps, min_gain=0.0).tolist() == [True] * 5 + [False]
    assert eligible_lamps(lamps.drop(columns="gain")).tolist() == [True] * 5 + [False]


def test_matching_tables_carry_the_gain(tmp_path):
    from lampflow.evaluation import match_detections
    vis = pd.DataFrame({"frame_id": [0, 0], "lamp_id": ["L0", "L1"], "visible_fraction": [1.0, 1.0],
                        "gain": [0.05, 1.0], "distance_m": [3.0, 3.0], "elevation_deg": [40.0, 40.0],
                        "emitter_px": [json.dumps(SQUARE.tolist()), json.dumps((SQUARE + [50, 0]).tolist())]})
    cands = pd.DataFrame({"blob_id": [0], "model_id": ["m"], "corners_px": [json.dumps(SQUARE.tolist())],
                          "kept": [False]})
    lamps, _ = match_candidates(cands, vis)
    assert lamps["gain"].tolist() == [0.05, 1.0]
    assert eligible_lamps(lamps).tolist() == [False, True]
    lamps, _ = match_candidates(cands, vis.drop(columns="gain"))
    assert lamps["gain"].tolist() == [1.0, 1.0]
    root = write_gt(tmp_path / "gt")
    vis.to_csv(root / "visibility.csv", index=False)
    gt, _ = load_ground_truth(root)
    _, sightings = match_detections(None, gt, None, None, [0])
    assert sightings["gain"].tolist() == [0.05, 1.0] and sightings["eligible"].tolist() == [False, True]
