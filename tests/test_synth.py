"""Synthetic surveys (lampflow.synth, issue 4): determinism, gbXML validity, ground-truth consistency."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import yaml
from lxml import etree

from lampflow import gbxml
from lampflow.catalogue import load_catalogue
from lampflow.errors import InputError
from lampflow.poses import read_tum
from lampflow.synth import SCENES, write_survey
from lampflow.synth.build import MeshBuilder, build_lamps
from lampflow.synth.gbxml_io import write_gbxml
from lampflow.synth.scenes import SCENE_BUILDERS
from lampflow.synth.survey import DEFAULT_CATALOGUE
from lampflow.transforms import invert, pose_from_tq, rotation_angle_deg
from lampflow.shared import shared_dir

XSD = shared_dir() / "gbxml" / "schema" / "GreenBuildingXML_Ver7.03.xsd"
N_FRAMES = 16


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "demo"
    write_survey("demo", out, seed=3, frames=N_FRAMES)
    return out


@pytest.fixture(scope="module")
def schema():
    return etree.XMLSchema(etree.parse(str(XSD)))


def test_same_seed_is_byte_identical(demo, tmp_path):
    again = tmp_path / "again"
    write_survey("demo", again, seed=3, frames=N_FRAMES)
    files = sorted(p.relative_to(demo) for p in demo.rglob("*") if p.is_file())
    assert Path("frames.mp4") in files and Path("ground_truth/visibility.csv") in files
    for rel in files:
        assert (demo / rel).read_bytes() == (again / rel).read_bytes(), rel
    # and another seed gives another survey
    other = tmp_path / "other"
    write_survey("demo", other, seed=4, frames=4)
    assert (other / "ground_truth/lamps.csv").read_bytes() != (demo / "ground_truth/lamps.csv").read_bytes()


def test_video_decodes_to_all_frames(demo):
    cap = cv2.VideoCapture(str(demo / "frames.mp4"))
    n = 0
    while True:
        ok, f = cap.read()
        if not ok:
            break
        assert f.shape[:2] == (480, 640)
        n += 1
    cap.release()
    assert n == N_FRAMES
    survey = yaml.safe_load((demo / "survey.yaml").read_text())
    assert (demo / survey["catalogue"]).resolve() == DEFAULT_CATALOGUE.resolve()
    assert len(survey["camera"]["extrinsic"]) == 7


def test_unknown_scene_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="unknown scene 'atrium'"):
        write_survey("atrium", tmp_path)
    assert {"demo", "lab", "hallway", "reception", "office"} <= set(SCENES)


def test_building_gbxml_validates(demo, schema):
    assert schema.validate(etree.fromstring((demo / "building.xml").read_bytes())), schema.error_log
    for name in ("lab", "hallway", "reception"):
        spec = SCENE_BUILDERS[name](np.random.default_rng(0))
        doc = etree.fromstring(write_gbxml(spec.rooms, spec.building_name))
        assert schema.validate(doc), (name, schema.error_log)
        assert gbxml.check_references(etree.ElementTree(doc)) == []


def _lamps_inside(lamps: pd.DataFrame, xml: bytes):
    spaces = {s.id: s for s in gbxml.read_spaces(xml)}
    P = lamps[["x", "y", "z"]].to_numpy(float)
    for sid, grp in lamps.groupby("space_id"):
        inside = gbxml.points_in_polyhedron(P[grp.index], spaces[sid].polygons)
        assert inside.all(), (sid, grp[~inside])


def test_lamps_lie_inside_their_space(demo):
    lamps = pd.read_csv(demo / "ground_truth/lamps.csv")
    assert set(lamps.model_id) == {"model_1", "model_2", "model_3", "model_4"}
    _lamps_inside(lamps, (demo / "building.xml").read_bytes())


@pytest.mark.parametrize("name", ["lab", "office"])
def test_scene_lamps_inside_spaces(name):
    """Lab (45 Model 1 lamps, 0.5 m below the ceiling) and the real-building scene, without rendering."""
    cat, _ = load_catalogue(DEFAULT_CATALOGUE)
    spec = SCENE_BUILDERS[name](np.random.default_rng(0))
    lamps, _ = build_lamps(MeshBuilder(), spec, cat, np.random.default_rng(1), 1)
    df = pd.DataFrame({"x": [l.T_W_O[0, 3] for l in lamps], "y": [l.T_W_O[1, 3] for l in lamps],
                       "z": [l.T_W_O[2, 3] for l in lamps], "space_id": [l.space_id for l in lamps]})
    xml = spec.building_gbxml.read_bytes() if spec.building_gbxml else write_gbxml(spec.rooms)
    _lamps_inside(df, xml)
    if name == "lab":
        assert len(lamps) == 45 and {l.model_id for l in lamps} == {"model_1"}
        # suspended 0.5 m: housing top (0.083 m above the emitter) 0.5 m below the 4 m ceiling
        assert np.allclose(df.z, 4.0 - 0.5 - 0.083, atol=0.01)


def test_ground_truth_emitters_land_on_bright_pixels(demo):
    vis = pd.read_csv(demo / "ground_truth/visibility.csv")
    info = yaml.safe_load((demo / "ground_truth/synth.yaml").read_text())
    healthy = {k for k, v in info["lamps"].items() if v["state"] == "healthy"}
    cap = cv2.VideoCapture(str(demo / "frames.mp4"))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY))
    checked, bright_fracs = 0, []
    for r in vis.itertuples():
        px = np.array(json.loads(r.emitter_px))
        if (r.visible_fraction < 0.95 or r.lamp_id not in healthy or px.min() < 2
                or px[:, 0].max() > 637 or px[:, 1].max() > 477):
            continue
        c = px.mean(0)
        inner = c + 0.6 * (px - c)          # the emitter's inner part (edges blur and shift by mm)
        mask = np.zeros((480, 640), np.uint8)
        cv2.fillPoly(mask, [np.round(inner).astype(np.int32)], 1)
        if mask.sum() < 8:
            continue
        vals = frames[r.frame_id][mask.astype(bool)]
        bright_fracs.append(float((vals >= 235).mean()))
        checked += 1
    assert checked >= 10
    assert np.median(bright_fracs) > 0.95 and min(bright_fracs) > 0.6
    # the frames are not trivially clean: most of each image is neither black nor saturated
    f = frames[len(frames) // 2]
    assert 0.5 < ((f > 20) & (f < 235)).mean()


def test_visibility_rows_are_consistent(demo):
    vis = pd.read_csv(demo / "ground_truth/visibility.csv")
    lamps = pd.read_csv(demo / "ground_truth/lamps.csv").set_index("lamp_id")
    cams = read_tum(demo / "ground_truth/camera_poses.tum")
    assert len(cams.t) == N_FRAMES
    assert vis.visible_fraction.between(0, 1).all() and (vis.visible_fraction > 0.5).any()
    for r in vis.sample(min(len(vis), 40), random_state=0).itertuples():
        T_W_C = pose_from_tq(cams.tq[r.frame_id])
        p = lamps.loc[r.lamp_id, ["x", "y", "z"]].to_numpy(float)
        d = p - T_W_C[:3, 3]
        assert abs(np.linalg.norm(d) - r.distance_m) < 1e-3
        assert abs(np.degrees(np.arcsin(d[2] / np.linalg.norm(d))) - r.elevation_deg) < 1e-2
        assert len(json.loads(r.emitter_px)) == 4


def test_sensor_poses_reproduce_camera_poses_within_noise(demo):
    survey = yaml.safe_load((demo / "survey.yaml").read_text())
    noise = yaml.safe_load((demo / "ground_truth/synth.yaml").read_text())["pose_noise"]
    T_D_C = pose_from_tq(survey["camera"]["extrinsic"])
    assert np.linalg.norm(T_D_C[:3, 3]) > 0.05 and rotation_angle_deg(T_D_C[:3, :3], np.eye(3)) > 30
    sensor = read_tum(demo / "poses.tum")
    cams = read_tum(demo / "ground_truth/camera_poses.tum")
    assert sensor.t[0] <= cams.t[0] and sensor.t[-1] >= cams.t[-1]
    assert np.allclose(np.diff(sensor.t), 1 / noise["rate_hz"])
    n_checked = 0
    for t, tq in zip(sensor.t, sensor.tq):
        i = int(round(t * 30))
        if i >= len(cams.t):
            continue
        assert abs(cams.t[i] - t) < 1e-6                 # pose samples fall on frame times
        T_W_C = pose_from_tq(tq) @ T_D_C
        T_true = pose_from_tq(cams.tq[i])
        dt_err = np.linalg.norm(T_W_C[:3, 3] - T_true[:3, 3])
        rot_err = rotation_angle_deg(T_W_C[:3, :3], T_true[:3, :3])
        # 5 σ of white noise in 3D plus 5 σ of the random-walk drift after t seconds
        # (the rotation error moves the camera by the lever arm |t_D_C| too)
        lever = np.linalg.norm(T_D_C[:3, 3])
        rot_bound = 5 * np.sqrt(3) * noise["white_rotation_deg"] + 5 * noise["drift_yaw_deg_per_sqrt_s"] * np.sqrt(t)
        t_bound = 5 * np.sqrt(3) * noise["white_translation_m"] + 5 * np.sqrt(3) * \
            noise["drift_translation_m_per_sqrt_s"] * np.sqrt(t) + np.radians(rot_bound) * lever
        assert dt_err < t_bound and rot_err < rot_bound, (t, dt_err, rot_err)
        assert dt_err > 0 or rot_err > 0                 # the sensor is noisy, not a copy
        n_checked += 1
    assert n_checked >= 2


# ------------------------------------------------------------------ ground-truth visibility and gain
def _look_at(eye, target):
    from lampflow.transforms import make_pose
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    return make_pose(np.c_[x, np.cross(z, x), z], eye)


UP = np.array([0.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def hall():
    """A plain 10×24×8 m hall with four model_1 and one model_4 (long axes along x), built
    with the first seed that gives a flickering model_1 with dark and bright frames, a
    healthy model_1 and a healthy model_4: the views below need room (far, low views)."""
    from lampflow.camera import read_camera_yaml
    from lampflow.synth.build import build_room
    from lampflow.synth.renderer import SceneRenderer
    from lampflow.synth.scenes import LampSlot, Room, SceneSpec, _rect
    cat, _ = load_catalogue(DEFAULT_CATALOGUE)
    cam = read_camera_yaml(Path(__file__).resolve().parent.parent / "examples" / "demo" / "camera.yaml")
    room = Room("Space_hall", "Hall", _rect(0, 0, 10, 24), 0.0, 8.0, "plaster")
    slots = [LampSlot("model_1", 5.0, y, 0.0, room.id, 0.5) for y in (4.0, 8.0, 12.0, 16.0)]
    slots.append(LampSlot("model_4", 5.0, 20.0, 0.0, room.id, 0.5))
    spec = SceneSpec("hall", [room], slots, [], [], [(5.0, 2.0, 0.0), (5.0, 22.0, 0.0)], 16)
    n = 16
    for seed in range(400):
        # the renderer draws the room first, then the lamps, from this generator
        rng = np.random.default_rng(seed)
        build_room(MeshBuilder(), room, rng)
        lamps, _ = build_lamps(MeshBuilder(), spec, cat, rng, n)
        flick = [l for l in lamps if l.state == "flicker" and l.flicker.min() <= 0.1 and l.flicker.max() >= 0.9]
        if flick and lamps[4].state == "healthy" and any(l.state == "healthy" for l in lamps[:4]):
            return SceneRenderer(spec, cat, cam, np.random.default_rng(seed), n), cam
    pytest.fail("no seed gives the lamp states the tests need")


def _view(r, lamp, dist, elev_deg, horiz, frame_id=0, yaw_deg=0.0):
    """Render frame ``frame_id`` from ``dist`` m away along unit horizontal ``horiz``, ``elev_deg``
    below the lamp, looking at it (camera turned by ``yaw_deg`` about its y axis)."""
    from scipy.spatial.transform import Rotation
    c = lamp.T_W_O[:3, 3]
    e = np.radians(elev_deg)
    T = _look_at(c + dist * (np.cos(e) * np.asarray(horiz) - np.sin(e) * UP), c)
    T[:3, :3] = T[:3, :3] @ Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix()
    frame, rows, _ = r.render(frame_id, T, np.zeros(2), 1 / 30, np.random.default_rng(frame_id))
    return frame, next((x for x in rows if x["lamp_id"] == lamp.lamp_id), None), rows


def _emitter_mask(frame, row, inset=1.0):
    px = np.array(json.loads(row["emitter_px"]))
    c = px.mean(0)
    mask = np.zeros(frame.shape, np.uint8)
    cv2.fillPoly(mask, [np.round((c + inset * (px - c)) * 16).astype(np.int32)], 1, shift=4)
    return mask.astype(bool), px


def test_flickering_lamp_dark_frames_carry_their_gain_and_are_not_eligible(hall):
    """The per-frame flicker multiplier is the row's ``gain``; a dark frame's lamp is not
    saturated in the image and is not eligible (evaluation.MIN_LIT_GAIN), a bright one is;
    a table without the column (older surveys) keeps every lamp lit."""
    from lampflow.evaluation import MIN_LIT_GAIN, eligible_lamps
    r, _ = hall
    lamp = next(l for l in r.lamps if l.state == "flicker" and l.flicker.min() <= 0.1)
    ax = lamp.T_W_O[:3, 0]
    bright, dark = int(np.argmax(lamp.flicker)), int(np.argmin(lamp.flicker))
    out = {}
    for fid in (bright, dark, bright):      # bright again: the auto-exposure did not make the difference
        frame, row, rows = _view(r, lamp, 3.0, 40.0, np.cross(UP, ax), fid)
        assert row["gain"] == pytest.approx(lamp.flicker[fid], abs=1e-4)
        assert all(x["gain"] == 1.0 for x in rows if x["lamp_id"] != lamp.lamp_id)   # steady lamps
        mask, _ = _emitter_mask(frame, row, 0.6)
        out.setdefault(fid, []).append((row, float(np.percentile(frame[mask], 90))))
    (row_b, p_b), (row_d, p_d) = out[bright][-1], out[dark][0]
    print("flicker: gain, p90 of the inner emitter:", [(r_["gain"], p) for v in out.values() for r_, p in v])
    assert row_b["gain"] >= 0.9 and row_d["gain"] <= 0.1 < MIN_LIT_GAIN
    assert min(p for _, p in out[bright]) >= 250 and p_d < 235, (out, p_d)    # saturated / not
    assert row_b["visible_fraction"] > 0.9 and row_d["visible_fraction"] == row_b["visible_fraction"]
    tab = pd.DataFrame([row_b, row_d])
    assert eligible_lamps(tab).tolist() == [True, False]
    assert eligible_lamps(tab.drop(columns="gain")).tolist() == [True, True]


def _louvre_fraction(lamp, eye):
    """Expected seen fraction of model_4's reflector for an eye in the vertical plane of its
    long axis: 16 cells between 15 transverse blades (1.23 m, 2 mm thick, 40 mm deep,
    scripts/make_catalogue_meshes.py); of a cell's reflector strip the eye sees its width
    minus depth·cot(elevation); cells weighted by their solid angle from the eye."""
    from lampflow.transforms import invert, transform_points
    e = transform_points(invert(lamp.T_W_O), np.asarray(eye, float)[None])[0]   # frame O: +z to the floor
    L, nb, t, H = 1.23, 15, 0.002, 0.040
    pitch = L / (nb + 1)
    seen = total = 0.0
    for k in range(nb + 1):
        dx, dz = abs(e[0] - (-L / 2 + (k + 0.5) * pitch)), e[2] + H
        w = dz / np.hypot(dx, dz) ** 3
        seen += w * max(0.0, pitch - t - H * dx / dz)
        total += w * pitch
    return seen / total


def test_louvre_blades_occlude_the_recessed_emitter(hall):
    """model_4's emitter is its reflector 40 mm up the cavity: the 15 transverse blades and the
    cavity walls in front of it hide part of it (a louvred luminaire), model_1's diffuser is flush.
    The ground-truth visible fraction is the part of that lit surface the camera sees: ≈ 1 from
    below, what the blades let through at 35° (as the cell geometry says), 0 below the cut-off."""
    r, _ = hall
    out = {}
    for model, view_deg, dist in (("model_1", 35.0, 1.6), ("model_4", 35.0, 1.6), ("model_4", 8.0, 4.0),
                                  ("model_4", 88.0, 4.0)):
        lamp = next(lp for lp in r.lamps if lp.model_id == model and lp.state == "healthy")
        ax = lamp.T_W_O[:3, 0]
        frame, row, _ = _view(r, lamp, dist, view_deg, ax)
        px = np.array(json.loads(row["emitter_px"]))
        # intensity along the emitter's centre line (short-side midpoints, 8 % inset)
        a, b = (px[0] + px[3]) / 2, (px[1] + px[2]) / 2
        s = np.linspace(0.08, 0.92, 400)
        line = a + s[:, None] * (b - a)
        prof = cv2.remap(frame.astype(np.float32), line[:, 0].astype(np.float32).reshape(1, -1),
                         line[:, 1].astype(np.float32).reshape(1, -1), cv2.INTER_LINEAR)[0]
        bright = prof >= 235
        dark_runs = int(np.sum(bright[:-1] & ~bright[1:]))        # bright → dark transitions
        mask, _ = _emitter_mask(frame, row)
        lit = float((frame[mask] >= 235).mean())
        e = np.radians(view_deg)
        eye = lamp.T_W_O[:3, 3] + dist * (np.cos(e) * ax - np.sin(e) * UP)
        out[model, view_deg] = (dark_runs, row["visible_fraction"], lit, _louvre_fraction(lamp, eye))
    n1, vis1, lit1, _ = out["model_1", 35.0]
    n4, vis4, lit4, exp4 = out["model_4", 35.0]
    _, vis_low, lit_low, _ = out["model_4", 8.0]
    _, vis_up, lit_up, exp_up = out["model_4", 88.0]
    assert n1 == 0 and vis1 > 0.95 and lit1 > 0.9                # a flush opal diffuser: one lit area

    print("louvre views (dark_runs, visible_fraction, lit share, expected):", out)
    assert n4 >= 8 and lit4 < 0.75                              # blades across the lit reflector
    assert 0.1 < exp4 < 0.5 and vis4 == pytest.approx(exp4, abs=0.06), out   # ... and in the ground truth
    assert vis_low < 0.02 and lit_low < 0.02                     # below the cut-off: no lit surface
    assert vis_up > 0.9 and vis_up == pytest.approx(exp_up, abs=0.04) and lit_up > 0.85, out   # seen from below


def test_thin_emitter_cut_by_the_image_border_is_not_counted_visible(hall):
    """A far model_1 seen across (a band ≈ 3 px tall) with 15 % of its polygon beyond the image
    border: its visible fraction drops by that share (the same rays, the camera only turned),
    so it is below 0.9 while the whole band is above it. Counting the band's rasterised
    pixels instead gave 1.0 for both (a 3 px band covers ~4 px rows)."""
    from shapely.geometry import Polygon, box
    r, cam = hall
    # a healthy model_1 and the side to see it from with the camera still in the hall
    reach = 13.8 * np.cos(np.radians(30))
    lamp, across = next((lp, sgn * np.cross(UP, lp.T_W_O[:3, 0])) for lp in r.lamps for sgn in (1, -1)
                        if lp.model_id == "model_1" and lp.state == "healthy"
                        and 0.5 < lp.T_W_O[1, 3] + sgn * reach * np.cross(UP, lp.T_W_O[:3, 0])[1] < 23.5)
    image = box(-0.5, -0.5, cam.width - 0.5, cam.height - 0.5)

    def inside(row):
        if row is None:                                           # wholly outside: no row
            return 0.0
        P = Polygon(json.loads(row["emitter_px"]))
        return P.intersection(image).area / P.area

    _, full, _ = _view(r, lamp, 13.8, 30.0, across)
    px = np.array(json.loads(full["emitter_px"]))
    short = np.linalg.norm(np.roll(px, -1, 0) - px, axis=1).min()
    assert 2.0 < short < 4.5 and inside(full) == 1.0
    lo, hi = 0.0, 40.0                                            # turn until 15 % is outside
    for _ in range(30):
        yaw = 0.5 * (lo + hi)
        _, cut, _ = _view(r, lamp, 13.8, 30.0, across, yaw_deg=yaw)
        lo, hi = (yaw, hi) if inside(cut) > 0.85 else (lo, yaw)
    f = inside(cut)
    assert f == pytest.approx(0.85, abs=0.01)
    print("thin band: short side", short, "px; full", full["visible_fraction"], "cut", cut["visible_fraction"], "inside", f)
    assert full["visible_fraction"] >= 0.9
    assert cut["visible_fraction"] < 0.9
    assert cut["visible_fraction"] == pytest.approx(f * full["visible_fraction"], abs=0.04)
