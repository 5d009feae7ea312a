"""Pose-sensor trajectories: TUM reader, gap check, interpolation to frame times.

The pose file gives ``T_W_D`` (world ← pose sensor D) at its own rate (≈2 Hz for
the survey rig). Frames are posed by linear interpolation of the translation and
SLERP of the rotation (``scipy.spatial.transform.Slerp``) between the two
bracketing samples; the camera pose is then ``T_W_C = T_W_D · T_D_C``.

A frame is *outside coverage* when it lies before the first or after the last pose
sample, or inside a gap longer than ``max_gap_s``. What a gap means is the survey's
choice (``poses.on_gap``): ``error`` (default; a recording with holes is usually a
broken export, so stop with a message naming the line) or ``skip`` (pose the
frames on both sides, skip and count the frames inside the gap).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError


@dataclass(frozen=True)
class Trajectory:
    """Timestamped poses ``T_W_D``: ``t`` (N,) seconds, ``tq`` (N,7) tx..qw, ``lines`` 1-based source lines."""

    t: np.ndarray
    tq: np.ndarray
    lines: np.ndarray
    path: Path

    def gaps(self, max_gap_s: float) -> list[tuple[float, float, int]]:
        """Gaps longer than ``max_gap_s``: (t_start, t_end, line of the sample after the gap)."""
        dt = np.diff(self.t)
        idx = np.flatnonzero(dt > max_gap_s)
        return [(float(self.t[i]), float(self.t[i + 1]), int(self.lines[i + 1])) for i in idx]


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory file: ``t tx ty tz qx qy qz qw`` per line, ``#`` comments.

    Raises :class:`InputError` naming the file and line for a malformed line, a
    non-finite value, a quaternion far from unit norm, or timestamps that do not
    strictly increase.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, None, "pose file does not exist")
    rows, lines = [], []
    with open(path, "r", encoding="utf-8", errors="replace") as fh:
        for lineno, raw in enumerate(fh, 1):
            s = raw.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.replace(",", " ").split()
            if len(parts) != 8:
                raise InputError(path, "poses", f"expected 8 values 't tx ty tz qx qy qz qw', got {len(parts)}",
                                 line=lineno)
            try:
                vals = [float(p) for p in parts]
            except ValueError:
                raise InputError(path, "poses", "expected numbers 't tx ty tz qx qy qz qw'", line=lineno) from None
            if not np.all(np.isfinite(vals)):
                raise InputError(path, "poses", "non-finite value", line=lineno)
            qn = np.linalg.norm(vals[4:8])
            if not 0.9 < qn < 1.1:
                raise InputError(path, "poses", f"quaternion norm {qn:.3f} is not ≈ 1", line=lineno)
            rows.append(vals)
            lines.append(lineno)
    if len(rows) < 2:
        raise InputError(path, "poses", f"need at least 2 poses, found {len(rows)}")
    arr = np.asarray(rows)
    dt = np.diff(arr[:, 0])
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        raise InputError(path, "poses", "timestamps must strictly increase", line=lines[bad[0] + 1])
    q = arr[:, 4:8] / np.linalg.norm(arr[:, 4:8], axis=1, keepdims=True)
    return Trajectory(t=arr[:, 0], tq=np.hstack([arr[:, 1:4], q]), lines=np.asarray(lines), path=path)


def interpolate(traj: Trajectory, t_frames: np.ndarray, max_gap_s: float,
                on_gap: str = "error") -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Pose ``T_W_D`` at each frame time.

    Returns ``(tq, ok, reason)``: (M,7) interpolated poses (NaN where not ok), a
    boolean mask, and per-frame reason strings ("" when ok, else
    ``before_poses`` / ``after_poses`` / ``pose_gap``).
    """
    t_frames = np.asarray(t_frames, float)
    gaps = traj.gaps(max_gap_s)
    if gaps and on_gap == "error":
        t0, t1, line = gaps[0]
        raise InputError(traj.path, "poses", f"gap of {t1 - t0:.2f} s between t={t0:.3f} and t={t1:.3f} "
                         f"(longer than max_gap_s={max_gap_s}); set poses.on_gap: skip to skip the frames inside",
                         line=line)
    reason = np.full(t_frames.shape, "", dtype=object)
    reason[t_frames < traj.t[0]] = "before_poses"
    reason[t_frames > traj.t[-1]] = "after_poses"
    for g0, g1, _ in gaps:
        reason[(t_frames > g0) & (t_frames < g1) & (reason == "")] = "pose_gap"
    ok = reason == ""
    tq = np.full((len(t_frames), 7), np.nan)
    if ok.any():
        # imported here: scipy.spatial costs ~0.45 s to import and a warm run takes the frame poses
        # from the engine's memo (issue 10)
        from scipy.spatial.transform import Rotation, Slerp
        tf = t_frames[ok]
        for k in range(3):
            tq[ok, k] = np.interp(tf, traj.t, traj.tq[:, k])
        slerp = Slerp(traj.t, Rotation.from_quat(traj.tq[:, 3:7]))
        q = slerp(tf).as_quat()
        q[q[:, 3] < 0] *= -1
        tq[ok, 3:7] = q
    return tq, ok, [str(r) for r in reason]


def write_tum(path: str | Path, t: np.ndarray, tq: np.ndarray) -> None:
    """Write a TUM trajectory (9 significant decimals, deterministic)."""
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("# t tx ty tz qx qy qz qw\n")
        for ti, row in zip(t, tq):
            fh.write(f"{ti:.6f} " + " ".join(f"{v:.9f}" for v in row) + "\n")
