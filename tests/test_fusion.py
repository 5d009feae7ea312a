"""stages/fusion.py: global poses, association, symmetry-aware Moakher fusion (paper §3.5)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from lampflow.camera import Camera
from lampflow.catalogue import load_catalogue
from lampflow.stages.fusion import (fuse_detections, fuse_rotations, moakher_mean,
                                    symmetry_rotations)
from lampflow.transforms import compose, invert, make_pose, pose_to_row, pose_from_row

ROOT = Path(__file__).resolve().parent.parent
PARAMS = {"association_distance_m": 0.4, "ray_weight": 0.5, "min_score": 0.0,
          "min_detections": 2, "merge_reprojection_px": 20.0}
CAM = Camera(K=np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]), width=640, height=480)
T_D_C = make_pose(Rotation.from_euler("xyz", [1.0, -2.0, 3.0], degrees=True), [0.05, -0.02, 0.10])


@pytest.fixture(scope="module")
def catalogue():
    cat, _ = load_catalogue(ROOT / "catalogue" / "lamps.yaml")
    return cat


def _detections(rows):
    df = pd.DataFrame(rows)
    df["accepted"] = True
    return df


def _poses_table(T_W_D_by_frame: dict[int, np.ndarray]):
    return pd.DataFrame([{"frame_id": f, "t": f / 30.0, **pose_to_row(T)}
                         for f, T in sorted(T_W_D_by_frame.items())])


def test_moakher_projection_equals_scipy_rotation_mean():
    rng = np.random.default_rng(0)
    for spread in (0.05, 0.5, 2.0):
        base = Rotation.random(random_state=1)
        R = base * Rotation.from_rotvec(rng.normal(0, spread, size=(25, 3)))
        w = rng.uniform(0.1, 1.0, 25)
        ours = moakher_mean(R.as_matrix(), w)
        ref = R.mean(weights=w).as_matrix()
        np.testing.assert_allclose(ours, ref, atol=1e-9)
        assert np.linalg.det(ours) == pytest.approx(1.0)


def test_symmetry_rotations_of_a_rectangle_and_a_square(catalogue):
    rect = symmetry_rotations(catalogue["model_1"])
    assert len(rect) == 2
    np.testing.assert_allclose(rect[1], Rotation.from_euler("z", 180, degrees=True).as_matrix(), atol=1e-9)
    assert len(symmetry_rotations(catalogue["model_3"])) == 4        # square: 4 turns


def test_fused_position_is_the_score_weighted_mean_and_flips_fuse_to_one_lamp(catalogue):
    rng = np.random.default_rng(3)
    R_W_O = Rotation.from_euler("xyz", [180, 0, 30], degrees=True).as_matrix()   # facing down
    p_W = np.array([2.0, 1.0, 2.8])
    T_W_O = make_pose(R_W_O, p_W)
    flip = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    frames, rows, used = {}, [], []
    for f in range(8):
        T_W_C = make_pose(Rotation.from_euler("x", rng.normal(0, 5), degrees=True),
                          [1.5 + 0.15 * f, 0.8, 0.6])
        frames[f] = T_W_C @ invert(T_D_C)                            # T_W_D
        noisy = T_W_O.copy()
        noisy[:3, 3] += rng.normal(0, 0.02, 3)
        R = Rotation.from_matrix(R_W_O) * Rotation.from_rotvec(rng.normal(0, 0.03, 3))
        noisy[:3, :3] = R.as_matrix() @ (flip if f % 2 else np.eye(3))   # every other one turned 180°
        T_C_O = invert(T_W_C) @ noisy
        score = float(rng.uniform(0.6, 1.0))
        rows.append({"det_id": 0, "frame_id": f, "blob_id": 0, "model_id": "model_1",
                     **pose_to_row(T_C_O), "score": score})
        used.append((score, compose(frames[f], T_D_C, T_C_O)))
    out = fuse_detections(_detections(rows), _poses_table(frames), T_D_C, catalogue, CAM, PARAMS)
    lamps = out["lamps"]
    assert len(lamps) == 1
    w = np.array([s for s, _ in used])
    mean = (w[:, None] * np.array([T[:3, 3] for _, T in used])).sum(0) / w.sum()
    np.testing.assert_allclose(lamps[["x", "y", "z"]].to_numpy()[0], mean, atol=1e-9)
    np.testing.assert_allclose(lamps[["tx", "ty", "tz"]].to_numpy()[0], mean, atol=1e-9)
    R = pose_from_row(lamps.iloc[0])[:3, :3]
    ang = min(np.degrees(Rotation.from_matrix(R.T @ R_W_O @ S).magnitude()) for S in (np.eye(3), flip))
    assert ang < 2.0
    assert lamps.at[0, "n_detections"] == 8 and json.loads(lamps.at[0, "frames"]) == list(range(8))
    assert (out["associations"]["lamp_id"] == 0).all()


def test_fuse_rotations_circle_uses_continuous_symmetry():
    R0 = Rotation.from_euler("x", 180, degrees=True)
    Rs = np.stack([(R0 * Rotation.from_euler("z", a, degrees=True)).as_matrix() for a in (0, 70, 150, 260)])
    R = fuse_rotations(Rs, np.ones(4), [np.eye(3)], continuous_z=True)
    # The emission axis (O's +z in W) is preserved exactly.
    np.testing.assert_allclose(R[:, 2], R0.as_matrix()[:, 2], atol=1e-9)


def test_model_vote_min_detections_and_same_frame_detections_stay_apart(catalogue):
    T_W_D = {f: make_pose(np.eye(3), [0.1 * f, 0, 0.5]) @ invert(T_D_C) for f in range(4)}
    R_down = np.diag([1.0, -1.0, -1.0])
    rows = []
    for f in range(4):
        T_W_C = T_W_D[f] @ T_D_C
        for k, (x, model, score) in enumerate([(0.0, "model_1" if f != 2 else "model_4", 0.9),
                                                (0.3, "model_2", 0.8)]):
            T_W_O = make_pose(R_down, [x, 0.0, 3.0])
            rows.append({"det_id": k, "frame_id": f, "blob_id": k, "model_id": model,
                         **pose_to_row(invert(T_W_C) @ T_W_O), "score": score})
    rows.append({"det_id": 5, "frame_id": 3, "blob_id": 5, "model_id": "model_3",
                 **pose_to_row(invert(T_W_D[3] @ T_D_C) @ make_pose(R_down, [5.0, 5.0, 3.0])), "score": 0.9})
    out = fuse_detections(_detections(rows), _poses_table(T_W_D), T_D_C, catalogue, CAM, PARAMS)
    lamps = out["lamps"]
    # 0.3 m apart (< association distance) but seen together in every frame: two lamps.
    assert lamps["model_id"].tolist() == ["model_1", "model_2"]
    np.testing.assert_allclose(lamps["x"], [0.0, 0.3], atol=1e-9)
    assert json.loads(lamps.at[0, "model_votes"]) == {"model_1": pytest.approx(2.7), "model_4": pytest.approx(0.9)}
    a = out["associations"]
    assert a.loc[(a.frame_id == 3) & (a.det_id == 5), "lamp_id"].item() == -1    # seen once: dropped
    assert len(a) == 9


def test_detections_without_pose_or_rejected_are_ignored(catalogue):
    T_W_D = {0: np.eye(4), 1: np.eye(4)}
    T_C_O = make_pose(np.eye(3), [0, 0, 3.0])
    rows = [{"det_id": 0, "frame_id": f, "model_id": "model_1", **pose_to_row(T_C_O), "score": 0.9}
            for f in (0, 1, 7)]
    df = _detections(rows)
    df.loc[1, "accepted"] = False
    out = fuse_detections(df, _poses_table(T_W_D), np.eye(4), catalogue, CAM, PARAMS)
    assert len(out["lamps"]) == 0 and out["associations"]["lamp_id"].tolist() == [-1]
    empty = fuse_detections(df.iloc[:0], _poses_table(T_W_D), np.eye(4), catalogue, CAM, PARAMS)
    assert len(empty["lamps"]) == 0 and list(empty["lamps"].columns)[:2] == ["lamp_id", "model_id"]


def _synthetic_survey(catalogue, seed=0):
    """A lab: 4×3 grid of model_1/model_2 lamps 1.6 m apart (+ one pair of model_3 lamps
    0.55 m apart) on a 3 m ceiling; a camera walking three passes at 1.3 m, looking up.
    Detections: GT projected, seen when the centre is in the image; T_C_O perturbed like
    monocular PnP (2 % depth error along the ray, 0.3 % across, 1.5° rotation), every
    other one turned by a random emitter symmetry, 5 % misclassified."""
    rng = np.random.default_rng(seed)
    R_down = Rotation.from_euler("x", 180, degrees=True)
    gt = []
    for i in range(4):
        for j in range(3):
            yaw = 90.0 * rng.integers(0, 2)
            gt.append(("model_1" if (i + j) % 2 else "model_2",
                       make_pose((R_down * Rotation.from_euler("z", yaw, degrees=True)).as_matrix(),
                                 [1.0 + 1.6 * i, 1.0 + 1.6 * j, 2.9])))
    gt.append(("model_3", make_pose(R_down.as_matrix(), [8.0, 1.0, 2.9])))
    gt.append(("model_3", make_pose(R_down.as_matrix(), [8.55, 1.0, 2.9])))
    sym = {m: symmetry_rotations(catalogue[m]) for m in ("model_1", "model_2", "model_3")}
    frames, rows = {}, []
    f = 0
    for y in (1.0, 2.6, 4.2):
        for x in np.linspace(0.0, 9.5, 60):
            R_W_C = Rotation.from_euler("xyz", [rng.normal(0, 3), rng.normal(0, 3), 0], degrees=True)   # looking up
            T_W_C = make_pose(R_W_C.as_matrix(), [x, y + rng.normal(0, 0.05), 1.3])
            frames[f] = T_W_C @ invert(T_D_C)
            det = 0
            for lamp_id, (model, T_W_O) in enumerate(gt):
                T_C_O = invert(T_W_C) @ T_W_O
                if T_C_O[2, 3] <= 0.3:
                    continue
                u, v = CAM.project_undistorted(T_C_O[None, :3, 3])[0]
                if not (20 <= u < CAM.width - 20 and 20 <= v < CAM.height - 20):
                    continue
                t = T_C_O[:3, 3]
                ray = t / np.linalg.norm(t)
                noisy_t = t + ray * np.linalg.norm(t) * rng.normal(0, 0.02) \
                    + np.linalg.norm(t) * rng.normal(0, 0.003, 3)
                R = Rotation.from_matrix(T_C_O[:3, :3]) * Rotation.from_rotvec(rng.normal(0, np.radians(1.5), 3))
                S = sym[model][rng.integers(len(sym[model]))]
                m = model if rng.uniform() > 0.05 else "model_4"
                rows.append({"det_id": det, "frame_id": f, "blob_id": det, "model_id": m,
                             **pose_to_row(make_pose(R.as_matrix() @ S, noisy_t)),
                             "score": float(rng.uniform(0.65, 0.98)), "gt": lamp_id})
                det += 1
            f += 1
    return gt, frames, pd.DataFrame(rows)


def test_synthetic_survey_every_lamp_once_and_within_3_cm(catalogue):
    gt, frames, det = _synthetic_survey(catalogue)
    seen = det.groupby("gt").size()
    assert (seen >= 3).all() and len(seen) == len(gt)
    out = fuse_detections(_detections(det.drop(columns="gt")), _poses_table(frames), T_D_C,
                          catalogue, CAM, PARAMS)
    lamps, assoc = out["lamps"], out["associations"]
    merged = assoc.merge(det[["frame_id", "det_id", "gt"]], on=["frame_id", "det_id"])
    # No merges: every fused lamp's detections come from one GT lamp; no duplicates:
    # every GT lamp's detections went to one fused lamp.
    per_lamp = merged[merged.lamp_id >= 0].groupby("lamp_id")["gt"].nunique()
    per_gt = merged.groupby("gt")["lamp_id"].nunique()
    assert (per_lamp == 1).all() and (per_gt == 1).all()
    assert len(lamps) == len(gt)
    match = merged.groupby("lamp_id")["gt"].first()
    err, ang = [], []
    for _, row in lamps.iterrows():
        model, T_gt = gt[match[row.lamp_id]]
        assert row.model_id == model
        err.append(np.linalg.norm(row[["x", "y", "z"]].to_numpy(float) - T_gt[:3, 3]))
        R = pose_from_row(row)[:3, :3]
        ang.append(min(np.degrees(Rotation.from_matrix(R.T @ T_gt[:3, :3] @ S).magnitude())
                       for S in symmetry_rotations(catalogue[model])))
    assert np.median(err) <= 0.03
    assert max(ang) < 3.0
