"""stages/bim.py on the three shared gbXML samples: assignment, XSD validity, references,
lossless round trip; lighting-only output without a building; bad input."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from lxml import etree

from lampflow import gbxml as G
from lampflow.catalogue import load_catalogue
from lampflow.errors import InputError
from lampflow.stages.bim import write_bim
from lampflow.transforms import make_pose, pose_to_row

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_gbxml import SAMPLES, XSD, JCHUNG, probe_points, wall_gap_points  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PARAMS = {"space_tolerance_m": 0.3, "geometry": "shell"}
R_DOWN = np.diag([1.0, -1.0, -1.0])          # lamp frame O: +z towards the floor


@pytest.fixture(scope="module")
def catalogue():
    return load_catalogue(ROOT / "catalogue" / "lamps.yaml")[0]


def _lamps(points, models):
    return pd.DataFrame([{"lamp_id": i, "model_id": m, **pose_to_row(make_pose(R_DOWN, p))}
                         for i, (p, m) in enumerate(zip(points, models))])


def _signature(el):
    """Structural content of an element: tag, attributes (in order), trimmed text, children."""
    if not isinstance(el.tag, str):            # comments / processing instructions
        return (type(el).__name__, (el.text or "").strip())
    return (el.tag, tuple(el.attrib.items()), (el.text or "").strip(),
            tuple(_signature(c) for c in el))


def _strip_added(tree, added_ids):
    for el in list(tree.getroot().iter(G._Q + "LightingSystem", G._Q + "Lighting")):
        if el.get("id") in added_ids:
            el.getparent().remove(el)
    return tree


@pytest.mark.parametrize("path", SAMPLES, ids=lambda p: p.name[:12])
def test_bim_on_shared_samples(path, catalogue):
    data = path.read_bytes()
    spaces = G.read_spaces(data)
    models = list(catalogue.models)
    pts, expect = [], []
    for k, s in enumerate(spaces):
        P = probe_points(s)[:2]
        pts += list(P)
        expect += [(s.id, "inside")] * len(P)
    gap = wall_gap_points(spaces[0])[:1]
    far = np.array([[1e3, 1e3, 3.0]])
    pts = np.concatenate([pts, gap, far])
    lamp_models = [models[i % 3] for i in range(len(pts))]
    out = write_bim(_lamps(pts, lamp_models), data, catalogue, PARAMS)
    a = out["assignments"]
    assert list(a.columns) == ["lamp_id", "space_id", "method", "distance_m"]
    assert list(zip(a.space_id, a.method))[:len(expect)] == expect
    assert a.method.iloc[-1] == "unassigned" and a.space_id.iloc[-1] == ""
    assert a.method.iloc[-2] in ("tolerance", "inside")

    xml = out["gbxml"]
    assert G.validate_xsd(xml, XSD) == []
    tree = G.parse_gbxml(xml)
    assert G.check_references(tree) == []

    # Every added Space/Lighting points at a LightingSystem whose ShellGeometry holds
    # exactly the lamps assigned to that Space with that model.
    ls_by_id = {e.get("id"): e for e in tree.getroot().iterfind("g:LightingSystem", G._NS)}
    added = {i for i in ls_by_id if i.startswith("lampflow-")}
    unit_m = G.LENGTH_UNIT_M[G.document_length_unit(tree)]
    n_lamps_written = 0
    for sp in tree.getroot().iterfind(".//g:Space", G._NS):
        for light in sp.iterfind("g:Lighting", G._NS):
            if not light.get("id").startswith("lampflow-"):
                continue
            added.add(light.get("id"))
            ls = ls_by_id[light.get("lightingSystemIdRef")]
            shells = ls.findall("g:ShellGeometry/g:ClosedShell", G._NS)
            model = ls.get("id").rsplit("-", 1)[-1]
            mine = a[(a.space_id == sp.get("id")).to_numpy() & (np.array(lamp_models) == model)]
            assert len(shells) == len(mine) > 0
            meta = catalogue[model].meta
            assert int(ls.findtext("g:NumberOfLamps", namespaces=G._NS)) == len(mine) * meta["lamps_per_luminaire"]
            assert float(ls.findtext("g:InputWatts", namespaces=G._NS)) == pytest.approx(len(mine) * meta["luminaire_power_w"])
            assert ls.find("g:Cost/g:CostValue", G._NS).get("currency") == "Euros"
            # Lamp centre = top-centre of the body box's lower face: check the emitter centre.
            centres = []
            for sh in shells:
                P = np.array([[float(c.text) for c in cp] for cp in sh.iterfind(".//g:CartesianPoint", G._NS)]) * unit_m
                centres.append([P[:, 0].mean(), P[:, 1].mean(), P[:, 2].min()])
            np.testing.assert_allclose(sorted(map(tuple, np.round(centres, 3))),
                                       sorted(map(tuple, np.round(pts[mine.lamp_id.to_numpy()], 3))), atol=2e-3)
            n_lamps_written += len(shells)
    unassigned = [e for i, e in ls_by_id.items() if i.startswith("lampflow-ls-unassigned")]
    assert sum(len(e.findall("g:ShellGeometry/g:ClosedShell", G._NS)) for e in unassigned) == 1
    assert n_lamps_written == (a.method != "unassigned").sum()

    # Lossless round trip: the output minus what was added is the input.
    added |= set(ls_by_id) - {e.get("id") for e in G.parse_gbxml(data).getroot().iterfind("g:LightingSystem", G._NS)}
    before = G.parse_gbxml(data).getroot()
    after = _strip_added(tree, added).getroot()
    assert _signature(after) == _signature(before)
    assert before.nsmap == after.nsmap


def test_existing_lighting_system_is_kept(catalogue):
    data = JCHUNG.read_bytes()
    spaces = G.read_spaces(data)
    out = write_bim(_lamps(probe_points(spaces[2])[:1], ["model_1"]), data, catalogue, PARAMS)
    tree = G.parse_gbxml(out["gbxml"])
    sp = tree.getroot().find(f".//g:Space[@id='{spaces[2].id}']", G._NS)
    refs = [l.get("lightingSystemIdRef") for l in sp.iterfind("g:Lighting", G._NS)]
    assert refs == ["LightSys-1", f"lampflow-ls-{spaces[2].id}-model_1"]


def test_no_building_gives_a_valid_lighting_only_gbxml(catalogue):
    pts = np.array([[1.0, 2.0, 2.7], [3.0, 2.0, 2.7], [5.0, 2.0, 2.7]])
    out = write_bim(_lamps(pts, ["model_1", "model_1", "model_3"]), None, catalogue, PARAMS)
    assert G.validate_xsd(out["gbxml"], XSD) == []
    tree = G.parse_gbxml(out["gbxml"])
    assert G.check_references(tree) == []
    systems = tree.getroot().findall("g:LightingSystem", G._NS)
    assert [s.get("id") for s in systems] == ["lampflow-ls-unassigned-model_1", "lampflow-ls-unassigned-model_3"]
    assert [len(s.findall("g:ShellGeometry/g:ClosedShell", G._NS)) for s in systems] == [2, 1]
    assert (out["assignments"].method == "unassigned").all()
    empty = write_bim(_lamps([], []).reindex(columns=["lamp_id", "model_id", "tx", "ty", "tz", "qx", "qy", "qz", "qw"]),
                      None, catalogue, PARAMS)
    assert G.validate_xsd(empty["gbxml"], XSD) == [] and len(empty["assignments"]) == 0


@pytest.mark.parametrize("data,match", [
    (b"PK\x03\x04 zip", "not well-formed XML"),
    (b"<root xmlns='urn:other'/>", "namespace"),
])
def test_bad_building_is_an_input_error(data, match, catalogue):
    with pytest.raises(InputError, match=match):
        write_bim(_lamps([[0, 0, 2.5]], ["model_1"]), data, catalogue, PARAMS)
