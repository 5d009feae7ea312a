"""Write a complete synthetic survey directory (the ``lampflow synth`` command).

Layout (``out/``)::

    survey.yaml            name, frames, camera {intrinsics, extrinsic T_D_C}, poses, catalogue,
                           building, ground_truth (lampflow/survey.py fields only)
    frames.mp4             30 fps, mp4v (or frames/frame_NNNNNN.png + timestamps.txt with --images)
    camera.yaml            OpenCV FileStorage intrinsics
    poses.tum              pose sensor T_W_D, ≈2 Hz, noisy (lampflow.synth.trajectory.POSE_NOISE)
    building.xml           gbXML of the rooms (or the real model the scene is built on)
    contact_sheet.png      12 sampled frames, for a human look
    ground_truth/lamps.csv, visibility.csv, camera_poses.tum (docs/CONTRACTS.md §5)
    ground_truth/synth.yaml  scene, seed, frames, pose-noise model, lamp states, render figures

Frame i has timestamp ``i / 30`` s on the pose clock. Determinism: every random
choice comes from generators seeded by (seed, scene); frames and files are
byte-identical for the same scene, seed and frame count.
"""
from __future__ import annotations

import os
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import yaml

from ..camera import Camera, write_camera_yaml
from ..catalogue import load_catalogue
from ..errors import InputError
from ..poses import write_tum
from ..transforms import invert, pose_to_tq, transform_points
from .gbxml_io import write_gbxml
from .renderer import EXPOSURE_S, SceneRenderer
from .scenes import SCENE_BUILDERS
from .trajectory import POSE_NOISE, Trajectory, default_extrinsic, sensor_poses

FPS = 30.0
DEFAULT_CATALOGUE = Path(__file__).resolve().parents[2] / "catalogue" / "lamps.yaml"


def default_camera(width: int = 640, height: int = 480) -> Camera:
    """A 640×480 webcam (paper §4.3), ≈63° horizontal field of view, mild barrel distortion."""
    s = width / 640.0
    K = np.array([[520.0 * s, 0.0, 322.4 * s], [0.0, 519.2 * s, 236.8 * s * height / 480 / s * s], [0, 0, 1]])
    K[1, 2] = 236.8 * height / 480
    return Camera(K=K, width=width, height=height, dist=np.array([-0.06, 0.012, 0.0004, -0.0003, 0.0]))


def _scene_rng(scene: str, seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), zlib.crc32(scene.encode()), stream])


def _contact_sheet(samples: list[tuple[int, np.ndarray]], path: Path) -> None:
    tiles = []
    for fid, f in samples:
        t = cv2.resize(f, (f.shape[1] // 2, f.shape[0] // 2), interpolation=cv2.INTER_AREA)
        t = cv2.cvtColor(t, cv2.COLOR_GRAY2BGR)
        cv2.putText(t, f"frame {fid}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 200, 255), 1, cv2.LINE_AA)
        tiles.append(t)
    while len(tiles) % 4:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i:i + 4]) for i in range(0, len(tiles), 4)]
    cv2.imwrite(str(path), np.vstack(rows), [cv2.IMWRITE_PNG_COMPRESSION, 6])


def write_survey(scene: str, out: str | Path, seed: int = 0, frames: int | None = None, images: bool = False,
                 width: int = 640, height: int = 480, catalogue: str | Path | None = None,
                 progress=None) -> Path:
    """Render the synthetic survey ``scene`` into directory ``out``; returns the survey.yaml path.

    Parameters
    ----------
    scene : one of :data:`lampflow.synth.SCENES`.
    out : output directory (created; existing survey files in it are overwritten).
    seed : seeds every random choice (clutter, lamp perturbations, walk, noise).
    frames : number of frames (default: the scene's, e.g. 150 for ``demo``).
    images : write PNG frames + a timestamps file instead of an MP4.
    width, height : image size (px); intrinsics scale with it.
    catalogue : lamp catalogue YAML (default: the shipped catalogue/lamps.yaml).
    progress : optional callable(done, total) called after each frame.
    """
    if scene not in SCENE_BUILDERS:
        raise InputError(None, "scene", f"unknown scene {scene!r}; expected one of {', '.join(SCENE_BUILDERS)}")
    if frames is not None and (not isinstance(frames, (int, np.integer)) or frames < 1):
        raise InputError(None, "--frames", f"expected a positive number of frames, got {frames!r}")
    if width < 64 or height < 48:
        raise InputError(None, "size", f"image size {width}×{height} is too small")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    gt_dir = out / "ground_truth"
    gt_dir.mkdir(exist_ok=True)
    cat_path = Path(catalogue) if catalogue is not None else DEFAULT_CATALOGUE
    cat, _ = load_catalogue(cat_path)

    spec = SCENE_BUILDERS[scene](_scene_rng(scene, seed, 1))
    n = int(frames) if frames is not None else spec.default_frames
    cam = default_camera(width, height)
    T_D_C = default_extrinsic()
    times = np.arange(n) / FPS
    t_end = float(times[-1])
    traj = Trajectory(spec.route, t_end + 2.0, _scene_rng(scene, seed, 2), z_floor=spec.rooms[0].z0)
    T_W_C = traj.poses(times)
    e = EXPOSURE_S / 2
    T_before, T_after = traj.poses(times - e), traj.poses(times + e)

    t_build = time.perf_counter()
    renderer = SceneRenderer(spec, cat, cam, _scene_rng(scene, seed, 3), n)
    t_build = time.perf_counter() - t_build

    # ---- frames
    if images:
        (out / "frames").mkdir(exist_ok=True)
        writer = None
    else:
        vpath = out / "frames.mp4"
        writer = cv2.VideoWriter(str(vpath), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (width, height), True)
        if not writer.isOpened():
            raise RuntimeError(f"OpenCV cannot write MP4 (mp4v) to {vpath}")
    vis_rows, gains, samples = [], [], []
    sample_ids = set(np.linspace(0, n - 1, min(12, n)).round().astype(int).tolist())
    t_render = time.perf_counter()
    K = cam.K
    for i in range(n):
        # image motion of the optical-axis point 4 m ahead over the exposure (motion blur)
        p_W = (T_W_C[i] @ [0, 0, 4.0, 1.0])[:3]
        uv = []
        for T in (T_before[i], T_after[i]):
            pc = transform_points(invert(T), p_W[None])[0]
            uv.append(pc[:2] / pc[2] * [K[0, 0], K[1, 1]])
        flow = uv[1] - uv[0]
        frame, rows, gain = renderer.render(i, T_W_C[i], flow, 1.0 / FPS, _scene_rng(scene, seed, 1000 + i))
        vis_rows += rows
        gains.append(gain)
        if i in sample_ids:
            samples.append((i, frame))
        if writer is not None:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
        else:
            cv2.imwrite(str(out / "frames" / f"frame_{i:06d}.png"), frame)
        if progress is not None:
            progress(i + 1, n)
    t_render = time.perf_counter() - t_render
    if writer is not None:
        writer.release()
        cap = cv2.VideoCapture(str(out / "frames.mp4"))
        decoded = 0
        while cap.read()[0]:
            decoded += 1
        cap.release()
        if decoded != n:
            raise RuntimeError(f"frames.mp4 decodes to {decoded} frames, {n} were written")
        frames_field = {"video": "frames.mp4", "fps": FPS, "stride": 1, "t0": 0.0}
    else:
        with open(out / "timestamps.txt", "w", encoding="utf-8") as fh:
            for i, t in enumerate(times):
                fh.write(f"frame_{i:06d}.png {t:.6f}\n")
        frames_field = {"images": "frames/*.png", "timestamps": "timestamps.txt"}
    _contact_sheet(samples, out / "contact_sheet.png")

    # ---- poses, camera, building, ground truth
    write_camera_yaml(out / "camera.yaml", cam)
    ts, meas, _ = sensor_poses(traj, t_end, T_D_C, _scene_rng(scene, seed, 4))
    write_tum(out / "poses.tum", ts, np.array([pose_to_tq(T) for T in meas]))
    write_tum(gt_dir / "camera_poses.tum", times, np.array([pose_to_tq(T) for T in T_W_C]))
    if spec.building_gbxml is not None:
        (out / "building.xml").write_bytes(Path(spec.building_gbxml).read_bytes())
    else:
        (out / "building.xml").write_bytes(write_gbxml(spec.rooms, spec.building_name))
    lamp_rows = []
    for lamp in renderer.lamps:
        tq = pose_to_tq(lamp.T_W_O)
        lamp_rows.append({"lamp_id": lamp.lamp_id, "model_id": lamp.model_id,
                          **{k: round(float(v), 6) for k, v in zip(("x", "y", "z", "qx", "qy", "qz", "qw"), tq)},
                          "space_id": lamp.space_id})
    pd.DataFrame(lamp_rows).to_csv(gt_dir / "lamps.csv", index=False, lineterminator="\n")
    cols = ["frame_id", "lamp_id", "visible_fraction", "gain", "distance_m", "elevation_deg", "emitter_px"]
    pd.DataFrame(vis_rows, columns=cols).to_csv(gt_dir / "visibility.csv", index=False, lineterminator="\n")
    info = {
        "scene": scene, "seed": int(seed), "frames": n, "fps": FPS, "image_size": [width, height],
        "pose_noise": dict(POSE_NOISE),
        "extrinsic_T_D_C": [round(float(v), 9) for v in pose_to_tq(T_D_C)],
        "exposure_s": EXPOSURE_S, "triangles": int(renderer.n_triangles),
        "lamps": {l.lamp_id: {"state": l.state, "intensity": round(float(l.intensity), 4),
                              "scale": [round(float(s), 5) for s in l.scale]} for l in renderer.lamps},
        "auto_exposure_gain": {"min": round(float(min(gains)), 4), "max": round(float(max(gains)), 4)},
    }
    (gt_dir / "synth.yaml").write_text(yaml.safe_dump(info, sort_keys=False))
    rel_cat = os.path.relpath(cat_path.resolve(), out.resolve())
    survey = {
        "name": f"synth-{scene}",
        "frames": frames_field,
        "camera": {"intrinsics": "camera.yaml", "extrinsic": [round(float(v), 9) for v in pose_to_tq(T_D_C)]},
        "poses": "poses.tum",
        "catalogue": rel_cat,
        "building": "building.xml",
        "ground_truth": "ground_truth/",
    }
    spath = out / "survey.yaml"
    spath.write_text(f"# synthetic survey: lampflow synth {scene} --seed {seed} --frames {n}"
                     f"{' --images' if images else ''}\n" + yaml.safe_dump(survey, sort_keys=False))
    # timing is not part of the survey (it would break byte-identity): returned via attribute
    write_survey.last_timing = {"build_s": t_build, "render_s": t_render, "frames": n,
                                "fps": n / t_render if t_render > 0 else float("inf")}
    return spath
