"""Shared fixtures: tiny real surveys (video + intrinsics + poses) for engine tests."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from lampflow.camera import Camera, write_camera_yaml
from lampflow.poses import write_tum
from lampflow.shared import shared_dir

ROOT = Path(__file__).resolve().parent.parent
SHARED = shared_dir()
TOY_PIPELINE = Path(__file__).resolve().parent / "engine_fixture" / "pipeline.yaml"

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def make_tiny_survey(root: Path, n_frames: int = 40, fps: float = 30.0, pose_hz: float = 2.0,
                     extra: str = "", batch_size: int = 8, pose_gap: tuple[float, float] | None = None) -> Path:
    """A real little survey: an MP4 of moving bright blobs, intrinsics, a 2 Hz TUM trajectory."""
    root.mkdir(parents=True, exist_ok=True)
    w, h = 64, 48
    vw = cv2.VideoWriter(str(root / "frames.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h), True)
    for i in range(n_frames):
        img = np.full((h, w, 3), 20, np.uint8)
        cv2.rectangle(img, (5 + i % 40, 10), (15 + i % 40, 20), (255, 255, 255), -1)
        vw.write(img)
    vw.release()
    write_camera_yaml(root / "camera.yaml", Camera(K=np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]),
                                                   width=w, height=h))
    duration = n_frames / fps
    t = np.arange(0.0, duration + 1.0 / pose_hz, 1.0 / pose_hz)
    if pose_gap is not None:
        t = t[(t < pose_gap[0]) | (t > pose_gap[1])]
    tq = np.zeros((len(t), 7))
    tq[:, 0] = 0.5 * t
    tq[:, 6] = 1.0
    write_tum(root / "poses.tum", t, tq)
    (root / "note.txt").write_text("hello\n")
    (root / "survey.yaml").write_text(
        "name: tiny\n"
        "frames: {video: frames.mp4, stride: 1, t0: 0.0}\n"
        "camera: {intrinsics: camera.yaml, extrinsic: [0.1, 0.0, 0.05, 0.0, 0.0, 0.0, 1.0]}\n"
        "poses: poses.tum\n"
        "note: note.txt\n"
        f"batch_size: {batch_size}\n"
        "cache: cache\n"
        "reports: reports\n" + extra)
    return root / "survey.yaml"


@pytest.fixture
def tiny_survey(tmp_path):
    return make_tiny_survey(tmp_path / "survey")
