"""Benchmark of the ``templates`` stage (paper §3.1 model registration).

Measures, in one process run, for the shipped catalogue (or ``--catalogue``):

- registration time of the whole catalogue at the default density (target < 60 s on
  2 cores) and at the densities of ``--steps`` (view spacing in degrees);
- views, points and segments per model; template-DB size in bytes (sum of the
  arrays' ``nbytes``, i.e. uncompressed; the engine's zarr store compresses it);
- the visibility error of the nearest stored view: for ``--probes`` random lines of
  sight on the cap (seeded), the exact visible sample set is computed and compared
  with the nearest view's set (1 − Jaccard index), i.e. what a matching stage loses
  by using the nearest view instead of the exact one. This is what the default
  ``view_step_deg`` trades against time and size.

Usage::

    python benchmarks/templates.py [--steps 5,10,15] [--probes 20] [--json]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lampflow.catalogue import load_catalogue  # noqa: E402
from lampflow.stages import templates as stage  # noqa: E402
from lampflow.templatedb import nearest_views, view_slice  # noqa: E402


def load_defaults() -> dict:
    """The templates params declared in pipeline.yaml (falls back to the stage defaults)."""
    import yaml

    doc = yaml.safe_load((ROOT / "pipeline.yaml").read_text())
    return {**stage.DEFAULT_PARAMS, **doc["stages"]["templates"].get("params", {})}


def random_cap_dirs(n: int, min_elev_deg: float, seed: int = 0) -> np.ndarray:
    """Uniform random directions on the cap elevation ≥ min (object → camera, frame O)."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(math.sin(math.radians(min_elev_deg)), 1.0, n)
    phi = rng.uniform(0, 2 * math.pi, n)
    r = np.sqrt(1 - z * z)
    return np.c_[r * np.cos(phi), r * np.sin(phi), z]


def keys(points: np.ndarray) -> set:
    return {tuple(p) for p in np.round(points, 5)}


def visibility_error(cat, db, params, probes: int) -> dict[str, float]:
    """Mean 1 − Jaccard(nearest view's visible samples, exact visible samples) per model."""
    K = np.asarray(db.attrs[""]["render_camera"]["K"])
    size = int(db.attrs[""]["render_camera"]["width"])
    from lampflow.camera import Camera
    cam = Camera(K=K, width=size, height=size)
    dist = float(db.attrs[""]["nominal_distance_m"])
    dirs = random_cap_dirs(probes, params["min_elevation_deg"])
    out = {}
    for m in cat:
        g = db.subtree(f"models/{m.id}")
        exact = stage.model_templates(m.mesh, dirs, cam, dist, params)
        errs = []
        for i, d in enumerate(dirs):
            T = np.eye(4)
            T[:3, :3] = stage.look_at_R_C_O(d)
            T[2, 3] = dist
            (v,), _ = nearest_views(g, T, k=1)
            a, b = keys(view_slice(exact, i)[0]), keys(view_slice(g, int(v))[0])
            errs.append(1 - len(a & b) / max(1, len(a | b)))
        out[m.id] = float(np.mean(errs))
    return out


def run(params, cat, probes):
    t0 = time.perf_counter()
    db = stage.build_templates(cat, params)["db"]
    seconds = time.perf_counter() - t0
    models = {}
    for m in cat:
        a = db.attrs[f"models/{m.id}"]
        nbytes = sum(v.nbytes for k, v in db.items() if k.startswith(f"models/{m.id}/"))
        models[m.id] = {"views": a["n_views"], "points": a["n_points"],
                        "segments": a["n_segments"],
                        "points_per_view": round(a["n_points"] / a["n_views"], 1),
                        "bytes": int(nbytes)}
    res = {"view_step_deg": params["view_step_deg"], "seconds": round(seconds, 2),
           "db_bytes": int(db.nbytes), "backend": db.attrs[""]["backend"], "models": models}
    if probes:
        err = visibility_error(cat, db, params, probes)
        for k, e in err.items():
            res["models"][k]["nearest_view_error"] = round(e, 4)
    return res


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--catalogue", default=str(ROOT / "catalogue" / "lamps.yaml"))
    ap.add_argument("--steps", default="", help="extra view spacings (deg), comma-separated")
    ap.add_argument("--probes", type=int, default=20, help="random views for the nearest-view error (0: skip)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    cat, _ = load_catalogue(args.catalogue)
    defaults = load_defaults()
    steps = [float(defaults["view_step_deg"])] + [float(s) for s in args.steps.split(",") if s]
    results = [run({**defaults, "view_step_deg": s}, cat, args.probes) for s in steps]
    report = {"catalogue": str(args.catalogue), "cpus": os.cpu_count(),
              "default_params": defaults, "runs": results}
    if args.json:
        print(json.dumps(report))
        return
    print(f"templates benchmark: {args.catalogue}  ({os.cpu_count()} CPUs, backend {results[0]['backend']})")
    print(f"{'step°':>6} {'model':<10} {'views':>6} {'points':>9} {'pts/view':>9} {'segments':>9} "
          f"{'MB':>7} {'nv-err':>7}")
    for r in results:
        for mid, m in r["models"].items():
            print(f"{r['view_step_deg']:>6.1f} {mid:<10} {m['views']:>6} {m['points']:>9} "
                  f"{m['points_per_view']:>9} {m['segments']:>9} {m['bytes'] / 1e6:>7.1f} "
                  f"{m.get('nearest_view_error', float('nan')):>7.3f}")
        print(f"{r['view_step_deg']:>6.1f} {'TOTAL':<10} time {r['seconds']:.1f} s, "
              f"DB {r['db_bytes'] / 1e6:.1f} MB (uncompressed arrays)")


if __name__ == "__main__":
    main()
