"""Run the candidates stage on the real ceiling photos and write one overlay PNG per photo.

Usage::

    .venv/bin/python scripts/photo_overlays.py OUT_DIR [--photos ../shared/photos]
        [--models model_1] [--scale 0.5] [--emitter L,W] [--param name=value ...]

Photos are turned upright by their EXIF orientation (``PIL.ImageOps.exif_transpose``;
most are Orientation 6 = rotate 90° clockwise). Intrinsics are the approximate ones
of ../shared/README.md: fx = fy ≈ 1500 px, principal point at the image centre
(cx ≈ 1000, cy ≈ 750 in landscape 2000×1500, swapped after rotation to portrait),
no distortion. The real luminaires do not match the catalogue; ``--models`` picks
the catalogue models to try (default: model_1, 1.23 × 0.16 m emitter, the closest
in size to the long linear luminaires of the photos). ``--emitter L,W`` replaces the
catalogue by one rectangle of that size (to see what the filters do when the
model's aspect ratio matches the real luminaires).

Overlay legend: cyan = blob outline (convex hull of the merged contours), yellow =
fitted polygon (Algorithm 1), green = kept hypothesis (PnP pose reprojected),
red = best rejected hypothesis of a blob, labelled with its reason. A summary
table of every blob is printed (and written as OUT_DIR/summary.csv).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from PIL import Image, ImageOps

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lampflow.camera import Camera  # noqa: E402
from lampflow.catalogue import Catalogue, LampModel, load_catalogue, make_emitter  # noqa: E402
from lampflow.stages.candidates import DEFAULT_PARAMS, detect_candidates  # noqa: E402
from lampflow.transforms import pose_from_row  # noqa: E402
from lampflow.shared import shared_dir  # noqa: E402


def photo_camera(width: int, height: int) -> Camera:
    """Approximate phone intrinsics at this (upright) size: f = 1500 px at 2000 px long side."""
    f = 1500.0 * max(width, height) / 2000.0
    K = np.array([[f, 0, width / 2.0], [0, f, height / 2.0], [0, 0, 1]])
    return Camera(K=K, width=width, height=height)


def load_upright(path: Path) -> np.ndarray:
    """Greyscale uint8 image rotated by its EXIF orientation."""
    return np.asarray(ImageOps.exif_transpose(Image.open(path)).convert("L"))


def draw_overlay(gray: np.ndarray, cands: pd.DataFrame, catalogue: Catalogue, camera: Camera,
                 scale: float) -> np.ndarray:
    img = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    img = (img * 0.6).astype(np.uint8)           # darken so the drawing stands out
    lw = max(1, int(round(2 * scale / 0.5)))

    def poly(pts, colour, width=lw):
        p = np.round(np.asarray(pts, float) * scale * 8).astype(np.int32)
        cv2.polylines(img, [p], True, colour, width, cv2.LINE_AA, shift=3)

    for blob_id, g in cands.groupby("blob_id"):
        hyp = g[g["model_id"] != ""]
        x0, y0 = g["bbox_x0"].iloc[0], g["bbox_y0"].iloc[0]
        x1, y1 = g["bbox_x1"].iloc[0], g["bbox_y1"].iloc[0]
        cv2.rectangle(img, (int(x0 * scale), int(y0 * scale)), (int(x1 * scale), int(y1 * scale)),
                      (255, 255, 0), 1)
        poly(json.loads(g["corners_px"].iloc[0]), (0, 255, 255))
        label = f"b{blob_id}"
        colour = (0, 0, 255)
        kept = hyp[hyp["kept"]]
        for _, row in kept.iterrows():
            model = catalogue[row["model_id"]]
            poly(camera.project(pose_from_row(row), model.emitter_corners), (0, 255, 0), lw + 1)
        if len(kept):
            colour = (0, 255, 0)
            label += " " + ",".join(sorted(set(kept["model_id"]))) + \
                f" {kept['distance_m'].min():.1f}m"
        elif len(hyp):
            best = hyp.loc[hyp["reproj_px"].idxmin()]
            if np.isfinite(best["tx"]):
                model = catalogue[best["model_id"]]
                poly(camera.project(pose_from_row(best), model.emitter_corners), (0, 0, 255))
            label += " " + best["reason"]
        else:
            label += " " + g["reason"].iloc[0]
        cv2.putText(img, label, (int(x0 * scale), max(12, int(y0 * scale) - 4)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
    return img


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--photos", type=Path, default=shared_dir() / "photos")
    ap.add_argument("--catalogue", type=Path, default=ROOT / "catalogue" / "lamps.yaml")
    ap.add_argument("--models", default="model_1", help="comma-separated catalogue ids ('all' for every model)")
    ap.add_argument("--scale", type=float, default=0.5, help="overlay size relative to the photo")
    ap.add_argument("--emitter", default=None, metavar="L,W",
                    help="instead of catalogue models, one ad-hoc rectangular emitter L×W m "
                         "(e.g. 1.5,0.12 for the photos' long luminaires; measurement aid only)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="override a candidates-stage parameter (e.g. roll_max_deg=180)")
    args = ap.parse_args(argv)
    params = dict(DEFAULT_PARAMS)
    for kv in args.param:
        k, v = kv.split("=", 1)
        if k not in DEFAULT_PARAMS:
            raise SystemExit(f"unknown candidates parameter {k!r}")
        d = DEFAULT_PARAMS[k]
        params[k] = v if isinstance(d, str) else (bool(float(v)) if isinstance(d, bool) else type(d)(float(v)))

    catalogue, _ = load_catalogue(args.catalogue)
    if args.emitter:
        L, W = (float(v) for v in args.emitter.split(","))
        corners, kind, sym = make_emitter("rectangle", size=(L, W))
        base = next(iter(catalogue.models.values()))
        adhoc = LampModel(id=f"rect_{L:g}x{W:g}", meta={}, emitter_corners=corners, emitter_kind=kind,
                          emitter_symmetries=sym, mesh=base.mesh, mesh_path=base.mesh_path)
        catalogue = Catalogue(models={adhoc.id: adhoc}, path=catalogue.path)
    elif args.models != "all":
        keep = args.models.split(",")
        catalogue = Catalogue(models={m: catalogue[m] for m in keep}, path=catalogue.path)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    summary = []
    for path in sorted(args.photos.glob("*.jpg")):
        gray = load_upright(path)
        cam = photo_camera(gray.shape[1], gray.shape[0])
        cands = detect_candidates(gray, cam, catalogue, params)["candidates"]
        cv2.imwrite(str(args.out_dir / f"{path.stem}_candidates.png"),
                    draw_overlay(gray, cands, catalogue, cam, args.scale))
        for blob_id, g in cands.groupby("blob_id"):
            hyp = g[g["model_id"] != ""]
            best = hyp.loc[hyp["reproj_px"].idxmin()] if len(hyp) else g.iloc[0]
            summary.append({"photo": path.stem, "blob_id": blob_id, "area_px": g["blob_area_px"].iloc[0],
                            "bbox": [int(g[c].iloc[0]) for c in ("bbox_x0", "bbox_y0", "bbox_x1", "bbox_y1")],
                            "kept": bool(g["kept"].any()), "best_reason": best["reason"],
                            "distance_m": best["distance_m"], "roll_deg": best["roll_deg"],
                            "tilt_deg": best["tilt_deg"], "reproj_px": best["reproj_px"],
                            "t_lower": int(g["t_lower"].iloc[0]), "t_upper": int(g["t_upper"].iloc[0])})
    df = pd.DataFrame(summary)
    df.to_csv(args.out_dir / "summary.csv", index=False)
    with pd.option_context("display.width", 200, "display.max_rows", 500):
        print(df.round(2).to_string(index=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
