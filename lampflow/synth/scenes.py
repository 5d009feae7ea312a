"""Scene descriptions of the synthetic surveys: rooms, lamps, clutter, walking route.

A scene is pure data (:class:`SceneSpec`); :mod:`lampflow.synth.build` turns it into
triangles and :mod:`lampflow.synth.trajectory` walks its route. Every scene is a
function ``rng -> SceneSpec`` registered in :data:`SCENE_BUILDERS`; the ``rng`` places
the clutter and furniture so that a seed gives another room of the same kind.

World frame W: metres, z up, floor of the ground storey at z = 0 (DESIGN §2).
The scenes follow the paper's test sets (§4, Table 2): ``lab`` (two rooms, 45
Model 1 lamps suspended 50 cm, two windows about 1 m from the closest lamps — the
video test), ``hallway`` (Model 2 suspended 40 cm, windows on one side),
``reception`` (a big bright open area, Model 3 fixed to the ceiling), ``demo`` (a
small room with every catalogue model, for the embedded example), and ``office``
(the first storey of the real gbXML model
``gbxmlorg_WholeBuildingTestCase1_OpenStudio_v601.xml``: its Spaces are the rooms).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

#: gbXML sample the ``office`` scene is built on (shared read-only data, see lampflow.shared).
OFFICE_GBXML_NAME = "gbxmlorg_WholeBuildingTestCase1_OpenStudio_v601.xml"


def office_gbxml() -> Path:
    from ..shared import shared_dir
    return shared_dir() / "gbxml" / "samples" / OFFICE_GBXML_NAME


@dataclass
class Opening:
    """A hole in wall ``edge`` of a room: ``s0..s1`` metres along the edge, ``z0..z1`` above the floor.

    ``kind``: "window" (glazed, bright sky behind), "door" (dark leaf behind the hole),
    "open" (a passage to the neighbouring room: nothing rendered).
    """

    edge: int
    s0: float
    s1: float
    z0: float
    z1: float
    kind: str = "window"


@dataclass
class Room:
    """One gbXML Space: a prism over the floor polygon ``polygon`` (n,2, counter-clockwise, m).

    ``open_edges`` are edges without a wall (a zone boundary in an open-plan floor).
    ``ceiling`` selects the ceiling clutter: "tbar" (suspended tile grid), "concrete"
    (exposed slab with beams, ducts, pipes), "plaster" (smooth, with pipes and trays).
    """

    id: str
    name: str
    polygon: np.ndarray
    z0: float
    height: float
    ceiling: str = "concrete"
    openings: list[Opening] = field(default_factory=list)
    open_edges: set[int] = field(default_factory=set)
    floor_albedo: float = 0.35
    wall_albedo: float = 0.72
    ceiling_albedo: float = 0.78
    floor_gloss: float = 0.0       # fraction of a lamp's radiance mirrored by the floor

    @property
    def z_ceiling(self) -> float:
        return self.z0 + self.height


@dataclass
class LampSlot:
    """Where a lamp hangs: emitter centre xy (m), yaw of its long axis (deg), its Space."""

    model_id: str
    x: float
    y: float
    yaw_deg: float
    space_id: str
    suspension_m: float | None = None   # None: the catalogue's meta.suspension_m


@dataclass
class Prop:
    """A piece of clutter or furniture.

    ``kind``: "box" (``center``, ``size`` = (sx, sy, sz), ``yaw_deg``), "cylinder"
    (``p0``, ``p1``, ``radius``), "quad" (``corners`` (4,3)). ``albedo`` in [0, 1];
    ``emission`` in units of the lamp emitter radiance ceiling of the 8-bit channel
    (see :mod:`lampflow.synth.build`): > 0 for windows, monitors, sunlit patches.
    """

    kind: str
    albedo: float = 0.5
    emission: float = 0.0
    center: tuple = (0.0, 0.0, 0.0)
    size: tuple = (1.0, 1.0, 1.0)
    yaw_deg: float = 0.0
    p0: tuple = (0.0, 0.0, 0.0)
    p1: tuple = (0.0, 0.0, 1.0)
    radius: float = 0.05
    corners: np.ndarray | None = None
    subdivide: int = 1


@dataclass
class GlossyPlane:
    """A horizontal glossy surface (floor, table top) mirroring the lamps (specular distractor)."""

    z: float
    x0: float
    y0: float
    x1: float
    y1: float
    reflectance: float
    roughness_px: float = 3.0


@dataclass
class SceneSpec:
    """Everything needed to render one synthetic survey."""

    name: str
    rooms: list[Room]
    lamps: list[LampSlot]
    props: list[Prop]
    glossy: list[GlossyPlane]
    route: list[tuple[float, float, float]]        # (x, y, pause_s) waypoints
    default_frames: int
    exposure_bias: float = 1.0      # >1: brighter environment (reception)
    building_gbxml: Path | None = None  # write this file as building.xml instead of generating one
    building_name: str = "synthetic building"


# --------------------------------------------------------------------------- helpers

def _rect(x0, y0, x1, y1) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


def _grid(x0, x1, nx, y0, y1, ny):
    xs = np.linspace(x0, x1, nx) if nx > 1 else np.array([(x0 + x1) / 2])
    ys = np.linspace(y0, y1, ny) if ny > 1 else np.array([(y0 + y1) / 2])
    return [(float(x), float(y)) for y in ys for x in xs]


def box(center, size, albedo=0.5, yaw_deg=0.0, emission=0.0) -> Prop:
    return Prop("box", albedo=albedo, emission=emission, center=tuple(center), size=tuple(size),
                yaw_deg=yaw_deg)


def cylinder(p0, p1, radius, albedo=0.6) -> Prop:
    return Prop("cylinder", albedo=albedo, p0=tuple(p0), p1=tuple(p1), radius=radius)


def quad(corners, albedo=0.5, emission=0.0, subdivide=1) -> Prop:
    return Prop("quad", albedo=albedo, emission=emission, corners=np.asarray(corners, float),
                subdivide=subdivide)


def desk_with_monitor(x, y, yaw_deg, rng, z0=0.0, monitor=True) -> tuple[list[Prop], GlossyPlane]:
    """A 1.6×0.8 m desk (glossy top), legs, and optionally a lit monitor facing the chair side."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    R = np.array([[c, -s], [s, c]])
    out = [box((x, y, z0 + 0.73), (1.6, 0.8, 0.03), albedo=0.55 + 0.2 * rng.random(), yaw_deg=yaw_deg)]
    for lx, ly in ((-0.75, -0.35), (0.75, -0.35), (-0.75, 0.35), (0.75, 0.35)):
        px, py = np.array([x, y]) + R @ [lx, ly]
        out.append(box((px, py, z0 + 0.36), (0.04, 0.04, 0.72), albedo=0.2))
    if monitor:
        mx, my = np.array([x, y]) + R @ [0.0, 0.2]
        out.append(box((mx, my, z0 + 0.98), (0.6, 0.04, 0.38), albedo=0.08, yaw_deg=yaw_deg))
        # the screen: a slightly emissive panel towards -y of the desk (the user side),
        # with a bright "window" on it (straight bright edges: a monitor distractor)
        n = R @ [0.0, -1.0]
        half = R @ [0.27, 0.0]
        base = np.array([mx, my]) + n * 0.021
        zb, zt = z0 + 0.81, z0 + 1.15
        def panel(a, b, zlo, zhi, e):
            pa, pb = base + half * a, base + half * b
            return quad([[*pa, zlo], [*pb, zlo], [*pb, zhi], [*pa, zhi]], albedo=0.1, emission=e)
        out.append(panel(-1, 1, zb, zt, 0.10 + 0.06 * rng.random()))
        a = -0.9 + 0.6 * rng.random()
        out.append(panel(a, a + 0.9, zb + 0.05, zt - 0.08, 0.22 + 0.1 * rng.random()))
    top = GlossyPlane(z0 + 0.745, x - 0.8, y - 0.8, x + 0.8, y + 0.8, reflectance=0.10)
    return out, top


def concrete_clutter(room: Room, rng, lamp_rows_y: list[float], axis: int = 0) -> list[Prop]:
    """Beams across, ducts and pipes along ``axis`` between the lamp rows (exposed-slab ceiling)."""
    (x0, y0), (x1, y1) = room.polygon.min(0), room.polygon.max(0)
    zc = room.z_ceiling
    out = []
    # beams every ~3.3 m across the long axis
    L0, L1 = (x0, x1) if axis == 0 else (y0, y1)
    W0, W1 = (y0, y1) if axis == 0 else (x0, x1)
    n_beams = max(1, int((L1 - L0) / 3.3))
    for i in range(1, n_beams + 1):
        u = L0 + (L1 - L0) * i / (n_beams + 1) + rng.normal(0, 0.1)
        depth = 0.3 + 0.1 * rng.random()
        if axis == 0:
            out.append(box((u, (W0 + W1) / 2, zc - depth / 2), (0.3, W1 - W0, depth), albedo=0.62))
        else:
            out.append(box(((W0 + W1) / 2, u, zc - depth / 2), (W1 - W0, 0.3, depth), albedo=0.62))
    # ducts and pipes run along the long axis, placed in the gaps between lamp rows
    rows = sorted(lamp_rows_y)
    gaps = [(a + b) / 2 for a, b in zip(rows[:-1], rows[1:])] or [W0 + 0.6]
    for j, g in enumerate(gaps):
        if j % 2 == 0:
            r = 0.16 + 0.08 * rng.random()
            zz = zc - 0.45 - r
            p0 = (L0 + 0.3, g, zz) if axis == 0 else (g, L0 + 0.3, zz)
            p1 = (L1 - 0.3, g, zz) if axis == 0 else (g, L1 - 0.3, zz)
            out.append(cylinder(p0, p1, r, albedo=0.7))
            # duct joints every 1.5 m: rings that give the duct straight cross edges
            for u in np.arange(L0 + 1.0, L1 - 0.5, 1.5):
                q0 = (u, g, zz) if axis == 0 else (g, u, zz)
                q1 = (u + 0.05, g, zz) if axis == 0 else (g, u + 0.05, zz)
                out.append(cylinder(q0, q1, r + 0.012, albedo=0.5))
        else:
            for k in range(2):
                off = g + (k - 0.5) * 0.25
                zz = zc - 0.12 - 0.05 * k
                p0 = (L0 + 0.1, off, zz) if axis == 0 else (off, L0 + 0.1, zz)
                p1 = (L1 - 0.1, off, zz) if axis == 0 else (off, L1 - 0.1, zz)
                out.append(cylinder(p0, p1, 0.02 + 0.02 * rng.random(), albedo=0.3 + 0.4 * rng.random()))
    # a cable tray near one wall
    w = W0 + 0.5
    zt = zc - 0.3
    out.append(box(((L0 + L1) / 2, w, zt), (L1 - L0 - 0.4, 0.3, 0.06), albedo=0.45) if axis == 0
               else box((w, (L0 + L1) / 2, zt), (0.3, L1 - L0 - 0.4, 0.06), albedo=0.45))
    return out


def sun_patch(x0, y0, x1, y1, z, shear, emission) -> Prop:
    """A sunlit parallelogram on a horizontal surface (a window's image cast by the sun)."""
    return quad([[x0, y0, z], [x1, y0, z], [x1 + shear, y1, z], [x0 + shear, y1, z]],
                albedo=0.0, emission=emission)


# --------------------------------------------------------------------------- scenes

def scene_lab(rng) -> SceneSpec:
    """Two lab rooms (15×10 m and 12×10 m, 4 m high), 45 Model 1 lamps suspended 0.5 m, two windows."""
    h = 4.0
    ra = Room("Space_lab_a", "Laboratory A", _rect(0, 0, 15, 10), 0.0, h, "concrete",
              floor_albedo=0.32, floor_gloss=0.18)
    rb = Room("Space_lab_b", "Laboratory B", _rect(15, 0, 27, 10), 0.0, h, "concrete",
              floor_albedo=0.32, floor_gloss=0.18)
    # shared wall: edge 1 of A (x = 15), edge 3 of B (x = 15, walked from y = 10 to 0)
    ra.openings.append(Opening(1, 3.5, 6.5, 0.0, 2.6, "open"))
    rb.openings.append(Opening(3, 3.5, 6.5, 0.0, 2.6, "open"))
    # the two external windows, in the y = 0 walls, about 1 m from the closest lamps
    ra.openings.append(Opening(0, 5.0, 9.0, 1.2, 3.4, "window"))
    rb.openings.append(Opening(0, 3.0, 7.0, 1.2, 3.4, "window"))
    rows_y = [1.9, 3.5, 5.1, 6.7, 8.3]
    lamps = [LampSlot("model_1", x, y, 0.0, ra.id, 0.5) for y in rows_y for x in (1.8, 4.6, 7.4, 10.2, 13.0)]
    lamps += [LampSlot("model_1", x, y, 0.0, rb.id, 0.5) for y in rows_y for x in (17.0, 19.7, 22.4, 25.1)]
    props = concrete_clutter(ra, rng, rows_y) + concrete_clutter(rb, rng, rows_y)
    glossy = [GlossyPlane(0.0, 0, 0, 27, 10, 0.18, 4.0)]
    for x, y in ((3.0, 8.2), (6.0, 8.2), (9.0, 8.2), (19.0, 8.2), (22.0, 8.2)):
        p, g = desk_with_monitor(x, y, 180.0, rng)
        props += p
        glossy.append(g)
    # benches and tall cabinets (they occlude far lamps)
    props += [box((12.5, 2.0, 0.45), (2.4, 0.9, 0.9), albedo=0.4), box((24.5, 2.0, 0.45), (2.4, 0.9, 0.9), albedo=0.45)]
    props += [box((0.4, 5.0, 1.0), (0.6, 2.0, 2.0), albedo=0.5), box((26.6, 6.0, 1.1), (0.6, 2.4, 2.2), albedo=0.3)]
    props += [sun_patch(5.2, 0.4, 8.6, 2.2, 0.003, 0.9, 0.16), sun_patch(18.2, 0.4, 21.6, 2.0, 0.003, 0.9, 0.16)]
    route = [(2.0, 2.6, 0.0), (12.0, 2.6, 2.0), (13.5, 5.0, 0.0), (18.0, 5.0, 0.0), (25.0, 4.2, 2.5),
             (25.0, 7.4, 0.0), (17.0, 7.4, 0.0), (13.0, 7.0, 0.0), (3.0, 7.2, 2.0), (2.0, 4.5, 0.0)]
    return SceneSpec("lab", [ra, rb], lamps, props, glossy, route, default_frames=900,
                     building_name="Heat engines laboratory (synthetic)")


def scene_hallway(rng) -> SceneSpec:
    """A 36×2.6 m hallway, 3 m high, 20 Model 2 lamps suspended 0.4 m, windows on the y = 0 side."""
    L, W, h = 36.0, 2.6, 3.0
    r = Room("Space_hallway", "Hallway", _rect(0, 0, L, W), 0.0, h, "plaster",
             floor_albedo=0.4, floor_gloss=0.3, wall_albedo=0.7)
    for s in np.arange(1.5, L - 1.5, 3.0):
        r.openings.append(Opening(0, float(s), float(s) + 1.6, 0.9, 2.5, "window"))
    for s in np.arange(2.5, L - 2.0, 6.0):      # doors on the far wall (edge 2 runs x: L → 0)
        r.openings.append(Opening(2, float(s), float(s) + 1.0, 0.0, 2.1, "door"))
    lamps = [LampSlot("model_2", float(x), W / 2, 0.0, r.id, 0.4) for x in np.arange(1.0, L, 1.8)]
    props = []
    zc = r.z_ceiling
    props.append(box((L / 2, W - 0.35, zc - 0.15), (L - 0.2, 0.3, 0.06), albedo=0.45))   # cable tray
    for k, y in enumerate((W - 0.12, W - 0.22)):
        props.append(cylinder((0.1, y, zc - 0.08 - 0.04 * k), (L - 0.1, y, zc - 0.08 - 0.04 * k), 0.025, 0.35 + 0.3 * k))
    for x in np.arange(3.0, L, 6.0):            # bulkheads across the ceiling
        props.append(box((float(x), W / 2, zc - 0.15), (0.25, W, 0.3), albedo=0.7))
    props += [sun_patch(float(s) + 0.3, 0.2, float(s) + 1.7, 1.3, 0.003, 0.6, 0.15)
              for s in np.arange(1.5, L - 1.5, 6.0)]
    props += [box((float(x), W - 0.25, 0.5), (0.5, 0.5, 1.0), albedo=0.3) for x in (7.0, 22.0)]
    glossy = [GlossyPlane(0.0, 0, 0, L, W, 0.3, 3.0)]
    route = [(1.0, 1.2, 1.5), (34.5, 1.4, 2.0)]
    return SceneSpec("hallway", [r], lamps, props, glossy, route, default_frames=900,
                     building_name="Hallway (synthetic)")


def scene_reception(rng) -> SceneSpec:
    """A bright 20×16 m reception, 3.2 m high, T-bar ceiling, 24 Model 3 lamps fixed to it, glazed facades."""
    r = Room("Space_reception", "Reception", _rect(0, 0, 20, 16), 0.0, 3.2, "tbar",
             floor_albedo=0.6, floor_gloss=0.35, wall_albedo=0.82, ceiling_albedo=0.85)
    r.openings.append(Opening(0, 1.0, 19.0, 0.3, 2.9, "window"))
    r.openings.append(Opening(1, 1.0, 15.0, 0.3, 2.9, "window"))
    r.openings.append(Opening(3, 6.0, 8.0, 0.0, 2.3, "door"))
    # lamps on the 0.6 m tile grid (tile centres at 0.3 + 0.6 k)
    lamps = [LampSlot("model_3", x, y, 0.0, r.id) for x in (2.7, 6.3, 9.9, 13.5, 17.1)
             for y in (2.1, 5.7, 9.3, 12.9)]
    lamps += [LampSlot("model_3", x, 14.7, 0.0, r.id) for x in (4.5, 8.1, 11.7, 15.3)]
    props, glossy = [], [GlossyPlane(0.0, 0, 0, 20, 16, 0.35, 3.0)]
    # the reception counter with monitors, sofas, plants
    props.append(box((10.0, 8.0, 0.55), (5.0, 0.8, 1.1), albedo=0.7))
    for x in (8.5, 10.0, 11.5):
        p, g = desk_with_monitor(x, 8.9, 180.0, rng, z0=0.4)
        props += p[-3:]
    props += [box((4.0, 13.0, 0.4), (2.2, 0.9, 0.8), albedo=0.25), box((15.0, 3.5, 0.4), (2.2, 0.9, 0.8), albedo=0.25)]
    props += [cylinder((x, 1.0, 0.0), (x, 1.0, 1.6), 0.3, 0.2) for x in (3.0, 17.0)]
    props += [sun_patch(2.0, 0.5, 9.0, 4.0, 0.003, 2.5, 0.14), sun_patch(11.0, 0.5, 18.0, 4.0, 0.003, 2.5, 0.14)]
    route = [(3.0, 3.0, 2.0), (16.5, 3.0, 0.0), (16.5, 12.0, 2.0), (3.0, 11.0, 0.0), (6.0, 6.0, 1.5)]
    return SceneSpec("reception", [r], lamps, props, glossy, route, default_frames=900, exposure_bias=1.25,
                     building_name="Reception (synthetic)")


def scene_demo(rng) -> SceneSpec:
    """A small 8×6 m room, 3 m high, with two lamps of every catalogue model (≈150 frames)."""
    r = Room("Space_demo", "Demo room", _rect(0, 0, 8, 6), 0.0, 3.0, "concrete",
             floor_albedo=0.33, floor_gloss=0.2)
    r.openings.append(Opening(0, 2.5, 5.0, 1.0, 2.6, "window"))
    r.openings.append(Opening(2, 1.0, 2.0, 0.0, 2.1, "door"))
    rows_y = [1.8, 3.0, 4.2]
    lamps = [LampSlot("model_1", 2.0, 1.8, 0.0, r.id, 0.5), LampSlot("model_1", 5.6, 1.8, 0.0, r.id, 0.5),
             LampSlot("model_2", 2.0, 3.0, 0.0, r.id, 0.4), LampSlot("model_2", 5.6, 3.0, 0.0, r.id, 0.4),
             LampSlot("model_4", 2.0, 4.2, 0.0, r.id, 0.5), LampSlot("model_4", 5.6, 4.2, 0.0, r.id, 0.5),
             LampSlot("model_3", 3.8, 0.9, 0.0, r.id), LampSlot("model_3", 3.8, 5.1, 0.0, r.id)]
    props = concrete_clutter(r, rng, rows_y)
    glossy = [GlossyPlane(0.0, 0, 0, 8, 6, 0.2, 4.0)]
    p, g = desk_with_monitor(6.5, 5.1, 180.0, rng)
    props += p
    glossy.append(g)
    props.append(box((0.35, 3.0, 1.0), (0.5, 1.8, 2.0), albedo=0.45))
    props.append(sun_patch(2.7, 0.3, 4.8, 1.4, 0.003, 0.5, 0.15))
    route = [(0.8, 2.4, 0.0), (7.0, 3.4, 1.0), (1.5, 4.6, 0.0)]
    return SceneSpec("demo", [r], lamps, props, glossy, route, default_frames=150,
                     building_name="Demo room (synthetic)")


def scene_office(rng) -> SceneSpec:
    """Storey 1 of the real gbXML model WholeBuildingTestCase1: its Spaces become the rooms.

    The Spaces' ShellGeometry (Meters) gives floor polygons and heights; the
    boundaries between the perimeter and core zones are thermal, not walls (an
    open-plan floor): those edges are ``open_edges``. Ribbon windows go into the
    exterior walls; Model 3 lamps are fixed to the 2.74 m ceiling on a 2.4 × 2.4 m grid.
    """
    from .gbxml_io import read_spaces

    spaces = [s for s in read_spaces(office_gbxml().read_bytes()) if abs(s["z0"]) < 1e-6]
    rooms = []
    edges_all = []
    for s in spaces:
        rooms.append(Room(s["id"], s["name"], s["polygon"], s["z0"], s["height"], "tbar",
                          floor_albedo=0.38, floor_gloss=0.15, ceiling_albedo=0.82))
    # an edge shared by two Spaces (same endpoints, opposite direction) is a zone boundary
    def key(a, b):
        return tuple(np.round(np.r_[a, b], 2))
    for r in rooms:
        n = len(r.polygon)
        for i in range(n):
            edges_all.append((key(r.polygon[i], r.polygon[(i + 1) % n]), r, i))
    keys = {k for k, _, _ in edges_all}
    for k, r, i in edges_all:
        rev = (k[2], k[3], k[0], k[1])
        if rev in keys:
            r.open_edges.add(i)
        else:
            a, b = r.polygon[i], r.polygon[(i + 1) % len(r.polygon)]
            L = float(np.linalg.norm(b - a))
            for s in np.arange(1.0, L - 2.0, 3.0):
                r.openings.append(Opening(i, float(s), float(s) + 2.2, 0.9, 2.3, "window"))
    lamps = []
    from shapely.geometry import Point, Polygon
    for r in rooms:
        poly = Polygon(r.polygon)
        (x0, y0), (x1, y1) = r.polygon.min(0), r.polygon.max(0)
        for x in np.arange(x0 + 1.2, x1 - 0.6, 2.4):
            for y in np.arange(y0 + 1.2, y1 - 0.6, 2.4):
                if poly.buffer(-0.5).contains(Point(x, y)):
                    lamps.append(LampSlot("model_3", float(x), float(y), 0.0, r.id))
    props, glossy = [], [GlossyPlane(0.0, 0.0, 0.0, 50.0, 34.0, 0.15, 3.0)]
    for x in np.arange(8.0, 42.0, 4.0):
        for y in (7.0, 10.0, 23.0):
            p, g = desk_with_monitor(float(x), y, 180.0, rng, monitor=rng.random() < 0.6)
            props += p
            glossy.append(g)
    for x in np.arange(9.0, 42.0, 8.0):       # tall storage walls between desk groups
        props.append(box((float(x), 16.5, 1.0), (3.0, 0.5, 2.0), albedo=0.5))
    route = [(6.0, 6.0, 0.0), (30.0, 5.5, 2.0), (30.0, 14.0, 0.0), (12.0, 14.0, 1.5), (12.0, 26.0, 0.0),
             (40.0, 26.0, 0.0)]
    return SceneSpec("office", rooms, lamps, props, glossy, route, default_frames=900,
                     building_gbxml=office_gbxml(), building_name="WholeBuildingTestCase1 storey 1")


#: Scene name → builder ``rng -> SceneSpec``.
SCENE_BUILDERS: dict[str, Callable[[np.random.Generator], SceneSpec]] = {
    "demo": scene_demo,
    "lab": scene_lab,
    "hallway": scene_hallway,
    "reception": scene_reception,
    "office": scene_office,
}
