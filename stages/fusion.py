"""Stage ``fusion`` (global): one lamp seen in many frames becomes one lamp (paper §3.5).

Inputs
------
detections : DataFrame, the concatenated per-frame ``refinement.detections`` (CONTRACTS §4):
    ``frame_id, det_id, model_id, tx..qw`` (refined ``T_C_O``), ``score, accepted`` …
frame_poses : DataFrame ``frame_id, t, tx..qw`` — ``T_W_D`` interpolated at each valid frame.
extrinsic : (4, 4) ``T_D_C`` (sensor ← camera).
catalogue : ``lampflow.catalogue.Catalogue`` (emitter symmetries of each model).
camera : ``lampflow.camera.Camera`` (reprojection check of the merge pass).

Outputs
-------
lamps : DataFrame, one row per fused lamp, ordered by first sighting:
    ``lamp_id`` (int, 0…), ``model_id`` (score-weighted vote), ``tx..qw`` (fused ``T_W_O``,
    metres, frame W), ``x, y, z`` (= tx, ty, tz), ``n_detections`` (all detections
    associated), ``score`` (their mean score), ``model_votes`` (JSON ``{model: summed
    score}``), ``frames`` (JSON sorted list of the frame ids it was seen in).
associations : DataFrame ``frame_id, det_id, lamp_id`` for every detection used (accepted,
    ``score ≥ min_score``, frame with a pose); ``lamp_id = -1`` when its lamp was dropped
    for having fewer than ``min_detections`` detections.

Method
------
1. Global poses ``T_W_O = T_W_D · T_D_C · T_C_O`` (the paper's Ω_G = Ω_D Ω_C Ω_O).
2. Association, frame by frame in ``frame_id`` order (the paper's rule — join the closest
   lamp if nearer than a threshold, else start a new lamp — made a little stronger where
   it is cheap):
   - the distance is measured in the detection's camera: the offset along the viewing
     ray counts ``ray_weight`` times (monocular PnP errs mostly in depth, so a detection
     of the same lamp is far along the ray but close across it, while a neighbouring
     lamp is far across it);
   - the detections of one frame are matched to lamps jointly (Hungarian assignment,
     ``scipy.optimize.linear_sum_assignment``), so two detections of one frame never join
     the same lamp — two blobs in one image are two lamps;
   - a merge pass then joins two lamps that are closer than the threshold, were never
     seen in the same frame, and whose fused poses reproject, in the frames where one of
     them was detected, within ``merge_reprojection_px`` of the other's detections
     (reprojection into the other frames, ``T_C_O,j = T_D_C⁻¹ · T_W_D,j⁻¹ · T_W_O``): it
     repairs lamps split early, when the first detections were far apart.
   Model agreement is *not* a gate: a detection misclassified in one frame still belongs
   to its lamp (the vote corrects it).
3. Model = score-weighted vote over the lamp's detections (ties: catalogue order).
4. Pose from the detections of the winning model: position = score-weighted mean;
   rotation = Moakher's projection of the score-weighted sum of rotations (the chordal
   L2 mean, :func:`moakher_mean`), after turning each detection's rotation by the
   emitter symmetry (``LampModel.emitter_symmetries``: a rectangle turned 180° about its
   normal is the same lamp) that brings it closest to the current estimate, twice.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment
from scipy.spatial.transform import Rotation

from lampflow.transforms import (POSE_COLUMNS, invert, make_pose, pose_to_row,
                                 poses_from_table)

LAMP_COLUMNS = ["lamp_id", "model_id", *POSE_COLUMNS, "x", "y", "z", "n_detections", "score",
                "model_votes", "frames"]
ASSOCIATION_COLUMNS = ["frame_id", "det_id", "lamp_id"]


# --------------------------------------------------------------------------- rotations

def moakher_mean(rotations: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Weighted mean of rotations by Moakher's orthogonal projection (paper §3.5).

    With R̄ = Σ πₙ Rₙ and the SVD R̄ᵀ = U Σ Vᵀ, the mean is V Uᵀ when det(R̄ᵀ) > 0 and
    V H Uᵀ otherwise, H = diag(1, 1, −1) — the rotation closest to R̄ in the Frobenius
    norm, i.e. the chordal L2 mean (what ``scipy``'s ``Rotation.mean(weights=…)``
    computes by its quaternion eigenvector method).

    Parameters
    ----------
    rotations : (N, 3, 3) rotation matrices.
    weights : (N,) non-negative weights (scores); uniform when None.

    Returns
    -------
    (3, 3) rotation matrix.
    """
    R = np.asarray(rotations, float).reshape(-1, 3, 3)
    w = np.ones(len(R)) if weights is None else np.asarray(weights, float)
    R_bar = np.einsum("n,nij->ij", w, R)
    U, _, Vt = np.linalg.svd(R_bar.T)
    V = Vt.T
    if np.linalg.det(R_bar.T) > 0:
        return V @ U.T
    return V @ np.diag([1.0, 1.0, -1.0]) @ U.T


def symmetry_rotations(model) -> list[np.ndarray]:
    """Rotations S (frame O) with T_W_O·S the same physical lamp, from the model's
    ``emitter_symmetries`` (corner permutations p with S·corners[i] = corners[p[i]]).

    Returns ``[I]`` when the model is unknown; for a circular emitter the symmetry is
    continuous and handled by :func:`align_to_reference` instead.
    """
    if model is None:
        return [np.eye(3)]
    corners = np.asarray(model.emitter_corners, float)
    out = []
    for perm in model.emitter_symmetries:
        src, dst = corners - corners.mean(0), corners[list(perm)] - corners.mean(0)
        # In-plane rotation about z mapping src onto dst (least squares, 2D Kabsch).
        h = (src[:, 0] * dst[:, 1] - src[:, 1] * dst[:, 0]).sum()
        c = (src[:, 0] * dst[:, 0] + src[:, 1] * dst[:, 1]).sum()
        out.append(Rotation.from_euler("z", math.atan2(h, c)).as_matrix())
    return out or [np.eye(3)]


def align_to_reference(R: np.ndarray, R_ref: np.ndarray, symmetries: list[np.ndarray],
                       continuous_z: bool = False) -> np.ndarray:
    """The symmetric equivalent R·S of R closest to ``R_ref`` (max trace(R_refᵀ R S)).

    With ``continuous_z`` (circular emitter) S ranges over all rotations about z:
    S = Rz(θ), θ = atan2(M₀₁ − M₁₀, M₀₀ + M₁₁) for M = R_refᵀ R.
    """
    if continuous_z:
        M = R_ref.T @ R
        th = math.atan2(M[0, 1] - M[1, 0], M[0, 0] + M[1, 1])
        return R @ Rotation.from_euler("z", th).as_matrix()
    best = max(symmetries, key=lambda S: np.trace(R_ref.T @ R @ S))
    return R @ best


def fuse_rotations(rotations: np.ndarray, weights: np.ndarray, symmetries: list[np.ndarray],
                   continuous_z: bool = False, iterations: int = 2) -> np.ndarray:
    """Symmetry-aware weighted rotation mean: align every rotation to the estimate (start:
    the highest-weighted one), take :func:`moakher_mean`, repeat ``iterations`` times."""
    R = np.asarray(rotations, float).reshape(-1, 3, 3)
    w = np.asarray(weights, float)
    ref = R[int(np.argmax(w))]
    for _ in range(max(iterations, 1)):
        aligned = np.stack([align_to_reference(r, ref, symmetries, continuous_z) for r in R])
        ref = moakher_mean(aligned, w)
    return ref


# --------------------------------------------------------------------------- association

class _Track:
    __slots__ = ("members", "wsum", "psum", "frames")

    def __init__(self):
        self.members: list[int] = []
        self.wsum = 0.0
        self.psum = np.zeros(3)
        self.frames: set[int] = set()

    def add(self, i: int, p: np.ndarray, w: float, frame: int) -> None:
        self.members.append(i)
        self.wsum += w
        self.psum += w * p
        self.frames.add(frame)

    def absorb(self, other: "_Track") -> None:
        self.members += other.members
        self.wsum += other.wsum
        self.psum += other.psum
        self.frames |= other.frames

    @property
    def position(self) -> np.ndarray:
        return self.psum / self.wsum


def _ray_cost(p_det: np.ndarray, cam_centre: np.ndarray, lamp_pos: np.ndarray,
              ray_weight: float) -> np.ndarray:
    """Distance (m) from a detection to lamps, the along-ray part scaled by ``ray_weight``."""
    ray = p_det - cam_centre
    ray = ray / max(np.linalg.norm(ray), 1e-12)
    off = lamp_pos - p_det
    along = off @ ray
    perp = off - along[:, None] * ray
    return np.sqrt((perp * perp).sum(1) + (ray_weight * along) ** 2)


def fuse_detections(detections: pd.DataFrame, frame_poses: pd.DataFrame, extrinsic: np.ndarray,
                    catalogue, camera, params: dict) -> dict[str, pd.DataFrame]:
    """Stage function (see the module docstring for inputs, outputs and the method).

    Parameters (``params``)
    -----------------------
    association_distance_m : the paper's association threshold (m).
    ray_weight : weight of the along-viewing-ray part of the distance (1 = Euclidean).
    min_score : detections below this score are ignored (on top of ``accepted``).
    min_detections : lamps with fewer associated detections are dropped.
    merge_reprojection_px : merge-pass gate on the median reprojection distance (px).
    """
    dist_max = float(params["association_distance_m"])
    ray_weight = float(params["ray_weight"])
    min_score = float(params["min_score"])
    min_det = int(params["min_detections"])
    merge_px = float(params["merge_reprojection_px"])
    T_D_C = np.asarray(extrinsic, float)

    det = detections
    if "accepted" in det.columns:
        det = det[det["accepted"].astype(bool)]
    det = det[det["score"].astype(float) >= min_score]
    poses = frame_poses.drop_duplicates("frame_id").set_index("frame_id")
    det = det[det["frame_id"].isin(poses.index)]
    det = det.sort_values(["frame_id", "det_id"], kind="stable").reset_index(drop=True)

    n = len(det)
    if n:
        T_W_D = poses_from_table(poses.loc[det["frame_id"].to_numpy()])
        T_C_O = poses_from_table(det)
        T_W_C = T_W_D @ T_D_C
        T_W_O = T_W_C @ T_C_O
    else:
        T_W_D = T_C_O = T_W_C = T_W_O = np.zeros((0, 4, 4))
    pos = T_W_O[:, :3, 3]
    cam = T_W_C[:, :3, 3]
    w = np.maximum(det["score"].to_numpy(float), 1e-9) if n else np.zeros(0)
    frames = det["frame_id"].to_numpy(int) if n else np.zeros(0, int)

    # Association, frame by frame (joint assignment within a frame).
    tracks: list[_Track] = []
    big = 1e9
    start = 0
    while start < n:
        stop = start
        while stop < n and frames[stop] == frames[start]:
            stop += 1
        idx = np.arange(start, stop)
        if tracks:
            L = np.stack([t.position for t in tracks])
            C = np.stack([_ray_cost(pos[i], cam[i], L, ray_weight) for i in idx])
            Cg = np.where(C <= dist_max, C, big)
            rows, cols = linear_sum_assignment(Cg)
            matched = {r: c for r, c in zip(rows, cols) if Cg[r, c] < big}
        else:
            matched = {}
        for r, i in enumerate(idx):
            if r in matched:
                tracks[matched[r]].add(i, pos[i], w[i], frames[i])
            else:
                t = _Track()
                t.add(i, pos[i], w[i], frames[i])
                tracks.append(t)
        start = stop

    # Merge pass: close, never co-observed, and reprojecting onto each other's detections.
    def reproj_px(a: _Track, b: _Track) -> float:
        """Median px distance, over b's detections, between b's detected lamp centre and
        a's fused centre reprojected into b's frame."""
        pa = np.append(a.position, 1.0)
        d = []
        for i in b.members:
            pc = invert(T_W_C[i]) @ pa          # T_C_O,j = T_D_C⁻¹ T_W_D,j⁻¹ T_W_O
            if pc[2] <= 1e-6:
                return math.inf
            uv_a = camera.project_undistorted(pc[None, :3])[0]
            uv_b = camera.project_undistorted(T_C_O[i][None, :3, 3])[0]
            d.append(np.linalg.norm(uv_a - uv_b))
        return float(np.median(d)) if d else math.inf

    merged = True
    while merged and len(tracks) > 1:
        merged = False
        P = np.stack([t.position for t in tracks])
        D = np.linalg.norm(P[:, None] - P[None], axis=-1)
        iu = np.argwhere(np.triu(D <= dist_max, k=1))
        for a, b in sorted(iu.tolist(), key=lambda ab: D[ab[0], ab[1]]):
            ta, tb = tracks[a], tracks[b]
            if ta.frames & tb.frames:
                continue
            if min(reproj_px(ta, tb), reproj_px(tb, ta)) <= merge_px:
                ta.absorb(tb)
                del tracks[b]
                merged = True
                break

    # Per lamp: model vote, symmetry-aware pose mean.
    models = getattr(catalogue, "models", {}) or {}
    order = {m: k for k, m in enumerate(models)}
    model_ids = det["model_id"].astype(str).to_numpy() if n else np.zeros(0, str)
    rows, lamp_of = [], np.full(n, -1, int)
    kept = [t for t in tracks if len(t.members) >= min_det]
    kept.sort(key=lambda t: min(t.members))          # first sighting (frame, det order)
    for lamp_id, t in enumerate(kept):
        m_idx = np.asarray(sorted(t.members))
        votes: dict[str, float] = {}
        for i in m_idx:
            votes[model_ids[i]] = votes.get(model_ids[i], 0.0) + float(w[i])
        winner = max(votes, key=lambda m: (votes[m], -order.get(m, len(order)), m))
        use = m_idx[model_ids[m_idx] == winner]
        ww = w[use]
        p = (ww[:, None] * pos[use]).sum(0) / ww.sum()
        model = models.get(winner)
        R = fuse_rotations(T_W_O[use, :3, :3], ww, symmetry_rotations(model),
                           continuous_z=getattr(model, "emitter_kind", "") == "circle")
        row = {"lamp_id": lamp_id, "model_id": winner, **pose_to_row(make_pose(R, p))}
        row.update(x=row["tx"], y=row["ty"], z=row["tz"], n_detections=int(len(m_idx)),
                   score=float(det["score"].to_numpy(float)[m_idx].mean()),
                   model_votes=json.dumps({k: round(v, 6) for k, v in sorted(votes.items())}),
                   frames=json.dumps(sorted({int(f) for f in frames[m_idx]})))
        rows.append(row)
        lamp_of[m_idx] = lamp_id

    lamps = pd.DataFrame(rows, columns=LAMP_COLUMNS)
    lamps = lamps.astype({"lamp_id": "int64", "n_detections": "int64"})
    assoc = pd.DataFrame({"frame_id": frames.astype("int64"),
                          "det_id": det["det_id"].to_numpy().astype("int64") if n else np.zeros(0, "int64"),
                          "lamp_id": lamp_of.astype("int64")}, columns=ASSOCIATION_COLUMNS)
    return {"lamps": lamps, "associations": assoc}
