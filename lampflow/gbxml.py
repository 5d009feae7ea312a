"""gbXML I/O: safe parsing, Space geometry, point-in-Space tests, LightingSystem output.

The paper's "automatic inclusion of lighting information in BIM" (§3.6): each fused
lamp is placed in the Space (thermal zone) that contains it, by a point-in-polyhedron
test, and written back into the building's own gbXML as a root ``LightingSystem``
referenced from the Space's ``Lighting`` element by ``lightingSystemIdRef``.

Everything here works on metres in the building model frame W (z up, DESIGN §2);
gbXML length units are converted at I/O:

- Coordinates of a ``ShellGeometry`` / ``PlanarGeometry`` with a ``unit`` attribute are
  in that unit; without one they are in the document's ``gbXML/@lengthUnit``. (The XSD
  gives ``ShellGeometry/@unit`` a default of Meters, but real exports — Revit among
  them, see ``nrel_RegressionTesting_Office_Revit2025_v703.xml`` — omit it while
  writing Feet; the document unit is what they mean.)
- What we write carries an explicit ``unit`` equal to the document unit, so readers of
  either convention read it right.

Untrusted input (DESIGN §7): parsed from bytes (so the XML declaration / BOM decides the
encoding: UTF-8, UTF-8 with BOM, UTF-16), with entity resolution, network access, DTD
loading and huge trees disabled, and any ``<!DOCTYPE`` rejected outright — gbXML never
needs one, and rejecting it stops entity-expansion ("billion laughs") attacks at once.
Problems raise :class:`lampflow.errors.InputError` naming the file and element.

Output preserves the input tree exactly (elements, attributes, text, comments, order);
only new ``LightingSystem`` elements (root level, after the existing ones or after
``Campus``) and new ``Lighting`` children of Spaces are added. The output is written as
UTF-8 whatever the input encoding was. lxml's XSD validation does not report dangling
IDREFs, so :func:`check_references` does that check itself.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from lxml import etree

from .errors import InputError

GBXML_NS = "http://www.gbxml.org/schema"
_NS = {"g": GBXML_NS}
_Q = "{%s}" % GBXML_NS

#: Metres per gbXML ``lengthUnitEnum`` value (exact definitions of the units).
LENGTH_UNIT_M = {
    "Kilometers": 1000.0,
    "Meters": 1.0,
    "Centimeters": 0.01,
    "Millimeters": 0.001,
    "Miles": 1609.344,
    "Yards": 0.9144,
    "Feet": 0.3048,
    "Inches": 0.0254,
}

#: Attributes of type ``xsd:IDREF`` in GreenBuildingXML_Ver7.03.xsd (by name; the schema
#: uses each of these names only as an IDREF, except ``ShadeSchedule/@scheduleIdRef``,
#: which the schema declares as an ``xsd:ID`` — see ``_IDREF_EXCEPTIONS``). Derived from
#: the XSD; ``tests/test_gbxml.py`` checks this set against the schema file.
IDREF_ATTRIBUTES = frozenset({
    "airChangesSchedIdRef", "airLoopEquipIdRef", "airLoopIdRef", "airSystemIdRef",
    "buildingStoreyIdRef", "constructionIdRef", "controlZoneIdRef", "coolSchedIdRef",
    "dayScheduleIdRef", "designCoolWeathIdRef", "designHeatWeathIdRef",
    "equipmentScheduleIdRef", "extEquipIdRef", "fanSchedIdRef", "fanTempSchedIdRef",
    "gapIdRef", "glazeIdRef", "heatSchedIdRef", "hydronicLoopEquipIdRef",
    "hydronicLoopIdRef", "intEquipIdRef", "layerIdRef", "lightIdRef",
    "lightScheduleIdRef", "lightingControlIdRef", "lightingSystemIdRef", "materialIdRef",
    "meterIdRef", "oppositeIdRef", "outAirSchedIdRef", "peopleScheduleIdRef",
    "performanceId", "performanceIdRef", "personId", "primaryLoopId",
    "processScheduleId", "programId", "programIdRef", "resetSchedIdRef",
    "scheduleIdRef", "scheduleShadeIdRef", "shadeScheduleIdRef", "spaceIdRef",
    "surfaceIdRef", "waterMeterIdRef", "waterScheduleIdRef", "waterTempScheduleIdRef",
    "waterUseScheduleIdRef", "weekScheduleIdRef", "windowTypeIdRef", "zoneHVACEquipmentIdRef",
    "zoneIdRef",
})
#: (element local name, attribute) pairs whose attribute is an ``xsd:ID`` despite its name.
_IDREF_EXCEPTIONS = frozenset({("ShadeSchedule", "scheduleIdRef")})
#: The schema's ``xsd:ID`` attributes: ``id`` everywhere, plus the exception above.
ID_ATTRIBUTE = "id"

_NCNAME_BAD = re.compile(r"[^A-Za-z0-9_.\-]")


# --------------------------------------------------------------------------- parsing

def _parser() -> etree.XMLParser:
    # Entity resolution off, no network, no DTD loading, no huge trees: untrusted input.
    return etree.XMLParser(resolve_entities=False, no_network=True, huge_tree=False,
                           load_dtd=False, dtd_validation=False, remove_blank_text=False)


def _has_doctype(data: bytes) -> bool:
    """A DOCTYPE / ENTITY declaration anywhere in the bytes, in UTF-8 or UTF-16.

    Scanning the whole buffer (a few linear ``bytes.find``) cannot be outflanked by
    padding the prolog. A legitimate gbXML never has a DTD; the rare false alarm (the
    token inside a comment) is refused with the same clear message. After parsing,
    the tree's docinfo is checked again.
    """
    return any(tok.encode(enc) in data for tok in ("<!DOCTYPE", "<!ENTITY")
               for enc in ("utf-8", "utf-16-le", "utf-16-be"))


def parse_gbxml(data: bytes, source: str | Path | None = None) -> etree._ElementTree:
    """Parse untrusted gbXML bytes safely.

    Parameters
    ----------
    data : the raw file content (UTF-8, UTF-8 with BOM or UTF-16; the XML declaration
        and byte-order mark decide).
    source : file name used in error messages.

    Returns
    -------
    The parsed tree. Its root is ``{http://www.gbxml.org/schema}gbXML``.

    Raises
    ------
    InputError
        Not bytes, not well-formed XML, a DOCTYPE / entity declaration (rejected before
        any parsing, so an entity-expansion attack fails at once), or a root element
        that is not ``gbXML`` in the gbXML namespace.
    """
    src = str(source) if source is not None else "<building gbXML>"
    if not isinstance(data, (bytes, bytearray)):
        raise InputError(src, None, f"expected the gbXML file's bytes, got {type(data).__name__}")
    data = bytes(data)
    if not data.strip():
        raise InputError(src, None, "empty file; expected a gbXML document")
    if _has_doctype(data):
        raise InputError(src, "DOCTYPE", "gbXML with a DOCTYPE / entity declarations is "
                         "refused (untrusted input; possible entity-expansion attack)")
    try:
        root = etree.fromstring(data, parser=_parser())
    except etree.XMLSyntaxError as exc:
        line = exc.lineno if getattr(exc, "lineno", None) else None
        raise InputError(src, None, f"not well-formed XML: {exc.msg}", line=line) from None
    except ValueError as exc:  # e.g. an encoding declaration lxml refuses
        raise InputError(src, None, f"cannot parse as XML: {exc}") from None
    tree = root.getroottree()
    if tree.docinfo.doctype or tree.docinfo.internalDTD is not None:
        raise InputError(src, "DOCTYPE", "gbXML with a DOCTYPE is refused (untrusted input)")
    qn = etree.QName(root)
    if qn.localname != "gbXML" or qn.namespace != GBXML_NS:
        raise InputError(src, "gbXML", f"root element is {root.tag!r}; expected "
                         f"'gbXML' in namespace {GBXML_NS!r}", line=root.sourceline)
    return tree


def load_building_bytes(path: str | Path) -> tuple[bytes, list[Path]]:
    """pipeline.yaml loader of the survey's ``building`` source: the raw gbXML bytes.

    Parsing happens in the ``bim`` stage; this only reads the file (the bytes are what
    the cache digests). Returns ``(bytes, [path])``.

    Raises
    ------
    InputError
        The file is missing, a directory, or unreadable.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(p, "building", "gbXML building model file does not exist")
    if not p.is_file():
        raise InputError(p, "building", "expected a gbXML file, found a directory")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise InputError(p, "building", f"cannot read the gbXML file ({exc.strerror})") from None
    return data, [p]


# --------------------------------------------------------------------------- units

def unit_to_m(unit: str | None, where: str = "lengthUnit", source: str | None = None) -> float:
    """Metres per one ``unit`` (a gbXML ``lengthUnitEnum`` value)."""
    try:
        return LENGTH_UNIT_M[unit]
    except KeyError:
        raise InputError(source or "<building gbXML>", where,
                         f"unknown length unit {unit!r}; expected one of "
                         f"{', '.join(LENGTH_UNIT_M)}") from None


def document_length_unit(tree: etree._ElementTree) -> str:
    """The document's default length unit (``gbXML/@lengthUnit``; Meters when absent)."""
    return tree.getroot().get("lengthUnit") or "Meters"


def _geometry_scale(geom: etree._Element, doc_unit: str, source: str | None) -> float:
    unit = geom.get("unit") or doc_unit
    return unit_to_m(unit, f"{etree.QName(geom).localname}[@id={geom.get('id')!r}]/@unit", source)


def _polyloop_points(loop: etree._Element, scale: float) -> np.ndarray | None:
    pts = []
    for cp in loop.iterfind("g:CartesianPoint", _NS):
        coords = [c.text for c in cp.iterfind("g:Coordinate", _NS)]
        if len(coords) != 3:
            return None
        try:
            pts.append([float(c) for c in coords])
        except (TypeError, ValueError):
            return None
    if len(pts) < 3:
        return None
    P = np.asarray(pts, float) * scale
    if not np.all(np.isfinite(P)):
        return None
    # Drop a repeated closing vertex (some exporters close the loop explicitly).
    if len(P) > 3 and np.allclose(P[0], P[-1]):
        P = P[:-1]
    return P


# --------------------------------------------------------------------------- Spaces

def _face_key(P: np.ndarray) -> frozenset:
    """Order- and orientation-free identity of a polygon (vertices rounded to 1 mm)."""
    return frozenset(map(tuple, np.round(np.asarray(P, float), 3)))


@dataclass(frozen=True)
class Space:
    """One gbXML ``Space`` with its boundary in metres (building frame W).

    Attributes
    ----------
    id : the Space's ``id``.
    name : its ``Name`` text ('' when absent).
    polygons : boundary polygons, each an (n, 3) float array in metres. Faces internal
        to the Space (a Surface whose adjacent Spaces are all this Space, e.g. the
        InteriorFloor of a two-storey Space) are left out.
    source : where the boundary came from: ``"shell"`` (``ShellGeometry/ClosedShell/
        PolyLoop``, the interior finish shell), ``"surfaces"`` (the ``PlanarGeometry``
        of the building's ``Surface`` elements that name this Space in
        ``AdjacentSpaceId/@spaceIdRef``), or ``"none"`` (no usable geometry: such a
        Space is listed but never receives lamps — the documented fallback).
    """

    id: str
    name: str
    polygons: list = field(default_factory=list)
    source: str = "none"

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) axis-aligned bounds in metres (NaN when there is no geometry)."""
        if not self.polygons:
            return np.full((2, 3), np.nan)
        allp = np.concatenate(self.polygons)
        return np.stack([allp.min(0), allp.max(0)])


def _as_tree(xml: bytes | etree._ElementTree, source=None) -> etree._ElementTree:
    if isinstance(xml, etree._ElementTree):
        return xml
    return parse_gbxml(xml, source)


def read_spaces(xml: bytes | etree._ElementTree, source: str | Path | None = None,
                prefer: str = "shell") -> list[Space]:
    """Read every ``Space`` of a gbXML document with its boundary in metres.

    Parameters
    ----------
    xml : gbXML bytes (parsed safely, see :func:`parse_gbxml`) or an already parsed tree.
    source : file name for error messages.
    prefer : ``"shell"`` (default): the Space's ``ShellGeometry`` when it has one, else
        its Surfaces; ``"surfaces"``: the Surfaces when there are any, else the shell.

    Returns
    -------
    list of :class:`Space`, in document order. Units converted to metres (see module
    docstring for the ShellGeometry-without-``unit`` rule).
    """
    tree = _as_tree(xml, source)
    src = str(source) if source is not None else None
    root = tree.getroot()
    doc_unit = document_length_unit(tree)
    unit_to_m(doc_unit, "gbXML/@lengthUnit", src)

    surfaces_of: dict[str, list[np.ndarray]] = {}
    internal_of: dict[str, set] = {}
    for surf in root.iterfind(".//g:Campus/g:Surface", _NS):
        refs = [a.get("spaceIdRef") for a in surf.iterfind("g:AdjacentSpaceId", _NS)]
        # A Surface whose adjacent Spaces are all one Space (Revit's InteriorFloor inside
        # a two-storey Space) is internal to it: it bounds nothing, and a parity test
        # would count it as a boundary, so it is left out of that Space's geometry.
        internal = len(refs) >= 2 and len(set(refs)) == 1
        for geom in surf.iterfind("g:PlanarGeometry", _NS):   # not the Openings' geometry
            scale = _geometry_scale(geom, doc_unit, src)
            for loop in geom.iterfind("g:PolyLoop", _NS):
                P = _polyloop_points(loop, scale)
                if P is None:
                    continue
                if internal:
                    internal_of.setdefault(refs[0], set()).add(_face_key(P))
                    continue
                for r in dict.fromkeys(refs):
                    if r:
                        surfaces_of.setdefault(r, []).append(P)

    spaces = []
    for sp in root.iterfind(".//g:Space", _NS):
        sid = sp.get("id") or ""
        name_el = sp.find("g:Name", _NS)
        name = (name_el.text or "").strip() if name_el is not None else ""
        shell = []
        for geom in sp.iterfind("g:ShellGeometry", _NS):
            scale = _geometry_scale(geom, doc_unit, src)
            for loop in geom.iterfind("g:ClosedShell/g:PolyLoop", _NS):
                P = _polyloop_points(loop, scale)
                if P is not None and _face_key(P) not in internal_of.get(sid, ()):
                    shell.append(P)
        surfs = surfaces_of.get(sid, [])
        order = [("shell", shell), ("surfaces", surfs)]
        if prefer == "surfaces":
            order.reverse()
        polys, kind = [], "none"
        for k, p in order:
            if len(p) >= 4:        # fewer than 4 faces cannot enclose a volume
                polys, kind = p, k
                break
        spaces.append(Space(id=sid, name=name, polygons=[p.copy() for p in polys], source=kind))
    return spaces


# --------------------------------------------------------------------------- geometry

#: Ray directions for the parity vote: n unit vectors spread over the sphere (a
#: Fibonacci spiral), none parallel to the axis-aligned walls, floors and ceilings
#: that dominate building models, so no ray grazes a face or runs along an edge.
def _vote_directions(n: int = 15) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = i * math.pi * (3.0 - math.sqrt(5.0)) + 0.3141
    r = np.sqrt(1.0 - z * z)
    d = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


@dataclass
class _PlanarPolygon:
    origin: np.ndarray      # (3,) a point of the plane (vertex centroid)
    normal: np.ndarray      # (3,) unit normal (Newell)
    u: np.ndarray           # (3,) in-plane basis
    v: np.ndarray
    xy: np.ndarray          # (n, 2) vertices in (u, v)
    verts: np.ndarray       # (n, 3)


def _prepare(polygons: Sequence[np.ndarray]) -> list[_PlanarPolygon]:
    # Faces listed twice are kept: parity then ignores them, which is right for the
    # shared face of two touching ClosedShells of one ShellGeometry (a union).
    out = []
    for P in polygons:
        P = np.asarray(P, float)
        nxt = np.roll(P, -1, axis=0)
        # Newell's normal: robust for non-convex and slightly non-planar loops.
        n = np.array([np.sum((P[:, 1] - nxt[:, 1]) * (P[:, 2] + nxt[:, 2])),
                      np.sum((P[:, 2] - nxt[:, 2]) * (P[:, 0] + nxt[:, 0])),
                      np.sum((P[:, 0] - nxt[:, 0]) * (P[:, 1] + nxt[:, 1]))])
        nn = np.linalg.norm(n)
        if nn < 1e-12:
            continue  # degenerate (zero-area) loop
        n = n / nn
        o = P.mean(0)
        a = np.eye(3)[np.argmin(np.abs(n))]
        u = np.cross(n, a)
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        d = P - o
        out.append(_PlanarPolygon(o, n, u, v, np.stack([d @ u, d @ v], 1), P))
    return out


def _inside_2d(px: np.ndarray, py: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon for arrays of 2D points (any shape) against one polygon."""
    x0, y0 = xy[:, 0], xy[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    px = px[..., None]
    py = py[..., None]
    straddle = (y0 > py) != (y1 > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        xcross = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
    return np.count_nonzero(straddle & (px < xcross), axis=-1) % 2 == 1


def inside_votes(points: np.ndarray, polygons: Sequence[np.ndarray],
                 n_directions: int = 15, miss_weight: float = 0.5) -> np.ndarray:
    """Share of rays that say "inside" for each point (see :func:`points_in_polyhedron`).

    Each point casts ``n_directions`` rays (fixed, spread over the sphere). A ray that
    crosses the boundary an odd number of times votes inside, a ray with an even, non-zero
    count votes outside, and a ray that hits nothing — outside, or left through a hole —
    votes outside with weight ``miss_weight``. Returns the inside share of the votes,
    (m,) floats in [0, 1]. ``miss_weight`` 0.5 and 15 rays were chosen by measurement: on
    hand-placed points in all three shared samples (shells, and Surfaces-only geometry)
    they made no error, where 7 rays or weights 0–0.25 did (see tests/test_gbxml.py).
    """
    pts = np.atleast_2d(np.asarray(points, float))
    m = len(pts)
    polys = _prepare(polygons)
    if m == 0 or len(polys) < 4:
        return np.zeros(m)
    D = _vote_directions(n_directions)                        # (k, 3)
    crossings = np.zeros((m, len(D)), np.int64)
    for poly in polys:
        denom = D @ poly.normal                               # (k,)
        dist = (poly.origin - pts) @ poly.normal              # (m,)
        ok = np.abs(denom) > 1e-9                            # rays not parallel to the plane
        t = dist[:, None] / np.where(ok, denom, 1.0)[None, :]  # (m, k) ray parameter, m
        valid = ok[None, :] & (t > 1e-9)
        t = np.where(valid, t, 0.0)
        H = pts[:, None, :] + t[..., None] * D[None, :, :] - poly.origin   # (m, k, 3)
        hit = _inside_2d(H @ poly.u, H @ poly.v, poly.xy) & valid
        crossings += hit
    odd = (crossings % 2 == 1).sum(axis=1)
    even = ((crossings % 2 == 0) & (crossings > 0)).sum(axis=1)
    missed = (crossings == 0).sum(axis=1)
    total = odd + even + miss_weight * missed
    return np.where(total > 0, odd / np.maximum(total, 1e-12), 0.0)


def points_in_polyhedron(points: np.ndarray, polygons: Sequence[np.ndarray],
                         n_directions: int = 15) -> np.ndarray:
    """Robust point-in-polyhedron test for leaky, mis-oriented polygon shells.

    Ray-parity voting (:func:`inside_votes`): a point is inside when more than half of
    the (weighted) rays vote inside. Parity ignores face orientation, so mis-oriented
    faces do not matter (a signed method — the generalized winding number, or trimesh's
    ``contains`` — needs consistent orientation and a watertight mesh). A ray that leaves
    through a hole hits nothing and counts only half a vote "outside": real exports have
    walls that stop short of the ceiling (Revit, ``nrel_…Office`` Space "1-01": a 2.3 ft
    open band), so a lamp just under the ceiling sees open sky sideways and closed faces
    up and down. Written by hand because no installed
    library does a non-watertight, orientation-free containment test.

    Parameters
    ----------
    points : (m, 3) query points, metres.
    polygons : planar boundary polygons, each (n, 3), metres, any orientation.
    n_directions : rays per point (odd, so a full vote cannot tie).

    Returns
    -------
    (m,) bool.
    """
    return inside_votes(points, polygons, n_directions) > 0.5


def distance_to_polygons(points: np.ndarray, polygons: Sequence[np.ndarray]) -> np.ndarray:
    """Euclidean distance (m) from each point to the nearest boundary polygon.

    (m, 3) points → (m,) distances; ``inf`` when there are no polygons.
    """
    pts = np.atleast_2d(np.asarray(points, float))
    best = np.full(len(pts), np.inf)
    for poly in _prepare(polygons):
        d = pts - poly.origin
        h = d @ poly.normal
        inside = _inside_2d(d @ poly.u, d @ poly.v, poly.xy)
        dist = np.where(inside, np.abs(h), np.inf)
        a = poly.verts
        b = np.roll(a, -1, axis=0)
        ab = b - a                                             # (n, 3)
        ap = pts[:, None, :] - a[None]                         # (m, n, 3)
        den = np.maximum((ab * ab).sum(-1), 1e-24)
        s = np.clip((ap * ab[None]).sum(-1) / den, 0.0, 1.0)
        edge = np.linalg.norm(ap - s[..., None] * ab[None], axis=-1).min(axis=1)
        best = np.minimum(best, np.minimum(dist, edge))
    return best


@dataclass(frozen=True)
class Assignment:
    """Which Space a point belongs to: ``space_id`` ('' when unassigned), ``method``
    (``inside`` / ``tolerance`` / ``unassigned``) and ``distance_m`` (0 when inside,
    else the distance to the nearest Space boundary, m)."""

    space_id: str
    method: str
    distance_m: float


def assign_points(points: np.ndarray, spaces: Sequence[Space],
                  tolerance_m: float = 0.3) -> list[Assignment]:
    """Assign points (lamp positions, m, frame W) to Spaces (paper §3.6).

    A point inside one Space's boundary (:func:`points_in_polyhedron`) goes to it; a
    point inside several (nested or overlapping shells, or a leak) goes to the one with
    the clearest inside vote, then the smallest bounding box (the most specific). A point inside none goes to the Space
    whose boundary is nearest when that distance is ≤ ``tolerance_m`` — ShellGeometry
    is the interior finish shell, 0.2–0.25 ft inside the walls, so a lamp next to a wall
    can fall between shells — method ``tolerance``; beyond it the point is
    ``unassigned``. Spaces without geometry (``source == "none"``) never receive points.
    """
    pts = np.atleast_2d(np.asarray(points, float)).reshape(-1, 3)
    usable = [s for s in spaces if s.polygons]
    m = len(pts)
    if m == 0:
        return []
    if not usable:
        return [Assignment("", "unassigned", math.inf) for _ in range(m)]
    inside = np.zeros((m, len(usable)), float)      # inside vote share per Space
    dist = np.full((m, len(usable)), np.inf)
    size = np.zeros(len(usable))
    for j, sp in enumerate(usable):
        lo, hi = sp.bounds
        size[j] = float(np.prod(np.maximum(hi - lo, 1e-6)))
        near = np.all((pts >= lo - tolerance_m - 1e-9) & (pts <= hi + tolerance_m + 1e-9), axis=1)
        if not near.any():
            continue
        inside[near, j] = inside_votes(pts[near], sp.polygons)
        dist[near, j] = distance_to_polygons(pts[near], sp.polygons)
    # Distances outside the tolerance box are only lower-bounded; compute them exactly
    # for points that fall in no Space, so the reported nearest distance is true.
    for i in np.flatnonzero(~(inside > 0.5).any(axis=1) & ~np.isfinite(dist).any(axis=1)):
        for j, sp in enumerate(usable):
            dist[i, j] = distance_to_polygons(pts[i:i + 1], sp.polygons)[0]
    out = []
    for i in range(m):
        hits = np.flatnonzero(inside[i] > 0.5)
        if len(hits):
            # Several: the clearest vote wins, then the smallest (most specific) Space.
            j = min(hits, key=lambda h: (-inside[i, h], size[h]))
            out.append(Assignment(usable[j].id, "inside", 0.0))
            continue
        j = int(np.argmin(dist[i]))
        d = float(dist[i, j])
        if d <= tolerance_m:
            out.append(Assignment(usable[j].id, "tolerance", d))
        else:
            out.append(Assignment("", "unassigned", d))
    return out


# --------------------------------------------------------------------------- references

def _local(el) -> str:
    return etree.QName(el).localname if isinstance(el.tag, str) else ""


def document_ids(tree: etree._ElementTree) -> dict[str, list]:
    """``id`` value → elements carrying it (xsd:ID attributes of the gbXML schema)."""
    ids: dict[str, list] = {}
    for el in tree.getroot().iter(etree.Element):
        v = el.get(ID_ATTRIBUTE)
        if v is not None:
            ids.setdefault(v, []).append(el)
        if _local(el) == "ShadeSchedule" and el.get("scheduleIdRef") is not None:
            ids.setdefault(el.get("scheduleIdRef"), []).append(el)
    return ids


def check_references(tree: etree._ElementTree) -> list[str]:
    """Every IDREF resolved and every ID unique — the check lxml's XSD validation skips.

    Returns a list of human-readable problems (empty when all is well), each naming
    the element, its line and the attribute.
    """
    problems = []
    ids = document_ids(tree)
    for v, els in ids.items():
        if len(els) > 1:
            lines = ", ".join(str(e.sourceline) for e in els)
            problems.append(f"id {v!r} is used {len(els)} times (lines {lines})")
    for el in tree.getroot().iter(etree.Element):
        name = _local(el)
        for attr, val in el.attrib.items():
            if attr in IDREF_ATTRIBUTES and (name, attr) not in _IDREF_EXCEPTIONS:
                if val not in ids:
                    problems.append(f"<{name}> line {el.sourceline}: {attr}={val!r} "
                                    "refers to no element id")
    return problems


def validate_xsd(xml: bytes, schema_path: str | Path) -> list[str]:
    """Validate gbXML bytes against an XSD file; the list of schema errors (empty = valid).

    The schema file is trusted project data (``gbxml/schema/GreenBuildingXML_Ver7.03.xsd``).
    """
    schema = etree.XMLSchema(etree.parse(str(schema_path)))
    doc = etree.fromstring(xml, parser=_parser()).getroottree()
    schema.validate(doc)
    return [f"line {e.line}: {e.message}" for e in schema.error_log]


def make_id(base: str, taken: set[str]) -> str:
    """A valid, unused ``xsd:ID`` (NCName) built from ``base``; adds it to ``taken``."""
    s = _NCNAME_BAD.sub("_", base) or "id"
    if not (s[0].isalpha() or s[0] == "_"):
        s = "_" + s
    cand, k = s, 2
    while cand in taken:
        cand = f"{s}-{k}"
        k += 1
    taken.add(cand)
    return cand


# --------------------------------------------------------------------------- writing

@dataclass
class LightingSystemSpec:
    """One ``LightingSystem`` to write: one lamp model installed ``count`` times in one
    Space (``space_id`` None for lamps outside every Space).

    ``boxes`` are the luminaires' bodies as (8, 3) box corners in metres, frame W, in
    the order of :func:`box_corners`; they become the system's ``ShellGeometry`` (one
    ``ClosedShell`` per luminaire). ``power_w`` and ``cost_eur`` are per luminaire
    (written as totals: × count), ``lumens`` per lamp; NumberOfLamps is written as
    count × ``lamps_per_luminaire``.
    """

    model_id: str
    space_id: str | None
    boxes: list
    manufacturer: str | None = None
    lamp: str | None = None
    luminaire: str | None = None
    lamps_per_luminaire: int = 1
    power_w: float | None = None
    lumens: float | None = None
    dimensions_m: Sequence[float] | None = None     # length, width, height
    cost_eur: float | None = None

    @property
    def count(self) -> int:
        return len(self.boxes)


def box_corners(lo: Sequence[float], hi: Sequence[float], T_W_O: np.ndarray) -> np.ndarray:
    """(8, 3) corners of the box [lo, hi] (frame O, m) posed by ``T_W_O`` (frame W).

    Corner index = 4·iz + 2·iy + ix with i* ∈ {0 (lo), 1 (hi)}.
    """
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c = np.array([[(hi if ix else lo)[0], (hi if iy else lo)[1], (hi if iz else lo)[2]]
                  for iz in (0, 1) for iy in (0, 1) for ix in (0, 1)])
    return c @ np.asarray(T_W_O)[:3, :3].T + np.asarray(T_W_O)[:3, 3]


# Faces of box_corners' indexing, counter-clockwise seen from outside (outward normal
# by the right-hand rule, as gbXML's PolyLoop documentation asks) for a proper rotation.
_BOX_FACES = ((0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5))


def _fmt(x: float) -> str:
    s = f"{x:.6f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def _sub(parent, name: str, text: str | None = None, **attrib) -> etree._Element:
    el = etree.SubElement(parent, _Q + name, {k: v for k, v in attrib.items() if v is not None})
    if text is not None:
        el.text = text
    return el


def _lighting_system_element(spec: LightingSystemSpec, ls_id: str, sg_id: str,
                             unit: str) -> etree._Element:
    """Build one ``LightingSystem`` element (children in the XSD's choice order)."""
    per_m = LENGTH_UNIT_M[unit]
    ls = etree.Element(_Q + "LightingSystem", {"id": ls_id})
    n_lamps = spec.count * max(int(spec.lamps_per_luminaire or 1), 1)
    if spec.manufacturer:
        _sub(ls, "Manufacturer", spec.manufacturer)
    _sub(ls, "NumberOfLamps", str(n_lamps))
    if spec.lumens is not None:
        _sub(ls, "LumensPerLamp", _fmt(spec.lumens))
    if spec.dimensions_m is not None:
        dims = _sub(ls, "Dimensions")
        L, W, H = (list(spec.dimensions_m) + [None, None, None])[:3]
        for tag, val in (("Height", H), ("Width", W), ("Length", L)):
            if val is not None:
                _sub(dims, tag, _fmt(float(val) / per_m), unit=unit)
    if spec.power_w is not None:
        _sub(ls, "InputWatts", _fmt(spec.power_w * spec.count), unit="Watt")
    _sub(ls, "Lamp", spec.lamp or spec.model_id)
    if spec.luminaire:
        _sub(ls, "Luminaire", spec.luminaire)
    if spec.cost_eur is not None:
        cost = _sub(ls, "Cost", costType="PurchaseCost")
        _sub(cost, "CostValue", _fmt(spec.cost_eur * spec.count), currency="Euros")
    if spec.boxes:
        sg = _sub(ls, "ShellGeometry", id=sg_id, unit=unit)
        for box in spec.boxes:
            shell = _sub(sg, "ClosedShell")
            B = np.asarray(box, float) / per_m
            for face in _BOX_FACES:
                loop = _sub(shell, "PolyLoop")
                for i in face:
                    cp = _sub(loop, "CartesianPoint")
                    for c in B[i]:
                        _sub(cp, "Coordinate", _fmt(float(c)))
    return ls


def _indent_like(new: etree._Element, parent: etree._Element, before_tail_of=None) -> None:
    """Indent an inserted element to match its siblings (cosmetic; text is untouched)."""
    sib_ws = None
    for ch in parent:
        if ch is not new and ch.tail is not None and ch.tail.strip() == "" and "\n" in ch.tail:
            sib_ws = ch.tail
            break
    if sib_ws is None:
        sib_ws = "\n" + "  " * (len(list(parent.iterancestors())) + 1)
    level_ws = sib_ws.split("\n")[-1]
    step = "\t" if level_ws.startswith("\t") else "  "
    etree.indent(new, space=step, level=0)
    # Re-base the subtree's indentation on the sibling level.
    for el in new.iter():
        if el.text is not None and el.text.strip() == "" and "\n" in el.text:
            el.text = el.text.replace("\n", "\n" + level_ws)
        if el is not new and el.tail is not None and el.tail.strip() == "" and "\n" in el.tail:
            el.tail = el.tail.replace("\n", "\n" + level_ws)


def _insert_child(parent: etree._Element, new: etree._Element, index: int) -> None:
    """Insert ``new`` at ``index`` keeping the surrounding whitespace layout."""
    children = list(parent)
    if not children:
        parent.text = (parent.text or "") if (parent.text or "").strip() else "\n" + "  "
        parent.append(new)
        new.tail = "\n"
        _indent_like(new, parent)
        return
    if index >= len(children):
        last = children[-1]
        new.tail = last.tail
        last.tail = children[-2].tail if len(children) > 1 else (parent.text or "\n")
        parent.append(new)
    else:
        prev_ws = children[index - 1].tail if index > 0 else parent.text
        parent.insert(index, new)
        new.tail = prev_ws if prev_ws is not None and not prev_ws.strip() else "\n"
    _indent_like(new, parent)


def add_lighting_systems(tree: etree._ElementTree, specs: Iterable[LightingSystemSpec],
                         id_prefix: str = "lampflow") -> list[tuple[str, str | None, str | None]]:
    """Add one root ``LightingSystem`` per spec and a ``Lighting`` reference in its Space.

    Parameters
    ----------
    tree : a parsed gbXML document, modified in place (nothing existing is changed,
        moved or removed).
    specs : the systems to write; a spec whose ``space_id`` is None (lamps outside every
        Space) gets a LightingSystem that no Space references.
    id_prefix : prefix of the generated ids (made unique against every id in the document).

    Returns
    -------
    ``[(lighting_system_id, space_id, lighting_id)]`` for the added elements.
    """
    root = tree.getroot()
    unit = document_length_unit(tree)
    unit_to_m(unit)
    taken = set(document_ids(tree))
    spaces = {sp.get("id"): sp for sp in root.iterfind(".//g:Space", _NS)}
    kids = list(root)
    existing_ls = [i for i, ch in enumerate(kids) if _local(ch) == "LightingSystem"]
    campus = [i for i, ch in enumerate(kids) if _local(ch) == "Campus"]
    pos = (existing_ls[-1] + 1) if existing_ls else (campus[-1] + 1 if campus else len(kids))
    added = []
    for spec in specs:
        tag = f"{spec.space_id or 'unassigned'}-{spec.model_id}"
        ls_id = make_id(f"{id_prefix}-ls-{tag}", taken)
        sg_id = make_id(f"{id_prefix}-sg-{tag}", taken)
        ls = _lighting_system_element(spec, ls_id, sg_id, unit)
        _insert_child(root, ls, pos)
        pos += 1
        light_id = None
        if spec.space_id is not None:
            sp = spaces.get(spec.space_id)
            if sp is None:
                raise ValueError(f"Space {spec.space_id!r} is not in the document")
            light_id = make_id(f"{id_prefix}-lighting-{tag}", taken)
            lighting = etree.Element(_Q + "Lighting", {"id": light_id,
                                                       "lightingSystemIdRef": ls_id})
            # After the Space's last Lighting, else after Name/Description, else first.
            sk = list(sp)
            idx = [i for i, ch in enumerate(sk) if _local(ch) == "Lighting"]
            if not idx:
                idx = [i for i, ch in enumerate(sk) if _local(ch) in ("Name", "Description")]
            _insert_child(sp, lighting, (idx[-1] + 1) if idx else 0)
        added.append((ls_id, spec.space_id, light_id))
    return added


def lighting_only_document(length_unit: str = "Meters") -> etree._ElementTree:
    """An empty, schema-valid gbXML root (no Campus) to hold LightingSystems only —
    the output when the survey has no building model."""
    unit_to_m(length_unit)
    area = {"Meters": "SquareMeters", "Feet": "SquareFeet", "Inches": "SquareInches",
            "Millimeters": "SquareMillimeters", "Centimeters": "SquareCentimeters",
            "Kilometers": "SquareKilometers", "Miles": "SquareMiles", "Yards": "SquareYards"}
    vol = {"Meters": "CubicMeters", "Feet": "CubicFeet", "Inches": "CubicInches",
           "Millimeters": "CubicMillimeters", "Centimeters": "CubicCentimeters",
           "Kilometers": "CubicKilometers", "Miles": "CubicMiles", "Yards": "CubicYards"}
    root = etree.Element(_Q + "gbXML", nsmap={None: GBXML_NS}, attrib={
        "temperatureUnit": "C", "lengthUnit": length_unit,
        "areaUnit": area[length_unit], "volumeUnit": vol[length_unit],
        "useSIUnitsForResults": "true", "version": "7.03"})
    root.text = "\n"
    return root.getroottree()


def serialize(tree: etree._ElementTree) -> bytes:
    """UTF-8 bytes of the document with an XML declaration (input encoding not kept)."""
    return etree.tostring(tree, xml_declaration=True, encoding="UTF-8")
