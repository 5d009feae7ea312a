#!/usr/bin/env python
"""Generate the shipped catalogue's lamp meshes (catalogue/meshes/*.obj) from parts.

Each luminaire is assembled from closed (watertight) parts — housing, frame/bezel,
diffuser or louvres, lamps (tubes), suspension rods and ceiling canopies — with real
dimensions in metres, in the lamp model frame O (docs/CONTRACTS.md §3): origin at the
centre of the light-emitting surface, +z along the emission direction (towards the
floor), x along the long side; so the housing and suspension lie at negative z.

Parts are written as separate OBJ objects (``o housing`` …) so that a renderer can
shade them differently (the synthetic survey makes the ``emissive_part`` bright);
``trimesh.load(..., force="mesh")`` concatenates them. Parts never share an edge with
another part (a shared edge would become non-manifold after vertex merging and would
confuse the sharp-edge test of paper §3.1): frames overhang housings, blades stop
short of corners.

Dimensions (documented choices; the paper gives only the lamp data of its Table 1):

- model_1: 2×36 W T8 (Ø 26 mm, 1200 mm tubes) suspended luminaire: a 20 mm bezel
  ring (outer 1270×200 mm, 6 mm tall) whose opening 1230×160 mm is the emitter; the
  opal diffuser (1246×176×3 mm) rests on it; housing 1250×180×74 mm; two Ø 4 mm rods
  0.50 m from the housing top to the ceiling at x = ±0.45 m, with Ø 60 mm canopies.
- model_2: the same design shortened for 2×36 W Lynx-L (2G11, 415 mm) lamps:
  opening 580×160 mm, bezel 620×200 mm, housing 600×180×74 mm, rods at x = ±0.20 m.
- model_3: ceiling-fixed square 2×26 W Dulux D/E luminaire: very thin frame (5 mm:
  outer 320×320 mm, 4 mm tall) around a 310×310 mm opening (the emitter), opal
  diffuser 316×316×4 mm, housing 314×314×80 mm whose top is the ceiling (z = -0.084 m).
- model_4: suspended 2×36 W T8 luminaire with EXACTLY model_1's emitter (opening
  1230×160 mm) but a wide 40 mm frame (outer 1310×240 mm, 44 mm tall) forming a
  cavity with 15 transverse louvre blades (2 mm thick, 39.5 mm deep, bottom edge on
  the emitter plane) under the emissive reflector; housing 1290×220×60 mm; rods as
  model_1. It differs from model_1 only in frame/housing: only edges tell them apart.

Usage: ``python scripts/make_catalogue_meshes.py [--out catalogue/meshes]``.
The output is deterministic (same bytes on every run).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh


def box(x0, x1, y0, y1, z0, z1) -> trimesh.Trimesh:
    """Axis-aligned closed box between the given bounds (m)."""
    return trimesh.creation.box(bounds=[[x0, y0, z0], [x1, y1, z1]])


def rect_ring(outer, inner, z0, z1) -> trimesh.Trimesh:
    """Closed rectangular ring (a frame/bezel): outer (L, W) and inner (l, w) sizes, centred.

    Built by hand because trimesh's polygon extrusion needs a triangulation engine
    (earcut/triangle) that is not installed; a ring of two rectangles is 32 triangles.
    """
    (L, W), (l, w) = outer, inner
    o = np.array([[-L / 2, -W / 2], [L / 2, -W / 2], [L / 2, W / 2], [-L / 2, W / 2]])
    i = np.array([[-l / 2, -w / 2], [l / 2, -w / 2], [l / 2, w / 2], [-l / 2, w / 2]])
    # vertices: outer bottom 0-3, inner bottom 4-7, outer top 8-11, inner top 12-15
    # ("bottom" = z0 = the smaller z)
    v = np.vstack([np.c_[o, np.full(4, z0)], np.c_[i, np.full(4, z0)],
                   np.c_[o, np.full(4, z1)], np.c_[i, np.full(4, z1)]])
    f = []
    for a in range(4):
        b = (a + 1) % 4
        f += [[a, 4 + b, b], [a, 4 + a, 4 + b]]                  # z0 face (normal -z)
        f += [[8 + a, 8 + b, 12 + b], [8 + a, 12 + b, 12 + a]]   # z1 face (normal +z)
        f += [[a, b, 8 + b], [a, 8 + b, 8 + a]]                  # outer side
        f += [[4 + a, 12 + b, 4 + b], [4 + a, 12 + a, 12 + b]]   # inner side
    m = trimesh.Trimesh(v, np.array(f), process=False)
    trimesh.repair.fix_normals(m)
    return m


def cylinder(p0, p1, radius, sections) -> trimesh.Trimesh:
    """Closed cylinder from point p0 to p1 (m)."""
    return trimesh.creation.cylinder(radius=radius, segment=[p0, p1], sections=sections)


def suspension(xs, z_top_housing, length, rod_d=0.004, canopy_d=0.06, canopy_h=0.012):
    """Rods from the housing top up to the ceiling plane plus ceiling canopies."""
    parts = []
    z_ceiling = z_top_housing - length
    for x in xs:
        parts.append(cylinder([x, 0, z_top_housing], [x, 0, z_ceiling + canopy_h], rod_d / 2, 8))
        parts.append(cylinder([x, 0, z_ceiling + canopy_h], [x, 0, z_ceiling], canopy_d / 2, 24))
    return trimesh.util.concatenate(parts)


def tubes(length, diameter, ys, z) -> trimesh.Trimesh:
    """Fluorescent tubes along x at heights z (inside the housing, behind the diffuser)."""
    return trimesh.util.concatenate(
        [cylinder([-length / 2, y, z], [length / 2, y, z], diameter / 2, 16) for y in ys])


def linear_suspended(emitter, bezel_outer, housing, tube_len, tube_d, rod_x, susp=0.50):
    """Parts of a suspended linear luminaire with an opal diffuser (models 1 and 2).

    The bezel ring (6 mm, below the emitter plane) frames the opening = the emitter;
    the diffuser plate rests on the ring, 8 mm larger than the opening and 2 mm smaller
    than the housing (a shadow gap, and no coincident faces: see the module docstring).
    """
    el, ew = emitter
    hl, hw, hh = housing
    z_top = -0.003 - hh
    return {
        "diffuser": box(-hl / 2 + 0.002, hl / 2 - 0.002, -hw / 2 + 0.002, hw / 2 - 0.002, -0.003, 0.0),
        "frame": rect_ring(bezel_outer, emitter, 0.0, 0.006),
        "housing": box(-hl / 2, hl / 2, -hw / 2, hw / 2, z_top, -0.003),
        "tubes": tubes(tube_len, tube_d, [-0.04, 0.04], -0.035),
        "suspension": suspension(rod_x, z_top, susp),
    }


def model_1():
    return linear_suspended((1.23, 0.16), (1.27, 0.20), (1.25, 0.18, 0.074), 1.20, 0.026,
                            [-0.45, 0.45])


def model_2():
    return linear_suspended((0.58, 0.16), (0.62, 0.20), (0.60, 0.18, 0.074), 0.415, 0.0175,
                            [-0.20, 0.20])


def model_3():
    el = ew = 0.31
    return {
        "diffuser": box(-0.158, 0.158, -0.158, 0.158, -0.004, 0.0),
        "frame": rect_ring((0.32, 0.32), (el, ew), 0.0, 0.004),
        "housing": box(-0.157, 0.157, -0.157, 0.157, -0.084, -0.004),
        "tubes": tubes(0.17, 0.028, [-0.05, 0.05], -0.04),
    }


def model_4():
    el, ew = 1.23, 0.16                       # exactly model_1's emitter
    n_blades, t, depth = 15, 0.002, 0.040
    pitch = el / (n_blades + 1)
    blades = [box(-el / 2 + k * pitch - t / 2, -el / 2 + k * pitch + t / 2,
                  -ew / 2 + 0.001, ew / 2 - 0.001, -depth + 0.0005, 0.0)
              for k in range(1, n_blades + 1)]
    z_top = -depth - 0.003 - 0.060
    return {
        # the cavity above the louvres: its ceiling is the (emissive) reflector
        "reflector": box(-0.625, 0.625, -0.09, 0.09, -depth - 0.003, -depth),
        "louvres": trimesh.util.concatenate(blades),
        "frame": rect_ring((1.31, 0.24), (el, ew), -depth, 0.004),
        "housing": box(-0.645, 0.645, -0.11, 0.11, z_top, -depth - 0.003),
        "tubes": tubes(1.20, 0.026, [-0.04, 0.04], -0.073),
        "suspension": suspension([-0.45, 0.45], z_top, 0.50),
    }


MODELS = {"model_1": model_1, "model_2": model_2, "model_3": model_3, "model_4": model_4}


def write_obj(parts: dict[str, trimesh.Trimesh], path: Path) -> None:
    """Write parts as one OBJ with one ``o`` object per part (no materials)."""
    lines = [f"# {path.stem}: generated by scripts/make_catalogue_meshes.py; metres, lamp frame O"]
    base = 1
    for name, m in parts.items():
        lines.append(f"o {name}")
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in m.vertices]
        lines += [f"f {a + base} {b + base} {c + base}" for a, b, c in m.faces]
        base += len(m.vertices)
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "catalogue" / "meshes"))
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, build in MODELS.items():
        parts = build()
        write_obj(parts, out / f"{name}.obj")
        m = trimesh.util.concatenate(list(parts.values()))
        print(f"{name}: {len(m.faces)} triangles, bounds {np.round(m.bounds, 4).tolist()}")


if __name__ == "__main__":
    main()
