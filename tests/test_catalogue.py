"""Catalogue loading, the shipped models, L3D import and catalogue errors (paper §3.1, Table 1)."""
from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from lampflow.catalogue import load_catalogue, load_l3d, make_emitter, polygon_symmetries
from lampflow.errors import InputError
from lampflow.shared import shared_dir

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ROOT / "catalogue" / "lamps.yaml"
L3D = shared_dir() / "luminaires"
PENDANT = L3D / "l3d_example_004_linear_pendant_direct_indirect"
DOWNLIGHT = L3D / "l3d_example_003_round_downlight"

META = """    meta: {brand: B, series: S, technology: LED, lamps_per_luminaire: 1, power_w: 10.0,
           lumens: 1000.0, colour_temperature_k: 4000, mounting: ceiling, cost_eur: 1.0}
"""


def signed_area(xy):
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


@pytest.fixture(scope="module")
def shipped():
    return load_catalogue(SHIPPED)


def test_shipped_catalogue_models_follow_the_contract(shipped):
    cat, _ = shipped
    assert cat.ids == ["model_1", "model_2", "model_3", "model_4"]
    for m in cat:
        c = m.emitter_corners
        assert c.shape[1] == 3 and np.all(c[:, 2] == 0)
        assert signed_area(c[:, :2]) > 0                      # counter-clockwise from +z
        assert np.allclose(c.mean(0), 0)                       # centred: origin of O
        assert m.emitter_symmetries[0] == list(range(len(c)))
        # every symmetry is a rotation about z mapping the corners onto the permuted ones
        for p in m.emitter_symmetries:
            assert np.allclose(np.linalg.norm(c[p], axis=1), np.linalg.norm(c, axis=1))
        # housing above the emitter (negative z), emitter on the lowest part
        assert m.mesh.bounds[0, 2] < -0.05 and m.mesh.bounds[1, 2] < 0.01
        assert m.mesh.is_watertight
        for k in ("brand", "series", "technology", "lamps_per_luminaire", "power_w", "lumens",
                  "colour_temperature_k", "dimensions_m", "mounting", "suspension_m", "cost_eur"):
            assert k in m.meta, (m.id, k)
        # x along the long side
        ext = np.ptp(c, axis=0)
        assert ext[0] >= ext[1]
    m1, m2, m3, m4 = (cat[i] for i in cat.ids)
    assert (m1.meta["brand"], m1.meta["lumens"], m1.meta["colour_temperature_k"]) == ("Osram", 3350.0, 4000)
    assert (m2.meta["brand"], m2.meta["lumens"], m2.meta["colour_temperature_k"]) == ("Sylvania", 2800.0, 3000)
    assert (m3.meta["brand"], m3.meta["power_w"], m3.meta["mounting"]) == ("Osram", 26.0, "ceiling")
    assert m1.meta["suspension_m"] == 0.5
    for m in cat:                 # meta dimensions = the mesh body without the suspension
        body = m.mesh.vertices[m.mesh.vertices[:, 2] >= -m.meta["dimensions_m"][2] + 0.006 - 1e-9]
        assert np.allclose(np.ptp(body, axis=0)[:2], m.meta["dimensions_m"][:2], atol=1e-6), m.id
    # suspended: the mesh reaches the ceiling 0.5 m above the housing top
    assert m1.mesh.bounds[0, 2] == pytest.approx(-0.077 - 0.5, abs=1e-6)
    # model_2 is a shorter model_1; model_4 has EXACTLY model_1's emitter
    assert m2.mesh.extents[0] < 0.6 * m1.mesh.extents[0]
    assert np.array_equal(m4.emitter_corners, m1.emitter_corners)
    assert m4.mesh.extents[1] > m1.mesh.extents[1]             # wider frame
    assert len(m1.emitter_symmetries) == 2 and len(m3.emitter_symmetries) == 4


def test_loader_lists_the_yaml_and_every_mesh_file(shipped):
    cat, files = shipped
    names = {Path(f).resolve() for f in files}
    assert SHIPPED.resolve() in names
    for m in cat:
        assert Path(m.mesh_path).resolve() in names and Path(m.mesh_path).is_file()
    assert len(files) == 1 + len(cat)


def test_generator_reproduces_the_committed_meshes(tmp_path):
    spec = importlib.util.spec_from_file_location("mkmesh", ROOT / "scripts" / "make_catalogue_meshes.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.main(["--out", str(tmp_path)])
    for f in sorted((ROOT / "catalogue" / "meshes").glob("*.obj")):
        assert (tmp_path / f.name).read_bytes() == f.read_bytes(), f.name


def test_polygon_symmetries():
    assert len(make_emitter("rectangle", size=(1.2, 0.2))[2]) == 2
    assert len(make_emitter("rectangle", size=(0.3, 0.3))[2]) == 4
    hexagon = np.c_[np.cos(np.arange(6) * np.pi / 3), np.sin(np.arange(6) * np.pi / 3)]
    assert len(polygon_symmetries(hexagon)) == 6
    kite = np.array([[-1.0, 0], [0, -0.5], [2.0, 0], [0, 0.5]])
    assert polygon_symmetries(kite) == [[0, 1, 2, 3]]
    corners, kind, sym = make_emitter("circle", diameter=0.2, sides=24)
    assert kind == "circle" and sym == [list(range(24))]
    assert np.allclose(np.linalg.norm(corners[:, :2], axis=1), 0.1)
    # given clockwise, stored counter-clockwise
    c, _, _ = make_emitter("polygon", corners=[[-1, -1], [-1, 1], [1, 1], [1, -1]])
    assert signed_area(c[:, :2]) > 0


def test_l3d_pendant_imports_bottom_emitter_in_frame_O():
    mesh, corners, kind, sym, derived, files = load_l3d(PENDANT)
    assert kind == "polygon" and len(corners) == 4
    ext = np.ptp(corners, axis=0)
    assert ext[0] == pytest.approx(1.175) and ext[1] == pytest.approx(0.17) and ext[2] == 0
    assert derived["l3d_emitter"] == "leo_bottom"            # faces the floor, not the uplight
    assert np.allclose(mesh.extents, [1.2, 0.2, 0.04], atol=1e-9)   # mm → m
    # body above the emitter (negative z in O); emitter 2.5 mm inside the bottom skin
    assert mesh.bounds[0, 2] == pytest.approx(-0.0375) and mesh.bounds[1, 2] == pytest.approx(0.0025)
    assert derived["mounting"] == "suspended" and derived["suspension_m"] == pytest.approx(0.46)
    assert [f.name for f in files] == ["structure.xml", "luminaire.obj"]
    assert len(sym) == 2


def test_l3d_downlight_imports_circle():
    mesh, corners, kind, sym, derived, files = load_l3d(DOWNLIGHT / "structure.xml")
    assert kind == "circle" and len(corners) >= 16 and sym == [list(range(len(corners)))]
    assert np.allclose(np.linalg.norm(corners[:, :2], axis=1), 0.1)   # Ø 0.2 m
    assert signed_area(corners[:, :2]) > 0
    assert mesh.extents[0] == pytest.approx(0.24)
    assert "mounting" not in derived                                  # no pendulum: not suspended


def test_catalogue_with_l3d_entries(tmp_path):
    y = tmp_path / "lamps.yaml"
    y.write_text(f"models:\n  - id: pendant\n    l3d: {PENDANT}\n{META}"
                 f"  - id: downlight\n    l3d: {DOWNLIGHT / 'structure.xml'}\n{META}")
    cat, files = load_catalogue(y)
    assert cat.ids == ["pendant", "downlight"]
    assert cat["pendant"].meta["suspension_m"] == pytest.approx(0.46)
    assert cat["downlight"].emitter_kind == "circle"
    assert {f.name for f in files} == {"lamps.yaml", "structure.xml", "luminaire.obj"}
    assert len(files) == 5


def write_entry(tmp_path, body: str) -> Path:
    y = tmp_path / "lamps.yaml"
    y.write_text("models:\n  - id: good\n    mesh: box.obj\n"
                 "    emitter: {kind: rectangle, size_m: [0.4, 0.2]}\n" + META
                 + "  - id: broken\n" + body + META)
    box = trimesh.creation.box(bounds=[[-0.2, -0.1, -0.05], [0.2, 0.1, 0.0]])
    box.export(tmp_path / "box.obj")
    return y


@pytest.mark.parametrize("body, field, words", [
    ("    mesh: nothere.obj\n    emitter: {kind: rectangle, size_m: [0.4, 0.2]}\n",
     "models[1].mesh", "does not exist"),
    ("    mesh: empty.obj\n    emitter: {kind: rectangle, size_m: [0.4, 0.2]}\n",
     "models[1].mesh", "no faces"),
    ("    mesh: box.obj\n    mesh_units: furlong\n    emitter: {kind: rectangle, size_m: [0.4, 0.2]}\n",
     "models[1].mesh", "unknown length units"),
    ("    mesh: box.obj\n    emitter: {kind: rectangle, size_m: [1.5, 0.6]}\n",
     "models[1].emitter", "not on the mesh"),
    ("    mesh: box.obj\n    mesh_units: mm\n    emitter: {kind: rectangle, size_m: [0.4, 0.2]}\n",
     "models[1].emitter", "not on the mesh"),
    ("    mesh: box.obj\n    emitter: {kind: hexagon}\n", "models[1].emitter.kind", "unknown emitter"),
])
def test_broken_catalogue_names_the_entry(tmp_path, body, field, words):
    y = write_entry(tmp_path, body)
    (tmp_path / "empty.obj").write_text("# no faces\nv 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(InputError) as ei:
        load_catalogue(y)
    err = ei.value
    assert err.file == str(y) and err.field == field
    assert "broken" in str(err) and words in str(err)
    assert err.line == 7


def test_broken_l3d_units_and_missing_geometry(tmp_path):
    d = tmp_path / "lum"
    shutil.copytree(PENDANT, d)
    xml = (d / "structure.xml").read_text()
    (d / "structure.xml").write_text(xml.replace('units="mm"', 'units="yd"'))
    y = tmp_path / "lamps.yaml"
    y.write_text(f"models:\n  - id: pendant_yd\n    l3d: lum\n{META}")
    with pytest.raises(InputError, match=r"pendant_yd.*unknown length units 'yd'"):
        load_catalogue(y)
    (d / "structure.xml").write_text(xml)
    (d / "luminaire.obj").unlink()
    with pytest.raises(InputError, match=r"pendant_yd.*does not exist"):
        load_catalogue(y)


def test_l3d_xml_entities_are_not_resolved(tmp_path):
    d = tmp_path / "lum"
    shutil.copytree(PENDANT, d)
    secret = tmp_path / "secret.txt"
    secret.write_text("0.5")
    xml = (d / "structure.xml").read_text()
    xml = xml.replace('<Luminaire ', f'<!DOCTYPE Luminaire [<!ENTITY s SYSTEM "file://{secret}">]>\n<Luminaire ', 1)
    xml = xml.replace('<Rectangle sizeX="0.17"', '<Rectangle sizeX="&s;"')
    (d / "structure.xml").write_text(xml)
    # the external entity is refused, never read: the file's "0.5" does not become a size
    with pytest.raises(InputError, match="external entity"):
        load_l3d(d)
