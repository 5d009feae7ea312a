"""Tests of stages/tensors.py on rendered frames of catalogue lamps with known poses.

Frames are rendered with lampflow.render's z-buffer (no GL needed): lamp faces flat
shaded by their normal, the emitting surface bright, a uniform ceiling behind, mild
blur and sensor noise. The helpers are shared with tests/test_selection.py.
"""
import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from lampflow import chamfer, render
from lampflow.camera import Camera
from lampflow.catalogue import load_catalogue
from lampflow.transforms import invert, make_pose, pose_to_row
from lampflow.stages.candidates import detect_candidates
from lampflow.stages.templates import build_templates
from lampflow.stages import tensors as tstage

ROOT = Path(__file__).resolve().parents[1]
CAMERA = Camera(K=np.array([[600.0, 0, 399.5], [0, 600.0, 299.5], [0, 0, 1]]), width=800, height=600)
R_W_O = np.diag([1.0, -1.0, -1.0])  # lamp frame O: +z down (emission), x along the long side


def upright_T_W_C(target_W, cam_W):
    """Camera at ``cam_W`` looking at ``target_W`` with image rows horizontal (OpenCV axes)."""
    z = np.asarray(target_W, float) - cam_W
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    return make_pose(np.c_[x, np.cross(z, x), z], cam_W)


def lamp_pose(cam_W, lamp_W=(0.0, 0.0, 2.5), look_at=None):
    """``T_C_O`` of a ceiling lamp at ``lamp_W`` seen by an upright camera at ``cam_W``."""
    lamp_W = np.asarray(lamp_W, float)
    T_W_C = upright_T_W_C(lamp_W if look_at is None else np.asarray(look_at, float), np.asarray(cam_W, float))
    return invert(T_W_C) @ make_pose(R_W_O, lamp_W)


def render_lamps(lamps, camera=CAMERA, seed=0):
    """Greyscale frame of ``[(LampModel, T_C_O), …]``."""
    verts, faces, shade, base = [], [], [], 0
    light = np.array([0.3, -0.5, -0.8]) / np.linalg.norm([0.3, -0.5, -0.8])
    for model, T_C_O in lamps:
        m = model.mesh
        verts.append(m.vertices @ T_C_O[:3, :3].T + T_C_O[:3, 3])
        faces.append(m.faces + base)
        base += len(m.vertices)
        s = 50 + 140 * np.abs((m.face_normals @ T_C_O[:3, :3].T) @ light)
        c, ec = m.triangles_center, np.abs(np.asarray(model.emitter_corners))
        emit = ((c[:, 2] <= 1e-4) & (c[:, 2] > -0.09) & (m.face_normals[:, 2] > 0.5)
                & (np.abs(c[:, 0]) <= ec[:, 0].max() + 1e-6) & (np.abs(c[:, 1]) <= ec[:, 1].max() + 1e-6))
        s[emit] = 252
        shade.append(s)
    depth, fidx = render.zbuffer(np.vstack(verts), np.vstack(faces), camera, np.eye(4))
    shade = np.concatenate(shade)
    img = np.full(depth.shape, 120.0)
    img[fidx >= 0] = shade[fidx[fidx >= 0]]
    img = cv2.GaussianBlur(img, (0, 0), 0.8) + np.random.default_rng(seed).normal(0, 2.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.fixture(scope="session")
def catalogue():
    return load_catalogue(ROOT / "catalogue" / "lamps.yaml")[0]


@pytest.fixture(scope="session")
def templates(catalogue):
    # coarse view grid to keep the suite fast; the stage default is finer
    return build_templates(catalogue, {"view_step_deg": 20.0, "render_size_px": 512})["db"]


@pytest.fixture(scope="session")
def two_lamp_frame(catalogue):
    cam_W, look = [-2.5, -1.5, 1.0], [0.6, 0.6, 2.8]
    poses = {"model_1": lamp_pose(cam_W, lamp_W=[0.0, 0.0, 2.8], look_at=look),
             "model_3": lamp_pose(cam_W, lamp_W=[1.2, 1.2, 2.8], look_at=look)}
    img = render_lamps([(catalogue.models[m], T) for m, T in poses.items()])
    cand = detect_candidates(img, CAMERA, catalogue, {})["candidates"]
    return img, cand, poses


def test_rois_cover_each_lamp_and_are_small(catalogue, templates, two_lamp_frame):
    img, cand, poses = two_lamp_frame
    assert cand["kept"].any()
    out = tstage.compute_tensors(img, CAMERA, cand, templates, {"parallel_rois": 1})
    rois, tree = out["rois"], out["tensors"]
    assert list(rois.columns) == tstage.ROI_COLUMNS
    assert len(rois) == 2
    for mid, T in poses.items():  # each lamp's true emitter lies inside one ROI
        uv = CAMERA.project(T, catalogue.models[mid].emitter_corners)
        inside = [(r.x0 <= uv[:, 0]).all() and (uv[:, 0] < r.x1).all() and (r.y0 <= uv[:, 1]).all()
                  and (uv[:, 1] < r.y1).all() for r in rois.itertuples()]
        assert sum(inside) == 1, mid
    area = ((rois.x1 - rois.x0) * (rois.y1 - rois.y0)).sum()
    assert area < 0.3 * CAMERA.width * CAMERA.height
    kept = set(cand.loc[cand.kept, "hyp_id"])
    served = {h for r in rois.itertuples() for h in json.loads(r.hyp_ids)}
    assert served == kept - {int(k) for k in tree.attrs[""]["dropped"]}
    # the float16 layout (store_dt3: float16, store_smooth: residual) of the same frame
    old = tstage.compute_tensors(img, CAMERA, cand, templates, {"parallel_rois": 1, "store_dt3": "float16"})["tensors"]
    for r in rois.itertuples():
        g = f"roi_{r.roi_id}"
        shape = (60, r.y1 - r.y0, r.x1 - r.x0)
        # default store_dt3: windows — no tensor stored, the per-bin DT windows instead
        assert not any(f"{g}/{k}" in tree for k in ("dt3", "idt3", "dt3_smooth", "dt3_res"))
        w, wm = tree[f"{g}/dt_windows"], tree[f"{g}/dt_windows_meta"]
        assert w.dtype == np.float32 and wm.dtype == np.int32 and wm.shape[1] == 5
        assert w.size == ((wm[:, 3] - wm[:, 1]) * (wm[:, 4] - wm[:, 2])).sum() < 0.5 * np.prod(shape)
        assert 0 <= w.min() and w.max() <= 30.0 and (wm[:, 0] < 60).all()
        assert tstage.has_roi_array(tree, f"{g}/dt3") and tstage.has_roi_array(tree, f"{g}/dt3_smooth")
        dt3_16 = tstage.stored_dt3(tree, r.roi_id)      # the selection's read: the float16 layout's dt3
        assert dt3_16.dtype == np.float16 and dt3_16.shape == shape
        assert dt3_16.tobytes() == old[f"{g}/dt3"].tobytes()
        assert tstage.roi_array(tree, f"{g}/dt3").tobytes() == tstage.roi_array(old, f"{g}/dt3").tobytes()
        assert old[f"{g}/dt3"].dtype == np.float16 and old[f"{g}/dt3_res"].dtype == np.int16
        assert f"{g}/dt3_smooth" not in old and old[f"{g}/dt3_res"].shape == shape and f"{g}/idt3" not in old
        assert tree.attrs[g]["box"] == [r.x0, r.y0, r.x1, r.y1]
        assert r.bytes_dt3 == 4 * dt3_16.size and r.n_segments > 4  # float32 in memory (Table 4)
        assert r.total_ms >= r.edge_ms + r.dist_ms + r.rec_ms + r.integ_ms + r.smth_ms - 1e-6
        assert 0 <= dt3_16.min() and dt3_16.max() <= 30.0
        seg = tree[f"{g}/segments"]  # the ROI's LSD segments, frame px, inside the box
        assert seg.shape == (r.n_segments, 4) and seg.dtype == np.float32
        assert (seg[:, 0::2] >= r.x0 - 1).all() and (seg[:, 0::2] <= r.x1).all()
        assert (seg[:, 1::2] >= r.y0 - 1).all() and (seg[:, 1::2] <= r.y1).all()
        back = tstage.roi_tensors(tree, r.roi_id)
        np.testing.assert_array_equal(back.segments, seg)
        # stored = float16 of the float32 tensors build_tensors computes; the reader gets
        # float32 back and an IDT3 integrated from the stored DT3
        ref = chamfer.build_tensors(img, (r.x0, r.y0, r.x1, r.y1), **tstage.tensor_options({}))
        np.testing.assert_array_equal(dt3_16, ref.dt3.astype(np.float16))
        # refinement's input, rebuilt from the windows and from the residual: the float32 values bit for bit
        for t in (tree, old):
            assert tstage.has_roi_array(t, f"{g}/dt3_smooth")
            smooth = tstage.roi_array(t, f"{g}/dt3_smooth")
            assert smooth.dtype == np.float32 and smooth.view(np.uint32).tobytes() == ref.dt3_smooth.view(np.uint32).tobytes()
        dt3 = chamfer.dt3_from_residual(old[f"{g}/dt3"], old[f"{g}/dt3_res"])
        assert dt3.view(np.uint32).tobytes() == ref.dt3.view(np.uint32).tobytes()
        assert np.abs(old[f"{g}/dt3_res"]).max() <= 4096 and (old[f"{g}/dt3_res"] != 0).any()
        assert back.dt3.dtype == back.idt3.dtype == back.dt3_smooth.dtype == np.float32
        np.testing.assert_array_equal(back.idt3, chamfer.integral_images(back.dt3))
        assert np.abs(back.dt3 - ref.dt3).max() <= 30.0 * 2.0 ** -11  # float16: half an ulp at 16-32 px
        # IDT3 sums along lines of <= max(h, w) px: the rounding errors add up at most that often
        assert np.abs(back.idt3 - ref.idt3).max() <= max(shape[1:]) * 30.0 * 2.0 ** -11
        ids = tstage.roi_tensors(tree, r.roi_id, smooth=False, dt3=False)
        assert ids.dt3 is None and ids.dt3_smooth is None and ids.box == back.box
        np.testing.assert_array_equal(ids.idt3, back.idt3)


def test_smoothed_tensor_can_be_stored_float32_or_float16(catalogue, templates, two_lamp_frame):
    img, cand, _ = two_lamp_frame
    f16 = {"parallel_rois": 1, "store_dt3": "float16"}
    r = tstage.compute_tensors(img, CAMERA, cand, templates, f16)["tensors"]
    a = tstage.compute_tensors(img, CAMERA, cand, templates, {**f16, "store_smooth": "float32"})["tensors"]
    b = tstage.compute_tensors(img, CAMERA, cand, templates, {**f16, "store_smooth": "float16"})["tensors"]
    w = tstage.compute_tensors(img, CAMERA, cand, templates, {"parallel_rois": 1, "store_smooth": "float32"})["tensors"]
    assert not any(k.endswith(("dt3", "dt3_smooth", "dt3_res")) for k in w)   # store_smooth does not apply to windows
    assert sorted(a) == sorted(b) == sorted(k.replace("dt3_res", "dt3_smooth") for k in r)
    for k in a:
        if k.endswith("dt3_smooth"):
            assert a[k].dtype == np.float32 and b[k].dtype == np.float16
            np.testing.assert_array_equal(b[k], a[k].astype(np.float16))
            # the residual and windows layouts give refinement the float32 layout's array, bit for bit
            assert tstage.roi_array(r, k).tobytes() == tstage.roi_array(a, k).tobytes() == a[k].tobytes()
            assert tstage.roi_array(w, k).tobytes() == a[k].tobytes()
        else:
            np.testing.assert_array_equal(a[k], b[k])
            np.testing.assert_array_equal(a[k], r[k])
    with pytest.raises(ValueError):
        tstage.compute_tensors(img, CAMERA, cand, templates, {"store_smooth": "int8"})
    with pytest.raises(ValueError):
        tstage.compute_tensors(img, CAMERA, cand, templates, {"store_dt3": "float32"})


def test_refinement_gives_the_same_detections_from_either_layout(catalogue, templates, two_lamp_frame):
    """selection reads DT3 through tensors.stored_dt3 and refinement dt3_smooth through
    tensors.roi_array: stored (float16 / float32), rebuilt from the residual or from the DT
    windows, the selection and the detections are identical."""
    import yaml

    from lampflow.stages.refinement import refine_detections
    from lampflow.stages.selection import select_models

    stages = yaml.safe_load((ROOT / "pipeline.yaml").read_text())["stages"]
    img, cand, _ = two_lamp_frame
    dets, sels = [], []
    for layout in ({"store_dt3": "float16", "store_smooth": "residual"}, {"store_dt3": "float16", "store_smooth": "float32"},
                   {"store_dt3": "windows"}):
        out = tstage.compute_tensors(img, CAMERA, cand, templates, {"parallel_rois": 1, **layout})
        sel = select_models(CAMERA, cand, templates, out["rois"], out["tensors"],
                            stages["selection"]["params"])["selection"]
        d = refine_detections(img, CAMERA, sel, out["tensors"], out["rois"], templates, catalogue,
                              params=stages["refinement"]["params"])["detections"]
        dets.append(d)
        sels.append(sel)
    assert len(dets[0]) >= 1 and len(sels[0]) >= 2
    for i in (1, 2):
        pd.testing.assert_frame_equal(sels[0], sels[i], check_exact=True)
        pd.testing.assert_frame_equal(dets[0], dets[i], check_exact=True)


def test_parallel_rois_give_identical_tensors(catalogue, templates, two_lamp_frame):
    img, cand, _ = two_lamp_frame
    a = tstage.compute_tensors(img, CAMERA, cand, templates, {"parallel_rois": 1})
    b = tstage.compute_tensors(img, CAMERA, cand, templates, {"parallel_rois": 2})
    assert sorted(a["tensors"]) == sorted(b["tensors"]) and len(a["tensors"]) == 6  # 2 ROIs × (dt_windows, dt_windows_meta, segments)
    for k in a["tensors"]:
        np.testing.assert_array_equal(a["tensors"][k], b["tensors"][k])
    cols = ["roi_id", "x0", "y0", "x1", "y1", "blob_ids", "hyp_ids", "n_segments"]
    pd.testing.assert_frame_equal(a["rois"][cols], b["rois"][cols])


def test_hypotheses_off_image_or_behind_are_dropped_with_reason(catalogue, templates, two_lamp_frame):
    img, cand, poses = two_lamp_frame
    base = cand[cand.kept].iloc[0].to_dict()
    off = poses["model_1"].copy()
    off[0, 3] += 20.0       # far to the right: projects off the image
    behind = poses["model_1"].copy()
    behind[2, 3] = -3.0     # behind the camera: nothing to project
    rows = [{**base, "hyp_id": 100, "blob_id": 50, **pose_to_row(off)},
            {**base, "hyp_id": 101, "blob_id": 51, **pose_to_row(behind)}]
    out = tstage.compute_tensors(img, CAMERA, pd.concat([cand, pd.DataFrame(rows)], ignore_index=True),
                                 templates, {})
    dropped = out["tensors"].attrs[""]["dropped"]
    assert dropped == {"100": "off_image", "101": "empty_template"}
    assert not any(50 in json.loads(b) or 51 in json.loads(b) for b in out["rois"].blob_ids)


def test_no_kept_candidate_gives_no_roi(templates, two_lamp_frame):
    img, cand, _ = two_lamp_frame
    out = tstage.compute_tensors(img, CAMERA, cand.assign(kept=False), templates, {})
    assert len(out["rois"]) == 0 and len(out["tensors"]) == 0
    assert list(out["rois"].columns) == tstage.ROI_COLUMNS


def test_merge_rule_never_costs_more_pixels():
    a = {"box": (0, 0, 100, 100), "blob_ids": [0], "hyp_ids": [0]}
    b = {"box": (10, 5, 105, 98), "blob_ids": [1], "hyp_ids": [1]}     # mostly the same area
    c = {"box": (90, 90, 300, 300), "blob_ids": [2], "hyp_ids": [2]}   # corner overlap only
    merged = tstage.merge_boxes([a, b, c], "auto")
    assert [m["box"] for m in merged] == [(0, 0, 105, 100), (90, 90, 300, 300)]
    assert merged[0]["blob_ids"] == [0, 1]
    assert len(tstage.merge_boxes([a, b, c], "never")) == 3
    assert [m["box"] for m in tstage.merge_boxes([a, b, c], "always")] == [(0, 0, 300, 300)]
