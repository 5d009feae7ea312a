"""lampflow.gbxml on the three shared gbXML samples and on hostile/malformed input."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from lxml import etree
from shapely.geometry import Point, Polygon

from lampflow import gbxml as G
from lampflow.errors import InputError
from lampflow.shared import shared_dir

SHARED = shared_dir()
SAMPLES = sorted((SHARED / "gbxml" / "samples").glob("*.xml"))
XSD = SHARED / "gbxml" / "schema" / "GreenBuildingXML_Ver7.03.xsd"
NREL = SHARED / "gbxml" / "samples" / "nrel_RegressionTesting_Office_Revit2025_v703.xml"
WBT = SHARED / "gbxml" / "samples" / "gbxmlorg_WholeBuildingTestCase1_OpenStudio_v601.xml"
JCHUNG = SHARED / "gbxml" / "samples" / "jchung_OfficeBuilding_33spaces_LightingSystem.xml"


def _horizontal(space):
    out = []
    for P in space.polygons:
        n = G._prepare([P])
        if n and abs(n[0].normal[2]) > 0.99:
            out.append(P)
    return out


def probe_points(space, step: float = 1.5, inset: float = 0.3, below_ceiling: float = 0.3):
    """Hand-placed lamp positions for one Space: a grid (plus a guaranteed interior
    point) over its floor polygons shrunk by ``inset``, each ``below_ceiling`` under the
    lowest horizontal face above it."""
    H = _horizontal(space)
    zmin = min(P[:, 2].min() for P in H)
    floors = [P for P in H if abs(P[:, 2].mean() - zmin) < 0.05]
    pts = []
    for F in floors:
        poly = Polygon(F[:, :2]).buffer(0).buffer(-inset)
        if poly.is_empty:
            continue
        rp = poly.representative_point()
        cand = [(rp.x, rp.y)]
        x0, y0, x1, y1 = poly.bounds
        cand += [(x, y) for x in np.arange(x0 + step / 2, x1, step)
                 for y in np.arange(y0 + step / 2, y1, step) if poly.contains(Point(x, y))]
        for x, y in cand:
            zs = [P[:, 2].mean() for P in H if P[:, 2].mean() > zmin + 0.5
                  and Polygon(P[:, :2]).buffer(1e-6).contains(Point(x, y))]
            if zs:
                pts.append([x, y, min(zs) - below_ceiling])
    return np.asarray(pts, float).reshape(-1, 3)


def wall_gap_points(space, gap: float = 0.05):
    """Points ``gap`` m outside the middle of each vertical face of the Space's shell
    (in the gap between the interior finish shell and the wall), at mid height."""
    out = []
    centre = np.concatenate(space.polygons).mean(0)
    for poly in G._prepare(space.polygons):
        if abs(poly.normal[2]) > 0.1:
            continue
        c = Polygon(poly.xy).representative_point()
        p = poly.origin + c.x * poly.u + c.y * poly.v
        n = poly.normal if np.dot(poly.normal, p - centre) > 0 else -poly.normal
        out.append(p + gap * n)
    return np.asarray(out).reshape(-1, 3)


# --------------------------------------------------------------------------- schema facts

def test_idref_attribute_set_matches_the_xsd():
    xs = "{http://www.w3.org/2001/XMLSchema}"
    xsd = etree.parse(str(XSD))
    idrefs, ids = set(), set()
    for el in xsd.getroot().iterfind(f"{xs}element"):
        for att in el.iter(f"{xs}attribute"):
            if att.get("type") == "xsd:IDREF":
                idrefs.add((el.get("name"), att.get("name")))
            elif att.get("type") == "xsd:ID":
                ids.add((el.get("name"), att.get("name")))
    assert {a for _, a in idrefs} == set(G.IDREF_ATTRIBUTES)
    assert {(e, a) for e, a in ids if a != "id"} == set(G._IDREF_EXCEPTIONS)


# --------------------------------------------------------------------------- parsing

def test_encodings_utf8_bom_and_utf16_read_the_same_spaces():
    raw = NREL.read_bytes()
    assert raw.startswith(b"\xef\xbb\xbf")                       # the sample has a BOM
    plain = raw[3:]
    text = plain.decode("utf-8").replace('encoding="UTF-8"', 'encoding="UTF-16"', 1)
    utf16 = text.encode("utf-16")                                  # with BOM, native order
    ref = G.read_spaces(raw)
    for data in (plain, utf16, text.encode("utf-16-le")):
        got = G.read_spaces(data)
        assert [s.id for s in got] == [s.id for s in ref]
        for a, b in zip(got, ref):
            assert len(a.polygons) == len(b.polygons)
            np.testing.assert_allclose(np.concatenate(a.polygons), np.concatenate(b.polygons))


def test_shell_without_unit_in_a_feet_model_is_read_in_feet():
    spaces = {s.id: s for s in G.read_spaces(NREL.read_bytes())}
    office = spaces["aim0144"]                      # "11 Office": 0 … 12 ft high
    assert office.source == "shell"
    lo, hi = office.bounds
    assert hi[2] - lo[2] == pytest.approx(12 * 0.3048, abs=1e-6)
    # jchung: ShellGeometry unit="Feet" explicitly; WBT: Meters.
    wbt = G.read_spaces(WBT.read_bytes())
    assert all(s.source == "shell" for s in wbt)
    assert max(s.bounds[1][2] - s.bounds[0][2] for s in wbt) < 4.0


_BOX = """<?xml version="1.0"?>
<gbXML xmlns="http://www.gbxml.org/schema" temperatureUnit="C" lengthUnit="{doc}" areaUnit="SquareMeters"
       volumeUnit="CubicMeters" useSIUnitsForResults="true" version="7.03">
 <Campus id="c"><Building id="b" buildingType="Office"><Area>1</Area>
  <Space id="s1"><Area>1</Area><Volume>1</Volume>{shell}</Space>
  <Space id="s2"><Name>empty</Name><Area>1</Area><Volume>1</Volume></Space>
 </Building></Campus>
</gbXML>"""


def _box_shell(size: float, unit_attr: str = "") -> str:
    s = size
    faces = [[(0, 0, 0), (0, s, 0), (s, s, 0), (s, 0, 0)], [(0, 0, s), (s, 0, s), (s, s, s), (0, s, s)],
             [(0, 0, 0), (s, 0, 0), (s, 0, s), (0, 0, s)], [(0, s, 0), (0, s, s), (s, s, s), (s, s, 0)],
             [(0, 0, 0), (0, 0, s), (0, s, s), (0, s, 0)], [(s, 0, 0), (s, s, 0), (s, s, s), (s, 0, s)]]
    loops = "".join("<PolyLoop>" + "".join(
        "<CartesianPoint>" + "".join(f"<Coordinate>{c}</Coordinate>" for c in p) + "</CartesianPoint>"
        for p in f) + "</PolyLoop>" for f in faces)
    return f'<ShellGeometry id="sg"{unit_attr}><ClosedShell>{loops}</ClosedShell></ShellGeometry>'


@pytest.mark.parametrize("doc,attr,size,expected_m", [
    ("Meters", "", 3, 3.0), ("Feet", "", 10, 3.048), ("Inches", "", 120, 3.048),
    ("Millimeters", "", 3000, 3.0), ("Centimeters", "", 300, 3.0), ("Kilometers", "", 0.003, 3.0),
    ("Miles", "", 0.001, 1.609344), ("Feet", ' unit="Meters"', 3, 3.0), ("Meters", ' unit="Feet"', 10, 3.048),
])
def test_length_units_are_converted_to_metres(doc, attr, size, expected_m):
    spaces = G.read_spaces(_BOX.format(doc=doc, shell=_box_shell(size, attr)).encode())
    lo, hi = spaces[0].bounds
    np.testing.assert_allclose(hi - lo, expected_m, rtol=1e-9)


def test_space_without_geometry_is_kept_and_receives_no_lamps():
    spaces = G.read_spaces(_BOX.format(doc="Meters", shell=_box_shell(3)).encode())
    assert [(s.id, s.source) for s in spaces] == [("s1", "shell"), ("s2", "none")]
    a = G.assign_points([[1.5, 1.5, 2.7], [20, 20, 1]], spaces, 0.3)
    assert (a[0].space_id, a[0].method) == ("s1", "inside")
    assert (a[1].space_id, a[1].method) == ("", "unassigned")
    assert a[1].distance_m == pytest.approx(np.linalg.norm([17, 17]), rel=1e-6)


def test_unknown_length_unit_is_an_input_error():
    bad = _BOX.format(doc="Cubits", shell=_box_shell(3)).encode()
    with pytest.raises(InputError, match="unknown length unit 'Cubits'"):
        G.read_spaces(bad)


@pytest.mark.parametrize("data,match", [
    (b"this is not xml", "not well-formed XML"),
    (b"", "empty file"),
    (b"<gbXML temperatureUnit='C'><Campus id='c'/></gbXML>", "expected 'gbXML' in namespace"),
    (b"<?xml version='1.0'?><foo xmlns='http://www.gbxml.org/schema'/>", "root element"),
    (b"<gbXML xmlns='http://www.gbxml.org/schema'><Campus id='c'>", "not well-formed"),
])
def test_malformed_gbxml_gives_a_clear_message(data, match):
    with pytest.raises(InputError, match=match) as ei:
        G.parse_gbxml(data, "building.xml")
    assert "building.xml" in str(ei.value)


def _billion_laughs(levels: int = 10) -> bytes:
    ents = ['<!ENTITY lol0 "lol">'] + [
        f'<!ENTITY lol{i} "{("&lol%d;" % (i - 1)) * 10}">' for i in range(1, levels)]
    return ('<?xml version="1.0"?>\n<!DOCTYPE gbXML [\n' + "\n".join(ents) + "\n]>\n"
            f'<gbXML xmlns="http://www.gbxml.org/schema"><Campus id="c"><Name>&lol{levels - 1};'
            "</Name></Campus></gbXML>").encode()


@pytest.mark.parametrize("encoding", ["utf-8", "utf-16"])
def test_entity_expansion_attack_is_refused(encoding):
    data = _billion_laughs().decode().replace('version="1.0"?>', f'version="1.0" encoding="{encoding}"?>')
    with pytest.raises(InputError, match="DOCTYPE"):
        G.parse_gbxml(data.encode(encoding))


def test_doctype_after_a_long_padding_comment_is_still_refused():
    pad = "<!--" + "x" * 70000 + "-->"
    data = _billion_laughs().replace(b"<!DOCTYPE", pad.encode() + b"<!DOCTYPE", 1)
    with pytest.raises(InputError, match="DOCTYPE"):
        G.parse_gbxml(data)


def test_external_entity_is_not_resolved(tmp_path):
    secret = tmp_path / "secret.txt"
    secret.write_text("TOPSECRET")
    data = (f'<?xml version="1.0"?><!DOCTYPE gbXML [<!ENTITY x SYSTEM "file://{secret}">]>'
            '<gbXML xmlns="http://www.gbxml.org/schema"><Campus id="c"><Name>&x;</Name></Campus></gbXML>')
    with pytest.raises(InputError) as ei:
        G.parse_gbxml(data.encode())
    assert "TOPSECRET" not in str(ei.value)


def test_load_building_bytes(tmp_path):
    data, files = G.load_building_bytes(NREL)
    assert data == NREL.read_bytes() and files == [NREL]
    with pytest.raises(InputError, match="does not exist"):
        G.load_building_bytes(tmp_path / "nope.xml")
    with pytest.raises(InputError, match="directory"):
        G.load_building_bytes(tmp_path)


# --------------------------------------------------------------------------- containment

def _cube_polys(lo, hi):
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    return [np.array(f, float) for f in (
        [(x0, y0, z0), (x0, y1, z0), (x1, y1, z0), (x1, y0, z0)],
        [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)],
        [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)],
        [(x0, y1, z0), (x0, y1, z1), (x1, y1, z1), (x1, y1, z0)],
        [(x0, y0, z0), (x0, y0, z1), (x0, y1, z1), (x0, y1, z0)],
        [(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)])]


def test_point_in_polyhedron_survives_flipped_and_missing_faces():
    polys = _cube_polys((0, 0, 0), (4, 5, 3))
    polys[1] = polys[1][::-1]                 # ceiling mis-oriented
    polys[4] = polys[4][::-1]                 # a wall mis-oriented
    leaky = polys[:3] + polys[4:]              # one wall missing entirely
    rng = np.random.default_rng(1)
    inside = rng.uniform((0.3, 0.3, 0.3), (3.7, 3.7, 2.7), size=(300, 3))   # away from the hole (y = 5)
    outside = rng.uniform((-3, -3, -3), (7, 8, 6), size=(600, 3))
    outside = outside[~np.all((outside > (-0.01, -0.01, -0.01)) & (outside < (4.01, 5.01, 3.01)), axis=1)]
    assert G.points_in_polyhedron(inside, polys).all()
    assert not G.points_in_polyhedron(outside, polys).any()
    assert G.points_in_polyhedron(inside, leaky).all()
    assert not G.points_in_polyhedron(outside[outside[:, 1] < 5.0], leaky).any()


def test_distance_to_polygons():
    polys = _cube_polys((0, 0, 0), (4, 5, 3))
    d = G.distance_to_polygons([[2, 2.5, 1.5], [-1, 2, 1], [5, 6, 4], [2, 2, 2.9]], polys)
    np.testing.assert_allclose(d, [1.5, 1.0, np.sqrt(3), 0.1], atol=1e-12)


@pytest.mark.parametrize("path", SAMPLES, ids=lambda p: p.name[:12])
def test_every_hand_placed_lamp_goes_to_its_space(path):
    spaces = G.read_spaces(path.read_bytes())
    pts, expected = [], []
    for s in spaces:
        P = probe_points(s)
        assert len(P), s.id
        pts.append(P)
        expected += [s.id] * len(P)
    got = G.assign_points(np.concatenate(pts), spaces, tolerance_m=0.3)
    wrong = [(e, g) for e, g in zip(expected, got) if g.space_id != e or g.method != "inside"]
    assert not wrong, wrong[:5]
    assert len(expected) >= len(spaces)


@pytest.mark.parametrize("path", SAMPLES, ids=lambda p: p.name[:12])
def test_wall_gap_lamps_use_the_tolerance_and_outside_lamps_are_unassigned(path):
    spaces = G.read_spaces(path.read_bytes())
    for s in spaces[:8]:
        P = wall_gap_points(s)
        got = G.assign_points(P, spaces, tolerance_m=0.3)
        # A point just outside one shell is either in that gap (tolerance, this Space) or
        # already inside the Space next door (shared partition without a wall gap).
        for p, g in zip(P, got):
            assert g.method in ("tolerance", "inside"), (s.id, p, g)
            if g.method == "tolerance":
                assert g.space_id == s.id and 0.04 < g.distance_m < 0.06
    lo = np.min([s.bounds[0] for s in spaces], axis=0)
    hi = np.max([s.bounds[1] for s in spaces], axis=0)
    far = np.array([[lo[0] - 5, lo[1] - 5, hi[2]], [hi[0] + 2, (lo[1] + hi[1]) / 2, 1.0],
                    [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] + 3]])
    got = G.assign_points(far, spaces, tolerance_m=0.3)
    assert [g.method for g in got] == ["unassigned"] * 3
    assert all(g.space_id == "" and g.distance_m > 0.3 for g in got)


def test_two_storey_space_with_internal_floor_contains_its_lower_level():
    spaces = {s.id: s for s in G.read_spaces(NREL.read_bytes())}
    big = spaces["aim0508"]                      # "33 Office": InteriorFloor with itself at 12 ft
    assert big.bounds[1][2] == pytest.approx(25 * 0.3048, abs=1e-6)
    lower = np.array([[5.0, -5.0, 12 * 0.3048 - 0.3], [15.0, 0.0, 12 * 0.3048 - 0.3],
                      [5.0, -5.0, 25 * 0.3048 - 0.3]])
    got = G.assign_points(lower, list(spaces.values()), 0.3)
    assert [(g.space_id, g.method) for g in got] == [("aim0508", "inside")] * 3


def test_surfaces_fallback_when_the_shell_is_missing():
    tree = G.parse_gbxml(WBT.read_bytes())
    for sg in tree.getroot().findall(".//g:Space/g:ShellGeometry", G._NS):
        sg.getparent().remove(sg)
    spaces = G.read_spaces(tree)
    assert {s.source for s in spaces} == {"surfaces"}
    shell_spaces = G.read_spaces(WBT.read_bytes())
    pts = np.concatenate([probe_points(s)[:3] for s in shell_spaces])
    exp = sum(([s.id] * len(probe_points(s)[:3]) for s in shell_spaces), [])
    got = G.assign_points(pts, spaces, 0.3)
    assert [g.space_id for g in got] == exp


def test_references_are_checked_by_the_project():
    tree = G.parse_gbxml(JCHUNG.read_bytes())
    assert G.check_references(tree) == []
    assert G.validate_xsd(etree.tostring(tree), XSD) == []
    sp = tree.getroot().find(".//g:Space", G._NS)
    sp.set("zoneIdRef", "no-such-zone")
    problems = G.check_references(tree)
    assert len(problems) == 1 and "no-such-zone" in problems[0]
    # lxml's XSD validation does not see it (the reason for the check):
    assert G.validate_xsd(etree.tostring(tree), XSD) == []


def test_make_id_is_a_fresh_ncname():
    taken = {"a-1", "_1x"}
    assert G.make_id("a-1", taken) == "a-1-2"
    assert G.make_id("1x", taken) == "_1x-2"
    assert G.make_id("sp 1/ö", taken) == "sp_1__"
