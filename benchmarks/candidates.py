"""Candidates stage on synthetic surveys: recall, distractor rejection, corner error, speed.

Usage::

    PYOPENGL_PLATFORM=egl .venv/bin/python benchmarks/candidates.py \
        [--scenes lab,office] [--seeds 101] [--frames 40] [--sizes 640x480,800x600] \
        [--work /tmp/lampflow_bench_candidates] [--param name=value ...] [--dump lamps.csv]

Renders (or reuses, when present in ``--work``) one survey per scene × seed × size
with :func:`lampflow.synth.survey.write_survey`, decodes its ``frames.mp4`` as the
engine does, runs :func:`lampflow.stages.candidates.detect_candidates` per frame and
matches blobs to the ground-truth emitter polygons (:mod:`lampflow.evaluation`).

Figures (issue 5 acceptance):

* recall: lamps with emitter ≥ 90 % visible, ≤ 10 m, ≥ 10° elevation whose blob
  has a kept hypothesis (``recall_any``) / a kept hypothesis of the lamp's own
  model (``recall_model``);
* distractor rejection: blobs (windows, sun patches, monitors, floor reflections)
  of which less than 10 % is covered by ground-truth emitters of the frame
  (partially visible lamps included) that have no kept hypothesis;
* corner error: median over unoccluded (visible_fraction ≥ 0.99) matched lamps of
  the mean corner distance (px) of the fitted polygon to the true emitter, for all
  of them (``corner_err_med_px``) and for those the stage must find (≤ 10 m, ≥ 10°:
  ``corner_err_med_elig_px``), and for the eligible lamps wholly inside the image
  (``corner_err_med_inimage_elig_px``: the synth's visible fraction counts a lamp's own
  bezel, which hides >= 1 % at almost every oblique view). The ground truth is the *nominal* emitter; the synth
  renders every lamp with its dimensions off by ~1 % (synth.yaml ``scale``). Those figures
  use the first model row's corners of the matched blob (lampflow.evaluation); each pooled
  figure is followed by the same median over the corners of a row of the lamp's own model
  (``corner_error_own_px``; the bezel-lip correction makes a blob's corners differ by model);
* ms per frame (stage only, decoding excluded) and kept hypotheses per frame —
  what reaches the tensor stage.

``--dump CSV`` writes the pooled per-lamp table (every lamp-frame of every survey, with
``survey, model_id, eligible``, the fitted polygon ``fit_px`` the match used and the
ground-truth ``emitter_px``) for diagnosis of the corner error.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from shapely.geometry import Polygon, box  # noqa: E402
from shapely.ops import unary_union  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lampflow.camera import read_camera_yaml  # noqa: E402
from lampflow.catalogue import load_catalogue  # noqa: E402
from lampflow.evaluation import (corner_error_px, eligible_lamps, emitter_polygon, load_ground_truth,  # noqa: E402
                                 match_candidates, polygon_iou)
from lampflow.stages.candidates import DEFAULT_PARAMS, detect_candidates  # noqa: E402
from lampflow.transforms import invert, pose_from_tq, poses_from_table  # noqa: E402


def survey_dir(work: Path, scene: str, seed: int, frames: int, size: tuple[int, int]) -> Path:
    d = work / f"{scene}_s{seed}_f{frames}_{size[0]}x{size[1]}"
    if not (d / "ground_truth" / "visibility.csv").is_file():
        from lampflow.synth.survey import write_survey
        write_survey(scene, d, seed=seed, frames=frames, width=size[0], height=size[1])
    return d


def read_frames(path: Path):
    cap = cv2.VideoCapture(str(path))
    while True:
        ok, f = cap.read()
        if not ok:
            break
        yield cv2.cvtColor(f, cv2.COLOR_BGR2GRAY)
    cap.release()


def survey_frame_poses(d: Path) -> tuple[pd.DataFrame, np.ndarray]:
    """``(frame_poses, T_D_C)`` as the engine builds them for the stage: the survey's
    pose file (``T_W_D``, not the ground-truth camera poses) interpolated at each
    frame's time, and the survey's extrinsic (:func:`lampflow.engine.build_plan`)."""
    from lampflow.engine import _pipeline
    from lampflow.frames import open_frame_source
    from lampflow.poses import interpolate, read_tum
    from lampflow.survey import load_survey
    survey = load_survey(d / "survey.yaml", _pipeline(str(ROOT / "pipeline.yaml")))
    src = open_frame_source(survey.frames, survey.base, survey.path)
    ids = src.frame_ids
    tq, ok, _ = interpolate(read_tum(survey.poses), src.times[ids], survey.max_gap_s, survey.on_gap)
    table = pd.DataFrame(tq, columns=["tx", "ty", "tz", "qx", "qy", "qz", "qw"])
    table.insert(0, "frame_id", ids.astype(np.int64))
    return table[ok].reset_index(drop=True), survey.T_D_C


def _covered(poly: np.ndarray, lamp_area) -> float:
    """Fraction of a blob polygon's area covered by ground-truth emitters."""
    P = Polygon(poly).buffer(0)
    return float(P.intersection(lamp_area).area / P.area) if P.area > 0 else 1.0


def short_side_px(emitter_px) -> float:
    """Shortest side (px) of a ground-truth emitter polygon: below ~3 px the blob's
    width is set by blur and bloom, not by the emitter."""
    p = emitter_polygon(emitter_px)
    return float(np.min(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)))


def miss_cause(cands: pd.DataFrame, polys: dict, gt_poly: np.ndarray, blob_id: int) -> str:
    """Why a lamp got no kept hypothesis, as one label.

    * ``no_blob``: no blob's polygon overlaps the lamp's emitter (nothing of it passed the
      threshold and the opening, or it was merged away — then the overlap would count);
    * ``unmatched:<reason>``: blobs overlap it but none matches (IoU < 0.3: fragment,
      merged with another bright area, or polygon fit off); ``<reason>`` that of the blob
      overlapping most (its blob-only reason, or ``hyp`` when it had hypotheses);
    * a blob-only reason of the matched blob (``area``, ``no_peak``, ``border``, ``hull``);
    * ``filter:<reasons>``: the matched blob's hypotheses were all rejected; the reasons
      of its least-rejected hypothesis (fewest failing filters, then smallest reprojection).
    """
    if blob_id < 0:
        G = Polygon(gt_poly).buffer(0)
        best, over = None, 0.0
        for b, p in polys.items():
            P = Polygon(p).buffer(0)
            a = P.intersection(G).area if P.area > 0 else 0.0
            if a > over:
                best, over = b, a
        if best is None:
            return "no_blob"
        g = cands[cands["blob_id"] == best]
        h = g[g["hyp_id"] >= 0]
        return "unmatched:" + ("hyp" if len(h) else str(g["reason"].iloc[0]))
    g = cands[cands["blob_id"] == blob_id]
    h = g[g["hyp_id"] >= 0]
    if not len(h):
        return str(g["reason"].iloc[0])
    n = h["reason"].str.count(";") + (h["reason"] != "")
    best = h.assign(_n=n).sort_values(["_n", "reproj_px"]).iloc[0]
    return "filter:" + str(best["reason"])


def lamp_states(d: Path) -> dict:
    """``lamp_id → state`` (healthy, dim, aged = blackened tube ends, flicker) from the synth's record."""
    import yaml
    f = d / "ground_truth" / "synth.yaml"
    if not f.is_file():
        return {}
    lamps = (yaml.safe_load(f.read_text()) or {}).get("lamps", {}) or {}
    return {k: v.get("state", "") for k, v in lamps.items()}


def evaluate_survey(d: Path, catalogue, params: dict, use_poses: bool = True) -> dict:
    camera = read_camera_yaml(d / "camera.yaml")
    poses, T_D_C = survey_frame_poses(d) if use_poses else (None, None)
    gt, _ = load_ground_truth(d / "ground_truth")
    model_of = dict(zip(gt.lamps["lamp_id"], gt.lamps["model_id"]))
    state_of = lamp_states(d)
    T_W_O = {r.lamp_id: pose_from_tq([r.x, r.y, r.z, r.qx, r.qy, r.qz, r.qw]) for r in gt.lamps.itertuples()}
    T_W_C = gt.camera_poses[["tx", "ty", "tz", "qx", "qy", "qz", "qw"]].to_numpy(float)
    lamp_rows, blob_rows, times, kept_counts = [], [], [], []
    for fid, frame in enumerate(read_frames(d / "frames.mp4")):
        t0 = time.perf_counter()
        fp = poses[poses["frame_id"] == fid].drop(columns="frame_id") if poses is not None else None
        cands = detect_candidates(frame, camera, catalogue, params, fp, T_D_C)["candidates"]
        times.append(time.perf_counter() - t0)
        kept_counts.append(int(cands["kept"].sum()))
        vis = gt.visibility[gt.visibility["frame_id"] == fid].reset_index(drop=True)
        lamps, blobs = match_candidates(cands, vis, min_iou=0.3)
        kept_models = cands[cands["kept"]].groupby("blob_id")["model_id"].apply(set).to_dict()
        lamps["model_ok"] = [model_of.get(l) in kept_models.get(b, set())
                             for l, b in zip(lamps["lamp_id"], lamps["blob_id"])]
        # pose quality: smallest relative translation error of the kept hypotheses of the
        # lamp's own model (NaN when none), against the exact T_C_O = T_C_W · T_W_O
        T_C_W = invert(pose_from_tq(T_W_C[fid]))
        terr = []
        for l, b in zip(lamps["lamp_id"], lamps["blob_id"]):
            h = cands[cands["kept"] & (cands["blob_id"] == b) & (cands["model_id"] == model_of.get(l))]
            if b < 0 or not len(h):
                terr.append(np.nan)
                continue
            t_true = (T_C_W @ T_W_O[l])[:3, 3]
            terr.append(float(np.min(np.linalg.norm(poses_from_table(h)[:, :3, 3] - t_true, axis=1))
                              / np.linalg.norm(t_true)))
        lamps["t_err_rel"] = terr
        # corner error of the corners of a row of the lamp's own model (a kept one first): with the
        # bezel-lip correction (stages/candidates.py, refine_lip_pose) each model's rows carry their
        # own corners, while corner_error_px is the first model row's (model_1's for every blob)
        own_err = []
        gt_px = dict(zip(vis["lamp_id"], vis["emitter_px"]))
        for l, b in zip(lamps["lamp_id"], lamps["blob_id"]):
            h = cands[(cands["blob_id"] == b) & (cands["model_id"] == model_of.get(l))] if b >= 0 else cands.iloc[:0]
            if not len(h):
                own_err.append(np.nan)
                continue
            h = h.sort_values("kept", ascending=False, kind="stable")
            own_err.append(corner_error_px(np.asarray(json.loads(h["corners_px"].iloc[0]), float),
                                           np.asarray(json.loads(gt_px[l]), float)))
        lamps["corner_error_own_px"] = own_err
        lamps["frame_id"] = fid
        lamps["state"] = [state_of.get(l, "") for l in lamps["lamp_id"]]
        short = dict(zip(vis["lamp_id"], [short_side_px(e) for e in vis["emitter_px"]]))
        frame_box = box(-0.5, -0.5, camera.width - 0.5, camera.height - 0.5)
        inside = dict(zip(vis["lamp_id"], [_covered(emitter_polygon(e), frame_box) for e in vis["emitter_px"]]))
        lamps["in_image"] = [inside.get(l, np.nan) for l in lamps["lamp_id"]]
        lamps["short_px"] = [short.get(l, np.nan) for l in lamps["lamp_id"]]
        why = []
        for l, b in zip(lamps["lamp_id"], lamps["blob_id"]):
            h = cands[(cands["blob_id"] == b) & (cands["model_id"] == model_of.get(l))]
            if len(h):
                best = h.loc[h["reproj_px"].idxmin()]
                why.append(f"{best['reason']} tilt={best['tilt_deg']:.1f} roll={best['roll_deg']:.1f} "
                           f"wtilt={best['world_tilt_deg']:.1f} "
                           f"rp={best['reproj_px']:.2f} d={best['distance_m']:.1f}")
            else:   # no hypothesis of its model: the blob-only reason (border, no_peak, area, hull)
                g = cands[cands["blob_id"] == b]
                why.append(str(g["reason"].iloc[0]) if b >= 0 and len(g) else "")
        lamps["why"] = why
        # for --dump: the survey, the lamp's model, the fitted polygon the match used and the
        # ground-truth emitter polygon (JSON, frame px)
        fit_of = {}
        for b, g in cands.groupby("blob_id"):
            wm = g[g["model_id"] != ""]
            fit_of[b] = (wm if len(wm) else g)["corners_px"].iloc[0]
        lamps["survey"] = d.name
        lamps["model_id"] = [model_of.get(l, "") for l in lamps["lamp_id"]]
        lamps["fit_px"] = [fit_of.get(b, "") if b >= 0 else "" for b in lamps["blob_id"]]
        lamps["emitter_px"] = [vis.set_index("lamp_id")["emitter_px"].get(l, "") for l in lamps["lamp_id"]]
        gt_polys = [emitter_polygon(s) for s in vis["emitter_px"]]
        polys = {b: emitter_polygon(g["corners_px"].iloc[0]) for b, g in cands.groupby("blob_id")}
        gt_of = dict(zip(vis["lamp_id"], gt_polys))
        lamps["cause"] = [miss_cause(cands, polys, gt_of[l], b) if not k else ""
                          for l, b, k in zip(lamps["lamp_id"], lamps["blob_id"], lamps["kept"])]
        lamp_area = unary_union([Polygon(g).buffer(0) for g in gt_polys]) if gt_polys else Polygon()
        blobs["any_overlap"] = [_covered(polys[b], lamp_area) >= 0.1 for b in blobs["blob_id"]]
        blobs["frame_id"] = fid
        lamp_rows.append(lamps)
        blob_rows.append(blobs)
    lamps = pd.concat(lamp_rows, ignore_index=True)
    blobs = pd.concat(blob_rows, ignore_index=True)
    # frames without lamps or blobs give empty (object-typed) pieces: restore the dtypes
    lamps = lamps.astype({"kept": bool, "model_ok": bool, "t_err_rel": float})
    blobs = blobs.astype({"kept": bool, "any_overlap": bool})
    elig = lamps[eligible_lamps(lamps)]
    distractors = blobs[~blobs["any_overlap"].astype(bool)]
    unocc = lamps[(lamps["visible_fraction"] >= 0.99) & (lamps["blob_id"] >= 0)]
    unocc_elig = unocc[eligible_lamps(unocc)]
    # the synth's visible_fraction counts the lamp's own bezel, which hides >= 1 % of the lit
    # emitter at almost every oblique view: also the eligible lamps wholly inside the image
    inimage_elig = elig[(elig["in_image"] >= 0.999) & (elig["blob_id"] >= 0)]
    return {
        "survey": d.name, "frames": len(times),
        "eligible": len(elig), "recall_any": float(elig["kept"].mean()) if len(elig) else float("nan"),
        "recall_model": float(elig["model_ok"].mean()) if len(elig) else float("nan"),
        "distractors": len(distractors),
        "distractor_rejected": float((~distractors["kept"].astype(bool)).mean()) if len(distractors) else float("nan"),
        "corner_err_med_px": float(unocc["corner_error_px"].median()) if len(unocc) else float("nan"),
        "n_unoccluded": len(unocc),
        "corner_err_med_elig_px": float(unocc_elig["corner_error_px"].median()) if len(unocc_elig) else float("nan"),
        "n_unocc_elig": len(unocc_elig),
        "corner_err_med_inimage_elig_px": (float(inimage_elig["corner_error_px"].median()) if len(inimage_elig)
                                           else float("nan")),
        "n_inimage_elig": len(inimage_elig),
        "ms_per_frame": 1000 * float(np.mean(times)), "ms_p95": 1000 * float(np.percentile(times, 95)),
        "kept_per_frame": float(np.mean(kept_counts)), "kept_max": int(np.max(kept_counts)),
        "_missed": elig[~elig["kept"]][["frame_id", "lamp_id", "state", "gain", "distance_m", "elevation_deg",
                                         "visible_fraction", "in_image", "short_px", "blob_id", "iou", "cause",
                                         "why"]],
        "_lamps": lamps, "_elig": elig, "_unocc": unocc, "_inimage_elig": inimage_elig, "_times": times,
        "_kept": kept_counts,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="lab,office")
    ap.add_argument("--seeds", default="101")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--sizes", default="640x480,800x600")
    ap.add_argument("--work", type=Path, default=Path("/tmp/lampflow_bench_candidates"))
    ap.add_argument("--param", action="append", default=[], help="override a stage parameter: name=value")
    ap.add_argument("--show-missed", action="store_true")
    ap.add_argument("--dump", type=Path, default=None,
                    help="write the pooled per-lamp table (every survey's lamp-frames, with the fitted and "
                         "ground-truth polygons) to this CSV")
    ap.add_argument("--no-poses", action="store_true",
                    help="do not give the stage the frame poses (camera-frame filters only)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    params = dict(DEFAULT_PARAMS)
    for kv in args.param:
        k, v = kv.split("=", 1)
        if isinstance(DEFAULT_PARAMS.get(k), str):
            params[k] = v
        else:
            params[k] = type(DEFAULT_PARAMS[k])(float(v)) if k in DEFAULT_PARAMS else float(v)
    catalogue, _ = load_catalogue(ROOT / "catalogue" / "lamps.yaml")
    rows, pooled = [], []
    for size in [tuple(int(x) for x in s.split("x")) for s in args.sizes.split(",")]:
        for scene in args.scenes.split(","):
            for seed in [int(s) for s in args.seeds.split(",")]:
                d = survey_dir(args.work, scene, seed, args.frames, size)
                r = evaluate_survey(d, catalogue, params, not args.no_poses)
                missed = r.pop("_missed")
                pooled.append({k: r.pop(k) for k in ("_lamps", "_elig", "_unocc", "_inimage_elig", "_times",
                                                     "_kept")})
                if args.show_missed and len(missed):
                    print(f"missed in {d.name}:\n{missed.to_string(index=False)}")
                rows.append(r)
    df = pd.DataFrame(rows)
    with pd.option_context("display.width", 220, "display.max_columns", 30):
        print("params:", json.dumps({k: params[k] for k in sorted(params)}))
        print(df.round(3).to_string(index=False))
        tot_e = df["eligible"].sum()
        print(f"overall: recall_any {np.nansum(df.recall_any * df.eligible) / tot_e:.3f} "
              f"recall_model {np.nansum(df.recall_model * df.eligible) / tot_e:.3f} over {tot_e} lamp-frames; "
              f"distractors rejected {np.nansum(df.distractor_rejected * df.distractors) / max(df.distractors.sum(), 1):.3f} "
              f"of {df.distractors.sum()}; corner error median (per survey) all unoccluded "
              f"{df.corner_err_med_px.median():.2f} px, eligible unoccluded {df.corner_err_med_elig_px.median():.2f} px; "
              f"ms/frame {df.ms_per_frame.mean():.1f}; kept hypotheses/frame {df.kept_per_frame.mean():.2f}")
    # pooled over every survey (lamp-frames, not per-survey medians)
    elig = pd.concat([p["_elig"] for p in pooled], ignore_index=True)
    unocc = pd.concat([p["_unocc"] for p in pooled], ignore_index=True)
    unocc_e = unocc[eligible_lamps(unocc)]
    inimage_e = pd.concat([p["_inimage_elig"] for p in pooled], ignore_index=True)
    print(f"pooled: recall_any {elig['kept'].mean():.4f} ({int(elig['kept'].sum())}/{len(elig)}), "
          f"recall_model {elig['model_ok'].mean():.4f}; recall_any of eligible lamps with emitter short side "
          f">= 3 px {elig[elig.short_px >= 3]['kept'].mean():.4f} ({int(elig[elig.short_px >= 3]['kept'].sum())}/"
          f"{int((elig.short_px >= 3).sum())})")
    if args.dump is not None:
        allp = pd.concat([p["_lamps"] for p in pooled], ignore_index=True)
        allp["eligible"] = eligible_lamps(allp).to_numpy()
        args.dump.parent.mkdir(parents=True, exist_ok=True)
        allp.to_csv(args.dump, index=False)
        print(f"dumped {len(allp)} lamp-frames to {args.dump}")
    missed = elig[~elig["kept"]]
    if len(missed):
        print(f"pooled causes of the {len(missed)} missed eligible lamp-frames (miss_cause): "
              + ", ".join(f"{c} {n}" for c, n in missed["cause"].value_counts().items()))
    by_state = elig.groupby("state")["kept"].agg(["mean", "sum", "size"])
    print("pooled recall_any by lamp state (flicker: a failing tube, per-frame drops to 5–100 %): "
          + ", ".join(f"{st or '?'} {r['mean']:.4f} ({int(r['sum'])}/{int(r['size'])})" for st, r in by_state.iterrows()))
    # flickering lamps by their gain that frame (synth visibility.csv ``gain``): the lamp-frames
    # eligible but for the gain criterion (evaluation.MIN_LIT_GAIN), so the level can be checked
    allp = pd.concat([p["_lamps"] for p in pooled], ignore_index=True)
    if "gain" in allp.columns and (allp["gain"] < 1).any():
        geo = allp[eligible_lamps(allp, min_gain=0.0) & (allp["gain"] < 1)]
        bins = pd.cut(geo["gain"], [0.0, 0.1, 0.3, 0.5, 0.7, 1.0], right=False)
        by_gain = geo.groupby(bins, observed=True)["kept"].agg(["mean", "sum", "size"])
        print("pooled recall_any of flickering lamp-frames by gain (eligible but for the gain): "
              + ", ".join(f"[{b.left:.1f}, {b.right:.1f}) {r['mean']:.3f} ({int(r['sum'])}/{int(r['size'])})"
                          for b, r in by_gain.iterrows()))
    # surveys rendered before the synth's in-image share was exact (visible_fraction counted
    # rasterised pixels, capped at 1) over-count thin polygons: some "eligible" lamps have a
    # good part of their emitter outside the image (none should with newer surveys)
    out = elig["in_image"] < 0.9
    if out.any():
        print(f"pooled: {int(out.sum())} eligible lamp-frames have < 90 % of their ground-truth emitter polygon "
              f"inside the image ({int((out & ~elig['kept']).sum())} of them missed); recall_any without them "
              f"{elig[~out]['kept'].mean():.4f} ({int(elig[~out]['kept'].sum())}/{int((~out).sum())})")
    ok = elig["t_err_rel"] < 0.1
    print(f"pooled: eligible lamp-frames with a kept own-model hypothesis within 10 % of the true distance "
          f"{ok.mean():.4f} ({int(ok.sum())}/{len(elig)}); median relative translation error of the best kept "
          f"own-model hypothesis {elig['t_err_rel'].median():.3f}")
    for name, u in (("unoccluded", unocc), ("unoccluded eligible", unocc_e),
                    ("eligible wholly in the image", inimage_e)):
        by = u.groupby("state")["corner_error_px"].agg(["median", "size"]).round(3).to_dict("index")
        print(f"pooled corner error median, {name}: all {u['corner_error_px'].median():.3f} px (n={len(u)}); "
              f"by lamp state {by}")
        if "corner_error_own_px" in u.columns:
            byo = u.groupby("state")["corner_error_own_px"].agg(["median", "size"]).round(3).to_dict("index")
            print(f"  ... corners of the lamp's own model's row: all {u['corner_error_own_px'].median():.3f} px "
                  f"(n={int(u['corner_error_own_px'].notna().sum())}); by lamp state {byo}")
    for size in sorted({r["survey"].rsplit("_", 1)[1] for r in rows}):
        t = np.concatenate([p["_times"] for p, r in zip(pooled, rows) if r["survey"].endswith(size)])
        k = np.concatenate([p["_kept"] for p, r in zip(pooled, rows) if r["survey"].endswith(size)])
        print(f"{size}: {1000 * t.mean():.1f} ms/frame (median {1000 * np.median(t):.1f}, p95 "
              f"{1000 * np.percentile(t, 95):.1f}) over {len(t)} frames; kept hypotheses/frame mean "
              f"{k.mean():.2f}, median {np.median(k):.0f}, max {k.max()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
