"""Reports (issue 9): metrics on a constructed case, and the whole pipeline on a small synthetic survey.

* the metrics of ``stages/reports.py`` on hand-built inputs with known answers;
* on a rendered 16-frame demo survey run end to end with ``lampflow run``: the confusion
  matrix equals an independent hand count from the published detections, the page loads
  in headless Chromium with every image inlined and nothing fetched, and ``lampflow
  report`` computes nothing (the cache's run ids are unchanged).
"""
from __future__ import annotations

import base64
import io
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation
from shapely.geometry import Polygon

from lampflow.catalogue import load_catalogue
from lampflow.cli import main as lampflow_main
from lampflow.evaluation import GroundTruth
from lampflow.transforms import make_pose, pose_to_row, poses_from_table
from lampflow.stages.reports import build_reports, tensor_comparison, timing
from test_engine import run_ids

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
CATALOGUE, _ = load_catalogue(ROOT / "catalogue" / "lamps.yaml")


def _camera():
    from lampflow.synth.survey import default_camera
    return default_camera(640, 480)


# ------------------------------------------------------------------------------ constructed case
def _R_ceiling(yaw_deg: float) -> np.ndarray:
    """R_W_O of a ceiling lamp: +z_O (emission) pointing down, turned by yaw about the vertical."""
    return Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix() @ Rotation.from_euler("x", 180, degrees=True).as_matrix()


def constructed_case():
    """Camera at the world origin looking up (T_W_C: camera z = world +z), three true lamps.

    A (model_1) detected correctly; B (model_4, same emitter as model_1) detected as model_1
    (wrong model); C (model_3) detected only by a rejected detection (missed); one accepted
    detection (model_3) on no lamp (false). Fused: A (180° turned: same physical lamp, 0.1 m
    off), B as model_1 (0.2 m off), a duplicate of A (0.3 m off), a lamp on nothing.
    """
    cam = _camera()
    T_W_C = np.eye(4)           # camera z along world +z: looking straight up at the ceiling
    truth = {"A": ("model_1", [0.3, 0.4, 3.0], 10.0), "B": ("model_4", [-0.8, -0.5, 3.0], 80.0),
             "C": ("model_3", [0.9, -0.6, 3.0], 0.0)}
    gt_rows, vis_rows, T_W_O = [], [], {}
    for lid, (m, p, yaw) in truth.items():
        T = make_pose(_R_ceiling(yaw), p)
        T_W_O[lid] = T
        row = pose_to_row(T)
        gt_rows.append({"lamp_id": lid, "model_id": m, "x": p[0], "y": p[1], "z": p[2], "qx": row["qx"],
                        "qy": row["qy"], "qz": row["qz"], "qw": row["qw"], "space_id": "S1"})
        T_C_O = np.linalg.inv(T_W_C) @ T
        uv = cam.project(T_C_O, CATALOGUE[m].emitter_corners)
        vis_rows.append({"frame_id": 0, "lamp_id": lid, "visible_fraction": 1.0, "distance_m": float(np.linalg.norm(p)),
                         "elevation_deg": 70.0, "emitter_px": json.dumps(uv.round(2).tolist())})
    gt = GroundTruth(lamps=pd.DataFrame(gt_rows), visibility=pd.DataFrame(vis_rows),
                     camera_poses=pd.DataFrame({"frame_id": [0], "t": [0.0], **pose_to_row(T_W_C)}))

    def det(det_id, model, T, accepted, score):
        T_C_O = np.linalg.inv(T_W_C) @ T
        return {"frame_id": 0, "det_id": det_id, "blob_id": det_id, "model_id": model, **pose_to_row(T_C_O),
                "score": score, "iterations": 5, "converged": True, "accepted": accepted,
                "reason": "" if accepted else "score_below_threshold", "scores": "{}",
                "distance_m": float(np.linalg.norm(T_C_O[:3, 3])), "elevation_deg": 70.0, "fdcm_model_id": model}
    nowhere = make_pose(_R_ceiling(0), [-1.5, 1.2, 3.0])
    detections = pd.DataFrame([det(0, "model_1", T_W_O["A"], True, 0.92), det(1, "model_1", T_W_O["B"], True, 0.80),
                               det(2, "model_3", nowhere, True, 0.70), det(3, "model_3", T_W_O["C"], False, 0.40)])
    flip = make_pose(Rotation.from_euler("z", 180, degrees=True), [0, 0, 0])

    def lamp(i, model, T, dx):
        T = T.copy()
        T[0, 3] += dx
        r = pose_to_row(T)
        return {"lamp_id": i, "model_id": model, **r, "x": r["tx"], "y": r["ty"], "z": r["tz"], "n_detections": 3,
                "score": 0.8, "model_votes": "{}", "frames": "[0]"}
    lamps = pd.DataFrame([lamp(0, "model_1", T_W_O["A"] @ flip, 0.1), lamp(1, "model_1", T_W_O["B"], 0.2),
                          lamp(2, "model_1", T_W_O["A"], 0.3), lamp(3, "model_3", nowhere, 0.0)])
    assignments = pd.DataFrame({"lamp_id": [0, 1, 2, 3], "space_id": ["S1", "S1", "S1", ""],
                                "method": ["inside"] * 3 + ["unassigned"], "distance_m": [0.0, 0.0, 0.0, 2.0]})
    candidates = pd.DataFrame({"frame_id": [0, 0, 0, 0, 0], "blob_id": [0, 1, 2, 3, 4], "hyp_id": [0, 1, 2, 3, -1],
                               "model_id": ["model_1", "model_1", "model_3", "model_3", ""],
                               "corners_px": [vis_rows[0]["emitter_px"]] * 5, "kept": [True] * 4 + [False]})
    frame_index = pd.DataFrame({"frame_id": [0, 1, 2], "t": [0.0, 0.1, 0.2], "status": ["ok", "skipped", "skipped"],
                                "reason": ["", "after_poses", "decode_error"]})
    return dict(detections=detections, candidates=candidates,
                rois=pd.DataFrame({"frame_id": [0], "roi_id": [0], "x0": [10], "y0": [10], "x1": [60], "y1": [50]}),
                lamps=lamps, associations=pd.DataFrame({"frame_id": [0, 0, 0], "det_id": [0, 1, 2], "lamp_id": [0, 1, 3]}),
                assignments=assignments, gbxml=b"<gbXML/>", catalogue=CATALOGUE, ground_truth=gt,
                frame_index=frame_index, frame_samples={}, camera=cam,
                frame_poses=pd.DataFrame({"frame_id": [0], "t": [0.0], **pose_to_row(np.eye(4))}),
                extrinsic=T_W_C, building=None, templates=None)


def test_metrics_on_constructed_case():
    inputs = constructed_case()
    files = build_reports(**inputs, params={})["report"]
    m = json.loads(files["metrics.json"])
    assert set(m) == {"frames", "pipeline", "inventory", "totals", "lamps", "ground_truth", "params"}
    assert m["frames"] == {"total": 3, "ok": 1, "skipped": 2, "skipped_by_reason": {"after_poses": 1, "decode_error": 1}}
    assert m["pipeline"]["blobs"] == 5 and m["pipeline"]["hypotheses"] == 4 and m["pipeline"]["hypotheses_kept"] == 4
    assert m["pipeline"]["detections"] == 4 and m["pipeline"]["detections_accepted"] == 3
    assert m["pipeline"]["lamps"] == 4 and m["pipeline"]["lamps_unassigned"] == 1
    assert m["pipeline"]["lamps_by_model"] == {"model_1": 3, "model_3": 1}

    d = m["ground_truth"]["detection"]
    assert (d["n_eligible"], d["n_eligible_detected"], d["n_accepted"], d["n_true_positive"]) == (3, 2, 3, 2)
    assert d["recall"] == pytest.approx(2 / 3) and d["precision"] == pytest.approx(2 / 3)
    ident = m["ground_truth"]["identification"]
    assert (ident["n_matched"], ident["n_correct"], ident["n_wrong"], ident["below_score"]) == (2, 1, 1, 1)
    assert ident["accuracy"] == pytest.approx(0.5)
    cm = pd.DataFrame(ident["confusion"]["counts"], index=ident["confusion"]["rows"],
                      columns=ident["confusion"]["columns"])
    assert list(cm.index) == ["model_1", "model_2", "model_3", "model_4", "false"]
    assert list(cm.columns) == ["model_1", "model_2", "model_3", "model_4", "missed"]
    expected = {("model_1", "model_1"): 1, ("model_4", "model_1"): 1, ("false", "model_3"): 1, ("model_3", "missed"): 1}
    for r in cm.index:
        for c in cm.columns:
            assert cm.loc[r, c] == expected.get((r, c), 0), (r, c)

    L = m["ground_truth"]["lamps"]
    assert (L["n_truth"], L["n_fused"], L["n_matched"], L["duplicates"]) == (3, 4, 2, 1)
    assert L["recall"] == pytest.approx(2 / 3) and L["precision"] == pytest.approx(0.5)
    assert L["model_accuracy"] == pytest.approx(0.5)
    assert L["position_error_m"]["median"] == pytest.approx(0.15) and L["position_error_m"]["max"] == pytest.approx(0.2)
    # lamp 0 is lamp A turned by 180° about its normal: the same physical lamp (emitter symmetry)
    assert L["orientation_error_deg"]["max"] == pytest.approx(0.0, abs=1e-6)
    inv = {r["space_id"]: r for r in m["inventory"]}
    assert inv["S1"]["lamps"] == 3 and inv["S1"]["truth"] == 3
    assert inv["S1"]["truth_by_model"] == {"model_1": 1, "model_3": 1, "model_4": 1}
    assert inv[""]["lamps"] == 1 and inv[""]["truth"] == 0
    assert inv["S1"]["power_w"] == pytest.approx(3 * CATALOGUE["model_1"].meta["luminaire_power_w"])
    assert L["spaces_correct"] == 1 and L["spaces_total"] == 1     # S1: 3 found, 3 true ...
    assert L["spaces_correct_by_model"] == 0                         # ... but 3× model_1 against 1 of each

    # per fused lamp: Space, distance outside, what it is against the truth
    per = {r["lamp_id"]: r for r in m["lamps"]}
    assert [per[i]["truth"] for i in range(4)] == ["matched", "matched", "duplicate", "false"]
    assert [per[i]["truth_lamp_id"] for i in range(4)] == ["A", "B", "A", None]
    assert per[1]["truth_model_id"] == "model_4" and per[1]["model_id"] == "model_1"
    assert per[0]["position_error_m"] == pytest.approx(0.1) and per[2]["position_error_m"] == pytest.approx(0.3)
    assert per[0]["orientation_error_deg"] == pytest.approx(0.0, abs=1e-6)
    assert [per[i]["outside_m"] for i in range(4)] == [None, None, None, 2.0]
    page = files["index.html"].decode()
    assert "outside every Space (2.0 m away)" in page and page.count('<tr class="out">') == 1
    # the inventory shows a true model that was never found (S1: model_3 and model_4, 0 found)
    s1 = page[page.index("<b>S1</b>"):page.index("outside every Space")]
    assert s1.count("<tr>") == 3 and ">model_4<" in s1

    lamps_csv = pd.read_csv(io.BytesIO(files["lamps.csv"]), keep_default_na=False)
    assert list(lamps_csv.columns) == ["lamp_id", "model_id", "x", "y", "z", "qx", "qy", "qz", "qw", "score",
                                       "n_detections", "space_id"]
    assert lamps_csv["space_id"].tolist() == ["S1", "S1", "S1", ""]
    dets = pd.read_parquet(io.BytesIO(files["detections.parquet"]))
    assert dets["gt_lamp_id"].tolist() == ["A", "B", "", ""] and dets["correct"].tolist() == [True, False, False, False]
    assert dets["lamp_id"].tolist() == [0, 1, 3, -1]
    for name in ("confusion.png", "scatter_distance_angle.png", "scatter_distance_score.png",
                 "scatter_angle_score.png", "recall_bins.png", "map.png", "index.html", "building.xml"):
        assert name in files
    # deterministic: the same inputs give byte-identical files
    assert build_reports(**constructed_case(), params={})["report"] == files


def test_without_ground_truth_metrics_say_so():
    inputs = constructed_case()
    inputs["ground_truth"] = None
    files = build_reports(**inputs, params={})["report"]
    m = json.loads(files["metrics.json"])
    assert m["ground_truth"] is None and "confusion.png" not in files
    assert all(r["truth"] is None for r in m["inventory"])


# ------------------------------------------------------------------------------ whole pipeline
# a coarse, quick run: the tests check the reports' bookkeeping, not the detector's accuracy
FAST = """params:
  templates: {view_step_deg: 20.0}
  tensors: {view_neighbours: 2}
  selection: {depth_search_steps: 0, view_neighbours: 2}
  refinement: {max_iterations: 10, runner_up_margin: 0.0, max_points: 150}
  tensor_comparison: {whole_image_frames: 2}
"""
N_FRAMES = 8


@pytest.fixture(scope="module")
def run_survey(tmp_path_factory):
    """A short rendered demo survey run end to end (sync scheduler)."""
    from lampflow.synth import write_survey

    root = tmp_path_factory.mktemp("reports")
    survey = write_survey("demo", root / "survey", seed=3, frames=N_FRAMES)
    survey.write_text(survey.read_text() + FAST)
    cache, reports = root / "cache", root / "reports"
    rc = lampflow_main(["run", str(survey), "--scheduler", "sync", "--quiet", "--cache", str(cache),
                        "--reports", str(reports)])
    assert rc == 0
    return survey, cache, reports


def _hand_confusion(dets: pd.DataFrame, survey: Path, min_iou=0.5, min_vis=0.9, max_d=10.0, min_el=10.0):
    """Independent count: project each accepted detection's emitter, greedy IoU match per frame."""
    cam = _camera()
    vis = pd.read_csv(survey.parent / "ground_truth" / "visibility.csv", dtype={"lamp_id": str})
    model_of = dict(pd.read_csv(survey.parent / "ground_truth" / "lamps.csv", dtype=str)[["lamp_id", "model_id"]].values)
    cells: dict[tuple[str, str], int] = {}
    acc = dets[dets["accepted"]]
    T = poses_from_table(acc)
    for fid in sorted(set(dets["frame_id"]) | set(vis["frame_id"])):
        v = vis[vis["frame_id"] == fid].sort_values("lamp_id")
        rows = [i for i in range(len(acc)) if acc["frame_id"].iloc[i] == fid]
        pairs = []
        for i in rows:
            p = Polygon(cam.project(T[i], CATALOGUE[acc["model_id"].iloc[i]].emitter_corners))
            for j, (_, g) in enumerate(v.iterrows()):
                q = Polygon(json.loads(g["emitter_px"]))
                iou = p.intersection(q).area / p.union(q).area
                if iou >= min_iou:
                    pairs.append((-iou, i, j))
        used_i, used_j = set(), set()
        for _, i, j in sorted(pairs):
            if i not in used_i and j not in used_j:
                used_i.add(i), used_j.add(j)
                key = (model_of[v["lamp_id"].iloc[j]], acc["model_id"].iloc[i])
                cells[key] = cells.get(key, 0) + 1
        for i in set(rows) - used_i:
            key = ("false", acc["model_id"].iloc[i])
            cells[key] = cells.get(key, 0) + 1
        for j, (_, g) in enumerate(v.iterrows()):
            if j not in used_j and g["visible_fraction"] >= min_vis and g["distance_m"] <= max_d \
                    and g["elevation_deg"] >= min_el:
                key = (model_of[g["lamp_id"]], "missed")
                cells[key] = cells.get(key, 0) + 1
    return cells


def test_confusion_matrix_equals_hand_count(run_survey):
    survey, _, reports = run_survey
    m = json.loads((reports / "metrics.json").read_text())
    dets = pd.read_parquet(reports / "detections.parquet")
    assert m["pipeline"]["detections"] == len(dets)
    conf = m["ground_truth"]["identification"]["confusion"]
    got = {(r, c): n for r, row in zip(conf["rows"], conf["counts"]) for c, n in zip(conf["columns"], row) if n}
    hand = _hand_confusion(dets, survey)
    assert got == hand
    assert sum(n for (r, c), n in got.items() if c != "missed") == int(dets["accepted"].sum())
    assert sum(hand.values()) > 0


def test_outputs_and_timing_files(run_survey):
    survey, cache, reports = run_survey
    names = {p.name for p in reports.iterdir()}
    assert {"lamps.csv", "detections.parquet", "building.xml", "metrics.json", "index.html", "confusion.png",
            "map.png", "timing.html", "timing.json", "tensor_times.png"} <= names
    lamps = pd.read_csv(reports / "lamps.csv")
    m = json.loads((reports / "metrics.json").read_text())
    assert len(lamps) == m["pipeline"]["lamps"] == m["totals"]["lamps"]
    t = json.loads((reports / "timing.json").read_text())
    assert {"candidates", "tensors", "selection", "refinement", "reports"} <= set(t["stages"])
    assert t["stages"]["tensors"]["frames"] == N_FRAMES and t["stages"]["tensors"]["frame_median_ms"] > 0
    assert t["cache_bytes"] >= sum(v["bytes"] for v in t["stages"].values()) > 0
    assert len(t["tensors"]["samples"]) == 2          # tensor_comparison: {whole_image_frames: 2}
    assert all(s["whole"]["pixels"] == 640 * 480 for s in t["tensors"]["samples"])
    rois = pd.concat([pd.read_parquet(f) for f in (cache / "objects" / "tensors").glob("*/rois.parquet")])
    for s in t["tensors"]["samples"]:          # the ROIs timed at report time are the run's ROIs of that frame
        r = rois[rois["frame_id"] == s["frame_id"]]
        if len(r):
            assert s["rois"]["n"] == s["rois_recorded"]["n"] == len(r)
            assert s["rois_recorded"]["total_ms"] == pytest.approx(r["total_ms"].sum())
    # every fused lamp is listed, with its Space as in lamps.csv
    assert [r["lamp_id"] for r in m["lamps"]] == lamps["lamp_id"].tolist()
    assert [r["space_id"] for r in m["lamps"]] == lamps["space_id"].fillna("").tolist()


def _chromium(url: str, tmp: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                           "--disable-background-networking", "--disable-component-update", "--disable-sync",
                           f"--user-data-dir={tmp / 'chromium-profile'}", "--enable-logging=stderr", "--v=0",
                           "--window-size=1280,2400", *extra, url], capture_output=True, text=True, timeout=120)


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (make system)")
@pytest.mark.parametrize("page", ["index.html", "timing.html"])
def test_page_loads_in_headless_chromium(run_survey, tmp_path, page):
    _, _, reports = run_survey
    url = (reports / page).as_uri()
    shot = tmp_path / "shot.png"
    res = _chromium(url, tmp_path, f"--screenshot={shot}")
    assert res.returncode == 0, res.stderr[-2000:]
    assert shot.stat().st_size > 10_000        # a rendered page, not a blank one
    bad = [l for l in res.stderr.splitlines() if re.search(r"net::ERR_|Failed to load|Not allowed to load", l)]
    assert not bad, bad
    dom = _chromium(url, tmp_path, "--dump-dom").stdout
    imgs = re.findall(r"<img[^>]*\ssrc=\"([^\"]*)\"", dom)
    assert len(imgs) >= (8 if page == "index.html" else 1)
    for src in imgs:                          # every image inlined, decodable PNG
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    text = (reports / page).read_text()
    assert not re.search(r"(src|href)=\"(https?:)?//", text) and "<script" not in text


def test_report_computes_nothing(run_survey, tmp_path):
    survey, cache, reports = run_survey
    before = run_ids(cache)
    index = (reports / "index.html").read_bytes()
    out = tmp_path / "again"
    assert lampflow_main(["report", str(survey), "--cache", str(cache), "--reports", str(out)]) == 0
    assert run_ids(cache) == before
    assert (out / "index.html").read_bytes() == index
    assert (out / "timing.html").exists()


def test_timing_on_constructed_records():
    """Per-stage statistics from hand-made records; Table 3 / 4 timed on a drawn frame with two ROIs."""
    import cv2
    img = np.full((240, 320), 40, np.uint8)
    cv2.rectangle(img, (30, 40), (110, 90), 230, -1)
    cv2.rectangle(img, (180, 120), (290, 200), 230, -1)
    boxes = [(20, 30, 120, 100), (170, 110, 300, 210)]
    rois = pd.DataFrame([{"frame_id": 7, "roi_id": k, "x0": b[0], "y0": b[1], "x1": b[2], "y1": b[3],
                          "edge_ms": 1.0, "dist_ms": 2.0, "rec_ms": 3.0, "integ_ms": 4.0, "smth_ms": 5.0,
                          "total_ms": 15.0, "bytes_dt3": 2**20, "bytes_idt3": 2**20, "bytes_smooth": 2**20}
                         for k, b in enumerate(boxes)])
    entries = pd.DataFrame([
        {"stage": "tensors", "batch": 0, "key": "a", "seconds": 0.5, "peak_rss_bytes": 300 * 2**20,
         "rss_growth_bytes": 120 * 2**20, "n_frames": 2,
         "bytes": 1000, "run_id": "r1", "host": "h", "started": 0.0, "load_avg_1min": 6.0},
        {"stage": "tensors", "batch": 1, "key": "b", "seconds": 0.7, "peak_rss_bytes": 500 * 2**20,
         "rss_growth_bytes": 80 * 2**20, "n_frames": 2,
         "bytes": 3000, "run_id": "r2", "host": "h", "started": 1.0, "load_avg_1min": 2.0},
        {"stage": "fusion", "batch": -1, "key": "c", "seconds": 0.1, "peak_rss_bytes": 200 * 2**20,
         "rss_growth_bytes": 5 * 2**20, "n_frames": 0,       # recorded before entries kept the load
         "bytes": 10, "run_id": "r2", "host": "h", "started": 2.0, "load_avg_1min": None}])
    frames = pd.DataFrame({"stage": ["tensors"] * 4, "frame_id": [5, 6, 7, 8], "seconds": [0.01, 0.02, 0.03, 0.04]})
    records = {"entries": entries, "frames": frames, "cache_bytes": 123456}
    comparison = tensor_comparison(rois, {7: img}, {"whole_image_frames": 1})["comparison"]
    comparison = json.loads(json.dumps(comparison))      # as the cache's json format hands it on
    out = timing(records, comparison, _camera(), {})["timing"]
    doc = json.loads(out["timing.json"])
    t = doc["stages"]["tensors"]
    assert (t["entries"], t["frames"], t["runs"], t["bytes"]) == (2, 4, 2, 4000)
    assert t["total_s"] == pytest.approx(1.2) and t["peak_rss_mb"] == pytest.approx(500)
    assert t["rss_growth_mb"] == pytest.approx(120)      # the largest own growth, not the largest peak
    assert t["frame_median_ms"] == pytest.approx(25.0) and t["frame_p95_ms"] == pytest.approx(38.5)
    assert doc["stages"]["fusion"]["frame_median_ms"] is None and doc["cache_bytes"] == 123456
    (s,) = doc["tensors"]["samples"]
    assert s["frame_id"] == 7 and s["whole"]["pixels"] == 320 * 240
    assert s["rois"]["n"] == 2 and s["rois"]["pixels"] == 100 * 70 + 130 * 100 and s["rois"]["par_ms"] > 0
    assert s["rois"]["mb"] < s["whole"]["mb"]        # ROI tensors: a fraction of the whole image's
    assert s["rois_recorded"]["total_ms"] == pytest.approx(30.0) and s["rois_recorded"]["stage_ms"] == pytest.approx(30.0)
    assert s["rois_recorded"]["mb"] == pytest.approx(6.0)
    assert doc["tensors"]["ratio"] == pytest.approx(s["rois"]["total_ms"] / s["whole"]["total_ms"])
    assert doc["tensors"]["per_frame"] == {"7": 30.0}
    page = out["timing.html"].decode()
    assert "ROIs, in the run" in page and "<script" not in page and out["tensor_times.png"][:4] == b"\x89PNG"
    # the load while the entries were computed, from their records (not the machine's at publish time):
    # the page is a function of its inputs, which the engine's memo of volatile pages relies on
    assert doc["entry_load_1min"] == {"min": 2.0, "median": 4.0, "max": 6.0, "n": 2}
    assert "while its entries were computed 2.0–6.0" in page
    assert timing(records, comparison, _camera(), {})["timing"] == out
