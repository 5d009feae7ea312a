"""Scene building: a :class:`~lampflow.synth.scenes.SceneSpec` → coloured triangles → pyrender.

Radiance encoding (why: one fast flat-shaded render gives both the shaded scene and
an HDR emission channel, so emitters can saturate and bloom in post-processing):
every vertex carries RGB where **R** = diffuse radiance (albedo × a baked shading
term, 0..1) and **G** = emission / :data:`E_MAX`. The frame's linear radiance is
``R + G·E_MAX`` (1.0 = a white surface at nominal exposure); lamp emitters have
``G`` ≈ 1, i.e. ≈ 8× the saturation level. Shading is baked per face from the face
normal (a soft "light from below and from the windows" model): housings, frames,
beams and ducts get clearly different shades on differently oriented faces, which
gives them visible edges; the renderer runs with ``RenderFlags.FLAT``.

Lamps are the catalogue meshes (``LampModel.mesh``), not our own: their emissive
part (the faces on the emitter polygon at z ≈ 0) is replaced by a subdivided
emitter polygon that carries the lamp's intensity pattern (dirt, end-blackened
tubes, a dim tube), the suspension part by vertical wires of the scene's
suspension length, and each lamp is perturbed like real ones are: every dimension
off by a few millimetres, a slightly tilted suspension, a small yaw/position error
(the ground-truth pose includes the tilt and yaw; the scale error is not in it).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation
from shapely.geometry import Polygon, box as shapely_box

from ..transforms import make_pose, transform_points

#: Emission scale: G = 1 means a radiance of E_MAX (saturation = 1).
E_MAX = 8.0


# --------------------------------------------------------------------------- mesh accumulation

class MeshBuilder:
    """Accumulates world-frame triangles with per-vertex (R = diffuse, G = emission) colours."""

    def __init__(self, side_light: np.ndarray = np.array([0.0, -1.0])):
        self.tris: list[np.ndarray] = []     # (n,3,3)
        self.cols: list[np.ndarray] = []     # (n,3,2)
        self.side = np.r_[np.asarray(side_light, float) / np.linalg.norm(side_light), 0.0]

    def shade(self, normals: np.ndarray) -> np.ndarray:
        """Baked shading term per face normal (world, unit): light from below and from the side."""
        nz = normals[:, 2]
        s = 0.56 + 0.30 * np.clip(-nz, 0, 1) + 0.12 * np.clip(nz, 0, 1) + 0.14 * (normals @ self.side)
        return np.clip(s, 0.25, 1.0)

    def add(self, tris: np.ndarray, albedo, emission=0.0, shaded: bool = True) -> None:
        """Add (n,3,3) triangles; ``albedo``/``emission`` scalar, per face (n,) or per vertex (n,3)."""
        tris = np.asarray(tris, float).reshape(-1, 3, 3)
        if not len(tris):
            return
        n = len(tris)
        alb = np.broadcast_to(np.asarray(albedo, float).reshape(-1, 1) if np.ndim(albedo) == 1 else albedo,
                              (n, 3)).astype(float)
        em = np.broadcast_to(np.asarray(emission, float).reshape(-1, 1) if np.ndim(emission) == 1 else emission,
                             (n, 3)).astype(float)
        if shaded:
            nrm = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
            nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
            alb = alb * self.shade(nrm)[:, None]
        self.tris.append(tris)
        self.cols.append(np.stack([np.clip(alb, 0, 1), np.clip(em, 0, 1)], axis=-1))

    def add_trimesh(self, mesh: trimesh.Trimesh, T: np.ndarray, albedo, emission=0.0) -> None:
        v = transform_points(T, mesh.vertices)
        self.add(v[mesh.faces], albedo, emission)

    def add_box(self, center, size, yaw_deg=0.0, albedo=0.5, emission=0.0) -> None:
        T = make_pose(Rotation.from_euler("z", yaw_deg, degrees=True), center)
        self.add_trimesh(trimesh.creation.box(extents=size), T, albedo, emission)

    def add_cylinder(self, p0, p1, radius, albedo=0.5, sections=12) -> None:
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        L = float(np.linalg.norm(p1 - p0))
        if L < 1e-6:
            return
        m = trimesh.creation.cylinder(radius=radius, height=L, sections=sections)
        z = (p1 - p0) / L
        R = trimesh.geometry.align_vectors([0, 0, 1], z)
        R[:3, 3] = (p0 + p1) / 2
        self.add_trimesh(m, R, albedo)

    def add_quad(self, c, albedo, emission=0.0, nu=1, nv=1, albedo_fn=None, emission_fn=None,
                 shaded=True) -> None:
        """Bilinear quad c0 c1 c2 c3 split into nu×nv cells; *_fn(points (n,3)) give per-vertex values."""
        c = np.asarray(c, float)
        u = np.linspace(0, 1, nu + 1)
        v = np.linspace(0, 1, nv + 1)
        U, V = np.meshgrid(u, v, indexing="ij")
        P = ((1 - U) * (1 - V))[..., None] * c[0] + (U * (1 - V))[..., None] * c[1] + \
            (U * V)[..., None] * c[2] + ((1 - U) * V)[..., None] * c[3]
        a, b, cc, d = P[:-1, :-1], P[1:, :-1], P[1:, 1:], P[:-1, 1:]
        tris = np.concatenate([np.stack([a, b, cc], -2).reshape(-1, 3, 3), np.stack([a, cc, d], -2).reshape(-1, 3, 3)])
        alb = albedo_fn(tris.reshape(-1, 3)).reshape(-1, 3) if albedo_fn else albedo
        em = emission_fn(tris.reshape(-1, 3)).reshape(-1, 3) if emission_fn else emission
        self.add(tris, alb, em, shaded=shaded)

    def add_polygon(self, poly3: np.ndarray, albedo, emission=0.0) -> None:
        """A convex planar polygon (n,3), fan-triangulated."""
        p = np.asarray(poly3, float)
        tris = np.stack([np.repeat(p[:1], len(p) - 2, 0), p[1:-1], p[2:]], 1)
        self.add(tris, albedo, emission)

    def groups(self, r_levels: int = 64, g_levels: int = 64) -> dict[tuple[int, int], np.ndarray]:
        """Triangles grouped by quantised face colour: {(r_q, g_q): positions (3n,3) float32}.

        Why groups and not vertex colours: pyrender 0.1.45's FLAT shader renders vertex
        colours black with this PyOpenGL/Mesa stack (measured), while a material's
        ``baseColorFactor`` works; one primitive per colour level keeps draw calls few.
        """
        if not self.tris:
            return {}
        T = np.concatenate(self.tris)
        C = np.concatenate(self.cols).mean(1)          # per-face mean of (R, G)
        rq = np.rint(C[:, 0] * (r_levels - 1)).astype(int)
        gq = np.rint(C[:, 1] * (g_levels - 1)).astype(int)
        key = rq * g_levels + gq
        order = np.argsort(key, kind="stable")
        out = {}
        uniq, start = np.unique(key[order], return_index=True)
        bounds = list(start) + [len(order)]
        for j, k in enumerate(uniq):
            idx = order[bounds[j]:bounds[j + 1]]
            out[(int(k // g_levels), int(k % g_levels))] = T[idx].reshape(-1, 3).astype(np.float32)
        return out


def smooth_noise(rng, n_waves: int = 6, scale_m: float = 1.5):
    """A smooth random field f(points (n,3)) → (n,) in about [-1, 1] (sum of plane waves)."""
    k = rng.normal(0, 2 * np.pi / scale_m, (n_waves, 3))
    ph = rng.uniform(0, 2 * np.pi, n_waves)
    amp = rng.uniform(0.5, 1.0, n_waves)
    amp /= amp.sum()

    def f(P):
        return np.sin(np.asarray(P, float) @ k.T + ph) @ amp
    return f


# --------------------------------------------------------------------------- rooms

def _cells(poly: np.ndarray, cell: float):
    """Convex cells of a grid of ``cell`` m clipped to the polygon: list of (n,2) arrays."""
    P = Polygon(poly)
    (x0, y0), (x1, y1) = poly.min(0), poly.max(0)
    out = []
    for x in np.arange(x0, x1 - 1e-9, cell):
        for y in np.arange(y0, y1 - 1e-9, cell):
            c = shapely_box(x, y, min(x + cell, x1), min(y + cell, y1))
            g = c.intersection(P) if not P.contains(c) else c
            if g.is_empty or g.area < 1e-6 or g.geom_type != "Polygon":
                continue
            out.append(np.asarray(g.exterior.coords)[:-1])
    return out


def build_room(mb: MeshBuilder, room, rng) -> None:
    """Floor, ceiling (with its clutter kind), walls with windows/doors of one room."""
    poly = np.asarray(room.polygon, float)
    z0, z1 = room.z0, room.z_ceiling
    stain = smooth_noise(rng, 8, 2.0)
    fine = smooth_noise(rng, 8, 0.4)
    # floor: 1 m cells with smooth albedo variation (tiles, wear)
    for c in _cells(poly, 1.0):
        p = np.c_[c, np.full(len(c), z0)]
        alb = room.floor_albedo * (1 + 0.12 * stain(p) + 0.05 * fine(p))
        tris = np.stack([np.repeat(p[:1], len(p) - 2, 0), p[1:-1], p[2:]], 1)
        va = room.floor_albedo * (1 + 0.12 * stain(tris.reshape(-1, 3)) + 0.05 * fine(tris.reshape(-1, 3)))
        mb.add(tris, va.reshape(-1, 3))
    # ceiling
    if room.ceiling == "tbar":
        cell = 0.6
        for c in _cells(poly, cell):
            p = np.c_[c, np.full(len(c), z1)]
            a = room.ceiling_albedo * (1 + rng.normal(0, 0.035) + 0.06 * stain(p.mean(0, keepdims=True))[0])
            mb.add_polygon(p[::-1], a)
        (x0, y0), (x1, y1) = poly.min(0), poly.max(0)
        Pg = Polygon(poly)
        for x in np.arange(x0 + cell, x1 - 1e-6, cell):
            seg = Pg.intersection(shapely_box(x - 0.012, y0, x + 0.012, y1))
            if not seg.is_empty:
                (bx0, by0, bx1, by1) = seg.bounds
                mb.add_box(((bx0 + bx1) / 2, (by0 + by1) / 2, z1 - 0.006), (bx1 - bx0, by1 - by0, 0.012), albedo=0.9)
        for y in np.arange(y0 + cell, y1 - 1e-6, cell):
            seg = Pg.intersection(shapely_box(x0, y - 0.012, x1, y + 0.012))
            if not seg.is_empty:
                (bx0, by0, bx1, by1) = seg.bounds
                mb.add_box(((bx0 + bx1) / 2, (by0 + by1) / 2, z1 - 0.006), (bx1 - bx0, by1 - by0, 0.012), albedo=0.9)
    else:
        cellsz = 0.5 if room.ceiling == "concrete" else 1.0
        amp = 0.16 if room.ceiling == "concrete" else 0.06
        for c in _cells(poly, cellsz):
            p = np.c_[c, np.full(len(c), z1)][::-1]
            tris = np.stack([np.repeat(p[:1], len(p) - 2, 0), p[1:-1], p[2:]], 1)
            V = tris.reshape(-1, 3)
            va = room.ceiling_albedo * (1 + amp * stain(V) + 0.6 * amp * fine(V))
            mb.add(tris, va.reshape(-1, 3))
        if room.ceiling == "concrete":
            # formwork joints: dark straight lines every 1.2 m across the slab
            (x0, y0), (x1, y1) = poly.min(0), poly.max(0)
            for y in np.arange(y0 + 1.2, y1, 1.2):
                mb.add_box(((x0 + x1) / 2, y, z1 - 0.004), (x1 - x0, 0.03, 0.008), albedo=0.45)
    # walls
    n = len(poly)
    for i in range(n):
        if i in room.open_edges:
            continue
        a, b = poly[i], poly[(i + 1) % n]
        L = float(np.linalg.norm(b - a))
        d = (b - a) / L
        ops = sorted([o for o in room.openings if o.edge == i], key=lambda o: o.s0)
        # vertical strips: solid between openings, lintel/sill around them
        edges = [0.0]
        for o in ops:
            edges += [o.s0, o.s1]
        edges.append(L)
        def wall_piece(s0, s1, za, zb):
            if s1 - s0 < 1e-4 or zb - za < 1e-4:
                return
            p0, p1 = a + d * s0, a + d * s1
            q = [(*p0, za), (*p1, za), (*p1, zb), (*p0, zb)]
            mb.add_quad(q, room.wall_albedo, nu=max(1, int((s1 - s0) / 1.0)), nv=2,
                        albedo_fn=lambda P: room.wall_albedo * (1 + 0.08 * stain(P) + 0.03 * fine(P)))
        for k in range(len(ops) + 1):
            wall_piece(edges[2 * k], edges[2 * k + 1], z0, z1)
        inward = np.array([-d[1], d[0]])
        for o in ops:
            wall_piece(o.s0, o.s1, z0, z0 + o.z0)
            wall_piece(o.s0, o.s1, z0 + o.z1, z1)
            p0, p1 = a + d * o.s0, a + d * o.s1
            za, zb = z0 + o.z0, z0 + o.z1
            if o.kind == "window":
                # the sky behind the pane: brighter at the top; mullions and transom in front
                back = -inward * 0.12
                q = [(*(p0 + back), za), (*(p1 + back), za), (*(p1 + back), zb), (*(p0 + back), zb)]
                mb.add_quad(q, 0.0, nu=2, nv=3, shaded=False,
                            emission_fn=lambda P, za=za, zb=zb: (0.28 + 0.25 * (P[:, 2] - za) / max(zb - za, 1e-3)
                                                                 + 0.05 * fine(P)))
                nm = max(1, int(round((o.s1 - o.s0) / 1.2)))
                for m in range(nm + 1):
                    s = o.s0 + (o.s1 - o.s0) * m / nm
                    c = a + d * s + inward * 0.03
                    mb.add_box((*c, (za + zb) / 2), (0.06, 0.06, zb - za), yaw_deg=np.degrees(np.arctan2(d[1], d[0])),
                               albedo=0.35)
                c = a + d * (o.s0 + o.s1) / 2 + inward * 0.03
                for zz in (za, za + 0.62 * (zb - za), zb):
                    mb.add_box((*c, zz), (o.s1 - o.s0, 0.06, 0.06), yaw_deg=np.degrees(np.arctan2(d[1], d[0])), albedo=0.35)
                # window sill
                mb.add_box((*(a + d * (o.s0 + o.s1) / 2 + inward * 0.12), za - 0.02), (o.s1 - o.s0 + 0.1, 0.25, 0.04),
                           yaw_deg=np.degrees(np.arctan2(d[1], d[0])), albedo=0.8)
            elif o.kind == "door":
                back = -inward * 0.05
                q = [(*(p0 + back), za), (*(p1 + back), za), (*(p1 + back), zb), (*(p0 + back), zb)]
                mb.add_quad(q, 0.3 + 0.1 * rng.random())
                c = a + d * (o.s0 + o.s1) / 2 + inward * 0.01
                mb.add_box((*c, zb + 0.03), (o.s1 - o.s0 + 0.1, 0.04, 0.06), yaw_deg=np.degrees(np.arctan2(d[1], d[0])),
                           albedo=0.2)
        # skirting board
        for k in range(len(ops) + 1):
            s0, s1 = edges[2 * k], edges[2 * k + 1]
            if s1 - s0 > 1e-3:
                c = a + d * (s0 + s1) / 2 + inward * 0.01
                mb.add_box((*c, z0 + 0.05), (s1 - s0, 0.02, 0.1), yaw_deg=np.degrees(np.arctan2(d[1], d[0])), albedo=0.2)


def build_prop(mb: MeshBuilder, p) -> None:
    if p.kind == "box":
        mb.add_box(p.center, p.size, p.yaw_deg, p.albedo, p.emission)
    elif p.kind == "cylinder":
        mb.add_cylinder(p.p0, p.p1, p.radius, p.albedo, sections=16)
    elif p.kind == "quad":
        mb.add_quad(p.corners, p.albedo, p.emission, nu=p.subdivide, nv=p.subdivide, shaded=p.emission == 0)
    else:
        raise ValueError(p.kind)


# --------------------------------------------------------------------------- lamps

@dataclass
class LampInstance:
    """A rendered lamp: its ground truth and how it looks."""

    lamp_id: str
    model_id: str
    space_id: str
    T_W_O: np.ndarray               # ground-truth pose (includes tilt and yaw error)
    scale: np.ndarray               # (3,) per-axis scale of the rendered copy (dimension tolerance)
    state: str                      # healthy | dim | aged (end-blackened) | flicker
    intensity: float                # overall emitter intensity (G scale, 1 = nominal)
    emitter_W: np.ndarray           # (k,3) corners of the rendered (perturbed) emitter, world
    flicker: np.ndarray | None = None   # per-frame multipliers for flickering lamps
    extra: dict = field(default_factory=dict)


def _housing_parts(model):
    """Split a catalogue mesh into (housing faces mesh, suspension attachment xy list, body height)."""
    mesh = model.mesh
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    body_h = float(model.meta.get("dimensions_m", [0, 0, -mesh.bounds[0, 2]])[2])
    tri = V[F]
    cz = tri[:, :, 2]
    # suspension: faces reaching above the body (cables, rods)
    susp = np.any(cz < -(body_h + 0.004), axis=1)
    # emissive part: the faces on the emitter polygon at the emissive depth z_e — the
    # diffuser at the opening (z = 0), or a reflector recessed behind louvres
    z_e = _emissive_depth(model.emitter_corners, tri[~susp])
    poly = Polygon(model.emitter_corners[:, :2]).buffer(0.0015)
    cen = tri.mean(1)
    on_plane = (cen[:, 2] > z_e - 0.0045) & (cen[:, 2] < z_e + 0.0003)
    from shapely import contains_xy
    emissive = on_plane & contains_xy(poly, cen[:, 0], cen[:, 1])
    keep = ~(susp | emissive)
    housing = trimesh.Trimesh(V, F[keep], process=False)
    body_h = float(-tri[keep][:, :, 2].min())      # housing top above the emitter plane
    attach = []
    if susp.any():
        sv = tri[susp].reshape(-1, 3)
        for sgn in (-1, 1):
            m = np.sign(sv[:, 0]) == sgn
            if m.any():
                attach.append(sv[m, :2].mean(0))
    return housing, attach, body_h, z_e


def _emissive_depth(corners: np.ndarray, tri: np.ndarray, inset_m: float = 0.002, n: int = 41) -> float:
    """z (frame O) of the surface seen straight from below (+z, the floor side) through the emitter polygon.

    On a grid inside the polygon (inset by ``inset_m``), the first surface a ray going
    up (−z) meets is the highest-z face above the point; the emissive surface is the
    most common such depth (median): 0 for a diffuser on the opening; for a louvred
    luminaire (catalogue model_4) the reflector at the top of the cavity, since thin
    blades cover only a few grid points. The emitter is rendered there, so the blades
    and the cavity walls in front of it occlude it as in a real louvred luminaire.
    """
    from shapely import contains_xy
    poly = Polygon(np.asarray(corners, float)[:, :2]).buffer(-inset_m)
    if poly.is_empty:
        return 0.0
    x0, y0, x1, y1 = poly.bounds
    X, Y = np.meshgrid(np.linspace(x0, x1, n), np.linspace(y0, y1, n))
    X, Y = X.ravel(), Y.ravel()
    inside = contains_xy(poly, X, Y)
    X, Y = X[inside], Y[inside]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    flat = np.abs(det) > 1e-12                     # faces not seen edge-on from below
    a, b, c, det = a[flat], b[flat], c[flat], det[flat]
    px, py = X[:, None], Y[:, None]
    w1 = ((px - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (py - a[:, 1])) / det
    w2 = ((b[:, 0] - a[:, 0]) * (py - a[:, 1]) - (px - a[:, 0]) * (b[:, 1] - a[:, 1])) / det
    w0 = 1 - w1 - w2
    hit = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
    z = np.where(hit, w0 * a[:, 2] + w1 * b[:, 2] + w2 * c[:, 2], -np.inf)
    first = z.max(1)                                # +z towards the floor: the first surface hit from below
    first = first[np.isfinite(first)]
    return float(np.median(first)) if len(first) else 0.0


def _emitter_tris(corners: np.ndarray, nu: int = 24, nv: int = 3):
    """Triangles of an emitter polygon in frame O with (u, v) ∈ [0,1]² per vertex (rectangles: bilinear)."""
    c = np.asarray(corners, float)
    if len(c) == 4:
        u = np.linspace(0, 1, nu + 1)
        v = np.linspace(0, 1, nv + 1)
        U, V = np.meshgrid(u, v, indexing="ij")
        P = ((1 - U) * (1 - V))[..., None] * c[0] + (U * (1 - V))[..., None] * c[1] + \
            (U * V)[..., None] * c[2] + ((1 - U) * V)[..., None] * c[3]
        UV = np.stack([U, V], -1)
        def cells(A):
            a, b, cc, d = A[:-1, :-1], A[1:, :-1], A[1:, 1:], A[:-1, 1:]
            return np.concatenate([np.stack([a, b, cc], -2).reshape(-1, 3, A.shape[-1]),
                                   np.stack([a, cc, d], -2).reshape(-1, 3, A.shape[-1])])
        return cells(P), cells(UV)
    cen = c.mean(0)
    tris, uvs = [], []
    for i in range(len(c)):
        a, b = c[i], c[(i + 1) % len(c)]
        for r0, r1 in ((0.0, 0.5), (0.5, 1.0)):
            p = [cen + (a - cen) * r0, cen + (a - cen) * r1, cen + (b - cen) * r1, cen + (b - cen) * r0]
            w = [(r0, 0.5), (r1, 0.5), (r1, 0.5), (r0, 0.5)]
            tris += [[p[0], p[1], p[2]], [p[0], p[2], p[3]]]
            uvs += [[w[0], w[1], w[2]], [w[0], w[2], w[3]]]
    return np.asarray(tris), np.asarray(uvs)


def build_lamps(mb: MeshBuilder, spec, catalogue, rng, n_frames: int):
    """Place every lamp of the scene: perturbed catalogue mesh + emitter + wires.

    Returns (lamps: list[LampInstance], flicker_meshes: list[(positions, colours, lamp index)]).
    Emitters of steady lamps go into ``mb``; flickering ones are returned separately
    (their brightness changes per frame).
    """
    room_of = {r.id: r for r in spec.rooms}
    parts = {}
    lamps, flicker = [], []
    for i, slot in enumerate(spec.lamps):
        if slot.model_id not in catalogue.models:
            raise KeyError(f"scene {spec.name!r} uses lamp model {slot.model_id!r} "
                           f"that the catalogue {catalogue.path} does not define")
        model = catalogue.models[slot.model_id]
        if slot.model_id not in parts:
            parts[slot.model_id] = _housing_parts(model)
        housing, attach, body_h, z_e = parts[slot.model_id]
        room = room_of[slot.space_id]
        zc = room.z_ceiling
        suspended = model.meta.get("mounting") == "suspended"
        susp = (slot.suspension_m if slot.suspension_m is not None else float(model.meta.get("suspension_m", 0.0))) \
            if suspended else 0.0
        dims = np.maximum(np.asarray(model.meta.get("dimensions_m", model.mesh.extents), float), 0.02)
        scale = 1 + np.clip(rng.normal(0, 0.0025, 3), -0.005, 0.005) / dims     # a few mm on each dimension
        yaw = np.radians(slot.yaw_deg + rng.normal(0, 0.6))
        tilt_sigma = 0.8 if suspended else 0.25
        tilt_axis = rng.uniform(0, 2 * np.pi)
        tilt = Rotation.from_rotvec(np.radians(rng.normal(0, tilt_sigma)) * np.array([np.cos(tilt_axis), np.sin(tilt_axis), 0]))
        # nominal frame O: x along the long side (yaw), z towards the floor
        R_nom = np.array([[np.cos(yaw), np.sin(yaw), 0.0], [np.sin(yaw), -np.cos(yaw), 0.0], [0.0, 0.0, -1.0]])
        R_W_O = tilt.as_matrix() @ R_nom
        xy = np.array([slot.x, slot.y]) + rng.normal(0, 0.01, 2)
        z = zc - susp - body_h * scale[2]
        T_W_O = make_pose(R_W_O, [xy[0], xy[1], z])
        S = np.diag(np.r_[scale, 1.0])
        T_render = T_W_O @ S
        alb = 0.45 + 0.25 * rng.random()
        mb.add_trimesh(housing, T_render, alb)
        # suspension wires: vertical (gravity) from the attachment points to the ceiling, with a canopy
        if suspended:
            for a in attach:
                p = transform_points(T_render, [[a[0], a[1], -body_h]])[0]
                mb.add_cylinder(p, [p[0], p[1], zc], 0.002, albedo=0.25, sections=4)
                mb.add_box([p[0], p[1], zc - 0.015], (0.07, 0.07, 0.03), albedo=0.8)
        # emitter: state and intensity pattern
        r = rng.random()
        state = "healthy" if r < 0.82 else "dim" if r < 0.89 else "aged" if r < 0.95 else "flicker"
        intensity = {"healthy": 1.0, "dim": 0.3, "aged": 1.0, "flicker": 1.0}[state] * rng.uniform(0.85, 1.0)
        corners_O = model.emitter_corners * scale
        # drawn on the emissive surface (recessed for louvred models); ground truth keeps
        # the catalogue polygon (the opening, z = 0)
        tris_O, uv = _emitter_tris(corners_O + [0.0, 0.0, z_e * scale[2]])
        tris_W = transform_points(T_W_O, tris_O.reshape(-1, 3)).reshape(-1, 3, 3)
        dirt = smooth_noise(rng, 6, 0.25)
        u = uv[..., 0]
        v = uv[..., 1]
        g = intensity * (0.92 + 0.08 * np.cos(4 * np.pi * v)) * (1 - 0.25 * np.clip(dirt(tris_O.reshape(-1, 3)).reshape(u.shape), 0, 1))
        if state == "aged":      # blackened tube ends
            dmin = np.minimum(u, 1 - u)
            g = g * (1 - 0.97 * np.exp(-dmin / 0.06))
        g = np.clip(g, 0, 1)
        lamp = LampInstance(f"L{i + 1:03d}", slot.model_id, slot.space_id, T_W_O, scale, state, intensity,
                            transform_points(T_W_O, corners_O))
        # the lit (rendered) emitter polygon, world: the ground-truth visible fraction is
        # measured on it (louvres and cavity walls in front of a recessed emitter hide it)
        lamp.extra["lit_W"] = transform_points(T_W_O, corners_O + [0.0, 0.0, z_e * scale[2]])
        if state == "flicker":
            # a failing tube: mostly on, with frame-to-frame drops (30 fps samples a 100 Hz flicker)
            f = np.clip(1 - np.abs(rng.normal(0, 0.35, n_frames)), 0.08, 1.0)
            f[rng.random(n_frames) < 0.08] = 0.05
            lamp.flicker = f
            flicker.append((tris_W, g, len(lamps)))
        else:
            mb.add(tris_W, 0.9, g, shaded=False)
        lamps.append(lamp)
    return lamps, flicker
