"""Candidates stage (paper §3.2): thresholds, blobs, PnP round trip, filters, table contract."""
import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation
from shapely.geometry import Polygon

from lampflow.camera import Camera
from lampflow.catalogue import load_catalogue
from lampflow.evaluation import corner_error_px
from lampflow.stages.candidates import (COLUMNS, DEFAULT_PARAMS, correspondence_shifts,
                                        detect_candidates, filter_reasons, find_blobs,
                                        histogram_thresholds, order_like_emitter, pose_angles,
                                        smoothed_histogram, solve_emitter_pose)
from lampflow.transforms import invert, make_pose, pose_from_row, rotation_angle_deg

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def catalogue():
    return load_catalogue(ROOT / "catalogue" / "lamps.yaml")[0]


CAM = Camera(K=np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), width=640, height=480)


def camera_pose(pitch_deg, roll_deg=0.0):
    """T_W_C of a camera at the origin, pitched up and rolled (world x right, y forward, z up)."""
    p = np.radians(pitch_deg)
    x, z = np.array([1.0, 0, 0]), np.array([0, np.cos(p), np.sin(p)])
    R = np.c_[x, np.cross(z, x), z] @ Rotation.from_euler("z", roll_deg, degrees=True).as_matrix()
    return make_pose(R, [0, 0, 0])


def lamp_pose(x, y, z, yaw_deg=0.0, facing=True):
    """T_W_O of a horizontal ceiling lamp (+z_O down when facing)."""
    R = Rotation.from_euler("z", yaw_deg, degrees=True) * Rotation.from_euler("x", 180 if facing else 0, degrees=True)
    return make_pose(R, [x, y, z])


def render(polys_px, shape=(480, 640), background=70, seed=0):
    """Noisy dark frame with anti-aliased saturated polygons (px)."""
    rng = np.random.default_rng(seed)
    img = np.clip(rng.normal(background, 8, shape), 0, 255).astype(np.uint8)
    for poly in polys_px:
        cv2.fillPoly(img, [np.round(np.asarray(poly) * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
    return img


def project_lamp(model, T_W_C, T_W_O):
    T_C_O = invert(T_W_C) @ T_W_O
    return T_C_O, CAM.project(T_C_O, model.emitter_corners)


# ------------------------------------------------------------------ thresholds
def synthetic_histogram_image(n_bright, n_saturated, rng, shape=(480, 640)):
    """Image: Gaussian background around 90, a flat bright band 170–240, a saturated peak."""
    n = shape[0] * shape[1]
    vals = np.clip(rng.normal(90, 15, n - n_bright - n_saturated), 0, 160)
    vals = np.concatenate([vals, rng.uniform(170, 240, n_bright), np.full(n_saturated, 255)])
    return rng.permutation(vals).astype(np.uint8).reshape(shape)


def test_histogram_normalisation_and_smoothing():
    img = np.full((10, 20), 100, np.uint8)
    F = smoothed_histogram(img, 1)
    assert F.sum() == pytest.approx(256) and F[100] == pytest.approx(256)
    F11 = smoothed_histogram(img, 11)
    assert np.allclose(F11[95:106], 256 / 11) and F11[94] == 0 and F11[106] == 0


def test_thresholds_on_constructed_histograms():
    rng = np.random.default_rng(0)
    img = synthetic_histogram_image(6000, 3000, rng)
    F = smoothed_histogram(img, 11)
    t_lower, t_upper = histogram_thresholds(F, 1.0, 0.015)
    # T_L: just past the dense background (its 1.0-density tail ends near 90 + 2σ)
    assert 120 <= t_lower <= 160
    assert np.all(F[t_lower:] < 1.0)
    assert F[t_lower - 1] >= 1.0
    # T_U: where the histogram rises towards the saturation peak (smoothing reaches 5 bins down)
    assert 240 <= t_upper <= 252
    assert np.all(np.diff(F)[t_lower:t_upper] <= 0.015)
    # Thresholding at T_U keeps the saturated pixels and drops the flat band.
    assert (img >= t_upper).sum() == pytest.approx(3000, rel=0.05)


def test_thresholds_with_huge_saturation_peak_and_without_one():
    rng = np.random.default_rng(1)
    img = synthetic_histogram_image(6000, 40000, rng)   # 13 % saturated: F̂[255] ≥ 1
    F = smoothed_histogram(img, 11)
    assert F[255] >= 1.0
    t_lower, t_upper = histogram_thresholds(F)
    assert 110 <= t_lower <= 160 and t_upper <= 252
    img = synthetic_histogram_image(6000, 0, rng)       # nothing saturated: T_U = T_L
    t_lower, t_upper = histogram_thresholds(smoothed_histogram(img, 11))
    assert 120 <= t_lower <= 160 and t_upper == t_lower


# ------------------------------------------------------------------ blobs
def test_two_tubes_merge_and_separate_lamps_do_not():
    mask = np.zeros((200, 300), np.uint8)
    mask[50:56, 40:200] = 255          # tube 1
    mask[60:66, 40:200] = 255          # tube 2, 4 px dark bar between
    mask[130:140, 40:200] = 255        # another lamp 64 px away
    blobs = find_blobs(mask, opening_kernel=3, merge_distance_px=6)
    assert len(blobs) == 2
    assert blobs[0]["bbox"] == (40, 50, 200, 66)
    assert blobs[0]["area"] > 2 * 150 * 4
    assert len(find_blobs(mask, opening_kernel=3, merge_distance_px=0)) == 3
    speck = mask.copy()
    speck[10, 10] = 255                # removed by the opening
    assert len(find_blobs(speck, 3, 6)) == 2


# ------------------------------------------------------------------ PnP
def test_correspondence_shifts(catalogue):
    assert correspondence_shifts(catalogue["model_1"], 4) == [0, 1]
    assert correspondence_shifts(catalogue["model_3"], 4) == [0]


@pytest.mark.parametrize("yaw", [0.0, 35.0, 100.0])
def test_pnp_round_trip_on_projected_emitter(catalogue, yaw):
    model = catalogue["model_1"]
    T_C_O, uv = project_lamp(model, camera_pose(45), lamp_pose(0.4, 4.0, 2.6, yaw))
    img = order_like_emitter(uv)
    assert np.allclose(img, uv)       # a projected emitter is already ordered like one
    T, rms = solve_emitter_pose(model.emitter_corners, uv, CAM)
    assert rms < 1e-4
    assert np.allclose(T[:3, 3], T_C_O[:3, 3], atol=1e-5)
    assert rotation_angle_deg(T[:3, :3], T_C_O[:3, :3]) < 1e-4
    dist, roll, tilt = pose_angles(T)
    assert dist == pytest.approx(np.linalg.norm([0.4, 4.0, 2.6]))
    assert roll == pytest.approx(0.0, abs=1e-4)
    assert tilt == pytest.approx(np.degrees(np.arcsin(2.6 / dist)), abs=1e-4)


def test_stage_on_rendered_lamp_recovers_pose(catalogue):
    model = catalogue["model_1"]
    T_C_O, uv = project_lamp(model, camera_pose(40), lamp_pose(-0.5, 3.5, 2.5, 25))
    df = detect_candidates(render([uv]), CAM, catalogue, dict(DEFAULT_PARAMS))["candidates"]
    assert list(df.columns) == COLUMNS
    assert df["blob_id"].nunique() == 1
    # 2 orderings for each rectangle (model_1, model_2, model_4), 1 for the square
    assert sorted(df["model_id"].value_counts().to_dict().items()) == [
        ("model_1", 2), ("model_2", 2), ("model_3", 1), ("model_4", 2)]
    m1 = df[df["model_id"] == "model_1"]
    best = m1.loc[m1["reproj_px"].idxmin()]
    assert best["kept"] and best["reason"] == ""
    assert not m1.loc[m1["reproj_px"].idxmax(), "kept"]     # the 90°-turned ordering
    corners = np.asarray(json.loads(best["corners_px"]))
    assert corner_error_px(corners, uv, [[0, 1, 2, 3], [2, 3, 0, 1]]) < 1.5
    T = pose_from_row(best)
    assert np.linalg.norm(T[:3, 3] - T_C_O[:3, 3]) < 0.05 * np.linalg.norm(T_C_O[:3, 3])
    assert np.degrees(np.arccos(np.clip(T[:3, 2] @ T_C_O[:3, 2], -1, 1))) < 5.0
    assert (df["hyp_id"] == np.arange(len(df))).all()
    assert df["t_upper"].iloc[0] >= df["t_lower"].iloc[0]
    again = detect_candidates(render([uv]), CAM, catalogue, dict(DEFAULT_PARAMS))["candidates"]
    pd.testing.assert_frame_equal(df, again)


# ------------------------------------------------------------------ filters
def kept_reasons(catalogue, T_W_C, T_W_O, params=None, model_id="model_1"):
    model = catalogue[model_id]
    _, uv = project_lamp(model, T_W_C, T_W_O)
    df = detect_candidates(render([uv]), CAM, catalogue, {**DEFAULT_PARAMS, **(params or {})})["candidates"]
    rows = df[df["model_id"] == model_id]
    best = rows.loc[rows["reproj_px"].idxmin()]
    return bool(best["kept"]), best["reason"].split(";"), best


def test_roll_filter(catalogue):
    kept, _, best = kept_reasons(catalogue, camera_pose(40, 10), lamp_pose(0.3, 3, 2.2))
    assert kept and abs(best["roll_deg"]) == pytest.approx(10, abs=3)
    kept, reasons, best = kept_reasons(catalogue, camera_pose(40, 35), lamp_pose(0.3, 3, 2.2))
    assert not kept and reasons == ["roll"] and abs(best["roll_deg"]) == pytest.approx(35, abs=3)
    # Looking straight up at the lamp, roll is undefined: a rolled camera keeps it.
    kept, _, best = kept_reasons(catalogue, camera_pose(88, 60), lamp_pose(0, 0.1, 2.5))
    assert kept


def test_tilt_filter(catalogue):
    # Lamp seen at 30° elevation (well-conditioned blob): kept with tilt ≈ 30°,
    # rejected once the lower bound is raised above it.
    T_W_C, T_W_O = camera_pose(30), lamp_pose(0.2, 4.0, 4.0 * np.tan(np.radians(30)))
    kept, _, best = kept_reasons(catalogue, T_W_C, T_W_O)
    # A 9 px wide emitter: ±1 px on its width moves the PnP tilt by several degrees.
    assert kept and best["tilt_deg"] == pytest.approx(30, abs=8)
    kept, reasons, _ = kept_reasons(catalogue, T_W_C, T_W_O, {"tilt_min_deg": 45.0})
    assert not kept and reasons == ["tilt"]
    kept, _, best = kept_reasons(catalogue, camera_pose(80), lamp_pose(0, 0.3, 2.0))
    assert kept and best["tilt_deg"] > 75


def test_distance_filter(catalogue):
    T_W_C, T_W_O = camera_pose(40), lamp_pose(0, 3.0, 2.5)
    assert kept_reasons(catalogue, T_W_C, T_W_O)[0]
    kept, reasons, best = kept_reasons(catalogue, T_W_C, T_W_O, {"distance_max_m": 3.0})
    assert not kept and reasons == ["distance"] and best["distance_m"] > 3.0
    kept, reasons, _ = kept_reasons(catalogue, T_W_C, T_W_O, {"distance_min_m": 5.0})
    assert not kept and reasons == ["distance"]


def test_wall_window_and_square_blob_rejected(catalogue):
    # A square window on a wall straight ahead (vertical plane): no rectangle model fits
    # it with a small reprojection error; the square model's pose is a vertical plane
    # facing the camera, i.e. the right tilt but the window is 1 m wide -> reject by reproj?
    # No: the square fits exactly; it must be rejected by distance/tilt only if implausible.
    window = np.array([[280, 200], [280, 280], [360, 280], [360, 200]], float)  # screen-aligned square
    df = detect_candidates(render([window]), CAM, catalogue, dict(DEFAULT_PARAMS))["candidates"]
    rect = df[df["model_id"].isin(["model_1", "model_2", "model_4"])]
    assert len(rect) == 6 and not rect["kept"].any()
    assert rect["reason"].str.contains("reproj").all()
    # A rectangle on a side wall (plane through the camera's x axis direction): |roll| ~ 90°
    model = catalogue["model_1"]
    T_C_O = make_pose(Rotation.from_euler("y", -75, degrees=True).as_matrix(), [0.5, -0.3, 3.0])
    uv = CAM.project(T_C_O, model.emitter_corners)
    df = detect_candidates(render([uv]), CAM, catalogue, dict(DEFAULT_PARAMS))["candidates"]
    m1 = df[df["model_id"] == "model_1"]
    best = m1.loc[m1["reproj_px"].idxmin()]
    assert not best["kept"] and "roll" in best["reason"] and abs(best["roll_deg"]) > 60


def test_filter_reasons_lists_every_failure():
    p = dict(DEFAULT_PARAMS)
    assert filter_reasons(3.0, 0.0, 45.0, 0.5, 2.0, p) == []
    assert filter_reasons(3.0, 0.0, 45.0, 0.5, -2.0, p) == ["behind_camera"]
    assert filter_reasons(30.0, 25.0, 5.0, 9.0, 2.0, p) == ["reproj", "distance", "roll", "tilt"]
    assert filter_reasons(3.0, 0.0, -30.0, 0.5, 2.0, p) == ["tilt"]      # seen from behind
    assert filter_reasons(3.0, 170.0, 45.0, 0.5, 2.0, p) == ["roll"]     # a floor reflection
    assert filter_reasons(3.0, 170.0, 80.0, 0.5, 2.0, p, off_axis=5.0) == []


def test_dark_frame_and_tiny_blob(catalogue):
    img = render([])
    df = detect_candidates(img, CAM, catalogue, dict(DEFAULT_PARAMS))["candidates"]
    assert list(df.columns) == COLUMNS
    assert not df["kept"].any()
    img[100:104, 100:104] = 255       # a 4×4 px speck (≈ 6×6 after the box filter)
    df = detect_candidates(img, CAM, catalogue, {**DEFAULT_PARAMS, "min_blob_area_px": 100})["candidates"]
    tiny = df[(df["bbox_x0"] >= 98) & (df["bbox_x1"] <= 106)]
    assert len(tiny) == 1 and tiny["model_id"].iloc[0] == "" and tiny["reason"].iloc[0] == "area"
    assert tiny["hyp_id"].iloc[0] == -1


# ------------------------------------------------------------------ additions
def test_planar_ambiguity_both_poses_refined(catalogue):
    # A small square seen at a grazing angle: the two planar solutions are mirror
    # images about the line of sight with nearly equal error; the stage keeps the
    # one whose roll passes (the true one), whichever the iterative solve returns.
    model = catalogue["model_3"]
    T_C_O, uv = project_lamp(model, camera_pose(20), lamp_pose(0.4, 6.0, 1.4, 20))
    sols = __import__("lampflow.stages.candidates", fromlist=["x"]).solve_emitter_poses(
        model.emitter_corners, uv, CAM, "planar_lm")
    errs = sorted(rms for _, rms in sols)
    assert len(sols) == 2 and errs[0] < 1e-3 and errs[1] < 1.0   # within pixel noise of each other
    rolls = sorted(abs(pose_angles(T)[1]) for T, _ in sols)
    assert rolls[0] < 1.0 and rolls[1] > 90.0
    df = detect_candidates(render([uv]), CAM, catalogue, dict(DEFAULT_PARAMS))["candidates"]
    row = df[df["model_id"] == "model_3"].iloc[0]
    assert row["kept"] and abs(row["roll_deg"]) < 10
    assert np.degrees(np.arccos(np.clip(pose_from_row(row)[:3, 2] @ T_C_O[:3, 2], -1, 1))) < 10


def test_border_truncation():
    from lampflow.stages.candidates import truncated_by_border
    inside = np.array([[100, 100], [100, 120], [200, 120], [200, 100]], float)
    cut = np.array([[550, 100], [550, 120], [639.5, 121], [639.5, 99]], float)
    corner_touch = np.array([[600, 100], [639.5, 110], [600, 120], [580, 110]], float)
    assert not truncated_by_border(inside, 640, 480, 1.5)
    # a linear lamp leaving the image at its short end keeps its long axis: kept
    assert not truncated_by_border(cut, 640, 480, 1.5)
    # a blob cut along its length (its long side on the border): truncated
    assert truncated_by_border(np.array([[610, 100], [639.5, 100], [639.5, 200], [610, 200]]), 640, 480, 1.5)
    assert truncated_by_border(np.array([[-0.5, 10], [-0.5, 60], [30, 60], [30, 10]]), 640, 480, 1.5)
    # ... but not when the side on the border is its short side
    assert not truncated_by_border(np.array([[-0.5, 10], [-0.5, 30], [40, 30], [40, 10]]), 640, 480, 1.5)
    assert not truncated_by_border(corner_touch, 640, 480, 1.5)
    assert truncated_by_border(np.array([[10, 479.5], [10, 400], [50, 400], [50, 479.5]]), 640, 480, 1.5)


def test_vectorized_pose_columns_match_shared_helper():
    from lampflow.stages.candidates import _fill_pose_columns
    from lampflow.transforms import pose_to_row
    rng = np.random.default_rng(4)
    Ts = [make_pose(Rotation.from_rotvec(rng.normal(0, 2, 3)), rng.normal(0, 3, 3)) for _ in range(20)]
    rows = [{"_T": T} for T in Ts]
    _fill_pose_columns(rows)
    for r, T in zip(rows, Ts):
        ref = pose_to_row(T)
        assert "_T" not in r and all(r[c] == pytest.approx(ref[c], abs=1e-12) for c in ref)


def test_thresholds_with_saturation_spread_below_255():
    # Saturated lamps whose values spread over 246–255 (noise, compression): the
    # smoothed peak is dense at 246–254 but diluted below B_u at 255 itself.
    F_hat = np.full(256, 0.01)
    F_hat[60:121] = 4.0                     # background
    F_hat[246:255] = 1.02
    F_hat[255] = 0.95
    F_hat[240:246] = np.linspace(0.02, 0.9, 6)
    t_lower, t_upper = histogram_thresholds(F_hat, 1.0, 0.015, 11)
    assert t_lower == 121 and 238 <= t_upper <= 241


# ------------------------------------------------------------------ saturated cores (T_P)
def test_peak_threshold_is_the_foot_of_the_rise_into_the_saturation_peak():
    from lampflow.stages.candidates import peak_threshold
    F_hat = np.full(256, 0.01)
    F_hat[60:121] = 4.0                                  # background
    F_hat[180:190] = np.linspace(0.01, 0.2, 10)          # a bump of region (ii): lit housing side
    F_hat[190:200] = np.linspace(0.2, 0.01, 10)
    F_hat[240:246] = np.linspace(0.02, 0.9, 6)           # rise into the saturation peak
    F_hat[246:256] = 0.95
    F_hat[250] += 0.05                                   # noise inside the peak that itself exceeds B_l
    t_lower, t_upper = histogram_thresholds(F_hat, 1.0, 0.015, 11)
    assert t_lower == 121 and 178 <= t_upper <= 181      # the paper's T_U: the first rise
    t_peak = peak_threshold(F_hat, t_lower, 0.015)
    assert 238 <= t_peak <= 241                          # the foot of the rise into the peak
    flat = np.full(256, 0.01)
    flat[60:121] = 4.0
    assert peak_threshold(flat, 121, 0.015) == 121       # nothing rises: T_P = T_L


def test_unsaturated_neighbour_is_not_merged_into_the_lamp(catalogue):
    model = catalogue["model_1"]
    T_C_O, uv = project_lamp(model, camera_pose(40), lamp_pose(-0.5, 3.5, 2.5, 25))
    img = render([uv])
    # a lit, unsaturated housing side (grey 200) running 4 px beside the emitter's long side
    d = uv[1] - uv[0]
    nrm = np.array([-d[1], d[0]]) / np.linalg.norm(d)
    side = np.array([uv[0] + 4 * nrm, uv[1] + 4 * nrm, uv[1] + 12 * nrm, uv[0] + 12 * nrm])
    if Polygon(side).intersects(Polygon(uv)):
        side = np.array([uv[0] - 4 * nrm, uv[1] - 4 * nrm, uv[1] - 12 * nrm, uv[0] - 12 * nrm])
    cv2.fillPoly(img, [np.round(side * 16).astype(np.int32)], 200, cv2.LINE_AA, shift=4)
    df = detect_candidates(img, CAM, catalogue, dict(DEFAULT_PARAMS))["candidates"]
    assert df["t_upper"].iloc[0] < 200                   # the paper's T_U keeps the grey side
    m1 = df[df["model_id"] == "model_1"]
    best = m1.loc[m1["reproj_px"].idxmin()]
    assert best["kept"]
    assert corner_error_px(np.asarray(json.loads(best["corners_px"])), uv) < 1.5
    side_rows = df[df["reason"] == "no_peak"]
    assert len(side_rows) == 1 and side_rows["model_id"].iloc[0] == ""
    # without the saturated-core test the side is merged into the lamp's blob and the fit is wrong
    merged = detect_candidates(img, CAM, catalogue, {**DEFAULT_PARAMS, "require_peak": False})["candidates"]
    assert merged["blob_id"].nunique() == 1
    m1 = merged[merged["model_id"] == "model_1"]
    assert corner_error_px(np.asarray(json.loads(m1.loc[m1["reproj_px"].idxmin(), "corners_px"])), uv) > 2.0


def test_frame_without_a_saturated_source_gives_no_hypothesis(catalogue):
    model = catalogue["model_1"]
    _, uv = project_lamp(model, camera_pose(40), lamp_pose(-0.5, 3.5, 2.5, 25))
    img = render([])
    cv2.fillPoly(img, [np.round(uv * 16).astype(np.int32)], 180, cv2.LINE_AA, shift=4)  # a dull bright patch
    df = detect_candidates(img, CAM, catalogue, dict(DEFAULT_PARAMS))["candidates"]
    assert len(df) and not df["kept"].any() and set(df["reason"]) == {"no_peak"}
    # the paper's thresholds alone would make a lamp of it
    df = detect_candidates(img, CAM, catalogue, {**DEFAULT_PARAMS, "peak_min_level": 0})["candidates"]
    assert df[df["model_id"] == "model_1"]["kept"].any()


def test_relative_reprojection_tolerance(catalogue):
    # a near lamp with one end corner hidden (15 px along its long side): a fixed 3 px
    # tolerance rejects the pose of the slanted polygon; 2 % of its longest side keeps it
    model = catalogue["model_1"]
    T_C_O, uv = project_lamp(model, camera_pose(50), lamp_pose(0.2, 1.6, 1.9, 10))
    longest = max(np.linalg.norm(np.roll(uv, -1, axis=0) - uv, axis=1))
    assert longest > 200
    cut = uv.copy()
    i = int(np.argmin(uv[:, 1]))
    o = max([(i + 1) % 4, (i - 1) % 4], key=lambda x: np.linalg.norm(uv[x] - uv[i]))
    cut[i] = uv[i] + 15.0 * (uv[o] - uv[i]) / np.linalg.norm(uv[o] - uv[i])
    img = render([cut])
    strict = detect_candidates(img, CAM, catalogue, {**DEFAULT_PARAMS, "max_reproj_rel": 0.0})["candidates"]
    loose = detect_candidates(img, CAM, catalogue, {**DEFAULT_PARAMS, "max_reproj_rel": 0.02})["candidates"]
    s1, l1 = strict[strict["model_id"] == "model_1"], loose[loose["model_id"] == "model_1"]
    assert not s1["kept"].any() and s1["reason"].str.contains("reproj").any()
    assert l1["kept"].sum() == 1
    best = l1[l1["kept"]].iloc[0]
    assert 3.0 < best["reproj_px"] < 0.02 * longest
    assert np.linalg.norm(pose_from_row(best)[:3, 3] - T_C_O[:3, 3]) < 0.1 * np.linalg.norm(T_C_O[:3, 3])


# ------------------------------------------------------------------ thin grazing blobs
def test_thin_saturated_band_survives_the_opening():
    # a far lamp at grazing elevation: a diagonal band 2 px wide, saturated
    mask = np.zeros((120, 160), np.uint8)
    cv2.line(mask, (20, 30), (120, 70), 255, 1)
    mask[1:] |= mask[:-1]                         # 1 px wide steps → a band 2 px tall
    peak = mask.copy()
    opened_only = find_blobs(mask, 3, 6, peak, thin_max_width_px=0)
    kept = find_blobs(mask, 3, 6, peak, thin_max_width_px=6)
    n_px = int((mask > 0).sum())
    assert sum(b["area"] for b in opened_only) < 0.5 * n_px       # the 3×3 cross erases most of it
    assert sum(b["area"] for b in kept) > 0.4 * n_px                # contour area of a 2 px band ≈ half its pixels
    assert len(kept) == 1 and kept[0]["bbox"][0] <= 20 and kept[0]["bbox"][2] >= 120
    # the same band without a saturated core is still opened away
    assert sum(b["area"] for b in find_blobs(mask, 3, 6, np.zeros_like(mask), thin_max_width_px=6)) < 0.5 * n_px
    # specks and a short stub (not elongated) are still removed
    speck = np.zeros((60, 60), np.uint8)
    speck[10, 10] = speck[30, 30:32] = 255
    speck[45:47, 40:43] = 255
    assert find_blobs(speck, 3, 6, speck, thin_max_width_px=6) == []


# ------------------------------------------------------------------ sub-pixel corners
def test_refine_polygon_sides_recovers_exact_corners():
    from lampflow.polyfit import refine_polygon_sides
    rng = np.random.default_rng(3)
    c, s = np.cos(np.radians(23)), np.sin(np.radians(23))
    R = np.array([[c, -s], [s, c]])
    true = (np.array([[-40, -8], [40, -8], [40, 8], [-40, 8]], float) @ R.T) + [100.3, 80.7]
    pts, normals = [], []
    for i in range(4):
        a, b = true[i], true[(i + 1) % 4]
        t = np.linspace(0.1, 0.9, 60)[:, None]      # rounded corners: no samples near them
        pts.append(a + t * (b - a) + rng.normal(0, 0.05, (60, 2)))
        d = (b - a) / np.linalg.norm(b - a)
        normals.append(np.tile([-d[1], d[0]], (60, 1)))    # inward for this (counter-clockwise) order
    pts, normals = np.concatenate(pts), np.concatenate(normals)
    start = true + rng.uniform(-0.8, 0.8, true.shape)       # a pixel-quantised fit
    out = refine_polygon_sides(start, pts, normals)
    assert np.abs(out - true).max() < 0.1 < np.abs(start - true).max()
    # normals pointing the wrong way (the other side of a thin blob) are not used
    assert np.allclose(refine_polygon_sides(start, pts, -normals), start)
    # a ragged side (scatter ≫ max_spread_px) keeps its original line
    ragged = pts + rng.normal(0, 1.0, pts.shape)
    assert np.allclose(refine_polygon_sides(start, ragged, normals, max_spread_px=0.35), start)


def test_subpixel_corners_on_a_rendered_emitter(catalogue):
    model = catalogue["model_1"]
    T_W_O = lamp_pose(0.37, 3.1, 2.3, yaw_deg=17)
    _, uv = project_lamp(model, camera_pose(40), T_W_O)
    img = cv2.GaussianBlur(render([uv]), (0, 0), 0.8)        # an edge a bit soft, like a lens
    err = {}
    for on in (False, True):
        df = detect_candidates(img, CAM, catalogue, {**DEFAULT_PARAMS, "subpixel_corners": on})["candidates"]
        row = df[df.model_id == "model_1"].iloc[0]
        err[on] = corner_error_px(np.array(json.loads(row.corners_px)), uv)
    assert err[True] < 0.5 and err[True] < err[False]


# ------------------------------------------------------------------ world frame
def test_world_tilt_and_frame_pose_input(catalogue):
    from lampflow.stages.candidates import camera_rotation_in_world, world_tilt_deg
    model = catalogue["model_1"]
    T_W_C, T_W_O = camera_pose(35, 5), lamp_pose(0.3, 3.0, 2.2, yaw_deg=20)
    _, uv = project_lamp(model, T_W_C, T_W_O)
    img = render([uv])
    poses = pd.DataFrame([dict(zip(["tx", "ty", "tz", "qx", "qy", "qz", "qw"],
                                   list(T_W_C[:3, 3]) + list(Rotation.from_matrix(T_W_C[:3, :3]).as_quat())))])
    # the engine's row gives T_W_D; the extrinsic T_D_C completes T_W_C
    T_D_C = make_pose(Rotation.from_euler("x", 7, degrees=True).as_matrix(), [0.1, 0, 0])
    poses_D = poses.copy()
    T_W_D = T_W_C @ invert(T_D_C)
    poses_D[["qx", "qy", "qz", "qw"]] = Rotation.from_matrix(T_W_D[:3, :3]).as_quat()
    assert np.allclose(camera_rotation_in_world(poses_D, T_D_C), T_W_C[:3, :3])
    assert camera_rotation_in_world(poses.iloc[0:0]) is None and camera_rotation_in_world(None) is None
    with pytest.raises(ValueError):
        camera_rotation_in_world(pd.concat([poses, poses_D]))
    df = detect_candidates(img, CAM, catalogue, dict(DEFAULT_PARAMS), poses_D, T_D_C)["candidates"]
    own = df[df.kept & (df.model_id == "model_1")]
    assert len(own) and (own.world_tilt_deg < 3).all()
    no_pose = detect_candidates(img, CAM, catalogue, dict(DEFAULT_PARAMS))["candidates"]
    assert no_pose.world_tilt_deg.isna().all() and no_pose.kept.any()
    # the same image from a camera pitched 90° further down: the emitter would be a
    # vertical pane (a window, a monitor); the camera-frame filters keep it, this one does not
    T_W_C_down = T_W_C @ make_pose(Rotation.from_euler("x", 90, degrees=True).as_matrix(), [0, 0, 0])
    df = detect_candidates(img, CAM, catalogue, dict(DEFAULT_PARAMS), T_W_C_down)["candidates"]
    m1 = df[df.model_id == "model_1"]
    assert not m1.kept.any() and (m1.reason == "world_tilt").any()
    assert (m1.world_tilt_deg.between(60, 120)).any()
    off = detect_candidates(img, CAM, catalogue, {**DEFAULT_PARAMS, "world_tilt_max_deg": -1.0}, T_W_C_down)["candidates"]
    assert off[off.model_id == "model_1"].kept.any()
    # world_tilt_deg of constructed poses: horizontal facing down 0°, vertical 90°, facing up 180°
    R_W_C = T_W_C[:3, :3]
    for ang in (0.0, 90.0, 180.0):
        R_W_O = Rotation.from_euler("x", 180 - ang, degrees=True).as_matrix()
        assert world_tilt_deg(make_pose(R_W_C.T @ R_W_O, [0, 0, 3]), R_W_C) == pytest.approx(ang, abs=1e-6)
    assert filter_reasons(3.0, 0.0, 45.0, 0.5, 2.0, dict(DEFAULT_PARAMS), world_tilt=25.0) == ["world_tilt"]


def test_gravity_constrained_pnp_on_a_grazing_lamp(catalogue):
    from lampflow.stages.candidates import solve_emitter_poses, solve_horizontal_emitter_pose
    model = catalogue["model_1"]
    T_W_C = camera_pose(5)
    T_W_O = lamp_pose(1.0, 9.0, 9.0 * np.tan(np.radians(11)), yaw_deg=30)   # 11° elevation, 9 m
    T_true, uv = project_lamp(model, T_W_C, T_W_O)
    R_W_C = T_W_C[:3, :3]
    T, rms = solve_horizontal_emitter_pose(model.emitter_corners, uv, CAM, R_W_C)
    assert rms < 1e-6 and np.allclose(T, T_true, atol=1e-6)                  # exact round trip
    rng = np.random.default_rng(5)
    err_g, err_u = [], []
    d_true = np.linalg.norm(T_true[:3, 3])
    for _ in range(20):
        noisy = uv + rng.normal(0, 0.4, uv.shape)                            # pixel-level corner noise
        T, _ = solve_horizontal_emitter_pose(model.emitter_corners, noisy, CAM, R_W_C)
        err_g.append(np.linalg.norm(T[:3, 3] - T_true[:3, 3]) / d_true)
        Tu = min(solve_emitter_poses(model.emitter_corners, noisy, CAM), key=lambda s: s[1])[0]
        err_u.append(np.linalg.norm(Tu[:3, 3] - T_true[:3, 3]) / d_true)   # the better-fitting planar pose
    # 4 unknowns instead of 6: the same corner noise moves the pose less than half as much
    assert np.median(err_g) < 0.02 and np.median(err_g) < 0.6 * np.median(err_u)
    # a ray below the horizon: no horizontal-ceiling solution
    assert solve_horizontal_emitter_pose(model.emitter_corners, uv, CAM,
                                         (T_W_C @ make_pose(Rotation.from_euler("x", -60, degrees=True).as_matrix(),
                                                            [0, 0, 0]))[:3, :3]) is None


# ------------------------------------------------------------------ louvred luminaire (model_4)
from lampflow import render as lf_render                                   # noqa: E402
from lampflow.stages.candidates import emitter_recess_m, louvre_groups    # noqa: E402
from test_tensors import CAMERA as CAM800, lamp_pose as lamp_pose_C        # noqa: E402

REFLECTOR_Z = -0.04     # catalogue/meshes/model_4.obj: the reflector 40 mm up the louvred cavity


def render_recessed(lamps, camera=CAM800, seed=0):
    """Greyscale frame of ``[(LampModel, T_C_O), …]`` as the synth draws them: the lit
    surface is the emitter polygon on its emissive plane (z_O = 0 for a diffuser, the
    reflector at ``REFLECTOR_Z`` for model_4), so the louvre blades and cavity walls in
    front of it are grey housing (numpy z-buffer, flat shading, slight blur and noise)."""
    verts, faces, shade, base = [], [], [], 0
    light = np.array([0.3, -0.5, -0.8]) / np.linalg.norm([0.3, -0.5, -0.8])
    for model, T_C_O in lamps:
        m = model.mesh
        z_e = REFLECTOR_Z if model.id == "model_4" else 0.0
        verts.append(m.vertices @ T_C_O[:3, :3].T + T_C_O[:3, 3])
        faces.append(m.faces + base)
        base += len(m.vertices)
        s = 40 + 90 * np.abs((m.face_normals @ T_C_O[:3, :3].T) @ light)    # housing darker than the ceiling's bright end
        c, ec = m.triangles_center, np.abs(np.asarray(model.emitter_corners))
        emit = ((np.abs(c[:, 2] - z_e) < 0.003) & (m.face_normals[:, 2] > 0.5)
                & (np.abs(c[:, 0]) <= ec[:, 0].max() + 1e-6) & (np.abs(c[:, 1]) <= ec[:, 1].max() + 1e-6))
        s[emit] = 252
        shade.append(s)
    depth, fidx = lf_render.zbuffer(np.vstack(verts), np.vstack(faces), camera, np.eye(4))
    shade = np.concatenate(shade)
    img = np.full(depth.shape, 120.0)
    img[fidx >= 0] = shade[fidx[fidx >= 0]]
    img = cv2.GaussianBlur(img, (0, 0), 0.8) + np.random.default_rng(seed).normal(0, 2.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_emitter_recess_from_the_catalogue_mesh(catalogue):
    assert emitter_recess_m(catalogue["model_4"]) == pytest.approx(-REFLECTOR_Z, abs=0.002)
    for mid in ("model_1", "model_2", "model_3"):          # diffusers on the opening
        assert emitter_recess_m(catalogue[mid]) < 0.002


# upright camera below-and-aside of a model_4 at 2.5 m (lamp x = world x): 1.8–2.3 m away,
# 44–51° elevation, looking partly along the lamp, so the blades cut the reflector into cells
LOUVRE_VIEWS = [[1.2, -1.0, 0.8], [-0.9, 1.4, 0.9], [-1.0, -0.5, 1.1], [0.9, 0.9, 1.2], [0.6, -1.2, 1.0]]


@pytest.mark.parametrize("cam_W", LOUVRE_VIEWS)
def test_louvred_model_4_gives_one_blob_with_its_opening(catalogue, cam_W):
    model = catalogue["model_4"]
    T_true = lamp_pose_C(cam_W)
    img = render_recessed([(model, T_true)])
    gt = CAM800.project(T_true, model.emitter_corners)
    old = detect_candidates(img, CAM800, catalogue, {"louvre_merge": False, "recessed_emitters": False})["candidates"]
    df = detect_candidates(img, CAM800, catalogue, {})["candidates"]
    big = lambda d: d[d.blob_area_px >= DEFAULT_PARAMS["min_blob_area_px"]].blob_id.nunique()   # noqa: E731
    assert big(old) >= 6                               # the cells, each its own blob (issue 5)
    assert big(df) == 1
    own = df[df.kept & (df.model_id == "model_4")]
    assert len(own)
    err = [corner_error_px(np.array(json.loads(c)), gt) for c in own.corners_px]
    # the row's corners are the opening projected by the pose fitted to the lit outline
    assert min(err) < 3.0
    T = pose_from_row(own.iloc[int(np.argmin(err))])
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.05 * np.linalg.norm(T_true[:3, 3])
    # the hull of the cells alone is short of the opening by the parallax of the 40 mm recess
    hull = df[df.model_id == "model_1"]
    assert min(corner_error_px(np.array(json.loads(c)), gt) for c in hull.corners_px) > 2 * min(err)


def test_two_lamps_close_together_stay_two_blobs(catalogue):
    cam_W = [-1.6, 0.6, 1.0]        # between the rows, looking along the lamps: the cells show
    look = [0.2, 0.6, 2.5]
    m4, m1 = catalogue["model_4"], catalogue["model_1"]
    scenes = {
        # two louvred lamps side by side, 1.2 m apart (demo rows; lab rows: 1.6 m)
        "side_by_side": [(m4, lamp_pose_C(cam_W, lamp_W=[0.0, 0.0, 2.5], look_at=look)),
                         (m4, lamp_pose_C(cam_W, lamp_W=[0.0, 1.2, 2.5], look_at=look))],
        # two diffuser lamps end to end, 0.3 m between their ends
        "end_to_end": [(m1, lamp_pose_C(cam_W, lamp_W=[0.0, 0.0, 2.5], look_at=look)),
                       (m1, lamp_pose_C(cam_W, lamp_W=[1.61, 0.0, 2.5], look_at=look))],
    }
    for name, lamps in scenes.items():
        img = render_recessed(lamps)
        df = detect_candidates(img, CAM800, catalogue, {})["candidates"]
        big = df[df.blob_area_px >= DEFAULT_PARAMS["min_blob_area_px"]]
        assert big.blob_id.nunique() == 2, name
        for model, T in lamps:
            gt = CAM800.project(T, model.emitter_corners)
            own = df[df.kept & (df.model_id == model.id)]
            assert min(corner_error_px(np.array(json.loads(c)), gt) for c in own.corners_px) < 3.0, name


def test_louvre_groups_pairs_cells_not_lamps():
    def rect(x0, y0, x1, y1):
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.int32).reshape(-1, 1, 2)
    cells = [rect(40 + 14 * i, 50, 48 + 14 * i, 80) for i in range(6)]     # 9×31 px cells, 5 px blades
    pairs = louvre_groups(cells, [True] * 6)
    assert {(i, i + 1) for i in range(5)} <= set(pairs)
    assert louvre_groups(cells, [False] * 6) == []                         # no saturated core: not a cell
    bars = [rect(40, 50, 240, 60), rect(40, 110, 240, 120)]                # parallel lamps, gap 5× width
    assert louvre_groups(bars, [True, True]) == []
    row = [rect(40, 50, 140, 60), rect(150, 50, 250, 60)]                  # end to end, 9 px apart
    assert louvre_groups(row, [True, True]) == []
    uneven = [rect(40, 50, 48, 80), rect(54, 60, 62, 70)]                  # not aligned / not equal width
    assert louvre_groups(uneven, [True, True]) == []


def rendered_model_4_view(catalogue, el_az, d: float = 1.5):
    """(model_4, its T_C_O, the rendered frame) with the camera ``d`` m from the lamp at
    (elevation, azimuth from the lamp's long axis) degrees."""
    model = catalogue["model_4"]
    el, az = np.radians(el_az)
    cam_W = [-d * np.cos(el) * np.cos(az), d * np.cos(el) * np.sin(az), 2.5 - d * np.sin(el)]
    T_true = lamp_pose_C(cam_W)
    return model, T_true, render_recessed([(model, T_true)])


# camera 1.5 m from a model_4 at (elevation, azimuth from the lamp's long axis) deg, a few
# degrees above the louvre's cut-off: the last cell before the frame wall is a 1–2 px sliver
# of lit reflector (the r40 route's frames 10, 102, 105, 221: 13 accepted false lamps)
SLIVER_VIEWS = [(26.0, 0.0), (28.0, 15.0), (32.0, 15.0)]


@pytest.mark.parametrize("el_az", SLIVER_VIEWS)
def test_louvre_end_sliver_joins_its_chain_not_a_far_lamp(catalogue, el_az):
    from shapely.geometry import Polygon
    d = 1.5
    model, T_true, img = rendered_model_4_view(catalogue, el_az, d)
    opening = Polygon(CAM800.project(T_true, model.emitter_corners)).buffer(2.0)

    def blobs_and_far(params):
        df = detect_candidates(img, CAM800, catalogue, params)["candidates"]
        big = df[df.blob_area_px >= DEFAULT_PARAMS["min_blob_area_px"]]
        far = big[big.kept & (big.distance_m > 1.5 * d)]
        return big, far

    # without the step the sliver is a blob of its own, fitted as a lamp 6–13 m away
    old, old_far = blobs_and_far({"louvre_end_gap_tol": 0.0})
    assert old.blob_id.nunique() == 2 and len(old_far)
    new, new_far = blobs_and_far({})
    assert new.blob_id.nunique() == 1 and len(new_far) == 0
    # the one blob is the chain of cells the old code found, inside the lamp's opening
    for col in ("bbox_x0", "bbox_y0", "bbox_x1", "bbox_y1", "blob_area_px"):
        assert new[col].iloc[0] == old[old.blob_area_px == old.blob_area_px.max()][col].iloc[0]
    hull = Polygon(json.loads(new[new.model_id == "model_1"].corners_px.iloc[0]))     # the blob's fitted quad
    assert hull.intersection(opening).area >= 0.95 * hull.area


def test_louvre_cells_cut_by_the_image_border_pair_but_lamps_do_not():
    def quad(pts):
        return np.array(pts, np.int32).reshape(-1, 1, 2)
    # skewed cells (5 px thick, 19 px pitch) running into the right border of a 640×480 frame,
    # cut to 17–56 px as on the r40 route (frame 493): unequal, so the plain alignment fails
    cells = [quad([[622 - 13 * i, 280 + 19 * i], [639, 280 + 19 * i], [639, 285 + 19 * i],
                   [622 - 13 * i, 285 + 19 * i]]) for i in range(4)]
    assert set(louvre_groups(cells, [True] * 4)) == {(2, 3)}
    clip = {"border_clip": 0.3, "shape": (480, 640)}
    assert set(louvre_groups(cells, [True] * 4, **clip)) == {(0, 1), (1, 2), (2, 3)}
    # ... joining the chain that (2, 3) starts; two cut contours alone start none (two lamps of
    # a row at grazing view, one cut by the border: benchmark office s202 frame 19)
    assert louvre_groups(cells[:2], [True] * 2, **clip) == []
    # the same cells 10 px inside the frame are not cut: only the plain test
    assert set(louvre_groups([c - [10, 0] for c in cells], [True] * 4, **clip)) == {(2, 3)}
    # a lamp's band and a lit patch at the border (frame 333), a lamp's blob cut by the border
    # beside a lamp (frame 259): not cells
    band, patch = quad([[380, 100], [639, 100], [639, 140], [380, 140]]), quad([[560, 200], [639, 200], [639, 300], [560, 300]])
    assert louvre_groups([band, patch], [True, True], **clip) == []
    cut_lamp, lamp = quad([[0, 84], [242, 84], [242, 130], [0, 130]]), quad([[330, 60], [410, 60], [410, 237], [330, 237]])
    assert louvre_groups([cut_lamp, lamp], [True, True], **clip) == []


# ------------------------------------------------------------------ thin far lamps, lamps cut by the border
def render_exposed(polys_px, gain=600.0, blur_px=1.0, shape=(480, 640), seed=0):
    """Noisy frame (grey 70 ± 8) with over-exposed emitters (``gain`` × coverage, 4×4 supersampled),
    blurred by ``blur_px`` (optics) before the sensor clips at 255, as the synth's camera does."""
    s = 4
    cov = np.zeros((shape[0] * s, shape[1] * s), np.float32)
    for poly in polys_px:
        cv2.fillPoly(cov, [np.round((np.asarray(poly) * s + (s - 1) / 2) * 16).astype(np.int32)], 1.0,
                     cv2.LINE_AA, shift=4)
    cov = cv2.resize(cov, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    img = np.random.default_rng(seed).normal(70, 8, shape) + gain * cov
    return np.clip(cv2.GaussianBlur(img, (0, 0), blur_px), 0, 255).astype(np.uint8)


def test_thin_far_lamp_is_outlined_at_the_edge_level(catalogue):
    # model_1 at 9.5 m, 10.5° elevation: a band ~5 px tall whose blurred crest is all that
    # passes T_U; a near lamp gives the frame its saturation peak, as in a survey
    model = catalogue["model_1"]
    T_W_C = camera_pose(5)
    el, d = np.radians(10.5), 9.5
    T_C_O, uv = project_lamp(model, T_W_C, lamp_pose(-1.0, d * np.cos(el), d * np.sin(el), yaw_deg=20))
    _, uv_near = project_lamp(model, T_W_C, lamp_pose(0.3, 2.0, 1.0))
    frame = render_exposed([uv, uv_near])

    def far_rows(params):
        df = detect_candidates(frame, CAM, catalogue, {**DEFAULT_PARAMS, **params}, T_W_C)["candidates"]
        return df[(df["bbox_x0"] < uv[:, 0].max()) & (df["bbox_x1"] > uv[:, 0].min())
                  & (df["bbox_y1"] > uv[:, 1].min() - 3) & (df["bbox_y0"] < uv[:, 1].max() + 3)]

    before = far_rows({"thin_outline_max_width_px": 0.0})
    assert len(before) == 1 and before["reason"].iloc[0] == "area"      # the crest alone: < 20 px²
    rows = far_rows({})
    assert rows["blob_id"].nunique() == 1 and rows["blob_area_px"].iloc[0] > 100
    kept = rows[rows["kept"] & (rows["model_id"] == "model_1")]
    assert len(kept) == 1
    T = pose_from_row(kept.iloc[0])
    assert np.linalg.norm(T[:3, 3] - T_C_O[:3, 3]) < 0.08 * np.linalg.norm(T_C_O[:3, 3])
    corners = np.asarray(json.loads(kept["corners_px"].iloc[0]))
    assert corner_error_px(corners, uv, [[0, 1, 2, 3], [2, 3, 0, 1]]) < 1.5


def test_thin_outline_keeps_to_the_crest():
    from lampflow.stages.candidates import thin_blob_outline
    # a horizontal band: Gaussian profile (σ 1.2 px) peaking at 250 over a background of 60
    yy, xx = np.mgrid[0:60, 0:120].astype(float)
    band = (xx > 20) & (xx < 100)
    smooth = 60 + 190 * np.exp(-0.5 * ((yy - 30) / 1.2) ** 2) * band
    mask = np.where(smooth >= 242, 255, 0).astype(np.uint8)
    blobs = find_blobs(mask, 1, 6)
    assert len(blobs) == 1
    loops = thin_blob_outline(blobs[0], smooth, mask, 241.5, 0.8, 6.0, 6.0)
    assert loops is not None and len(loops) == 1
    ys = loops[0][:, 1]
    # above T_U only row 30 (a 1 px crest); the level ≈ 0.8 of the way up from the background
    # crosses the profile 1.5–1.8 px apart (1.72 px on the Gaussian, 1.55 px linearly
    # interpolated between the pixel samples, as marching squares does)
    assert 1.45 < ys.max() - ys.min() < 1.85
    assert Polygon(loops[0]).area > 1.4 * blobs[0]["area"]
    # a dimmer lit area (grey 215, above the level, below T_U) joined to the band: not the crest
    joined = smooth.copy()
    joined[31:50, 40:80] = np.maximum(joined[31:50, 40:80], 215)
    assert thin_blob_outline(blobs[0], joined, mask, 241.5, 0.8, 6.0, 6.0) is None
    # a wide blob keeps its outline
    wide = np.where((yy > 10) & (yy < 40) & band, 250.0, 60.0)
    wmask = np.where(wide >= 242, 255, 0).astype(np.uint8)
    assert thin_blob_outline(find_blobs(wmask, 1, 6)[0], wide, wmask, 241.5, 0.8, 6.0, 6.0) is None


def test_thin_outline_only_for_elongated_bands():
    """A louvre cell (a short 2:1 lit patch, demo frame 0: cells 13x9 px) is not a far lamp's band:
    outlined at the edge level it grew into a 'lamp' 12-15 m away (7 false fused lamps on the demo)."""
    from lampflow.stages.candidates import DEFAULT_PARAMS as P, thin_blob_outline
    yy, xx = np.mgrid[0:60, 0:120].astype(float)

    def blob_of(x0, x1):
        smooth = 60 + 190 * np.exp(-0.5 * ((yy - 30) / 1.2) ** 2) * ((xx > x0) & (xx < x1))
        mask = np.where(smooth >= 242, 255, 0).astype(np.uint8)
        blobs = find_blobs(mask, 1, 6)
        assert len(blobs) == 1
        return blobs[0], smooth, mask

    aspect = float(P["thin_outline_min_aspect"])
    assert aspect > 2.5
    cell = blob_of(50, 53)            # crest 2 px long, 1 px tall (a louvre cell is ~2:1)
    band = blob_of(20, 100)           # a far lamp's band
    assert thin_blob_outline(*cell, 241.5, 0.8, 10.0, 6.0, min_aspect=aspect) is None
    assert thin_blob_outline(*cell, 241.5, 0.8, 10.0, 6.0, min_aspect=0.0) is not None
    assert thin_blob_outline(*band, 241.5, 0.8, 10.0, 6.0, min_aspect=aspect) is not None


def test_lamp_cut_by_the_border_is_found_with_its_pose(catalogue):
    from lampflow.stages.candidates import border_cut_corners, solve_horizontal_emitter_pose
    model = catalogue["model_2"]
    T_W_C = camera_pose(30)
    # model_2 at 1.6 m, its end out of the image on the left (≈ 8 % of it)
    T_C_O, uv = project_lamp(model, T_W_C, lamp_pose(-0.76, 1.3, 0.9, yaw_deg=15))
    inside = Polygon(uv).intersection(Polygon([(-0.5, -0.5), (639.5, -0.5), (639.5, 479.5), (-0.5, 479.5)]))
    assert 0.85 < inside.area / Polygon(uv).area < 0.97
    frame = render([uv])
    df = detect_candidates(frame, CAM, catalogue, dict(DEFAULT_PARAMS), T_W_C)["candidates"]
    kept = df[df["kept"] & (df["model_id"] == "model_2")]
    assert len(kept) == 1
    T = pose_from_row(kept.iloc[0])
    assert np.linalg.norm(T[:3, 3] - T_C_O[:3, 3]) < 0.05 * np.linalg.norm(T_C_O[:3, 3])
    # the emitter as the pose projects it runs on beyond the border (as far off as the pose:
    # 3.6 % of its 190 px; the same lamp whole in view gets 3.2 %)
    proj = CAM.project(T, model.emitter_corners)
    assert corner_error_px(proj, uv, [[0, 1, 2, 3], [2, 3, 0, 1]]) < 5.0 and proj[:, 0].min() < -15
    # without the border-aware fit the shortened polygon gives a pose 15 % off
    old = detect_candidates(frame, CAM, catalogue, {**DEFAULT_PARAMS, "border_pnp": False}, T_W_C)["candidates"]
    for _, r in old[old["kept"] & (old["model_id"] == "model_2")].iterrows():
        assert np.linalg.norm(pose_from_row(r)[:3, 3] - T_C_O[:3, 3]) > 0.1 * np.linalg.norm(T_C_O[:3, 3])
    # the longer model_1 fits the visible part too, but would lie mostly out of view: rejected
    m1 = df[df["model_id"] == "model_1"]
    assert not m1["kept"].any()
    fits = m1[m1["reproj_px"] < 1.0]
    assert len(fits) and (fits["reason"] == "border_cut").all()
    # the cut corners and the constrained fit on the exact visible polygon
    vis = np.asarray(inside.exterior.coords)[:-1]
    poly = fit_polygon_like_stage(vis)
    cut = border_cut_corners(poly, 640, 480, 1.5)
    assert cut.sum() == 2
    sols = [solve_horizontal_emitter_pose(model.emitter_corners, np.roll(poly, -s, axis=0), CAM, T_W_C[:3, :3],
                                          cut=np.roll(cut, -s)) for s in range(4)]
    T_best, rms = min(sols, key=lambda g: g[1])
    assert rms < 0.05 and np.allclose(T_best[:3, 3], T_C_O[:3, 3], atol=1e-3)


def fit_polygon_like_stage(points):
    from lampflow.polyfit import fit_polygon
    return order_like_emitter(fit_polygon(points, 4))


def _cover(poly, shape=(480, 640), s=4):
    """Anti-aliased coverage (0…1) of a polygon (px), 4×4 supersampled as :func:`render_exposed`."""
    cov = np.zeros((shape[0] * s, shape[1] * s), np.float32)
    cv2.fillPoly(cov, [np.round((np.asarray(poly) * s + (s - 1) / 2) * 16).astype(np.int32)], 1.0,
                 cv2.LINE_AA, shift=4)
    return cv2.resize(cov, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)


def test_lamp_in_a_lit_ceiling_panel_is_split_from_it(catalogue):
    # demo seed 303 frames 87-95: lit ceiling panels (grey 150-220, spread over many levels)
    # put a bump in region ii, T_U falls to ~147 and the lamp's blob was the whole panel
    from lampflow.stages.candidates import bright_mask
    model = catalogue["model_2"]
    T_W_C = camera_pose(30)
    T_W_O = lamp_pose(0.2, 2.4, 1.1, yaw_deg=10)
    T_C_O, uv = project_lamp(model, T_W_C, T_W_O)
    panel_O = np.array([[-0.8, -0.45, 0], [0.8, -0.45, 0], [0.8, 0.45, 0], [-0.8, 0.45, 0]])
    panel = CAM.project(invert(T_W_C) @ T_W_O, panel_O)        # a 1.6 × 0.9 m panel around the lamp
    shade = 75 + 70 * np.linspace(0, 1, 640)[None, :]           # lit unevenly: 145-215 over the frame
    img = np.random.default_rng(0).normal(70, 8, (480, 640)) + shade * _cover(panel) + 600 * _cover(uv)
    frame = np.clip(cv2.GaussianBlur(img, (0, 0), 1.0), 0, 255).astype(np.uint8)
    _, _, _, t_upper, t_peak = bright_mask(frame, 3, 11, 1.0, 0.015, 230)
    assert t_upper < 200 and t_peak >= 245

    def lamp_rows(params):
        return detect_candidates(frame, CAM, catalogue, {**DEFAULT_PARAMS, **params}, T_W_C)["candidates"]

    old = lamp_rows({"core_split": False})
    assert old["blob_area_px"].max() > 10 * Polygon(uv).area        # the panel and the lamp, one blob
    assert not (old["kept"] & (old["model_id"] == "model_2")).any()
    df = lamp_rows({})
    assert df["blob_area_px"].max() < 1.2 * Polygon(uv).area
    kept = df[df["kept"]]
    assert len(kept) == 1 and kept["model_id"].iloc[0] == "model_2"
    T = pose_from_row(kept.iloc[0])
    assert np.linalg.norm(T[:3, 3] - T_C_O[:3, 3]) < 0.05 * np.linalg.norm(T_C_O[:3, 3])
    assert corner_error_px(np.asarray(json.loads(kept["corners_px"].iloc[0])), uv, [[0, 1, 2, 3], [2, 3, 0, 1]]) < 2.5


def test_lamp_with_a_hidden_corner_gets_the_polygon_that_fits(catalogue):
    # demo seed 303 frames 8-15: a model_3 at 4 m whose side corner is hidden; Algorithm 1's
    # cheapest last move makes a spike of another corner and no PnP pose fits (5-7 px)
    from shapely.geometry import box as sbox
    model = catalogue["model_3"]
    T_W_C = camera_pose(15)
    el, d = np.radians(18.5), 4.0
    T_C_O, uv = project_lamp(model, T_W_C, lamp_pose(0.0, d * np.cos(el), d * np.sin(el), yaw_deg=55))
    P = Polygon(uv)
    x0, _, x1, _ = P.bounds
    seen = P.intersection(sbox(x0 + 0.2 * (x1 - x0), -1e3, 1e4, 1e4))     # an occluder's edge cuts the left corner
    assert 0.9 < seen.area / P.area < 0.95                                 # eligible: ≥ 90 % visible
    _, uv_near = project_lamp(catalogue["model_1"], T_W_C, lamp_pose(0.3, 2.0, 1.0))
    frame = render_exposed([np.asarray(seen.exterior.coords)[:-1], uv_near])

    def own(params):
        df = detect_candidates(frame, CAM, catalogue, {**DEFAULT_PARAMS, **params}, T_W_C)["candidates"]
        return df[(df["bbox_x0"] < uv[:, 0].max()) & (df["bbox_x1"] > uv[:, 0].min())
                  & (df["bbox_y0"] < uv[:, 1].max()) & (df["bbox_y1"] > uv[:, 1].min())]

    # the frame is flat polygons without the lamps' bezels, so no lip correction (refine_lip_pose)
    old = own({"polygon_alt_ratio": 0.0, "lip_emitters": False})
    assert not old["kept"].any() and old["reason"].str.contains("reproj").any()
    rows = own({"lip_emitters": False})
    kept = rows[rows["kept"] & (rows["model_id"] == "model_3")]
    assert len(kept) == 1
    T = pose_from_row(kept.iloc[0])
    assert np.linalg.norm(T[:3, 3] - T_C_O[:3, 3]) < 0.05 * np.linalg.norm(T_C_O[:3, 3])
    corners = np.asarray(json.loads(kept["corners_px"].iloc[0]))
    assert corner_error_px(corners, uv, [[0, 1, 2, 3], [1, 2, 3, 0], [2, 3, 0, 1], [3, 0, 1, 2]]) < 1.5


def test_fast_paths_equal_the_library_calls(catalogue):
    # issue 10: the stage's shortcuts must give the same numbers as the calls they replace
    import contourpy
    from scipy.optimize import least_squares
    from lampflow.stages.candidates import _corners_json, _iso_lines, _lm, solve_horizontal_emitter_pose
    rng = np.random.default_rng(3)
    for _ in range(50):
        p = rng.normal(size=(4, 2)) * 10.0 ** rng.integers(-2, 4)
        assert _corners_json(p) == json.dumps([[round(float(u), 3), round(float(v), 3)] for u, v in p])
    z = cv2.GaussianBlur(rng.uniform(0, 255, (40, 60)), (0, 0), 2.0)
    a = _iso_lines(z, 128.0)
    b = contourpy.contour_generator(z=z, line_type=contourpy.LineType.Separate).lines(128.0)
    assert len(a) == len(b) > 0 and all(np.array_equal(u, v) for u, v in zip(a, b))
    # the horizontal-emitter LM on a noisy grazing model_1 (its residuals and Jacobian)
    model = catalogue["model_1"]
    T_W_C = camera_pose(10)
    _, uv = project_lamp(model, T_W_C, lamp_pose(0.5, 8.0, 1.6, yaw_deg=30))
    uv = uv + rng.normal(0, 0.5, uv.shape)
    fun = lambda x: np.array([x[0] - 1.0, 10 * (x[1] - x[0] ** 2), x[2] * x[3] - 0.5, np.sin(x[3])])  # noqa: E731
    jac = lambda x: np.array([[1, 0, 0, 0], [-20 * x[0], 10, 0, 0], [0, 0, x[3], x[2]],  # noqa: E731
                              [0, 0, 0, np.cos(x[3])]], float)
    x0, sc = np.array([-1.2, 1.0, 0.3, 0.7]), np.array([0.1, 0.5, 0.5, 0.5])
    ref = least_squares(fun, x0, jac=jac, method="lm", x_scale=sc, max_nfev=40).x
    assert np.array_equal(_lm(fun, x0, jac, sc, 40), ref)
    T, rms = solve_horizontal_emitter_pose(model.emitter_corners, uv, CAM, T_W_C[:3, :3])
    assert np.isfinite(rms) and rms < 2.0


# ------------------------------------------------------------------ bezel lip (issue 5)
def render_glaring(model, T_C_O, camera=CAM800, over=10.0, glare=0.12, ss=3, seed=0):
    """Frame of one lamp drawn from its catalogue mesh, the bezel lip in front of the emitter's rim
    included (numpy z-buffer, ``ss``× supersampled and area-averaged: anti-aliased edges). The
    emitter's radiance is ``over``× the sensor's saturation, with a lens' veiling glare: ``glare``
    × the excess over saturation, blurred (σ 2 px), is added before the sensor clips (as the
    synth's bloom does); then sensor blur (σ 0.6 px) and noise."""
    K = camera.K.copy()
    K[:2, :2] *= ss
    K[:2, 2] = (K[:2, 2] + 0.5) * ss - 0.5          # pixel centres of the fine grid
    fine = Camera(K=K, width=camera.width * ss, height=camera.height * ss)
    m = model.mesh
    light = np.array([0.3, -0.5, -0.8]) / np.linalg.norm([0.3, -0.5, -0.8])
    s = (40 + 90 * np.abs((m.face_normals @ T_C_O[:3, :3].T) @ light)) / 255.0
    c, ec = m.triangles_center, np.abs(np.asarray(model.emitter_corners))
    emit = ((np.abs(c[:, 2]) < 0.003) & (m.face_normals[:, 2] > 0.5)
            & (np.abs(c[:, 0]) <= ec[:, 0].max() + 1e-6) & (np.abs(c[:, 1]) <= ec[:, 1].max() + 1e-6))
    s[emit] = over
    _, fidx = lf_render.zbuffer(np.asarray(m.vertices), np.asarray(m.faces), fine, T_C_O)
    rad = np.full(fidx.shape, 120 / 255.0, np.float32)
    rad[fidx >= 0] = s[fidx[fidx >= 0]]
    rad = cv2.resize(rad, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    rad = rad + glare * cv2.GaussianBlur(np.maximum(rad - 1.0, 0), (0, 0), 2.0)
    img = cv2.GaussianBlur(np.clip(rad, 0, 1) * 255.0, (0, 0), 0.6)
    img = img + np.random.default_rng(seed).normal(0, 2.0, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def test_emitter_lip_from_the_catalogue_mesh(catalogue):
    from lampflow.stages.candidates import emitter_lip_m
    # scripts/make_catalogue_meshes.py: a 6 mm bezel ring below models 1-2's opening, 4 mm below model_3's
    assert emitter_lip_m(catalogue["model_1"]) == pytest.approx(0.006, abs=1e-6)
    assert emitter_lip_m(catalogue["model_2"]) == pytest.approx(0.006, abs=1e-6)
    assert emitter_lip_m(catalogue["model_3"]) == pytest.approx(0.004, abs=1e-6)


@pytest.mark.parametrize("model_id,cam_W", [("model_3", [0.8, -1.3, 1.1]), ("model_2", [-1.2, 0.9, 0.9])])
def test_lip_correction_on_a_glaring_emitter_behind_its_bezel(catalogue, model_id, cam_W):
    # the lip hides the rim on the sides the camera is beyond (0.5-1 px here), the other sides are
    # seen to the emitter's edge: without the correction those sides are short, with it all fit
    from lampflow.stages.candidates import lip_emitter_corners
    model = catalogue[model_id]
    T_true = lamp_pose_C(cam_W)
    gt = CAM800.project(T_true, model.emitter_corners)
    img = render_glaring(model, T_true)

    def own(params):
        df = detect_candidates(img, CAM800, catalogue, params)["candidates"]
        rows = df[df.kept & (df.model_id == model_id)]
        assert len(rows)
        errs = [corner_error_px(np.array(json.loads(c)), gt) for c in rows.corners_px]
        return min(errs), pose_from_row(rows.iloc[int(np.argmin(errs))])

    err_old, T_old = own({"lip_emitters": False})
    err_new, T_new = own({"lip_emitters": True})
    assert err_old > 0.45 and err_new < 0.3 and err_new < 0.5 * err_old
    d_true = np.linalg.norm(T_true[:3, 3])
    assert abs(np.linalg.norm(T_new[:3, 3]) - d_true) < abs(np.linalg.norm(T_old[:3, 3]) - d_true) + 0.005
    # the correction moves only the corners of the sides the camera is beyond (outwards)
    shift = lip_emitter_corners(T_true, np.asarray(model.emitter_corners, float), gt,
                                emitter_lip_m_of(catalogue, model_id), CAM800) - gt
    c_O = invert(T_true)[:3, 3]
    ec = np.asarray(model.emitter_corners, float)
    beyond = [bool(np.all(c_O[:2] * np.sign(ec[j, :2]) > np.abs(ec[j, :2]))) for j in range(4)]
    alone = [bool(np.all(c_O[:2] * np.sign(ec[j, :2]) < np.abs(ec[j, :2]))) for j in range(4)]
    norms = np.linalg.norm(shift, axis=1)
    assert all(n > 0.3 for n, b in zip(norms, beyond) if b)       # both sides hidden: the corner moves
    assert all(n < 1e-9 for n, a in zip(norms, alone) if a)       # no side hidden: it stays


def emitter_lip_m_of(catalogue, model_id):
    from lampflow.stages.candidates import emitter_lip_m
    return emitter_lip_m(catalogue[model_id])


def test_issue10_fast_paths_of_the_hot_functions_equal_their_references(catalogue):
    # issue 10 (s7d): the faster forms of the stage's hot functions give the numbers of the code
    # they replaced (kept here as the reference), on the inputs the stage gives them
    from scipy.optimize import least_squares
    from lampflow.stages.candidates import (_convex_inside_fraction, _lm_2point, _pose, _recessed_outline_fn,
                                            _roll_rows, camera_rotation_in_world, inside_fraction,
                                            recessed_outline_px, reprojection_rms, thin_saturated_components)
    rng = np.random.default_rng(10)
    # np.roll by concatenation
    for n in range(5):
        a = rng.normal(size=(n, 2))
        for s in range(-5, 6):
            assert np.array_equal(_roll_rows(a, s), np.roll(a, -s, axis=0))
    # the recessed emitter's outline with the sides precomputed, and the LM without least_squares
    m4 = catalogue["model_4"]
    corners = np.asarray(m4.emitter_corners, float)
    n_none = 0
    for trial in range(300):
        T = _pose(np.array([np.pi, 0, 0]) + rng.normal(size=3) * 0.5,
                  [rng.normal(), rng.normal(), rng.uniform(-0.5, 6)])
        ref = recessed_outline_px(T, corners, 0.04, CAM, undistorted=True)
        got = _recessed_outline_fn(corners, 0.04, CAM)(T)
        n_none += ref is None
        assert (ref is None) == (got is None) and (ref is None or np.array_equal(ref, got))
    assert 0 < n_none < 300
    for trial in range(10):
        T0 = _pose(np.array([np.pi, 0, 0]) + rng.normal(size=3) * 0.2, [rng.normal(), rng.normal(), rng.uniform(1, 5)])
        obs = CAM.project(T0, corners)[:, :2] + rng.normal(size=(4, 2)) * 2.0
        outline = _recessed_outline_fn(corners, 0.04, CAM)

        def res(x):
            T = np.eye(4)
            T[:3, :3] = cv2.Rodrigues(x[:3])[0]
            T[:3, 3] = x[3:]
            q = outline(T)
            return np.full(8, 1e3) if q is None else (q - obs).ravel()
        x0 = np.r_[cv2.Rodrigues(np.ascontiguousarray(T0[:3, :3]))[0].ravel(), T0[:3, 3]]
        sc = np.r_[[0.05] * 3, [0.05 * T0[2, 3]] * 3]
        assert np.array_equal(_lm_2point(res, x0, sc, 20), least_squares(res, x0, method="lm", x_scale=sc,
                                                                         max_nfev=20).x)
    # reprojection error in floats = the numpy expression
    for _ in range(200):
        T = _pose(rng.normal(size=3), [rng.normal(), rng.normal(), rng.uniform(1, 6)])
        px = CAM.project(T, corners) + rng.normal(size=(4, 2)) * 10.0 ** rng.integers(-3, 2)
        proj = CAM.project(T, corners)
        assert reprojection_rms(T, corners, px, CAM) == float(np.sqrt(np.mean(np.sum((proj - px) ** 2, axis=1))))
    # the inside fraction of a convex polygon without shapely: to rounding; None when not convex
    box_ = Polygon([(-0.5, -0.5), (639.5, -0.5), (639.5, 479.5), (-0.5, 479.5)])
    for _ in range(500):
        c, r, sx = rng.uniform(-300, 900, 2), rng.uniform(5, 500), rng.uniform(0.05, 1)
        ang = np.sort(rng.uniform(0, 2 * np.pi, 4))
        pts = np.c_[c[0] + r * np.cos(ang), c[1] + sx * r * np.sin(ang)]
        f = _convex_inside_fraction(pts.tolist(), -0.5, -0.5, 639.5, 479.5)
        P = Polygon(pts).buffer(0)
        assert f is not None and abs(f - P.intersection(box_).area / P.area) < 1e-9
    star = [[0.0, 0.0], [10.0, 5.0], [0.0, 10.0], [10.0, 10.0], [5.0, -5.0]]
    assert _convex_inside_fraction(star, -0.5, -0.5, 639.5, 479.5) is None
    T = _pose([np.pi, 0, 0], [0.9, 0.0, 2.0])        # model_4 crossing the right image edge
    X = corners @ T[:3, :3].T + T[:3, 3]
    P = Polygon(X[:, :2] / X[:, 2:3] @ CAM.K[:2, :2].T + CAM.K[:2, 2])
    frac = inside_fraction(T, corners, CAM)
    assert 0.1 < frac < 0.9 and abs(frac - P.intersection(box_).area / P.area) < 1e-9
    # the frame pose read by column position: extra and reordered columns
    fp = pd.DataFrame([[5.0, 0.1, 0.2, 1.5, 0.0, 0.0, np.sin(0.2), np.cos(0.2)]],
                      columns=["t", "tx", "ty", "tz", "qx", "qy", "qz", "qw"])
    R = camera_rotation_in_world(fp)
    assert np.array_equal(R, camera_rotation_in_world(fp[["qw", "qz", "tx", "qy", "t", "ty", "qx", "tz"]]))
    assert np.allclose(R, Rotation.from_quat([0, 0, np.sin(0.2), np.cos(0.2)]).as_matrix(), atol=1e-12)
    # thin saturated components: labels + the rows' end pixels = stats + every pixel (the code before)
    mask = np.zeros((120, 200), np.uint8)
    for k in range(12):
        box_pts = cv2.boxPoints(((rng.uniform(10, 190), rng.uniform(10, 110)), (rng.uniform(5, 80),
                                 rng.uniform(1, 9)), rng.uniform(0, 180)))
        cv2.fillPoly(mask, [np.round(box_pts).astype(np.int32)], 1)
    mask |= (rng.random(mask.shape) < 0.01).astype(np.uint8)
    ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    opened = cv2.dilate(cv2.erode(mask, ker), ker)
    peak = (rng.random(mask.shape) < 0.3).astype(np.uint8) * 255
    ref = np.zeros_like(mask)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    lost = np.bincount(labels[(mask > 0) & (opened == 0)], minlength=n)
    sat = np.bincount(labels[(peak > 0) & (mask > 0)], minlength=n) > 0
    for i in range(1, n):
        x, y, w, h, area = stats[i]
        if area < 20 or not lost[i] or not sat[i] or max(w, h) < 4:
            continue
        ys, xs = np.nonzero(labels[y:y + h, x:x + w] == i)
        (_, _), (a, b), _ = cv2.minAreaRect(np.column_stack([xs, ys]).astype(np.float32))
        if min(a, b) + 1.0 <= 6.0 and max(a, b) + 1.0 >= 4.0 * (min(a, b) + 1.0):
            ref[y:y + h, x:x + w] |= (labels[y:y + h, x:x + w] == i).astype(np.uint8)
    got = thin_saturated_components(mask, opened, peak, 6.0, 4.0, 20.0)
    assert ref.any() and np.array_equal(got, ref)


def test_issue10_blobs_in_the_mask_box_equal_those_of_the_whole_frame():
    # find_blobs works in the padded box of the mask's pixels; the blobs must not depend on where
    # that box lies in the frame (contours offset back to frame px, the same groups and order)
    rng = np.random.default_rng(4)
    img = render([[[100, 60], [180, 62], [179, 75], [99, 73]], [[230, 200], [300, 240], [296, 247], [226, 207]],
                  [[400, 300], [420, 300], [420, 318], [400, 318]]], seed=4)
    mask, peak, _, _, _ = __import__("lampflow.stages.candidates", fromlist=["bright_mask"]).bright_mask(img)
    a = find_blobs(mask, 3, 6, peak, 6.0, 4.0, 20.0, {"gap_ratio": 2.0, "align_min": 0.75, "max_depth_ratio": 1.5,
                                                      "max_gap_depth": 4.0, "min_fill": 0.15})
    for dx, dy in ((1, 0), (0, 1), (3, 5), (-90, -50)):
        big = np.zeros((700, 900), np.uint8)
        pbig = np.zeros((700, 900), np.uint8)
        ox, oy = 150 + dx, 100 + dy
        big[oy:oy + 480, ox:ox + 640], pbig[oy:oy + 480, ox:ox + 640] = mask, peak
        b = find_blobs(big, 3, 6, pbig, 6.0, 4.0, 20.0, {"gap_ratio": 2.0, "align_min": 0.75, "max_depth_ratio": 1.5,
                                                         "max_gap_depth": 4.0, "min_fill": 0.15})
        assert len(a) == len(b) >= 3
        for u, v in zip(a, b):
            assert np.array_equal(u["points"] + [ox, oy], v["points"]) and u["area"] == v["area"]
            assert u["bbox"] == tuple(np.add(v["bbox"], [-ox, -oy, -ox, -oy]).tolist())
            assert u["peak"] == v["peak"] and u["n_contours"] == v["n_contours"]
    assert find_blobs(np.zeros((48, 64), np.uint8)) == []


# camera 1.5 m from a model_4 at (elevation, azimuth) deg, near the louvre's cut-off: the
# thinnest cells at the far end are lost, so the chain's outline stops 40–55 % of the lamp's
# length short of its lit area (the r40 route's frames 30, 38, 81, 105, 176: 16 accepted
# false detections, the chain fitted as model_2/model_3), and the two-sided recessed fit
# misses the reprojection tolerance (6.5–36 px)
SHORT_CHAIN_VIEWS = [(32.0, 0.0), (29.0, 15.0), (36.0, 15.0)]


@pytest.mark.parametrize("el_az", SHORT_CHAIN_VIEWS)
def test_louvre_chain_short_of_its_lit_area_keeps_model_4(catalogue, el_az):
    model, T_true, img = rendered_model_4_view(catalogue, el_az)
    gt = CAM800.project(T_true, model.emitter_corners)
    dist = float(np.linalg.norm(T_true[:3, 3]))

    def own(params):
        df = detect_candidates(img, CAM800, catalogue, params)["candidates"]
        assert df[df.blob_area_px >= DEFAULT_PARAMS["min_blob_area_px"]].blob_id.nunique() == 1
        return df[df.kept & (df.model_id == "model_4")]

    old = own({"recess_short_side": 0.0})
    assert len(old) == 0                                    # only wrong-model rows are kept
    new = own({})
    assert len(new)
    best = new.iloc[int(np.argmin([corner_error_px(np.array(json.loads(c)), gt) for c in new.corners_px]))]
    assert abs(best.distance_m - dist) < 0.05 * dist
    T = pose_from_row(best)
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.05 * dist
    assert corner_error_px(np.array(json.loads(best.corners_px)), gt) < 0.05 * float(np.ptp(gt[:, 1]))
    assert rotation_angle_deg(T[:3, :3], T_true[:3, :3]) < 5.0
