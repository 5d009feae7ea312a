"""gbXML for synthetic surveys: write the scene's rooms; read a real model's Space prisms.

Writing: one ``Space`` per room with its ``ShellGeometry`` (a closed prism, outward
loops) and ``PlanarGeometry`` (floor outline), plus ``Surface``s for floors,
ceilings and walls with their window ``Opening``s — valid against
GreenBuildingXML_Ver7.03.xsd (tests/test_synth.py checks it). No lighting is
written: adding ``LightingSystem``s is the pipeline's job (stage ``bim``).

Reading (``office`` scene): a minimal ShellGeometry reader for clean models (the
storey floor loop and height of each Space, in metres). ``lampflow.gbxml`` (issue 8)
is the project's full reader; this one exists because the synthetic scene needs only
prisms and must not depend on an unfinished module. Untrusted XML is parsed
without entity resolution or network access.
"""
from __future__ import annotations

import numpy as np
from lxml import etree

GBXML_NS = "http://www.gbxml.org/schema"
_LENGTH_TO_M = {"Meters": 1.0, "Millimeters": 1e-3, "Centimeters": 1e-2, "Kilometers": 1e3,
                "Feet": 0.3048, "Inches": 0.0254, "Miles": 1609.344}


def _E(parent, tag, text=None, **attrs):
    el = etree.SubElement(parent, f"{{{GBXML_NS}}}{tag}", {k: str(v) for k, v in attrs.items()})
    if text is not None:
        el.text = str(text)
    return el


def _polyloop(parent, pts):
    loop = _E(parent, "PolyLoop")
    for p in pts:
        cp = _E(loop, "CartesianPoint")
        for c in p:
            _E(cp, "Coordinate", f"{float(c):.6f}")
    return loop


def _area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def write_gbxml(rooms, building_name: str = "synthetic building") -> bytes:
    """gbXML 7.03 document (Meters) of ``rooms`` (:class:`lampflow.synth.scenes.Room`).

    Returns the UTF-8 bytes of the document, Space ids = room ids.
    """
    root = etree.Element(f"{{{GBXML_NS}}}gbXML", nsmap={None: GBXML_NS}, temperatureUnit="C",
                         lengthUnit="Meters", areaUnit="SquareMeters", volumeUnit="CubicMeters",
                         useSIUnitsForResults="true", version="7.03")
    campus = _E(root, "Campus", id="campus-1")
    _E(campus, "Name", "lampflow synthetic campus")
    loc = _E(campus, "Location")
    _E(loc, "Name", "synthetic")
    _E(loc, "Latitude", "42.17")
    _E(loc, "Longitude", "-8.68")
    _E(loc, "CADModelAzimuth", "0")
    _E(loc, "ZipcodeOrPostalCode", "36310")
    bldg = _E(campus, "Building", id="building-1", buildingType="Office")
    _E(bldg, "Name", building_name)
    _E(bldg, "Area", f"{sum(abs(_area(r.polygon)) for r in rooms):.4f}")
    surfaces = []
    for r in rooms:
        poly = np.asarray(r.polygon, float)
        if _area(poly) < 0:
            poly = poly[::-1]
        z0, z1 = r.z0, r.z0 + r.height
        sp = _E(bldg, "Space", id=r.id)
        _E(sp, "Name", r.name)
        A = abs(_area(poly))
        _E(sp, "Area", f"{A:.4f}")
        _E(sp, "Volume", f"{A * r.height:.4f}")
        pg = _E(sp, "PlanarGeometry")
        _polyloop(pg, [(x, y, z0) for x, y in poly])
        shell = _E(sp, "ShellGeometry", id=f"{r.id}-shell", unit="Meters")
        cs = _E(shell, "ClosedShell")
        # outward normals: floor clockwise seen from above, ceiling counter-clockwise
        _polyloop(cs, [(x, y, z0) for x, y in poly[::-1]])
        _polyloop(cs, [(x, y, z1) for x, y in poly])
        n = len(poly)
        for i in range(n):
            a, b = poly[i], poly[(i + 1) % n]
            _polyloop(cs, [(*a, z0), (*b, z0), (*b, z1), (*a, z1)])
        surfaces.append((f"{r.id}-floor", "SlabOnGrade" if z0 <= 0 else "InteriorFloor", r.id,
                         [(x, y, z0) for x, y in poly[::-1]], []))
        surfaces.append((f"{r.id}-ceiling", "Ceiling", r.id, [(x, y, z1) for x, y in poly], []))
        for i in range(n):
            if i in r.open_edges:
                continue
            a, b = poly[i], poly[(i + 1) % n]
            d = (b - a) / np.linalg.norm(b - a)
            wins = []
            for k, o in enumerate(op for op in r.openings if op.edge == i):
                if o.kind == "open":
                    continue
                p0, p1 = a + d * o.s0, a + d * o.s1
                wins.append((f"{r.id}-w{i}-o{k}", "FixedWindow" if o.kind == "window" else "NonSlidingDoor",
                             [(*p0, z0 + o.z0), (*p1, z0 + o.z0), (*p1, z0 + o.z1), (*p0, z0 + o.z1)]))
            stype = "ExteriorWall" if any(w[1] == "FixedWindow" for w in wins) else "InteriorWall"
            surfaces.append((f"{r.id}-wall{i}", stype, r.id, [(*a, z0), (*b, z0), (*b, z1), (*a, z1)], wins))
    constructions = {"SlabOnGrade": "cons-floor", "InteriorFloor": "cons-floor", "Ceiling": "cons-ceiling",
                     "ExteriorWall": "cons-wall-ext", "InteriorWall": "cons-wall-int"}
    for sid, stype, space, pts, wins in surfaces:
        s = _E(campus, "Surface", id=sid, surfaceType=stype, constructionIdRef=constructions[stype])
        _E(s, "AdjacentSpaceId", spaceIdRef=space)
        _polyloop(_E(s, "PlanarGeometry"), pts)
        for oid, otype, opts in wins:
            o = _E(s, "Opening", id=oid, openingType=otype)
            _polyloop(_E(o, "PlanarGeometry"), opts)
    for cid, name in (("cons-floor", "Floor slab"), ("cons-ceiling", "Ceiling"),
                      ("cons-wall-ext", "Exterior wall"), ("cons-wall-int", "Interior wall")):
        c = _E(root, "Construction", id=cid)
        _E(c, "Name", name)
    return etree.tostring(root, xml_declaration=True, encoding="UTF-8", pretty_print=True)


def read_spaces(xml: bytes) -> list[dict]:
    """Prisms of the Spaces of a gbXML document: id, name, polygon (n,2 CCW, m), z0, height (m).

    Uses each Space's ShellGeometry: the floor loop is the horizontal loop at the
    lowest z. Units come from the ShellGeometry ``unit`` (else the root ``lengthUnit``).
    Spaces without a usable shell are skipped.
    """
    parser = etree.XMLParser(resolve_entities=False, no_network=True, huge_tree=False)
    root = etree.fromstring(xml, parser)
    ns = {"g": GBXML_NS}
    default_unit = root.get("lengthUnit", "Meters")
    out = []
    for sp in root.iterfind(".//g:Space", ns):
        shell = sp.find("g:ShellGeometry", ns)
        if shell is None:
            continue
        scale = _LENGTH_TO_M.get(shell.get("unit", default_unit), 1.0)
        loops = []
        for pl in shell.iterfind("g:ClosedShell/g:PolyLoop", ns):
            pts = [[float(c.text) for c in cp.iterfind("g:Coordinate", ns)]
                   for cp in pl.iterfind("g:CartesianPoint", ns)]
            loops.append(np.asarray(pts, float) * scale)
        if not loops:
            continue
        allpts = np.vstack(loops)
        z0, z1 = float(allpts[:, 2].min()), float(allpts[:, 2].max())
        floors = [lp for lp in loops if np.ptp(lp[:, 2]) < 1e-6 and abs(lp[0, 2] - z0) < 1e-6]
        if not floors:
            continue
        poly = max(floors, key=lambda lp: abs(_area(lp[:, :2])))[:, :2]
        if _area(poly) < 0:
            poly = poly[::-1]
        out.append({"id": sp.get("id"), "name": sp.findtext("g:Name", default=sp.get("id"), namespaces=ns),
                    "polygon": poly, "z0": z0, "height": z1 - z0})
    return out
