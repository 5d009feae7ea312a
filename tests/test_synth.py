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


# ------------------------------------------------------------------ louvred luminaire (model_4)
def _look_at(eye, target):
    from lampflow.transforms import make_pose
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    return make_pose(np.c_[x, np.cross(z, x), z], eye)


def test_louvre_blades_occlude_the_recessed_emitter():
    """model_4's emitter is its reflector 40 mm up the cavity: the 15 transverse blades and the
    cavity walls in front of it hide part of it (a louvred luminaire), model_1's diffuser is flush.
    The ground-truth visible fraction does not count the luminaire's own louvres as occlusion,
    but is 0 below the cut-off angle, where the cavity hides the whole reflector."""
    from lampflow.camera import read_camera_yaml
    from lampflow.synth.renderer import SceneRenderer
    from lampflow.synth.scenes import SCENE_BUILDERS
    from lampflow.synth.survey import _scene_rng
    cat, _ = load_catalogue(DEFAULT_CATALOGUE)
    cam = read_camera_yaml(Path(__file__).resolve().parent.parent / "examples" / "demo" / "camera.yaml")
    r = SceneRenderer(SCENE_BUILDERS["demo"](_scene_rng("demo", 0, 1)), cat, cam, _scene_rng("demo", 0, 3), 1)
    out = {}
    for model, view_deg in (("model_1", 35.0), ("model_4", 35.0), ("model_4", 8.0)):
        lamp = next(lp for lp in r.lamps if lp.model_id == model and lp.state == "healthy")
        c, ax = lamp.T_W_O[:3, 3], lamp.T_W_O[:3, 0]
        e = np.radians(view_deg)    # seen along the lamp's long axis, this far above the emitter plane
        T_W_C = _look_at(c + 1.6 * (np.cos(e) * ax - np.sin(e) * np.array([0, 0, 1.0])), c)
        frame, rows, _ = r.render(0, T_W_C, np.zeros(2), 1 / 30, np.random.default_rng(0))
        row = next(x for x in rows if x["lamp_id"] == lamp.lamp_id)
        px = np.array(json.loads(row["emitter_px"]))
        # intensity along the emitter's centre line (short-side midpoints, 8 % inset)
        a, b = (px[0] + px[3]) / 2, (px[1] + px[2]) / 2
        s = np.linspace(0.08, 0.92, 400)
        line = a + s[:, None] * (b - a)
        prof = cv2.remap(frame.astype(np.float32), line[:, 0].astype(np.float32).reshape(1, -1),
                         line[:, 1].astype(np.float32).reshape(1, -1), cv2.INTER_LINEAR)[0]
        bright = prof >= 235
        dark_runs = int(np.sum(bright[:-1] & ~bright[1:]))        # bright → dark transitions
        mask = np.zeros(frame.shape, np.uint8)
        cv2.fillPoly(mask, [np.round(px * 16).astype(np.int32)], 1, shift=4)
        lit = float((frame[mask.astype(bool)] >= 235).mean())
        out[model, view_deg] = (dark_runs, row["visible_fraction"], lit)
    n1, vis1, lit1 = out["model_1", 35.0]
    n4, vis4, lit4 = out["model_4", 35.0]
    _, vis_low, lit_low = out["model_4", 8.0]
    assert n1 == 0 and vis1 > 0.95 and lit1 > 0.9                # a flush opal diffuser: one lit area
    assert n4 >= 10 and lit4 < 0.75                              # blades across the lit reflector
    assert vis4 > 0.95                                           # nothing else hides it
    assert vis_low == 0.0 and lit_low < 0.02                     # below the cut-off: no lit surface
