"""Frame sources: a video file or an image folder/glob, with timestamps.

``frame_id`` is the 0-based index of a frame in its source (DESIGN §2); with
``stride`` s the survey uses frames 0, s, 2s, … Frame times are on the pose clock:
``t = t0 + frame_id / fps`` for a video (fps from the container unless the survey
sets it), or from a timestamps file for images (``t0`` is added too).

Undecodable or truncated frames are not fatal: :meth:`FrameSource.read` yields
``None`` with a reason, the engine skips and counts them.
"""
from __future__ import annotations

import glob as globmod
import hashlib
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from .errors import InputError


def _natural_key(s: str):
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", s)]


def to_grey(img: np.ndarray) -> np.ndarray:
    """uint8 greyscale of a decoded frame (BGR, BGRA or already grey; 16-bit scaled down)."""
    if img.dtype != np.uint8:
        img = cv2.convertScaleAbs(img, alpha=255.0 / max(1.0, float(np.iinfo(img.dtype).max)))
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return img.reshape(img.shape[:2])


@dataclass
class FrameSource:
    """A survey's frames. Build with :func:`open_frame_source`."""

    kind: str                   # "video" | "images"
    files: list[Path]           # [video] or the sorted image files
    times: np.ndarray           # timestamp of every source frame (s, pose clock)
    stride: int
    survey_file: Path

    @property
    def frame_ids(self) -> np.ndarray:
        """Source indices the survey uses (every ``stride``-th frame)."""
        return np.arange(0, len(self.times), self.stride)

    def digest(self) -> str:
        """Content digest of the frames (file bytes) and of how they are read."""
        h = hashlib.sha256()
        h.update(f"{self.kind}|{self.stride}".encode())
        h.update(np.ascontiguousarray(self.times, dtype=np.float64).tobytes())
        for f in self.files:
            h.update(f.name.encode())
            with open(f, "rb") as fh:
                for chunk in iter(lambda: fh.read(1 << 20), b""):
                    h.update(chunk)
        return h.hexdigest()

    def read(self, frame_ids) -> Iterator[tuple[int, np.ndarray | None, str]]:
        """Yield ``(frame_id, grey image or None, reason)`` for increasing ``frame_ids``."""
        frame_ids = [int(i) for i in frame_ids]
        if self.kind == "images":
            for fid in frame_ids:
                path = self.files[fid]
                img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
                if img is None:
                    yield fid, None, "missing" if not path.is_file() else "undecodable"
                else:
                    yield fid, to_grey(img), ""
            return
        cap = cv2.VideoCapture(str(self.files[0]))
        try:
            pos = -1
            if frame_ids and frame_ids[0] > 0:
                cap.set(cv2.CAP_PROP_POS_FRAMES, frame_ids[0])
                pos = frame_ids[0] - 1
            for fid in frame_ids:
                ok = True
                while ok and pos < fid - 1:  # skip frames between strides without decoding them
                    ok = cap.grab()
                    pos += 1
                ok, img = cap.read() if ok else (False, None)
                pos += 1
                if not ok or img is None:
                    yield fid, None, "undecodable"
                else:
                    yield fid, to_grey(img), ""
        finally:
            cap.release()


def open_frame_source(spec: dict, base: Path, survey_file: Path) -> FrameSource:
    """Validate the survey's ``frames`` block and open the source.

    ``spec`` keys: ``video`` | ``images`` (a folder or a glob), ``timestamps`` (file:
    one time per line, or ``name t`` / ``name,t``), ``fps``, ``stride`` (≥ 1), ``t0``.
    """
    stride = spec.get("stride", 1)
    t0 = float(spec.get("t0", 0.0))
    fps = spec.get("fps")
    if "video" in spec:
        path = (base / spec["video"]).resolve()
        if not path.is_file():
            raise InputError(survey_file, "frames.video", f"video file {path} does not exist")
        cap = cv2.VideoCapture(str(path))
        try:
            if not cap.isOpened():
                raise InputError(survey_file, "frames.video", f"cannot open video {path} (not a video OpenCV can decode)")
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            vfps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            ok, _ = cap.read()
        finally:
            cap.release()
        if not ok or n <= 0:
            raise InputError(survey_file, "frames.video", f"video {path} has no decodable frames")
        fps = float(fps) if fps is not None else vfps
        if not fps or fps <= 0:
            raise InputError(survey_file, "frames.fps", "the video has no frame rate: set frames.fps")
        times = t0 + np.arange(n) / fps
        return FrameSource("video", [path], times, stride, survey_file)

    pattern = spec["images"]
    root = base / pattern
    if root.is_dir():
        files = [p for p in root.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm")]
    else:
        files = [Path(p) for p in globmod.glob(str(root))]
    files = sorted((p.resolve() for p in files), key=lambda p: _natural_key(p.name))
    ts_file = spec.get("timestamps")
    if ts_file is not None:
        ts_path = (base / ts_file).resolve()
        times, named = _read_timestamps(ts_path)
        if named is not None:
            by_name = {p.name: p for p in files}
            missing = [n for n in named if n not in by_name]
            if missing:
                raise InputError(ts_path, "timestamps", f"names image {missing[0]!r} that is not among frames.images "
                                 f"({len(missing)} missing)")
            files = [by_name[n] for n in named]
        elif len(times) != len(files):
            raise InputError(ts_path, "timestamps", f"has {len(times)} times for {len(files)} images")
        times = times + t0
    elif fps is not None:
        times = t0 + np.arange(len(files)) / float(fps)
    else:
        raise InputError(survey_file, "frames", "an image source needs 'timestamps' (a file) or 'fps'")
    if not files:
        raise InputError(survey_file, "frames.images", f"no image files match {pattern!r}")
    if np.any(np.diff(times) <= 0):
        raise InputError(ts_file and (base / ts_file) or survey_file, "timestamps", "frame times must strictly increase")
    return FrameSource("images", files, np.asarray(times, float), stride, survey_file)


def _read_timestamps(path: Path) -> tuple[np.ndarray, list[str] | None]:
    if not path.is_file():
        raise InputError(path, "timestamps", "timestamps file does not exist")
    times, names = [], []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, raw in enumerate(fh, 1):
            s = raw.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.replace(",", " ").split()
            try:
                if len(parts) == 1:
                    times.append(float(parts[0]))
                elif len(parts) == 2:
                    t = float(parts[1])
                    names.append(parts[0])
                    times.append(t)
                else:
                    raise ValueError
            except ValueError:
                if lineno == 1 and not times:  # a header line such as "filename,t"
                    continue
                raise InputError(path, "timestamps", "expected 't' or 'name t' per line", line=lineno) from None
    if names and len(names) != len(times):
        raise InputError(path, "timestamps", "mixes 't' and 'name t' lines")
    return np.asarray(times, float), (names or None)
